"""Where the MJCF assets live, from a checkout or an installed wheel."""

from __future__ import annotations

from pathlib import Path


def asset_path(name: str = "") -> Path:
    """Path of the assets folder, or of the asset `name` in it."""
    try:
        from importlib.resources import files

        base = Path(str(files("softforce.assets")))
    except (ModuleNotFoundError, TypeError):
        base = Path(__file__).resolve().parent.parent / "assets"
    return base / name if name else base
