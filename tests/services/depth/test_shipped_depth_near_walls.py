"""The shipped depth network near the wall, where the looming cue's metric speed needs its depth.

The first weights, trained on fly-throughs that seldom reach a branch's end, read such views 2.5x
too deep (geometric mean over these views), and the cue read retractions 3x too fast. The shipped
weights were fine-tuned on frames that do (models/README.md); this holds them to it.
"""

import numpy as np

from services.depth.inference import load_depth_estimator
from shared.geometry import orthonormal_frame, unit
from shared.paths import default_weights


def _looking_down(direction: np.ndarray, position: np.ndarray) -> np.ndarray:
    x, y = orthonormal_frame(direction)
    T = np.eye(4)
    T[:3, :3] = np.c_[x, y, unit(direction)]
    T[:3, 3] = position
    return T


def test_the_shipped_network_reads_a_leafs_end_within_two_times_its_true_depth():
    from sim.simulation import SimConfig, Simulation
    from sim.tree import TreeParams

    # A held-out test tree (sim/seeds.py), with its randomised look; a small one, to build quickly.
    sim = Simulation(SimConfig(seed=2500, duration_s=1.0, randomize=True, tree=TreeParams(generations=4)))
    estimate_depth = load_depth_estimator(default_weights("depth"))
    log_ratios = []
    for leaf in sim.tree.leaves[:6]:
        for radii_back in (1.0, 2.0):  # 6-12 mm from the wall ahead
            T = _looking_down(leaf.direction, leaf.end - leaf.direction * radii_back * leaf.radius_end_mm)
            frame = sim.renderer.render(T, np.random.default_rng(0))
            true = frame.depth_mm
            seen = true > 0.5
            assert np.median(true[seen]) < 15.0  # the view is a near one
            pred = estimate_depth(frame.image_bgr)
            log_ratios.append(np.median(np.log(pred[seen] / true[seen])))
    assert np.exp(np.mean(log_ratios)) < 1.9  # the first weights: 2.5
