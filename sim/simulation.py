"""A simulated bronchoscopy session: an airway, a fly-through, and every frame with exact ground truth."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator

import numpy as np

from shared.camera import DEFAULT_FX_PER_WIDTH, Intrinsics
from shared.errors import ConfigError
from sim.lumens import LumenBox, LumenLabelParams, lumen_boxes
from sim.mesh import AirwayMesh, cached_mesh_from_tree, load_surface
from sim.render import Renderer, look_named, randomized
from sim.trajectory import FlyThrough, OperatorParams, cached_fly_through
from sim.tree import AirwayTree, TreeParams, generate_tree

log = logging.getLogger(__name__)

EM_BURST = 4.0  # mean length of an EM dropout, in samples


@dataclasses.dataclass(frozen=True)
class SimConfig:
    seed: int = 0
    duration_s: float = 30.0
    fps: float = 10.0
    width: int = 256
    height: int = 256
    fx_per_width: float = DEFAULT_FX_PER_WIDTH
    distortion: tuple[float, ...] = ()  # OpenCV k1 k2 p1 p2 [k3]
    mesh_path: str | None = None  # an external airway surface instead of the procedural tree
    centreline_path: str | None = None  # its centreline (needed to plan a fly-through)
    tree: TreeParams = TreeParams()
    operator: OperatorParams = OperatorParams()
    randomize: bool = False  # domain-randomised appearance, drawn from the seed
    look: str = "default"  # without randomize: a preset of sim.render.LOOKS ("phantom": silicone, wet)
    # With randomize: the clinical artefacts of sim.appearance too (blur, cast, flecks, bubbles, mucus,
    # fluid). Opt-in: the shipped weights and every benchmark figure so far are of the look without.
    artefacts: bool = False
    breathing_mm: float = 0.0  # peak distal displacement of the breathing motion (the paper: up to 25)
    breathing_period_s: float = 4.0
    em_jitter_mm: float = 0.0  # EM-tracker noise on the recorded truth (about 0.5-1 mm)
    em_dropout: float = 0.0  # fraction of EM samples lost
    voxel_mm: float = 0.5
    # One ray per ray_stride x ray_stride pixels, the shading resized to the image (sim.render.Renderer):
    # 2 renders in about 40 % of the time, with less texture detail; 1, one ray a pixel, is exact.
    ray_stride: int = 1

    def intrinsics(self) -> Intrinsics:
        f = self.fx_per_width * self.width
        return Intrinsics(
            self.width, self.height, f, f, (self.width - 1) / 2, (self.height - 1) / 2, tuple(self.distortion)
        )


@dataclasses.dataclass(frozen=True)
class SimFrame:
    seq: int
    t_s: float
    image_bgr: np.ndarray
    depth_mm: np.ndarray
    T_world_cam: np.ndarray  # the truth: the tip in the world, breathing included
    T_airway_cam: np.ndarray  # the tip in the airway's own (undeformed) frame, which the camera sees
    branch: int
    lumens: list[LumenBox]


def build_airway(config: SimConfig) -> tuple[AirwayMesh, AirwayTree | None]:
    if config.mesh_path:
        mesh = load_surface(config.mesh_path, config.centreline_path)
        return mesh, mesh.tree
    tree = generate_tree(config.seed, config.tree)
    return cached_mesh_from_tree(tree, config.voxel_mm), tree


def breathing_offset(p_airway: np.ndarray, t_s: float, config: SimConfig, extent_mm: float) -> np.ndarray:
    """World displacement of an airway point: cranio-caudal (+x, along the trachea), growing distally.

    The scope tip moves with the airway it sits in, so the camera's view of the
    wall does not change; only the world (EM) position does. Rendering uses the
    airway frame and the truth adds this offset.
    """
    if config.breathing_mm <= 0:
        return np.zeros(3)
    weight = float(np.clip(p_airway[0] / max(extent_mm, 1.0), 0.0, 1.0))
    phase = 0.5 * (1 - np.cos(2 * np.pi * t_s / config.breathing_period_s))  # 0 at exhale, 1 at inhale
    return np.array([config.breathing_mm * weight * phase, 0.0, 0.0])


class Simulation:
    def __init__(self, config: SimConfig) -> None:
        self.config = config
        self.mesh, self.tree = build_airway(config)
        if self.tree is None:
            raise ConfigError("a fly-through needs a centreline: pass one with the mesh")
        self.intrinsics = config.intrinsics()
        self.appearance = (
            randomized(np.random.default_rng(config.seed + 7), config.artefacts)
            if config.randomize
            else look_named(config.look)
        )
        self.flight: FlyThrough = cached_fly_through(
            self.tree, config.seed * 1009 + 1, config.duration_s, config.fps, config.operator
        )
        self.renderer = Renderer(
            self.mesh,
            self.intrinsics,
            self.appearance,
            texture_seed=config.seed,
            ray_stride=config.ray_stride,
        )
        self._extent = float(np.max(self.mesh.vertices[:, 0]))
        self.labels = LumenLabelParams()

    def __len__(self) -> int:
        return len(self.flight.t_s)

    def truth_poses(self) -> np.ndarray:
        """T_world_cam of every frame, exactly as :meth:`frames` gives them."""
        poses = self.flight.T_world_cam
        for i, t in enumerate(self.flight.t_s):
            poses[i, :3, 3] += breathing_offset(poses[i, :3, 3], t, self.config, self._extent)
        return poses

    def frames(self, start: int = 0, step: int = 1) -> Iterator[SimFrame]:
        self.renderer.reset()
        airway_poses = self.flight.T_world_cam
        world_poses = self.truth_poses()
        for i in range(start, len(self), step):
            rng = np.random.default_rng([self.config.seed, i])
            T = airway_poses[i]
            result = self.renderer.render(T, rng, airway_poses[i - 1] if i > 0 else None)
            branch = int(self.flight.branch[i])
            b = self.tree[branch]
            along = float(np.clip(np.dot(T[:3, 3] - b.start, b.direction) / b.length_mm, 0, 1))
            boxes = lumen_boxes(result, self.tree, branch, float(b.radius_at(along)), self.labels)
            yield SimFrame(
                i,
                float(self.flight.t_s[i]),
                result.image_bgr,
                result.depth_mm,
                world_poses[i],
                T,
                branch,
                boxes,
            )

    def em_samples(self) -> tuple[np.ndarray, np.ndarray]:
        """(t_s, T_world_cam) as an EM tracker would report them: jittered, with dropouts.

        Dropouts come in bursts (field distortion, a sensor briefly out of range):
        a two-state chain whose lost fraction is ``em_dropout`` with bursts of
        EM_BURST samples on average.
        """
        rng = np.random.default_rng(self.config.seed + 99)
        poses = self.truth_poses()
        rate = self.config.em_dropout
        keep = np.ones(len(poses), bool)
        if rate > 0:
            p_end = 1.0 / EM_BURST
            p_start = min(1.0, rate * p_end / max(1e-9, 1 - rate))
            lost = False
            for i in range(len(keep)):
                lost = rng.random() >= p_end if lost else rng.random() < p_start
                keep[i] = not lost
        poses[:, :3, 3] += rng.normal(0, self.config.em_jitter_mm, (len(poses), 3))
        return self.flight.t_s[keep], poses[keep]
