"""From a video processor's frame to the scope's image: crop, deinterlace, undistort, field of view, mask.

What a capture device delivers is not what the stages need; :class:`FramePrep` makes one into
the other, step by step.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import TYPE_CHECKING

import cv2
import numpy as np

from shared.camera import Intrinsics
from shared.errors import ConfigError
from shared.fov import LIT_ABOVE_BLACK as _LIT
from shared.fov import (
    MIN_AREA_SHARE,
    FieldOfView,
    OverlayFinder,
    black_level,
    detect_field_of_view,
    field_of_view_from_file,
    valid_mask,
)

if TYPE_CHECKING:
    from shared.calibration import Undistorter

log = logging.getLogger(__name__)

FOV_AUTO, FOV_NONE = "auto", "none"
DEINTERLACE_MODES = ("auto", "on", "off")
# Interlaced frames of a moving scene differ more between neighbouring rows (two fields) than
# between rows two apart (one field); a progressive image is the other way round.
COMB_RATIO = 1.15
# The black around the field of view is checked every this many frames; this share of it lit, on
# this many checks in a row, means the layout changed.
RECHECK_EVERY = 10
RELIT_SHARE = 0.05
RELIT_CHECKS = 3


@dataclasses.dataclass(frozen=True)
class FramePrepConfig:
    fov: str = FOV_NONE  # auto, none, or a mask file (image or JSON)
    roi_xywh: tuple[int, int, int, int] | None = None
    deinterlace: str = "off"  # auto, on or off
    warmup_frames: int = 8  # frames held to find the field of view from
    overlays: bool = True  # find and mask burnt-in graphics inside the field of view
    # The published view's valid pixels at most max_side squared (scaled down, K with it): a square
    # view max_side on a side, a circle's box about 1.13 times that. The networks run at 256 px, every
    # figure of the VO was measured on 256x256 px of scene, and its cost grows with the pixels. A
    # budget in pixels rather than in the box's side keeps the scene the VO sees: with the box at
    # 256 px a circle shows 21 % fewer pixels than the square frame, and the VO scored 1.18x the
    # plain frames' ATE on bench clinical's seeds 0-7, against 0.92x with the budget.
    max_side: int | None = 256

    def __post_init__(self) -> None:
        if self.deinterlace not in DEINTERLACE_MODES:
            raise ConfigError(f"--deinterlace {self.deinterlace!r}: one of {', '.join(DEINTERLACE_MODES)}")

    @property
    def is_identity(self) -> bool:
        return self.fov == FOV_NONE and self.roi_xywh is None and self.deinterlace == "off"


@dataclasses.dataclass(frozen=True)
class PreparedImage:
    image_bgr: np.ndarray
    intrinsics: Intrinsics
    roi_xywh: tuple[int, int, int, int] | None  # the crop, px of the frame as received; None: none
    mask: np.ndarray | None  # uint8, 255 valid; None: every pixel valid
    mask_version: int  # changes whenever the mask does (so a publisher encodes it once)
    unchanged: bool = False  # the image is the one captured, pixel for pixel (a JPEG may pass through)


def _lit_share(gray: np.ndarray) -> float:
    """The share of the frame lit above its black level (a black frame: next to none)."""
    small = gray[::4, ::4]
    return float((small > black_level(gray) + _LIT).mean())


def deinterlace_fields(image: np.ndarray) -> np.ndarray:
    """One field kept (the even rows), the other's rows interpolated from it: no combing, half the
    vertical detail, no frame delay."""
    out = image.copy()
    out[1:-1:2] = ((image[0:-2:2].astype(np.uint16) + image[2::2]) // 2).astype(image.dtype)
    if image.shape[0] % 2 == 0:
        out[-1] = image[-2]
    return out


def comb_ratio(gray: np.ndarray) -> float:
    """Mean difference of neighbouring rows over that of rows two apart (> 1: combed)."""
    g = gray.astype(np.float32)
    d1 = float(np.abs(g[1:] - g[:-1]).mean())
    d2 = float(np.abs(g[2:] - g[:-2]).mean())
    return d1 / d2 if d2 > 1e-6 else 1.0


class FramePrep:
    """``update(image_bgr, intrinsics, token) -> [(token, PreparedImage)]`` in arrival order.

    ``intrinsics`` are the camera's at the size after ``--roi`` (None: a typical scope, placed on
    the field of view's crop). ``token`` is the caller's (its stamp and truth), handed back with
    the image; while the field of view is being found, frames are held and come back later.

    In order, per frame:

    1. ``--roi X,Y,W,H``: the part of the frame that holds the processor's output (a side-by-side
       recording, a capture card that adds a border);
    2. deinterlacing, for PAL/NTSC sources whose two fields were taken 20 ms apart (combing on motion);
    3. undistortion, when the intrinsics carry distortion coefficients: every stage then sees a pinhole
       image with the published K (one remap here instead of a distortion model in each stage);
    4. the field of view (``--fov auto|none|FILE``): found from the first frames, the frame cropped to
       its bounding box, the intrinsics shifted with the crop; a view with more valid pixels than
       ``--max-side`` squared (a 1080p processor's view is ~1000 px across) is scaled down, the
       intrinsics with it;
    5. the overlays: burnt-in graphics on the image, found as static pixels while the scene moves.

    The result is the image, its K, the crop in pixels of the frame as received (``roi_xywh``; after
    undistortion, whose output has the received size) and the valid-pixel mask, which the Frame carries
    to every stage. ``auto`` finds the field of view from the first ``warmup_frames`` frames: a file's
    are read ahead (:meth:`FramePrep.prime`); a camera's are held (a fraction of a second), then
    released in order, each with its own capture stamp.
    The field of view is found again when the frame size changes, or when the black around it lights
    up (another processor, another layout).
    """

    def __init__(self, config: FramePrepConfig) -> None:
        self.config = config
        self._pending: list[tuple[object, np.ndarray, Intrinsics | None]] = []
        self._fov: FieldOfView | None = None
        self._fov_size: tuple[int, int] | None = None
        self._fov_mask: np.ndarray | None = None  # the field of view's mask at the published size
        self._out_size: tuple[int, int] = (0, 0)
        self._interlaced: bool | None = {"on": True, "off": False}.get(config.deinterlace)
        self._overlays = OverlayFinder() if config.overlays and config.fov != FOV_NONE else None
        self._mask: np.ndarray | None = None
        self.mask_version = 0
        self._frames = 0
        self._relit_checks = 0
        self._outside_lit_share = 0.0
        self._dark = False  # the field of view was looked for on black frames
        self._undistorters: dict[Intrinsics, Undistorter | None] = {}
        self.detections = 0  # times the field of view was found (1 + re-detections)

    # --- the steps --------------------------------------------------------------------------------

    def _roi(self, image: np.ndarray) -> np.ndarray:
        if self.config.roi_xywh is None:
            return image
        x, y, w, h = self.config.roi_xywh
        H, W = image.shape[:2]
        if x + w > W or y + h > H:
            raise ConfigError(f"--roi {x},{y},{w},{h} reaches outside the {W}x{H} frame")
        return image[y : y + h, x : x + w]

    def _undistort(self, image: np.ndarray, intr: Intrinsics | None) -> tuple[np.ndarray, Intrinsics | None]:
        if intr is None or not any(intr.dist):
            return image, intr
        if intr not in self._undistorters:
            from shared.calibration import Undistorter

            self._undistorters[intr] = Undistorter.for_intrinsics(intr)
        undistorter = self._undistorters[intr]
        if undistorter is None:
            return image, intr
        return undistorter.apply(image), undistorter.intrinsics

    def _deinterlace(self, image: np.ndarray) -> np.ndarray:
        return deinterlace_fields(image) if self._interlaced else image

    def update(self, image_bgr: np.ndarray, intrinsics: Intrinsics | None, token: object):
        image = self._roi(image_bgr)
        size = (image.shape[1], image.shape[0])
        if self._fov is not None and size != self._fov_size:
            log.info("source: the frame is now %dx%d: finding its field of view again", *size)
            self._fov = None
        if self._fov is not None:
            # This may forget the field of view: then this frame starts the search.
            self._maybe_recheck(image, intrinsics)
        released = []
        if self._fov is None and self._pending and self._pending[0][1].shape != image.shape:
            # Frames of the old size held for the search: decided on alone and released, and the
            # search starts again at this frame.
            released = self.flush()
            self._fov = None
        if self._fov is not None:
            return [*released, (token, self._prepare(image, intrinsics))]
        self._pending.append((token, image, intrinsics))
        if self.config.fov == FOV_AUTO and len(self._pending) < self.config.warmup_frames:
            return released
        return released + self.flush()

    def prime(self, images_bgr: list[np.ndarray], intrinsics: Intrinsics | None = None) -> None:
        """Find the field of view from frames read ahead (a file: its first frames can be looked at
        before any is published, so none is held back and the first ones keep their pace)."""
        if self.config.is_identity or self._fov is not None or not images_bgr:
            return
        cropped = [self._roi(im) for im in images_bgr]
        same = [im for im in cropped if im.shape == cropped[0].shape]
        self._find_fov(same, intrinsics)

    def flush(self):
        """Frames still held (the source ended during the warm-up, or the search is over): the field
        of view found from them, and each prepared with it."""
        if not self._pending:
            return []
        self._find_fov([im for _t, im, _i in self._pending], self._pending[-1][2])
        held, self._pending = self._pending, []
        return [(t, self._prepare(im, i)) for t, im, i in held]

    def _find_fov(self, images: list[np.ndarray], intrinsics: Intrinsics | None) -> None:
        if self._interlaced is None:
            ratios = [comb_ratio(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY)) for im in images]
            ratio = float(np.median(ratios))
            self._interlaced = ratio > COMB_RATIO
            if self._interlaced:
                log.info("source: interlaced video (comb ratio %.2f): deinterlacing", ratio)
        height, width = images[0].shape[:2]
        # The region is found in the image the stages get: deinterlaced and undistorted.
        images = [self._undistort(self._deinterlace(im), intrinsics)[0] for im in images]
        if self.config.fov == FOV_AUTO:
            fov = detect_field_of_view(images)
        elif self.config.fov == FOV_NONE:
            fov = FieldOfView.whole(width, height)
        else:
            fov = field_of_view_from_file(self.config.fov, width, height)
        self._fov, self._fov_size = fov, (width, height)
        self.detections += 1
        x, y, w, h = fov.bbox_xywh
        log.info("source: field of view %dx%d at (%d, %d) in the %dx%d frame", w, h, x, y, width, height)
        gray = cv2.cvtColor(images[-1], cv2.COLOR_BGR2GRAY)
        self._outside_lit_share = self._outside_lit(gray)
        # Found on black frames (the light off, a processor's "no signal"): not a layout, so the
        # search goes on once the image comes.
        self._dark = _lit_share(gray) < MIN_AREA_SHARE
        self._relit_checks = 0
        if self._overlays is not None:
            self._overlays.reset()
        mask = None if fov.is_whole_frame else fov.cropped(x, y, w, h).mask
        # The published size: the crop scaled down so that its valid pixels are at most max_side
        # squared (see FramePrepConfig); with --fov none the whole frame is wanted as it is.
        scaled = self.config.max_side and self.config.fov != FOV_NONE
        valid_px = w * h if mask is None else max(1, int(np.count_nonzero(mask)))
        scale = min(1.0, self.config.max_side / np.sqrt(valid_px)) if scaled else 1.0
        self._out_size = (max(16, round(w * scale)), max(16, round(h * scale)))
        if mask is not None and self._out_size != (w, h):
            mask = cv2.resize(mask, self._out_size, interpolation=cv2.INTER_NEAREST)
        self._fov_mask = mask
        self._set_mask(mask)

    def _outside_lit(self, gray: np.ndarray) -> float:
        assert self._fov is not None  # called once a field of view is found
        outside = self._fov.mask == 0
        if not outside.any():
            return 0.0
        return float((gray[outside] > black_level(gray) + _LIT).mean())

    def _maybe_recheck(self, image: np.ndarray, intrinsics: Intrinsics | None) -> None:
        self._frames += 1
        if self.config.fov != FOV_AUTO or self._frames % RECHECK_EVERY:
            return
        image = self._undistort(self._deinterlace(image), intrinsics)[0]
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if self._dark:
            relit = _lit_share(gray) >= MIN_AREA_SHARE
        else:
            relit = self._outside_lit(gray) > self._outside_lit_share + RELIT_SHARE
        self._relit_checks = self._relit_checks + 1 if relit else 0
        if self._relit_checks >= RELIT_CHECKS:
            why = "the image came" if self._dark else "the black around the field of view lit up"
            log.info("source: %s: finding the field of view again", why)
            self._fov = None

    def _set_mask(self, mask: np.ndarray | None) -> None:
        same = (mask is None and self._mask is None) or (
            mask is not None and self._mask is not None and np.array_equal(mask, self._mask)
        )
        if not same:
            self._mask = mask
            self.mask_version += 1

    def _prepare(self, captured: np.ndarray, intrinsics: Intrinsics | None) -> PreparedImage:
        image = self._deinterlace(captured)
        image, intr = self._undistort(image, intrinsics)
        fov = self._fov
        assert fov is not None  # frames are prepared once a field of view is found
        x, y, w, h = fov.bbox_xywh
        crop = image if fov.is_whole_frame else image[y : y + h, x : x + w]
        if intr is None:  # a typical scope: its image is the field of view, not the processor's frame
            intr = Intrinsics.default_for(w, h)
        elif not fov.is_whole_frame:
            intr = dataclasses.replace(intr, width=w, height=h, cx=intr.cx - x, cy=intr.cy - y)
        out_w, out_h = self._out_size
        if (out_w, out_h) != (w, h):
            crop = cv2.resize(crop, (out_w, out_h), interpolation=cv2.INTER_AREA)
            intr = intr.scaled_to(out_w, out_h)
        cropped = not fov.is_whole_frame or (out_w, out_h) != (w, h)
        roi = (x, y, w, h) if cropped else None
        if self.config.roi_xywh is not None:
            rx, ry, _rw, _rh = self.config.roi_xywh
            roi = (rx + x, ry + y, w, h)
        if self._overlays is not None:
            gray = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY)
            inside = self._fov_mask if self._fov_mask is not None else np.full(gray.shape, 255, np.uint8)
            overlay = self._overlays.update(gray, inside)
            if overlay is not None:
                n = int((overlay > 0).sum())
                if n:
                    log.info("source: %d px of burnt-in overlay inside the field of view masked", n)
                self._set_mask(valid_mask(inside, overlay) if (n or self._fov_mask is not None) else None)
        unchanged = crop is captured and self.config.roi_xywh is None
        return PreparedImage(np.ascontiguousarray(crop), intr, roi, self._mask, self.mask_version, unchanged)
