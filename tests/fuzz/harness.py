"""The fuzz harness: settings, case counts, log capture, and each service's loop body on a FakeBus.

Every target drives a service the way its ``service.py`` loop does: a payload
arrives as a :class:`shared.channels.Received`, the bus decodes it (counting
and logging a bad one), the core updates, and whatever the loop would publish
is published on the FakeBus. The drivers here copy those loop bodies line for
line (``tests/fuzz/test_service_loops.py`` also runs the real loops in a
thread), so a message that passes decode but is semantically hostile reaches
the core's update, and an exception out of it is what would kill the service.
The clean run each target ends with is in :mod:`tests.fuzz.clean_inputs`.

Case counts: each target's body is wrapped by :func:`counted`, and the
session's summary (``tests/fuzz/conftest.py``) prints how many cases each
target tried, and writes them as JSON to ``$BRONCHOVO_FUZZ_REPORT`` if set.

Examples per target: modest by default and derandomised, so the folder is a
quick, deterministic regression test; ``BRONCHOVO_FUZZ_EXAMPLES=N`` runs N
random examples per target instead (the long run).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import logging
import os
import time

import cv2
from hypothesis import HealthCheck, Phase, settings

from shared import bus as bus_module
from shared.channels import Received
from shared.errors import MessageError
from shared.fake_bus import FakeBus
from shared.messages import Frame, Message, Stream, decode

EXAMPLES_ENV = "BRONCHOVO_FUZZ_EXAMPLES"
REPORT_ENV = "BRONCHOVO_FUZZ_REPORT"

CASES: collections.Counter[str] = collections.Counter()
SECONDS: collections.Counter[str] = collections.Counter()


def long_run() -> int | None:
    value = os.environ.get(EXAMPLES_ENV)
    return int(value) if value else None


def fuzz_settings(default_examples: int, deadline_ms: float | None = 2000):
    """Hypothesis settings for one target: ``default_examples`` derandomised, or the long run's N random."""
    n = long_run()
    return settings(
        max_examples=n or default_examples,
        derandomize=n is None,
        database=None if n is None else settings.default.database,
        deadline=None if deadline_ms is None else deadline_ms * (4 if n else 1),
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
        print_blob=True,
        # no "explain" phase: it traces every line of a failing case again and took minutes here
        phases=[Phase.explicit, Phase.reuse, Phase.generate, Phase.target, Phase.shrink],
    )


def counted(target: str):
    """Count every case hypothesis runs through the wrapped body (generation, shrinking, replay)."""

    def wrap(fn):
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            CASES[target] += 1
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                SECONDS[target] += time.perf_counter() - start

        return inner

    return wrap


class LogCapture(logging.Handler):
    """Records of one logger while active (caplog is function-scoped; hypothesis runs many cases per call)."""

    def __init__(self, name: str) -> None:
        super().__init__(logging.DEBUG)
        self.logger = logging.getLogger(name)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def __enter__(self) -> LogCapture:
        self.logger.addHandler(self)
        self._level = self.logger.level
        self.logger.setLevel(logging.DEBUG)
        return self

    def __exit__(self, *exc) -> None:
        self.logger.removeHandler(self)
        self.logger.setLevel(self._level)

    def warnings(self) -> list[str]:
        return [r.getMessage() for r in self.records if r.levelno >= logging.WARNING]


@dataclasses.dataclass(frozen=True)
class Verdict:
    """What the real decoder makes of a payload: a message, or the one error it must raise."""

    message: Message | None
    error: MessageError | None


def verdict(stream: Stream, payload: bytes) -> Verdict:
    """The decoder's verdict, as the bus will see it (a frame's image must decode too).

    Anything but a MessageError escaping here is a decoder bug, and is let through.
    """
    try:
        message = decode(stream, payload)
        if isinstance(message, Frame):
            message.image()
    except MessageError as exc:
        return Verdict(None, exc)
    return Verdict(message, None)


def expected_logged(n_bad: int) -> int:
    """How many of n bad messages on one stream Bus.decode logs (LOG_FIRST, then every LOG_EVERY-th)."""
    return sum(1 for i in range(1, n_bad + 1) if i <= bus_module.LOG_FIRST or i % bus_module.LOG_EVERY == 0)


def received(bus: FakeBus, stream: Stream, payload: bytes) -> Received:
    return Received(bus.keys.stream(stream), payload, time.time_ns())


# -- the loop bodies of each service.py, on a FakeBus ---------------------------------------------------


