"""The source subscribes to nothing on the bus; what it reads back is a recording's frames and truth
(``--source mcap:FILE``). Replayed as they are, they pass through byte for byte; with ``--restamp``
each one is decoded and stamped afresh. Its loop (services/source/service.py) skips a recorded
message that raises MessageError, so that is all the replay may raise, and whatever it publishes
must decode.
"""

from __future__ import annotations

import contextlib

from hypothesis import given
from hypothesis import strategies as st

from services.source.core import FrameSource, FrameSourceConfig
from services.source.readers import RecordedMessage
from shared.errors import MessageError
from shared.messages import Stream, decode
from tests.fuzz import strategies as hs
from tests.fuzz.harness import counted, fuzz_settings, verdict

recorded = st.lists(st.sampled_from([Stream.FRAME, Stream.TRUTH]).flatmap(hs.hostile), min_size=1, max_size=6)


@fuzz_settings(100)
@given(payloads=recorded, restamp=st.booleans())
@counted("source/replay (frame+truth)")
def test_a_replayed_recording_raises_only_message_error_and_publishes_what_decodes(payloads, restamp):
    clock = iter(range(10**9, 10**12, 10**6))
    source = FrameSource(FrameSourceConfig(restamp=restamp), clock_ns=lambda: next(clock))
    for p in payloads:
        outputs = []
        with contextlib.suppress(MessageError):
            outputs = source.update(RecordedMessage(p.stream, p.data, 0))
        for stream, payload in outputs:
            if restamp:
                decode(stream, payload)  # what it made itself must decode
            else:
                assert payload == p.data  # passed through as recorded, decoded by the subscribers
        if restamp and verdict(p.stream, p.data).error is None and p.stream is Stream.FRAME:
            assert len(outputs) == 1
