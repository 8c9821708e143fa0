"""``bronchovo bench bus``: publish-to-receive latency and throughput, our bus against raw Zenoh.

Both run in the same process over the same two sessions joined on loopback, interleaved message
by message so that machine load affects both alike; :func:`measure` says what is timed.
"""

from __future__ import annotations

import json
import math
import os
import queue
import time

import numpy as np

from evaluation.loopback import session_pair
from shared.bus import ZenohBus, publisher_options
from shared.keys import KeySpace
from shared.messages import Frame, FrameEncoding, Stream

TARGET_OVERHEAD = 0.10  # our p50 at most 10% above raw zenoh's
TIMEOUT_S = 5.0  # for a new subscription to deliver
PROBE_S, QUIET_S = 0.1, 0.2  # waits while probing a new subscription, and for messages in flight
# A round trip with no answer by then counts as lost: frames are published to drop under congestion,
# and on a loaded machine a message can be (loopback answers well under a millisecond when idle).
LOSS_S = 1.0
K = np.array([[450.0, 0, 239.5], [0, 450.0, 239.5], [0, 0, 1]])


def _frame_image(size: int, seed: int = 0) -> tuple[int, int, bytes]:
    """(width, height, data) of a raw BGR8 frame, about 4:3, whose encoded message is about `size` bytes.

    A raw frame, because a Frame's data must be what its encoding says (a JPEG needs a real header);
    random pixels, so that no layer can compress them away.
    """
    # The encoded Frame carries K and a small header besides its data.
    overhead = len(Frame(0, 0, 1, 1, FrameEncoding.BGR8, bytes(3), K).to_msgpack()) - 3
    pixels = max(1, (size - overhead) // 3)
    height = max(1, math.isqrt(pixels * 3 // 4))
    width = max(1, pixels // height)
    return width, height, np.random.default_rng(seed).bytes(width * height * 3)


def _take(q: queue.SimpleQueue, timeout: float) -> bool:
    try:
        q.get(timeout=timeout)
    except queue.Empty:
        return False
    return True


def _until_delivered(send, take) -> None:
    """Send until a message arrives, then discard what still arrives until the path is quiet.

    A publisher drops what it puts before the subscriber's declaration has reached it, which on
    a loaded machine can take longer than any fixed pause; a probe left in flight would later pass
    for the answer to a timed message.
    """
    deadline = time.monotonic() + TIMEOUT_S
    while True:
        send()
        if take(PROBE_S):
            break
        if time.monotonic() > deadline:
            raise TimeoutError(f"no message delivered within {TIMEOUT_S:g} s of subscribing")
    _until_quiet(take)


def _until_quiet(take) -> None:
    while take(QUIET_S):
        pass


def _percentiles(values_ns: list[int | None]) -> dict[str, float]:
    """p50 and p95 of the round trips that came back; None is one that was lost."""
    a = np.asarray([v for v in values_ns if v is not None], dtype=np.float64) / 1e3
    p50, p95 = np.percentile(a, [50, 95]) if a.size else (np.nan, np.nan)
    return {"p50_us": float(p50), "p95_us": float(p95), "n": len(a), "lost": len(values_ns) - len(a)}


def measure(size: int, n: int, burst: int, a, b) -> dict:
    """Round trips and a burst of one payload size over sessions ``a`` and ``b``, on each path.

    Both run in the same process over the same two sessions joined on loopback,
    with the same QoS (the frame stream's), interleaved message by message so that
    machine load affects both alike. Three paths carry the same bytes:

    - raw: ``put`` on a zenoh publisher, a callback into a queue;
    - bus: our layer alone, ``publish_bytes`` with the stream's QoS and counters,
      the callback copy into an inbox, the service-side wait and the counters; this
      is what the 10% target is about;
    - full: what a service really pays per message, the bus plus building and
      msgpack-encoding a Frame and decoding it with full validation.

    The frames are raw BGR8 of random pixels, about 4:3, sized to the payload. Frames are
    published to drop under congestion, so a round trip whose message never comes is counted as
    lost, not timed.
    """
    keys = KeySpace(scope=f"bench{os.getpid()}")
    raw_key = f"{keys.base}/raw"
    raw_pub = a.declare_publisher(raw_key, **publisher_options(Stream.FRAME))
    raw_q: queue.SimpleQueue = queue.SimpleQueue()
    raw_sub = b.declare_subscriber(raw_key, lambda s: raw_q.put(s.payload.to_bytes()))
    pub_bus, sub_bus = ZenohBus(a, keys, "bench-pub"), ZenohBus(b, keys, "bench-sub")
    inbox = sub_bus.subscribe(Stream.FRAME, capacity=burst + 8)
    width, height, data = _frame_image(size)

    def frame(seq: int) -> Frame:
        return Frame(seq, time.time_ns(), width, height, FrameEncoding.BGR8, data, K)

    raw_payload = frame(0).to_msgpack()

    def raw_take(timeout: float) -> bool:
        return _take(raw_q, timeout)

    def bus_take(timeout: float) -> bool:
        return inbox.get(timeout) is not None

    _until_delivered(lambda: raw_pub.put(raw_payload), raw_take)
    _until_delivered(lambda: pub_bus.publish_bytes(Stream.FRAME, raw_payload), bus_take)

    # Each returns the round trip in ns, or None when it was lost (then a late answer is let pass
    # before the next, which it would otherwise seem to answer).
    def raw_once() -> int | None:
        t0 = time.perf_counter_ns()
        raw_pub.put(raw_payload)
        if not raw_take(LOSS_S):
            _until_quiet(raw_take)
            return None
        return time.perf_counter_ns() - t0

    def bus_once() -> int | None:
        t0 = time.perf_counter_ns()
        pub_bus.publish_bytes(Stream.FRAME, raw_payload)
        if inbox.get(LOSS_S) is None:
            _until_quiet(bus_take)
            return None
        sub_bus.stats.received(Stream.FRAME.value)
        return time.perf_counter_ns() - t0

    def full_once(seq: int) -> int | None:
        t0 = time.perf_counter_ns()
        pub_bus.publish(Stream.FRAME, frame(seq))
        while True:
            item = inbox.get(LOSS_S)
            if item is None:
                _until_quiet(bus_take)
                return None
            if sub_bus.decode(Stream.FRAME, item) is not None:
                return time.perf_counter_ns() - t0

    for i in range(20):  # warm-up
        raw_once(), bus_once(), full_once(i)
    raw_lat, bus_lat, full_lat = [], [], []
    for i in range(n):
        raw_lat.append(raw_once())
        bus_lat.append(bus_once())
        full_lat.append(full_once(i))

    def burst_raw() -> tuple[int, float]:
        t0 = time.perf_counter()
        for _ in range(burst):
            raw_pub.put(raw_payload)
        got = 0
        try:
            while got < burst:
                raw_q.get(timeout=0.5)
                got += 1
        except queue.Empty:
            pass
        return got, time.perf_counter() - t0

    def burst_ours() -> tuple[int, float]:
        t0 = time.perf_counter()
        for i in range(burst):
            pub_bus.publish(Stream.FRAME, frame(i))
        got = 0
        while got < burst:
            item = inbox.get(0.5)
            if item is None:
                break
            got += sub_bus.decode(Stream.FRAME, item) is not None
        return got, time.perf_counter() - t0

    raw_got, raw_s = burst_raw()
    ours_got, ours_s = burst_ours()
    raw_sub.undeclare()
    raw_pub.undeclare()
    pub_bus.close()
    sub_bus.close()
    raw, bus, full = _percentiles(raw_lat), _percentiles(bus_lat), _percentiles(full_lat)
    return {
        "payload_bytes": len(raw_payload),
        "raw": raw
        | {
            "throughput_msgs_s": raw_got / raw_s,
            "throughput_MB_s": raw_got * size / raw_s / 1e6,
            "delivered": raw_got,
            "sent": burst,
        },
        "bus": bus,
        "full": full
        | {
            "throughput_msgs_s": ours_got / ours_s,
            "throughput_MB_s": ours_got * size / ours_s / 1e6,
            "delivered": ours_got,
            "sent": burst,
        },
        "bus_p50_ratio": bus["p50_us"] / raw["p50_us"],
        "full_p50_ratio": full["p50_us"] / raw["p50_us"],
    }


def main(sizes: list[int], n: int, burst: int, json_path: str | None) -> int:
    results = []
    with session_pair() as (a, b, endpoint):
        print(f"bench bus: two peers over {endpoint}, {n} round trips and a {burst}-message burst per size")
        for size in sizes:
            results.append(measure(size, n, burst, a, b))
    header = (
        f"{'payload':>9} | {'raw p50/p95 us':>15} | {'bus p50/p95 us':>15} | {'full p50/p95 us':>15} | "
        f"{'bus/raw':>7} {'full/raw':>8} | {'raw msg/s':>9} {'full msg/s':>10} {'full MB/s':>9} | "
        "delivered | round trips lost"
    )
    print(header)
    print("-" * len(header))
    for r in results:
        raw, bus, full = r["raw"], r["bus"], r["full"]
        print(
            f"{r['payload_bytes']:>9} | {raw['p50_us']:>7.0f}/{raw['p95_us']:<7.0f} | "
            f"{bus['p50_us']:>7.0f}/{bus['p95_us']:<7.0f} | {full['p50_us']:>7.0f}/{full['p95_us']:<7.0f} | "
            f"{r['bus_p50_ratio']:>7.3f} {r['full_p50_ratio']:>8.3f} | "
            f"{raw['throughput_msgs_s']:>9.0f} {full['throughput_msgs_s']:>10.0f} "
            f"{full['throughput_MB_s']:>9.1f} | "
            f"raw {raw['delivered']}/{raw['sent']}, full {full['delivered']}/{full['sent']} | "
            f"raw {raw['lost']}, bus {bus['lost']}, full {full['lost']}"
        )
    worst = max(r["bus_p50_ratio"] for r in results)
    verdict = "met" if worst <= 1 + TARGET_OVERHEAD else "NOT met"
    print(f"target (bus p50 <= raw p50 + {TARGET_OVERHEAD:.0%}): {verdict}; worst bus/raw ratio {worst:.3f}")
    if json_path:
        with open(json_path, "w") as f:
            json.dump({"results": results, "worst_bus_p50_ratio": worst}, f, indent=2)
    return 0
