"""The observer service's pure steps: join each frame's inputs by seq (:mod:`services.observer.join`),
turn them into measurements (:mod:`services.observer.measurements`), step the high-gain observer,
and say how healthy the estimate is.

Stamps: the estimator integrates the time between the stamps of successive steps. A stamp before
the previous step's, or more than ``MAX_STAMP_JUMP_S`` after it, is a jump of the source's clock
(``stamp_jumps``): that step integrates one nominal ``dt`` and later stamps are read relative to
the jump, so a single stamp in the far future cannot freeze the estimate (every later step would
otherwise integrate nothing) and one in the past cannot make it coast. A stamp equal to the
previous one integrates nothing. Should the estimate itself ever stop being finite, it is started
afresh (``diverged``) and that step publishes nothing.

Orientation: the estimator has the paper's roll-free forward axis ``d_hat(phi, theta)`` only, the
direction the tip travels along the airway, so the published camera orientation ``R_world_cam``
is the VO's: while it tracks, its pose's; while it does not, the last one it gave (see
docs/decisions.md, "The published orientation is the VO's, not turned onto the heading").

Map-aided mode (``--airway``): each stepped join also goes to a
:class:`~services.observer.map_mode.MapNavigator`, the particle filter over the airway map, whose
answer (pose in the map frame, branch, confidence) rides on the same ``FusedState`` as ``map``.
The two estimates share their measurements and nothing else: the map-free one stays in the VO's
world, as the paper has it. A new run (seqs begin again) starts both afresh.

Status: ``initializing`` until the first heading; ``lost`` when neither a VO position nor a
heading has been usable for ``lost_after_s``; ``degraded`` when any of the three inputs has been
unusable for more than ``stale_after_s``; ``ok`` otherwise. Staleness is measured on the frames'
own stamps, so a replay faster than real time is judged like the live run.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from services.observer.estimator import HighGainObserver, ObserverGains, ObserverState
from services.observer.join import INPUTS, JoinCounters, Joined, SeqJoin
from services.observer.measurements import SpeedCue, measurements_of
from shared.errors import MessageError
from shared.geometry import R_BODY_CAM, R_world_body
from shared.messages import FusedState, Innovations, MapPose, Message, ObserverStatus

if TYPE_CHECKING:  # the map mode's module imports the map; the map-free observer needs neither
    from services.observer.map_mode import MapNavigator

log = logging.getLogger(__name__)

MAX_STAMP_JUMP_S = 10.0  # a step this far past the previous one's stamp (or before it) is a clock jump


@dataclasses.dataclass(frozen=True)
class ObserverConfig:
    gains: ObserverGains = ObserverGains()
    dt_s: float = 0.05
    speed_cue: SpeedCue = "speed_mm_s"
    join_timeout_s: float = 0.25
    stale_after_s: float = 0.5
    lost_after_s: float = 2.0


class ObserverCore:
    """``update(msg, now_s) -> [FusedState]`` per received message; ``poll(now_s)`` for timeouts."""

    def __init__(
        self,
        config: ObserverConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        navigator: Callable[[], MapNavigator] | None = None,
    ) -> None:
        """``navigator`` makes the map-aided estimator (``--airway``): a fresh one per run."""
        self.config = config or ObserverConfig()
        self.clock = clock
        self._new_navigator = navigator
        self.counters = JoinCounters()
        self.join: SeqJoin[FusedState] = SeqJoin(
            self.config.join_timeout_s, self.counters, step=self._step, new_run=self._start_estimate
        )
        self.latest: FusedState | None = None
        self._offered: dict | None = None  # a checkpoint to take up at the first message, if it fits
        self.resumed = False  # whether this core went on from a checkpoint
        self._start_estimate()

    def _start(self) -> None:
        """A fresh join and estimate."""
        self.join.reset()
        self._start_estimate()

    def _start_estimate(self) -> None:
        """A fresh estimate: at construction, and when the seqs begin again."""
        self.observer = HighGainObserver(self.config.gains, self.config.dt_s)
        self.navigator = None if self._new_navigator is None else self._new_navigator()
        self._positioned = False  # whether the estimate has had a position measurement yet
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
            "last_seq": self.join.last_seq,
            "last_stamp_ns": self.join.last_stamp_ns,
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

    def _take_up_offer(self, snapshot: dict, message: Message) -> None:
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
        log.warning("observer: resumed from the checkpoint at seq %d", self.join.last_seq)

    def _restore(self, snapshot: dict) -> None:
        def rotation(name: str) -> np.ndarray:
            R = np.asarray(snapshot[name], dtype=np.float64).reshape(3, 3)
            if not (np.isfinite(R).all() and np.allclose(R @ R.T, np.eye(3), atol=1e-6)):
                raise ValueError(f"{name} is not a rotation")
            return R

        self.observer.load_state_dict(snapshot["observer"])
        self._R_world_cam = rotation("R_world_cam")
        self._positioned = bool(snapshot["positioned"])
        self.join.resume_at(int(snapshot["last_seq"]), int(snapshot["last_stamp_ns"]))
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
        """One VO pose, heading or looming message; the fused states of every seq it lets go."""
        now_s = self.clock() if now_s is None else now_s
        if self._offered is not None:
            snapshot, self._offered = self._offered, None
            self._take_up_offer(snapshot, message)
        return self.join.offer(message, now_s)

    def poll(self, now_s: float | None = None) -> list[FusedState]:
        """The fused states of every seq whose join is complete or timed out (and every older one)."""
        return self.join.poll(self.clock() if now_s is None else now_s)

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

    def _step(self, joined: Joined) -> FusedState | None:
        c = self.counters
        t_s = self._observer_time(joined.stamp_ns)
        m = measurements_of(joined, self._R_world_cam, self.config.speed_cue)
        self._R_world_cam = m.R_world_cam
        c.invalid += m.invalid
        if m.p_m is not None and not self._positioned:
            # An estimate starts at its first position measurement. At a cold start that is about
            # the origin anyway; an observer restarted mid-run (kill -9, the launcher brings it back)
            # would otherwise pull the tip from the origin to the VO's position (seen: 17 mm in 1 s).
            self.observer.p = [float(x) for x in m.p_m]
            self._positioned = True
        state = self.observer.update(t_s, p_m=m.p_m, d_m=m.d_m, v_tilde=m.v_tilde)
        if not _finite(state):  # unreachable with bounded measurements; a service must not die of it
            c.diverged += 1
            log.warning(
                "observer: the estimate stopped being finite at seq %d; starting it afresh", joined.seq
            )
            self.observer = HighGainObserver(self.config.gains, self.config.dt_s)
            self._positioned = False
            return None
        for name, usable in zip(INPUTS, state.measured, strict=True):
            if usable:
                self._last_usable_s[name] = t_s
        self.latest = self._fused(joined, t_s, state, self._map_step(joined, t_s))
        return self.latest

    def _map_step(self, joined: Joined, t_s: float) -> MapPose | None:
        """The map-aided estimate of the same join; a failure costs it alone, never the fused state."""
        if self.navigator is None:
            return None
        try:
            return self.navigator.step(t_s, joined.vo, joined.heading, joined.looming, self.config.speed_cue)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError, MessageError):
            self.counters.map_errors += 1
            if self.counters.map_errors <= 10 or self.counters.map_errors % 1000 == 0:
                log.warning("observer: the map-aided estimate failed at seq %d", joined.seq, exc_info=True)
            return None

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

    def _fused(self, joined: Joined, t_s: float, s: ObserverState, map_pose: MapPose | None) -> FusedState:
        i = s.innovations
        return FusedState(
            joined.seq,
            joined.stamp_ns,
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
