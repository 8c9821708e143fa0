"""The depth PNG codec of datasets and sequences: uint16 images in units of 0.01 mm (up to 655 mm).

The simulator writes it and the depth network's training reads it, so it lives below both.
"""

from __future__ import annotations

import numpy as np

DEPTH_PNG_SCALE_MM = 0.01


def depth_to_png(depth_mm: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(depth_mm / DEPTH_PNG_SCALE_MM), 0, 65535).astype(np.uint16)


def depth_from_png(png: np.ndarray) -> np.ndarray:
    return png.astype(np.float32) * DEPTH_PNG_SCALE_MM
