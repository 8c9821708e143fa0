"""The observer service's pure steps: join each frame's VO pose, heading and looming cue by seq,
turn them into the estimator's measurements, step it, and say how healthy the estimate is.

Joining: a frame's three messages come from different services at different
delays. A seq is stepped once all three are in, or once ``join_timeout_s``
(wall time) has passed since its first message arrived, so that one late or
dead stream never stalls the others; whatever is still missing is then absent
from that step. Steps run in seq order (the observer integrates forward in
time), so a message for a seq already stepped is counted as late and dropped.

Repeated, out-of-order and stale input (each counted in :class:`JoinCounters`,
which ``/health`` shows under ``observer.join``):

- a *duplicate*, a second message of the same input for a seq (pending or
  stepped), is dropped and the first one kept: no seq is stepped twice;
- a *late* message, for a seq at or before the last step (and not newer by
  its stamp), is dropped: nothing goes back in time;
- a message whose stamp differs from the stamp its seq already has
  (``stamp_mismatch``) is dropped: two runs or a bad publisher, not one frame;
- a message far from the run (more than ``RESTART_SEQS`` seqs behind or ahead
  of the last step), or at an older seq but with a newer stamp than the last
  step (a restarted source), is *held*. Held messages become a new run once
  they confirm each other: two inputs for one seq, or ``CONFIRM_SEQS`` seqs
  within ``RESTART_SEQS`` of each other, all stamped after the last step (so
  one input lagging far behind, its stamps old, never confirms a restart).
  Behind, the estimate then starts over
  (``restarts``: a looping or restarted source); ahead, the run jumps
  (``jumps``: the pipeline stalled). A held message that is not confirmed
  within ``HOLD_S`` is dropped as ``stale``, so one stray message (a replayed
  old one, a hostile seq of 2**63-1) can neither restart nor derail the run;
- stamps: the estimator integrates the time between the stamps of successive
  steps. A stamp before the previous step's, or more than ``MAX_STAMP_JUMP_S``
  after it, is a jump of the source's clock (``stamp_jumps``): that step
  integrates one nominal ``dt`` and later stamps are read relative to the
  jump, so a single stamp in the far future cannot freeze the estimate (every
  later step would otherwise integrate nothing) and one in the past cannot
  make it coast. A stamp equal to the previous one integrates nothing;
- a measurement that is not finite, or beyond ``MAX_MEASUREMENT`` (1 km, or
  1 km/s: no VO or looming cue means that), or a heading behind the camera
  (``d_cam`` z <= 0: every ray through the image has z > 0, so every
  vanishing direction does), is ``invalid`` and left out of its step. (One
  such heading once set the estimate exactly opposite the true direction,
  where the gradient law has no gradient, and it never turned back); should
  the estimate itself ever stop being finite, it is started afresh
  (``diverged``) and that step publishes nothing.

Measurements (the paper's ``p_m``, ``d_m``, ``v_tilde``):

- ``p_m``: the VO position, only while the VO says it is tracking;
- ``d_m``: the heading's camera-frame direction, rotated into the world with
  the VO's orientation of the same frame, ``d_world = R_world_cam(VO) d_cam``;
  while the VO is not tracking, with the last orientation it gave (the camera
  is taken not to have turned since);
- ``v_tilde``: one looming cue, chosen by ``speed_cue`` (the depth-aware
  ``speed_mm_s`` by default, the paper's ``rho_dot_median`` if asked).

Orientation: the estimator has the paper's roll-free forward axis
``d_hat(phi, theta)`` only, the direction the tip travels along the airway.
The camera is not pointed exactly along it (the tip bends, wobbles, nears a
wall), and near ``theta = 0`` the model's roll, set by ``phi``, is noise. So
the published camera orientation ``R_world_cam`` is the VO's: while it tracks,
its pose's; while it does not, the last one it gave, as the VO itself holds it.
Two alternatives were measured and dropped. Turning the VO's camera axis onto
``d_hat``: RPE rose from 4.8 to 7.4 deg on seed 102, because the heading is
the airway's direction, not the camera's. Turning the held orientation with
``d_hat`` during a loss: the VO's next map starts at its own last good pose,
so the published orientation snapped back when it did, and the fused RPE
was above the VO's (Table I, drift gains: 8.2 against 7.5 deg).

Map-aided mode (``--airway``): each stepped join also goes to a
:class:`~services.observer.map_mode.MapNavigator`, the particle filter over the airway map, whose
answer (pose in the map frame, branch, confidence) rides on the same ``FusedState`` as ``map``.
The two estimates share their measurements and nothing else: the map-free one stays in the VO's
world, as the paper has it. A new run (seqs begin again) starts both afresh.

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
import math
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Literal

import numpy as np

from services.observer.estimator import HighGainObserver, ObserverGains, ObserverState
from shared.errors import MessageError
from shared.geometry import R_BODY_CAM, R_world_body
from shared.messages import (
    FusedState,
    Heading,
    Innovations,
    Looming,
    MapPose,
    Message,
    ObserverStatus,
    TrackingState,
    VoPose,
)

if TYPE_CHECKING:  # the map mode's module imports the map; the map-free observer needs neither
    from services.observer.map_mode import MapNavigator

log = logging.getLogger(__name__)

SpeedCue = Literal["speed_mm_s", "rho_dot_median", "rho_rate_median"]
INPUTS = ("vo", "heading", "looming")
PENDING_MAX = 256  # seqs waiting for their join; beyond this the oldest is stepped at once
RESTART_SEQS = 64  # a message this many seqs from the last step belongs to another run, not this one
CONFIRM_SEQS = (
    3  # held seqs (near each other, stamped later) that confirm a new run; or two inputs of one seq
)
HOLD_S = 1.0  # wall time a held message waits for its run to be confirmed
HOLD_MAX = 32  # held messages kept at most
STEPPED_MEMORY = 2 * RESTART_SEQS  # stepped seqs whose inputs are remembered, to tell duplicates from late
MAX_STAMP_JUMP_S = 10.0  # a step this far past the previous one's stamp (or before it) is a clock jump
MAX_MEASUREMENT = 1e6  # |p_m| components (mm) and |v_tilde| beyond this are not measurements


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
    duplicates: int = 0  # a second message of the same input for one seq; the first is kept
    stamp_mismatch: int = 0  # a message whose stamp differs from its seq's other messages
    stale: int = 0  # held (far from the run, or a newer stamp at an older seq) and never confirmed
    invalid: int = 0  # measurements dropped as unusable (non-finite, implausible, zero direction)
    restarts: int = 0  # times the seqs began again (a restarted or looping source)
    jumps: int = 0  # times the seqs jumped far ahead (the pipeline stalled)
    stamp_jumps: int = 0  # steps whose stamp went backwards or leapt forward
    diverged: int = 0  # times the estimate stopped being finite and was started afresh
    map_errors: int = 0  # steps whose map-aided estimate failed (the map-free one still published)


@dataclasses.dataclass
class _Pending:
    first_arrival_s: float
    stamp_ns: int
    vo: VoPose | None = None
    heading: Heading | None = None
    looming: Looming | None = None

    def complete(self) -> bool:
        return self.vo is not None and self.heading is not None and self.looming is not None


class ObserverCore:
    """``update(msg, now_s) -> [FusedState]`` per received message; ``poll(now_s)`` for timeouts."""

    def __init__(
        self,
        config: ObserverConfig | None = None,
        clock=time.monotonic,
        navigator: Callable[[], MapNavigator] | None = None,
    ) -> None:
        """``navigator`` makes the map-aided estimator (``--airway``): a fresh one per run."""
        self.config = config or ObserverConfig()
        self.clock = clock
        self._new_navigator = navigator
        self.counters = JoinCounters()
        self.latest: FusedState | None = None
        self._pending: dict[int, _Pending] = {}
        self._held: list[tuple[float, str, Message]] = []  # (arrival, input, message) of another run
        self._offered: dict | None = None  # a checkpoint to take up at the first message, if it fits
        self.resumed = False  # whether this core went on from a checkpoint
        self._start()

    def _start(self) -> None:
        """A fresh estimate and join: at construction, and when the seqs begin again."""
        self.observer = HighGainObserver(self.config.gains, self.config.dt_s)
        self.navigator = None if self._new_navigator is None else self._new_navigator()
        self._positioned = False  # whether the estimate has had a position measurement yet
        self._pending.clear()
        self._stepped: collections.OrderedDict[int, set[str]] = collections.OrderedDict()
        self._last_seq = -1
        self._last_stamp_ns = -1
        self._last_stamp_s: float | None = None  # the previous step's stamp, s
        self._time_offset_s = 0.0  # stamp time minus observer time, grown by clock jumps
        self._last_usable_s: dict[str, float] = {}  # input -> observer time it last gave a measurement
        # The VO's last tracked orientation: published as the camera's, and it turns the heading
        # into the world. The VO's world starts at the first camera, so do we.
        self._R_world_cam = R_world_body(self.observer.phi, self.observer.theta) @ R_BODY_CAM

    def snapshot(self) -> dict:
        """The estimate and what the next step needs of the last one, in plain values: a checkpoint.

        The join (pending and held messages) is not kept: a restart loses those frames anyway.
        """
        return {
            "observer": self.observer.state_dict(),
            "positioned": self._positioned,
            "last_seq": self._last_seq,
            "last_stamp_ns": self._last_stamp_ns,
            "last_stamp_s": self._last_stamp_s,
            "time_offset_s": self._time_offset_s,
            "last_usable_s": dict(self._last_usable_s),
            "R_world_cam": self._R_world_cam.tolist(),
            "latest": None if self.latest is None else self.latest.to_msgpack(),
            "map": None if self.navigator is None else self.navigator.state_dict(),
        }

    def offer_checkpoint(self, snapshot: dict) -> None:
        """Go on from ``snapshot`` if the first message that arrives belongs to its run (see
        :meth:`_same_run`); otherwise start afresh as without one."""
        self._offered = snapshot

    @staticmethod
    def _same_run(snapshot: dict, message: Message) -> bool:
        """The run went on: a later seq, stamped after the checkpoint's last step by less than a
        clock jump. A new run starts its seqs again (and a simulator its stamps), so it never
        passes; neither does a late message of the old run, which a fresh subscriber does not get."""
        gap_s = (message.stamp_ns - int(snapshot["last_stamp_ns"])) / 1e9
        return message.seq > int(snapshot["last_seq"]) and 0 < gap_s <= MAX_STAMP_JUMP_S

    def _take_up_offer(self, message: Message) -> None:
        snapshot, self._offered = self._offered, None
        try:
            if not self._same_run(snapshot, message):
                log.info("observer: the checkpoint is of another run (seq %d); starting afresh", message.seq)
                return
            self._restore(snapshot)
        except (KeyError, TypeError, ValueError) as exc:  # a damaged checkpoint costs only itself
            log.warning("observer: checkpoint not usable (%r); starting afresh", exc)
            self._start()
            return
        self.resumed = True
        log.warning("observer: resumed from the checkpoint at seq %d", self._last_seq)

    def _restore(self, snapshot: dict) -> None:
        def rotation(name: str) -> np.ndarray:
            R = np.asarray(snapshot[name], dtype=np.float64).reshape(3, 3)
            if not (np.isfinite(R).all() and np.allclose(R @ R.T, np.eye(3), atol=1e-6)):
                raise ValueError(f"{name} is not a rotation")
            return R

        self.observer.load_state_dict(snapshot["observer"])
        self._R_world_cam = rotation("R_world_cam")
        self._positioned = bool(snapshot["positioned"])
        self._last_seq, self._last_stamp_ns = int(snapshot["last_seq"]), int(snapshot["last_stamp_ns"])
        last_stamp_s = snapshot["last_stamp_s"]
        self._last_stamp_s = None if last_stamp_s is None else float(last_stamp_s)
        self._time_offset_s = float(snapshot["time_offset_s"])
        self._last_usable_s = {str(k): float(v) for k, v in snapshot["last_usable_s"].items() if k in INPUTS}
        if snapshot["latest"] is not None:
            self.latest = FusedState.from_msgpack(snapshot["latest"])
        if self.navigator is not None:  # a checkpoint without the map estimate: all starts afresh
            if snapshot.get("map") is None:
                raise ValueError("the checkpoint has no map-aided estimate")
            self.navigator.load_state_dict(snapshot["map"])

    def update(self, message: Message, now_s: float | None = None) -> list[FusedState]:
        now_s = self.clock() if now_s is None else now_s
        field = {VoPose: "vo", Heading: "heading", Looming: "looming"}[type(message)]
        if self._offered is not None:
            self._take_up_offer(message)
        if self._other_run(message):
            return self._hold(field, message, now_s)
        out = self._accept(field, message, now_s)
        return out + self.poll(now_s)

    def _anchor(self) -> int | None:
        """The seq the run is at: the last step's, or before any step the first one waiting."""
        if self._last_seq >= 0:
            return self._last_seq
        return min(self._pending) if self._pending else None

    def _other_run(self, message: Message) -> bool:
        """Far from the run, either way, or at an older seq with a newer stamp than the last step."""
        anchor = self._anchor()
        if anchor is None:
            return False
        if abs(message.seq - anchor) > RESTART_SEQS:
            return True
        return message.seq <= self._last_seq and message.stamp_ns > self._last_stamp_ns

    def _accept(self, field: str, message: Message, now_s: float) -> list[FusedState]:
        c = self.counters
        if message.seq <= self._last_seq:
            if field in self._stepped.get(message.seq, ()):
                c.duplicates += 1
            else:
                c.late += 1
            return []
        pending = self._pending.get(message.seq)
        if pending is None:
            pending = self._pending[message.seq] = _Pending(now_s, message.stamp_ns)
        elif getattr(pending, field) is not None:
            c.duplicates += 1
            return []
        elif message.stamp_ns != pending.stamp_ns:
            c.stamp_mismatch += 1
            return []
        setattr(pending, field, message)
        return []

    def _hold(self, field: str, message: Message, now_s: float) -> list[FusedState]:
        """Keep a message of another run until more of that run confirms it (see the module doc)."""
        self._expire_held(now_s)
        self._held.append((now_s, field, message))
        if len(self._held) > HOLD_MAX:
            self._held.pop(0)
            self.counters.stale += 1
        run = [(t, f, m) for t, f, m in self._held if abs(m.seq - message.seq) <= RESTART_SEQS]
        same_seq = {f for _, f, m in run if m.seq == message.seq}
        newer = [m for _, _, m in run if m.stamp_ns > self._last_stamp_ns]
        if len(same_seq) < 2 and len({m.seq for m in newer}) < CONFIRM_SEQS:
            return self.poll(now_s)
        self._held = [h for h in self._held if all(h is not r for r in run)]
        self.counters.stale += len(self._held)  # of yet another run: dropped with this one's start
        self._held.clear()
        out: list[FusedState] = []
        if min(m.seq for _, _, m in run) <= self._anchor():
            log.warning(
                "observer: seq went back from %d to %d: a new run, so the estimate starts over",
                self._last_seq,
                message.seq,
            )
            self.counters.restarts += 1
            self._start()
        else:
            log.warning(
                "observer: seq jumped from %d to %d: the run goes on there", self._last_seq, message.seq
            )
            self.counters.jumps += 1
            first = min(m.seq for _, _, m in run)
            out += self._flush(below=first)  # what the old run still had waiting comes first
            self._last_seq = max(self._last_seq, first - 1)
        for arrival_s, f, m in sorted(run, key=lambda h: h[2].seq):
            out += self._accept(f, m, arrival_s)
        return out + self.poll(now_s)

    def _expire_held(self, now_s: float) -> None:
        kept = [h for h in self._held if now_s - h[0] < HOLD_S]
        self.counters.stale += len(self._held) - len(kept)
        self._held = kept

    def _flush(self, below: int) -> list[FusedState]:
        """Step every pending seq before ``below`` now, in order."""
        out = []
        for seq in sorted(s for s in self._pending if s < below):
            state = self._step(seq, self._pending.pop(seq))
            if state is not None:
                out.append(state)
        return out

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
        self._expire_held(now_s)
        if not ready:
            return []
        newest_ready = max(ready)
        out = []
        for seq in sorted(s for s in self._pending if s <= newest_ready):
            state = self._step(seq, self._pending.pop(seq))
            if state is not None:
                out.append(state)
        return out

    def _observer_time(self, stamp_ns: int) -> float:
        """The step's time for the estimator: its stamp, less the source's clock jumps so far."""
        t_s = stamp_ns / 1e9
        if self._last_stamp_s is not None:
            gap = t_s - self._last_stamp_s
            if gap < 0 or gap > MAX_STAMP_JUMP_S:
                self.counters.stamp_jumps += 1
                if self.counters.stamp_jumps <= 10 or self.counters.stamp_jumps % 1000 == 0:
                    log.warning("observer: stamps jumped by %.3g s; stepping one dt across it", gap)
                self._time_offset_s += gap - self.config.dt_s
        self._last_stamp_s = t_s
        return t_s - self._time_offset_s

    def _step(self, seq: int, p: _Pending) -> FusedState | None:
        c = self.counters
        c.stepped += 1
        if p.complete():
            c.complete += 1
        else:
            c.timed_out += 1
        stamp_ns = p.stamp_ns
        t_s = self._observer_time(stamp_ns)
        self._last_seq, self._last_stamp_ns = seq, stamp_ns
        self._stepped[seq] = {f for f in INPUTS if getattr(p, f) is not None}
        while len(self._stepped) > STEPPED_MEMORY:
            self._stepped.popitem(last=False)

        p_m = None
        if p.vo is not None and p.vo.state is TrackingState.TRACKING:
            p_m = p.vo.T_world_cam[:3, 3]
            self._R_world_cam = p.vo.T_world_cam[:3, :3]
        d_m = None
        if p.heading is not None and p.heading.valid:
            if p.heading.d_cam[2] > 0:
                d_m = self._R_world_cam @ p.heading.d_cam
            else:  # behind the camera: no ray through the image has z <= 0, so no vanishing point does
                c.invalid += 1
        v_tilde = None
        if p.looming is not None and p.looming.valid:
            v_tilde = getattr(p.looming, self.config.speed_cue)

        p_m, d_m, v_tilde = self._usable(p_m, d_m, v_tilde)
        if p_m is not None and not self._positioned:
            # An estimate starts at its first position measurement. At a cold start that is about
            # the origin anyway; an observer restarted mid-run (kill -9, the launcher brings it back)
            # would otherwise pull the tip from the origin to the VO's position (seen: 17 mm in 1 s).
            self.observer.p = [float(x) for x in p_m]
            self._positioned = True
        state = self.observer.update(t_s, p_m=p_m, d_m=d_m, v_tilde=v_tilde)
        if not _finite(state):  # unreachable with bounded measurements; a service must not die of it
            c.diverged += 1
            log.warning("observer: the estimate stopped being finite at seq %d; starting it afresh", seq)
            self.observer = HighGainObserver(self.config.gains, self.config.dt_s)
            self._positioned = False
            return None
        for name, usable in zip(INPUTS, state.measured, strict=True):
            if usable:
                self._last_usable_s[name] = t_s
        self.latest = self._fused(seq, stamp_ns, t_s, state, self._map_step(seq, t_s, p))
        return self.latest

    def _map_step(self, seq: int, t_s: float, p: _Pending) -> MapPose | None:
        """The map-aided estimate of the same join; a failure costs it alone, never the fused state."""
        if self.navigator is None:
            return None
        try:
            return self.navigator.step(t_s, p.vo, p.heading, p.looming, self.config.speed_cue)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError, MessageError):
            self.counters.map_errors += 1
            if self.counters.map_errors <= 10 or self.counters.map_errors % 1000 == 0:
                log.warning("observer: the map-aided estimate failed at seq %d", seq, exc_info=True)
            return None

    def _usable(self, p_m, d_m, v_tilde):
        """Each measurement, or None where it cannot be used; one bad input never drops the others."""
        if p_m is not None and not (np.isfinite(p_m).all() and np.abs(p_m).max() <= MAX_MEASUREMENT):
            p_m, self.counters.invalid = None, self.counters.invalid + 1
        if d_m is not None and not (np.isfinite(d_m).all() and np.linalg.norm(d_m) > 1e-9):
            d_m, self.counters.invalid = None, self.counters.invalid + 1
        if v_tilde is not None and not (np.isfinite(v_tilde) and abs(v_tilde) <= MAX_MEASUREMENT):
            v_tilde, self.counters.invalid = None, self.counters.invalid + 1
        return p_m, d_m, v_tilde

    def status_at(self, t_s: float) -> ObserverStatus:
        """The health of the estimate at observer time ``t_s`` (the stamp, less any clock jumps)."""
        if not self.observer.initialised:
            return ObserverStatus.INITIALIZING
        age = {name: t_s - self._last_usable_s.get(name, -np.inf) for name in INPUTS}
        if min(age["vo"], age["heading"]) > self.config.lost_after_s:
            return ObserverStatus.LOST
        if max(age.values()) > self.config.stale_after_s:
            return ObserverStatus.DEGRADED
        return ObserverStatus.OK

    def _fused(
        self, seq: int, stamp_ns: int, t_s: float, s: ObserverState, map_pose: MapPose | None = None
    ) -> FusedState:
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
            self.status_at(t_s),
            map_pose,
        )


def _finite(s: ObserverState) -> bool:
    i = s.innovations
    values = (*s.p, s.phi, s.theta, s.speed, s.kappa, *i.e_p, i.e_par, *i.e_perp, *i.e_d, i.r_v)
    return all(map(math.isfinite, values))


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
