"""Where the MJCF assets live, from a checkout or an installed wheel.

The pyproject installs the checkout's ``assets/`` folder as the package ``softforce.assets``.
From a checkout or an editable install this module is what ``softforce.assets`` imports
(``importlib.resources.files`` then refuses it as not a package, and the checkout's
``assets/`` is used); in an installed wheel the package shadows this module and its
``__init__`` (``assets/__init__.py``) provides the same `asset_path`.

Examples:
  >>> asset_path("ur10_sponge.xml").name
  'ur10_sponge.xml'
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["asset_path"]


def asset_path(name: str = "") -> Path:
    """Path of the assets folder, or of the asset `name` in it (e.g. ``"ur10_sponge.xml"``).

    Examples:
      >>> asset_path("ur10_sponge.xml").is_file()
      True
    """
    try:
        from importlib.resources import files

        base = Path(str(files("softforce.assets")))
    except (ModuleNotFoundError, TypeError):
        base = None
    if base is None or not (base / "ur10_sponge.xml").is_file():
        base = Path(__file__).resolve().parent.parent / "assets"
    return base / name if name else base
