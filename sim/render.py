"""The endoscopic renderer: a ray-cast pinhole camera with its light at the lens.

:class:`Renderer` renders frames and their ground truth; every appearance setting lives in
:class:`Appearance`, and :func:`randomized` draws one for domain randomisation.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from shared.camera import Intrinsics, check_ray_stride
from shared.errors import ConfigError
from sim.appearance import ArtefactParams, Artefacts, image_motion_px, random_artefacts
from sim.mesh import AirwayMesh
from sim.raycast import Hits, RayCaster

TEXTURE_PX = 512
TEXTURE_TILE_MM = 24.0  # one texture tile covers this much wall
MEAN_EXPOSURE = 0.45  # the auto-exposure's ceiling on mean linear brightness


@dataclasses.dataclass(frozen=True)
class Appearance:
    """The look of mucosa, light and camera. Defaults match ex-vivo bronchoscopy frames.

    The default appearance has none of the clinical artefacts of :mod:`sim.appearance`.
    """

    mucosa_rgb: tuple[float, float, float] = (0.78, 0.26, 0.20)  # linear RGB: pink to orange-red
    colour_jitter: float = 0.08  # per-branch albedo variation
    mottle: float = 0.18  # low-frequency albedo variation
    vessel_rgb: tuple[float, float, float] = (0.45, 0.06, 0.06)
    vessel_contrast: float = 0.35
    ring_rgb: tuple[float, float, float] = (0.92, 0.70, 0.62)
    ring_contrast: float = 0.3
    ring_width: float = 0.2  # fraction of the ring spacing
    ring_bump: float = 0.8
    specular: float = 0.55
    shininess: float = 60.0
    ambient: float = 0.015
    led_falloff: float = 1.5  # exponent of cos(angle to the optical axis)
    exposure_percentile: float = 99.0  # auto-exposure puts this radiance percentile at exposure_level
    exposure_level: float = 0.9
    exposure_smoothing: float = 0.3  # weight of the new frame in the exposure's moving average
    vignetting: float = 0.35
    noise_sigma: float = 0.012
    blur: float = 1.0  # motion-blur strength (0 off)
    contrast: float = 1.8  # power on linear intensity before the sRGB curve: darker distal lumens
    gamma: float = 2.2
    artefacts: ArtefactParams | None = None  # clinical artefacts after rendering (None: a clean image)


def randomized(rng: np.random.Generator, artefacts: bool = False) -> Appearance:
    """Domain randomisation for training: colour, texture, light and camera effects.

    With ``artefacts``, it includes the clinical artefacts of :mod:`sim.appearance` (soft focus,
    smear, colour cast, flecks, bubbles, mucus, fluid, noise, compression) that are added after
    rendering.
    """
    # Pink to orange-red: green a quarter to a half of red, blue 0.6 to 1.0 of green.
    red = rng.uniform(0.62, 0.92)
    green = red * rng.uniform(0.25, 0.5)
    base = np.array([red, green, green * rng.uniform(0.6, 1.0)])
    return Appearance(
        mucosa_rgb=tuple(base),
        colour_jitter=rng.uniform(0.03, 0.15),
        mottle=rng.uniform(0.05, 0.3),
        vessel_rgb=tuple(base * rng.uniform(0.3, 0.6, 3) * np.array([1.0, 0.4, 0.4])),
        vessel_contrast=rng.uniform(0.1, 0.6),
        ring_rgb=tuple(np.clip(base + rng.uniform(0.1, 0.4, 3), 0, 1)),
        ring_contrast=rng.uniform(0.1, 0.6),
        ring_width=rng.uniform(0.12, 0.3),
        ring_bump=rng.uniform(0.2, 1.2),
        specular=rng.uniform(0.1, 1.0),
        shininess=rng.uniform(15, 120),
        ambient=rng.uniform(0.0, 0.05),
        led_falloff=rng.uniform(0.5, 3.0),
        exposure_percentile=rng.uniform(96, 99.8),
        exposure_level=rng.uniform(0.6, 1.0),
        vignetting=rng.uniform(0.0, 0.6),
        noise_sigma=rng.uniform(0.0, 0.04),
        blur=rng.uniform(0.0, 2.0),
        contrast=rng.uniform(1.3, 2.4),
        gamma=rng.uniform(1.8, 2.6),
        # Drawn last, so every setting above is what the same seed gave before artefacts existed.
        artefacts=random_artefacts(rng) if artefacts else None,
    )


# A silicone airway phantom as a capture device gives it: smooth, texture-poor walls (no vessels,
# barely any mottle or cartilage rings), wet and sharp specular highlights that ride with the light
# at the lens, and a paler colour. Real phantom video is where the looming cue fell to r 0.2-0.5
# (issue 15); with ``SimConfig(look="phantom", fps=4)`` the simulator shows the same conditions.
PHANTOM = Appearance(
    mucosa_rgb=(0.80, 0.45, 0.40),
    colour_jitter=0.02,
    mottle=0.06,
    vessel_contrast=0.0,
    ring_contrast=0.06,
    ring_bump=0.1,
    specular=1.5,
    shininess=150.0,
    noise_sigma=0.01,
    blur=1.0,
)
LOOKS = {"default": Appearance(), "phantom": PHANTOM}


def look_named(name: str) -> Appearance:
    try:
        return LOOKS[name]
    except KeyError:
        raise ConfigError(f"look {name!r}: one of {', '.join(LOOKS)}") from None


@dataclasses.dataclass(frozen=True)
class RenderResult:
    image_bgr: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) float32, along the optical axis; 0 where nothing was hit
    ray_mm: np.ndarray  # (H, W) float32, along the ray; inf where nothing was hit
    branch: np.ndarray  # (H, W) int32, the branch each pixel sees; -1 where unknown


def camera_rays(intrinsics: Intrinsics, stride: int = 1) -> np.ndarray:
    """Unit ray directions in the camera frame, row-major, through the distortion model: one per pixel,
    (H*W, 3), or with ``stride`` one per stride x stride block, through the block's centre."""
    w, h = intrinsics.width // stride, intrinsics.height // stride
    centre = (stride - 1) / 2
    u, v = np.meshgrid(
        np.arange(w, dtype=np.float64) * stride + centre, np.arange(h, dtype=np.float64) * stride + centre
    )
    pixels = np.stack([u.ravel(), v.ravel()], axis=1)
    if intrinsics.dist and any(intrinsics.dist):
        normalized = cv2.undistortPoints(
            pixels.reshape(-1, 1, 2), intrinsics.K, np.asarray(intrinsics.dist, dtype=np.float64)
        ).reshape(-1, 2)
    else:
        normalized = (pixels - [intrinsics.cx, intrinsics.cy]) / [intrinsics.fx, intrinsics.fy]
    rays = np.column_stack([normalized, np.ones(len(normalized))])
    return (rays / np.linalg.norm(rays, axis=1, keepdims=True)).astype(np.float32)


