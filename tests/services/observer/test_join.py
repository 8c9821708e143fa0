"""The seq join on its own: release order, a step that raises, a new run, resuming after a checkpoint."""

import dataclasses

import pytest

from services.observer.join import JoinCounters, Joined, SeqJoin
from tests.helpers import heading_input, looming_input, vo_input


class Steps:
    """A step that records each join it is given, and raises on the seqs in ``fail``."""

    def __init__(self, fail=()) -> None:
        self.seen: list[int] = []
        self.new_runs: list[int] = []  # len(seen) at each new run
        self.fail = set(fail)

    def __call__(self, joined: Joined) -> int:
        if joined.seq in self.fail:
            self.fail.discard(joined.seq)
            raise ValueError(f"step failed at {joined.seq}")
        self.seen.append(joined.seq)
        return joined.seq

    def new_run(self) -> None:
        self.new_runs.append(len(self.seen))


def _join(steps: Steps, timeout_s: float = 0.25) -> SeqJoin[int]:
    return SeqJoin(timeout_s, JoinCounters(), step=steps, new_run=steps.new_run)


def _all_three(join: SeqJoin[int], seq: int, now_s: float = 0.0) -> list[int]:
    out = join.offer(vo_input(seq), now_s) + join.offer(heading_input(seq), now_s)
    return out + join.offer(looming_input(seq), now_s)


def test_complete_seqs_are_stepped_in_order_and_a_partial_one_after_the_timeout():
    steps = Steps()
    join = _join(steps)
    assert _all_three(join, 0) == [0]
    assert join.offer(vo_input(1), 0.0) == []
    assert join.poll(0.1) == [] and join.poll(0.3) == [1]
    assert join.counters.complete == 1 and join.counters.timed_out == 1 and join.counters.stepped == 2


def test_a_step_that_raises_leaves_the_later_seqs_for_the_next_poll():
    steps = Steps(fail={1})
    join = _join(steps)
    for seq in (0, 1, 2):
        join.offer(vo_input(seq), 0.0)
    with pytest.raises(ValueError):
        join.poll(1.0)
    assert steps.seen == [0]
    assert join.poll(1.0) == [2]  # seq 1 was given to its step; seq 2 waited


def test_a_new_run_starts_the_estimate_before_its_first_step():
    steps = Steps()
    join = _join(steps)
    for seq in range(100, 103):
        _all_three(join, seq)
    # The seqs begin again (a restarted source): stamps after the last step's, far behind in seq.
    later = 10**12
    restarted = [m for seq in range(0, 3) for m in (vo_input(seq), heading_input(seq))]
    for m in restarted:
        join.offer(dataclasses.replace(m, stamp_ns=m.stamp_ns + later), 0.5)
    assert join.counters.restarts == 1 and steps.new_runs == [3]
    assert join.poll(1.0) and steps.seen[3:] == [0, 1, 2]


def test_resuming_after_a_checkpoint_counts_earlier_seqs_as_late():
    steps = Steps()
    join = _join(steps)
    join.resume_at(10, vo_input(10).stamp_ns)
    assert join.offer(vo_input(9), 0.0) == [] and join.counters.late == 1
    assert _all_three(join, 11) == [11]
