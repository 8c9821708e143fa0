"""Pinhole intrinsics in pixels, OpenCV convention (x right, y down, z forward)."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np

from shared.errors import ConfigError

log = logging.getLogger(__name__)

# A bronchoscope sees about 120 degrees diagonally; 480x480 with fx of about
# 450 px is typical, which is this ratio of focal length to width.
DEFAULT_FX_PER_WIDTH = 450.0 / 480.0


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = ()  # OpenCV distortion coefficients k1 k2 p1 p2 [k3]

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    @classmethod
    def default_for(cls, width: int, height: int) -> Intrinsics:
        f = DEFAULT_FX_PER_WIDTH * width
        return cls(width, height, f, f, (width - 1) / 2, (height - 1) / 2)

    def scaled_to(self, width: int, height: int) -> Intrinsics:
        sx, sy = width / self.width, height / self.height
        return dataclasses.replace(
            self,
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def to_json(self) -> dict:
        return dataclasses.asdict(self) | {"dist": list(self.dist)}

    @classmethod
    def from_json(cls, data: dict) -> Intrinsics:
        try:
            if "K" in data:
                K = np.asarray(data["K"], dtype=np.float64)
                return cls(
                    int(data["width"]),
                    int(data["height"]),
                    K[0, 0],
                    K[1, 1],
                    K[0, 2],
                    K[1, 2],
                    tuple(data.get("dist", ())),
                )
            return cls(
                int(data["width"]),
                int(data["height"]),
                float(data["fx"]),
                float(data["fy"]),
                float(data["cx"]),
                float(data["cy"]),
                tuple(float(d) for d in data.get("dist", ())),
            )
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise ConfigError(f"intrinsics: expected width, height and fx/fy/cx/cy or K: {exc}") from None

    @classmethod
    def load(cls, path: str | Path) -> Intrinsics:
        path = Path(path)
        try:
            return cls.from_json(json.loads(path.read_text()))
        except FileNotFoundError:
            raise ConfigError(f"intrinsics file not found: {path}") from None
        except json.JSONDecodeError as exc:
            raise ConfigError(f"intrinsics file {path} is not JSON: {exc}") from None


def parse_size(text: str) -> tuple[int, int]:
    """``"256x256"`` -> (256, 256); a ConfigError for anything else."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"size {text!r}: expected WxH, e.g. 256x256") from None
    if not (16 <= width <= 4096 and 16 <= height <= 4096):
        raise ConfigError(f"size {text!r}: each side must be 16 to 4096 px")
    return width, height


def resolve_intrinsics(path: str | None, width: int, height: int) -> Intrinsics:
    """The calibration in ``path`` scaled to the image size, or a typical bronchoscope guess."""
    if path:
        intr = Intrinsics.load(path)
        return intr if (intr.width, intr.height) == (width, height) else intr.scaled_to(width, height)
    log.warning("no --intrinsics given: assuming fx = fy = %.3f * width, centred", DEFAULT_FX_PER_WIDTH)
    return Intrinsics.default_for(width, height)
