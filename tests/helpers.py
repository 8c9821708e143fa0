"""Seeded factories of test data and helpers for real-process tests, shared by the test modules.

A test module imports what it shares from here (or from another helper module: calibration_helpers,
layouts, fuzz/harness), never from another ``test_*.py`` module.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TypeVar

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from shared.camera import Intrinsics
from shared.messages import (
    DepthEncoding,
    DepthMap,
    Frame,
    FrameEncoding,
    FusedState,
    Heading,
    Innovations,
    Looming,
    LumenTrack,
    LumenTracks,
    MapPose,
    MapStatus,
    Message,
    ObserverStatus,
    TrackingState,
    TruthPose,
    TruthSource,
    VoPose,
)
from sim.trajectory import fly_through
from sim.tree import AirwayTree, TreeParams, generate_tree

REPO = Path(__file__).resolve().parents[1]


def random_pose(rng: np.random.Generator, scale_mm: float = 100.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(2**31)).as_matrix()
    T[:3, 3] = rng.normal(0, scale_mm, 3)
    return T


def unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def every_message(seed: int = 0) -> list[Message]:
    """One valid instance of every message type, from a seed; of some types two (see :func:`example`)."""
    rng = np.random.default_rng(seed)
    K = Intrinsics.default_for(64, 48).K
    image = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    n = 3
    rays = np.array([unit(rng) for _ in range(n)])
    fused = FusedState(
        8,
        80,
        rng.normal(size=3),
        0.1,
        0.2,
        unit(rng),
        random_pose(rng)[:3, :3],
        4.0,
        0.8,
        Innovations(rng.normal(size=3), 0.5, rng.normal(size=3), rng.normal(size=3), -0.1),
        ObserverStatus.OK,
    )
    map_pose = MapPose(
        random_pose(rng), 12, "RLL.1", "RLL", 4, 7.5, 0.7, 11, "RML", 0.2, MapStatus.OK, 42.0,
        np.array([12, 5, 2, 6, 30], dtype=np.int64),
    )  # fmt: skip
    return [
        Frame.from_image(image, seq=1, stamp_ns=10, K=K),
        Frame.from_image(image, seq=2, stamp_ns=20, K=K, encoding=FrameEncoding.JPEG),
        LumenTracks(
            3,
            30,
            64,
            48,
            (
                LumenTrack(7, np.array([1.0, 2.0, 30.5, 40.0]), 0.9, 0),
                LumenTrack(8, np.array([-4.0, 0.0, 10.0, 70.0]), 0.5, 0),
            ),
        ),
        DepthMap.from_mm(rng.uniform(1, 80, (48, 64)), seq=4, stamp_ns=40, encoding=DepthEncoding.FLOAT16),
        DepthMap.from_mm(
            rng.uniform(1, 80, (48, 64)), seq=4, stamp_ns=40, encoding=DepthEncoding.UINT16, scale_mm=0.01
        ),
        Heading(
            5,
            50,
            True,
            unit(rng),
            unit(rng),
            0.3,
            -0.2,
            rays,
            rng.uniform(0.1, 1, n),
            np.arange(n, dtype=np.int64),
            n - 1,
            rng.uniform(0.05, 0.5, n),
        ),
        Heading(
            5,
            50,
            False,
            np.zeros(3),
            None,
            0.0,
            0.0,
            np.zeros((0, 3)),
            np.zeros(0),
            np.zeros(0, dtype=np.int64),
        ),
        VoPose(6, 60, random_pose(rng), TrackingState.TRACKING, 120, "orb"),
        Looming(7, 70, 3.5, 0.2, 4.0, 80, True),
        dataclasses.replace(fused, map=map_pose),
        fused,
        TruthPose(9, 90, random_pose(rng), TruthSource.SIM),
    ]


M = TypeVar("M", bound=Message)


def example(cls: type[M], seed: int = 0, **fields: object) -> M:
    """The example of message type ``cls`` from :func:`every_message`; where it has two, the first whose
    ``fields`` are the values given (``None`` matched by identity).

    The first of each type is the one with its optional parts filled: a BGR8 Frame, a FLOAT16 DepthMap,
    a valid Heading (with d_world, a lead track and the boxes' half-angles), a FusedState with a map.
    The others:
    ``example(Frame, encoding=FrameEncoding.JPEG)``, ``example(DepthMap, encoding=DepthEncoding.UINT16)``,
    ``example(Heading, valid=False)``, ``example(FusedState, map=None)``.
    """
    for message in every_message(seed):
        if isinstance(message, cls) and all(
            getattr(message, name) is value if value is None else getattr(message, name) == value
            for name, value in fields.items()
        ):
            return message
    raise LookupError(f"every_message() has no {cls.__name__} with {fields}")


# The observer's three inputs of frame ``seq``, 10 fps apart, and a clock the test sets.
OBSERVER_DT_NS = 100_000_000


def vo_input(seq, p=(0.0, 0.0, 0.0), R=None, state=TrackingState.TRACKING) -> VoPose:
    """A VO pose at ``p``, by default looking along world x (R_BODY_CAM)."""
    T = np.eye(4)
    T[:3, :3] = R if R is not None else np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]])  # R_BODY_CAM
    T[:3, 3] = p
    return VoPose(seq, seq * OBSERVER_DT_NS, T, state, 50, "flow")


def heading_input(seq, d_cam=(0.0, 0.0, 1.0), valid=True) -> Heading:
    """A heading along ``d_cam`` (normalised here), without rays."""
    d = np.asarray(d_cam, float) / np.linalg.norm(d_cam)
    return Heading(
        seq,
        seq * OBSERVER_DT_NS,
        valid,
        d,
        None,
        0.0,
        0.0,
        np.zeros((0, 3)),
        np.zeros(0),
        np.zeros(0, np.int64),
    )


def looming_input(seq, speed=5.0, valid=True) -> Looming:
    return Looming(seq, seq * OBSERVER_DT_NS, 20.0, 0.2, speed, 100, valid)


class ManualClock:
    """A clock that reads ``now`` (seconds), which the test sets."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


# Airway trees small enough to reason about, built from segments (every lobe "unknown").
def straight_tube(radius=8.0, length=120.0) -> AirwayTree:
    return AirwayTree.from_segments([(np.zeros(3), np.array([length, 0, 0]), radius, radius, None)])


def symmetric_bifurcation(radius=8.0, child_radius=6.0, angle_deg=35.0) -> AirwayTree:
    a = np.radians(angle_deg)
    carina = np.array([60.0, 0, 0])
    left = carina + 50 * np.array([np.cos(a), -np.sin(a), 0])  # camera x is world y: -y is image left
    right = carina + 50 * np.array([np.cos(a), np.sin(a), 0])
    return AirwayTree.from_segments(
        [
            (np.zeros(3), carina, radius, radius, None),
            (carina - [3, 0, 0], left, child_radius, child_radius, 0),
            (carina - [3, 0, 0], right, child_radius, child_radius, 0),
        ]
    )


# Reference trajectories and monocular-looking estimates of them, for the trajectory metrics.
def random_walk(rng: np.random.Generator, n: int) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.05, (n, 3)), 0)).as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal(0, 1.0, (n, 3)), 0)
    return T


