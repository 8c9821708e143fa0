"""The observer's subscribers (vo, heading, looming) under hostile input, then a clean run.

Hostile-but-valid input here: extreme finite positions (up to 1.8e308) and speed cues, headings
pointing anywhere (backwards too), invalid headings with garbage directions, seqs repeated, going
back a little or a lot, or jumping far ahead, stamps equal, backwards, zero or in the far future,
and the wall clock (the join timeout) advancing by anything from 0 to 0.5 s between messages.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from services.observer.api import TrajectoryLog
from services.observer.core import ObserverConfig, ObserverCore
from shared.fake_bus import FakeBus
from shared.messages import ObserverStatus, Stream
from tests.fuzz import strategies as hs
from tests.fuzz.clean_inputs import CLEAN_SEQ, OBSERVER_SPEED_MM_S, observer_clean_messages
from tests.fuzz.harness import (
    bus_logs,
    check_counted_and_logged,
    check_published_decode,
    counted,
    fuzz_settings,
    observer_poll,
    observer_step,
)

INPUTS = (Stream.VO, Stream.HEADING, Stream.LOOMING)

events = st.lists(
    st.tuples(st.sampled_from(INPUTS).flatmap(hs.hostile), st.floats(0.0, 0.5)), min_size=1, max_size=12
)


def run_clean(bus, core, trajectory, now_s: float, n: int = 40) -> float:
    for k in range(n):
        now_s += 0.05
        for message in observer_clean_messages(k):
            observer_step(bus, core, trajectory, message.STREAM, message.to_msgpack(), now_s)
    observer_poll(bus, core, trajectory, now_s + 10.0)
    return now_s


def assert_sane_after_clean_run(states, n: int = 40) -> None:
    clean = [s for s in states if CLEAN_SEQ <= s.seq < CLEAN_SEQ + n]
    seqs = [s.seq - CLEAN_SEQ for s in clean]
    assert seqs == sorted(set(seqs)), f"stepped twice or out of order: {seqs}"
    assert seqs[-10:] == list(range(n - 10, n)), f"the clean run was not stepped: {seqs[-12:]}"
    last = clean[-1]
    assert last.status is ObserverStatus.OK
    p_vo = OBSERVER_SPEED_MM_S * (n - 1)
    assert np.linalg.norm(last.p_hat - [p_vo, 0, 0]) < 10.0, last.p_hat
    assert last.d_hat @ [1.0, 0.0, 0.0] > np.cos(np.radians(5)), last.d_hat


@fuzz_settings(80, deadline_ms=4000)
@given(events=events)
@counted("observer/vo+heading+looming")
def test_the_observer_survives_hostile_input_and_then_fuses_a_clean_run(events):
    bus, trajectory = FakeBus("observer"), TrajectoryLog()
    core = ObserverCore(ObserverConfig(), clock=lambda: 0.0)
    now_s = 0.0
    with bus_logs() as logs:
        for payload, advance in events:
            now_s += advance
            observer_step(bus, core, trajectory, payload.stream, payload.data, now_s)
        check_counted_and_logged(bus, [(p.stream, p.data) for p, _ in events], logs)
    check_published_decode(bus)  # nothing non-finite or invalid was published on state
    run_clean(bus, core, trajectory, now_s + 1.0)
    states = check_published_decode(bus).get(Stream.STATE, [])
    assert_sane_after_clean_run(states)
    assert all(v >= 0 for v in vars(core.counters).values())
