"""``bronchovo health``: is a deployment's pipeline up? For container healthchecks and operators.

A service is alive when its liveliness token is on the bus (``<prefix>/<scope>/alive/<name>``,
declared once its subscribers are): that covers the services that serve no HTTP. With ``--rest``
the observer's ``/health`` must also answer 200; the bearer token, if the deployment set one, is
read the way the observer reads it (:mod:`shared.api_token`).
Exit 0 when everything named is up, 1 otherwise, with one line saying what is missing.
"""

from __future__ import annotations

import argparse
import time
import urllib.error
import urllib.request

from shared.api_token import auth_headers
from shared.errors import ConfigError
from shared.zenoh_config import add_zenoh_arguments, build_zenoh_config, keyspace_from, zenoh_settings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("services", nargs="*", help="services whose liveliness token must be on the bus")
    parser.add_argument("--rest", default=None, metavar="URL", help="also GET this URL; it must answer 200")
    parser.add_argument("--timeout", type=float, default=3.0, metavar="S", help="how long to keep trying")
    add_zenoh_arguments(parser)


def missing_services(args: argparse.Namespace, deadline: float) -> list[str]:
    import zenoh

    from shared.bus import wait_alive

    with zenoh.open(build_zenoh_config(zenoh_settings(args))) as session:
        return wait_alive(session, keyspace_from(args), args.services, deadline - time.monotonic())


def rest_problem(url: str, deadline: float) -> str | None:
    """None when ``url`` answers 200 before the deadline, else what went wrong last."""
    request = urllib.request.Request(url, headers=auth_headers())
    problem = "no answer"
    while True:
        try:
            with urllib.request.urlopen(request, timeout=max(0.2, deadline - time.monotonic())) as reply:
                if reply.status == 200:
                    return None
                problem = f"HTTP {reply.status}"
        except urllib.error.HTTPError as exc:
            problem = f"HTTP {exc.code}"
            exc.close()
        except (urllib.error.URLError, OSError) as exc:
            problem = str(getattr(exc, "reason", exc))
        if time.monotonic() >= deadline:
            return problem
        time.sleep(0.2)


def check(args: argparse.Namespace) -> int:
    if not args.services and not args.rest:
        raise ConfigError("name at least one service or --rest URL")
    deadline = time.monotonic() + args.timeout
    problems = []
    if args.services:
        import zenoh

        try:
            missing = missing_services(args, deadline)
        except zenoh.ZError as exc:  # e.g. a TLS config whose files are missing: one line, not a trace
            missing = []
            problems.append(f"zenoh: {exc}")
        if missing:
            problems.append(f"not alive: {', '.join(missing)}")
    if args.rest:
        problem = rest_problem(args.rest, deadline)
        if problem:
            problems.append(f"{args.rest}: {problem}")
    if problems:
        print("unhealthy: " + "; ".join(problems))
        return 1
    print("healthy: " + ", ".join([*args.services, *([args.rest] if args.rest else [])]))
    return 0
