"""Reference cameras (a COLMAP model, a Middlebury ``*_par.txt`` or a posed scene's
``cameras.txt``) and the camera errors of a model against them, after a robust similarity
alignment (Umeyama on camera centres and axes, seeded RANSAC over camera pairs)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pycolmap

from .. import datasets, localization, retrieval
from .. import geometry as geo
from .. import io as hio
from ..errors import DatasetError, ReconstructionError

def _is_posed_cameras(path: Path) -> bool:
    """Whether ``path`` is a posed scene's ``cameras.txt`` (:mod:`sgformer_hloc.datasets`: 17
    fields a line, ``#`` comments), not a Middlebury ``*_par.txt`` (22 fields)."""
    for raw in path.read_text(encoding="utf-8", errors="replace").splitlines():
        line = raw.strip()
        if line.startswith("#"):
            return "fx fy cx cy" in line
        if line:
            return len(line.split()) == 17
    return False


def read_reference_cameras(path: Path) -> dict[str, np.ndarray]:
    """{name: 3x4 world-to-camera} from a COLMAP model folder, a Middlebury ``*_par.txt``
    (``name k11..k33 r11..r33 t1 t2 t3``; an optional first line with the count), or a posed
    scene's ``cameras.txt`` (``name fx fy cx cy r11..r33 t1 t2 t3``, :func:`datasets.read_posed_cameras`)
    or the posed scene's folder."""
    path = Path(path)
    if path.is_dir() and datasets.is_posed_scene(path):
        path = path / datasets.POSED_CAMERAS
    if path.is_dir():
        rec = localization.load_model(path, "reference model")
        return retrieval.reconstruction_poses(rec)
    if not path.is_file():
        raise ReconstructionError(f"Reference cameras not found: {path}")
    if _is_posed_cameras(path):
        try:
            return {n: T[:3, :4] for n, (_, T) in datasets.read_posed_cameras(path).items()}
        except DatasetError as err:
            raise ReconstructionError(str(err)) from None
    out: dict[str, np.ndarray] = {}
    bad = []
    for lineno, raw in enumerate(hio.read_text(path, "reference cameras file").splitlines(), 1):
        parts = raw.split()
        if not parts or (lineno == 1 and len(parts) == 1 and parts[0].isdigit()):
            continue
        if len(parts) != 22:
            bad.append(f"  {path}:{lineno}: {len(parts)} fields, expected 22 (name k11..k33 r11..r33 t1 t2 t3)")
            continue
        try:
            v = np.array([float(x) for x in parts[1:]])
        except ValueError:
            bad.append(f"  {path}:{lineno}: non-numeric values")
            continue
        if parts[0] in out:
            bad.append(f"  {path}:{lineno}: {parts[0]} listed again")
        R, t = v[9:18].reshape(3, 3), v[18:21]
        out.setdefault(parts[0], np.concatenate([R, t[:, None]], 1))
    if bad:
        raise ReconstructionError("Bad reference camera lines:\n" + "\n".join(bad[:20]))
    if not out:
        raise ReconstructionError(f"No cameras in {path}")
    return out


def _centres(poses: Mapping[str, np.ndarray], names: Sequence[str]) -> np.ndarray:
    return np.stack([geo.camera_center(np.asarray(poses[n])) for n in names])


