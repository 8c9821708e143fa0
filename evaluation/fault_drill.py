"""A fault drill: the live pipeline under the launcher's supervision, each service killed with SIGKILL
in turn, and how the rest of the pipeline and the REST answer behave until it is back.

:func:`run_drill` runs it, :func:`kill_and_watch` measures one victim. Estimation is never
touched: this only kills processes and reads what they publish.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import tempfile
import threading
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from evaluation.probes import PoseProbe, poll_until, steady_ok
from shared import launcher
from shared.keys import KeySpace
from shared.processes import free_ports
from shared.recording import iter_recorded

log = logging.getLogger(__name__)

VICTIMS = ("detector", "depth", "vo", "observer", "recorder", "source")
NOT_OK = ("degraded", "lost")


class AliveWatch:
    """When each service's liveliness token appeared, from a Zenoh liveliness subscriber."""

    def __init__(self, session, keys: KeySpace) -> None:
        import zenoh

        self.appeared: dict[str, list[float]] = {}
        self._zenoh = zenoh
        self._subscriber = session.liveliness().declare_subscriber(
            keys.alive_all(), self._on_sample, history=True
        )

    def _on_sample(self, sample) -> None:
        if sample.kind == self._zenoh.SampleKind.PUT:
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            self.appeared.setdefault(name, []).append(time.monotonic())

    def first_after(self, name: str, t: float) -> float | None:
        return next((a for a in self.appeared.get(name, []) if a >= t), None)

    def close(self) -> None:
        self._subscriber.undeclare()


def kill_and_watch(
    victim: str,
    pids: dict[str, int],
    probe: PoseProbe,
    alive: AliveWatch,
    spawned: dict[str, list[float]],
    timeout_s: float,
) -> dict:
    """Kill ``victim`` with SIGKILL and measure, from the kill:

    - ``noticed_s``: until ``/pose`` says ``degraded`` or ``lost`` (or stops answering, for the observer
      itself); the observer must keep serving its last pose meanwhile;
    - ``respawned_s``: until the launcher started the new process (its backoff);
    - ``alive_s``: until the new process announced itself (start-up: imports, models, session);
    - ``resumed_after_alive_s``: from that announcement until ``/pose`` is ``ok`` again on frames newer
      than the last one before the kill (the "pipeline resumes within 2 s" figure).
    """
    before = [p for p in probe.probes if p.code == 200]
    last_seq = before[-1].seq if before else None
    t_kill = time.monotonic()
    wall_kill_ns = time.time_ns()
    os.kill(pids[victim], signal.SIGKILL)
    result: dict = {"victim": victim, "killed_wall_ns": wall_kill_ns}

    respawn = poll_until(lambda: next((t for t in spawned.get(victim, []) if t >= t_kill), None), timeout_s)
    back = poll_until(lambda: alive.first_after(victim, t_kill), timeout_s)
    resumed = (
        poll_until(lambda: steady_ok(probe.probes, back or t_kill, last_seq), timeout_s) if back else None
    )
    during = probe.since(t_kill)
    upto = [p for p in during if resumed is None or p.t <= resumed]
    noticed = next((p.t for p in upto if p.code == 0 or p.status in NOT_OK), None)
    # While the victim is down the observer must keep answering with its last pose (not for itself).
    served = [p for p in upto if p.code == 200]
    result.update(
        noticed_s=None if noticed is None else noticed - t_kill,
        respawned_s=None if respawn is None else respawn - t_kill,
        alive_s=None if back is None else back - t_kill,
        resumed_after_alive_s=None if resumed is None or back is None else max(0.0, resumed - back),
        resumed_s=None if resumed is None else resumed - t_kill,
        pose_answers_while_down=len(served),
        statuses_while_down=sorted({p.status or f"HTTP {p.code}" for p in upto}),
    )
    return result


def recorder_loss(recording: Path, killed_wall_ns: int) -> dict:
    """What the recorder's SIGKILL cost: the killed file read back, its newest message against the kill."""
    rows = list(iter_recorded(recording))
    last_ns = max((r[3] for r in rows), default=None)
    return {
        "killed_file": str(recording),
        "killed_file_messages": len(rows),
        "lost_s": None if last_ns is None else (killed_wall_ns - last_ns) / 1e9,
    }


