"""Covisibility of rendered views: the overlap of two views from their depth maps and the
pairwise overlap matrix (MegaDepth-style pair bins, covisibility retrieval)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .. import geometry as geo
from .world import Camera


def covisibility(cam0: Camera, depth0: np.ndarray, cam1: Camera, depth1: np.ndarray, stride: int = 4,
                 tolerance: float = 0.05) -> tuple[float, np.ndarray]:
    """Fraction of the surface seen by view 0 (depth > 0, sampled every ``stride`` px) that view 1
    sees too (inside the image, depth-consistent within ``tolerance`` relative), and the "central
    match" (x0, y0, x1, y1) of that shared region (hloc frame; zeros if none)."""
    ys, xs = np.mgrid[stride // 2:cam0.height:stride, stride // 2:cam0.width:stride]
    kpts0 = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    kpts0 = kpts0[depth0[kpts0[:, 1].astype(int), kpts0[:, 0].astype(int)] > 0]
    if len(kpts0) == 0:
        return 0.0, np.zeros(4)
    T = geo.relative_pose(cam0.T_w2c, cam1.T_w2c)
    kpts1, valid = geo.warp_points_depth(kpts0, depth0, cam0.K, cam1.K, T, depth1, consistency=tolerance)
    if not valid.any():
        return 0.0, np.zeros(4)
    k0, k1 = kpts0[valid], kpts1[valid]
    c = int(np.argmin(np.linalg.norm(k0 - np.median(k0, 0), axis=1)))
    return float(valid.mean()), np.concatenate([k0[c], k1[c]])


def overlap_matrix(cameras: Sequence[Camera], depths: Sequence[np.ndarray], stride: int = 4
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Pairwise overlap ``min(covis(i->j), covis(j->i))`` (n, n) and central matches (n, n, 4)."""
    n = len(cameras)
    frac, central = np.zeros((n, n)), np.zeros((n, n, 4))
    for i in range(n):
        for j in range(n):
            if i != j:
                frac[i, j], central[i, j] = covisibility(cameras[i], depths[i], cameras[j], depths[j], stride)
    return np.minimum(frac, frac.T), central
