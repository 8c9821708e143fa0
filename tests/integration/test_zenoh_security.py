"""The shipped Zenoh security configs (deploy/zenoh/) on real sessions over TLS on 127.0.0.1.

The certificates, passwords and per-service configs are made at run time by the shipped
scripts (make_certs.sh, make_configs.sh) in a temporary folder; every session is opened by our
own config code (shared.zenoh_config.build_zenoh_config) from a rendered config, in peer mode
with explicit tls/ endpoints and multicast scouting off, as a deployed service opens it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

from shared.bus import ZenohBus
from shared.keys import KeySpace
from shared.messages import FusedState, Heading, Stream
from shared.processes import free_ports
from shared.zenoh_config import build_zenoh_config
from tests.helpers import (
    REPO,
    example,
    heading_input,
    looming_input,
    start_service,
    vo_input,
    wait_alive,
    wait_until,
)

pytestmark = pytest.mark.integration

DEPLOY = REPO / "deploy" / "zenoh"
SERVICES = ("detector", "depth", "vo", "observer", "recorder", "source", "cli")
# Signed by the project's CA and listed in the password dictionary, but no subject of the policy.
INTRUDER = "intruder"
# How long a message that the policy drops is given to show up anyway, after a message sent
# later by an allowed peer has arrived.
GRACE_S = 0.5
# Failing to connect must be quick: a session that cannot link gives up after this.
CONNECT_TIMEOUT_MS = 1500


def _script(name: str, *args: str, env: dict[str, str] | None = None) -> None:
    subprocess.run(["bash", str(DEPLOY / name), *args], check=True, capture_output=True, env=env, timeout=60)


@pytest.fixture(scope="module")
def secrets(tmp_path_factory) -> Path:
    """Every identity's certificate, key, password and rendered config, as the README makes them."""
    if shutil.which("openssl") is None or shutil.which("bash") is None:
        pytest.skip("openssl and bash are needed to make the certificates")
    folder = tmp_path_factory.mktemp("zenoh-secrets")
    names = (*SERVICES, INTRUDER)
    _script("make_certs.sh", str(folder), *names)
    _script("make_configs.sh", str(folder), *names, env={**os.environ, "SECRETS_PATH": str(folder)})
    # A second CA that issues a "depth" certificate of its own: right name, wrong signer.
    _script("make_certs.sh", str(folder / "rogue"), "depth")
    return folder


def _settings(config_file: Path | None, listen=(), connect=(), cfg=()) -> dict:
    return {
        "mode": "peer",
        "connect": list(connect),
        "listen": list(listen),
        "config_file": str(config_file) if config_file else None,
        "multicast": False,
        "cfg": list(cfg),
    }


def _open(secrets: Path, name: str, listen=(), connect=(), cfg=()):
    import zenoh

    return zenoh.open(build_zenoh_config(_settings(secrets / f"{name}.json5", listen, connect, cfg)))


def _fail_fast() -> list[tuple[str, str]]:
    """Give up opening the session if its connect endpoints cannot be linked."""
    return [("connect/timeout_ms", str(CONNECT_TIMEOUT_MS)), ("connect/exit_on_failure", "true")]


def _endpoints(n: int) -> list[str]:
    return [f"tls/127.0.0.1:{p}" for p in free_ports(n)]


def _heading(seq: int) -> Heading:
    return dataclasses.replace(example(Heading), seq=seq)


def _state(seq: int) -> FusedState:
    return dataclasses.replace(example(FusedState), seq=seq)


def _seqs(bus: ZenohBus, stream: Stream, inbox) -> list[int]:
    out = []
    while (item := inbox.pop()) is not None:
        out.append(bus.decode(stream, item).seq)
    return out


# --- the shipped files ---------------------------------------------------------------------------


