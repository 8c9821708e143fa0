import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evaluation.observer_study import StudyConfig, make_trajectories, mean_rmse, settling_time
from services.observer.estimator import HighGainObserver, ObserverGains
from shared.geometry import angles_from_axis, forward_axis, forward_axis_jacobian


def _angle_deg(a, b) -> float:
    return math.degrees(math.acos(np.clip(np.dot(a, b), -1.0, 1.0)))


def _rotated(d, towards, angle_deg):
    axis = np.cross(d, towards)
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(axis * math.radians(angle_deg)).apply(d)


@pytest.mark.parametrize("theta0", [0.3, 0.8, 1.4])
def test_printed_law_is_not_descent_on_V_o(theta0):
    # dV_o/dt = -d_m^T J eta'. The gradient law makes it negative for every small error;
    # the printed law, J^T (d_hat x d_m), makes it positive (ascent) for some error directions.
    phi0 = 0.4
    d = forward_axis(phi0, theta0)
    J = forward_axis_jacobian(phi0, theta0)
    assert np.allclose(J.T @ d, 0.0)  # why J^T d_m equals J^T of the tangent error
    e1, e2 = J[:, 0] / np.linalg.norm(J[:, 0]), J[:, 1]
    gradient_rates, printed_rates = [], []
    for a in np.linspace(0, 2 * np.pi, 36, endpoint=False):
        d_m = d + 0.03 * (np.cos(a) * e1 + np.sin(a) * e2)
        d_m /= np.linalg.norm(d_m)
        gradient_rates.append(-d_m @ J @ (J.T @ d_m))
        printed_rates.append(-d_m @ J @ (J.T @ np.cross(d, d_m)))
    assert max(gradient_rates) < 0
    assert max(printed_rates) > 0 and min(printed_rates) < 0


@pytest.mark.parametrize("law", ["gradient", "geodesic"])
@pytest.mark.parametrize("theta0", [0.0, 0.5, 1.2])
def test_orientation_converges_from_60_degrees(law, theta0):
    d0 = forward_axis(0.3, theta0)
    d_m = _rotated(d0, [0.1, 0.3, 1.0], 60.0)
    obs = HighGainObserver(ObserverGains(orientation_law=law), initial_direction=d0)
    obs.initialised = True  # start from d0, not from the first measurement
    for k in range(60):  # 3 s at 20 Hz
        s = obs.update(k * 0.05, d_m=d_m)
    assert _angle_deg(s.direction, d_m) < 0.5
    assert 0.0 <= s.theta <= math.pi


def test_printed_law_does_not_converge_from_60_degrees():
    d0 = forward_axis(0.3, 0.5)
    d_m = _rotated(d0, [0.1, 0.3, 1.0], 60.0)
    obs = HighGainObserver(ObserverGains(orientation_law="printed"), initial_direction=d0)
    obs.initialised = True
    errors = [_angle_deg(obs.update(k * 0.05, d_m=d_m).direction, d_m) for k in range(200)]
    assert min(errors[100:]) > 10.0


def test_initialises_from_the_first_direction():
    d_m = forward_axis(1.0, 0.7)
    s = HighGainObserver().update(0.0, d_m=d_m)
    assert np.allclose((s.phi, s.theta), angles_from_axis(d_m), atol=1e-9)


def test_missing_measurements_are_skipped_and_motion_continues():
    obs = HighGainObserver(initial_direction=(1, 0, 0))
    obs.v = 10.0
    s = obs.update(0.0)
    s = obs.update(1.0)  # a 1 s gap, nothing measured: dead reckoning along d_hat
    assert s.measured == (False, False, False)
    # The first step integrates one nominal dt (0.5 mm), the gap 1 s (10 mm).
    assert np.allclose(s.position, [10.5, 0, 0])
    assert s.innovations.e_par == 0.0 and s.innovations.r_v == 0.0
    assert s.kappa == ObserverGains().kappa_init


def test_position_follows_a_constant_offset_and_speed_cue_sets_kappa():
    # Tip at rest at x = 30 mm, VO says so, looming cue says 0: the estimate goes there and stays.
    obs = HighGainObserver()
    for k in range(400):
        s = obs.update(k * 0.05, p_m=[30.0, 5.0, -5.0], d_m=[1.0, 0, 0], v_tilde=0.0)
    assert np.allclose(s.position, [30.0, 5.0, -5.0], atol=0.2)
    assert abs(s.speed) < 0.1


def test_kappa_is_projected_into_its_bounds():
    gains = ObserverGains(kappa_min=0.5, kappa_max=2.0, l_kappa=50.0)
    obs = HighGainObserver(gains)
    obs.v = 10.0
    for k in range(50):
        s = obs.update(k * 0.05, v_tilde=1000.0)
    assert s.kappa == 2.0


