"""Synthetic video-processor frames: a textured scene with a dark lumen, inside a circle or an
octagon on noisy black, with a line of burnt-in text beside it (for the field-of-view tests)."""

from __future__ import annotations

import cv2
import numpy as np


def octagon(cx: float, cy: float, r: float, cut: float = 0.3) -> np.ndarray:
    c = r * cut * 2
    return np.array(
        [
            [cx - r + c, cy - r],
            [cx + r - c, cy - r],
            [cx + r, cy - r + c],
            [cx + r, cy + r - c],
            [cx + r - c, cy + r],
            [cx - r + c, cy + r],
            [cx - r, cy + r - c],
            [cx - r, cy - r + c],
        ]
    )


def layout_mask(size, shape, cx, cy, r) -> np.ndarray:
    w, h = size
    mask = np.zeros((h, w), np.uint8)
    if shape == "circle":
        cv2.circle(mask, (int(round(cx)), int(round(cy))), int(round(r)), 255, -1, lineType=cv2.LINE_8)
    else:
        cv2.fillPoly(mask, [np.round(octagon(cx, cy, r)).astype(np.int32)], 255)
    return mask


def scene(h: int, w: int, rng: np.random.Generator, lumen_xy=None, lumen_r=0) -> np.ndarray:
    """A wall-like texture (smooth noise, 70-220 grey) with a dark lumen."""
    small = rng.uniform(70, 220, (max(4, h // 24), max(4, w // 24), 3)).astype(np.float32)
    image = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    if lumen_xy is not None:
        cv2.circle(image, (int(lumen_xy[0]), int(lumen_xy[1])), int(lumen_r), (3, 3, 3), -1)
    return np.clip(image, 0, 255).astype(np.uint8)


def processor_frames(size, shape, cx, cy, r, n=8, seed=0, static_lumen_at_edge=False, text=True):
    rng = np.random.default_rng(seed)
    w, h = size
    mask = layout_mask(size, shape, cx, cy, r)
    frames = []
    for i in range(n):
        if static_lumen_at_edge:  # a lumen that never moves, touching the left edge of the view
            lumen, lr = (cx - r + r * 0.15, cy), r * 0.3
        else:
            a = 2 * np.pi * i / n
            lumen, lr = (cx + 0.5 * r * np.cos(a), cy + 0.5 * r * np.sin(a)), r * 0.3
        frame = scene(h, w, rng, lumen, lr)
        frame[mask == 0] = rng.integers(0, 6, (int((mask == 0).sum()), 3))  # a noisy black
        if text:
            x_text = int(min(w - 200, cx + r + 12))
            cv2.putText(
                frame, f"ID 0042 12:00:{i:02d}", (x_text, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255,) * 3, 1
            )
        frames.append(frame)
    return frames, mask
