"""Seeded factories of test data and helpers for real-process tests."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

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
    ObserverStatus,
    TrackingState,
    TruthPose,
    TruthSource,
    VoPose,
)

REPO = Path(__file__).resolve().parents[1]


def random_pose(rng: np.random.Generator, scale_mm: float = 100.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(2**31)).as_matrix()
    T[:3, 3] = rng.normal(0, scale_mm, 3)
    return T


def unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def every_message(seed: int = 0) -> list:
    """One valid instance of every message type, from a seed."""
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
