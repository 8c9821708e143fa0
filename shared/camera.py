"""Camera intrinsics in pixels, OpenCV convention (x right, y down, z forward).

``K`` is always the pinhole matrix; ``dist`` and ``model`` say how the lens bends rays away from it:
``"pinhole"`` is OpenCV's radial-tangential model (``cv2.calibrateCamera``: k1 k2 p1 p2 [k3 ...]),
``"fisheye"`` OpenCV's equidistant fisheye model (``cv2.fisheye``: k1 k2 k3 k4).
"""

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

# The lens models ``Intrinsics.model`` may name, and how many coefficients each takes.
LENS_MODELS = ("pinhole", "fisheye")
FISHEYE_COEFFICIENTS = 4


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = ()  # OpenCV distortion coefficients of ``model``
    model: str = "pinhole"  # "pinhole": k1 k2 p1 p2 [k3 ...]; "fisheye": k1 k2 k3 k4

    def __post_init__(self) -> None:
        if self.model not in LENS_MODELS:
            raise ConfigError(f"intrinsics: model {self.model!r} is not one of {', '.join(LENS_MODELS)}")
        if self.model == "fisheye" and len(self.dist) not in (0, FISHEYE_COEFFICIENTS):
            raise ConfigError(
                f"intrinsics: the fisheye model takes 4 coefficients k1..k4, not {len(self.dist)}"
            )

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    @classmethod
    def default_for(cls, width: int, height: int) -> Intrinsics:
        f = DEFAULT_FX_PER_WIDTH * width
        return cls(width, height, f, f, (width - 1) / 2, (height - 1) / 2)

    def scaled_to(self, width: int, height: int) -> Intrinsics:
        # Both lens models apply their coefficients to normalised coordinates ((u - cx) / fx, ...),
        # so a resize changes K only: dist and model carry over unchanged.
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
                    _model(data),
                )
            return cls(
                int(data["width"]),
                int(data["height"]),
                float(data["fx"]),
                float(data["fy"]),
                float(data["cx"]),
                float(data["cy"]),
                tuple(float(d) for d in data.get("dist", ())),
                _model(data),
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


def _model(data: dict) -> str:
    """The JSON's lens model; files written before the field existed are pinhole."""
    model = data.get("model", "pinhole")
    if model not in LENS_MODELS:
        raise ConfigError(f"intrinsics: model {model!r} is not one of {', '.join(LENS_MODELS)}")
    return model


def parse_size(text: str) -> tuple[int, int]:
    """``"256x256"`` -> (256, 256); a ConfigError for anything else."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"size {text!r}: expected WxH, e.g. 256x256") from None
    if not (16 <= width <= 4096 and 16 <= height <= 4096):
        raise ConfigError(f"size {text!r}: each side must be 16 to 4096 px")
    return width, height


def check_ray_stride(stride: int, width: int, height: int) -> None:
    """A renderer's ray stride (one ray per stride x stride pixels) must tile the image exactly."""
    if stride < 1 or width % stride or height % stride:
        raise ConfigError(f"ray stride {stride} must be >= 1 and divide the image size {width}x{height}")


def resolve_intrinsics(path: str | None, width: int, height: int) -> Intrinsics:
    """The calibration in ``path`` scaled to the image size, or a typical bronchoscope guess."""
    if path:
        intr = Intrinsics.load(path)
        return intr if (intr.width, intr.height) == (width, height) else intr.scaled_to(width, height)
    log.warning("no --intrinsics given: assuming fx = fy = %.3f * width, centred", DEFAULT_FX_PER_WIDTH)
    return Intrinsics.default_for(width, height)
