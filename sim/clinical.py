"""The video processor's frame: the endoscope image as a clinical capture shows it.

Real bronchoscope video reaches the PC through a video processor: a 720x576
(PAL), 720x480 (NTSC) or 1920x1080 frame with the endoscope's image inside a
circular or octagonal field of view on black, often off-centre to leave room
for burnt-in text (patient ID, date, a clock, settings), and sometimes
interlaced. :class:`ClinicalLayout` is one such layout; :class:`ClinicalProcessor` composes frames in one.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np

from shared.camera import Intrinsics
from shared.errors import ConfigError

FRAME_SIZES: tuple[tuple[int, int], ...] = ((720, 576), (720, 480), (1920, 1080))  # PAL, NTSC, HD
FRAME_SIZE_WEIGHTS = (0.45, 0.2, 0.35)
SHAPES = ("circle", "octagon")
FONT = cv2.FONT_HERSHEY_SIMPLEX
CLOCK = "clock"  # the text box label of the clock line
EDGE_MARGIN_PX = 4  # text keeps this far from the frame's border
TEXT_GAP_PX = 3  # and this far from the field of view and from other text


@dataclasses.dataclass(frozen=True)
class ClinicalLayout:
    """One processor layout: the frame, the field of view inside it, the burnt-in text, the black.

    Where the field of view lies, how the sim image maps into it (boxes, points and intrinsics
    transform with it), and how a frame is drawn. Interlacing needs the previous frame, so the
    stateful part lives in :class:`ClinicalProcessor`.

    Coordinates: ``centre_xy`` and ``radius_px`` are in pixel-edge units (pixel i
    covers [i, i + 1)), so the field of view's bounding square is exactly the
    pixels [cx - r, cx + r) x [cy - r, cy + r). Points and intrinsics use OpenCV's
    pixel-centre convention; boxes are (x1, y1, x2, y2) pixel edges with x2, y2
    exclusive, as sim.lumens writes them.
    """

    frame_size: tuple[int, int]  # (width, height) of the processor frame, px
    shape: str  # "circle" or "octagon"
    centre_xy: tuple[int, int]  # the field of view's centre, pixel-edge units
    radius_px: int  # half the side of its bounding square
    text_lines: tuple[str, ...] = ()  # static lines; the clock is drawn too, from the frame's time
    interlaced: bool = False
    source_size: tuple[int, int] = (256, 256)  # (width, height) of the sim image it takes
    octagon_cut: float = 0.3  # corner cut along each side, fraction of the side
    black_level: int = 0  # the processor's black, 8-bit
    black_noise: float = 0.0  # sigma of the noise on it, 8-bit levels
    bezel_px: int = 0  # a thin grey ring around the field of view (0: none)
    bezel_grey: int = 60
    text_scale: float = 0.45  # cv2.putText's font scale
    text_grey: int = 235
    clock_start_s: float = 9 * 3600.0  # the clock's time of day at t = 0 (whole seconds: it ticks on t's)
    noise_seed: int = 0

    def __post_init__(self) -> None:
        w, h = self.frame_size
        x, y, side, _ = self.fov_bbox_xywh
        if self.shape not in SHAPES:
            raise ConfigError(f"clinical layout: shape {self.shape!r} is not one of {', '.join(SHAPES)}")
        if self.radius_px < 4 or min(self.source_size) < 1:
            raise ConfigError("clinical layout: the field of view and the source need a size")
        b = self.bezel_px
        if x - b < 0 or y - b < 0 or x + side + b > w or y + side + b > h:
            raise ConfigError(
                f"clinical layout: the field of view {self.fov_bbox_xywh} leaves the {w}x{h} frame"
            )
        if not 0.0 <= self.octagon_cut < 0.5:
            raise ConfigError(f"clinical layout: octagon cut {self.octagon_cut} must be in [0, 0.5)")

    # -- drawing one ----------------------------------------------------------------------------------

    @classmethod
    def random(
        cls,
        rng: np.random.Generator,
        frame_size: tuple[int, int] | None = None,
        source_size: tuple[int, int] = (256, 256),
    ) -> ClinicalLayout:
        """A plausible processor layout; ``frame_size`` forces the frame (else PAL, NTSC or HD)."""
        if frame_size is None:
            frame_size = FRAME_SIZES[int(rng.choice(len(FRAME_SIZES), p=FRAME_SIZE_WEIGHTS))]
        w, h = (int(v) for v in frame_size)
        shape = SHAPES[int(rng.random() < 0.45)]
        bezel = int(rng.integers(1, 4)) if rng.random() < 0.5 else 0
        margin = bezel + 2
        radius = min(round(rng.uniform(0.35, 0.48) * h), (min(w, h) - 2 * margin) // 2)
        if radius < 8:
            raise ConfigError(f"clinical frame {w}x{h} is too small for a field of view")
        lo_x, hi_x = radius + margin, w - radius - margin
        lo_y, hi_y = radius + margin, h - radius - margin
        placement = rng.random()
        if placement < 0.55:  # to the left, the text panel on the right: the commonest layout
            cx = lo_x + (hi_x - lo_x) * rng.uniform(0.0, 0.2)
        elif placement < 0.8:  # centred
            cx = (lo_x + hi_x) / 2 + (hi_x - lo_x) * rng.uniform(-0.05, 0.05)
        else:
            cx = rng.uniform(lo_x, hi_x)
        cy = (lo_y + hi_y) / 2 + (hi_y - lo_y) * rng.uniform(-0.25, 0.25)
        sd = h < 720
        return cls(
            frame_size=(w, h),
            shape=shape,
            centre_xy=(round(cx), round(cy)),
            radius_px=int(radius),
            text_lines=_random_text(rng),
            interlaced=bool(rng.random() < (0.35 if sd else 0.1)),
            source_size=(int(source_size[0]), int(source_size[1])),
            octagon_cut=float(rng.uniform(0.25, 0.35)),
            black_level=int(rng.integers(0, 13)),
            black_noise=float(rng.uniform(0.0, 2.0)),
            bezel_px=bezel,
            bezel_grey=int(rng.integers(30, 111)),
            text_scale=float(h / 576 * 0.45 * rng.uniform(0.85, 1.15)),
            text_grey=int(rng.integers(200, 256)),
            clock_start_s=float(rng.integers(7 * 3600, 18 * 3600)),
            noise_seed=int(rng.integers(2**31)),
        )

    # -- the field of view ----------------------------------------------------------------------------

    @property
    def fov_bbox_xywh(self) -> tuple[int, int, int, int]:
        """The field of view's bounding box: the region the endoscope image fills (bezel excluded)."""
        r = self.radius_px
        return (self.centre_xy[0] - r, self.centre_xy[1] - r, 2 * r, 2 * r)

    @functools.cached_property
    def _square_mask(self) -> np.ndarray:
        """(2r, 2r) bool: which pixels of the bounding square the field of view covers."""
        r = self.radius_px
        d = np.arange(2 * r, dtype=np.float64) + 0.5 - r  # pixel centres relative to the centre
        dx, dy = np.abs(d)[None, :], np.abs(d)[:, None]
        if self.shape == "circle":
            return dx**2 + dy**2 <= r * r
        # A square with its corners cut at 45 degrees, octagon_cut of the side along each edge.
        return dx + dy <= 2 * r * (1.0 - self.octagon_cut)

    def fov_mask(self) -> np.ndarray:
        """(H, W) uint8, 255 inside the field of view."""
        w, h = self.frame_size
        x, y, side, _ = self.fov_bbox_xywh
        mask = np.zeros((h, w), np.uint8)
        mask[y : y + side, x : x + side][self._square_mask] = 255
        return mask

    @functools.cached_property
    def _bezel(self) -> tuple[tuple[slice, slice], np.ndarray] | None:
        """The grey ring just outside the field of view, as (region, bool mask of it) or None."""
        if self.bezel_px <= 0:
            return None
        b = self.bezel_px
        x, y, side, _ = self.fov_bbox_xywh
        padded = np.pad(self._square_mask.astype(np.uint8), b)
        grown = cv2.dilate(padded, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * b + 1, 2 * b + 1)))
        region = (slice(y - b, y + side + b), slice(x - b, x + side + b))
        return region, (grown > 0) & (padded == 0)

    # -- mapping the sim image into it ----------------------------------------------------------------

    @property
    def scale_xy(self) -> tuple[float, float]:
        """Processor px per sim px, along x and y."""
        side = 2 * self.radius_px
        return side / self.source_size[0], side / self.source_size[1]

    def transform_points(self, points_xy: np.ndarray) -> np.ndarray:
        """Sim pixel coordinates (N, 2), pixel centres, to the processor frame's."""
        points = np.asarray(points_xy, dtype=np.float64)
        x, y, _, _ = self.fov_bbox_xywh
        sx, sy = self.scale_xy
        return np.stack([x + (points[..., 0] + 0.5) * sx - 0.5, y + (points[..., 1] + 0.5) * sy - 0.5], -1)

    def transform_box(self, xyxy: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        """A sim box (x1, y1, x2, y2) in pixel edges to the processor frame's pixel edges."""
        x, y, _, _ = self.fov_bbox_xywh
        sx, sy = self.scale_xy
        x1, y1, x2, y2 = (float(v) for v in xyxy)
        return (x + x1 * sx, y + y1 * sy, x + x2 * sx, y + y2 * sy)

    def intrinsics(self, sim: Intrinsics) -> Intrinsics:
        """The sim camera's intrinsics in the processor frame: focal lengths scaled, centre moved.

        Distortion applies to normalised coordinates, so its coefficients (and
        the lens model) carry over unchanged.
        """
        if (sim.width, sim.height) != self.source_size:
            raise ValueError(f"intrinsics are {sim.width}x{sim.height}, the layout takes {self.source_size}")
        sx, sy = self.scale_xy
        cx, cy = self.transform_points(np.array([sim.cx, sim.cy]))
        w, h = self.frame_size
        return dataclasses.replace(
            sim, width=w, height=h, fx=sim.fx * sx, fy=sim.fy * sy, cx=float(cx), cy=float(cy)
        )

    def place(self, image: np.ndarray, interpolation: int | None = None, fill: float = 0) -> np.ndarray:
        """A sim-sized array scaled into the field of view, ``fill`` everywhere else.

        For ground-truth maps pass cv2.INTER_NEAREST (a depth or label never
        blends across an edge); the default suits images.
        """
        self._check_source(image)
        side = 2 * self.radius_px
        if interpolation is None:
            interpolation = cv2.INTER_AREA if side < self.source_size[0] else cv2.INTER_LINEAR
        scaled = cv2.resize(image, (side, side), interpolation=interpolation)
        w, h = self.frame_size
        out = np.full((h, w) + image.shape[2:], fill, dtype=image.dtype)
        x, y, _, _ = self.fov_bbox_xywh
        mask = self._square_mask if image.ndim == 2 else self._square_mask[..., None]
        np.copyto(out[y : y + side, x : x + side], scaled, where=mask)
        return out

    def _check_source(self, image: np.ndarray) -> None:
        if image.shape[1::-1] != self.source_size:
            raise ValueError(
                f"image is {image.shape[1]}x{image.shape[0]}, the layout takes {self.source_size}"
            )

    # -- the burnt-in text ----------------------------------------------------------------------------

    def clock_text(self, t_s: float) -> str:
        seconds = int(np.floor(self.clock_start_s + t_s)) % 86400
        return f"{seconds // 3600:02d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"

    @property
    def _thickness(self) -> int:
        return 1 if self.text_scale < 0.7 else 2

    @functools.cached_property
    def _text_layout(self) -> tuple[tuple[str, int, int, int, int, float], ...]:
        """Where each line goes: (text or CLOCK, x, y top, w, h, scale), outside the field of view.

        Each line goes in the free place nearest a column beside the field of
        view (on the side with more room): static lines from the top down, the
        clock from the bottom up. If a line fits nowhere, every line shrinks and
        the placement starts again; a line that fits at no size is left out.
        """
        scale = self.text_scale
        while True:
            placed = self._place_text(scale)
            if len(placed) == len(self.text_lines) + 1 or scale < 0.25:
                return placed
            scale *= 0.85

    def _place_text(self, scale: float) -> tuple[tuple[str, int, int, int, int, float], ...]:
        w, h = self.frame_size
        x0, y0, side, _ = self.fov_bbox_xywh
        pad = self.bezel_px + TEXT_GAP_PX
        grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * pad + 1, 2 * pad + 1))
        keep_out = cv2.dilate((self.fov_mask() > 0).astype(np.uint8), grow)
        right = w - (x0 + side) >= x0
        step = max(2, h // 270)
        lines = [(t, t) for t in self.text_lines] + [(CLOCK, "00:00:00")]
        placed = []
        for label, sample in lines:
            tw, th = _text_size(sample if label != CLOCK else None, scale, self._thickness)
            if tw + 2 * EDGE_MARGIN_PX > w or th + 2 * EDGE_MARGIN_PX > h:
                continue
            integral = cv2.integral(keep_out)
            xs = np.arange(EDGE_MARGIN_PX, w - EDGE_MARGIN_PX - tw + 1, step)
            ys = np.arange(EDGE_MARGIN_PX, h - EDGE_MARGIN_PX - th + 1, step)
            X, Y = xs[None, :], ys[:, None]
            busy = integral[Y + th, X + tw] - integral[Y, X + tw] - integral[Y + th, X] + integral[Y, X]
            if not (busy == 0).any():
                continue
            column = min(x0 + side + pad + 0.03 * w, w - EDGE_MARGIN_PX - tw) if right else EDGE_MARGIN_PX
            # A column first (as a processor's text panel), then rows: top down, the clock bottom up.
            rows = Y if label != CLOCK else h - (Y + th)
            key = np.where(busy == 0, np.abs(X - column) * 4.0 * h + rows, np.inf)
            i, j = np.unravel_index(int(np.argmin(key)), key.shape)
            x, y = int(xs[j]), int(ys[i])
            placed.append((label, x, y, tw, th, scale))
            gap = max(TEXT_GAP_PX, th // 2)
            keep_out[max(0, y - gap) : y + th + gap, max(0, x - gap) : x + tw + gap] = 1
        return tuple(placed)

    def text_boxes(self) -> list[tuple[str, tuple[int, int, int, int]]]:
        """Each burnt-in line's box (x, y, w, h), the clock's labelled CLOCK: where text may appear."""
        return [(label, (x, y, tw, th)) for label, x, y, tw, th, _ in self._text_layout]

    def _draw_text(self, frame: np.ndarray, t_s: float) -> None:
        grey = (self.text_grey,) * 3
        for label, x, y, _, th, scale in self._text_layout:
            text = self.clock_text(t_s) if label == CLOCK else label
            baseline = cv2.getTextSize(text, FONT, scale, self._thickness)[1]
            cv2.putText(frame, text, (x, y + th - baseline), FONT, scale, grey, self._thickness, cv2.LINE_AA)

    # -- one frame ------------------------------------------------------------------------------------

    @functools.cached_property
    def _background(self) -> np.ndarray:
        """The processor's black with its noise, a little larger than the frame, read at an offset."""
        w, h = self.frame_size
        rng = np.random.default_rng([self.noise_seed, 1])
        noise = rng.standard_normal((h + 32, w + 32), dtype=np.float32) * self.black_noise
        return np.clip(np.rint(self.black_level + noise), 0, 255).astype(np.uint8)

    def progressive(self, image_bgr: np.ndarray, t_s: float) -> np.ndarray:
        """One full processor frame (both fields from this instant) showing ``image_bgr`` at time ``t_s``."""
        self._check_source(image_bgr)
        w, h = self.frame_size
        rng = np.random.default_rng([self.noise_seed, int(np.floor(t_s * 1000))])
        oy, ox = (int(v) for v in rng.integers(0, 33, 2))
        frame = cv2.cvtColor(self._background[oy : oy + h, ox : ox + w], cv2.COLOR_GRAY2BGR)
        if self._bezel is not None:
            region, ring = self._bezel
            frame[region][ring] = self.bezel_grey
        side = 2 * self.radius_px
        interpolation = cv2.INTER_AREA if side < self.source_size[0] else cv2.INTER_LINEAR
        scaled = cv2.resize(image_bgr, (side, side), interpolation=interpolation)
        x, y, _, _ = self.fov_bbox_xywh
        np.copyto(frame[y : y + side, x : x + side], scaled, where=self._square_mask[..., None])
        self._draw_text(frame, t_s)
        return frame

    def processor(self) -> ClinicalProcessor:
        return ClinicalProcessor(self)

    # -- on disk --------------------------------------------------------------------------------------

    def to_json(self) -> dict:
        fields = dataclasses.asdict(self)
        return fields | {
            "frame_size": list(self.frame_size),
            "centre_xy": list(self.centre_xy),
            "source_size": list(self.source_size),
            "text_lines": list(self.text_lines),
            "fov_bbox_xywh": list(self.fov_bbox_xywh),
            "text_boxes": [{"text": label, "xywh": list(box)} for label, box in self.text_boxes()],
        }

    @classmethod
    def from_json(cls, data: dict) -> ClinicalLayout:
        names = {f.name for f in dataclasses.fields(cls)}
        try:
            fields = {k: v for k, v in data.items() if k in names}
            for key in ("frame_size", "centre_xy", "source_size", "text_lines"):
                if key in fields:
                    fields[key] = tuple(fields[key])
            return cls(**fields)
        except TypeError as exc:
            raise ConfigError(f"clinical layout: {exc}") from None


class ClinicalProcessor:
    """A layout in use: :meth:`compose` remembers the previous frame, which interlacing needs."""

    def __init__(self, layout: ClinicalLayout) -> None:
        self.layout = layout
        self._previous: np.ndarray | None = None

    def reset(self) -> None:
        """A new sequence: the next frame has no previous field."""
        self._previous = None

    def compose(self, image_bgr: np.ndarray, t_s: float) -> np.ndarray:
        """The processor frame for ``image_bgr`` at ``t_s``: even rows from now and, when interlaced,
        odd rows from the previous call's frame, as a capture of a moving scene shows them."""
        frame = self.layout.progressive(image_bgr, t_s)
        previous, self._previous = self._previous, frame
        if not self.layout.interlaced or previous is None:
            return frame
        return interlace(frame, previous)


def interlace(current: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """Two fields woven into one frame: even rows from ``current``, odd rows from ``previous``."""
    out = current.copy()
    out[1::2] = previous[1::2]
    return out


def _text_size(text: str | None, scale: float, thickness: int) -> tuple[int, int]:
    """(w, h) of a line's box, descenders included; None sizes a clock, whose digits vary."""
    samples = [text] if text is not None else [f"{d}{d}:{d}{d}:{d}{d}" for d in "0123456789"]
    sizes = [cv2.getTextSize(s, FONT, scale, thickness) for s in samples]
    width = max(size[0][0] for size in sizes)
    height = max(size[0][1] + size[1] for size in sizes)
    return width + 2, height + 2


def _random_text(rng: np.random.Generator) -> tuple[str, ...]:
    """Burnt-in lines as processors show them: an ID, age and sex, the date, a few settings."""
    day, month, year = int(rng.integers(1, 29)), int(rng.integers(1, 13)), int(rng.integers(2015, 2026))
    pool = [
        f"ID:{int(rng.integers(10**7, 10**8))}",
        f"{'MF'[int(rng.integers(2))]} {int(rng.integers(25, 90))}Y",
        f"{day:02d}/{month:02d}/{year}",
        f"Fr {rng.choice(['0.8', '1.0', '1.2', '1.5'])}  Eh A{int(rng.integers(1, 9))}",
        f"Ct:{rng.choice(['N', 'H', 'L'])}  Enh:{rng.choice(['A', 'B'])}{int(rng.integers(1, 9))}",
        f"IRIS:{rng.choice(['AUTO', 'PEAK', 'AVE'])}",
        f"AGC:{rng.choice(['ON', 'OFF'])}",
        f"Zoom x{rng.choice(['1.0', '1.2', '1.5'])}",
    ]
    # The ID always; the rest a random handful, in their usual order.
    keep = [0] + sorted(
        int(i) for i in rng.choice(np.arange(1, len(pool)), int(rng.integers(2, 5)), replace=False)
    )
    return tuple(pool[i] for i in keep)
