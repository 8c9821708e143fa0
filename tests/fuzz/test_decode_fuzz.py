"""Every stream's decode on the bus: a bad payload is refused naming its field, counted once, logged once."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from shared import codec
from shared import messages as messages_module
from shared.errors import MessageError
from shared.fake_bus import FakeBus
from shared.messages import Frame, FrameEncoding, Stream, decode
from tests.fuzz import strategies as hs
from tests.fuzz.harness import (
    bus_logs,
    check_counted_and_logged,
    counted,
    fuzz_settings,
    received,
    verdict,
)


def _decode_on_bus(bus: FakeBus, payload: hs.Payload):
    item = received(bus, payload.stream, payload.data)
    if payload.stream is Stream.FRAME:
        return bus.decode_frame(item)
    return bus.decode(payload.stream, item)


@pytest.mark.parametrize("stream", list(Stream), ids=lambda s: s.value)
def test_bus_decode_refuses_counts_and_logs_each_bad_payload_once(stream):
    @fuzz_settings(120)
    @given(payloads=st.lists(hs.hostile(stream), min_size=1, max_size=4))
    @counted(f"decode/{stream.value}")
    def run(payloads):
        bus = FakeBus("fuzz")
        with bus_logs() as logs:
            for p in payloads:
                v = verdict(p.stream, p.data)  # raises if the decoder lets anything but MessageError out
                if p.must_fail is not None:
                    assert v.error is not None, f"{p.kind}: decoded a payload that must be refused"
                    assert hs.names_field(v.error, p.must_fail), (p.kind, p.must_fail, str(v.error)[:300])
                message = _decode_on_bus(bus, p)
                assert (message is None) == (v.error is not None)
        check_counted_and_logged(bus, [(p.stream, p.data) for p in payloads], logs)

    run()


def test_a_bin_beyond_the_unpack_limit_is_refused_at_a_lowered_limit(monkeypatch):
    """The real limit is 64 MiB: lowered, the same check refuses a payload this test can afford."""
    monkeypatch.setitem(messages_module._UNPACK_LIMITS, "max_bin_len", 1024)
    frame = Frame.from_image(_image(), seq=0, stamp_ns=0, K=hs.K0)
    with pytest.raises(MessageError) as info:
        decode(Stream.FRAME, frame.to_msgpack())  # 2304 bytes of BGR8 in one bin
    assert info.value.field == "<payload>" and "max_bin_len" in info.value.reason


def test_an_array_beyond_its_byte_limit_is_refused_before_it_is_read():
    spec = codec.Array(("float64",), (None, 3), max_bytes=1024)
    with pytest.raises(codec.Bad, match="exceeds"):
        spec.decode({"dtype": "<f8", "shape": [100, 3], "data": b"\x00" * 2400})
    with pytest.raises(codec.Bad, match="exceeds"):  # the header lies: no data at all
        spec.decode({"dtype": "<f8", "shape": [codec.MAX_DIM, 3], "data": b""})


def test_a_jpeg_that_claims_a_huge_size_is_refused_without_decoding_it(monkeypatch):
    """A 600-byte JPEG whose header claims 16384x16384 px would make cv2 allocate 800 MB."""
    import cv2

    frame = Frame.from_image(_image(), seq=0, stamp_ns=0, K=hs.K0, encoding=FrameEncoding.JPEG)
    raw = hs.msgpack.unpackb(frame.to_msgpack())
    raw["data"] = hs._jpeg_claiming(raw["data"], 16384, 16384)
    calls = []
    monkeypatch.setattr(cv2, "imdecode", lambda *a: calls.append(a))
    v = verdict(Stream.FRAME, hs._pack(raw))
    assert v.error is not None and v.error.field == "data"
    assert not calls, "the JPEG was handed to the decoder"


def _image():
    import numpy as np

    return np.random.default_rng(0).integers(0, 256, (24, 32, 3), dtype=np.uint8)