def monocular_estimate(T_ref, rng, scale=0.4, noise_mm=0.5, noise_rad=0.02, drift_mm=0.01) -> np.ndarray:
    """A monocular-looking estimate: other scale, other frame, noise and drift."""
    n = len(T_ref)
    A = Rotation.from_rotvec(rng.normal(0, 1, 3)).as_matrix()
    T = T_ref.copy()
    T[:, :3, :3] = A @ T_ref[:, :3, :3] @ Rotation.from_rotvec(rng.normal(0, noise_rad, (n, 3))).as_matrix()
    drift = np.cumsum(rng.normal(0, drift_mm, (n, 3)), 0) * np.arange(n)[:, None] ** 0.5
    T[:, :3, 3] = scale * (T_ref[:, :3, 3] + rng.normal(0, noise_mm, (n, 3)) + drift) @ A.T + rng.normal(
        0, 50, 3
    )
    return T


@functools.cache
def trajectory_cases() -> tuple[tuple[str, np.ndarray, np.ndarray], ...]:
    """(name, T_ref, T_est): four random walks, then a simulated fly-through. Shared: do not modify."""
    rng = np.random.default_rng(42)
    cases = []
    for k in range(4):
        ref = random_walk(rng, 150 + 50 * k)
        cases.append((f"random{k}", ref, monocular_estimate(ref, rng)))
    ref = fly_through(
        generate_tree(3, TreeParams(generations=4)), seed=3, duration_s=40.0, fps=10.0
    ).T_world_cam
    cases.append(("fly-through", ref, monocular_estimate(ref, rng, scale=2.5)))
    for _, T_ref, T_est in cases:
        T_ref.flags.writeable = T_est.flags.writeable = False
    return tuple(cases)