def test_every_shipped_config_loads_and_the_template_holds_only_placeholders(secrets):
    import zenoh

    shipped = sorted(DEPLOY.glob("*.json5"))
    assert shipped, "no json5 config in deploy/zenoh"
    for path in shipped:
        zenoh.Config.from_file(str(path))  # raises on an unknown key or a bad value
    template = zenoh.Config.from_file(str(DEPLOY / "service.json5"))
    assert json.loads(template.get_json("transport/auth/usrpwd")) == {
        "user": "@SERVICE@",
        "password": "@PASSWORD@",
        "dictionary_file": "secrets/zenoh/usrpwd.txt",
    }
    tls = json.loads(template.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == "secrets/zenoh/ca.pem"
    assert json.loads(template.get_json("transport/link/protocols")) == ["tls"]
    # Each rendered config names its own identity and files that exist.
    for name in SERVICES:
        conf = zenoh.Config.from_file(str(secrets / f"{name}.json5"))
        usrpwd = json.loads(conf.get_json("transport/auth/usrpwd"))
        assert usrpwd["user"] == name and re.fullmatch(r"[0-9a-f]{48}", usrpwd["password"])
        tls = json.loads(conf.get_json("transport/link/tls"))
        assert tls["listen_certificate"] == str(secrets / f"{name}.pem")
        paths = [v for k, v in tls.items() if k.endswith(("_certificate", "_private_key"))]
        assert len(paths) == 5 and all(Path(p).is_file() for p in paths)
        assert Path(usrpwd["dictionary_file"]).is_file()


def _files_git_tracks_or_would_track() -> list[Path]:
    """Every file of the checkout that git tracks, and every untracked one that it would add (not
    ignored by .gitignore, .git/info/exclude or the user's excludes); nothing else the folder holds
    (a virtual environment, build outputs). Skips where git cannot say."""
    git = shutil.which("git")
    if git is None:
        pytest.skip("git is not installed: the files the repository holds cannot be listed")
    inside = subprocess.run(
        [git, "rev-parse", "--is-inside-work-tree"], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    if inside.returncode != 0 or inside.stdout.strip() != "true":
        pytest.skip(f"{REPO} is not a git checkout: {inside.stderr.strip() or inside.stdout.strip()}")
    listed = subprocess.run(
        [git, "ls-files", "-z", "--cached", "--others", "--exclude-standard", "--", "."],
        cwd=REPO,  # the project's root: paths come relative to it
        check=True,
        capture_output=True,
        timeout=60,
    ).stdout.split(b"\0")
    return [REPO / os.fsdecode(f) for f in listed if f]


def test_the_repository_holds_no_private_key_and_no_password():
    files = _files_git_tracks_or_would_track()
    assert REPO / "pyproject.toml" in files and Path(__file__).resolve() in files
    # A tracked file deleted in the working tree is not there to read; a link is tracked as a link.
    contents = [f for f in files if f.is_file() and not f.is_symlink()]
    private_key = re.compile(rb"-----BEGIN [A-Z0-9 ]*PRIVATE" + rb" KEY-----")
    leaks = [str(f.relative_to(REPO)) for f in contents if private_key.search(f.read_bytes())]
    assert leaks == []
    assert not [f for f in files if f.relative_to(REPO).parts[:1] == ("secrets",)]
    # The dictionary example: one line per identity of the policy, every password a placeholder.
    lines = (DEPLOY / "usrpwd.example.txt").read_text().split()
    assert sorted(line.split(":", 1)[0] for line in lines) == sorted(SERVICES)
    assert all(line.split(":", 1)[1] == "<PASSWORD>" for line in lines)


# --- mutual TLS and passwords ---------------------------------------------------------------------


def test_mutual_tls_admits_a_certified_peer_and_refuses_the_others(secrets):
    import zenoh

    (endpoint,) = _endpoints(1)
    keys = KeySpace(scope=f"tls{time.time_ns()}")
    with _open(secrets, "observer", listen=[endpoint]) as listener:
        bus = ZenohBus(listener, keys, "observer")
        inbox = bus.subscribe(Stream.HEADING)
        with _open(secrets, "depth", connect=[endpoint], cfg=_fail_fast()) as session:
            publisher = ZenohBus(session, keys, "depth")
            publisher.prepare((Stream.HEADING,))
            assert wait_until(lambda: bool(list(listener.info.peers_zid())), 5)
            publisher.publish(Stream.HEADING, _heading(1))
            item = inbox.get(5.0)
            assert item is not None and bus.decode(Stream.HEADING, item).seq == 1
            publisher.close()

        # No certificate at all: the TLS handshake fails, so the session cannot open.
        no_cert = zenoh.Config()
        no_cert.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(secrets / "ca.pem")))
        _refused(no_cert, endpoint)
        # A "depth" certificate from another CA.
        rogue = build_zenoh_config(_settings(secrets / "depth.json5", connect=[endpoint], cfg=_fail_fast()))
        for end in ("connect", "listen"):
            rogue.insert_json5(
                f"transport/link/tls/{end}_certificate", json.dumps(str(secrets / "rogue/depth.pem"))
            )
            rogue.insert_json5(
                f"transport/link/tls/{end}_private_key", json.dumps(str(secrets / "rogue/depth-key.pem"))
            )
        _refused(rogue, endpoint)
        # The right certificate and the wrong password.
        wrong = build_zenoh_config(_settings(secrets / "depth.json5", connect=[endpoint], cfg=_fail_fast()))
        wrong.insert_json5("transport/auth/usrpwd/password", json.dumps("not-the-password"))
        _refused(wrong, endpoint)
        # Plain TCP is not offered by a service, and not even accepted as an endpoint.
        with pytest.raises(zenoh.ZError, match="Unsupported protocol: tcp"):
            _open(secrets, "recorder", listen=[f"tcp/127.0.0.1:{free_ports(1)[0]}"])
        assert inbox.pop() is None
        bus.close()


