import numpy as np
from scipy.stats import pearsonr

from evaluation.sequences import forward_speed
from services.vo.looming import LoomingConfig, LoomingEstimator


def _true_vz(sim_run, order):
    return forward_speed(sim_run.t_s, sim_run.T_world_cam[order])[1:]


def _cues(sim_run, order, config=None, with_depth=True):
    est = LoomingEstimator(sim_run.frames[0].K, config)
    out = []
    for k, i in enumerate(order):
        depth = sim_run.depth_mm[order[k - 1]] if with_depth and k else None
        cue = est.update(sim_run.gray(i), sim_run.t_s[k], depth)
        if cue is not None:
            out.append(cue)
    return out


def test_the_depth_aware_cue_tracks_the_true_speed_in_mm_per_s(sim_run):
    order = np.arange(len(sim_run.frames))
    cues = _cues(sim_run, order)
    v = _true_vz(sim_run, order)
    speed = np.array([c.speed_mm_s for c in cues])
    assert all(c.valid for c in cues)
    assert pearsonr(v, speed)[0] > 0.5
    slope = np.polyfit(v, speed, 1)[0]
    assert 0.6 < slope < 1.4  # metric: kappa about 1
    assert pearsonr(v, [c.rho_dot_median for c in cues])[0] > 0.4


def test_retraction_turns_the_cue_negative(sim_run):
    forward = np.arange(len(sim_run.frames))
    backward = forward[::-1]
    v_fwd, v_back = _true_vz(sim_run, forward), _true_vz(sim_run, backward)
    assert v_fwd.mean() > 0 > v_back.mean()
    for order in (forward, backward):
        cues = _cues(sim_run, order)
        sign = np.sign(_true_vz(sim_run, order).mean())
        assert np.sign(np.median([c.rho_dot_median for c in cues])) == sign
        assert np.sign(np.median([c.speed_mm_s for c in cues])) == sign


def test_removing_rotation_helps(sim_run):
    order = np.arange(len(sim_run.frames))
    v = _true_vz(sim_run, order)
    with_rotation = _cues(sim_run, order, LoomingConfig(rotation="depth"))
    without = _cues(sim_run, order, LoomingConfig(rotation="none"))
    r_with = pearsonr(v, [c.rho_dot_median for c in with_rotation])[0]
    r_without = pearsonr(v, [c.rho_dot_median for c in without])[0]
    assert r_with > r_without


def test_no_depth_means_no_metric_cue_and_a_blank_frame_is_invalid(sim_run):
    cues = _cues(sim_run, np.arange(5), with_depth=False)
    assert cues and all(c.speed_mm_s is None for c in cues)
    est = LoomingEstimator(sim_run.frames[0].K)
    blank = np.zeros_like(sim_run.gray(0))
    assert est.update(blank, 0.0) is None
    cue = est.update(blank, 0.1)
    assert not cue.valid and cue.n_features == 0


