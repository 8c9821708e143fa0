"""The detector's subscriber (frame) under hostile input, with the shipped ONNX network, then a clean run.

Hostile-but-valid input here: frames of any small size (1x1 too), flat, black, white or noise,
in BGR8 or JPEG, with extreme intrinsics and seqs. The detector tracks every frame it gets, in
the order it gets them (SORT has no notion of seq), so a repeated frame gives a second lumens
message for that seq, which the depth join drops as a duplicate.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from services.detector.core import DetectorCore
from shared.fake_bus import FakeBus
from shared.messages import Stream
from tests.fuzz import strategies as hs
from tests.fuzz.clean_inputs import DETECTOR_FRAMES, detector_lumen_image, lumen_detector
from tests.fuzz.harness import (
    bus_logs,
    check_counted_and_logged,
    check_published_decode,
    counted,
    detector_step,
    fuzz_settings,
)

events = st.lists(
    st.one_of(
        hs.hostile(Stream.FRAME),
        hs.frames(image=st.just(detector_lumen_image()) | hs.images()).map(
            lambda m: hs.Payload(Stream.FRAME, m.to_msgpack(), None, "lumen")
        ),
    ),
    min_size=1,
    max_size=6,
)


def clean_boxes(bus, core) -> list[np.ndarray]:
    before = len(bus.sent[Stream.LUMENS])
    for frame in DETECTOR_FRAMES:
        detector_step(bus, core, Stream.FRAME, frame.to_msgpack())
    out = check_published_decode(bus)[Stream.LUMENS][before:]
    assert [m.seq for m in out] == [f.seq for f in DETECTOR_FRAMES]
    return [np.array(sorted(t.box_xyxy.tolist() for t in m.tracks)).reshape(-1, 4) for m in out]


@fuzz_settings(50, deadline_ms=4000)
@given(events=events)
@counted("detector/frame")
def test_the_detector_survives_hostile_input_and_then_tracks_like_a_fresh_one(events):
    bus, core = FakeBus("detector"), DetectorCore(lumen_detector())
    with bus_logs() as logs:
        for payload in events:
            detector_step(bus, core, payload.stream, payload.data)
        check_counted_and_logged(bus, [(p.stream, p.data) for p in events], logs)
    check_published_decode(bus)
    boxes = clean_boxes(bus, core)
    fresh = clean_boxes(FakeBus("detector"), DetectorCore(lumen_detector()))
    assert len(fresh[-1]) == 2  # both lumens of the clean frame
    assert boxes[-1].shape == fresh[-1].shape and np.allclose(boxes[-1], fresh[-1], atol=3.0)
