"""View-graph checks of SfM that look at many pairs at once: relative rotations of the verified
pairs, a shared focal length from them, the rotation-consensus pair filter, and the fold check.

Why: on symmetric, texture-poor scenes (Middlebury temple) dense matches between views from
opposite sides pass RANSAC (inlier ratios 0.2-0.45) with two-view geometry that is self-consistent
but wrong; incremental mapping then folds the model, registering every view at a wrong pose. One
pair cannot tell, but the graph can: the relative rotations of the true pairs compose into one set
of camera orientations, the wrong ones disagree with it. The temple's wrong pairs also have far
fewer inliers than its true neighbours (all above 400 inliers are true), so the consensus that
carries the most inliers is the true one.

- :func:`relative_rotations`: for every verified pair of a COLMAP database, the rotation of the
  essential matrix of its inlier matches (OpenCV RANSAC + cheirality), with the cameras' focal
  length, or, for cameras without a prior focal length (no EXIF), the median focal length that a
  first mapping's bundle adjustment found (:func:`focal_ratio_from_model`).
- :func:`rotation_consensus`: RANSAC over spanning trees of the view graph. Each hypothesis (the
  maximum-inlier spanning tree, then random inlier-weighted ones, seeded) chains relative rotations
  into absolute ones; its score is the inlier count of the pairs whose rotation agrees within
  ``threshold_deg``; the best is refined by robust rotation averaging. Pairs outside the consensus
  are dropped before mapping (:func:`drop_pairs`).
- :func:`fold_check`: after mapping, a registered camera whose verified pairs (by inliers) agree
  better on another orientation than on the model's is reported as a suspected fold.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from . import colmap
from .geometry import rotation_angle as _angle

logger = logging.getLogger(__name__)

#: bumped when the filter's results change for the same input (part of reconstruct's reuse stamp)
VERSION = 2
#: refinements of the consensus rotations (:func:`rotation_consensus`): the filter's own chordal
#: averaging (the default) or pycolmap's rotation averaging (:func:`average_rotations`)
AVERAGING = ("chordal", "pycolmap")
#: agreement threshold between a pair's rotation and the graph's (deg). The temple's true pairs
#: agree within 2-17 deg with an estimated focal length, its wrong ones disagree by 45-180 deg.
THRESHOLD_DEG = 20.0
#: pairs with fewer verified inliers get no rotation (too few for a stable essential matrix)
MIN_INLIERS = 15
#: two-view configurations whose rotation an essential matrix cannot give reliably: a homography
#: explains the matches (one plane, or no baseline); their homography's decomposition gives up
#: to four candidate rotations instead
NO_ROTATION = (pycolmap.TwoViewGeometryConfiguration.PLANAR, pycolmap.TwoViewGeometryConfiguration.PANORAMIC,
               pycolmap.TwoViewGeometryConfiguration.PLANAR_OR_PANORAMIC)


@dataclass
class Edge:
    """A verified pair: image ids, inliers, relative rotation ``R`` (cam1 <- cam0) or None, and
    for a pair that a homography explains (planar / panoramic) the candidate rotations of its
    homography's decomposition instead (ambiguous: agreeing with any one of them is agreeing)."""

    id0: int
    id1: int
    inliers: int
    R: np.ndarray | None = None
    candidates: list[np.ndarray] = field(default_factory=list)

    @property
    def rotations(self) -> list[np.ndarray]:
        """``[R]``, or a planar pair's candidates (empty if it has neither)."""
        return [self.R] if self.R is not None else self.candidates

    def residual(self, R0: np.ndarray, R1: np.ndarray) -> float | None:
        """Angle (deg) between this pair's rotation and ``R1 R0^T`` (absolute world -> camera
        rotations); the smallest over the candidates of a planar pair; None if it has neither."""
        if not self.rotations:
            return None
        return min(_angle(R @ R0 @ R1.T) for R in self.rotations)


@dataclass
class Consensus:
    """What :func:`rotation_consensus` found."""

    rotations: dict[int, np.ndarray]  # absolute rotations (world -> camera) of the consensus
    kept: list[tuple[int, int]]
    dropped: list[tuple[int, int]]
    residuals: dict[tuple[int, int], float] = field(default_factory=dict)


def _project_so3(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1, 1, -1]) @ Vt
    return R


@dataclass
class Verified:
    """The verified pairs of a COLMAP database, read once (before any pair is dropped)."""

    cameras: dict[int, pycolmap.Camera]
    images: dict[int, int]  # image id -> camera id
    names: dict[int, str]
    keypoints: dict[int, np.ndarray]  # COLMAP frame (pixel centres at +0.5)
    geoms: list[tuple[int, int, pycolmap.TwoViewGeometry]]


