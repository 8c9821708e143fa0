"""A weight-free depth estimate from shading: the light sits at the lens, so intensity falls as 1/r^2.

The estimate is :func:`photometric_depth_mm`.
"""

from __future__ import annotations

import cv2
import numpy as np

DEFAULT_GAMMA = 2.2
DEFAULT_MEDIAN_MM = 25.0


def photometric_depth_mm(
    image_bgr: np.ndarray,
    gamma: float = DEFAULT_GAMMA,
    median_mm: float = DEFAULT_MEDIAN_MM,
    blur_px: float = 2.0,
) -> np.ndarray:
    """Relative depth along the ray from brightness, scaled to a typical median, HxW float32 (mm).

    With a point light at the camera, a Lambertian wall at distance r seen at
    incidence angle a returns I = rho cos(a) / r^2, so r is proportional to
    sqrt(rho cos(a) / I). Albedo and incidence are unknown and taken as constant,
    so the estimate is relative: it is scaled to put the frame's median depth at
    ``median_mm`` (an assumption about typical airway views, not a measurement).
    Highlights are clipped first, since specular spots would read as walls
    touching the lens.
    """
    grey: np.ndarray = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0
    if blur_px > 0:
        grey = cv2.GaussianBlur(grey, (0, 0), blur_px)
    linear = np.power(np.clip(grey, 0.0, 1.0), gamma)
    linear = np.minimum(linear, np.percentile(linear, 98.0))  # specular spots are not walls at the lens
    relative = 1.0 / np.sqrt(linear + 1e-4)
    return (relative * (median_mm / float(np.median(relative)))).astype(np.float32)
