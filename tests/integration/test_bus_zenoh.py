"""Our bus over a real Zenoh session pair on 127.0.0.1 (peer mode, explicit endpoints, no multicast)."""

import json
import threading

import pytest

from evaluation.loopback import session_pair
from shared.bus import ZenohBus
from shared.keys import KeySpace
from shared.messages import Frame, Looming, Stream, TruthPose
from tests.helpers import example, wait_until

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def sessions():
    with session_pair() as (a, b, _endpoint):
        yield a, b


def test_two_scopes_on_the_same_endpoints_never_mix(sessions):
    a, b = sessions
    pub1, pub2 = ZenohBus(a, KeySpace(scope="one"), "p1"), ZenohBus(a, KeySpace(scope="two"), "p2")
    sub1, sub2 = ZenohBus(b, KeySpace(scope="one"), "s1"), ZenohBus(b, KeySpace(scope="two"), "s2")
    in1, in2 = sub1.subscribe(Stream.TRUTH), sub2.subscribe(Stream.TRUTH)
    all1 = sub1.subscribe_everything(64)
    for bus in (sub1, sub2):
        bus.announce()
    assert pub1.wait_for(("s1",), 10, threading.Event()) == []
    assert pub2.wait_for(("s2",), 10, threading.Event()) == []
    assert pub1.wait_for(("s2",), 0.2, threading.Event()) == ["s2"]  # liveliness is per scope too
    truth = example(TruthPose)
    for _ in range(5):
        pub1.publish(Stream.TRUTH, truth)
    pub2.publish(Stream.TRUTH, truth)
    assert wait_until(lambda: len(in1) == 5 and len(in2) == 1)
    assert wait_until(lambda: len(all1) == 5)
    assert all(in1.pop().key == "bronchovo/one/truth" for _ in range(5))
    assert in2.pop().key == "bronchovo/two/truth"
    assert in1.pop() is None and in2.pop() is None
    for bus in (pub1, pub2, sub1, sub2):
        bus.close()


def test_stats_are_served_over_a_queryable(sessions):
    a, b = sessions
    keys = KeySpace(scope="stats")
    server, client = ZenohBus(a, keys, "server"), ZenohBus(b, keys, "client")
    server.publish(Stream.LOOMING, example(Looming))
    # A query sent before the queryable's declaration has reached the other session finds nobody
    # (one suite run in ten here). Whoever asks waits for the liveliness token, as `bronchovo
    # health` does: it is declared after the queryable and travels on the same link behind it.
    server.announce()
    assert client.wait_for(("server",), 10, threading.Event()) == []
    replies = list(b.get(keys.stats("server"), timeout=5.0))
    snapshot = json.loads(replies[0].ok.payload.to_bytes())
    assert snapshot["service"] == "server"
    assert snapshot["streams"]["looming"]["published"] == 1
    server.close()
    client.close()


def test_large_frames_arrive_intact(sessions):
    a, b = sessions
    keys = KeySpace(scope="big")
    pub, sub = ZenohBus(a, keys, "pub"), ZenohBus(b, keys, "sub")
    inbox = sub.subscribe(Stream.FRAME)
    sub.announce()
    assert pub.wait_for(("sub",), 10, threading.Event()) == []
    import numpy as np

    image = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    pub.publish(Stream.FRAME, Frame.from_image(image, seq=0, stamp_ns=1, K=example(Frame).K))
    item = inbox.get(10.0)
    assert item is not None
    assert np.array_equal(sub.decode(Stream.FRAME, item).image(), image)
    pub.close()
    sub.close()
