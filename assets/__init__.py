"""softforce's MJCF assets; installed as the package ``softforce.assets``.

In an installed wheel this package shadows the module ``softforce/assets.py`` (a package
directory wins over a module of the same name), so it carries the same `asset_path`;
from a checkout or an editable install the module is found first. Either way
``from softforce.assets import asset_path`` works.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["asset_path"]


def asset_path(name: str = "") -> Path:
    """Path of the assets folder, or of the asset `name` in it (e.g. ``"ur10_sponge.xml"``)."""
    try:
        from importlib.resources import files

        base = Path(str(files("softforce.assets")))
    except (ModuleNotFoundError, TypeError):
        base = Path(__file__).resolve().parent
    return base / name if name else base