def detector_step(bus: FakeBus, core, stream: Stream, payload: bytes) -> None:
    """services/detector/service.py: decode_frame, update, publish lumens."""
    assert stream is Stream.FRAME
    frame = bus.decode_frame(received(bus, stream, payload))
    if frame is not None:
        bus.publish(Stream.LUMENS, core.update(frame))


def depth_step(bus: FakeBus, core, stream: Stream, payload: bytes) -> None:
    """services/depth/service.py: lumens join a kept depth; a frame gives a depth (and maybe a heading)."""
    item = received(bus, stream, payload)
    if stream is Stream.LUMENS:
        tracks = bus.decode(Stream.LUMENS, item)
        if tracks is not None and (heading := core.update_lumens(tracks)) is not None:
            bus.publish(Stream.HEADING, heading)
        return
    frame = bus.decode_frame(item)
    if frame is None:
        return
    depth, heading = core.update_frame(frame)
    bus.publish(Stream.DEPTH, depth)
    if heading is not None:
        bus.publish(Stream.HEADING, heading)


def vo_step(bus: FakeBus, core, stream: Stream, payload: bytes) -> None:
    """services/vo/service.py: depth maps are kept; a frame steps VO and looming (cv2.error restarts it)."""
    item = received(bus, stream, payload)
    if stream is Stream.DEPTH:
        if (depth := bus.decode(Stream.DEPTH, item)) is not None:
            core.update_depth(depth)
        return
    frame = bus.decode_frame(item)
    if frame is None:
        return
    try:
        pose, looming = core.update_frame(frame)
    except cv2.error:
        bus.stats.decode_error(Stream.FRAME.value)
        core.reset()
        raise  # the loop survives it, but a valid frame that breaks the VO is a finding: let the test see it
    bus.publish(Stream.VO, pose)
    if looming is not None:
        bus.publish(Stream.LOOMING, looming)


def observer_step(bus: FakeBus, core, trajectory, stream: Stream, payload: bytes, now_s: float) -> None:
    """services/observer/service.py: decode, update (join by seq), publish states; then poll timeouts."""
    from services.observer.service import publish_states

    message = bus.decode(stream, received(bus, stream, payload))
    if message is not None:
        publish_states(bus, trajectory, core.update(message, now_s))
    publish_states(bus, trajectory, core.poll(now_s))


def observer_poll(bus: FakeBus, core, trajectory, now_s: float) -> None:
    from services.observer.service import publish_states

    publish_states(bus, trajectory, core.poll(now_s))


# -- the properties every target checks -------------------------------------------------------------------


def check_counted_and_logged(bus: FakeBus, sent: list[tuple[Stream, bytes]], logs: LogCapture) -> None:
    """Each bad message counted once in decode_errors (per stream), each good one once in received,
    and each bad one logged once (within the rate limit), naming the stream and the field."""
    bad: dict[Stream, list[MessageError]] = collections.defaultdict(list)
    good: collections.Counter[Stream] = collections.Counter()
    for stream, payload in sent:
        v = verdict(stream, payload)
        if v.error is None:
            good[stream] += 1
        else:
            bad[stream].append(v.error)
    for stream in {s for s, _ in sent}:
        c = bus.stats.counters(stream.value)
        assert c.decode_errors == len(bad[stream]), (stream, c.decode_errors, len(bad[stream]))
        assert c.received == good[stream], (stream, c.received, good[stream])
    warnings = logs.warnings()
    assert len(warnings) == sum(expected_logged(len(errors)) for errors in bad.values()), warnings
    for errors in bad.values():
        for exc in errors[: bus_module.LOG_FIRST]:
            named = f"{exc.stream}.{exc.field}"
            assert any(named in w for w in warnings), (named, warnings)
    for w in warnings:
        assert len(w) < 600, f"a log line of {len(w)} chars: {w[:200]}..."


def check_published_decode(bus: FakeBus) -> dict[Stream, list[Message]]:
    """Every message the service published decodes again: finite, valid, what its subscribers accept."""
    out = {}
    for stream in list(bus.sent):
        messages = []
        for payload in bus.sent[stream]:
            try:
                messages.append(decode(stream, payload))
            except MessageError as exc:  # pragma: no cover - the failure message is the point
                reason = f"the service published a {stream.value} it would itself reject: {exc}"
                raise AssertionError(reason) from None
        out[stream] = messages
    return out


@contextlib.contextmanager
def bus_logs():
    with LogCapture(bus_module.log.name) as logs:
        yield logs
