"""What every service process shares: the flag parser, logging, signals and the session.

A service's ``__main__`` builds its parser with :func:`service_parser`, turns
the flags into its own config, and hands a ``run(bus, stop)`` callable to
:func:`serve`. ``serve`` opens the Zenoh session in a context manager,
declares the bus, and stops the run cleanly on SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable

from shared.errors import EXIT_CONFIG, BronchovoError, ConfigError
from shared.zenoh_config import add_zenoh_arguments, build_zenoh_config, keyspace_from, zenoh_settings

log = logging.getLogger(__name__)

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), format=LOG_FORMAT, force=True)
    # httpx logs every request at INFO; the pollers of /pose and /health make several a second, and
    # a line per request buried the progress (seen: bench startup).
    logging.getLogger("httpx").setLevel(max(logging.WARNING, logging.getLogger().level))


def service_parser(name: str, description: str | None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=f"python -m services.{name}",
        description=description,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="log verbosity"
    )
    add_zenoh_arguments(parser)
    return parser


def install_stop_handlers(stop: threading.Event) -> None:
    def on_signal(signum: int, _frame) -> None:
        log.info("%s received, stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)


def serve(name: str, args: argparse.Namespace, make_run: Callable[[], Callable[..., None]]) -> int:
    """Build the run from the flags, open the session and the bus, call ``run(bus, stop)``.

    Returns the exit status: 0 on a clean stop, :data:`~shared.errors.EXIT_CONFIG` on a
    configuration error and 1 on any other known error (each one log line).
    """
    import zenoh

    from shared.bus import ZenohBus

    setup_logging(args.log_level)
    zenoh.init_log_from_env_or("error")
    stop = threading.Event()
    install_stop_handlers(stop)
    try:
        run = make_run()
        settings = zenoh_settings(args)
        keys = keyspace_from(args)
        conf = build_zenoh_config(settings)
        log.info(
            "%s: %s mode, connect %s, listen %s, keys %s/**",
            name,
            settings["mode"],
            settings["connect"],
            settings["listen"],
            keys.base,
        )
        with zenoh.open(conf) as session:
            bus = ZenohBus(session, keys, name)
            try:
                run(bus, stop)
            finally:
                log.info("%s: final counters %s", name, bus.snapshot()["streams"])
                bus.close()
    except ConfigError as exc:
        log.error("%s: configuration error: %s", name, exc)
        return EXIT_CONFIG
    except BronchovoError as exc:
        log.error("%s: %s", name, exc)
        return 1
    return 0


def exit_process(code: int) -> None:
    """End a service process now that :func:`serve` has stopped it cleanly: logs and stdio flushed,
    then ``os._exit``, without the interpreter's finalisation.

    By then the session is closed, the publishers undeclared and the recording finished, so
    finalisation has nothing left to do but tear down modules and runtime threads, and that took
    0.5 s of a 2 s stop budget idle and over 2 s on a loaded machine (measured: a source's SIGINT
    to exit went from 0.45-0.64 s to 0.01-0.02 s).
    """
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a closed pipe: nothing more can be said anyway
            stream.flush()
    os._exit(code)
