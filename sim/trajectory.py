"""Fly-throughs from the paper's reduced-order kinematic model, driven by a simulated operator.

The tip state is q = [x, y, z, phi, theta] and the inputs are insertion speed
v, twist rate omega and bending rate gamma (the paper's eq. for q-dot):

    p-dot = v d(phi, theta),   phi-dot = omega,   theta-dot = gamma.

:func:`fly_through` says how the operator drives it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import sys
import zipfile

import numpy as np

from shared import geometry
from shared.code_digest import code_digest
from shared.geometry import (
    T_world_cam_from_state,
    angles_from_axis,
    forward_axis,
    forward_axis_jacobian,
    unit,
)
from sim.tree import AirwayTree


@dataclasses.dataclass(frozen=True)
class OperatorParams:
    speed_mm_s: tuple[float, float] = (2.0, 6.0)  # typical insertion speeds
    speed_change_s: float = 3.0  # time constant of speed changes
    pause_rate_hz: float = 0.04  # how often the operator stops
    pause_s: tuple[float, float] = (0.5, 2.5)
    retract_rate_hz: float = 0.03  # short retractions
    retract_s: tuple[float, float] = (0.5, 1.5)
    retract_speed_mm_s: tuple[float, float] = (2.0, 5.0)
    wobble_rad_s: float = 0.12  # tremor on the bending and twist rates
    wobble_hz: tuple[float, float] = (0.3, 1.2)
    wall_offset: tuple[float, float] = (0.0, 0.55)  # drift toward the wall, fraction of the radius
    wall_approach_rate_hz: float = 0.05
    wall_approach: float = 0.75  # a wall approach goes this close (fraction of the radius)
    steer_gain: float = 2.5
    max_rate_rad_s: float = 1.2
    lookahead_radii: float = 1.6
    wall_margin_mm: float = 0.8
    end_margin_radii: float = 2.5  # stop this far before a leaf's end, then retract


@dataclasses.dataclass(frozen=True)
class FlyThrough:
    """A sampled trajectory: the state, the inputs and the camera pose at each frame."""

    t_s: np.ndarray  # (N,)
    q: np.ndarray  # (N, 5) x, y, z (mm), phi, theta (rad)
    controls: np.ndarray  # (N, 3) v (mm/s), omega, gamma (rad/s)
    branch: np.ndarray  # (N,) branch the tip is in
    targets: tuple[int, ...]  # leaf ids visited, in order
    containment_corrections: int  # substeps where the lumen wall pushed the tip back

    @property
    def T_world_cam(self) -> np.ndarray:
        return np.stack([T_world_cam_from_state(q[:3], q[3], q[4]) for q in self.q])


class Route:
    """The centreline polyline from the trachea's start to a leaf, parametrised by arc length."""

    def __init__(self, tree: AirwayTree, leaf: int) -> None:
        self.branches = tree.path_to(leaf)
        points = [tree[self.branches[0]].start]
        radii = [tree[self.branches[0]].radius_start_mm]
        owners = [self.branches[0]]
        for b_id in self.branches:
            b = tree[b_id]
            points.append(b.end)
            radii.append(b.radius_end_mm)
            owners.append(b_id)
        self.points = np.array(points)
        self.radii = np.array(radii)
        self.owners = np.array(owners)
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: float | np.ndarray) -> np.ndarray:
        """The route point(s) at arc length s (a scalar gives (3,), an array (N, 3))."""
        s = np.clip(s, 0, self.length)
        return np.stack([np.interp(s, self.s, self.points[:, k]) for k in range(3)], axis=-1)

    def radius_at(self, s: float) -> float:
        return float(np.interp(np.clip(s, 0, self.length), self.s, self.radii))

    def tangent_at(self, s: float) -> np.ndarray:
        i = int(np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 2))
        return unit(self.points[i + 1] - self.points[i])

    def project(self, p: np.ndarray, near_s: float, window: float = 15.0) -> float:
        """Arc length of the route point closest to p, searched around ``near_s``."""
        candidates = np.linspace(max(0.0, near_s - window), min(self.length, near_s + window), 121)
        pts = self.at(candidates)
        return float(candidates[np.argmin(np.linalg.norm(pts - p, axis=1))])

    def branch_point_s(self, other: Route) -> float:
        """Arc length where this route and another part ways (the end of their shared branches)."""
        shared = 0
        for a, b in zip(self.branches, other.branches, strict=False):
            if a != b:
                break
            shared += 1
        last_shared = self.branches[max(0, shared - 1)]
        return float(self.s[np.nonzero(self.owners == last_shared)[0].max()])