def wall_texture(seed: int) -> np.ndarray:
    """A tileable (TEXTURE_PX, TEXTURE_PX, 2) texture: vessel mask in [0, 1] and mottle in [-1, 1].

    Filtering white noise in the Fourier domain makes it periodic, so it wraps
    around a branch without a seam. Vessels are the thin ridges of band-passed
    noise (where it crosses zero), at two scales for trunks and capillaries.
    """
    rng = np.random.default_rng(seed)
    f = np.fft.fftfreq(TEXTURE_PX)
    radius = np.hypot(*np.meshgrid(f, f))

    def band(lo: float, hi: float) -> np.ndarray:
        spectrum = np.fft.fft2(rng.normal(size=(TEXTURE_PX, TEXTURE_PX)))
        field = np.real(np.fft.ifft2(spectrum * ((radius > lo) & (radius < hi))))
        return field / (field.std() + 1e-12)

    trunks = np.exp(-((band(0.004, 0.02) / 0.12) ** 2))
    twigs = np.exp(-((band(0.02, 0.06) / 0.18) ** 2)) * 0.6
    mottle = np.tanh(band(0.001, 0.008) * 0.7)
    vessels = np.clip(trunks + twigs * (band(0.002, 0.01) > 0), 0, 1)
    return np.stack([vessels, mottle], axis=-1).astype(np.float32)


