"""``bronchovo up``: every chosen service as its own OS process, all Zenoh peers on 127.0.0.1.

:func:`plan` gives the commands, :func:`run` starts, supervises and stops them.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

from shared.errors import EXIT_CONFIG, ConfigError
from shared.processes import STOP_TIMEOUT_S, free_ports, stop_process
from shared.streams import start_order

log = logging.getLogger(__name__)

PIPELINE_ORDER = start_order()  # each service after the producers of what it consumes
# A restarted child listens on its old port, and the children that dialled it dial again on
# Zenoh's retry schedule (default: 1 s, doubling to 4 s). Retrying from 100 ms, capped at 1 s,
# lets the pipeline resume within about a second of the restarted child being up.
RECONNECT_CFG = "connect/retry:{period_init_ms:100,period_max_ms:1000,period_increase_factor:2}"
FINISH_GRACE_S = 1.0  # after a finite source ends, for the others to drain
LOG_TAIL_LINES = 20


@dataclasses.dataclass(frozen=True)
class ServiceCommand:
    name: str
    argv: tuple[str, ...]
    listen: str

    def shell(self) -> str:
        return shlex.join(self.argv)


def plan(
    source: str | None,
    only: tuple[str, ...] | None,
    record: str | None,
    *,
    scope: str = "default",
    prefix: str = "bronchovo",
    ports: list[int] | None = None,
    source_args: tuple[str, ...] = (),
    service_args: dict[str, tuple[str, ...]] | None = None,
    python: str = sys.executable,
    listen_host: str = "127.0.0.1",
    peers: tuple[str, ...] = (),
    protocol: str = "tcp",
    zenoh_config_dir: str | None = None,
) -> list[ServiceCommand]:
    """The exact commands ``up`` runs. ``service_args`` adds flags to named services.

    Each child listens on its own loopback port and connects to the port of every child before it
    (explicit endpoints, multicast scouting off), one link per pair, so the mesh needs no router
    and no discovery.

    For one host of a multi-host deployment, ``listen_host`` is the address the other hosts reach
    this one on (with fixed ``ports``) and ``peers`` the other hosts' endpoints, which every child
    dials as well. For the secured deployment (``deploy/zenoh``), ``protocol`` is ``tls`` and each
    child loads its own identity's config, ``<zenoh_config_dir>/<service>.json5``.
    """
    if protocol not in ("tcp", "tls"):
        raise ConfigError(f"protocol {protocol!r}: use tcp or tls")
    wanted = only or tuple(s for s in PIPELINE_ORDER if s != "recorder" or record)
    unknown = [s for s in wanted if s not in PIPELINE_ORDER]
    if unknown:
        raise ConfigError(f"--only: unknown services {unknown}; services are {list(PIPELINE_ORDER)}")
    if "recorder" in wanted and not record:
        raise ConfigError("the recorder needs --record FILE")
    names = [s for s in PIPELINE_ORDER if s in wanted]
    if "source" in names and not source:
        raise ConfigError("the source needs --source SPEC (or leave it out with --only)")
    ports = ports or free_ports(len(names))
    endpoints = {name: f"{protocol}/{listen_host}:{port}" for name, port in zip(names, ports, strict=False)}
    commands = []
    for name in names:
        argv = [
            python,
            "-m",
            f"services.{name}",
            "--mode",
            "peer",
            "--prefix",
            prefix,
            "--scope",
            scope,
            "--listen",
            endpoints[name],
            "--cfg",
            RECONNECT_CFG,
        ]
        # One link per pair: each child dials only the ones started before it. When both ends of a
        # pair dial, Zenoh keeps one of the two links and messages already on the other can be lost
        # (seen: a frame 0 that one subscriber never got).
        for other in names[: names.index(name)]:
            argv += ["--connect", endpoints[other]]
        for peer in peers:
            argv += ["--connect", peer]
        if zenoh_config_dir:
            config = Path(zenoh_config_dir) / f"{name}.json5"
            if not config.is_file():
                raise ConfigError(f"no Zenoh config for {name}: {config} (deploy/zenoh/README.md makes them)")
            argv += ["--config", str(config)]
        if name == "source":
            assert source is not None  # checked above: the source needs --source
            argv += ["--source", source, *source_args]
            others = [n for n in names if n != "source"]
            if others:
                argv += ["--wait-for", ",".join(others)]
        elif name == "recorder":
            assert record is not None  # checked above: the recorder needs --record
            argv += ["--out", record]
        argv += (service_args or {}).get(name, ())
        commands.append(ServiceCommand(name, tuple(argv), endpoints[name]))
    return commands


@dataclasses.dataclass(frozen=True)
class RestartPolicy:
    """How a crashed child is started again: after ``first_delay_s``, doubling per crash up to
    ``max_delay_s``; a child that stayed up ``stable_after_s`` starts again from the first delay.

    A crash is any exit other than 0 while the run goes on (kill -9 included). A child that exits
    0 has finished (a finite source) and is not restarted; one that crashes ``give_up_after`` times
    without staying up in between is left down. The first delay is short because a
    pipeline at 10-30 fps should lose as few frames as it can; the doubling stops a child that
    dies at start-up (a bad flag, a missing model) from spinning a core.
    """

    enabled: bool = True
    first_delay_s: float = 0.25
    max_delay_s: float = 8.0
    stable_after_s: float = 10.0
    give_up_after: int = 5  # crashes in a row: a child that cannot start is left down, and reported

    def delay(self, crashes_in_a_row: int) -> float:
        return min(self.max_delay_s, self.first_delay_s * 2 ** max(0, crashes_in_a_row - 1))


NO_RESTART = RestartPolicy(enabled=False)


class Child:
    def __init__(self, command: ServiceCommand, log_dir: Path) -> None:
        self.command = command
        self.log_path = log_dir / f"{command.name}.log"
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in close()
        self.crashes = 0  # in this run
        self.crashes_in_a_row = 0  # since it last stayed up stable_after_s
        self.spawn()

    def spawn(self) -> None:
        """Start the process (again): not yet reported, not waiting for a restart."""
        self.process = subprocess.Popen(
            self.command.argv,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
        self.started_at = time.monotonic()
        self.reported = False
        self.restart_at: float | None = None  # when a crashed child is due to start again
        self.config_error: str | None = None  # its one line, when it stopped with EXIT_CONFIG

    @property
    def name(self) -> str:
        return self.command.name

    def tail(self, n: int = LOG_TAIL_LINES) -> str:
        self._log.flush()
        lines = collections.deque(self.log_path.read_text(errors="replace").splitlines(), maxlen=n)
        return "\n".join(lines)

    def error_line(self) -> str:
        """The last ERROR line of its log (the service's one line for a known error), or its tail."""
        lines = self.tail(LOG_TAIL_LINES).splitlines()
        errors = [line for line in lines if " ERROR " in line]
        return (errors or lines or ["(no output)"])[-1]

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> int:
        return stop_process(self.process, self.name, timeout)

    def close(self) -> None:
        self._log.close()


def _supervise(child: Child, policy: RestartPolicy, on_spawn: Callable[[str, int], None] | None) -> bool:
    """One look at a child: report its exit, restart it when due. True if it crashed just now."""
    now = time.monotonic()
    if child.restart_at is not None:
        if now >= child.restart_at:
            child.spawn()
            log.warning("%s restarted (pid %d, crash %d)", child.name, child.process.pid, child.crashes)
            if on_spawn is not None:
                on_spawn(child.name, child.process.pid)
        return False
    code = child.process.poll()
    if code is None:
        if now - child.started_at >= policy.stable_after_s:
            child.crashes_in_a_row = 0
        return False
    if child.reported:
        return False
    child.reported = True
    if code == 0:
        log.info("%s finished", child.name)
        return False
    if code == EXIT_CONFIG:  # not a crash: the same command would fail the same way
        child.config_error = child.error_line()
        log.error("%s stopped on a configuration error, not restarted: %s", child.name, child.config_error)
        return True
    child.crashes += 1
    child.crashes_in_a_row += 1
    how = f"was killed by {signal.Signals(-code).name}" if code < 0 else f"exited with code {code}"
    log.error("%s %s; last lines of %s:\n%s", child.name, how, child.log_path, child.tail())
    if policy.enabled and child.crashes_in_a_row >= policy.give_up_after:
        log.error("%s crashed %d times in a row; not restarting it again", child.name, child.crashes_in_a_row)
    elif policy.enabled:
        delay = policy.delay(child.crashes_in_a_row)
        child.restart_at = now + delay
        log.warning("%s will be restarted in %.2f s", child.name, delay)
    return True


def run(
    commands: list[ServiceCommand],
    duration_s: float | None = None,
    log_dir: str | None = None,
    stop: threading.Event | None = None,
    started: Callable[[dict[str, int]], None] | None = None,
    restart: RestartPolicy = NO_RESTART,
    on_spawn: Callable[[str, int], None] | None = None,
) -> int:
    """Start, supervise and stop the children; 0 if every child ended cleanly and none crashed,
    ``EXIT_CONFIG`` if one stopped on a configuration error, 1 otherwise.

    ``started`` is called once with each child's pid, for a caller that watches them;
    ``on_spawn(name, pid)`` on every restart under ``restart``'s policy.

    The run ends when a finite source finishes, when ``duration_s`` (``--duration``) has passed, on
    Ctrl-C, when every child has exited, or when a child stops with a configuration error (exit
    status ``EXIT_CONFIG``: a missing file, a busy port), which no restart can mend; the children
    are then stopped in pipeline order so the recorder gets the last messages.
    """
    stop = stop or threading.Event()
    folder = Path(log_dir) if log_dir else Path(tempfile.mkdtemp(prefix="bronchovo-up-"))
    folder.mkdir(parents=True, exist_ok=True)
    children = [Child(c, folder) for c in commands]
    log.info("started %s; logs in %s", ", ".join(f"{c.name} (pid {c.process.pid})" for c in children), folder)
    if started is not None:
        started({c.name: c.process.pid for c in children})
    deadline = time.monotonic() + duration_s if duration_s else None
    failed = False
    try:
        while not stop.is_set():
            for child in children:
                failed |= _supervise(child, restart, on_spawn)
            if any(c.config_error for c in children):
                break
            source = next((c for c in children if c.name == "source"), None)
            if source is not None and source.reported and source.restart_at is None:
                stop.wait(FINISH_GRACE_S)
                break
            if all(c.reported and c.restart_at is None for c in children):
                break
            if deadline is not None and time.monotonic() >= deadline:
                log.info("duration reached")
                break
            stop.wait(0.1)
    finally:
        for child in children:  # pipeline order: producers first, the recorder last
            code = child.stop()
            if code != 0 and not child.reported:
                failed = True
                log.error("%s exited with code %d on stop; last lines:\n%s", child.name, code, child.tail())
            child.close()
    if any(c.config_error for c in children):
        return EXIT_CONFIG
    return 1 if failed else 0