def read_verified(database: Path) -> Verified:
    """Cameras, images, keypoints and verified two-view geometries of ``database``."""
    with colmap.open_database(database) as db:
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        all_images = db.read_all_images()
        keypoints = {im.image_id: np.asarray(db.read_keypoints(im.image_id))[:, :2].astype(np.float64)
                     for im in all_images}
        out = [(a, b, g) for a, b, g in colmap.verified_two_view_geometries(db) if len(g.inlier_matches)]
    return Verified(cameras, {im.image_id: im.camera_id for im in all_images},
                    {im.image_id: im.name for im in all_images}, keypoints, out)


def focal_ratio_from_model(rec: pycolmap.Reconstruction) -> float | None:
    """Median focal length / longest image side over a model's registered images.

    Bundle adjustment refines each camera's focal length; even in a folded model most cameras end
    near the true value (Middlebury temple: median 2.29 against the true 2.37, a few diverged to
    0.5 or 8000), so the median is a focal prior for images without EXIF. (A focal length from the
    pairs' fundamental matrices alone is ill-conditioned for such narrow fields of view.)"""
    vals = []
    for i in rec.reg_image_ids():
        cam = rec.cameras[rec.images[i].camera_id]
        vals.append(cam.mean_focal_length() / max(cam.width, cam.height))
    # 3 digits: bundle adjustment's last digits vary between runs, and the pair filter must not
    return float(round(np.median(vals), 3)) if vals else None


def _normalized(camera: pycolmap.Camera, pts: np.ndarray, focal: float | None) -> np.ndarray:
    if focal is None:
        return np.asarray(camera.cam_from_img(pts), dtype=np.float64)
    return (pts - [camera.principal_point_x, camera.principal_point_y]) / focal


def relative_rotations(verified: Verified, cameras: Mapping[int, pycolmap.Camera] | None = None,
                       focal_ratio: float | None = None, seed: int = 0,
                       threshold_px: float = 2.0) -> list[Edge]:
    """Relative rotations of every verified pair.

    Cameras: ``cameras`` (a model's refined ones, for :func:`fold_check`, distortion included) or
    the database's; a database camera without a prior focal length (no EXIF) gets
    ``focal_ratio`` x its longest side when given (:func:`focal_ratio_from_model`)."""
    given = cameras is not None
    cameras = dict(cameras) if given else verified.cameras
    images, keypoints, geoms = verified.images, verified.keypoints, verified.geoms
    cv2.setRNGSeed(int(seed))
    edges = []
    for a, b, g in geoms:
        inl = np.asarray(g.inlier_matches)
        edge = Edge(a, b, len(inl))
        edges.append(edge)
        if len(inl) < MIN_INLIERS or images[a] not in cameras or images[b] not in cameras:
            continue
        ca, cb = cameras[images[a]], cameras[images[b]]
        fa, fb = (None if given or c.has_prior_focal_length or focal_ratio is None
                  else focal_ratio * max(c.width, c.height) for c in (ca, cb))
        pa = _normalized(ca, keypoints[a][inl[:, 0]], fa)
        pb = _normalized(cb, keypoints[b][inl[:, 1]], fb)
        scale = (fa or ca.mean_focal_length()) + (fb or cb.mean_focal_length())
        if not (np.isfinite(pa).all() and np.isfinite(pb).all()):
            continue
        if g.config in NO_ROTATION:
            edge.candidates = _homography_rotations(pa, pb, 2 * threshold_px / scale)
            continue
        try:
            E, mask = cv2.findEssentialMat(pa, pb, np.eye(3), cv2.RANSAC, 0.999, 2 * threshold_px / scale)
        except cv2.error:  # degenerate input (e.g. a diverged camera of a folded model)
            continue
        if E is None or E.shape != (3, 3):
            continue
        n, R, _, _ = cv2.recoverPose(E, pa, pb, np.eye(3), mask=mask)
        if n >= MIN_INLIERS:
            edge.R = R
    return edges


def _homography_rotations(pa: np.ndarray, pb: np.ndarray, threshold: float) -> list[np.ndarray]:
    """Candidate rotations (cam b <- cam a) of the homography of normalised points."""
    try:
        H, _ = cv2.findHomography(pa, pb, cv2.RANSAC, threshold)
        if H is None:
            return []
        _, rotations, _, _ = cv2.decomposeHomographyMat(H, np.eye(3))
    except cv2.error:
        return []
    return [np.asarray(R, dtype=np.float64) for R in rotations]