def _refused(conf, endpoint: str) -> None:
    import zenoh

    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    for key, value in _fail_fast():
        conf.insert_json5(key, value)
    start = time.monotonic()
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(conf).close()
    assert time.monotonic() - start < 3 * CONNECT_TIMEOUT_MS / 1000


# --- the access-control policy --------------------------------------------------------------------


@pytest.fixture
def cart_and_perception(secrets):
    """observer and recorder listening, depth dialling both, recorder and intruder dialling the observer."""
    obs_ep, rec_ep = _endpoints(2)
    keys = KeySpace(scope=f"acl{time.time_ns()}")
    with (
        _open(secrets, "observer", listen=[obs_ep]) as observer,
        _open(secrets, "recorder", listen=[rec_ep], connect=[obs_ep], cfg=_fail_fast()) as recorder,
        _open(secrets, "depth", connect=[obs_ep, rec_ep], cfg=_fail_fast()) as depth,
        # The intruder also turns its own policy off: receivers enforce theirs.
        _open(
            secrets, INTRUDER, connect=[obs_ep], cfg=[*_fail_fast(), ("access_control/enabled", "false")]
        ) as intruder,
    ):
        buses = {
            "observer": ZenohBus(observer, keys, "observer"),
            "recorder": ZenohBus(recorder, keys, "recorder"),
            "depth": ZenohBus(depth, keys, "depth"),
            INTRUDER: ZenohBus(intruder, keys, INTRUDER),
        }
        # Gossip may link more pairs than these (the intruder learns the recorder's address).
        assert _linked(observer, recorder, depth, intruder)
        assert _linked(recorder, observer, depth)
        yield buses
        for bus in buses.values():
            bus.close()


def _linked(session, *others) -> bool:
    wanted = {str(o.info.zid()) for o in others}
    return wait_until(lambda: wanted <= {str(z) for z in session.info.peers_zid()}, 5)


def test_only_perception_reaches_the_observer_with_a_heading(cart_and_perception):
    buses = cart_and_perception
    observer = buses["observer"]
    headings = observer.subscribe(Stream.HEADING)
    observer.announce()
    # Everyone may see that the observer is alive (liveliness under the policy).
    for name in ("depth", "recorder", INTRUDER):
        buses[name].prepare((Stream.HEADING,))
    assert buses["depth"].wait_for(("observer",), 5, threading.Event()) == []
    assert buses["recorder"].wait_for(("observer",), 5, threading.Event()) == []

    # A forged heading from a cart service and from a CA-signed stranger, then the real one.
    buses["recorder"].publish(Stream.HEADING, _heading(666))
    buses[INTRUDER].publish(Stream.HEADING, _heading(667))
    buses["depth"].publish(Stream.HEADING, _heading(1))
    assert wait_until(lambda: len(headings) >= 1, 5)
    time.sleep(GRACE_S)
    assert _seqs(observer, Stream.HEADING, headings) == [1]


