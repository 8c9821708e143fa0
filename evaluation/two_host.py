"""The two-host drill: the pipeline split between a perception host and a cart host on one machine,
then the link between them abused; :func:`run` says what it does and measures.

The hosts are two network namespaces joined by a veth pair (:mod:`evaluation.netns`), each running
its half of the pipeline from this checkout. Needs root; :func:`namespaces_permitted` tells. How
the link is impaired: docs/decisions.md, "Two-host drill: loss below TCP, delay by netem or by a relay".
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from evaluation.netns import (
    Hosts,
    impair_loss,
    in_ns,
    link,
    link_counts,
    namespaces_permitted,
    netem_available,
    netem_counts,
    netem_off,
    netem_on,
    two_hosts,
)
from evaluation.probes import Probe, poll_until, read_probe_file, steady_ok
from shared.processes import stop_process

# As in compose.yaml and deploy/zenoh: the video comes in on the cart (the scope's video tower),
# perception runs on the GPU box, and the fused pose is served where the bronchoscopist is.
PERCEPTION = ("detector", "depth", "vo")
CART = ("source", "observer", "recorder")
PORT_BASE = 7447
HTTP_PORT = 8080


class Impairment:
    """Delay and loss on the link, both directions: ``tc netem`` where the kernel has it; otherwise
    the delay from :mod:`evaluation.delay_relay` (always in the path, switched by signal) and the
    loss from an nftables rule on each veth end."""

    def __init__(self, hosts: Hosts, delay_ms: float, loss_percent: int, relay: subprocess.Popen) -> None:
        self.hosts, self.delay_ms, self.relay = hosts, delay_ms, relay
        self.netem = netem_available(hosts)
        if self.netem:
            self.method = "tc netem"
        elif shutil.which("nft"):
            self.method = "delay relay + nftables loss"
        else:
            self.method = "delay relay only (no sch_netem and no nft here: no loss)"
            loss_percent = 0
        self.loss_percent = loss_percent

    def on(self) -> None:
        if self.netem:
            netem_on(self.hosts, self.delay_ms, self.loss_percent)
        else:
            self.relay.send_signal(signal.SIGUSR1)
            if self.loss_percent:
                impair_loss(self.hosts, self.loss_percent)

    def off(self) -> None:
        if self.netem:
            netem_off(self.hosts)
        else:
            self.relay.send_signal(signal.SIGUSR2)
            if self.loss_percent:
                impair_loss(self.hosts, None)

    def counts(self) -> dict[str, dict[str, int]]:
        return netem_counts(self.hosts) if self.netem else link_counts(self.hosts)


RELAY_PORT_BASE = 9447
# No gossip: the cart reaches perception only through the endpoints it is given (the relay), so
# no second, direct link can bypass the impairment.
NO_GOSSIP = {"BRONCHOVO_ZENOH_CFG": "scouting/gossip/enabled:false"}


def _spawn(argv: list[str], log_path: Path) -> subprocess.Popen:
    with open(log_path, "wb") as log_file:
        return subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True,
                                env={**os.environ, **NO_GOSSIP})  # fmt: skip


def _up(host: str, ns: str, only: tuple[str, ...], listen_ip: str, work: Path, extra: list[str]):
    argv = [sys.executable, "-m", "bronchovo.cli", "up", "--only", ",".join(only), "--listen-host", listen_ip,
            "--port-base", str(PORT_BASE), "--log-dir", str(work / f"logs_{host}"), *extra]  # fmt: skip
    return _spawn(in_ns(ns, *argv), work / f"{host}_up.log")


def start_hosts(hosts: Hosts, work: Path, seed: int, scope: str):
    """The relay, the perception host and the cart host; the cart dials perception via the relay."""
    routes = [f"{RELAY_PORT_BASE + i}={hosts.perception_ip}:{PORT_BASE + i}" for i in range(len(PERCEPTION))]
    relay = _spawn(in_ns(hosts.cart, sys.executable, "-m", "evaluation.delay_relay", *routes, "--delay-ms",
                         "20"), work / "relay.log")  # fmt: skip
    common = ["--scope", scope, "--source", f"sim:{seed}"]
    perception = _up("perception", hosts.perception, PERCEPTION, hosts.perception_ip, work, common)
    peers = [a for i in range(len(PERCEPTION)) for a in ("--peer", f"tcp/127.0.0.1:{RELAY_PORT_BASE + i}")]
    recording = ["--record", str(work / "cart.mcap"), "--http-port", str(HTTP_PORT), "--sim-duration", "900"]
    cart = _up("cart", hosts.cart, CART, hosts.cart_ip, work, [*common, *peers, *recording])
    return relay, perception, cart


def _phase(probes: list[Probe], t0: float, t1: float) -> dict:
    inside = [p for p in probes if t0 <= p.t < t1]
    ok = [p for p in inside if p.code == 200]
    seqs = sorted({p.seq for p in ok if p.seq is not None})
    ages = sorted(p.age_ms for p in ok if p.age_ms is not None)
    span = t1 - t0
    return {
        "seconds": span,
        "fused_frames": len(seqs),
        "fused_fps": (seqs[-1] - seqs[0]) / span if len(seqs) > 1 else 0.0,
        "ok_fraction": sum(p.status == "ok" for p in ok) / max(1, len(inside)),
        "pose_age_ms_p50": ages[len(ages) // 2] if ages else None,
        "pose_age_ms_p95": ages[int(len(ages) * 0.95)] if ages else None,
        "statuses": sorted({p.status or f"HTTP {p.code}" for p in inside}),
    }


def _drops(health: dict | None) -> dict:
    """Per service and stream: messages dropped (full inbox) and undecodable ones, from /health."""
    out = {}
    for name, entry in ((health or {}).get("services") or {}).items():
        streams = (entry.get("stats") or {}).get("streams") or {}
        out[name] = {
            stream: {k: counters.get(k, 0) for k in ("received", "dropped", "decode_errors")}
            for stream, counters in streams.items()
            if counters.get("received")
        }
    return out


def _health_at(health: list[tuple[float, dict]], t: float) -> dict | None:
    before = [h for ht, h in health if ht <= t]
    return before[-1] if before else None


def _wait_ok(probe_file: Path, after: float, newer_than: int | None, timeout_s: float) -> float | None:
    def ok_since() -> float | None:
        return (
            steady_ok(read_probe_file(probe_file)[0], after, newer_than, n=5) if probe_file.exists() else None
        )

    return poll_until(ok_since, timeout_s, every_s=0.2)


def _restarts(work: Path) -> int:
    return "".join(p.read_text(errors="replace") for p in work.glob("*_up.log")).count(" restarted (pid ")


def run(
    seed: int = 0,
    clean_s: float = 10.0,
    delay_ms: float = 20.0,
    loss_percent: int = 2,
    impaired_s: float = 15.0,
    down_s: float = 3.0,
    after_s: float = 10.0,
    work_dir: Path | None = None,
) -> dict:
    """Every phase in one run; the figures as a dict.

    The perception host (detector, depth, vo) and the cart host (source, observer, recorder) each run
    ``bronchovo up --only ...`` on their own veth address with fixed ports; every cart service also
    dials the perception endpoints (``--peer``). The REST API is on the cart host's 127.0.0.1, so the
    pose is watched by ``python -m evaluation.probes`` started inside the cart namespace. Then the
    link is abused, in phases: clean; delay and loss on both directions (``tc netem`` where the
    kernel has it, else :mod:`evaluation.delay_relay` and an nftables loss rule); the link down for
    a few seconds and up again. Per phase: the fused-state rate and the age of the pose at the REST
    answer, the messages each service dropped (from ``/health``), and the packets the impairment
    dropped.
    """
    work = Path(work_dir or tempfile.mkdtemp(prefix="bronchovo-two-host-"))
    work.mkdir(parents=True, exist_ok=True)
    scope = f"twohost{time.time_ns()}"
    report: dict = {"seed": seed, "work_dir": str(work), "delay_ms": delay_ms, "loss_percent": loss_percent}
    with two_hosts() as hosts:
        report["hosts"] = {"perception": hosts.perception_ip, "cart": hosts.cart_ip}
        relay, perception, cart = start_hosts(hosts, work, seed, scope)
        impairment = Impairment(hosts, delay_ms, loss_percent, relay)
        report["impairment"] = impairment.method
        report["loss_percent"] = impairment.loss_percent
        probe_file = work / "probes.jsonl"
        probe = subprocess.Popen(in_ns(hosts.cart, sys.executable, "-m", "evaluation.probes",
                                       f"http://127.0.0.1:{HTTP_PORT}", str(probe_file)))  # fmt: skip
        try:
            if _wait_ok(probe_file, 0.0, None, 240.0) is None:
                raise RuntimeError(f"the pipeline never became ok across the link; logs in {work}")
            t_clean0 = time.monotonic()
            time.sleep(clean_s)
            t_clean = time.monotonic()
            before = impairment.counts()
            impairment.on()
            time.sleep(impaired_s)
            t_impaired = time.monotonic()
            after = impairment.counts()
            impairment.off()
            time.sleep(2.0)
            last_seq = next((p.seq for p in reversed(read_probe_file(probe_file)[0]) if p.code == 200), None)
            t_down = time.monotonic()
            link(hosts, up=False)
            time.sleep(down_s)
            link(hosts, up=True)
            t_up = time.monotonic()
            t_back = _wait_ok(probe_file, t_up, last_seq, 60.0)
            time.sleep(after_s)
            t_end = time.monotonic()
        finally:
            probe.send_signal(signal.SIGINT)
            probe.wait(10)
            report["exit_codes"] = {
                name: stop_process(process, name, timeout=30.0)
                for name, process in (("perception", perception), ("cart", cart), ("relay", relay))
            }
    probes, health = read_probe_file(probe_file)
    report["phases"] = {
        "clean": _phase(probes, t_clean0, t_clean),
        "impaired": _phase(probes, t_clean, t_impaired),
        "after_link_down": _phase(probes, t_back or t_up, t_end),
    }
    report["phases"]["impaired"]["packets"] = {
        end: {k: after[end].get(k, 0) - before[end].get(k, 0) for k in ("sent", "dropped")} for end in after
    }
    report["drops_clean"] = _drops(_health_at(health, t_clean))
    report["drops_impaired"] = _drops(_health_at(health, t_impaired))
    report["link_down"] = {
        "down_s": t_up - t_down,
        "recovered_after_up_s": None if t_back is None else t_back - t_up,
        "statuses": sorted(
            {p.status or f"HTTP {p.code}" for p in probes if t_down <= p.t < (t_back or t_end)}
        ),
    }
    report["restarts"] = _restarts(work)
    report["cart_recording"] = recorded_seqs(work / "cart.mcap")
    return report


def recorded_seqs(recording: Path) -> dict:
    """Per stream in the cart's recording: messages, and the seqs missing between the first and last."""
    from shared.messages import decode
    from shared.recording import iter_recorded

    seqs: dict[str, set[int]] = {}
    for _key, stream, payload, _log_ns, _publish_ns in iter_recorded(recording):
        if stream is not None:
            seqs.setdefault(stream.value, set()).add(decode(stream, payload).seq)
    return {
        name: {"messages": len(got), "missing": max(got) - min(got) + 1 - len(got)}
        for name, got in sorted(seqs.items())
    }