def _spanning_forest(nodes: Sequence[int], edges: Sequence[Edge], weights: np.ndarray) -> list[int]:
    """Indices of the edges of a maximum-weight spanning forest (scipy's minimum spanning tree of
    the weights turned into positive costs in reverse order)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import minimum_spanning_tree

    index = {n: k for k, n in enumerate(nodes)}
    rank = np.empty(len(edges))
    rank[np.argsort(-np.asarray(weights), kind="stable")] = np.arange(1, len(edges) + 1)
    rows = [index[e.id0] for e in edges]
    cols = [index[e.id1] for e in edges]
    tree = minimum_spanning_tree(coo_matrix((rank, (rows, cols)), shape=(len(nodes),) * 2)).tocoo()
    by_cost = {int(r): k for k, r in enumerate(rank)}
    return [by_cost[int(c)] for c in tree.data]


def _chain(nodes: Sequence[int], edges: Sequence[Edge], tree: Sequence[int]) -> dict[int, np.ndarray]:
    """Absolute rotations from a spanning forest (one root per component, identity)."""
    adj: dict[int, list[tuple[int, np.ndarray]]] = {n: [] for n in nodes}
    for k in tree:
        e = edges[k]
        adj[e.id0].append((e.id1, e.R))
        adj[e.id1].append((e.id0, e.R.T))
    rot: dict[int, np.ndarray] = {}
    for root in nodes:
        if root in rot:
            continue
        rot[root] = np.eye(3)
        stack = [root]
        while stack:
            i = stack.pop()
            for j, R_ji in adj[i]:
                if j not in rot:
                    rot[j] = R_ji @ rot[i]
                    stack.append(j)
    return rot


def _residuals(edges: Sequence[Edge], rot: Mapping[int, np.ndarray]) -> np.ndarray:
    return np.array([_angle(e.R @ rot[e.id0] @ rot[e.id1].T) for e in edges])


def average_rotations(nodes: Sequence[int], edges: Sequence[Edge], init: Mapping[int, np.ndarray],
                      seed: int = 0) -> dict[int, np.ndarray]:
    """Absolute rotations (world -> camera) of ``nodes`` from the relative rotations of ``edges``
    (weighted by their inliers) by pycolmap's rotation averaging (``pycolmap.run_rotation_averaging``,
    GLOMAP's solver: L1, then IRLS with Geman-McClure weights), started from ``init``.

    pycolmap solves the largest connected component of the pose graph only, so each component of
    ``edges`` is solved on its own; a node without an edge keeps its ``init`` rotation. Its own
    outlier filter (``max_rotation_error_deg``) is off: which pairs agree is the caller's test. The
    translations of the pose-graph edges are left at zero: rotation averaging does not read them."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    out = {n: np.asarray(init[n], np.float64) for n in nodes}
    if not edges:
        return out
    index = {n: k for k, n in enumerate(nodes)}
    _, label = connected_components(coo_matrix(
        (np.ones(len(edges)), ([index[e.id0] for e in edges], [index[e.id1] for e in edges])),
        shape=(len(nodes),) * 2), directed=False)
    opts = pycolmap.RotationEstimatorOptions({
        "random_seed": int(seed), "skip_initialization": True, "max_rotation_error_deg": 0.0,
        "reweighting": pycolmap.RotationAveragingReweighting.INLIER_MATCH_COUNT})
    for comp in np.unique(label[[index[e.id0] for e in edges]]):
        members = [n for n in nodes if label[index[n]] == comp]
        ids = {n: k + 1 for k, n in enumerate(members)}  # pycolmap's ids start at 1
        rec = pycolmap.Reconstruction()
        for n, i in ids.items():
            rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_PINHOLE", width=2, height=2,
                                                            params=[1.0, 1.0, 1.0], camera_id=i))
            rec.add_image_with_trivial_frame(
                pycolmap.Image(name=str(n), keypoints=np.zeros((0, 2)), camera_id=i, image_id=i),
                pycolmap.Rigid3d(pycolmap.Rotation3d(_project_so3(out[n])), np.zeros(3)))
        graph = pycolmap.PoseGraph()
        for e in edges:
            if e.id0 in ids:
                graph.add_edge(ids[e.id0], ids[e.id1], pycolmap.PoseGraphEdge(
                    cam2_from_cam1=pycolmap.Rigid3d(pycolmap.Rotation3d(_project_so3(e.R)), np.zeros(3)),
                    num_matches=int(e.inliers)))
        if not pycolmap.run_rotation_averaging(opts, graph, rec, []):
            logger.debug("pycolmap rotation averaging failed on a component of %d images", len(ids))
            continue
        for n, i in ids.items():
            image = rec.images[i]
            if image.has_pose:
                out[n] = np.asarray(image.cam_from_world().rotation.matrix())
    return out


