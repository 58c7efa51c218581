"""Coarse and fine ground truth for LoFTR-style training (LoFTR's ``spvs_coarse`` / ``spvs_fine``).

Coarse GT (:func:`compute_supervision_coarse`), per batch element:

1. Grid points of image 0 at ``cell_index * coarse_scale`` in the resized/padded frame.
2. Warp them into image 1 -- with depth + pose + intrinsics (nearest-depth lookup at the original
   resolution, unproject with K0, move with T_0to1, project with K1) or with a homography ``H_0to1``
   (resized frame) -- and take the nearest coarse cell. Points with no valid depth, behind camera 1,
   outside image 1 or in its padded cells go to the sink index 0.
3. The same from image 1 to image 0; keep (i, j) only if the loop-back is mutual
   (``idx0[idx1[i]] == i``), i is not index 0 and i is not a padded cell.

Depth consistency (``depth_check``): LoFTR computes ``|d1 - z| / d1 < 0.2`` in ``warp_kpts`` but its
``spvs_coarse`` ignores it ("leads to worse results experimentally"); the mutual loop-back already
removes most occluded points. Default here: ``depth_check=False`` (LoFTR's behaviour); set it True
for the stricter variant. Zero (invalid) depth is always excluded explicitly (LoFTR relies on the
loop-back to reject those points).

Pixel frames: coordinates are pixel indices (pixel centres at integers), the frame of the model's
keypoints and of hloc. MegaDepth's (COLMAP's) intrinsics put pixel centres at +0.5, so by default
(``half_pixel=True``) the depth warp adds 0.5 before unprojecting and subtracts it after projecting,
and a resized index r maps to the original index ``(r + 0.5) * scale - 0.5`` -- exact for the
renders of :mod:`sgformer_hloc.synthetic`. ``half_pixel=False`` reproduces LoFTR (indices fed to
the intrinsics, ``r * scale``); the two differ by about half an original pixel.

A batch may mix depth, homography and teacher pairs: an element is supervised by its homography if
the batch has ``H_0to1`` and that element's matrix is non-zero (the collate fills zeros for depth
pairs), by its sparse correspondences ``corr0`` / ``corr1`` (resized frame, invalid rows at
``INVALID_COORD``; :mod:`.data.teacher`) if it has any, otherwise by depth.

Sparse correspondences: each valid correspondence goes to the coarse cell of image 0 whose grid
point is nearest its image-0 point; a cell keeps the correspondence nearest its grid point, if
within ``sparse_max_dist`` (2 px; the resized frame). The grid point's warp is taken as the
correspondence's image-1 point moved by the same (sub-cell) offset, a local translation that is
off by at most that offset times the local scale change; its nearest image-1 cell is the coarse GT
(one image-0 cell per image-1 cell: the nearest wins). Cells without a correspondence get no GT,
so, as with LoFTR's NLL over GT matches, unlabelled cells only enter through the softmax.
"""

from __future__ import annotations

import logging
from typing import Any, Mapping

import torch

logger = logging.getLogger(__name__)

#: Coordinate written for grid points whose warp is undefined; far outside any window.
INVALID_COORD = -1e5


