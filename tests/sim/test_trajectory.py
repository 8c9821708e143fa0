import numpy as np
import pytest

from shared.geometry import forward_axis
from sim.mesh import tree_sdf
from sim.trajectory import fly_through


@pytest.fixture(scope="module")
def flight(small_tree):
    return fly_through(small_tree, seed=4, duration_s=90.0, fps=10.0)


def test_the_tip_never_leaves_the_lumen(flight, small_tree):
    sdf = tree_sdf(flight.q[:, :3], list(small_tree.branches), 1.5)
    assert sdf.max() < 0, f"the tip left the lumen by {sdf.max():.2f} mm"


def test_motion_follows_the_kinematic_model(flight):
    # p-dot = v d(phi, theta): between frames the displacement is along the heading.
    dp = np.diff(flight.q[:, :3], axis=0)
    moving = np.linalg.norm(dp, axis=1) > 0.2
    d = np.array([forward_axis(q[3], q[4]) for q in flight.q[1:]])
    along = np.abs(np.einsum("ij,ij->i", dp[moving], d[moving])) / np.linalg.norm(dp[moving], axis=1)
    assert np.median(along) > 0.99


def test_the_operator_varies_speed_pauses_retracts_and_twists(flight):
    v = flight.controls[:, 0]
    assert (v > 1.0).mean() > 0.4
    assert (v == 0).any()  # pauses
    assert (v < 0).any()  # retractions
    assert np.ptp(v[v > 0]) > 2.0  # variable speed
    assert np.abs(flight.controls[:, 1]).max() > 0.05  # twist
    assert len(flight.targets) >= 2  # reaches a leaf, backs out, goes on
    assert len(set(flight.branch.tolist())) >= 6


def test_duration_and_rate_are_as_asked(small_tree):
    short = fly_through(small_tree, seed=1, duration_s=30.0, fps=15.0)
    assert len(short.t_s) == 450 and short.t_s[1] == pytest.approx(1 / 15)


def test_the_same_seed_gives_the_same_flight(small_tree):
    a = fly_through(small_tree, seed=9, duration_s=10.0, fps=10.0)
    b = fly_through(small_tree, seed=9, duration_s=10.0, fps=10.0)
    assert np.array_equal(a.q, b.q)


def test_breathing_moves_the_truth_periodically_and_more_distally():
    from sim.simulation import SimConfig, breathing_offset

    config = SimConfig(breathing_mm=20.0, breathing_period_s=4.0)
    distal, proximal = np.array([150.0, 0, 0]), np.array([15.0, 0, 0])
    assert np.allclose(breathing_offset(distal, 0.0, config, 150.0), 0)  # exhale
    assert breathing_offset(distal, 2.0, config, 150.0)[0] == pytest.approx(20.0)  # full inhale
    assert breathing_offset(proximal, 2.0, config, 150.0)[0] == pytest.approx(2.0)
    assert np.allclose(breathing_offset(distal, 4.0, config, 150.0), 0, atol=1e-9)  # one period
    assert np.allclose(breathing_offset(distal, 2.0, SimConfig(), 150.0), 0)  # off by default


def test_a_cached_flight_is_the_planned_one_and_a_broken_cache_file_is_planned_again(
    small_tree, monkeypatch, tmp_path
):
    from sim import trajectory

    monkeypatch.setenv("BRONCHOVO_CACHE", str(tmp_path))
    planned = trajectory.cached_fly_through(small_tree, seed=9, duration_s=10.0, fps=10.0)
    (cached,) = (tmp_path / "flights").glob("flight-*.npz")

    def no_planning(*args, **kwargs):
        raise AssertionError("planned again, though it is cached")

    monkeypatch.setattr(trajectory, "fly_through", no_planning)
    loaded = trajectory.cached_fly_through(small_tree, seed=9, duration_s=10.0, fps=10.0)
    for field in ("t_s", "q", "controls", "branch"):
        assert np.array_equal(getattr(loaded, field), getattr(planned, field))
    assert loaded.targets == planned.targets
    assert loaded.containment_corrections == planned.containment_corrections
    with pytest.raises(AssertionError, match="planned again"):  # another duration is another flight
        trajectory.cached_fly_through(small_tree, seed=9, duration_s=11.0, fps=10.0)
    monkeypatch.undo()
    monkeypatch.setenv("BRONCHOVO_CACHE", str(tmp_path))
    cached.write_bytes(b"not an npz")
    again = trajectory.cached_fly_through(small_tree, seed=9, duration_s=10.0, fps=10.0)
    assert np.array_equal(again.q, planned.q)
    assert np.array_equal(planned.q, fly_through(small_tree, seed=9, duration_s=10.0, fps=10.0).q)