VTK_STRUCT = {"float": "f", "double": "d", "int": "i", "vtktypeint64": "q", "unsigned_char": "B"}


class LegacyVtkWriter:
    """The legacy VTK format by hand: text lines, then each data block as ASCII numbers or big-endian
    binary (struct, not numpy), per "VTK File Formats"."""

    def __init__(self, binary: bool, version: str = "4.2", title: str = "bronchovo test") -> None:
        self.binary = binary
        self.out = bytearray(f"# vtk DataFile Version {version}\n{title}\n".encode())
        self.out += b"BINARY\n" if binary else b"ASCII\n"
        self.line("DATASET POLYDATA")

    def line(self, text: str) -> LegacyVtkWriter:
        self.out += text.encode() + b"\n"
        return self

    def data(self, values, type_name: str, per_line: int = 9) -> LegacyVtkWriter:
        flat = list(np.asarray(values).ravel().tolist())
        if self.binary:
            self.out += struct.pack(">" + VTK_STRUCT[type_name] * len(flat), *flat) + b"\n"
        else:
            for k in range(0, len(flat), per_line):
                self.out += " ".join(repr(v) for v in flat[k : k + per_line]).encode() + b"\n"
        return self

    def cells(self, section: str, cells: list[list[int]], layout: str = "classic") -> LegacyVtkWriter:
        if layout == "classic":
            flat = [v for c in cells for v in [len(c), *c]]
            self.line(f"{section} {len(cells)} {len(flat)}")
            return self.data(flat, "int", per_line=len(cells[0]) + 1 if cells else 9)
        offsets = np.concatenate([[0], np.cumsum([len(c) for c in cells])]).astype(int)
        self.line(f"{section} {len(offsets)} {offsets[-1]}")
        self.line("OFFSETS vtktypeint64").data(offsets, "vtktypeint64")
        return self.line("CONNECTIVITY vtktypeint64").data([v for c in cells for v in c], "vtktypeint64")

    def write(self, path) -> None:
        path.write_bytes(bytes(self.out))


def write_image_folder(folder: Path, n: int, seed: int = 0, size=(64, 48), jpeg_every: int = 0) -> list[Path]:
    """n distinct images named in order; every ``jpeg_every``-th one a JPEG."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        image = rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
        suffix = ".jpg" if jpeg_every and i % jpeg_every == 0 else ".png"
        path = folder / f"img_{i:04d}{suffix}"
        cv2.imwrite(str(path), image)
        paths.append(path)
    return paths


def service_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def start_service(name: str, *args: str, log_path: Path) -> subprocess.Popen:
    with open(log_path, "wb") as log:  # the child keeps its own copy of the descriptor
        return subprocess.Popen(
            [sys.executable, "-m", f"services.{name}", *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=REPO,
            env=service_env(),
        )


def wait_until(predicate, timeout: float = 10.0, interval: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


def wait_alive(bus, services: tuple[str, ...], timeout: float = 15.0) -> None:
    missing = bus.wait_for(services, timeout, threading.Event())
    assert not missing, f"services not alive: {missing}"


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """``bronchovo ARGS`` as a user runs it, from the repository, with its output captured."""
    return subprocess.run(
        [sys.executable, "-m", "bronchovo.cli", *args],
        cwd=REPO,
        env=service_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
