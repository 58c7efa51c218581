"""Coarse matching, Eq. (7)-(9): dual softmax, mutual nearest neighbours, threshold, borders.

At inference the score matrix (L x S, i.e. (HW/64)^2 entries) is never materialised: it is
processed in row blocks with per-block log-sum-exp, so memory grows as block x S.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

NEG_INF = -1e9  # LoFTR's fill value for masked scores (a true -inf would give NaN rows)


def similarity(f0: Tensor, f1: Tensor, temperature: float) -> Tensor:
    """S = <f0 / sqrt(d), f1 / sqrt(d)> / temperature, (B, L, S) from (B, L, d) and (B, S, d)."""
    d = f0.shape[-1]
    return torch.einsum("bld,bsd->bls", f0 / d**0.5, f1 / d**0.5) / temperature


def masked_similarity(f0: Tensor, f1: Tensor, temperature: float, mask0: Tensor | None,
                      mask1: Tensor | None) -> Tensor:
    sim = similarity(f0, f1, temperature)
    if mask0 is not None:
        valid = mask0[:, :, None] & mask1[:, None, :]
        # LoFTR's -1e9, clamped so that fp16 autocast neither overflows here nor in 2 * S below
        sim = sim.masked_fill(~valid, max(NEG_INF, torch.finfo(sim.dtype).min / 4))
    return sim


def dual_softmax(f0: Tensor, f1: Tensor, temperature: float, mask0: Tensor | None = None,
                 mask1: Tensor | None = None) -> Tensor:
    """Dense dual-softmax probabilities P = softmax_row(S) * softmax_col(S), (B, L, S)."""
    sim = masked_similarity(f0, f1, temperature, mask0, mask1)
    return sim.softmax(dim=2) * sim.softmax(dim=1)


def _row_blocks(length: int, block: int):
    return [(i, min(i + block, length)) for i in range(0, length, block)]


@torch.no_grad()
def blockwise_dual_softmax_stats(f0: Tensor, f1: Tensor, temperature: float,
                                 mask0: Tensor | None = None, mask1: Tensor | None = None,
                                 block: int = 1024) -> dict[str, Tensor]:
    """Row/column maxima and argmaxima of the dual-softmax matrix, computed in row blocks.

    log P_ij = 2 S_ij - lse_row_i - lse_col_j, so two passes over row blocks suffice: the first
    accumulates both log-sum-exps, the second the maxima. Returns row_max, row_arg (B, L) and
    col_max, col_arg (B, S).
    """
    b, length, _ = f0.shape
    s = f1.shape[1]
    blocks = _row_blocks(length, block)
    sub = lambda m, i, j: None if m is None else m[:, i:j]  # noqa: E731
    lse_row = f0.new_empty(b, length)
    lse_col = f0.new_full((b, s), float("-inf"))
    for i, j in blocks:
        sim = masked_similarity(f0[:, i:j], f1, temperature, sub(mask0, i, j), mask1)
        lse_row[:, i:j] = sim.logsumexp(dim=2)
        lse_col = torch.logaddexp(lse_col, sim.logsumexp(dim=1))
    row_max, row_arg = f0.new_empty(b, length), f0.new_empty(b, length, dtype=torch.long)
    col_max = f0.new_full((b, s), float("-inf"))
    col_arg = f0.new_zeros(b, s, dtype=torch.long)
    for i, j in blocks:
        logp = masked_similarity(f0[:, i:j], f1, temperature, sub(mask0, i, j), mask1)
        if logp.dtype == lse_row.dtype:  # in place, the same operations in the same order: no
            logp.mul_(2).sub_(lse_row[:, i:j, None]).sub_(lse_col[:, None, :])  # block temporaries
        else:  # autocast: the out-of-place form promotes to the statistics' dtype
            logp = 2 * logp - lse_row[:, i:j, None] - lse_col[:, None, :]
        row_max[:, i:j], row_arg[:, i:j] = logp.max(dim=2)
        bmax, barg = logp.max(dim=1)
        better = bmax > col_max
        col_max = torch.where(better, bmax, col_max)
        col_arg = torch.where(better, barg + i, col_arg)
    row_max, col_max = row_max.exp(), col_max.exp()
    if mask0 is not None:  # padded cells carry no confidence
        row_max, col_max = row_max * mask0, col_max * mask1
    return {"row_max": row_max, "row_arg": row_arg, "col_max": col_max, "col_arg": col_arg}


def border_mask(hw: tuple[int, int], border: int, mask: Tensor | None, batch: int,
                device: torch.device) -> Tensor:
    """(B, h*w) bool, False within ``border`` cells of the image edge; with padding, the high
    side is taken at the valid extent (LoFTR's mask_border_with_padding)."""
    h, w = hw
    keep = torch.ones(batch, h, w, dtype=torch.bool, device=device)
    if border <= 0:
        return keep.flatten(1) if mask is None else mask.flatten(1)
    keep[:, :border] = False
    keep[:, :, :border] = False
    if mask is None:
        keep[:, h - border:] = False
        keep[:, :, w - border:] = False
        return keep.flatten(1)
    mask = mask.reshape(batch, h, w)
    for bi in range(batch):
        vh = int(mask[bi].sum(0).max())
        vw = int(mask[bi].sum(1).max())
        keep[bi, max(vh - border, 0):] = False
        keep[bi, :, max(vw - border, 0):] = False
    return (keep & mask).flatten(1)


def mutual_matches(row_max: Tensor, row_arg: Tensor, col_arg: Tensor, threshold: float,
                   valid0: Tensor | None = None, valid1: Tensor | None = None
                   ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Mutual nearest neighbours above ``threshold`` (strict, as LoFTR) -> b_ids, i_ids, j_ids, conf."""
    b = row_max.shape[0]
    mutual = torch.gather(col_arg, 1, row_arg) == torch.arange(row_arg.shape[1], device=row_arg.device)
    keep = mutual & (row_max > threshold)
    if valid0 is not None:
        keep &= valid0
    if valid1 is not None:
        keep &= torch.gather(valid1, 1, row_arg)
    b_ids, i_ids = keep.nonzero(as_tuple=True)
    j_ids = row_arg[b_ids, i_ids]
    return b_ids, i_ids, j_ids, row_max[b_ids, i_ids]


class CoarseMatching(nn.Module):
    """Dual-softmax coarse matcher with LoFTR's GT padding of the fine-stage samples in training."""

    def __init__(self, conf: dict):
        super().__init__()
        self.conf = conf

    def forward(self, f0: Tensor, f1: Tensor, data: dict, mask0: Tensor | None = None,
                mask1: Tensor | None = None) -> None:
        """f0 (B, L, d), f1 (B, S, d), coarse masks (B, L)/(B, S). Writes match fields into ``data``."""
        c = self.conf
        hw0, hw1 = data["hw0_c"], data["hw1_c"]
        b = f0.shape[0]
        valid0 = border_mask(hw0, c["border_rm"], mask0, b, f0.device)
        valid1 = border_mask(hw1, c["border_rm"], mask1, b, f0.device)
        if self.training:
            conf_matrix = dual_softmax(f0, f1, c["temperature"], mask0, mask1)
            data["conf_matrix"] = conf_matrix
            with torch.no_grad():
                row_max, row_arg = conf_matrix.max(dim=2)
                col_arg = conf_matrix.argmax(dim=1)
                b_ids, i_ids, j_ids, mconf = mutual_matches(row_max, row_arg, col_arg,
                                                            c["match_threshold"], valid0, valid1)
                b_ids, i_ids, j_ids, mconf, gt_mask = self.pad_with_ground_truth(
                    data, b_ids, i_ids, j_ids, mconf, mask0, mask1, f0.shape[1], f1.shape[1])
        else:
            stats = blockwise_dual_softmax_stats(f0, f1, c["temperature"], mask0, mask1,
                                                 c["coarse_block_rows"])
            data["coarse_stats"] = stats
            b_ids, i_ids, j_ids, mconf = mutual_matches(stats["row_max"], stats["row_arg"],
                                                        stats["col_arg"], c["match_threshold"],
                                                        valid0, valid1)
            if c.get("max_num_matches") and len(mconf) > c["max_num_matches"]:
                top = mconf.topk(c["max_num_matches"]).indices.sort().values
                b_ids, i_ids, j_ids, mconf = b_ids[top], i_ids[top], j_ids[top], mconf[top]
            gt_mask = torch.zeros_like(mconf, dtype=torch.bool)
        scale = c["coarse_scale"]
        w0, w1 = hw0[1], hw1[1]
        data.update(b_ids=b_ids, i_ids=i_ids, j_ids=j_ids, gt_mask=gt_mask, mconf=mconf[~gt_mask],
                    mkpts0_c=torch.stack([i_ids % w0, i_ids // w0], dim=1).float() * scale,
                    mkpts1_c=torch.stack([j_ids % w1, j_ids // w1], dim=1).float() * scale)

    def pad_with_ground_truth(self, data, b_ids, i_ids, j_ids, mconf, mask0, mask1, length, s):
        """LoFTR's training samples: predictions (capped) first, then random GT matches with conf 0."""
        c = self.conf
        if mask0 is not None:
            n_cand = int(torch.minimum(mask0.sum(1), mask1.sum(1)).sum())
        else:
            n_cand = int(data["image0"].shape[0]) * max(length, s)
        n_train = int(n_cand * c["train_coarse_percent"])
        n_min_pad = min(c["train_pad_num_gt_min"], n_train)
        n_max_pred = max(n_train - n_min_pad, 0)
        device = b_ids.device
        if len(b_ids) > n_max_pred:
            keep = torch.randint(len(b_ids), (n_max_pred,), device=device)
            b_ids, i_ids, j_ids, mconf = b_ids[keep], i_ids[keep], j_ids[keep], mconf[keep]
        n_pad = max(n_train - len(b_ids), n_min_pad)
        spv_b, spv_i, spv_j = data["spv_b_ids"], data["spv_i_ids"], data["spv_j_ids"]
        pad = torch.randint(len(spv_b), (n_pad,), device=device)
        gt_mask = torch.cat([torch.zeros(len(b_ids), dtype=torch.bool, device=device),
                             torch.ones(n_pad, dtype=torch.bool, device=device)])
        return (torch.cat([b_ids, spv_b[pad]]), torch.cat([i_ids, spv_i[pad]]),
                torch.cat([j_ids, spv_j[pad]]), torch.cat([mconf, mconf.new_zeros(n_pad)]), gt_mask)
