"""The observer service's pure steps: join each frame's VO pose, heading and looming cue by seq,
turn them into the estimator's measurements, step it, and say how healthy the estimate is.

Joining: a frame's three messages come from different services at different
delays. A seq is stepped once all three are in, or once ``join_timeout_s``
(wall time) has passed since its first message arrived, so that one late or
dead stream never stalls the others; whatever is still missing is then absent
from that step. Steps run in seq order (the observer integrates forward in
time), so a message for a seq already stepped is counted as late and dropped.

Measurements (the paper's ``p_m``, ``d_m``, ``v_tilde``):

- ``p_m``: the VO position, only while the VO says it is tracking;
- ``d_m``: the heading's camera-frame direction, rotated into the world with
  the VO's orientation of the same frame, ``d_world = R_world_cam(VO) d_cam``;
  while the VO is not tracking, with the last orientation it gave (the camera
  is taken not to have turned since: using the observer's own orientation
  instead would feed its turn back into the next d_m and chase itself);
- ``v_tilde``: one looming cue, chosen by ``speed_cue`` (the depth-aware
  ``speed_mm_s`` by default, the paper's ``rho_dot_median`` if asked).

Orientation: the estimator has the paper's roll-free forward axis
``d_hat(phi, theta)`` only, the direction the tip travels along the airway.
The camera is not pointed exactly along it (the tip bends, wobbles, nears a
wall), and near ``theta = 0`` the model's roll, set by ``phi``, is noise. So
the published camera orientation ``R_world_cam`` is the VO's while it tracks;
while it does not, the last one turned with the fused axis (by the smallest
rotation taking the previous ``d_hat`` to the new one), so the roll and the
camera's offset from the airway are carried, not invented. Turning the VO's
camera axis onto ``d_hat`` instead was tried: RPE rose from 4.8 to 7.4 deg on
seed 102, because the heading is the airway's direction, not the camera's.

Status: ``initializing`` until the first heading; ``lost`` when neither a VO
position nor a heading has been usable for ``lost_after_s``; ``degraded`` when
any of the three inputs has been unusable for more than ``stale_after_s``;
``ok`` otherwise. Staleness is measured on the frames' own stamps, so a
replay faster than real time is judged like the live run.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from services.observer.estimator import HighGainObserver, ObserverGains, ObserverState
from shared.geometry import R_BODY_CAM, R_world_body
from shared.messages import (
    FusedState,
    Heading,
    Innovations,
    Looming,
    Message,
    ObserverStatus,
    TrackingState,
    VoPose,
)

log = logging.getLogger(__name__)

SpeedCue = Literal["speed_mm_s", "rho_dot_median", "rho_rate_median"]
INPUTS = ("vo", "heading", "looming")
PENDING_MAX = 256  # seqs waiting for their join; beyond this the oldest is stepped at once
RESTART_SEQS = 64  # a message this many seqs behind the last step is a new run, not a late one


@dataclasses.dataclass(frozen=True)
class ObserverConfig:
    gains: ObserverGains = ObserverGains()
    dt_s: float = 0.05
    speed_cue: SpeedCue = "speed_mm_s"
    join_timeout_s: float = 0.25
    stale_after_s: float = 0.5
    lost_after_s: float = 2.0


@dataclasses.dataclass
class JoinCounters:
    stepped: int = 0
    complete: int = 0  # stepped with all three inputs
    timed_out: int = 0  # stepped with one or more missing
    late: int = 0  # arrived for a seq already stepped
    invalid: int = 0  # measurements dropped as unusable (non-finite, zero direction)
    restarts: int = 0  # times the seqs began again (a restarted or looping source)


@dataclasses.dataclass
class _Pending:
    first_arrival_s: float
    vo: VoPose | None = None
    heading: Heading | None = None
    looming: Looming | None = None

    def complete(self) -> bool:
        return self.vo is not None and self.heading is not None and self.looming is not None


class ObserverCore:
    """``update(msg, now_s) -> [FusedState]`` per received message; ``poll(now_s)`` for timeouts."""

    def __init__(self, config: ObserverConfig | None = None, clock=time.monotonic) -> None:
        self.config = config or ObserverConfig()
        self.clock = clock
        self.observer = HighGainObserver(self.config.gains, self.config.dt_s)
        self._pending: dict[int, _Pending] = {}
        self._last_seq = -1
        self._last_usable_s: dict[str, float] = {}  # input -> frame time it last gave a measurement
        self.counters = JoinCounters()
        self.latest: FusedState | None = None
        self._R_world_cam = R_world_body(self.observer.phi, self.observer.theta) @ R_BODY_CAM
        self._R_last_vo = self._R_world_cam  # the VO's world starts at the first camera, so do we
        self._d_hat = self._R_world_cam[:, 2]

    def update(self, message: Message, now_s: float | None = None) -> list[FusedState]:
        now_s = self.clock() if now_s is None else now_s
        field = {VoPose: "vo", Heading: "heading", Looming: "looming"}[type(message)]
        if message.seq <= self._last_seq:
            if self._last_seq - message.seq <= RESTART_SEQS:
                self.counters.late += 1
                return self.poll(now_s)
            self._restart()  # the seqs began again: a restarted or looping source
        pending = self._pending.setdefault(message.seq, _Pending(now_s))
        setattr(pending, field, message)
        return self.poll(now_s)

    def _restart(self) -> None:
        log.warning("observer: seq went back from %d: a new run, so the estimate starts over", self._last_seq)
        self.counters.restarts += 1
        self.observer = HighGainObserver(self.config.gains, self.config.dt_s)
        self._pending.clear()
        self._last_seq = -1
        self._last_usable_s.clear()
        self._R_world_cam = self._R_last_vo = (
            R_world_body(self.observer.phi, self.observer.theta) @ R_BODY_CAM
        )
        self._d_hat = self._R_world_cam[:, 2]

    def poll(self, now_s: float | None = None) -> list[FusedState]:
        """Step every seq whose join is complete or timed out (and every older one), in order."""
        now_s = self.clock() if now_s is None else now_s
        ready = [
            s
            for s, p in self._pending.items()
            if p.complete() or now_s - p.first_arrival_s >= self.config.join_timeout_s
        ]
        if len(self._pending) > PENDING_MAX:
            ready.append(min(self._pending))
        if not ready:
            return []
        newest_ready = max(ready)
        out = []
        for seq in sorted(s for s in self._pending if s <= newest_ready):
            out.append(self._step(seq, self._pending.pop(seq)))
        return out

    def _step(self, seq: int, p: _Pending) -> FusedState:
        c = self.counters
        c.stepped += 1
        if p.complete():
            c.complete += 1
        else:
            c.timed_out += 1
        stamp_ns = next(m.stamp_ns for m in (p.vo, p.heading, p.looming) if m is not None)
        t_s = stamp_ns / 1e9

        p_m = R_world_cam = None
        if p.vo is not None and p.vo.state is TrackingState.TRACKING:
            p_m = p.vo.T_world_cam[:3, 3]
            R_world_cam = self._R_last_vo = p.vo.T_world_cam[:3, :3]
        d_m = None
        if p.heading is not None and p.heading.valid:
            d_m = (R_world_cam if R_world_cam is not None else self._R_last_vo) @ p.heading.d_cam
        v_tilde = None
        if p.looming is not None and p.looming.valid:
            v_tilde = getattr(p.looming, self.config.speed_cue)

        p_m, d_m, v_tilde = self._usable(p_m, d_m, v_tilde)
        state = self.observer.update(t_s, p_m=p_m, d_m=d_m, v_tilde=v_tilde)
        if R_world_cam is not None:
            self._R_world_cam = R_world_cam
        else:  # the camera turns with the fused forward axis while the VO cannot say
            self._R_world_cam = turned_with(self._R_world_cam, self._d_hat, state.direction)
        self._d_hat = state.direction
        for name, usable in zip(INPUTS, state.measured, strict=True):
            if usable:
                self._last_usable_s[name] = t_s
        self._last_seq = seq
        self.latest = self._fused(seq, stamp_ns, state)
        return self.latest

    def _usable(self, p_m, d_m, v_tilde):
        """Each measurement, or None where it cannot be used; one bad input never drops the others."""
        if p_m is not None and not np.isfinite(p_m).all():
            p_m, self.counters.invalid = None, self.counters.invalid + 1
        if d_m is not None and not (np.isfinite(d_m).all() and np.linalg.norm(d_m) > 1e-9):
            d_m, self.counters.invalid = None, self.counters.invalid + 1
        if v_tilde is not None and not np.isfinite(v_tilde):
            v_tilde, self.counters.invalid = None, self.counters.invalid + 1
        return p_m, d_m, v_tilde

    def status_at(self, t_s: float) -> ObserverStatus:
        """The health of the estimate at frame time ``t_s``."""
        if not self.observer.initialised:
            return ObserverStatus.INITIALIZING
        age = {name: t_s - self._last_usable_s.get(name, -np.inf) for name in INPUTS}
        if min(age["vo"], age["heading"]) > self.config.lost_after_s:
            return ObserverStatus.LOST
        if max(age.values()) > self.config.stale_after_s:
            return ObserverStatus.DEGRADED
        return ObserverStatus.OK

    def _fused(self, seq: int, stamp_ns: int, s: ObserverState) -> FusedState:
        i = s.innovations
        return FusedState(
            seq,
            stamp_ns,
            s.position,
            s.phi,
            s.theta,
            s.direction,
            self._R_world_cam,
            s.speed,
            s.kappa,
            Innovations(np.array(i.e_p), i.e_par, np.array(i.e_perp), np.array(i.e_d), i.r_v),
            self.status_at(stamp_ns / 1e9),
        )


def live_status(status: ObserverStatus, seconds_since_update: float | None, stale_s: float, lost_s: float):
    """The stepped status, downgraded when the observer has stopped stepping for a while (wall time).

    The stepped status judges the inputs the observer got; this judges the ones it stopped getting.
    """
    quiet = seconds_since_update or 0.0
    if quiet > lost_s:
        return ObserverStatus.LOST
    if quiet > stale_s and status is ObserverStatus.OK:
        return ObserverStatus.DEGRADED
    return status


def turned_with(R_world_cam: np.ndarray, d_from: np.ndarray, d_to: np.ndarray) -> np.ndarray:
    """``R_world_cam`` turned by the smallest rotation that takes ``d_from`` to ``d_to``."""
    turn, _ = Rotation.align_vectors([d_to], [d_from])
    u, _, vt = np.linalg.svd(turn.as_matrix() @ R_world_cam)  # exactly orthonormal over many steps
    return u @ vt


class TrajectoryLog:
    """The fused states so far (bounded), written by the service loop, read by the REST threads."""

    def __init__(self, maxlen: int = 200_000, clock=time.monotonic) -> None:
        self._states: collections.deque[FusedState] = collections.deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self._clock = clock
        self._appended_s: float | None = None

    def append(self, state: FusedState) -> None:
        with self._lock:
            self._states.append(state)
            self._appended_s = self._clock()

    def seconds_since_update(self) -> float | None:
        """Wall time since the observer last stepped; None before the first step."""
        with self._lock:
            return None if self._appended_s is None else self._clock() - self._appended_s

    def latest(self) -> FusedState | None:
        with self._lock:
            return self._states[-1] if self._states else None

    def since(self, stamp_ns: int, limit: int) -> list[FusedState]:
        with self._lock:
            snapshot = list(self._states)
        return [s for s in snapshot if s.stamp_ns > stamp_ns][:limit]

    def __len__(self) -> int:
        with self._lock:
            return len(self._states)
