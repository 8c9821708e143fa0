"""bench accuracy's check of the loop closures against the truth (the truth is read here only)."""

import types

import numpy as np

from evaluation.bench_accuracy import FALSE_CLOSURE_MM, check_closures
from services.vo.loops import Closure, LoopConfig


def _at(x_mm: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x_mm
    return T


def _closer(place_seqs_and_times, closures):
    places = [types.SimpleNamespace(seq=s, t_s=t) for s, t in place_seqs_and_times]
    return types.SimpleNamespace(places=places, closures=closures, config=LoopConfig(min_age_s=8.0))


def test_a_closure_between_views_far_apart_is_false_and_revisits_are_counted():
    # Places at x = 0, 30, 0 (a revisit of the first, 20 s later) and 60 (nowhere seen before).
    truth = {0: (0.0, _at(0.0)), 1: (10.0, _at(30.0)), 2: (20.0, _at(1.0)), 3: (30.0, _at(60.0))}
    closer = _closer(
        [(0, 0.0), (1, 10.0), (2, 20.0), (3, 30.0)],
        [
            Closure(2, 0, _at(1.5), 40, 0.0),  # right, 0.5 mm off
            Closure(3, 1, _at(0.0), 35, 0.0),  # 30 mm apart: false
        ],
    )
    checked = check_closures(closer, truth)
    assert checked["closures"] == 2 and checked["false_closures"] == 1
    assert FALSE_CLOSURE_MM < 30.0
    assert checked["revisits"] == 1 and checked["revisits_closed"] == 1
    assert checked["closure_error_mm_median"] == np.median([0.5, 30.0])


def test_a_place_seen_again_too_soon_is_no_revisit():
    truth = {0: (0.0, _at(0.0)), 1: (2.0, _at(0.5))}
    checked = check_closures(_closer([(0, 0.0), (1, 2.0)], []), truth)
    assert checked["revisits"] == 0 and checked["closures"] == 0
    assert checked["closure_error_mm_median"] is None
