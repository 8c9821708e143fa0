import math

import numpy as np

from sim.tree import CLEARANCE_MM, TreeParams, generate_tree, segment_distance


def test_the_tree_follows_airway_morphometry():
    tree = generate_tree(3)
    stats = tree.stats()
    assert stats["generations"] >= 7  # generations 0..6
    assert 16 <= 2 * tree[0].radius_start_mm <= 20
    p = TreeParams()
    for b in tree.branches:
        if b.parent is None:
            continue
        parent = tree[b.parent]
        ratio = b.radius_start_mm / parent.radius_start_mm
        assert p.minor_ratio[0] - 1e-9 <= ratio <= p.major_ratio[1] + 1e-9 or b.radius_start_mm == 0.8
        angle = math.degrees(math.acos(np.clip(np.dot(b.direction, parent.direction), -1, 1)))
        assert 20 <= angle <= 62
        assert b.radius_start_mm < parent.radius_start_mm  # radii shrink
        assert 1.2 <= b.length_mm / (2 * b.radius_start_mm) <= 3.6
    assert set(tree.lobes()) == {"RUL", "RML", "RLL", "LUL", "LLL"}


def test_the_tree_is_reproducible_per_seed_and_differs_between_seeds():
    a, b, c = generate_tree(5), generate_tree(5), generate_tree(6)
    assert len(a) == len(b)
    assert all(np.array_equal(x.end, y.end) for x, y in zip(a.branches, b.branches, strict=True))
    assert not np.allclose(a[1].end, c[1].end)


def test_unrelated_branches_never_intersect():
    for seed in (0, 1, 2):
        tree = generate_tree(seed)
        for i, a in enumerate(tree.branches):
            family = {a.id, a.parent, *a.children}
            if a.parent is not None:
                family |= set(tree[a.parent].children) | {tree[a.parent].parent}
            for b in tree.branches[i + 1 :]:
                if b.id in family or a.id in {b.parent, *b.children}:
                    continue
                gap = segment_distance(a.start, a.end, b.start, b.end)
                assert gap >= a.radius_start_mm + b.radius_start_mm + CLEARANCE_MM - 0.05, (seed, a.id, b.id)


def test_paths_and_ancestry():
    tree = generate_tree(1)
    leaf = tree.leaves[0]
    path = tree.path_to(leaf.id)
    assert path[0] == 0 and path[-1] == leaf.id
    assert all(tree[child].parent == parent for parent, child in zip(path, path[1:], strict=False))
    assert tree.is_ancestor(0, leaf.id) and not tree.is_ancestor(leaf.id, 0)
