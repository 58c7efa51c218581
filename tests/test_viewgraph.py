"""The rotation-consensus pair filter and its helpers (sgformer_hloc.viewgraph) on generated view graphs."""

from __future__ import annotations

import numpy as np

from sgformer_hloc import geometry as geo
from sgformer_hloc import viewgraph as vg


def ring_graph(seed: int = 0, n: int = 16, noise_deg: float = 2.0, num_wrong: int = 40):
    """A ring of cameras looking at its centre: true pairs between neighbours (1 and 2 apart, many
    inliers, rotations with noise), wrong pairs across the ring (fewer inliers, rotations as wrong
    as the temple's: 45-180 deg off)."""
    rng = np.random.default_rng(seed)
    R = {i: geo.rotation_about_axis([0, 1, 0], 360.0 * i / n) @ geo.rotation_about_axis([1, 0, 0], rng.normal(0, 3))
         for i in range(n)}

    def noisy(Rm: np.ndarray, deg: float) -> np.ndarray:
        axis = rng.normal(size=3)
        return geo.rotation_about_axis(axis, deg) @ Rm

    edges, wrong = [], set()
    for i in range(n):
        for k in (1, 2):
            j = (i + k) % n
            a, b = min(i, j), max(i, j)
            edges.append(vg.Edge(a, b, int(rng.integers(250, 1200)),
                                 noisy(R[b] @ R[a].T, abs(rng.normal(0, noise_deg)))))
    while len(wrong) < num_wrong:
        i, j = sorted(rng.choice(n, 2, replace=False).tolist())
        if min(j - i, n - (j - i)) <= 3 or (i, j) in wrong:
            continue
        wrong.add((i, j))
        edges.append(vg.Edge(i, j, int(rng.integers(40, 200)), noisy(R[j] @ R[i].T, rng.uniform(45, 180))))
    return R, edges, wrong


def test_consensus_drops_exactly_the_wrong_pairs():
    R, edges, wrong = ring_graph()
    cons = vg.rotation_consensus(edges, seed=0)
    assert set(cons.dropped) == wrong
    assert len(cons.kept) == len(edges) - len(wrong)
    # absolute rotations: the truth up to one global rotation
    G = R[0].T @ cons.rotations[0]  # world-to-camera rotations: the ambiguity is on the world side
    errs = [geo.rotation_error(cons.rotations[i], R[i] @ G) for i in R]
    assert max(errs) < 5.0, errs  # pairs carry ~2 deg of noise each


def test_consensus_is_deterministic_and_keeps_pairs_without_rotation():
    _, edges, _ = ring_graph(seed=1)
    edges = [e for e in edges if (e.id0, e.id1) != (0, 8)]
    edges.append(vg.Edge(0, 8, 500, None))  # too few inliers for a rotation: not judged, kept
    a, b = vg.rotation_consensus(edges, seed=3), vg.rotation_consensus(edges, seed=3)
    assert a.kept == b.kept and a.dropped == b.dropped
    assert (0, 8) in a.kept


def test_a_wrong_pair_with_many_inliers_does_not_win():
    """One wrong pair with more inliers than any true one (1200 at most): the graph still rejects it.
    (Accepting it would cut the ring in two places, dropping six true pairs that carry more.)"""
    R, edges, _ = ring_graph(seed=2, num_wrong=0)
    edges.append(vg.Edge(0, 8, 1500, np.eye(3)))  # opposite views "matched" as if seen from one side
    cons = vg.rotation_consensus(edges, seed=0)
    assert cons.dropped == [(0, 8)]


def test_planar_pairs_are_judged_by_their_best_candidate():
    R, edges, _ = ring_graph(seed=4, num_wrong=0)
    good = vg.Edge(0, 2, 300, None, candidates=[geo.rotation_about_axis([1, 0, 0], 40) @ R[2] @ R[0].T,
                                                  R[2] @ R[0].T])  # one of its candidates is right
    wrong = vg.Edge(0, 8, 300, None, candidates=[np.eye(3), geo.rotation_about_axis([0, 0, 1], 30)])
    edges = [e for e in edges if (e.id0, e.id1) != (0, 2)] + [good, wrong]
    cons = vg.rotation_consensus(edges, seed=0)
    assert (0, 2) in cons.kept and cons.dropped == [(0, 8)]


def test_pycolmap_refinement_agrees_on_ring_graphs():
    """The consensus refined by pycolmap's rotation averaging (``averaging="pycolmap"``) keeps the
    pairs that the filter's own chordal averaging (the default) keeps on ring graphs, and its
    rotations stay near the truth. (Not on the SGFormer temple: rotation_consensus says why.)"""
    for seed in range(3):
        R, edges, wrong = ring_graph(seed=seed, num_wrong=50)
        a = vg.rotation_consensus(edges, seed=0, averaging="pycolmap")
        b = vg.rotation_consensus(edges, seed=0)
        assert set(a.kept) == set(b.kept) and set(a.dropped) == wrong
        G = R[0].T @ a.rotations[0]
        assert max(geo.rotation_error(a.rotations[i], R[i] @ G) for i in R) < 5.0


def test_average_rotations_solves_each_component():
    """pycolmap solves only the largest connected component of a pose graph; average_rotations
    solves each, and a node without edges keeps its start."""
    R, edges, _ = ring_graph(seed=0, num_wrong=0)
    R2, edges2, _ = ring_graph(seed=1, num_wrong=0)
    edges = edges + [vg.Edge(e.id0 + 100, e.id1 + 100, e.inliers, e.R) for e in edges2]
    nodes = sorted({e.id0 for e in edges} | {e.id1 for e in edges}) + [500]
    init = {n: np.eye(3) for n in nodes}
    rot = vg.average_rotations(nodes, edges, init)
    for truth, off in ((R, 0), (R2, 100)):
        G = truth[0].T @ rot[off]
        assert max(geo.rotation_error(rot[i + off], truth[i] @ G) for i in truth) < 5.0
    np.testing.assert_array_equal(rot[500], np.eye(3))
