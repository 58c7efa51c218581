"""Fine matching: w x w windows at 1/2 around each coarse match, correlation of the image-0 centre
vector with the image-1 window, softmax and expectation (no fine transformer, as in the paper)."""

from __future__ import annotations

import torch
from torch import Tensor, nn


def window_coords(cells: Tensor, width: int, size: int, stride: int) -> tuple[Tensor, Tensor]:
    """Rows and columns (M, size) each of the size x size patches centred at fine pixel
    (stride * x, stride * y) of coarse cell index ``cells`` (row-major over ``width`` cells)."""
    offs = torch.arange(size, device=cells.device) - size // 2
    return (cells // width * stride)[:, None] + offs, (cells % width * stride)[:, None] + offs


def window_inside(ys: Tensor, xs: Tensor, h: int, w: int) -> Tensor:
    """(M, size, size) bool: which pixels of the patches of :func:`window_coords` lie in an (h, w) map."""
    return ((ys >= 0) & (ys < h))[:, :, None] & ((xs >= 0) & (xs < w))[:, None, :]


def gather_windows(feat: Tensor, b_ids: Tensor, cells: Tensor, width: int, window: int,
                   stride: int) -> Tensor:
    """Windows (M, window^2, C) of a fine map feat (B, C, Hf, Wf), centred at fine pixel
    (stride * x, stride * y) of coarse cell index ``cells`` (row-major over ``width`` cells).

    Equivalent to LoFTR's F.unfold(kernel=window, stride, padding=window // 2) followed by
    indexing, but only the M selected windows are built, and the zero padding is a mask on them
    (no padded copy of the whole map).
    """
    h, w = feat.shape[-2:]
    ys, xs = window_coords(cells, width, window, stride)
    yy = ys.clamp(0, h - 1).repeat_interleave(window, dim=1)  # (M, w*w), row-major
    xx = xs.clamp(0, w - 1).repeat(1, window)
    out = feat[b_ids[:, None], :, yy, xx]  # (M, w*w, C)
    return out.masked_fill_(~window_inside(ys, xs, h, w).view(len(cells), -1, 1), 0.0)


class FinePreprocess(nn.Module):
    """Selects the windows and fuses the coarse feature of the match into them (LoFTR's and
    MatchFormer's FINE_CONCAT_COARSE_FEAT: down-project d_c -> d_f, concat, merge)."""

    def __init__(self, d_coarse: int, d_fine: int, window: int):
        super().__init__()
        self.window = window
        self.down_proj = nn.Linear(d_coarse, d_fine)
        self.merge_feat = nn.Linear(2 * d_fine, d_fine)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.kaiming_normal_(p, mode="fan_out", nonlinearity="relu")

    def forward(self, fine0: Tensor, fine1: Tensor, coarse0: Tensor, coarse1: Tensor,
                data: dict, head: nn.Module | None = None) -> tuple[Tensor, Tensor]:
        """fine maps (B, d_f, Hf, Wf); coarse tokens (B, L, d_c). -> windows (M, w^2, d_f) each.

        ``head``: fine0/fine1 are the input of this fine head (the FPN's ``Refine``), whose
        ``windows`` computes the windows from it (inference: the fine map is never made whole).
        """
        b_ids, i_ids, j_ids = data["b_ids"], data["i_ids"], data["j_ids"]
        c, ww = self.merge_feat.out_features, self.window**2
        if len(b_ids) == 0:
            empty = fine0.new_empty(0, ww, c)
            return empty, empty
        stride = data["hw0_f"][0] // data["hw0_c"][0]
        cut = gather_windows if head is None else head.windows
        w0 = cut(fine0, b_ids, i_ids, data["hw0_c"][1], self.window, stride)
        w1 = cut(fine1, b_ids, j_ids, data["hw1_c"][1], self.window, stride)
        return self.merge(w0, w1, coarse0, coarse1, b_ids, i_ids, j_ids)

    def merge(self, w0: Tensor, w1: Tensor, coarse0: Tensor, coarse1: Tensor, b_ids: Tensor,
              i_ids: Tensor, j_ids: Tensor) -> tuple[Tensor, Tensor]:
        """Windows (M, w'^2, d_f) each with the coarse feature of their match merged in."""
        ww = w0.shape[1]
        c_both = self.down_proj(torch.cat([coarse0[b_ids, i_ids], coarse1[b_ids, j_ids]]))
        w_both = torch.cat([w0, w1])
        w_both = self.merge_feat(torch.cat([w_both, c_both[:, None].expand(-1, ww, -1)], dim=-1))
        return w_both.chunk(2)


def spatial_expectation(heatmap: Tensor) -> tuple[Tensor, Tensor]:
    """Expectation and spread of (M, w, w) probabilities on the grid linspace(-1, 1, w).

    Returns coords (M, 2) as (x, y) in window units [-1, 1] and std (M,) = std_x + std_y (LoFTR).
    """
    m, w, _ = heatmap.shape
    grid = torch.linspace(-1, 1, w, device=heatmap.device, dtype=heatmap.dtype)
    px, py = heatmap.sum(dim=1), heatmap.sum(dim=2)  # marginals over x (columns) and y (rows)
    mean = torch.stack([(px * grid).sum(-1), (py * grid).sum(-1)], dim=-1)
    second = torch.stack([(px * grid**2).sum(-1), (py * grid**2).sum(-1)], dim=-1)
    std = (second - mean**2).clamp(min=1e-10).sqrt().sum(-1)
    return mean, std


class FineMatching(nn.Module):
    """Correlate the image-0 window centre with the image-1 window, softmax, expectation."""

    def __init__(self, window: int, fine_scale: int):
        super().__init__()
        self.window, self.fine_scale = window, fine_scale

    def forward(self, win0: Tensor, win1: Tensor, data: dict) -> None:
        m, ww, c = win0.shape
        if m == 0:
            data["expec_f"] = win0.new_empty(0, 3)
            data["mkpts0_f"], data["mkpts1_f"] = data["mkpts0_c"], data["mkpts1_c"]
            return
        centre = win0[:, ww // 2]
        sim = torch.einsum("mc,mrc->mr", centre, win1) / c**0.5
        heatmap = sim.softmax(dim=1).reshape(m, self.window, self.window)
        coords, std = spatial_expectation(heatmap)
        data["expec_f"] = torch.cat([coords, std[:, None]], dim=-1)
        offset = coords * (self.window // 2) * self.fine_scale  # window units -> input pixels
        data["mkpts0_f"] = data["mkpts0_c"]
        data["mkpts1_f"] = data["mkpts1_c"] + offset
