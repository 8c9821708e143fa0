"""Real-appearance artefacts applied to a rendered frame: what a clinical bronchoscope adds to the scene.

The renderer gives a clean, perfectly focused view of wet mucosa. Real video
also has soft focus, motion smear, a colour cast and low contrast from the
processor's settings, specular flecks on wet walls, bubbles and mucus strands
on the lens or in the lumen, a fluid pool at the bottom, sensor noise and
compression. :func:`random_artefacts` draws which of these a sequence shows
and how strong; :class:`Artefacts` adds them to frames.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

REFERENCE_WIDTH_PX = 256  # the sizes below are for this width
MAX_KERNEL_PX = 11  # cv2.filter2D switches to a far slower DFT above 11x11
FLECK_CELL_PX = 8  # flecks are placed on a grid of cells this big, weighted by brightness


@dataclasses.dataclass(frozen=True)
class ArtefactParams:
    """Which artefacts one sequence shows and how strong; zero or one means off.

    Sizes are given for a 256-px-wide image and scale with the width.
    """

    seed: int = 0  # the layout of bubbles, mucus and fluid, and the noise texture
    defocus_px: float = 0.0  # radius of the defocus disc
    shutter: float = 0.0  # fraction of the frame interval the shutter is open: smear along the motion
    shake_px: float = 0.0  # largest extra smear in a random direction, per frame
    gain_bgr: tuple[float, float, float] = (1.0, 1.0, 1.0)
    offset_bgr: tuple[float, float, float] = (0.0, 0.0, 0.0)  # black lift, fraction of full scale
    gamma_bgr: tuple[float, float, float] = (1.0, 1.0, 1.0)
    flecks: float = 0.0  # mean number of specular flecks per frame
    bubbles: int = 0
    mucus: int = 0  # strands
    fluid: float = 0.0  # height of the fluid pool, fraction of the image height
    noise_levels: float = 0.0  # sensor noise sigma, in 8-bit levels
    jpeg_quality: int = 0  # 0: no compression

    @property
    def colour_is_identity(self) -> bool:
        return (
            self.gain_bgr == (1.0, 1.0, 1.0)
            and self.offset_bgr == (0.0,) * 3
            and self.gamma_bgr == (1.0,) * 3
        )


def random_artefacts(rng: np.random.Generator) -> ArtefactParams:
    """Draw a sequence's artefacts (each with a probability) and how strong. Every value is drawn
    whether its effect is on or not, so that changing one probability leaves the others' draws, and
    so the other effects, as they were.
    """

    def chance(p: float) -> bool:
        return bool(rng.random() < p)

    seed = int(rng.integers(2**31))
    defocus = float(rng.uniform(0.6, 2.2)) if chance(0.4) else 0.0
    motion_on = chance(0.6)
    shutter, shake = float(rng.uniform(0.2, 0.8)), float(rng.uniform(0.0, 3.0))
    colour_on = chance(0.7)
    gain = rng.uniform(0.8, 1.15, 3)
    offset = rng.uniform(0.0, 0.06) + rng.uniform(0.0, 0.02, 3)
    gamma = rng.uniform(0.8, 1.25, 3)
    flecks = float(rng.uniform(3, 25)) if chance(0.6) else 0.0
    bubbles = int(rng.integers(1, 7)) if chance(0.25) else 0
    mucus = int(rng.integers(1, 4)) if chance(0.25) else 0
    fluid = float(rng.uniform(0.08, 0.25)) if chance(0.2) else 0.0
    noise = float(rng.uniform(1.0, 5.0)) if chance(0.6) else 0.0
    jpeg = int(rng.integers(35, 86)) if chance(0.5) else 0

    def triple(values: np.ndarray, identity: float) -> tuple[float, float, float]:
        return tuple(float(v) for v in values) if colour_on else (identity,) * 3

    return ArtefactParams(
        seed=seed,
        defocus_px=defocus,
        shutter=shutter if motion_on else 0.0,
        shake_px=shake if motion_on else 0.0,
        gain_bgr=triple(gain, 1.0),
        offset_bgr=triple(offset, 0.0),
        gamma_bgr=triple(gamma, 1.0),
        flecks=flecks,
        bubbles=bubbles,
        mucus=mucus,
        fluid=fluid,
        noise_levels=noise,
        jpeg_quality=jpeg,
    )


def image_motion_px(K: np.ndarray, T_prev: np.ndarray, T_cur: np.ndarray, depth_mm: float) -> np.ndarray:
    """How far the image centre's content moved since the previous frame, (dx, dy) in px.

    The point the optical axis meets at ``depth_mm`` now is projected into the
    previous camera; the difference is the smear a shutter open over the whole
    interval would leave. Rotation dominates it, as in a real scope.
    """
    point = T_cur @ np.array([0.0, 0.0, depth_mm, 1.0])
    p_prev = np.linalg.solve(T_prev, point)[:3]
    if p_prev[2] <= 1e-6:
        return np.zeros(2)
    before = (K @ p_prev)[:2] / p_prev[2]
    return K[:2, 2] - before


def disc_kernel(radius_px: float) -> np.ndarray:
    """A normalised, anti-aliased disc: the blur of an out-of-focus lens."""
    half = math.ceil(radius_px)
    u = np.arange(-half, half + 1, dtype=np.float32)
    distance = np.hypot(*np.meshgrid(u, u))
    disc = np.clip(radius_px + 0.5 - distance, 0.0, 1.0)
    return (disc / disc.sum()).astype(np.float32)


def line_kernel(vector_px: np.ndarray, size: int) -> np.ndarray:
    """A normalised segment through the kernel's centre, ``vector_px`` long: a linear smear."""
    kernel = np.zeros((size, size), np.float32)
    centre = size // 2
    n = max(2, math.ceil(2 * float(np.hypot(*vector_px))) + 1)
    for s in np.linspace(-0.5, 0.5, n):
        x, y = centre + s * vector_px[0], centre + s * vector_px[1]
        x0, y0 = math.floor(x), math.floor(y)
        fx, fy = x - x0, y - y0
        # Bilinear splat, so that a sub-pixel smear is still a smooth kernel.
        for dx, dy, w in (
            (0, 0, (1 - fx) * (1 - fy)),
            (1, 0, fx * (1 - fy)),
            (0, 1, (1 - fx) * fy),
            (1, 1, fx * fy),
        ):
            if 0 <= x0 + dx < size and 0 <= y0 + dy < size:
                kernel[y0 + dy, x0 + dx] += w
    return kernel / kernel.sum()