def rotation_consensus(edges: Sequence[Edge], threshold_deg: float = THRESHOLD_DEG,
                       num_hypotheses: int = 100, seed: int = 0, averaging: str = "chordal") -> Consensus:
    """The set of pairs whose rotations agree with one orientation per camera, carrying the most
    inliers (RANSAC over spanning trees, then robust rotation averaging on the consensus).

    Hypotheses are built from the pairs with one rotation; planar pairs (candidate rotations) are
    judged against the result; pairs with neither (too few inliers) are kept. Components of the
    view graph are handled together (a spanning forest); the score only counts pairs inside a
    component.

    ``averaging``: the refinement of the best hypothesis: ``chordal`` (default: inlier-weighted
    chordal averaging over the consensus pairs, re-read each round) or ``pycolmap``
    (:func:`average_rotations`, GLOMAP's L1 + IRLS solver, from the hypothesis' rotations).

    Why pycolmap's rotation averaging does not replace the chordal refinement: it changes what the
    filter keeps where the filter matters. Both keep the same pairs on the tests' ring graphs
    (seeds 0-5, 40-70 wrong pairs), the rendered symmetric object (seed 1: 112 of 177 pairs) and
    the temple with SIFT (30 of 33); on the temple with SGFormer (120 verified pairs, 83 of them
    dropped) they part. The two solutions differ by about a degree, which puts a few pairs whose
    residual is near the 20 deg threshold (14-22 deg) on the other side: with the first focal
    estimate (2.66 x the longest side) pycolmap's drops three pairs that the chordal one keeps (two
    of them true: 3.6 and 10.8 deg from the true cameras) and keeps one it drops; the second
    calibration mapping then sees other pairs, its focal comes out 2.23 instead of 2.43 (the truth:
    2.37), 5 of the 120 pairs end on the other side, and the model registers 11 of 16 views at 2.3
    / 4.5 deg instead of 14 at 1.7 / 2.9 (2026-12-22, the slow temple test, same matches). On
    hololens_room with SIFT they part too, the other way round for the focal length: 264 against
    261 of 265 pairs kept, calibration focal 0.90 (pycolmap) against 1.09 (chordal), truth 0.92. The threshold and
    the calibration rounds were set and measured with the chordal refinement; changing it is a
    change of the filter, to be measured as one.

    Nor does it replace the RANSAC over spanning trees: it is a robust local solve from one start
    (its maximum spanning tree), which finds the orientations nearest that start that most pairs
    fit, weighted by residual; the filter's test is a different one, the orientations that carry
    the most inliers among all those the hypotheses reach. (On the graphs above where both agree,
    pycolmap's solve of all the pairs, without the RANSAC, also drops the same pairs.)"""
    usable = [e for e in edges if e.R is not None]
    if not usable:
        return Consensus({}, [(e.id0, e.id1) for e in edges], [])
    nodes = sorted({e.id0 for e in usable} | {e.id1 for e in usable})
    w = np.array([e.inliers for e in usable], dtype=np.float64)
    rng = np.random.default_rng(seed)
    best_rot, best_score = None, -1.0
    for h in range(max(1, num_hypotheses)):
        # hypothesis 0: the maximum-inlier tree; then trees drawn with log-inlier + Gumbel weights
        weights = w if h == 0 else np.log(w) + rng.gumbel(size=len(w))
        rot = _chain(nodes, usable, _spanning_forest(nodes, usable, weights))
        score = float(w[_residuals(usable, rot) < threshold_deg].sum())
        if score > best_score:
            best_rot, best_score = rot, score
    rot = best_rot
    if averaging == "pycolmap":
        # refine: pycolmap's rotation averaging (GLOMAP's solver: L1 then IRLS, inlier-weighted)
        # of the consensus pairs, from the hypothesis' rotations; the consensus is re-read from its
        # result until it stands (a full solve per round, where the chordal refinement below takes
        # one fixed-point step per round)
        inl = _residuals(usable, rot) < threshold_deg
        for _ in range(5):
            rot = average_rotations(nodes, [e for e, ok in zip(usable, inl) if ok], rot, seed=seed)
            new = _residuals(usable, rot) < threshold_deg
            if np.array_equal(new, inl):
                break
            inl = new
    elif averaging == "chordal":
        for _ in range(10):  # refine: inlier-weighted chordal averaging over the consensus pairs
            inl = _residuals(usable, rot) < threshold_deg
            new = {}
            for n in nodes:
                acc = np.zeros((3, 3))
                for e, ok, wk in zip(usable, inl, w):
                    if not ok:
                        continue
                    if e.id1 == n:
                        acc += wk * (e.R @ rot[e.id0])
                    elif e.id0 == n:
                        acc += wk * (e.R.T @ rot[e.id1])
                new[n] = _project_so3(acc) if acc.any() else rot[n]
            rot = new
    else:
        raise ValueError(f"averaging must be one of {AVERAGING}, not {averaging!r}")
    residuals = dict(zip(((e.id0, e.id1) for e in usable), map(float, _residuals(usable, rot))))
    # planar pairs are judged once the consensus stands, by their best candidate, where both images
    # are in one component of the rotation graph (else they cannot be judged and are kept)
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    index = {n: k for k, n in enumerate(nodes)}
    _, label = connected_components(coo_matrix(
        (np.ones(len(usable)), ([index[e.id0] for e in usable], [index[e.id1] for e in usable])),
        shape=(len(nodes),) * 2), directed=False)
    for e in edges:
        if e.R is None and e.id0 in index and e.id1 in index and label[index[e.id0]] == label[index[e.id1]]:
            r = e.residual(rot[e.id0], rot[e.id1])
            if r is not None:
                residuals[(e.id0, e.id1)] = r
    kept = [(e.id0, e.id1) for e in edges if residuals.get((e.id0, e.id1), 0.0) < threshold_deg]
    dropped = [(e.id0, e.id1) for e in edges if residuals.get((e.id0, e.id1), 0.0) >= threshold_deg]
    return Consensus(rot, kept, dropped, residuals)