def _umeyama(src: np.ndarray, tgt: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity tgt = s R src + t (Umeyama 1991)."""
    mu_s, mu_t = src.mean(0), tgt.mean(0)
    xs, xt = src - mu_s, tgt - mu_t
    U, S, Vt = np.linalg.svd(xt.T @ xs / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / max((xs ** 2).sum() / len(src), 1e-18))
    return s, R, mu_t - s * R @ mu_s


def _augmented(poses: Mapping[str, np.ndarray], names: Sequence[str], arm: float) -> np.ndarray:
    """Per camera its centre and the points ``arm`` along its x, y and z axes (4 points), so that
    a similarity fitted to them also matches orientations (well posed for collinear centres)."""
    out = []
    for n in names:
        R, t = np.asarray(poses[n])[:3, :3], np.asarray(poses[n])[:3, 3]
        c = -R.T @ t
        out.extend([c, c + arm * R[0], c + arm * R[1], c + arm * R[2]])
    return np.array(out)


def camera_errors(rec: pycolmap.Reconstruction, reference: Mapping[str, np.ndarray],
                  inlier_fraction: float = 0.1, seed: int = 0) -> dict:
    """Similarity alignment of the registered cameras to the reference cameras, then camera-centre
    errors (reference units, and relative to the scene radius = median distance of the reference
    centres to their centroid) and rotation errors (deg).

    The similarity is a least-squares (Umeyama) fit to each camera's centre and three points along
    its axes (at 10% of the radius), so orientations count and a few near-collinear cameras still
    fix it; it is made robust by a seeded RANSAC over minimal sets of 2 cameras, inliers having a
    centre error below ``inlier_fraction`` x the radius, refitted on the inliers."""
    est = retrieval.reconstruction_poses(rec)
    by_base = {Path(n).name: n for n in est}
    common = [(n, by_base.get(Path(n).name, n)) for n in reference if by_base.get(Path(n).name, n) in est]
    out = {"num_reference": len(reference), "num_common": len(common)}
    if len(common) < 2:
        out["note"] = "fewer than 2 registered images with reference cameras: no alignment"
        return out
    ref_names, est_names = [a for a, _ in common], [b for _, b in common]
    tgt, src = _centres(reference, ref_names), _centres(est, est_names)
    radius = float(np.median(np.linalg.norm(tgt - tgt.mean(0), axis=1)))
    spread_src = float(np.median(np.linalg.norm(src - src.mean(0), axis=1)))
    arm_t = 0.1 * radius
    arm_s = arm_t * spread_src / max(radius, 1e-12)
    A_src = _augmented(est, est_names, arm_s)
    A_tgt = _augmented(reference, ref_names, arm_t)

    def fit(idx: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        rows = (idx[:, None] * 4 + np.arange(4)).ravel()
        return _umeyama(A_src[rows], A_tgt[rows])

    def centre_errors(sim: tuple[float, np.ndarray, np.ndarray]) -> np.ndarray:
        sc, R, t = sim
        return np.linalg.norm(src @ (sc * R).T + t - tgt, axis=1)

    n = len(common)
    best = np.ones(n, bool)
    if n >= 3:
        rng = np.random.default_rng(seed)
        best_count = -1
        combos = [(i, j) for i in range(n) for j in range(i + 1, n)]
        if len(combos) > 500:
            combos = [tuple(c) for c in rng.choice(n, (500, 2), replace=True) if c[0] != c[1]]
        for i, j in combos:
            inl = centre_errors(fit(np.array([i, j]))) <= inlier_fraction * radius
            if inl.sum() > best_count:
                best, best_count = inl, int(inl.sum())
        if best.sum() < 2:
            best = np.ones(n, bool)
    sim = fit(np.flatnonzero(best))
    s, R, t = sim
    dc = centre_errors(sim)
    dR = []
    for rn, en in common:
        R_est = np.asarray(est[en])[:3, :3] @ R.T  # camera-from-reference-world
        dR.append(geo.rotation_error(R_est, np.asarray(reference[rn])[:3, :3]))
    dR = np.array(dR)
    out.update({
        "scene_radius": radius, "alignment_inliers": int(best.sum()), "scale": s,
        "centre_error": {"median": float(np.median(dc)), "mean": float(np.mean(dc)), "max": float(np.max(dc))},
        "centre_error_relative": {"median": float(np.median(dc) / radius), "max": float(np.max(dc) / radius)},
        "rotation_error_deg": {"median": float(np.median(dR)), "mean": float(np.mean(dR)), "max": float(np.max(dR))},
        "per_image": {rn: {"centre": float(a), "rotation_deg": float(b)} for (rn, _), a, b in zip(common, dc, dR)},
        "missing": sorted(set(reference) - set(ref_names)),
    })
    return out
