"""The one place where Zenoh is configured: flags, ``--cfg KEY:VALUE`` and environment.

Precedence, lowest first: Zenoh's defaults, ``--config FILE``, the environment
(for compose), then flags. Peer mode is the default and multicast scouting is
off unless asked for, so that a service only talks to the endpoints it is given.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Mapping
from typing import Any

from shared.errors import ConfigError
from shared.keys import KeySpace

ENV = {
    "mode": "BRONCHOVO_ZENOH_MODE",
    "connect": "BRONCHOVO_ZENOH_CONNECT",  # comma-separated endpoints
    "listen": "BRONCHOVO_ZENOH_LISTEN",  # comma-separated endpoints
    "config": "BRONCHOVO_ZENOH_CONFIG",  # path to a json5 file
    "cfg": "BRONCHOVO_ZENOH_CFG",  # ';'-separated KEY:VALUE pairs
    "multicast": "BRONCHOVO_ZENOH_MULTICAST",  # 1 to enable multicast scouting
    "prefix": "BRONCHOVO_PREFIX",
    "scope": "BRONCHOVO_SCOPE",
}


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("zenoh", "transport; each flag also reads an env var")
    group.add_argument(
        "--mode",
        choices=("peer", "client", "router"),
        default=None,
        help=f"zenoh session mode (default peer; env {ENV['mode']})",
    )
    group.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoint to connect to, e.g. tcp/127.0.0.1:7447; repeatable (env {ENV['connect']})",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoint to listen on; repeatable (env {ENV['listen']})",
    )
    group.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help=f"zenoh json5 config file, applied before the other flags (env {ENV['config']})",
    )
    group.add_argument(
        "--cfg",
        action="append",
        default=None,
        metavar="KEY:VALUE",
        help="set one zenoh config key to a json5 value, e.g. 'scouting/multicast/enabled:true'; repeatable",
    )
    group.add_argument(
        "--multicast",
        action="store_true",
        default=None,
        help=f"enable multicast scouting (off by default; env {ENV['multicast']}=1)",
    )
    group.add_argument("--prefix", default=None, help=f"key prefix (default bronchovo; env {ENV['prefix']})")
    group.add_argument(
        "--scope",
        default=None,
        help=f"scope id, so two scopes on one network never mix (default 'default'; env {ENV['scope']})",
    )


def _split(value: str | None, sep: str = ",") -> list[str]:
    return [v.strip() for v in (value or "").split(sep) if v.strip()]


def _parse_cfg(item: str) -> tuple[str, str]:
    key, sep, value = item.partition(":")
    if not sep or not key:
        raise ConfigError(f"--cfg {item!r}: expected KEY:VALUE")
    return key.strip(), value.strip()


def zenoh_settings(args: argparse.Namespace, env: Mapping[str, str] | None = None) -> dict[str, Any]:
    """The resolved settings as plain data (testable without zenoh)."""
    env = os.environ if env is None else env
    mode = args.mode or env.get(ENV["mode"]) or "peer"
    if mode not in ("peer", "client", "router"):
        raise ConfigError(f"zenoh mode {mode!r}: use peer, client or router")
    multicast = bool(args.multicast) or env.get(ENV["multicast"], "") in ("1", "true", "yes")
    cfg = [_parse_cfg(c) for c in _split(env.get(ENV["cfg"]), ";")]
    cfg += [_parse_cfg(c) for c in args.cfg or []]
    config_file = args.config or env.get(ENV["config"]) or None
    if config_file and not os.path.isfile(config_file):
        raise ConfigError(f"zenoh config file not found: {config_file}")
    return {
        "mode": mode,
        "connect": args.connect if args.connect is not None else _split(env.get(ENV["connect"])),
        "listen": args.listen if args.listen is not None else _split(env.get(ENV["listen"])),
        "config_file": config_file,
        "multicast": multicast,
        "cfg": cfg,
    }


def keyspace_from(args: argparse.Namespace, env: Mapping[str, str] | None = None) -> KeySpace:
    env = os.environ if env is None else env
    return KeySpace(
        prefix=args.prefix or env.get(ENV["prefix"]) or "bronchovo",
        scope=args.scope or env.get(ENV["scope"]) or "default",
    )


# Zenoh allocates a link's transmit batches lazily, on its first message. A large message (a raw
# frame spans several 64 KB batches) published with CongestionControl.DROP onto a link that has
# not sent yet can then run out of its wait budget on a loaded machine and be dropped. That is the
# likely cause, not a proven one (it could not be reproduced on demand), of the recorder missing
# frame 0 in suite runs on a heavily loaded machine while detector and depth got it. The batches
# are allocated when the link opens instead (about 1 MB per link); --cfg can still choose.
TX_ALLOCATION_KEY = "transport/link/tx/queue/allocation/mode"
# With CongestionControl.DROP, Zenoh drops a message whose first fragment finds no free batch within
# wait_before_drop, 1 ms by default. That is shorter than the time a loaded 2-core machine takes to
# schedule the link's transmit task (Linux CFS slices are several ms): a frame was then dropped
# with nothing congested, only busy (the recorder missing frame 0 of a 3 fps run, seen in suite runs
# with other work on the machine). DROP is there for a consumer or network that cannot keep up, not
# for a scheduling hiccup, so the wait is about one frame period at 30 fps: a stalled link still
# drops instead of blocking the source. Zenoh's own default is replaced only where nothing chose.
# Measured (the full pipeline from sim:7 at 3 fps for 4 s, the machine loaded by other work): with
# 1 ms the recorder lost frame 0 in 2 of 6 runs, with 30 ms in 0 of 6.
DROP_WAIT_KEY = "transport/link/tx/queue/congestion_control/drop/wait_before_drop"
ZENOH_DEFAULT_DROP_WAIT_US = 1000
DROP_WAIT_US = 30_000


def build_zenoh_config(settings: Mapping[str, Any]):
    """A zenoh.Config from :func:`zenoh_settings` output."""
    import zenoh  # imported here so the settings logic stays testable without zenoh

    try:
        conf = zenoh.Config.from_file(settings["config_file"]) if settings["config_file"] else zenoh.Config()
        if json.loads(conf.get_json(TX_ALLOCATION_KEY)) == "lazy":
            conf.insert_json5(TX_ALLOCATION_KEY, json.dumps("init"))
        if json.loads(conf.get_json(DROP_WAIT_KEY)) == ZENOH_DEFAULT_DROP_WAIT_US:
            conf.insert_json5(DROP_WAIT_KEY, json.dumps(DROP_WAIT_US))
        conf.insert_json5("mode", json.dumps(settings["mode"]))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(settings["multicast"]))
        if settings["connect"]:
            conf.insert_json5("connect/endpoints", json.dumps(settings["connect"]))
        if settings["listen"]:
            conf.insert_json5("listen/endpoints", json.dumps(settings["listen"]))
        for key, value in settings["cfg"]:
            conf.insert_json5(key, value)
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh config: {exc}") from None
    return conf


def zenoh_flags(settings: Mapping[str, Any], keys: KeySpace) -> list[str]:
    """Command-line flags that reproduce these settings in a child process (for the launcher)."""
    flags = ["--mode", settings["mode"], "--prefix", keys.prefix, "--scope", keys.scope]
    for endpoint in settings["connect"]:
        flags += ["--connect", endpoint]
    for endpoint in settings["listen"]:
        flags += ["--listen", endpoint]
    if settings["config_file"]:
        flags += ["--config", settings["config_file"]]
    if settings["multicast"]:
        flags.append("--multicast")
    for key, value in settings["cfg"]:
        flags += ["--cfg", f"{key}:{value}"]
    return flags