def test_rejects_bad_measurements():
    obs = HighGainObserver()
    with pytest.raises(ValueError, match="d_m"):
        obs.update(0.0, d_m=[0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="p_m"):
        obs.update(0.0, p_m=[math.nan, 0, 0])
    with pytest.raises(ValueError, match="orientation_law"):
        ObserverGains(orientation_law="nope")
    with pytest.raises(ValueError, match="preset"):
        ObserverGains.preset("nope")


def test_study_tuned_preset_beats_the_paper_gains_and_beats_raw_vo():
    config = StudyConfig(n_trajectories=4)
    trajectories = make_trajectories(config)
    paper = mean_rmse(trajectories, ObserverGains.preset("paper"), config)
    tuned = mean_rmse(trajectories, ObserverGains.preset("tuned"), config)
    raw = np.mean([np.sqrt(np.mean(np.sum((t.p_m - t.p_true) ** 2, 1))) for t in trajectories])
    assert tuned < paper < raw
    assert tuned < 10.0


def test_settling_time():
    t = np.arange(0, 5, 0.05)
    err = np.where(t < 2.0, 30.0, 1.0)
    assert 2.0 <= settling_time(t, err, 10.0) <= 2.5
    assert math.isnan(settling_time(t, np.full_like(t, 30.0), 10.0))


def test_estimator_imports_no_zenoh_torch_or_fastapi():
    code = (
        "import sys; import services.observer.estimator; "
        "bad = {'zenoh', 'torch', 'fastapi', 'uvicorn'} & set(sys.modules); assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_observer_and_recorder_processes_never_import_torch():
    # The cart PC installs the core only: build both services' runs and see what got imported.
    code = (
        "import sys\n"
        "from services.observer.__main__ import build_parser as ob, make_run as mo\n"
        "from services.recorder.__main__ import build_parser as rb, make_run as mr\n"
        "import services.observer.api\n"
        "mo(ob().parse_args([]))\n"
        "mr(rb().parse_args(['--out', sys.argv[1]]))\n"
        "bad = {'torch', 'ultralytics', 'torchvision'} & set(sys.modules)\n"
        "assert not bad, bad\n"
    )
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-c", code, f"{tmp}/x.mcap"], check=True)


def test_a_long_gap_coasts_a_bounded_time_and_a_repeated_stamp_moves_nothing():
    obs = HighGainObserver()
    obs.update(0.0, p_m=[0.0, 0.0, 0.0], d_m=[1.0, 0, 0])
    s = obs.update(20.0, p_m=[0.0, 10.0, 0.0], d_m=[1.0, 0, 0])  # 20 s without a step
    assert np.all(np.abs(s.position) < 20.0)  # explicit Euler stayed stable
    again = obs.update(20.0, p_m=[0.0, 10.0, 0.0])
    assert np.allclose(again.position, s.position)


def test_the_geodesic_step_uses_only_the_tangent_part_of_the_filtered_error():
    # The low-passed error was built while d_hat pointed elsewhere, so it has a part along the current
    # d_hat (|u . d_hat| reached 0.67 in one run). Only its tangent part says where to turn: here it has
    # none, and the measurement agrees with d_hat, so d_hat must not move. Stepping along the raw vector
    # makes cos d + sin u a non-unit vector whose acos gives a wrong theta.
    d0 = forward_axis(0.3, 0.5)
    obs = HighGainObserver(ObserverGains(orientation_law="geodesic"), initial_direction=d0)
    obs.initialised = True
    obs.update(0.0)  # the clock starts
    obs._ed, obs._fresh[1] = list(0.8 * d0), False  # a stale error, entirely along d_hat
    s = obs.update(0.05, d_m=d0)
    assert _angle_deg(s.direction, d0) < 1e-6


@pytest.mark.parametrize("channel", ["p_m", "d_m", "v_tilde"])
def test_a_measurement_back_after_a_dropout_restarts_its_low_pass(channel):
    # Before the dropout the channel measured one thing, after it another; the first innovation after
    # the gap is the new measurement's own error, not a blend with the stale filtered one.
    before = {"p_m": [30.0, 0.0, 0.0], "d_m": forward_axis(0.0, 0.6), "v_tilde": 8.0}[channel]
    after = {"p_m": [-30.0, 0.0, 0.0], "d_m": forward_axis(2.5, 0.6), "v_tilde": -8.0}[channel]
    obs = HighGainObserver(initial_direction=(1, 0, 0))
    obs.initialised = True
    t = 0.0
    for _ in range(10):
        obs.update(t, **{channel: before})
        t += 0.05
    for _ in range(5):
        obs.update(t)
        t += 0.05
    p, d, v, kappa = np.array(obs.p), obs_direction(obs), obs.v, obs.kappa
    s = obs.update(t, **{channel: after})
    if channel == "p_m":
        assert np.allclose(s.innovations.e_p, np.array(after) - p)
    elif channel == "d_m":
        assert np.allclose(obs._ed, np.array(after) - (np.array(after) @ d) * d)
    else:
        assert math.isclose(s.innovations.r_v, after - kappa * v)


def obs_direction(obs: HighGainObserver) -> np.ndarray:
    return forward_axis(obs.phi, obs.theta)


def test_the_default_preset_turns_the_azimuth_near_the_trachea_pole():
    # Every run starts looking down world x, theta = 0, where the gradient law's phi column vanishes:
    # from a 90 degree azimuth offset at theta = 0.1 it corrects at about alpha sin^2(theta) and parks.
    d0 = forward_axis(0.0, 0.1)
    d_m = forward_axis(math.pi / 2, 0.1)
    obs = HighGainObserver(ObserverGains.preset("paper"), initial_direction=d0)
    obs.initialised = True
    for k in range(60):  # 3 s at 20 Hz
        s = obs.update(k * 0.05, d_m=d_m)
    assert _angle_deg(s.direction, d_m) < 0.5
