"""The observer's seq join: each frame's VO pose, heading and looming cue, brought together by seq.

A frame's three messages come from different services at different delays. A seq is released
once all three are in, or once ``join_timeout_s`` (wall time) has passed since its first message
arrived, so that one late or dead stream never stalls the others; whatever is still missing is
then absent from that step. Seqs are released in order (the observer integrates forward in time),
so a message for a seq already released is counted as late and dropped.

Repeated, out-of-order and stale input, each counted in :class:`JoinCounters` (``/health`` shows
them under ``observer.join``):

- a *duplicate*, a second message of the same input for a seq (pending or released), is dropped
  and the first one kept: no seq is stepped twice;
- a *late* message, for a seq at or before the last one released (and not newer by its stamp), is
  dropped: nothing goes back in time;
- a message whose stamp differs from the stamp its seq already has (``stamp_mismatch``) is dropped:
  two runs or a bad publisher, not one frame;
- a message far from the run (more than ``RESTART_SEQS`` seqs behind or ahead of the last release),
  or at an older seq but with a newer stamp than the last release (a restarted source), is *held*.
  Held messages become a new run once they confirm each other: two inputs for one seq, or
  ``CONFIRM_SEQS`` seqs within ``RESTART_SEQS`` of each other, all stamped after the last release
  (so one input lagging far behind, its stamps old, never confirms a restart). Behind, the join
  and the estimate start over (``restarts``: a looping or restarted source); ahead, the run jumps
  (``jumps``: the pipeline stalled). A held message that is not confirmed within ``HOLD_S`` is
  dropped as ``stale``, so one stray message (a replayed old one, a hostile seq of 2**63-1) can
  neither restart nor derail the run.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
from collections.abc import Callable
from typing import Generic, TypeVar

from shared.messages import Heading, Looming, Message, VoPose

Out = TypeVar("Out")

log = logging.getLogger(__name__)

PENDING_MAX = 256  # seqs waiting for their join; beyond this the oldest is released at once
RESTART_SEQS = 64  # a message this many seqs from the last release belongs to another run
# Held seqs (near each other, stamped later) that confirm a new run; or two inputs of one seq.
CONFIRM_SEQS = 3
HOLD_S = 1.0  # wall time a held message waits for its run to be confirmed
HOLD_MAX = 32  # held messages kept at most
RELEASED_MEMORY = 2 * RESTART_SEQS  # released seqs whose inputs are remembered, to tell duplicates from late


@dataclasses.dataclass
class JoinCounters:
    """The join's counts, and the estimate's own (the last four), shown together in /health."""

    stepped: int = 0
    complete: int = 0  # stepped with all three inputs
    timed_out: int = 0  # stepped with one or more missing
    late: int = 0  # arrived for a seq already stepped
    duplicates: int = 0  # a second message of the same input for one seq; the first is kept
    stamp_mismatch: int = 0  # a message whose stamp differs from its seq's other messages
    stale: int = 0  # held (far from the run, or a newer stamp at an older seq) and never confirmed
    invalid: int = 0  # measurements dropped as unusable (non-finite, implausible, zero direction)
    restarts: int = 0  # times the seqs began again (a restarted or looping source)
    jumps: int = 0  # times the seqs jumped far ahead (the pipeline stalled)
    stamp_jumps: int = 0  # steps whose stamp went backwards or leapt forward
    diverged: int = 0  # times the estimate stopped being finite and was started afresh
    map_errors: int = 0  # steps whose map-aided estimate failed (the map-free one still published)


@dataclasses.dataclass
class Joined:
    """One seq's inputs, as far as they came."""

    seq: int
    first_arrival_s: float
    stamp_ns: int
    vo: VoPose | None = None
    heading: Heading | None = None
    looming: Looming | None = None

    def complete(self) -> bool:
        return self.vo is not None and self.heading is not None and self.looming is not None


_FIELD = {VoPose: "vo", Heading: "heading", Looming: "looming"}  # message type -> Joined field
INPUTS = tuple(_FIELD.values())


