"""The recorder's subscriber (every key of the scope) under hostile input: its real loop, in a thread.

Every stream's garbage and hostile-but-valid messages, and keys that are no stream (another
scope, a liveliness token, a made-up stream), go to one running recorder. It must stay alive,
count and log each bad message once, write every good one byte for byte in arrival order (and
nothing else on a stream channel), and convert every good one to its Foxglove view without a
failure (the recorder logs one with a traceback: that would flood its log).
"""

from __future__ import annotations

import collections
import threading

from hypothesis import given
from hypothesis import strategies as st

from services.recorder.service import RecorderConfig, run
from shared.fake_bus import FakeBus
from shared.messages import Stream
from shared.recording import iter_recorded
from tests.fuzz import strategies as hs
from tests.fuzz.harness import LogCapture, bus_logs, counted, expected_logged, fuzz_settings, verdict
from tests.helpers import wait_until

FOREIGN_KEYS = ["bronchovo/other/frame", "bronchovo/default/alive/vo", "bronchovo/default/nope", "x"]

payloads = st.lists(
    st.one_of(
        st.sampled_from(list(Stream)).flatmap(hs.hostile).map(lambda p: (None, p)),
        st.tuples(st.sampled_from(FOREIGN_KEYS), st.sampled_from(list(Stream)).flatmap(hs.hostile)),
    ),
    min_size=1,
    max_size=6,
)


def test_the_recorder_survives_hostile_input_and_records_every_good_message(tmp_path):
    bus = FakeBus("recorder")
    stop = threading.Event()
    out = tmp_path / "fuzz.mcap"
    thread = threading.Thread(target=run, args=(bus, RecorderConfig(out=str(out), poll_s=0.01), stop))
    good: list[tuple[Stream, bytes]] = []
    bad = collections.Counter()
    expected_logs = 0

    with bus_logs() as logs, LogCapture("services.recorder.service") as recorder_logs:
        thread.start()
        assert wait_until(lambda: bus._subscribers.get("**"))

        @fuzz_settings(60, deadline_ms=4000)
        @given(payloads=payloads)
        @counted("recorder/everything")
        def case(payloads):
            nonlocal expected_logs
            for foreign, p in payloads:
                bus.inject(foreign or bus.keys.stream(p.stream), p.data)
                if foreign is None:
                    if verdict(p.stream, p.data).error is None:
                        good.append((p.stream, p.data))
                    else:
                        bad[p.stream] += 1
                        expected_logs += expected_logged(bad[p.stream]) - expected_logged(bad[p.stream] - 1)
            want = collections.Counter(s for s, _ in good)

            def done() -> bool:
                counters = {s: bus.stats.counters(s.value) for s in Stream}
                return all(
                    counters[s].received == want[s] and counters[s].decode_errors == bad[s] for s in Stream
                )

            assert wait_until(done, timeout=20.0), "the recorder stopped taking messages"
            assert thread.is_alive()

        case()
        stop.set()
        thread.join(10.0)
        assert not thread.is_alive()
        assert len(logs.warnings()) == expected_logs
        # Every valid message gets its Foxglove views (stamps past Foxglove's uint32 seconds are
        # clamped there); a view that fails is a finding.
        failures = [r.getMessage() for r in recorder_logs.records if r.exc_info]
        assert not failures, failures[:3]

    recorded = [(stream, payload) for _, stream, payload, _, _ in iter_recorded(out) if stream is not None]
    assert recorded == good
