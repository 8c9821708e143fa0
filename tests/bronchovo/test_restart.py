"""The launcher's supervision: a crashed child comes back with backoff; a finished one does not."""

import os
import signal
import sys
import threading
import time

import pytest

from shared.errors import EXIT_CONFIG
from shared.launcher import NO_RESTART, RestartPolicy, ServiceCommand, run


def _command(name: str, code: str) -> ServiceCommand:
    return ServiceCommand(name, (sys.executable, "-c", code), "tcp/127.0.0.1:0")


def _run_in_thread(commands, policy, spawns, duration_s=None):
    stop = threading.Event()
    result = {}

    def target():
        result["code"] = run(
            commands,
            duration_s,
            stop=stop,
            restart=policy,
            started=lambda pids: spawns.extend((n, p, time.monotonic()) for n, p in pids.items()),
            on_spawn=lambda name, pid: spawns.append((name, pid, time.monotonic())),
        )

    thread = threading.Thread(target=target)
    thread.start()
    return stop, thread, result


def test_backoff_doubles_up_to_the_cap():
    policy = RestartPolicy(first_delay_s=0.25, max_delay_s=2.0)
    assert [policy.delay(n) for n in range(1, 7)] == [0.25, 0.5, 1.0, 2.0, 2.0, 2.0]


def test_a_crashing_child_is_restarted_with_growing_delays_then_left_down(tmp_path):
    spawns = []
    policy = RestartPolicy(first_delay_s=0.2, max_delay_s=5.0, give_up_after=3)
    stop, thread, result = _run_in_thread([_command("svc", "import sys; sys.exit(3)")], policy, spawns)
    thread.join(30)
    assert not thread.is_alive(), "the run must end once the only child is left down"
    assert result["code"] == 1
    times = [t for _, _, t in spawns]
    assert len(times) == 3  # the first start and two restarts; the third crash gives up
    gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
    assert gaps[1] > gaps[0] + 0.1, f"the second delay must be longer than the first: {gaps}"


def test_a_killed_child_comes_back_and_a_finished_one_does_not(tmp_path):
    spawns = []
    forever = _command("worker", "import time; time.sleep(60)")
    finite = _command("oneshot", "print('done')")
    stop, thread, result = _run_in_thread([forever, finite], RestartPolicy(first_delay_s=0.1), spawns)
    try:
        deadline = time.monotonic() + 10
        while not spawns and time.monotonic() < deadline:
            time.sleep(0.05)
        first_pid = next(pid for name, pid, _ in spawns if name == "worker")
        time.sleep(0.5)
        os.kill(first_pid, signal.SIGKILL)
        while len([s for s in spawns if s[0] == "worker"]) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        stop.set()
        thread.join(30)
    workers = [pid for name, pid, _ in spawns if name == "worker"]
    assert len(workers) == 2 and workers[0] != workers[1]
    assert [name for name, _, _ in spawns].count("oneshot") == 1
    assert result["code"] == 1  # a crash happened, even though it was repaired


@pytest.mark.parametrize("policy", [NO_RESTART, RestartPolicy(enabled=False, first_delay_s=0.01)])
def test_without_restarts_a_dead_child_stays_dead(policy):
    spawns = []
    stop, thread, result = _run_in_thread([_command("svc", "import sys; sys.exit(2)")], policy, spawns)
    thread.join(30)
    assert result["code"] == 1
    assert len(spawns) == 1


def test_a_configuration_error_is_not_restarted_and_ends_the_run_at_once(tmp_path):
    spawns = []
    bad = _command(
        "source",
        "import sys, time; print('2026 ERROR shared.service: source: configuration error: image folder not "
        "found: /nope', flush=True); sys.exit(78)",
    )
    forever = _command("worker", "import time; time.sleep(60)")
    started = time.monotonic()
    stop, thread, result = _run_in_thread([bad, forever], RestartPolicy(first_delay_s=0.05), spawns)
    thread.join(30)
    assert not thread.is_alive()
    # The worker would keep the run up for 60 s; a configuration error ends it at once.
    assert time.monotonic() - started < 30, "the run must end when a child reports a configuration error"
    assert result["code"] == EXIT_CONFIG
    assert [name for name, _, _ in spawns] == ["source", "worker"], "nothing is restarted"