def coarse_grid(h: int, w: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """(h*w, 2) float (x, y) integer coordinates of an h x w grid, row-major (index = x + y * w)."""
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return torch.stack([xs, ys], -1).reshape(-1, 2).float()


def coarse_mask(mask: torch.Tensor | None, h: int, w: int, scale: int, batch: int,
                device: torch.device | str = "cpu") -> torch.Tensor:
    """Full-resolution (B, H, W) validity mask -> (B, h*w) coarse mask sampled at cell top-left
    pixels (``mask[:, ::scale, ::scale]``, kornia's convention); all True when ``mask`` is None."""
    if mask is None:
        return torch.ones(batch, h * w, dtype=torch.bool, device=device)
    return mask[:, ::scale, ::scale][:, :h, :w].reshape(batch, -1).bool()


def _sample_nearest(depth: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """Nearest-pixel lookup of (Hd, Wd) ``depth`` at (N, 2) (x, y) points; 0 outside."""
    hd, wd = depth.shape
    xy = pts.round().long()
    inside = (xy[:, 0] >= 0) & (xy[:, 0] < wd) & (xy[:, 1] >= 0) & (xy[:, 1] < hd)
    out = torch.zeros(len(pts), dtype=depth.dtype, device=depth.device)
    xy = xy[inside]
    out[inside] = depth[xy[:, 1], xy[:, 0]]
    return out


def warp_points_depth(pts0: torch.Tensor, depth0: torch.Tensor, depth1: torch.Tensor,
                      T_0to1: torch.Tensor, K0: torch.Tensor, K1: torch.Tensor,
                      depth_check: bool = False, depth_thr: float = 0.2, half_pixel: bool = True,
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp (N, 2) pixels of image 0 into image 1 using depth, all in ORIGINAL-resolution pixel
    indices; K in the COLMAP frame if ``half_pixel`` (see the module docstring).

    Returns ``(pts1 (N, 2), valid (N,) bool)``: valid = depth0 > 0 at the nearest pixel, the point
    lies in front of camera 1 and, if ``depth_check``, ``|d1 - z| / d1 < depth_thr`` with d1 the
    nearest depth of image 1 at the warped point (so a point without depth in image 1 fails).
    """
    pts0 = pts0.double()
    z0 = _sample_nearest(depth0.double(), pts0)
    shift = 0.5 if half_pixel else 0.0
    homog = torch.cat([pts0 + shift, torch.ones_like(pts0[:, :1])], -1)
    cam0 = (torch.linalg.inv(K0.double()) @ homog.T) * z0[None]  # (3, N)
    cam1 = T_0to1[:3, :3].double() @ cam0 + T_0to1[:3, 3:].double()
    z1 = cam1[2]
    proj = K1.double() @ cam1
    pts1 = proj[:2] / proj[2:].clamp(min=1e-8)
    pts1 = pts1.T - shift
    valid = (z0 > 0) & (z1 > 1e-6)
    if depth_check:
        d1 = _sample_nearest(depth1.double(), pts1)
        valid &= (d1 > 0) & ((d1 - z1).abs() < depth_thr * d1.clamp(min=1e-12))
    return pts1.float(), valid


def warp_points_homography(pts: torch.Tensor, H: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Apply a 3x3 homography to (N, 2) points; ``valid`` = positive homogeneous coordinate."""
    homog = torch.cat([pts.double(), torch.ones_like(pts[:, :1]).double()], -1) @ H.double().T
    w = homog[:, 2]
    valid = w > 1e-8
    out = homog[:, :2] / torch.where(valid, w, torch.ones_like(w))[:, None]
    return out.float(), valid


def _nearest_cell(pts_i: torch.Tensor, valid: torch.Tensor, cell_valid: torch.Tensor,
                  h: int, w: int, scale: int) -> torch.Tensor:
    """Resized-frame points -> index of their nearest coarse cell, or the sink 0."""
    c = (pts_i / scale).round().long()
    inside = valid & (c[:, 0] >= 0) & (c[:, 0] < w) & (c[:, 1] >= 0) & (c[:, 1] < h)
    idx = torch.where(inside, c[:, 0] + c[:, 1] * w, torch.zeros_like(c[:, 0]))
    return torch.where(inside & cell_valid[idx], idx, torch.zeros_like(idx))


def _is_homography_pair(data: Mapping[str, Any], b: int) -> bool:
    return "H_0to1" in data and bool(data["H_0to1"][b].abs().sum() > 0)


def _is_sparse_pair(data: Mapping[str, Any], b: int) -> bool:
    return "corr0" in data and bool((data["corr0"][b, :, 0] > INVALID_COORD / 2).any())


def sparse_grid_warp(corr0: torch.Tensor, corr1: torch.Tensor, h0: int, w0: int, scale: int,
                     max_dist: float = 2.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp of image 0's coarse grid points from sparse correspondences (see module docstring):
    ``(w_pt0 (L, 2), valid (L,))`` in the resized frame."""
    ok = corr0[:, 0] > INVALID_COORD / 2
    c0, c1 = corr0[ok].double(), corr1[ok].double()
    cell = (c0 / scale).round().long()
    inside = (cell[:, 0] >= 0) & (cell[:, 0] < w0) & (cell[:, 1] >= 0) & (cell[:, 1] < h0)
    c0, c1, cell = c0[inside], c1[inside], cell[inside]
    grid = cell.double() * scale
    dist = (c0 - grid).norm(dim=1)
    near = dist <= max_dist
    c0, c1, grid, dist, idx = c0[near], c1[near], grid[near], dist[near], (cell[:, 0] + cell[:, 1] * w0)[near]
    w_pt0 = torch.full((h0 * w0, 2), INVALID_COORD, dtype=torch.float64, device=corr0.device)
    valid = torch.zeros(h0 * w0, dtype=torch.bool, device=corr0.device)
    if len(idx):
        order = torch.argsort(dist, descending=True)  # the nearest correspondence is written last
        w_pt0[idx[order]] = c1[order] + (grid[order] - c0[order])
        valid[idx] = True
    return w_pt0.float(), valid


def compute_supervision_coarse(data: dict[str, Any], conf: Mapping[str, Any], *,
                               depth_check: bool = False, depth_thr: float = 0.2,
                               half_pixel: bool = True, sparse_max_dist: float = 2.0) -> None:
    """Write LoFTR's coarse supervision into ``data`` (see module docstring and docs/data_contract.md).

    Writes ``conf_matrix_gt`` (B, L, S) float, ``spv_b_ids``/``spv_i_ids``/``spv_j_ids`` (long),
    ``spv_w_pt0_i`` (B, L, 2) (image-0 grid warped into image 1) and ``spv_pt1_i`` (B, S, 2) (image-1
    grid), both in the resized/padded frame. Undefined warps are set to ``INVALID_COORD``.
    """
    scale = int(conf.get("coarse_scale", 8))
    img0, img1 = data["image0"], data["image1"]
    device = img0.device
    B = img0.shape[0]
    h0, w0 = img0.shape[2] // scale, img0.shape[3] // scale
    h1, w1 = img1.shape[2] // scale, img1.shape[3] // scale
    pt0_i = coarse_grid(h0, w0, device) * scale  # (L, 2)
    pt1_i = coarse_grid(h1, w1, device) * scale  # (S, 2)
    m0 = coarse_mask(data.get("mask0"), h0, w0, scale, B, device)
    m1 = coarse_mask(data.get("mask1"), h1, w1, scale, B, device)

    conf_gt = torch.zeros(B, h0 * w0, h1 * w1, device=device)
    w_pt0_all = torch.full((B, h0 * w0, 2), INVALID_COORD, device=device)
    b_ids, i_ids, j_ids = [], [], []
    ar0 = torch.arange(h0 * w0, device=device)
    for b in range(B):
        if _is_sparse_pair(data, b):
            w_pt0, v0 = sparse_grid_warp(data["corr0"][b], data["corr1"][b], h0, w0, scale, sparse_max_dist)
            v0 = v0 & m0[b]
            w_pt0_all[b] = torch.where(v0[:, None], w_pt0, torch.full_like(w_pt0, INVALID_COORD))
            idx1 = _nearest_cell(w_pt0, v0, m1[b], h1, w1, scale)
            d = (w_pt0 - pt1_i[idx1]).norm(dim=1)
            cand = v0 & (ar0 != 0) & (idx1 != 0)
            # one image-0 cell per image-1 cell: keep the nearest (scatter in decreasing distance)
            owner = torch.full((h1 * w1,), -1, dtype=torch.long, device=device)
            i_c = ar0[cand][torch.argsort(d[cand], descending=True)]
            owner[idx1[i_c]] = i_c
            correct = cand & (owner[idx1] == ar0)
            i, j = ar0[correct], idx1[correct]
            conf_gt[b, i, j] = 1.0
            b_ids.append(torch.full_like(i, b))
            i_ids.append(i)
            j_ids.append(j)
            continue
        if _is_homography_pair(data, b):
            H = data["H_0to1"][b]
            w_pt0, v0 = warp_points_homography(pt0_i, H)
            w_pt1, v1 = warp_points_homography(pt1_i, torch.linalg.inv(H.double()))
        elif "depth0" in data and bool(data["depth0"][b].abs().sum() > 0):
            s0, s1 = data["scale0"][b].to(device), data["scale1"][b].to(device)
            c = 0.5 if half_pixel else 0.0
            w_pt0_o, v0 = warp_points_depth((pt0_i + c) * s0 - c, data["depth0"][b], data["depth1"][b],
                                            data["T_0to1"][b], data["K0"][b], data["K1"][b],
                                            depth_check, depth_thr, half_pixel)
            w_pt1_o, v1 = warp_points_depth((pt1_i + c) * s1 - c, data["depth1"][b], data["depth0"][b],
                                            data["T_1to0"][b], data["K1"][b], data["K0"][b],
                                            depth_check, depth_thr, half_pixel)
            w_pt0, w_pt1 = (w_pt0_o + c) / s1 - c, (w_pt1_o + c) / s0 - c
        else:
            logger.debug("pair %d has neither a homography nor depth: no supervision", b)
            continue
        v0 = v0 & m0[b]
        v1 = v1 & m1[b]
        w_pt0_all[b] = torch.where(v0[:, None], w_pt0, torch.full_like(w_pt0, INVALID_COORD))
        idx1 = _nearest_cell(w_pt0, v0, m1[b], h1, w1, scale)  # (L,)
        idx0 = _nearest_cell(w_pt1, v1, m0[b], h0, w0, scale)  # (S,)
        correct = (idx0[idx1] == ar0) & v0 & (ar0 != 0) & (idx1 != 0)
        i = ar0[correct]
        j = idx1[correct]
        conf_gt[b, i, j] = 1.0
        b_ids.append(torch.full_like(i, b))
        i_ids.append(i)
        j_ids.append(j)

    data["conf_matrix_gt"] = conf_gt
    if b_ids and sum(len(x) for x in b_ids) > 0:
        data["spv_b_ids"], data["spv_i_ids"], data["spv_j_ids"] = (torch.cat(x) for x in (b_ids, i_ids, j_ids))
    else:  # LoFTR's dummy GT so that the model's GT padding still works; it carries no loss
        logger.warning("No ground-truth coarse match in this batch (%s)", data.get("pair_names"))
        zero = torch.zeros(1, dtype=torch.long, device=device)
        data["spv_b_ids"], data["spv_i_ids"], data["spv_j_ids"] = zero, zero.clone(), zero.clone()
    data["spv_w_pt0_i"] = w_pt0_all
    data["spv_pt1_i"] = pt1_i[None].expand(B, -1, -1).contiguous()


def compute_supervision_fine(data: dict[str, Any], conf: Mapping[str, Any]) -> None:
    """Write ``expec_f_gt`` (M', 2): the GT sub-pixel offset of each coarse match (b_ids, i_ids,
    j_ids, GT pads included) in window units, ``(w_pt0_i[b,i] - pt1_i[b,j]) / fine_scale / (W//2)``
    with both points in the resized frame (equal to LoFTR's original-pixel formula)."""
    radius = int(conf.get("fine_window", 5)) // 2
    fine_scale = float(conf.get("fine_scale", 2))
    b, i, j = data["b_ids"], data["i_ids"], data["j_ids"]
    data["expec_f_gt"] = (data["spv_w_pt0_i"][b, i] - data["spv_pt1_i"][b, j]) / fine_scale / radius