def ring_strength(mesh: AirwayMesh) -> np.ndarray:
    """Per-vertex cartilage visibility.

    It fades with generation; it is absent from the trachea's posterior
    membranous wall (its rings are C-shaped; the posterior wall is -z, opposite
    the first bifurcation plane's normal); and it fades out within a radius of
    each branch's ends, where cartilage turns into irregular plates at the
    carinas and where two branches' ring phases meet.
    """
    if mesh.tree is None:
        return np.zeros(len(mesh.vertices))
    branch = np.maximum(mesh.branch, 0)
    generation = np.array([b.generation for b in mesh.tree.branches])[branch]
    length = np.array([b.length_mm for b in mesh.tree.branches])[branch]
    is_trachea = generation == 0
    radius = np.maximum(mesh.radius_mm, 0.5)
    start_fade = np.where(is_trachea, 1.0, np.clip(mesh.s_mm / radius, 0, 1))
    end_fade = np.clip((length - mesh.s_mm) / radius, 0, 1)
    strength = start_fade * end_fade / (1.0 + 0.4 * generation)
    posterior = is_trachea & (mesh.normals[:, 2] > 0.55)  # inward normal points up: the wall is below
    return np.where(posterior, 0.0, strength)


def branch_tint(mesh: AirwayMesh, appearance: Appearance, seed: int) -> np.ndarray:
    """Per-vertex albedo multiplier: each branch a little different in colour."""
    n = len(mesh.tree) if mesh.tree is not None else 1
    tints = 1.0 + appearance.colour_jitter * np.random.default_rng(seed + 1).uniform(-1, 1, (n, 3))
    return tints[np.maximum(mesh.branch, 0)]