def _pick_targets(tree: AirwayTree, rng: np.random.Generator, n: int) -> list[int]:
    """Leaves from lobes in turn, so that a long sequence spans the lung."""
    by_lobe: dict[str, list[int]] = {}
    for leaf in tree.leaves:
        by_lobe.setdefault(leaf.lobe, []).append(leaf.id)
    lobes = list(by_lobe)
    rng.shuffle(lobes)
    return [int(rng.choice(by_lobe[lobes[i % len(lobes)]])) for i in range(n)]


class _Operator:
    """Speed episodes (cruise, pause, retract), tremor and wall drift, as a seeded random process."""

    def __init__(self, params: OperatorParams, rng: np.random.Generator) -> None:
        self.p, self.rng = params, rng
        self.speed = rng.uniform(*params.speed_mm_s)
        self.speed_goal = self.speed
        self.episode, self.episode_left = "cruise", 0.0
        self.retract_speed = 0.0  # drawn when a retraction starts
        self.wobble = [(rng.uniform(*params.wobble_hz), rng.uniform(0, 2 * math.pi)) for _ in range(4)]
        self.offset = np.zeros(2)
        self.offset_goal = np.zeros(2)
        self.approach_left = 0.0

    def step(self, t: float, dt: float) -> tuple[float, float, float, np.ndarray]:
        p, rng = self.p, self.rng
        if rng.random() < dt / p.speed_change_s:
            self.speed_goal = rng.uniform(*p.speed_mm_s)
        self.speed += (self.speed_goal - self.speed) * min(1.0, dt / p.speed_change_s)
        self.episode_left -= dt
        if self.episode_left <= 0:
            self.episode = "cruise"
            draw = rng.random()
            if draw < p.pause_rate_hz * dt:
                self.episode, self.episode_left = "pause", rng.uniform(*p.pause_s)
            elif draw < (p.pause_rate_hz + p.retract_rate_hz) * dt:
                self.episode, self.episode_left = "retract", rng.uniform(*p.retract_s)
                self.retract_speed = rng.uniform(*p.retract_speed_mm_s)
        v = {"cruise": self.speed, "pause": 0.0, "retract": -self.retract_speed}[self.episode]
        wob = [p.wobble_rad_s * math.sin(2 * math.pi * f * t + ph) for f, ph in self.wobble]
        # Wall drift: a slowly wandering lateral goal, with occasional close approaches.
        self.approach_left -= dt
        if self.approach_left <= 0 and rng.random() < p.wall_approach_rate_hz * dt:
            angle = rng.uniform(0, 2 * math.pi)
            self.offset_goal = p.wall_approach * np.array([math.cos(angle), math.sin(angle)])
            self.approach_left = rng.uniform(1.0, 3.0)
        elif self.approach_left <= 0 and rng.random() < dt / 4.0:
            angle, mag = rng.uniform(0, 2 * math.pi), rng.uniform(*p.wall_offset)
            self.offset_goal = mag * np.array([math.cos(angle), math.sin(angle)])
        self.offset += (self.offset_goal - self.offset) * min(1.0, dt / 1.5)
        return v, wob[0] + 0.5 * wob[2], wob[1] + 0.5 * wob[3], self.offset


