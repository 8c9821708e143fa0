"""Two Linux network namespaces joined by a veth pair, and what can be done to the link between them.

:func:`two_hosts` makes the pair and always removes it; :func:`in_ns` runs a command inside one
namespace; :func:`link`, the ``netem_*`` functions and :func:`impair_loss` take the link down,
delay it or drop its packets, and :func:`netem_counts` and :func:`link_counts` count what was sent
and dropped. Needs root (``ip netns``); :func:`namespaces_permitted` tells. Only the two namespaces
it makes are touched: the veth pair lives inside them and goes with them, and the root namespace
keeps its addresses and routes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator


@dataclasses.dataclass(frozen=True)
class Hosts:
    """Names and addresses of one run's two namespaces (unique per process, so runs never clash)."""

    tag: str
    subnet: int  # the third octet of 10.231.<subnet>.0/30

    @property
    def perception(self) -> str:
        return f"bvo-p-{self.tag}"

    @property
    def cart(self) -> str:
        return f"bvo-c-{self.tag}"

    @property
    def perception_dev(self) -> str:
        return f"bvp{self.tag}"[:15]

    @property
    def cart_dev(self) -> str:
        return f"bvc{self.tag}"[:15]

    @property
    def perception_ip(self) -> str:
        return f"10.231.{self.subnet}.1"

    @property
    def cart_ip(self) -> str:
        return f"10.231.{self.subnet}.2"

    @property
    def ends(self) -> tuple[tuple[str, str], tuple[str, str]]:
        """(namespace, veth device) of each end: perception first, then cart."""
        return ((self.perception, self.perception_dev), (self.cart, self.cart_dev))


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=10)


def in_ns(ns: str, *argv: str) -> list[str]:
    """The command line that runs ``argv`` inside network namespace ``ns``."""
    return ["ip", "netns", "exec", ns, *argv]


def namespaces_permitted() -> str | None:
    """None if this process may make network namespaces and veth pairs; else why not."""
    if sys.platform != "linux":
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "ip netns needs root"
    probe = f"bvo-probe-{os.getpid()}"
    try:
        made = _ip("netns", "add", probe, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"ip netns: {exc}"
    if made.returncode != 0:
        return f"ip netns add: {made.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


@contextlib.contextmanager
def two_hosts() -> Iterator[Hosts]:
    """The two namespaces joined by a veth pair, torn down afterwards whatever happened."""
    hosts = Hosts(tag=f"{os.getpid() % 100000}", subnet=os.getpid() % 250 + 1)
    try:
        _ip("netns", "add", hosts.perception)
        _ip("netns", "add", hosts.cart)
        _ip("link", "add", hosts.perception_dev, "netns", hosts.perception, "type", "veth", "peer", "name",
            hosts.cart_dev, "netns", hosts.cart)  # fmt: skip
        for ns, dev, ip in (
            (hosts.perception, hosts.perception_dev, hosts.perception_ip),
            (hosts.cart, hosts.cart_dev, hosts.cart_ip),
        ):
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "addr", "add", f"{ip}/30", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
        yield hosts
    finally:
        _ip("netns", "del", hosts.perception, check=False)  # takes its veth end, and so the pair
        _ip("netns", "del", hosts.cart, check=False)


def link(hosts: Hosts, up: bool) -> None:
    """Set the perception end of the veth pair up or down (the whole link goes with it)."""
    _ip("-n", hosts.perception, "link", "set", hosts.perception_dev, "up" if up else "down")


def _nft(ns: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(in_ns(ns, "nft", *args), capture_output=True, text=True, timeout=10)


def impair_loss(hosts: Hosts, percent: int | None) -> None:
    """Drop ``percent`` % of the packets leaving each veth end, at random (None removes the rule).

    nftables, not netem: this kernel has no sch_netem. The rule counts what it drops.
    """
    for ns, dev in hosts.ends:
        _nft(ns, "delete", "table", "inet", "bvo_loss")
        if percent is None:
            continue
        for rule in (
            ("add", "table", "inet", "bvo_loss"),
            ("add", "chain", "inet", "bvo_loss", "out", "{ type filter hook output priority 0 ; }"),
            (
                "add",
                "rule",
                "inet",
                "bvo_loss",
                "out",
                "oifname",
                dev,
                "numgen",
                "random",
                "mod",
                "100",
                "<",
                str(percent),
                "counter",
                "drop",
            ),  # fmt: skip
        ):
            done = _nft(ns, *rule)
            if done.returncode != 0:
                raise RuntimeError(f"nft {' '.join(rule)}: {done.stderr.strip()}")


def link_counts(hosts: Hosts) -> dict[str, dict[str, int]]:
    """Packets each veth end sent, and the packets the loss rule dropped there."""
    counts = {}
    for name, (ns, dev) in zip(("perception", "cart"), hosts.ends, strict=True):
        stats = json.loads(_ip("-n", ns, "-s", "-j", "link", "show", "dev", dev).stdout)[0]["stats64"]
        rules = _nft(ns, "list", "table", "inet", "bvo_loss").stdout if shutil.which("nft") else ""
        match = re.search(r"counter packets (\d+)", rules)
        counts[name] = {"sent": stats["tx"]["packets"], "dropped": int(match[1]) if match else 0}
    return counts


def netem_available(hosts: Hosts) -> bool:
    """Whether this kernel has sch_netem (many VM kernels do not)."""
    ns, dev = hosts.perception, hosts.perception_dev
    added = subprocess.run(in_ns(ns, "tc", "qdisc", "add", "dev", dev, "root", "netem", "delay", "1ms"),
                           capture_output=True, timeout=10)  # fmt: skip
    subprocess.run(in_ns(ns, "tc", "qdisc", "del", "dev", dev, "root"), capture_output=True, timeout=10)
    return added.returncode == 0


def netem_on(hosts: Hosts, delay_ms: float, loss_percent: int) -> None:
    """``tc netem`` delay and loss on the packets leaving each veth end, so both directions."""
    for ns, dev in hosts.ends:
        subprocess.run(in_ns(ns, "tc", "qdisc", "replace", "dev", dev, "root", "netem", "delay",
                       f"{delay_ms:g}ms", "loss", f"{loss_percent}%"), check=True,
                       capture_output=True, timeout=10)  # fmt: skip


def netem_off(hosts: Hosts) -> None:
    """Remove what :func:`netem_on` put on each veth end."""
    for ns, dev in hosts.ends:
        subprocess.run(in_ns(ns, "tc", "qdisc", "del", "dev", dev, "root"), capture_output=True, timeout=10)


def netem_counts(hosts: Hosts) -> dict[str, dict[str, int]]:
    """Packets each veth end's qdisc sent and dropped, as ``tc -s`` counts them (empty if unreadable)."""
    counts = {}
    for name, (ns, dev) in zip(("perception", "cart"), hosts.ends, strict=True):
        out = subprocess.run(in_ns(ns, "tc", "-s", "qdisc", "show", "dev", dev), capture_output=True,
                             text=True, timeout=10).stdout  # fmt: skip
        match = re.search(r"Sent \d+ bytes (\d+) pkt \(dropped (\d+)", out)
        counts[name] = {"sent": int(match[1]), "dropped": int(match[2])} if match else {}
    return counts