def main(seed: int, json_path: str | None) -> int:
    why = namespaces_permitted()
    if why:
        print(f"bench two-host: cannot run here: {why}")
        return 1
    print("two hosts in network namespaces joined by a veth pair: perception (detector, depth, vo) "
          "and cart (source, observer, recorder, REST)")  # fmt: skip
    report = run(seed)
    print(f"impairment: {report['delay_ms']:g} ms delay and {report['loss_percent']} % loss each way, by "
          f"{report['impairment']}")  # fmt: skip
    print("| phase | fused fps | /pose ok | pose age p50 / p95 (ms) | statuses |")
    print("| --- | --- | --- | --- | --- |")
    for name, p in report["phases"].items():
        ages = f"{p['pose_age_ms_p50'] or 0:.0f} / {p['pose_age_ms_p95'] or 0:.0f}"
        print(f"| {name} | {p['fused_fps']:.1f} | {p['ok_fraction'] * 100:.0f} % | {ages} | "
              f"{', '.join(p['statuses'])} |")  # fmt: skip
    print(f"packets while impaired: {report['phases']['impaired']['packets']}")
    print(
        f"messages dropped or undecodable, end of the impaired phase: {json.dumps(report['drops_impaired'])}"
    )
    down = report["link_down"]
    back = down["recovered_after_up_s"]
    print(
        f"link down {down['down_s']:.1f} s: "
        + ("never recovered" if back is None else f"ok again {back:.2f} s after the link came up")
        + f"; statuses meanwhile {down['statuses']}; service restarts {report['restarts']}"
    )
    print(f"the cart's recording (messages, seqs missing): {json.dumps(report['cart_recording'])}")
    if json_path:
        Path(json_path).write_text(json.dumps(report, indent=2))
    return 0 if back is not None else 1