class Renderer:
    """Renders frames of one airway mesh with one camera and appearance.

    Per pixel: a ray through the (optionally distorted) pinhole, its hit on the
    airway mesh (Embree), and shading with a point light co-located with the
    camera: inverse-square falloff, Lambertian mucosa with a wet Blinn-Phong
    specular lobe, a little ambient, and the LED's angular falloff. The surface's
    albedo comes from its airway coordinates: pale cartilage rings (C-shaped in
    the trachea) that also bump the normal, a tileable vessel and mottle texture
    mapped along and around each branch, and per-branch colour variation. The
    camera adds auto-exposure, vignetting, motion blur, sensor noise and an sRGB
    curve. Ground truth comes from the same rays: depth along the optical axis and
    the branch each pixel sees.
    """

    def __init__(
        self,
        mesh: AirwayMesh,
        intrinsics: Intrinsics,
        appearance: Appearance = Appearance(),
        texture_seed: int = 0,
        ray_stride: int = 1,
    ) -> None:
        check_ray_stride(ray_stride, intrinsics.width, intrinsics.height)
        self.mesh = mesh
        self.intrinsics = intrinsics
        self.appearance = appearance
        self.caster = RayCaster(mesh)
        # One ray per ray_stride x ray_stride pixels: the shading is computed on that coarser grid and
        # resized to the image (see render); 1 is one ray per pixel, the exact render.
        self.ray_stride = ray_stride
        self._grid = (intrinsics.height // ray_stride, intrinsics.width // ray_stride)
        self.rays_cam = camera_rays(intrinsics, ray_stride)
        self.texture = wall_texture(texture_seed)
        # Every per-vertex attribute the shader needs, packed so one gather interpolates them
        # all; per-branch properties become per-vertex ones, so they blend across junctions.
        self._attributes = np.column_stack(
            [
                mesh.normals,
                mesh.axis,
                mesh.ring_phase,
                ring_strength(mesh),
                branch_tint(mesh, appearance, texture_seed),
            ]
        ).astype(np.float32)
        self._vignette = self._vignette_map()
        # The contrast power and the sRGB curve as one table: a power per pixel costs more than the lookup.
        self._tone_lut = (
            np.linspace(0, 1, 4096) ** (appearance.contrast / appearance.gamma) * 255 + 0.5
        ).astype(np.uint8)
        self._exposure: float | None = None
        self._artefacts = (
            Artefacts(appearance.artefacts, intrinsics.width, intrinsics.height)
            if appearance.artefacts is not None
            else None
        )

    def _vignette_map(self) -> np.ndarray:
        intr = self.intrinsics
        u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
        r = np.hypot((u - intr.cx) / intr.width, (v - intr.cy) / intr.height) / np.hypot(0.5, 0.5)
        return (1.0 - self.appearance.vignetting * r**2).astype(np.float32)

    def reset(self) -> None:
        """Forget the auto-exposure history (a new sequence starts)."""
        self._exposure = None

    def cast(self, T_world_cam: np.ndarray) -> tuple[Hits, np.ndarray]:
        R, p = T_world_cam[:3, :3].astype(np.float32), T_world_cam[:3, 3].astype(np.float32)
        dirs_world = self.rays_cam @ R.T
        origins = np.broadcast_to(p, dirs_world.shape)
        return self.caster.cast(origins, dirs_world), dirs_world

    def render(
        self,
        T_world_cam: np.ndarray,
        rng: np.random.Generator | None = None,
        previous_T_world_cam: np.ndarray | None = None,
    ) -> RenderResult:
        """One frame at ``T_world_cam``; motion blur spans the motion from ``previous_T_world_cam``."""
        rng = rng or np.random.default_rng()
        intr, app = self.intrinsics, self.appearance
        h, w = intr.height, intr.width
        hits, dirs_world = self.cast(T_world_cam)
        ok = hits.hit
        t = hits.t
        branch = self.caster.nearest_vertex_value(self.mesh.branch, hits)
        radiance = self._shade(hits, dirs_world, T_world_cam[:3, 3])
        if self.ray_stride > 1:
            # Each ray sits at its block's centre, where a linear resize puts the coarse pixel, so the
            # shading is interpolated between rays; exposure, vignetting, blur and noise are per pixel.
            radiance = cv2.resize(radiance.reshape(*self._grid, 3), (w, h), interpolation=cv2.INTER_LINEAR)
            radiance = radiance.reshape(-1, 3)
        linear = self._expose(radiance) * self._vignette.reshape(-1, 1)
        image = linear.reshape(h, w, 3)
        moved = previous_T_world_cam is not None
        median_depth = 50.0
        if moved and ok.any() and (app.blur > 0 or self._artefacts is not None):
            median_depth = float(np.median(t[ok]))  # only the smears need it: a median is not free
        if app.blur > 0 and moved:
            image = self._motion_blur(image, previous_T_world_cam, T_world_cam, median_depth)
        if app.noise_sigma > 0:
            shot = np.sqrt(np.clip(image, 0, 1)) * app.noise_sigma
            image = image + rng.standard_normal(image.shape, dtype=np.float32) * (
                shot + app.noise_sigma * 0.3
            )
        levels = len(self._tone_lut) - 1
        index = (np.clip(image, 0, 1) * levels).astype(np.int32)
        bgr = np.ascontiguousarray(self._tone_lut[index][..., ::-1])
        if self._artefacts is not None:
            motion = None
            if moved:
                motion = image_motion_px(intr.K, previous_T_world_cam, T_world_cam, median_depth)
            bgr = self._artefacts.apply(bgr, rng, motion)
        depth = np.where(ok, t * self.rays_cam[:, 2], 0.0).reshape(self._grid).astype(np.float32)
        ray = t.reshape(self._grid).astype(np.float32)
        labels = branch.reshape(self._grid).astype(np.int32)
        if self.ray_stride > 1:  # the truth is not interpolated: each block takes its ray's
            depth, ray, labels = (
                np.repeat(np.repeat(a, self.ray_stride, 0), self.ray_stride, 1) for a in (depth, ray, labels)
            )
        return RenderResult(bgr, depth, ray, labels)

    def _triplanar(self, points: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """The wall texture projected along the three world axes and blended by the normal.

        A solid mapping: continuous across junctions and on meshes without any
        centreline, where coordinates along and around a branch do not exist.
        """
        shape = self._grid
        scale = TEXTURE_PX / TEXTURE_TILE_MM
        weights = np.abs(normal) ** 4
        weights /= weights.sum(axis=1, keepdims=True) + 1e-12
        out = np.zeros((len(points), 2), dtype=np.float32)
        for axis, (i, j) in enumerate(((1, 2), (0, 2), (0, 1))):
            # Opposite walls project onto the same plane; shift one side so they do not mirror.
            shift = np.where(normal[:, axis] > 0, 0.0, 0.37 * TEXTURE_PX).astype(np.float32)
            u = (points[:, i] * scale + shift).astype(np.float32).reshape(shape)
            v = (points[:, j] * scale + 0.61 * shift).astype(np.float32).reshape(shape)
            sample = cv2.remap(self.texture, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).reshape(
                -1, 2
            )
            out += sample * weights[:, axis : axis + 1]
        return out

    def _shade(self, hits: Hits, dirs_world: np.ndarray, eye: np.ndarray) -> np.ndarray:
        app = self.appearance
        ok = hits.hit
        t = np.where(ok, hits.t, 1.0).astype(np.float32)
        a = self.caster.interpolate(self._attributes, hits)
        normal, axis, phase, strength, tint = a[:, 0:3], a[:, 3:6], a[:, 6], a[:, 7], a[:, 8:11]
        points = eye.astype(np.float32) + dirs_world * t[:, None]
        vessels, mottle = self._triplanar(points, normal).T

        # Cartilage rings: a pale ridge every ring spacing (C-shaped in the trachea, see ring_strength).
        frac = phase - np.floor(phase) - 0.5
        ring = np.exp(-((frac / app.ring_width) ** 2))
        ring_slope = -2 * frac / app.ring_width**2 * ring
        ring_strength = app.ring_contrast * strength
        ring = ring * ring_strength * (0.75 + 0.25 * mottle)

        albedo = np.asarray(app.mucosa_rgb, dtype=np.float32) * tint
        albedo = albedo * (1.0 + app.mottle * mottle)[:, None]
        albedo += (np.asarray(app.vessel_rgb, dtype=np.float32) - albedo) * (app.vessel_contrast * vessels)[
            :, None
        ]
        albedo += (np.asarray(app.ring_rgb, dtype=np.float32) - albedo) * ring[:, None]

        # The ring ridge tilts the normal along the branch axis.
        normal = normal + (app.ring_bump * ring_slope * ring_strength * 0.15)[:, None] * axis
        normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
        to_light = -dirs_world
        cos_i = np.clip(np.einsum("ij,ij->i", normal, to_light), 0.0, 1.0)
        led = np.clip(self.rays_cam[:, 2], 0, 1) ** app.led_falloff
        falloff = led / (t * t)
        diffuse = albedo * (cos_i * falloff)[:, None]
        specular = (app.specular * cos_i**app.shininess * falloff * (1.0 - 0.5 * vessels))[:, None]
        radiance = diffuse + specular + albedo * app.ambient * led[:, None] / t[:, None]
        radiance[~ok] = 0.0
        return radiance

    def _expose(self, radiance: np.ndarray) -> np.ndarray:
        app = self.appearance
        luminance = radiance @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
        reference = float(np.percentile(luminance, app.exposure_percentile)) + 1e-12
        # Like a scope's auto-exposure: bright highlights set the level, but a frame
        # that a close wall fills is also held to a mean brightness, not burnt white.
        target = min(app.exposure_level / reference, MEAN_EXPOSURE / (float(luminance.mean()) + 1e-12))
        if self._exposure is None:
            self._exposure = target
        else:
            a = app.exposure_smoothing
            self._exposure = float(np.exp((1 - a) * np.log(self._exposure) + a * np.log(target)))
        x = radiance * self._exposure
        return (x / (1.0 + 0.35 * x)).astype(np.float32) * 1.35  # soft shoulder, no hard clipping

    def _motion_blur(
        self, image: np.ndarray, T_prev: np.ndarray, T_world_cam: np.ndarray, median_depth: float
    ) -> np.ndarray:
        """Average the frame with a few warps along the inter-frame motion (rotation and zoom)."""
        intr = self.intrinsics
        T_prev_cur = np.linalg.inv(T_prev) @ T_world_cam
        R, t = T_prev_cur[:3, :3], T_prev_cur[:3, 3]
        angle = np.linalg.norm(cv2.Rodrigues(R)[0])
        zoom = t[2] / max(median_depth, 1.0)
        if angle * intr.fx < 0.5 and abs(zoom) * intr.width < 0.5:
            return image
        K = intr.K
        out = image.copy()
        samples = 3
        for k in range(1, samples):
            a = self.appearance.blur * 0.5 * k / samples  # a shutter open for part of the frame
            Rk = cv2.Rodrigues(cv2.Rodrigues(R)[0] * -a)[0]
            H = K @ Rk @ np.linalg.inv(K)
            s = 1.0 - zoom * a
            S = np.array([[s, 0, (1 - s) * intr.cx], [0, s, (1 - s) * intr.cy], [0, 0, 1]])
            out += cv2.warpPerspective(image, S @ H, (intr.width, intr.height), borderMode=cv2.BORDER_REFLECT)
        return out / samples
