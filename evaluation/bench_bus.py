"""``bronchovo bench bus``: publish-to-receive latency and throughput, our bus against raw Zenoh.

Both run in the same process over the same two sessions joined on loopback,
with the same QoS (the frame stream's), interleaved message by message so that
machine load affects both alike. Three paths carry the same bytes:

- raw: ``put`` on a zenoh publisher, a callback into a queue;
- bus: our layer alone, ``publish_bytes`` with the stream's QoS and counters,
  the callback copy into an inbox, the service-side wait and the counters; this
  is what the 10% target is about;
- full: what a service really pays per message, the bus plus building and
  msgpack-encoding a Frame and decoding it with full validation.
"""

from __future__ import annotations

import json
import os
import queue
import time

import numpy as np

from evaluation.loopback import session_pair
from shared.bus import ZenohBus, publisher_options
from shared.keys import KeySpace
from shared.messages import Frame, FrameEncoding, Stream

TARGET_OVERHEAD = 0.10  # our p50 at most 10% above raw zenoh's
TIMEOUT_S = 5.0
K = np.array([[450.0, 0, 239.5], [0, 450.0, 239.5], [0, 0, 1]])


def _frame_payload_bytes(size: int, seed: int = 0) -> bytes:
    # The encoded Frame carries K and a small header besides its data.
    overhead = len(Frame(0, 0, 1, 1, FrameEncoding.JPEG, b"", K).to_msgpack())
    return np.random.default_rng(seed).bytes(max(0, size - overhead))


def _percentiles(values_ns: list[int]) -> dict[str, float]:
    a = np.asarray(values_ns, dtype=np.float64) / 1e3
    return {"p50_us": float(np.percentile(a, 50)), "p95_us": float(np.percentile(a, 95)), "n": len(a)}


def measure(size: int, n: int, burst: int, a, b) -> dict:
    keys = KeySpace(scope=f"bench{os.getpid()}")
    raw_key = f"{keys.base}/raw"
    raw_pub = a.declare_publisher(raw_key, **publisher_options(Stream.FRAME))
    raw_q: queue.SimpleQueue = queue.SimpleQueue()
    raw_sub = b.declare_subscriber(raw_key, lambda s: raw_q.put(s.payload.to_bytes()))
    pub_bus, sub_bus = ZenohBus(a, keys, "bench-pub"), ZenohBus(b, keys, "bench-sub")
    inbox = sub_bus.subscribe(Stream.FRAME, capacity=burst + 8)
    data = _frame_payload_bytes(size)
    raw_payload = Frame(0, 0, 1, 1, FrameEncoding.JPEG, data, K).to_msgpack()
    time.sleep(0.5)  # let the subscriptions propagate

    def raw_once() -> int:
        t0 = time.perf_counter_ns()
        raw_pub.put(raw_payload)
        raw_q.get(timeout=TIMEOUT_S)
        return time.perf_counter_ns() - t0

    def bus_once() -> int:
        t0 = time.perf_counter_ns()
        pub_bus.publish_bytes(Stream.FRAME, raw_payload)
        if inbox.get(TIMEOUT_S) is None:
            raise TimeoutError("no message within the timeout")
        sub_bus.stats.received(Stream.FRAME.value)
        return time.perf_counter_ns() - t0

    def full_once(seq: int) -> int:
        t0 = time.perf_counter_ns()
        pub_bus.publish(Stream.FRAME, Frame(seq, time.time_ns(), 1, 1, FrameEncoding.JPEG, data, K))
        while True:
            item = inbox.get(TIMEOUT_S)
            if item is None:
                raise TimeoutError("no message within the timeout")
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
            pub_bus.publish(Stream.FRAME, Frame(i, time.time_ns(), 1, 1, FrameEncoding.JPEG, data, K))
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
        f"{'bus/raw':>7} {'full/raw':>8} | {'raw msg/s':>9} {'full msg/s':>10} {'full MB/s':>9} | delivered"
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
            f"raw {raw['delivered']}/{raw['sent']}, full {full['delivered']}/{full['sent']}"
        )
    worst = max(r["bus_p50_ratio"] for r in results)
    verdict = "met" if worst <= 1 + TARGET_OVERHEAD else "NOT met"
    print(f"target (bus p50 <= raw p50 + {TARGET_OVERHEAD:.0%}): {verdict}; worst bus/raw ratio {worst:.3f}")
    if json_path:
        with open(json_path, "w") as f:
            json.dump({"results": results, "worst_bus_p50_ratio": worst}, f, indent=2)
    return 0