def test_only_the_observer_publishes_state(cart_and_perception):
    buses = cart_and_perception
    recorder = buses["recorder"]
    states, headings = recorder.subscribe(Stream.STATE), recorder.subscribe(Stream.HEADING)
    recorder.announce()
    # A peer the policy does not name cannot subscribe: its declaration is dropped, nothing is routed to it.
    eavesdropped = buses[INTRUDER].subscribe(Stream.STATE)
    for name in ("observer", "depth"):
        buses[name].prepare((Stream.STATE, Stream.HEADING))
        assert buses[name].wait_for(("recorder",), 5, threading.Event()) == []

    # depth's link to the recorder carries what depth may publish, so it is up...
    buses["depth"].publish(Stream.STATE, _state(666))
    buses["depth"].publish(Stream.HEADING, _heading(2))
    assert wait_until(lambda: len(headings) == 1, 5)
    # ...and the observer's state comes through.
    buses["observer"].publish(Stream.STATE, _state(3))
    assert wait_until(lambda: len(states) >= 1, 5)
    time.sleep(GRACE_S)
    assert _seqs(recorder, Stream.STATE, states) == [3]
    assert _seqs(recorder, Stream.HEADING, headings) == [2]
    assert len(eavesdropped) == 0


def test_no_one_announces_or_answers_for_another_service(cart_and_perception):
    buses = cart_and_perception
    observer = buses["observer"]
    # The recorder's session pretends to be the vo service, the intruder to be the depth service.
    impostors = (
        ZenohBus(buses["recorder"].session, observer.keys, "vo"),
        ZenohBus(buses[INTRUDER].session, observer.keys, "detector"),
    )
    for bus in (*impostors, buses["depth"], buses["recorder"], observer):
        bus.announce()
    assert observer.wait_for(("depth", "recorder"), 5, threading.Event()) == []
    assert sorted(observer.wait_for(("vo", "detector"), 1.0, threading.Event())) == ["detector", "vo"]
    # The observer's health view (stats queries and liveliness) lists only the true services.
    health = observer.cluster_health(timeout=1.0)
    assert set(health) == {"depth", "recorder", "observer"}
    assert all(entry["alive"] and entry["stats"] for entry in health.values())
    for bus in impostors:
        bus.close()


# --- a real service process --------------------------------------------------------------------------


def test_the_observer_process_runs_on_its_rendered_config(secrets, tmp_path):
    """`--config` with a rendered config and a tls/ endpoint: the service fuses what perception sends."""
    (endpoint,) = _endpoints(1)
    keys = KeySpace(scope=f"proc{time.time_ns()}")
    observer = start_service(
        "observer",
        "--config",
        str(secrets / "observer.json5"),
        "--listen",
        endpoint,
        "--scope",
        keys.scope,
        "--no-http",
        log_path=tmp_path / "observer.log",
    )
    try:
        with (
            _open(secrets, "depth", connect=[endpoint], cfg=_fail_fast_retrying()) as depth,
            _open(secrets, "vo", connect=[endpoint], cfg=_fail_fast_retrying()) as vo,
            _open(secrets, "recorder", connect=[endpoint], cfg=_fail_fast_retrying()) as recorder,
        ):
            buses = [ZenohBus(s, keys, n) for s, n in ((depth, "depth"), (vo, "vo"), (recorder, "recorder"))]
            depth_bus, vo_bus, recorder_bus = buses
            states = recorder_bus.subscribe(Stream.STATE)
            vo_bus.prepare((Stream.VO, Stream.LOOMING))
            depth_bus.prepare((Stream.HEADING,))
            # The observer announces itself once it subscribes, so each publisher that sees its token
            # has its subscriptions too; one waiting for the others can lose the first inputs (seen
            # once in a full suite on a busy machine: not all 5 states in 10 s).
            for bus in buses:
                wait_alive(bus, ("observer",))
            for seq in range(5):
                vo_bus.publish(Stream.VO, vo_input(seq))
                depth_bus.publish(Stream.HEADING, heading_input(seq))
                vo_bus.publish(Stream.LOOMING, looming_input(seq))
            # A generous wait: on a busy two-core machine the child process may be starved for seconds.
            wait_until(lambda: len(states) == 5, 30)
            assert _seqs(recorder_bus, Stream.STATE, states) == list(range(5))
            for bus in buses:
                bus.close()
        observer.send_signal(signal.SIGINT)
        assert observer.wait(10) == 0
    finally:
        if observer.poll() is None:
            observer.kill()
            observer.wait(10)


def _fail_fast_retrying() -> list[tuple[str, str]]:
    """Like _fail_fast, but waits for a listener that is still starting (a child process)."""
    return [("connect/timeout_ms", "15000"), ("connect/exit_on_failure", "true")]