def drop_pairs(database: Path, pairs: Sequence[tuple[int, int]]) -> None:
    """Remove the two-view geometries of ``pairs`` (the raw matches stay) so mapping ignores them."""
    with colmap.open_database(database) as db:
        for a, b in pairs:
            if db.exists_two_view_geometry(a, b):
                db.delete_two_view_geometry(a, b)


def fold_check(rec: pycolmap.Reconstruction, verified: Verified, threshold_deg: float = THRESHOLD_DEG,
               seed: int = 0) -> dict:
    """Cameras whose verified pairs agree better on another orientation than on the model's.

    Uses every verified pair (``verified``, read before any pair filter) whose images are both
    registered, the two-view rotations recomputed with the model's cameras. Each pair implies an
    orientation of each of its cameras (the other camera's model rotation composed with the pair's);
    a camera's support for an orientation is the inlier mass of its pairs implying it (within
    ``threshold_deg``). Suspected: the best orientation at least twice ``threshold_deg`` from the
    model's (so that no pair supports both) has more support than the model's. The wrong pairs of
    a symmetric scene (45-180 deg off, each in its own way) imply scattered orientations: they
    outvote a right camera only together, which does not count. Returns ``{"suspected": [names], "agreement": {name: model's share},
    "alternative": {name: best other orientation's share}, "pairs_checked": n, ...}``."""
    reg = {i: rec.images[i] for i in rec.reg_image_ids()}
    cams = {c: rec.cameras[c] for c in rec.cameras}
    rot = {i: np.asarray(im.cam_from_world().rotation.matrix()) for i, im in reg.items()}
    edges = relative_rotations(verified, cameras=cams, seed=seed)
    implied: dict[int, list[tuple[list[np.ndarray], float]]] = {}  # image -> [(orientations, inliers)]
    checked = 0
    for e in edges:
        if e.id0 not in reg or e.id1 not in reg or not e.rotations:
            continue
        checked += 1
        # R1 = R R0 (cam1 <- cam0): what the pair says of each camera, given the other's model pose
        implied.setdefault(e.id1, []).append(([R @ rot[e.id0] for R in e.rotations], float(e.inliers)))
        implied.setdefault(e.id0, []).append(([R.T @ rot[e.id1] for R in e.rotations], float(e.inliers)))
    agreement, alternative = {}, {}
    for i, pairs in implied.items():
        total = sum(w for _, w in pairs)

        def support(R: np.ndarray) -> float:
            return sum(w for opts, w in pairs if min(_angle(Q @ R.T) for Q in opts) < threshold_deg)

        others = [Q for opts, _ in pairs for Q in opts if _angle(Q @ rot[i].T) >= 2 * threshold_deg]
        agreement[reg[i].name] = support(rot[i]) / total
        alternative[reg[i].name] = max(map(support, others), default=0.0) / total
    suspected = sorted(n for n in agreement if alternative[n] > agreement[n])
    return {"suspected": suspected, "agreement": dict(sorted(agreement.items())),
            "alternative": dict(sorted(alternative.items())), "pairs_checked": checked,
            "threshold_deg": threshold_deg}