def test_the_depth_aware_cue_is_unbiased_on_a_plane_coming_straight_at_the_camera():
    """A fronto-parallel textured plane at Z0 = 10 mm, the camera moving 0.6 mm toward it (6 mm/s at
    10 fps): every feature's image radius grows by Z0 / Z1. The depth of the earlier frame is Z0, so
    the cue must divide the radial step by the later radius, rho1 (rho_dot Z0 / rho1 = v); dividing by
    rho0 reads v Z0 / Z1, 6.38 mm/s here."""
    import cv2

    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (256, 256)).astype(np.float32), (0, 0), 2.0)
    first = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    K = np.array([[200.0, 0.0, 128.0], [0.0, 200.0, 128.0], [0.0, 0.0, 1.0]])
    z0, v, dt = 10.0, 6.0, 0.1
    zoom = z0 / (z0 - v * dt)
    M = np.array([[zoom, 0.0, 128.0 * (1 - zoom)], [0.0, zoom, 128.0 * (1 - zoom)]])
    second = cv2.warpAffine(first, M, (256, 256), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    est = LoomingEstimator(K)
    est.update(first, 0.0)
    cue = est.update(second, dt, np.full((256, 256), z0, np.float32))
    assert cue.valid and cue.speed_mm_s is not None
    assert abs(cue.speed_mm_s - v) < 0.02 * v


def test_on_a_faint_texture_beside_highlights_the_cue_tracks_the_wall_not_the_light():
    """A plane of faint texture (3 grey levels) coming at the camera, as on a smooth phantom wall,
    and two highlights that ride with the light (the same pixels in both frames). On the raw image
    the highlights' corners are all the features there are; on its local contrast the wall's own
    texture is tracked and the speed is read."""
    import cv2

    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.uniform(0, 1, (256, 256)).astype(np.float32), (0, 0), 2.0)
    texture = 120 + 3 * (texture - texture.mean()) / texture.std()
    K = np.array([[200.0, 0.0, 128.0], [0.0, 200.0, 128.0], [0.0, 0.0, 1.0]])
    z0, v, dt = 10.0, 6.0, 0.1
    zoom = z0 / (z0 - v * dt)
    M = np.array([[zoom, 0.0, 128.0 * (1 - zoom)], [0.0, zoom, 128.0 * (1 - zoom)]])
    second = cv2.warpAffine(texture, M, (256, 256), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    frames = []
    for image in (texture, second):
        image = image.copy()
        image[30:50, 30:50] = 255
        image[200:215, 180:200] = 250
        frames.append(np.clip(image, 0, 255).astype(np.uint8))

    def cue(config):
        est = LoomingEstimator(K, config)
        est.update(frames[0], 0.0)
        return est.update(frames[1], dt, np.full((256, 256), z0, np.float32))

    on_contrast, on_raw = cue(LoomingConfig()), cue(LoomingConfig(contrast_sigma_px=0.0))
    assert on_contrast.valid and abs(on_contrast.speed_mm_s - v) < 0.03 * v
    assert on_contrast.n_features > 100
    assert not on_raw.valid and on_raw.n_features < 20


def test_local_contrast_takes_the_lights_smooth_shading_out_and_keeps_the_texture():
    import cv2

    from services.vo.features import local_contrast

    rng = np.random.default_rng(1)
    v, u = np.mgrid[0:128, 0:128]
    shading = 40 + 180 * np.exp(-((u - 64.0) ** 2 + (v - 64.0) ** 2) / (2 * 40.0**2))  # the LED's falloff
    texture = cv2.GaussianBlur(rng.uniform(-1, 1, (128, 128)).astype(np.float32), (0, 0), 1.5)
    image = np.clip(shading * (1 + 0.1 * texture / texture.std()), 0, 255).astype(np.uint8)
    out = local_contrast(image, 8.0).astype(float)
    inner = (slice(16, 112), slice(16, 112))
    shading_in = lambda x: abs(np.corrcoef(x[inner].ravel(), shading[inner].ravel())[0, 1])  # noqa: E731
    assert shading_in(image.astype(float)) > 0.9 and shading_in(out) < 0.25  # the shading is gone
    assert np.corrcoef(out[inner].ravel(), texture[inner].ravel())[0, 1] > 0.8  # texture kept
    # The texture's contrast is the same where the light is bright and where it is dim.
    centre, corner = out[48:80, 48:80].std(), out[16:40, 16:40].std()
    assert 0.7 < centre / corner < 1.4


def _wall_scene(tx: float, tz: float):
    """Features on a wall 2-6 mm to one side of a camera that moves sideways and along its axis."""
    rng = np.random.default_rng(0)
    K = np.array([[200.0, 0.0, 128.0], [0.0, 200.0, 128.0], [0.0, 0.0, 1.0]])
    # A wall x = -3 mm + 0.1 z seen on the left, and the airway's far end, 40 mm ahead, on the right.
    z_wall = rng.uniform(2.0, 6.0, 150)
    wall = np.c_[-3.0 + 0.1 * z_wall, rng.uniform(-2.0, 2.0, 150), z_wall]
    far = np.c_[rng.uniform(0.0, 30.0, 60), rng.uniform(-20.0, 20.0, 60), np.full(60, 40.0)]
    X = np.r_[wall, far]
    project = lambda P: (P[:, :2] / P[:, 2:3]) * 200.0 + 128.0  # noqa: E731
    p0, p1 = project(X), project(X - np.array([tx, 0.0, tz]))
    inside = (p0 >= 0).all(1) & (p0 < 256).all(1) & (p1 >= 0).all(1) & (p1 < 256).all(1)
    return K, p0[inside], X[inside, 2], p1[inside]


def test_the_translation_fit_reads_insertion_where_sideways_motion_near_a_wall_fools_the_radial_median():
    """Backing out of a leaf at 3 mm/s while drifting 1 mm/s away from the wall (10 fps): the wall's
    features stream sideways, and their radial part is no insertion. The fit of the whole
    translation is exact; the radial median is not."""
    dt, tx, tz = 0.1, 0.1, -0.3
    K, p0, z0, p1 = _wall_scene(tx, tz)
    est = LoomingEstimator(K, LoomingConfig(speed_model="translation"))
    assert abs(est._translation_speed(p0, z0, p1, None, dt) - tz / dt) < 0.01
    centre = K[:2, 2]
    rho0, rho1 = np.linalg.norm(p0 - centre, axis=1), np.linalg.norm(p1 - centre, axis=1)
    radial = float(np.median((rho1 - rho0) / dt / rho1 * z0))
    assert abs(radial - tz / dt) > 1.0


def test_the_translation_fit_shrugs_off_features_with_a_wrong_depth():
    dt, tx, tz = 0.1, 0.05, 0.4
    K, p0, z0, p1 = _wall_scene(tx, tz)
    z_bad = z0.copy()
    z_bad[::5] *= 3.0  # a fifth of the features read three times too deep
    est = LoomingEstimator(K, LoomingConfig(speed_model="translation"))
    assert abs(est._translation_speed(p0, z_bad, p1, None, dt) - tz / dt) < 0.1 * abs(tz / dt)


def test_a_flow_that_no_translation_explains_gives_no_speed_rather_than_a_wrong_one():
    """Every feature mistracked by a few px (as on an overexposed wall close to the tip): the fit's
    residuals spread wider than max_fit_spread_px, so there is no speed; the same scene tracked
    well gives its speed."""
    dt, tx, tz = 0.1, 0.05, 0.4
    K, p0, z0, p1 = _wall_scene(tx, tz)
    est = LoomingEstimator(K, LoomingConfig(speed_model="translation"))
    assert abs(est._translation_speed(p0, z0, p1, None, dt) - tz / dt) < 0.01
    rng = np.random.default_rng(1)
    mistracked = p1 + rng.normal(0.0, 4.0, p1.shape)
    assert est._translation_speed(p0, z0, mistracked, None, dt) is None
    lenient = LoomingEstimator(K, LoomingConfig(speed_model="translation", max_fit_spread_px=1e9))
    assert lenient._translation_speed(p0, z0, mistracked, None, dt) is not None


def test_both_speed_models_track_the_true_speed_on_the_simulator(sim_run):
    order = np.arange(len(sim_run.frames))
    v = _true_vz(sim_run, order)
    for model in ("radial", "translation"):
        speed = np.array([c.speed_mm_s for c in _cues(sim_run, order, LoomingConfig(speed_model=model))])
        assert pearsonr(v, speed)[0] > 0.5, model


def test_tracks_given_are_used_and_too_few_of_them_are_tracked_again(sim_run, monkeypatch):
    from services.vo import looming
    from services.vo.features import local_contrast, track_klt

    own_tracking = []
    monkeypatch.setattr(looming, "track_klt", lambda *a: own_tracking.append(1) or track_klt(*a))
    K = sim_run.frames[0].K
    given, own = LoomingEstimator(K), LoomingEstimator(K)
    for est in (given, own):
        est.update(sim_run.gray(0), sim_run.t_s[0])
    # The same features the estimator would track itself, found and tracked outside it.
    c0, c1 = (local_contrast(sim_run.gray(i), 8.0) for i in (0, 1))
    import cv2

    p0 = cv2.goodFeaturesToTrack(c0, 300, 0.01, 5, blockSize=7).reshape(-1, 2)
    p1, ok = track_klt(c0, c1, p0, 1.0)
    depth = sim_run.depth_mm[0]
    from_tracks = given.update(sim_run.gray(1), sim_run.t_s[1], depth, tracks=(p0[ok], p1[ok]))
    assert own_tracking == []
    tracked_itself = own.update(sim_run.gray(1), sim_run.t_s[1], depth)
    assert own_tracking == [1]
    assert from_tracks.n_features == tracked_itself.n_features
    assert from_tracks.speed_mm_s == tracked_itself.speed_mm_s
    # Fewer than min_features given: it finds and tracks its own.
    few = given.update(sim_run.gray(2), sim_run.t_s[2], sim_run.depth_mm[1], tracks=(p0[:5], p1[:5]))
    assert own_tracking == [1, 1] and few.n_features >= LoomingConfig().min_features
