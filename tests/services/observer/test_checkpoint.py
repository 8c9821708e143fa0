"""The observer's checkpoint: a restarted core goes on exactly where its run was, and only its own run."""

import math
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest

from services.observer import checkpoint
from services.observer.__main__ import build_parser, checkpoint_path, make_run
from services.observer.core import ObserverConfig, ObserverCore
from services.observer.estimator import ObserverGains
from shared.fake_bus import FakeBus
from shared.messages import Stream
from tests.helpers import heading_input, looming_input, vo_input, wait_until


def _messages(seqs, seed=0):
    """A tip going forward and turning, with noisy inputs: every part of the state is exercised."""
    rng = np.random.default_rng(seed)
    out = []
    for seq in seqs:
        p = (2.0 * seq + rng.normal(0, 0.3), 0.1 * seq**1.2 + rng.normal(0, 0.3), rng.normal(0, 0.3))
        d = (0.15 * math.sin(seq / 7), 0.1 + rng.normal(0, 0.02), 1.0)
        out += [
            vo_input(seq, p=p),
            heading_input(seq, d_cam=d),
            looming_input(seq, speed=18.0 + rng.normal(0, 2)),
        ]
    return out


def _core():
    return ObserverCore(ObserverConfig(gains=ObserverGains.preset("drift")), clock=lambda: 0.0)


def _stepped(core, messages):
    out = []
    for m in messages:
        out += core.update(m, now_s=0.0)
    return out


def test_a_core_resumed_from_its_snapshot_steps_exactly_as_the_original_would_have():
    original = _core()
    _stepped(original, _messages(range(0, 40)))
    snapshot = msgpack.unpackb(msgpack.packb(original.snapshot(), use_bin_type=True), raw=False)
    after = _messages(range(60, 90), seed=1)  # 20 frames lost while the observer was down

    resumed = _core()
    resumed.offer_checkpoint(snapshot)
    got = _stepped(resumed, after)
    want = _stepped(original, after)

    assert resumed.resumed
    assert len(got) == len(want) == 30
    for a, b in zip(got, want, strict=True):
        assert a.seq == b.seq
        np.testing.assert_array_equal(a.p_hat, b.p_hat)
        np.testing.assert_array_equal(a.R_world_cam, b.R_world_cam)
        assert (a.v_hat, a.kappa_hat, a.status) == (b.v_hat, b.kappa_hat, b.status)


def test_a_resumed_core_does_not_jump_to_the_vo_position_as_a_fresh_one_does():
    original = _core()
    before = _stepped(original, _messages(range(0, 40)))
    snapshot = original.snapshot()
    # The VO has drifted 40 mm from where the fused estimate was: a fresh core starts there.
    drifted = [
        m if m.STREAM is not Stream.VO else vo_input(m.seq, p=m.T_world_cam[:3, 3] + 40.0)
        for m in _messages([45])
    ]
    fresh = _stepped(_core(), drifted)
    resumed_core = _core()
    resumed_core.offer_checkpoint(snapshot)
    resumed = _stepped(resumed_core, drifted)
    last = before[-1].p_hat
    assert np.linalg.norm(fresh[0].p_hat - last) > 40
    assert np.linalg.norm(resumed[0].p_hat - last) < 15  # 6 frames of coasting at ~20 mm/s, no jump


@pytest.mark.parametrize(
    ("first_seq", "stamp_offset_s", "why"),
    [
        (0, 0.0, "a new run starts its seqs again"),
        (45, 30.0, "stamps too far after the checkpoint: another run, or a dead one"),
        (45, -10.0, "stamps before the checkpoint's"),
    ],
)
def test_a_checkpoint_of_another_run_is_ignored_and_the_core_starts_from_the_vo(
    first_seq, stamp_offset_s, why
):
    original = _core()
    _stepped(original, _messages(range(0, 40)))
    messages = []
    for m in _messages(range(first_seq, first_seq + 5)):
        messages.append(type(m)(**{**vars(m), "stamp_ns": m.stamp_ns + int(stamp_offset_s * 1e9)}))
    core = _core()
    core.offer_checkpoint(original.snapshot())
    got = _stepped(core, messages)
    want = _stepped(_core(), messages)
    assert not core.resumed, why
    np.testing.assert_array_equal(got[-1].p_hat, want[-1].p_hat)


