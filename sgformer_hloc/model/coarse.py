"""Coarse matching, Eq. (7)-(9): dual softmax, mutual nearest neighbours, threshold, borders.

At inference the score matrix (L x S, i.e. (HW/64)^2 entries) is never materialised: it is
processed in row blocks with per-block log-sum-exp, so memory grows as block x S.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

NEG_INF = -1e9  # LoFTR's fill value for masked scores (a true -inf would give NaN rows)


def similarity(f0: Tensor, f1: Tensor, temperature: float) -> Tensor:
    """S = <f0, f1> / (d * temperature), (B, L, S) from (B, L, d) and (B, S, d).

    One scale on the (B, L, d) side and one batched matmul: no (L, S)-sized scaling pass.
    """
    return torch.bmm(f0 * (1.0 / (f0.shape[-1] * temperature)), f1.transpose(1, 2))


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


# Column sums of a block go through one shift per block (its largest row maximum M) instead of
# one per column, so that the exponentials of the row log-sum-exp serve both. Exact unless a
# column's best score lies far below M (its terms would underflow): such columns, e.g. padded
# ones, take a per-column log-sum-exp instead. 60 keeps every term above 1e-26 of its column's sum.
_SHARED_SHIFT_MARGIN = 60.0


def _column_logsumexp(sim_t: Tensor, e: Tensor, row_lse_max: Tensor) -> Tensor:
    """log sum_i exp(S_ij) for a transposed block ``sim_t`` (S, n) of one image pair, given
    e = exp(S - rowmax) (S, n) and the row maxima (n,)."""
    shift = row_lse_max.max()
    weights = (row_lse_max - shift).exp()  # exp(rowmax_i - M) <= 1
    lse = torch.mv(e, weights).log_() + shift
    far = sim_t.amax(dim=1) < shift - _SHARED_SHIFT_MARGIN
    if far.any():
        lse[far] = sim_t[far].logsumexp(dim=1)
    return lse


@torch.no_grad()
def blockwise_dual_softmax_stats(f0: Tensor, f1: Tensor, temperature: float,
                                 mask0: Tensor | None = None, mask1: Tensor | None = None,
                                 block: int = 256, threshold: float | None = None
                                 ) -> dict[str, Tensor]:
    """Row/column maxima and argmaxima of the dual-softmax matrix, computed in blocks.

    Padded cells are left out (their scores, -1e9 in :func:`masked_similarity`, add exactly
    nothing to the sums of valid cells); each pair's valid cells go to :func:`_pair_stats`.
    Returns row_max, row_arg (B, L) and col_max, col_arg (B, S); padded cells hold 0, and with
    ``threshold`` so do the rows that cannot hold a match above it.
    """
    b, length, _ = f0.shape
    s = f1.shape[1]
    row_max, col_max = f0.new_zeros(b, length, dtype=torch.float32), f0.new_zeros(b, s, dtype=torch.float32)
    row_arg = f0.new_zeros(b, length, dtype=torch.long)
    col_arg = f0.new_zeros(b, s, dtype=torch.long)
    for bi in range(b):
        i0 = None if mask0 is None else mask0[bi].nonzero()[:, 0]
        i1 = None if mask1 is None else mask1[bi].nonzero()[:, 0]
        a = f0[bi] if i0 is None else f0[bi, i0]
        c = f1[bi] if i1 is None else f1[bi, i1]
        if len(a) == 0 or len(c) == 0:
            continue
        rmax, rarg, cmax, carg = _pair_stats(a, c, temperature, block, threshold)
        if i0 is None and i1 is None:
            row_max[bi], row_arg[bi], col_max[bi], col_arg[bi] = rmax, rarg, cmax, carg
            continue
        rows = slice(None) if i0 is None else i0
        cols = slice(None) if i1 is None else i1
        row_max[bi, rows] = rmax
        row_arg[bi, rows] = rarg if i1 is None else i1[rarg]
        col_max[bi, cols] = cmax
        col_arg[bi, cols] = carg if i0 is None else i0[carg]
    return {"row_max": row_max, "row_arg": row_arg, "col_max": col_max, "col_arg": col_arg}


def _pair_stats(f0: Tensor, f1: Tensor, temperature: float, block: int,
                threshold: float | None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """row_max, row_arg (L,), col_max, col_arg (S,) of the dual softmax of one pair (L, d), (S, d).

    log P_ij = 2 S_ij - lse_row_i - lse_col_j. One pass over blocks of rows, each held
    transposed, (S, rows), so that every reduction runs along contiguous memory, gives both
    log-sum-exps and, as lse_row is complete for the rows of a block, the column maxima and
    argmaxima. Row maxima need the complete lse_col: with ``threshold`` they are computed only
    for the rows a mutual match above it can use (the argmax rows of the columns whose maximum
    exceeds it; the others keep row_max 0), otherwise for all rows in a second pass.
    """
    length, s = len(f0), len(f1)
    f0s = f0 * (1.0 / (f0.shape[-1] * temperature))  # the scale of :func:`similarity`
    lse_row = f0.new_empty(length, dtype=torch.float32)  # float32 statistics under autocast too
    lse_col = lse_row.new_full((s,), float("-inf"))
    col_best = lse_col.clone()  # max_i 2 S_ij - lse_row_i
    col_arg = f0.new_zeros(s, dtype=torch.long)
    n_max = min(block, length)
    sim_buf = lse_row.new_empty(s * n_max)  # reused blocks: no page faults of fresh allocations
    e_buf = lse_row.new_empty(s * n_max)

    def scores(a: Tensor, b: Tensor) -> Tensor:
        out = sim_buf[:len(a) * len(b)].view(len(a), len(b))
        if a.dtype == torch.float32:
            return torch.mm(a, b.t(), out=out)
        return out.copy_(torch.mm(a, b.t()))  # autocast

    for i, j in _row_blocks(length, block):
        sim_t = scores(f1, f0s[i:j])  # (S, n): S_ij transposed
        row_m = sim_t.amax(dim=0)  # (n,)
        e = torch.sub(sim_t, row_m, out=e_buf[:s * (j - i)].view(s, j - i)).exp_()
        lse_row[i:j] = e.sum(dim=0).log_().add_(row_m)
        lse_col = torch.logaddexp(lse_col, _column_logsumexp(sim_t, e, row_m))
        bmax, barg = sim_t.mul_(2).sub_(lse_row[i:j]).max(dim=1)  # in place: 2 S - lse_row
        better = bmax > col_best
        col_best = torch.where(better, bmax, col_best)
        col_arg = torch.where(better, barg + i, col_arg)
    del e_buf
    col_max = (col_best - lse_col).exp_()
    row_max = torch.full_like(lse_row, float("-inf"))
    row_arg = f0.new_zeros(length, dtype=torch.long)
    rows = (torch.arange(length, device=f0.device) if threshold is None
            else torch.unique(col_arg[col_max > threshold]))
    for i, j in _row_blocks(len(rows), block):
        r = rows[i:j]
        logp = scores(f0s[r], f1)  # (n, S)
        logp.mul_(2).sub_(lse_row[r, None]).sub_(lse_col)
        row_max[r], row_arg[r] = logp.max(dim=1)
    return row_max.exp_(), row_arg, col_max, col_arg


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
                mask1: Tensor | None = None, all_rows: bool = False) -> None:
        """f0 (B, L, d), f1 (B, S, d), coarse masks (B, L)/(B, S). Writes match fields into ``data``;
        ``all_rows``: the inference statistics ``data["coarse_stats"]`` hold the row maxima of
        every row (heatmaps), not only of the rows that can match."""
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
                                                 c["coarse_block_rows"],
                                                 None if all_rows else c["match_threshold"])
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
