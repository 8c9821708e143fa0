"""Each subscribing service's real loop (its service.py ``run``), in a thread on a FakeBus, under hostile
input on every stream it subscribes to: it must stay alive, count each bad message once, and still
do its job on valid input afterwards. (The other fuzz targets run the same loop bodies in the test's
own thread, which is faster and lets hypothesis shrink; this one checks the loops themselves.)
"""

from __future__ import annotations

import collections
import threading
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shared.fake_bus import FakeBus
from shared.messages import Stream
from tests.fuzz import strategies as hs
from tests.fuzz.clean_inputs import (
    CLEAN_SEQ,
    DEPTH_BOX,
    DEPTH_IMAGE,
    DEPTH_K,
    DEPTH_SIZE,
    DETECTOR_FRAMES,
    VO_IMAGES,
    VO_K,
    lumen_detector,
    observer_clean_messages,
)
from tests.fuzz.harness import bus_logs, counted, expected_logged, fuzz_settings, verdict
from tests.helpers import wait_until


def _detector():
    from services.detector.core import DetectorCore
    from services.detector.service import run

    def valid(bus):
        for frame in DETECTOR_FRAMES[:2]:
            bus.inject(bus.keys.stream(Stream.FRAME), frame.to_msgpack())
        return lambda: len(bus.sent[Stream.LUMENS]) >= 1

    return (lambda bus, stop: run(bus, DetectorCore(lumen_detector()), stop)), (Stream.FRAME,), valid


def _depth():
    from services.depth.core import DepthCore
    from services.depth.photometric import photometric_depth_mm
    from services.depth.service import run
    from shared.messages import Frame, LumenTrack, LumenTracks

    def valid(bus):
        before = len(bus.sent[Stream.HEADING])
        frame = Frame.from_image(DEPTH_IMAGE, seq=CLEAN_SEQ, stamp_ns=7, K=DEPTH_K)
        bus.inject(bus.keys.stream(Stream.FRAME), frame.to_msgpack())
        tracks = LumenTracks(CLEAN_SEQ, 7, DEPTH_SIZE, DEPTH_SIZE, (LumenTrack(1, DEPTH_BOX, 0.9, 0),))
        bus.inject(bus.keys.stream(Stream.LUMENS), tracks.to_msgpack())
        return lambda: len(bus.sent[Stream.HEADING]) > before and bus.sent_messages(Stream.HEADING)[-1].valid

    streams = (Stream.FRAME, Stream.LUMENS)
    return (lambda bus, stop: run(bus, DepthCore(photometric_depth_mm), stop)), streams, valid


def _vo():
    from services.vo.core import VoCore
    from services.vo.service import run
    from shared.messages import Frame

    def valid(bus):
        before = len(bus.sent[Stream.VO])
        for k, image in enumerate(VO_IMAGES[:3]):
            frame = Frame.from_image(image, seq=CLEAN_SEQ + k, stamp_ns=10**18 + k * 10**8, K=VO_K)
            bus.inject(bus.keys.stream(Stream.FRAME), frame.to_msgpack())
            assert wait_until(lambda k=k: len(bus.sent[Stream.VO]) >= before + k + 1)
        return lambda: len(bus.sent[Stream.LOOMING]) >= 1

    return (lambda bus, stop: run(bus, VoCore(), stop)), (Stream.FRAME, Stream.DEPTH), valid


def _observer():
    from services.observer.api import TrajectoryLog
    from services.observer.core import ObserverCore
    from services.observer.service import run

    def valid(bus):
        before = len(bus.sent[Stream.STATE])
        for k in range(3):
            for message in observer_clean_messages(k):
                bus.inject(bus.keys.stream(message.STREAM), message.to_msgpack())
        return lambda: (
            len(bus.sent[Stream.STATE]) >= before + 1
            and np.isfinite(bus.sent_messages(Stream.STATE)[-1].p_hat).all()
        )

    def start(bus, stop):
        run(bus, ObserverCore(), TrajectoryLog(), stop)

    return start, (Stream.VO, Stream.HEADING, Stream.LOOMING), valid


SERVICES = {"detector": _detector, "depth": _depth, "vo": _vo, "observer": _observer}


@pytest.mark.parametrize("name", list(SERVICES))
def test_the_real_service_loop_survives_hostile_input_and_still_works(name):
    start, streams, valid = SERVICES[name]()
    bus, stop = FakeBus(name), threading.Event()
    thread = threading.Thread(target=start, args=(bus, stop), name=f"{name}-loop")
    sent: collections.Counter[Stream] = collections.Counter()
    bad: collections.Counter[Stream] = collections.Counter()

    def taken(stream: Stream) -> int:
        c = bus.stats.counters(stream.value)
        return c.received + c.decode_errors

    with bus_logs() as logs:
        thread.start()
        assert wait_until(lambda: len(bus._subscribers) >= len(streams))

        @fuzz_settings(25, deadline_ms=10_000)
        @given(payloads=st.lists(st.sampled_from(streams).flatmap(hs.hostile), min_size=1, max_size=4))
        @counted(f"loop/{name}")
        def case(payloads):
            for p in payloads:
                bus.inject(bus.keys.stream(p.stream), p.data)
                sent[p.stream] += 1
                bad[p.stream] += verdict(p.stream, p.data).error is not None
                # one at a time: frames and depth maps travel in a latest-wins inbox of two
                assert wait_until(lambda p=p: taken(p.stream) >= sent[p.stream], timeout=20.0), "loop stuck"
            assert thread.is_alive(), f"the {name} loop died"

        try:
            case()
            time.sleep(0.2)  # the last update runs after its decode was counted
            assert thread.is_alive(), f"the {name} loop died"
            for stream in streams:
                c = bus.stats.counters(stream.value)
                assert (c.received, c.decode_errors) == (sent[stream] - bad[stream], bad[stream]), stream
            assert len(logs.warnings()) == sum(expected_logged(bad[s]) for s in streams)
            assert wait_until(valid(bus), timeout=20.0), f"the {name} loop no longer works on valid input"
        finally:
            stop.set()
            thread.join(10.0)