@pytest.mark.parametrize(
    "damage",
    [
        lambda s: s.pop("observer"),
        lambda s: s["observer"].update(p=[float("nan"), 0.0, 0.0]),
        lambda s: s.update(R_world_cam=[[2.0, 0, 0], [0, 1, 0], [0, 0, 1]]),
        lambda s: s.update(last_seq="many"),
    ],
)
def test_a_damaged_checkpoint_costs_only_itself(damage):
    original = _core()
    _stepped(original, _messages(range(0, 40)))
    snapshot = original.snapshot()
    damage(snapshot)
    core = _core()
    core.offer_checkpoint(snapshot)
    got = _stepped(core, _messages(range(41, 46)))
    assert not core.resumed and len(got) == 5
    np.testing.assert_array_equal(got[-1].p_hat, _stepped(_core(), _messages(range(41, 46)))[-1].p_hat)


def test_the_file_is_replaced_whole_and_only_a_fresh_one_of_this_version_is_read(tmp_path):
    path = tmp_path / "observer.ckpt"
    assert checkpoint.load(path) is None  # none yet
    checkpoint.save(path, {"a": 1}, now_unix_s=100.0)
    checkpoint.save(path, {"a": 2}, now_unix_s=101.0)
    assert [p.name for p in tmp_path.iterdir()] == ["observer.ckpt"], "no temporary file is left behind"
    assert checkpoint.load(path, max_age_s=10, now_unix_s=105.0) == {"a": 2}
    assert checkpoint.load(path, max_age_s=10, now_unix_s=112.0) is None  # stale
    assert checkpoint.load(path, max_age_s=10, now_unix_s=90.0) is None  # from the future: a clock change
    path.write_bytes(path.read_bytes()[:7])  # a torn file (not ours: a copy, a full disk)
    assert checkpoint.load(path) is None
    path.write_bytes(msgpack.packb({"schema": "other/9", "core": {}}))
    assert checkpoint.load(path) is None


def test_the_writer_writes_a_few_times_a_second_and_only_after_a_new_step(tmp_path):
    now = [0.0]
    writer = checkpoint.CheckpointWriter(tmp_path / "c.ckpt", every_s=0.2, clock=lambda: now[0])
    core = _core()
    assert not writer.maybe_write(core)  # nothing stepped yet
    _stepped(core, _messages([0]))
    assert writer.maybe_write(core)
    now[0] = 0.1
    _stepped(core, _messages([1]))
    assert not writer.maybe_write(core)  # too soon
    now[0] = 0.3
    assert writer.maybe_write(core)
    now[0] = 0.6
    assert not writer.maybe_write(core)  # no new step since


def test_a_restarted_observer_service_resumes_from_the_checkpoint_its_predecessor_wrote(tmp_path):
    path = tmp_path / "observer.ckpt"
    args = build_parser().parse_args(["--no-http", "--gains", "drift", "--checkpoint", str(path)])

    def serve(messages):
        """The real service loop in a thread, on a FakeBus, until every frame is fused and checkpointed."""
        bus, stop = FakeBus("observer"), threading.Event()
        thread = threading.Thread(target=make_run(args), args=(bus, stop))
        thread.start()
        try:
            assert wait_until(lambda: len(bus._subscribers) >= 3)
            for m in messages:
                bus.inject(bus.keys.stream(m.STREAM), m.to_msgpack())
            last = messages[-1].seq
            assert wait_until(lambda: (checkpoint.load(path) or {}).get("last_seq") == last, timeout=30)
        finally:
            stop.set()
            thread.join(10)
        return bus.sent_messages(Stream.STATE)

    before = serve(_messages(range(0, 30)))
    after = serve(_messages(range(35, 40)))  # five frames lost to the restart
    assert len(before) == 30 and len(after) == 5
    step = np.linalg.norm(after[0].p_hat - before[-1].p_hat) / (after[0].seq - before[-1].seq)
    assert step < 2.0, f"the fused position moved {step:.1f} mm per frame across the restart"


def test_the_default_file_is_one_per_key_space_and_listening_endpoint():
    def path(*flags, env=None):
        return checkpoint_path(build_parser().parse_args(list(flags)), env or {})

    a = path("--scope", "demo", "--listen", "tcp/127.0.0.1:7451")
    assert a == path("--scope", "demo", "--listen", "tcp/127.0.0.1:7451")  # a restart finds it again
    assert a != path("--scope", "demo", "--listen", "tcp/127.0.0.1:7461")  # a second run beside it
    assert a != path("--scope", "other", "--listen", "tcp/127.0.0.1:7451")
    assert path(env={"BRONCHOVO_SCOPE": "s1"}) != path(env={"BRONCHOVO_SCOPE": "s2"})
    assert path("--checkpoint", "/state/o.ckpt") == Path("/state/o.ckpt")
    assert path(env={"BRONCHOVO_CHECKPOINT": "/state/e.ckpt"}) == Path("/state/e.ckpt")
    assert path("--no-checkpoint") is None