class SeqJoin(Generic[Out]):
    """Joins by seq and hands each ready seq to ``step``, in order, as it is released; ``new_run``
    is called when the seqs begin again, before the new run's first step. ``offer`` and ``poll``
    return what the steps returned (a step's None is left out). A step that raises stops the
    release there: the seqs after it stay pending, for the next poll."""

    def __init__(
        self,
        join_timeout_s: float,
        counters: JoinCounters,
        step: Callable[[Joined], Out | None],
        new_run: Callable[[], None],
    ) -> None:
        self.join_timeout_s = join_timeout_s
        self.counters = counters
        self._step = step
        self._new_run = new_run
        self._held: list[tuple[float, str, Message]] = []  # (arrival, input, message) of another run
        self.reset()

    def reset(self) -> None:
        """A fresh join: at construction, and when the seqs begin again."""
        self._pending: dict[int, Joined] = {}
        self._released: collections.OrderedDict[int, set[str]] = collections.OrderedDict()
        self.last_seq = -1
        self.last_stamp_ns = -1

    def resume_at(self, seq: int, stamp_ns: int) -> None:
        """Go on after ``seq``, stamped ``stamp_ns``, as if it had been released (a checkpoint)."""
        self.last_seq, self.last_stamp_ns = seq, stamp_ns

    def offer(self, message: Message, now_s: float) -> list[Out]:
        """Take one VO pose, heading or looming message; release what is ready."""
        field = _FIELD[type(message)]
        if self._other_run(message):
            return self._hold(field, message, now_s)
        self._accept(field, message, now_s)
        return self.poll(now_s)

    def poll(self, now_s: float) -> list[Out]:
        """Release every seq whose join is complete or timed out (and every older one), in order."""
        ready = [
            s
            for s, p in self._pending.items()
            if p.complete() or now_s - p.first_arrival_s >= self.join_timeout_s
        ]
        if len(self._pending) > PENDING_MAX:
            ready.append(min(self._pending))
        self._expire_held(now_s)
        return self._release(up_to=max(ready)) if ready else []

    def _anchor(self) -> int | None:
        """The seq the run is at: the last release's, or before any the first one waiting."""
        if self.last_seq >= 0:
            return self.last_seq
        return min(self._pending) if self._pending else None

    def _other_run(self, message: Message) -> bool:
        """Far from the run, either way, or at an older seq with a newer stamp than the last step."""
        anchor = self._anchor()
        if anchor is None:
            return False
        if abs(message.seq - anchor) > RESTART_SEQS:
            return True
        return message.seq <= self.last_seq and message.stamp_ns > self.last_stamp_ns

    def _accept(self, field: str, message: Message, now_s: float) -> None:
        c = self.counters
        if message.seq <= self.last_seq:
            if field in self._released.get(message.seq, ()):
                c.duplicates += 1
            else:
                c.late += 1
            return
        pending = self._pending.get(message.seq)
        if pending is None:
            pending = self._pending[message.seq] = Joined(message.seq, now_s, message.stamp_ns)
        elif getattr(pending, field) is not None:
            c.duplicates += 1
            return
        elif message.stamp_ns != pending.stamp_ns:
            c.stamp_mismatch += 1
            return
        setattr(pending, field, message)

    def _hold(self, field: str, message: Message, now_s: float) -> list[Out]:
        """Keep a message of another run until more of that run confirms it (see the module doc)."""
        self._expire_held(now_s)
        self._held.append((now_s, field, message))
        if len(self._held) > HOLD_MAX:
            self._held.pop(0)
            self.counters.stale += 1
        run = [(t, f, m) for t, f, m in self._held if abs(m.seq - message.seq) <= RESTART_SEQS]
        same_seq = {f for _, f, m in run if m.seq == message.seq}
        newer = [m for _, _, m in run if m.stamp_ns > self.last_stamp_ns]
        if len(same_seq) < 2 and len({m.seq for m in newer}) < CONFIRM_SEQS:
            return self.poll(now_s)
        self._held = [h for h in self._held if all(h is not r for r in run)]
        self.counters.stale += len(self._held)  # of yet another run: dropped with this one's start
        self._held.clear()
        first = min(m.seq for _, _, m in run)
        anchor = self._anchor()
        out: list[Out] = []
        if anchor is not None and first <= anchor:
            log.warning(
                "observer: seq went back from %d to %d: a new run, so the estimate starts over",
                self.last_seq,
                message.seq,
            )
            self.counters.restarts += 1
            self.reset()
            self._new_run()
        else:
            log.warning(
                "observer: seq jumped from %d to %d: the run goes on there", self.last_seq, message.seq
            )
            self.counters.jumps += 1
            out += self._release(up_to=first - 1)  # what the old run still had waiting comes first
            self.last_seq = max(self.last_seq, first - 1)
        for arrival_s, f, m in sorted(run, key=lambda h: h[2].seq):
            self._accept(f, m, arrival_s)
        return out + self.poll(now_s)

    def _expire_held(self, now_s: float) -> None:
        kept = [h for h in self._held if now_s - h[0] < HOLD_S]
        self.counters.stale += len(self._held) - len(kept)
        self._held = kept

    def _release(self, up_to: int) -> list[Out]:
        """Step every pending seq up to ``up_to``, in order."""
        out = []
        for seq in sorted(s for s in self._pending if s <= up_to):
            joined = self._pending.pop(seq)
            c = self.counters
            c.stepped += 1
            if joined.complete():
                c.complete += 1
            else:
                c.timed_out += 1
            self.last_seq, self.last_stamp_ns = seq, joined.stamp_ns
            self._released[seq] = {f for f in INPUTS if getattr(joined, f) is not None}
            while len(self._released) > RELEASED_MEMORY:
                self._released.popitem(last=False)
            stepped = self._step(joined)
            if stepped is not None:
                out.append(stepped)
        return out