def colour_table(params: ArtefactParams) -> np.ndarray:
    """The processor's per-channel curve as a (256, 1, 3) cv2.LUT table: offset + gain * v ** gamma."""
    v = np.linspace(0.0, 1.0, 256)
    channels = [
        np.clip(o + g * v**gamma, 0.0, 1.0)
        for g, o, gamma in zip(params.gain_bgr, params.offset_bgr, params.gamma_bgr, strict=True)
    ]
    return np.rint(np.stack(channels, axis=-1) * 255).astype(np.uint8).reshape(256, 1, 3)


def _bezier(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, n: int = 32) -> np.ndarray:
    s = np.linspace(0, 1, n)[:, None]
    return (1 - s) ** 2 * p0 + 2 * (1 - s) * s * p1 + s**2 * p2


def contamination(params: ArtefactParams, width: int, height: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Bubbles, mucus strands and a fluid pool as one (multiply, add) pair of (H, W, 3) float32 layers.

    They stay put for the sequence, as a bubble or a strand stuck on the lens
    does. ``image * multiply + add`` composites them; None when there are none.
    """
    if params.bubbles == 0 and params.mucus == 0 and params.fluid <= 0:
        return None
    rng = np.random.default_rng([params.seed, 1])
    scale = width / REFERENCE_WIDTH_PX
    multiply = np.ones((height, width, 3), np.float32)
    add = np.zeros((height, width, 3), np.float32)
    shift = 4  # cv2 drawing with 4 fractional bits: sub-pixel circles and curves
    one = 1 << shift

    def composite(alpha: np.ndarray, colour_bgr: tuple[float, float, float]) -> None:
        nonlocal multiply, add
        a = alpha[..., None]
        multiply *= 1.0 - a
        add = add * (1.0 - a) + a * (np.asarray(colour_bgr, np.float32) * 255)

    if params.fluid > 0:
        # A darker, glossy pool: its surface a gentle curve, a bright meniscus, a few reflections.
        x = np.arange(width, dtype=np.float32)
        level = params.fluid * height
        bow = rng.uniform(-0.5, 0.5) * level * ((x - width / 2) / (width / 2)) ** 2
        wave = (
            rng.uniform(0.5, 2.0)
            * scale
            * np.sin(2 * np.pi * x / (width * rng.uniform(0.3, 0.8)) + rng.uniform(0, 6.3))
        )
        surface = height - level + bow + wave
        rows = np.arange(height, dtype=np.float32)[:, None]
        inside = 0.5 + 0.5 * np.tanh((rows - surface[None, :]) / (2.0 * scale))  # a soft edge, 1 px wide
        tint = np.array([0.55, 0.6, 0.7], np.float32) * rng.uniform(0.6, 1.0)  # BGR: fluid absorbs red least
        multiply *= 1.0 - inside[..., None] * (1.0 - tint)
        gloss = np.exp(-(((rows - surface[None, :] - 1.5 * scale) / (0.8 * scale)) ** 2)) * rng.uniform(
            0.3, 0.6
        )
        streaks = np.zeros((height, width), np.float32)
        for _ in range(int(rng.integers(2, 5))):
            cx, cy = rng.uniform(0.1, 0.9) * width, height - rng.uniform(0.15, 0.8) * level
            axes = (int(rng.uniform(10, 35) * scale * one), int(rng.uniform(1.0, 2.5) * scale * one))
            cv2.ellipse(
                streaks, (int(cx * one), int(cy * one)), axes, 0, 0, 360, 0.25, -1, cv2.LINE_AA, shift
            )
        streaks = cv2.GaussianBlur(streaks, (0, 0), 2.0 * scale) * inside  # soft reflections
        composite(np.clip(gloss + streaks, 0, 1), (0.95, 0.97, 1.0))

    if params.bubbles:
        # Bubbles cluster: small bright rings with a highlight, around one or two spots.
        alpha = np.zeros((height, width), np.uint8)
        clusters = rng.uniform(0.1, 0.9, (int(rng.integers(1, 3)), 2)) * (width, height)
        for _ in range(params.bubbles):
            centre = clusters[rng.integers(len(clusters))] + rng.normal(0, 12 * scale, 2)
            radius = rng.uniform(2.0, 8.0) * scale
            c = (int(centre[0] * one), int(centre[1] * one))
            thickness = max(1, round(0.25 * radius))
            cv2.circle(alpha, c, int(radius * one), int(rng.uniform(90, 170)), thickness, cv2.LINE_AA, shift)
            spot = (int((centre[0] - 0.4 * radius) * one), int((centre[1] - 0.4 * radius) * one))
            cv2.circle(alpha, spot, int(max(0.6, 0.2 * radius) * one), 200, -1, cv2.LINE_AA, shift)
        composite(alpha.astype(np.float32) / 255, (1.0, 1.0, 1.0))

    if params.mucus:
        # Thin, semi-transparent, pale strands that sag between two points.
        alpha = np.zeros((height, width), np.uint8)
        for _ in range(params.mucus):
            a, b = rng.uniform(0, 1, 2) * (width, height), rng.uniform(0, 1, 2) * (width, height)
            normal = np.array([a[1] - b[1], b[0] - a[0]]) * rng.uniform(-0.4, 0.4)
            curve = _bezier(a, (a + b) / 2 + normal, b)
            thickness = max(1, round(rng.uniform(0.8, 2.0) * scale))
            cv2.polylines(
                alpha, [np.rint(curve * one).astype(np.int32)], False, int(rng.uniform(70, 140)), thickness,
                cv2.LINE_AA, shift,
            )  # fmt: skip
        alpha = cv2.GaussianBlur(alpha, (3, 3), 0)
        composite(alpha.astype(np.float32) / 255, (0.78, 0.92, 0.96))
    return multiply, add


class Artefacts:
    """One sequence's artefacts at one image size: :meth:`apply` adds them to a frame.

    It precomputes what stays fixed for the sequence (the contamination's layout, the defocus disc,
    the noise texture, the colour table).
    """

    def __init__(self, params: ArtefactParams, width: int, height: int) -> None:
        self.params = params
        self.width, self.height = width, height
        self.scale = width / REFERENCE_WIDTH_PX
        self._layers = contamination(params, width, height)
        self._disc = disc_kernel(params.defocus_px * self.scale) if params.defocus_px > 0 else None
        self._lut = None if params.colour_is_identity else colour_table(params)
        self._noise = None
        if params.noise_levels > 0:
            # One texture twice the frame, read at a random offset per frame: a fresh draw of
            # 3 x H x W normals would cost more than every other effect together.
            rng = np.random.default_rng([params.seed, 2])
            self._noise = (
                rng.standard_normal((2 * height, 2 * width, 3), dtype=np.float32) * params.noise_levels
            )

    def apply(
        self, image_bgr: np.ndarray, rng: np.random.Generator, motion_px: np.ndarray | None = None
    ) -> np.ndarray:
        """The frame with this sequence's artefacts; ``motion_px`` is :func:`image_motion_px`'s flow.

        The per-frame details (fleck positions, shake, noise offset) are drawn from the frame's seeded
        generator ``rng``. Order of application follows the light path: scene contamination, flecks,
        optics (defocus and motion blur in one kernel), sensor noise, the processor's colour curve, then
        compression.
        """
        p = self.params
        if image_bgr.shape[:2] != (self.height, self.width):
            raise ValueError(f"image {image_bgr.shape[:2]} is not {(self.height, self.width)}")
        out = image_bgr.astype(np.float32)
        if self._layers is not None:
            multiply, add = self._layers
            out = out * multiply + add
        if p.flecks > 0:
            self._flecks(out, image_bgr, rng)
        kernel = self._blur_kernel(rng, motion_px)
        if kernel is not None:
            out = cv2.filter2D(out, -1, kernel, borderType=cv2.BORDER_REFLECT)
        if self._noise is not None:
            oy, ox = (int(v) for v in rng.integers(0, (self.height, self.width)))
            out += self._noise[oy : oy + self.height, ox : ox + self.width]
        np.clip(out, 0, 255, out=out)
        result = (out + 0.5).astype(np.uint8)
        if self._lut is not None:
            result = cv2.LUT(result, self._lut)
        if p.jpeg_quality > 0:
            ok, data = cv2.imencode(".jpg", result, [cv2.IMWRITE_JPEG_QUALITY, p.jpeg_quality])
            result = cv2.imdecode(data, cv2.IMREAD_COLOR)
        return result

    def _flecks(self, out: np.ndarray, image_bgr: np.ndarray, rng: np.random.Generator) -> None:
        """Small saturated highlights where the wall is bright: close to the light and facing it."""
        gw, gh = max(1, self.width // FLECK_CELL_PX), max(1, self.height // FLECK_CELL_PX)
        luminance = cv2.resize(image_bgr, (gw, gh), interpolation=cv2.INTER_AREA).mean(axis=2) / 255.0
        weight = luminance.ravel() ** 4 + 1e-6
        n = int(rng.poisson(self.params.flecks))
        if n == 0:
            return
        cells = rng.choice(weight.size, n, p=weight / weight.sum())
        where = (np.column_stack([cells % gw, cells // gw]) + rng.random((n, 2))) * (
            self.width / gw,
            self.height / gh,
        )
        radii = rng.uniform(0.5, 1.8, n) * self.scale
        shift = 4  # sub-pixel centres and radii
        one = 1 << shift
        for (x, y), r in zip(where, radii, strict=True):
            # Over-white, so that blur spreads a fleck without dimming it below saturation.
            cv2.circle(out, (int(x * one), int(y * one)), int(r * one), (380.0,) * 3, -1, cv2.LINE_8, shift)

    def _blur_kernel(self, rng: np.random.Generator, motion_px: np.ndarray | None) -> np.ndarray | None:
        """Defocus and this frame's smear (motion while the shutter is open, plus shake) as one kernel."""
        p = self.params
        angle, amount = rng.uniform(0, 2 * np.pi), rng.random()  # drawn every frame: a stable stream
        smear = np.zeros(2)
        if p.shutter > 0 and motion_px is not None:
            smear = np.asarray(motion_px, dtype=np.float64) * p.shutter
        smear = smear + p.shake_px * self.scale * amount * np.array([np.cos(angle), np.sin(angle)])
        disc_half = 0 if self._disc is None else len(self._disc) // 2
        longest = MAX_KERNEL_PX - 1 - 2 * disc_half  # keep the combined kernel within 11 px
        length = float(np.hypot(*smear))
        if length > longest:
            smear *= longest / length
            length = longest
        if length < 0.75:
            return self._disc
        size = 2 * math.ceil(length / 2) + 1 + 2 * disc_half
        kernel = line_kernel(smear, size)
        if self._disc is not None:
            kernel = cv2.filter2D(kernel, -1, self._disc, borderType=cv2.BORDER_CONSTANT)
            kernel /= kernel.sum()
        return kernel


def apply_artefacts(
    image_bgr: np.ndarray,
    params: ArtefactParams,
    rng: np.random.Generator,
    motion_px: np.ndarray | None = None,
) -> np.ndarray:
    """One frame through :class:`Artefacts` built on the spot (a sequence should keep one instead)."""
    h, w = image_bgr.shape[:2]
    return Artefacts(params, w, h).apply(image_bgr, rng, motion_px)