def fly_through(
    tree: AirwayTree,
    seed: int,
    duration_s: float,
    fps: float,
    params: OperatorParams = OperatorParams(),
    substeps: int = 5,
    targets: list[int] | None = None,
) -> FlyThrough:
    """Simulate an operator for ``duration_s`` and sample the tip at ``fps``.

    A centreline-following controller steers toward a look-ahead point on the
    route from the trachea to a target leaf, with damped least squares through
    the forward axis' Jacobian (it stays well-behaved at theta = 0, where phi
    is undefined). The operator on top of it (:class:`_Operator`) varies the insertion speed, pauses,
    retracts briefly, wobbles the tip, drifts toward the wall and back, and, once
    a leaf is reached, pulls back to a branch point and goes on to the next
    target, so a sequence of any length visits several lobes. A containment step
    keeps the tip inside the lumen; the tests check it never leaves.
    """
    rng = np.random.default_rng(seed)
    n_frames = int(round(duration_s * fps))
    targets = list(targets) if targets else _pick_targets(tree, rng, 64)
    op = _Operator(params, rng)
    route = Route(tree, targets[0])
    visited = [targets[0]]
    s = 0.5 * tree[0].radius_start_mm
    p = route.at(s)
    phi, theta = angles_from_axis(route.tangent_at(s))
    mode, retract_to = "advance", 0.0
    dt = 1.0 / (fps * substeps)
    t = 0.0
    out_q, out_u, out_b = [], [], []
    corrections = 0
    for _frame in range(n_frames):
        for k in range(substeps):
            v_op, wob_phi, wob_theta, offset = op.step(t, dt)
            s = route.project(p, s)
            r = route.radius_at(s)
            end_s = route.length - params.end_margin_radii * r
            if mode == "advance" and s >= end_s:
                mode = "retract"
                nxt = Route(tree, targets[len(visited) % len(targets)])
                retract_to = max(0.0, route.branch_point_s(nxt) - 2 * r)
                next_route = nxt
            if mode == "retract" and s <= retract_to:
                route, mode = next_route, "advance"
                visited.append(int(route.branches[-1]))
                s = route.project(p, s)
            v = -abs(v_op) - 1.0 if mode == "retract" else v_op
            if mode == "advance" and s < 1.0 and v < 0:
                v = 0.0  # never back out of the trachea
            # Steer toward a look-ahead point, offset toward the wall by the operator's drift.
            # Backing out, the tip moves along -d, so d must point away from a look-behind
            # point instead: steering at the point ahead would push a retracting tip off-axis.
            tangent = route.tangent_at(s)
            e1 = unit(np.cross(tangent, [0.0, 0.0, 1.0] if abs(tangent[2]) < 0.9 else [0.0, 1.0, 0.0]))
            e2 = np.cross(tangent, e1)
            reach = params.lookahead_radii * r + 2.0
            lateral = r * (offset[0] * e1 + offset[1] * e2)
            if v >= 0:
                d_goal = unit(route.at(s + reach) + lateral - p)
            else:
                d_goal = unit(p - route.at(s - reach) - 0.5 * lateral)
            d = forward_axis(phi, theta)
            J = forward_axis_jacobian(phi, theta)
            step = np.linalg.solve(J.T @ J + 0.05 * np.eye(2), J.T @ (d_goal - d))
            omega = float(
                np.clip(params.steer_gain * step[0] + wob_phi, -params.max_rate_rad_s, params.max_rate_rad_s)
            )
            gamma = float(
                np.clip(
                    params.steer_gain * step[1] + wob_theta, -params.max_rate_rad_s, params.max_rate_rad_s
                )
            )
            # The paper's kinematics, forward Euler.
            p = p + v * d * dt
            phi, theta = phi + omega * dt, theta + gamma * dt
            # Containment: the wall stops the tip (as a real wall would), it never passes through.
            s_here = route.project(p, s)
            centre = route.at(s_here)
            radial = p - centre
            radial -= np.dot(radial, route.tangent_at(s_here)) * route.tangent_at(s_here)
            limit = route.radius_at(s_here) - params.wall_margin_mm
            dist = np.linalg.norm(radial)
            if dist > limit:
                p = p - radial * (1 - limit / dist)
                corrections += 1
            t += dt
            if k == substeps - 1:
                out_q.append([*p, phi, theta])
                out_u.append([v, omega, gamma])
                out_b.append(int(route.owners[min(len(route.owners) - 1, np.searchsorted(route.s, s_here))]))
    return FlyThrough(
        np.arange(n_frames) / fps,
        np.array(out_q),
        np.array(out_u),
        np.array(out_b),
        tuple(visited),
        corrections,
    )


def _flight_key(tree: AirwayTree, seed: int, duration_s: float, fps: float, params: OperatorParams) -> str:
    """The fly-through's inputs and the code that plans it: a change to either is a new key."""
    from sim import tree as tree_module
    from sim.mesh import tree_key

    h = hashlib.sha256()
    h.update(f"{seed}:{duration_s!r}:{fps!r}:{params!r}:{np.__version__}".encode())
    h.update(tree_key(tree, 0.0, 0.0).encode())  # the geometry, as the mesh cache keys it
    # and what the route planner reads beside it: which branch is whose child, and the lobes.
    h.update(repr([(b.parent, b.lobe) for b in tree.branches]).encode())
    for module in (sys.modules[__name__], geometry, tree_module):
        h.update(code_digest(module.__file__))
    return h.hexdigest()[:20]


def cached_fly_through(
    tree: AirwayTree, seed: int, duration_s: float, fps: float, params: OperatorParams = OperatorParams()
) -> FlyThrough:
    """:func:`fly_through`, kept on disk by its inputs: planning a minute takes seconds, and a live
    ``sim:SEED`` source does it before its first frame (#17: the first pose within 5 s)."""
    from sim.mesh import cache_dir

    path = cache_dir("flights") / f"flight-{_flight_key(tree, seed, duration_s, fps, params)}.npz"
    if path.exists():
        try:
            with np.load(path) as z:
                return FlyThrough(
                    z["t_s"], z["q"], z["controls"], z["branch"], tuple(int(t) for t in z["targets"]),
                    int(z["containment_corrections"]),
                )  # fmt: skip
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            pass  # unreadable: planned again and rewritten
    flight = fly_through(tree, seed, duration_s, fps, params)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")  # two processes may plan the same flight
    np.savez(
        tmp, t_s=flight.t_s, q=flight.q, controls=flight.controls, branch=flight.branch,
        targets=np.array(flight.targets, dtype=np.int64),
        containment_corrections=flight.containment_corrections,
    )  # fmt: skip
    tmp.replace(path)
    return flight
