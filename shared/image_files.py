"""The image files of a folder, as the source and the calibration read them: one place for which
suffixes count as images and for the error when there are none."""

from __future__ import annotations

from pathlib import Path

from shared.errors import ConfigError

IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"})


def image_files(folder: str | Path) -> list[Path]:
    """The folder's images (not its subfolders'), in name order; a ConfigError when it has none."""
    folder = Path(folder)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise ConfigError(f"no images ({', '.join(sorted(IMAGE_SUFFIXES))}) in {folder}")
    return files