def run_drill(
    victims: tuple[str, ...] = VICTIMS,
    seed: int = 0,
    settle_s: float = 3.0,
    timeout_s: float = 30.0,
    work_dir: Path | None = None,
    restart: launcher.RestartPolicy | None = None,
) -> dict:
    """Start the pipeline, kill each victim in turn, return every figure (and the recordings).

    ``restart``: the launcher's policy, ``bronchovo up``'s by default.

    The drill runs ``bronchovo up``'s launcher in a thread (restarts on), and watches two things that
    an operator would: the observer's ``GET /pose`` every 50 ms, and every service's liveliness token
    (a Zenoh liveliness subscriber, so a restart is seen the moment the new process announces itself).
    Each victim is measured by :func:`kill_and_watch`; for the recorder, also ``lost_s``
    (:func:`recorder_loss`): how much older the last message in the killed file is than the kill.
    """
    from evaluation.loopback import open_session

    work_dir = Path(work_dir or tempfile.mkdtemp(prefix="bronchovo-faults-"))
    work_dir.mkdir(parents=True, exist_ok=True)
    recording = work_dir / "faults.mcap"
    http_port = free_ports(1)[0]
    keys = KeySpace(scope=f"faults{time.time_ns()}")
    commands = launcher.plan(
        f"sim:{seed}",
        None,
        str(recording),
        scope=keys.scope,
        source_args=("--sim-duration", "600"),
        service_args={"observer": ("--http-port", str(http_port))},
    )
    pids: dict[str, int] = {}
    spawned: dict[str, list[float]] = {}

    def on_spawn(name: str, pid: int) -> None:
        pids[name] = pid
        spawned.setdefault(name, []).append(time.monotonic())

    stop = threading.Event()
    supervisor = threading.Thread(
        target=launcher.run,
        args=(commands, None, str(work_dir / "logs"), stop),
        kwargs={"started": pids.update, "restart": restart or launcher.RestartPolicy(), "on_spawn": on_spawn},
        daemon=True,
    )
    probe = PoseProbe(f"http://127.0.0.1:{http_port}")
    report: dict = {"seed": seed, "work_dir": str(work_dir), "victims": []}
    with open_session(connect=[c.listen for c in commands]) as session:
        alive = AliveWatch(session, keys)
        supervisor.start()
        probe.start()
        try:
            warm = poll_until(lambda: steady_ok(probe.probes, 0.0, None, n=10), 180.0, 0.2)
            if warm is None:
                raise RuntimeError(f"the pipeline never reached status ok; logs in {work_dir / 'logs'}")
            for victim in victims:
                time.sleep(settle_s)
                result = kill_and_watch(victim, pids, probe, alive, spawned, timeout_s)
                if victim == "recorder":
                    result.update(recorder_loss(recording, result["killed_wall_ns"]))
                log.info("%s", result)
                report["victims"].append(result)
            time.sleep(settle_s)
        finally:
            probe.stop()
            stop.set()
            supervisor.join(60.0)
            alive.close()
    report["recordings"] = sorted(str(p) for p in work_dir.glob("faults*.mcap"))
    states = fused_positions([Path(p) for p in report["recordings"]])
    for r in report["victims"]:
        asked = r["victim"] != "source"  # a source restart is a new fly-through: the estimate may move
        r["max_state_step_mm"] = max_step_mm(states, r) if asked else None
        r["restart_step_mm"] = restart_step_mm(states, r) if asked else None
    return report


FRAME_S = 0.1  # the drill's source runs at 10 fps


class FusedRow(NamedTuple):
    log_ns: int
    seq: int
    stamp_ns: int
    p_hat: np.ndarray


def fused_positions(recordings: list[Path]) -> list[FusedRow]:
    """Every recorded fused state's position, in log-time order."""
    from shared.messages import Stream, decode

    rows = []
    for recording in recordings:
        for _key, stream, payload, log_ns, _publish_ns in iter_recorded(recording):
            if stream is Stream.STATE:
                state = decode(stream, payload)
                rows.append(FusedRow(log_ns, state.seq, state.stamp_ns, state.p_hat))
    return sorted(rows, key=lambda r: r.log_ns)


