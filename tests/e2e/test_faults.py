"""kill -9 each service in turn during a live run: the observer keeps answering, everything comes back."""

import pytest

from evaluation.fault_drill import VICTIMS, run_drill
from shared.launcher import RestartPolicy

pytestmark = pytest.mark.e2e

INPUTS = ("detector", "depth", "vo", "source")
# degraded means an input unusable for more than stale_after_s (0.5 s); an outage must be longer than
# this for /pose to have shown it (a VO without torch to import can be back in 0.6 s).
SHOWS_DEGRADED_AFTER_S = 1.0
# So every input stays down longer than that, the drill restarts a killed service after 1 s (the
# launcher's default is 0.25 s, which a fast machine turns into an outage too short to show).
RESTART = RestartPolicy(first_delay_s=SHOWS_DEGRADED_AFTER_S)


@pytest.fixture(scope="module")
def drill(tmp_path_factory):
    return run_drill(
        VICTIMS, seed=0, settle_s=2.0, work_dir=tmp_path_factory.mktemp("faults"), restart=RESTART
    )


def _victim(drill, name):
    return next(r for r in drill["victims"] if r["victim"] == name)


@pytest.mark.parametrize("name", VICTIMS)
def test_each_killed_service_is_restarted_and_the_pipeline_resumes(drill, name):
    r = _victim(drill, name)
    assert r["respawned_s"] is not None, f"{name} was not restarted"
    assert r["alive_s"] is not None, f"{name} never announced itself again"
    assert r["resumed_s"] is not None, f"the pipeline did not resume after {name}: {r}"


@pytest.mark.parametrize("name", INPUTS)
def test_the_observer_serves_its_last_pose_while_an_input_is_down(drill, name):
    r = _victim(drill, name)
    assert r["pose_answers_while_down"] > 0
    assert "HTTP 0" not in r["statuses_while_down"], "the REST API must not go away with an input"


@pytest.mark.parametrize("name", INPUTS)
def test_the_pose_is_degraded_while_an_input_is_down_for_longer_than_it_may_be_stale(drill, name):
    r = _victim(drill, name)
    assert r["alive_s"] is not None, f"{name} never announced itself again"
    if r["alive_s"] <= SHOWS_DEGRADED_AFTER_S:
        pytest.skip(f"{name} was back {r['alive_s']:.2f} s after the kill: too soon for degraded to show")
    assert set(r["statuses_while_down"]) & {"degraded", "lost"}, r["statuses_while_down"]


def test_a_killed_observer_is_noticed_and_serves_again(drill):
    r = _victim(drill, "observer")
    assert "HTTP 0" in r["statuses_while_down"]  # nothing answered while it was down
    assert r["noticed_s"] is not None


def test_the_killed_recorders_file_is_readable_and_the_new_one_is_separate(drill):
    r = _victim(drill, "recorder")
    assert r["killed_file_messages"] > 100
    assert r["lost_s"] < 1.5, f"the newest recorded message is {r['lost_s']:.2f} s older than the kill"
    assert len(drill["recordings"]) == 2, drill["recordings"]


def test_a_restarted_observer_goes_on_from_its_checkpoint_without_moving_the_fused_pose(drill):
    # From the VO's position instead, it jumped 36.5 mm (the VO has drifted from the fused estimate).
    step = _victim(drill, "observer")["restart_step_mm"]
    assert step < 2.0, f"across the observer's restart the fused position moved {step:.2f} mm per frame"


def test_a_restarted_vo_does_not_drag_the_fused_pose(drill):
    # A restarted VO resumes from the fused pose; from the origin it dragged the tip 45 mm back. The
    # tip moves about 1 mm per frame here, and the estimate's own jitter is a few mm at most.
    step = _victim(drill, "vo")["max_state_step_mm"]
    assert step < 5.0, f"after the VO restarted the fused position jumped {step:.1f} mm in one frame"