def step_per_frame_mm(a: FusedRow, b: FusedRow) -> float:
    """How far the fused position moved from ``a`` to ``b``, per frame of capture time at 10 fps.

    Per frame, because across a gap (the observer's or the recorder's outage) the tip really moved;
    of capture time rather than per seq, because a source slowed down by a loaded machine spaces its
    frames further apart, and the tip moves further between them.
    """
    frames = max(1.0, (b.stamp_ns - a.stamp_ns) / 1e9 / FRAME_S)
    return float(np.linalg.norm(b.p_hat - a.p_hat)) / frames


def max_step_mm(states: list[FusedRow], result: dict, after_s: float = 3.0) -> float | None:
    """The largest step of the fused position per frame between recorded states, from the kill until
    ``after_s`` after the pipeline resumed. It includes the estimate's own frame-to-frame jitter,
    so it is context for :func:`restart_step_mm`, not the restart's effect alone."""
    if result["resumed_s"] is None:
        return None
    t0 = result["killed_wall_ns"]
    t1 = t0 + int((result["resumed_s"] + after_s) * 1e9)
    window = [r for r in states if t0 <= r.log_ns <= t1]
    steps = [step_per_frame_mm(a, b) for a, b in zip(window, window[1:], strict=False) if b.seq > a.seq]
    return max(steps, default=0.0)


def restart_step_mm(states: list[FusedRow], result: dict) -> float | None:
    """The step per frame from the last fused state recorded before the kill to the first one after
    it that is newer: what the restart itself did to the estimate (for a killed observer, the step
    across its outage)."""
    t0 = result["killed_wall_ns"]
    before = [r for r in states if r.log_ns < t0]
    after = [r for r in states if r.log_ns >= t0 and before and r.seq > before[-1].seq]
    if not before or not after:
        return None
    return step_per_frame_mm(before[-1], after[0])


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.2f}"


def main(victims: tuple[str, ...], seed: int, json_path: str | None, settle_s: float = 3.0) -> int:
    print(
        f"fault drill: the pipeline on sim:{seed} at 10 fps, each of {', '.join(victims)} killed -9 in turn"
    )
    report = run_drill(victims, seed, settle_s=settle_s)
    print(
        "| victim | /pose noticed (s) | respawned (s) | alive again (s) | resumed after alive (s) | "
        "kill to resumed (s) | fused step across the restart (mm/frame) | largest fused step nearby "
        "(mm/frame) | statuses while down |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in report["victims"]:
        print(
            f"| {r['victim']} | {_fmt(r['noticed_s'])} | {_fmt(r['respawned_s'])} | {_fmt(r['alive_s'])} | "
            f"{_fmt(r['resumed_after_alive_s'])} | {_fmt(r['resumed_s'])} | {_fmt(r['restart_step_mm'])} | "
            f"{_fmt(r['max_state_step_mm'])} | "
            f"{', '.join(r['statuses_while_down'])} |"
        )
    for r in report["victims"]:
        if r["victim"] == "recorder":
            print(
                f"recorder: the killed file {r['killed_file']} reads back {r['killed_file_messages']} "
                f"messages; its newest is {_fmt(r['lost_s'])} s older than the kill"
            )
    steps = [r["restart_step_mm"] for r in report["victims"] if r["restart_step_mm"] is not None]
    if steps:
        print(
            f"fused step per frame across the restart, {len(steps)} kills: max {max(steps):.2f} mm, "
            f"median {float(np.median(steps)):.2f} mm; "
            f"{sum(s < 2.0 for s in steps)} of {len(steps)} below 2 mm"
        )
    failed = [r["victim"] for r in report["victims"] if r["resumed_s"] is None]
    print("every victim recovered" if not failed else f"did not recover: {', '.join(failed)}")
    if json_path:
        Path(json_path).write_text(json.dumps(report, indent=2))
    return 1 if failed else 0
