"""Attention primitives: multi-head linear attention (elu + 1), softmax attention, 2D axial RoPE."""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.nn.attention import SDPBackend, sdpa_kernel

# Every SDPA backend, enabled for our calls whatever the process-wide flags say: another library's
# ``torch.backends.cuda.enable_flash_sdp(False)`` (LightGlue calls it when built without flash)
# also turns off the CPU flash kernel, and SDPA then falls back to the math path, 3-4x slower here.
_SDPA_BACKENDS = [SDPBackend.FLASH_ATTENTION, SDPBackend.EFFICIENT_ATTENTION,
                  SDPBackend.CUDNN_ATTENTION, SDPBackend.MATH]


def elu_feature_map(x: Tensor) -> Tensor:
    """phi(x) = elu(x) + 1, the positive feature map of linear attention (Katharopoulos et al.)."""
    return F.elu(x) + 1.0


def linear_attention(q: Tensor, k: Tensor, v: Tensor, q_mask: Tensor | None = None,
                     kv_mask: Tensor | None = None, eps: float = 1e-6, inplace: bool = False,
                     out: Tensor | None = None) -> Tensor:
    """Multi-head linear attention, Eq. (4): out_l = sum_s phi(q_l).phi(k_s) v_s / sum_s phi(q_l).phi(k_s).

    Args:
        q: (B, L, H, D) queries. k: (B, S, H, D) keys. v: (B, S, H, Dv) values.
        q_mask: (B, L) bool, zeroes invalid queries. kv_mask: (B, S) bool, drops invalid keys.

    Returns:
        (B, L, H, Dv). Cost O((L + S) D Dv) instead of O(L S). As in LoFTR there is no 1/sqrt(D).

    All heads go through single batched matmuls on the flat (B, N, H*D) layout, with the per-head
    sums as block-diagonal matrices: H times the FLOPs of the per-head products, which are tiny,
    but no head permutes, which dominate on CPU at 1/2 resolution.

    ``inplace`` (inference): the feature map overwrites q and k, and the normalisation the
    product: the same values without two (L, H*D)-sized temporaries. ``out``: a (B, L, H*Dv)
    view (e.g. half of a wider buffer) that receives the result.
    """
    b, length, h, d = q.shape
    dv = v.shape[-1]
    # TSA's Q = K = T_s (two views of one tensor): map once
    same = q is k or (q.data_ptr() == k.data_ptr() and q.shape == k.shape and q.stride() == k.stride())
    phi = (lambda x: F.elu_(x).add_(1.0)) if inplace else elu_feature_map
    qf = phi(q.reshape(b, length, h * d))
    kf = qf if same else phi(k.reshape(b, -1, h * d))
    vf = v.reshape(b, -1, h * dv)
    if q_mask is not None:
        qf = qf * q_mask[:, :, None]
    if kv_mask is not None:
        kf = kf * kv_mask[:, :, None]
        vf = vf * kv_mask[:, :, None]
    # LoFTR's fp16 overflow guard: V / S before the KV sum, x S after; a no-op in fp32
    s = vf.shape[1] if vf.dtype in (torch.float16, torch.bfloat16) else 1
    head_k = torch.arange(h * d, device=q.device) // d
    head_v = torch.arange(h * dv, device=q.device) // dv
    blocks = (head_k[:, None] == head_v[None]).to(qf.dtype)  # (HD, HDv) block-diagonal ones
    kv = torch.bmm(kf.transpose(1, 2), vf / s if s > 1 else vf) * blocks  # (B, HD, HDv)
    k_sum = kf.sum(dim=1)[:, :, None] * (head_k[:, None] == torch.arange(h, device=q.device)).to(qf.dtype)
    z = torch.bmm(qf, k_sum).add_(eps)  # (B, L, H): phi(q_l) . sum_s phi(k_s), per head
    res = torch.bmm(qf, kv, out=out).view(b, length, h, dv)
    if inplace or out is not None:  # normalised (and fp16-rescaled) in place, so also in ``out``
        res = res.div_(z[..., None])
        return res.mul_(s) if s > 1 else res
    res = res / z[..., None]
    return res * s if s > 1 else res


def softmax_attention(q: Tensor, k: Tensor, v: Tensor, kv_mask: Tensor | None = None) -> Tensor:
    """Scaled dot-product softmax attention on (B, L, H, D) tensors, invalid keys masked out.

    Returns a (B, L, H, D) view of the (B, H, L, D) result. On CPU, SDPA's fused flash kernel
    (online softmax over key blocks, nothing L x S-sized) is the cheapest exact path: at
    4800 tokens and head width 32 it runs at ~110 GFLOP/s on 2 threads, the math path at ~25.
    """
    mask = None
    if kv_mask is not None:
        mask = kv_mask[:, None, None, :]  # (B, 1, 1, S), True = attend
    with sdpa_kernel(_SDPA_BACKENDS):
        out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2),
                                             attn_mask=mask)
    return out.transpose(1, 2)


def rope_angles(height: int, width: int, dim: int, theta: float = 10000.0,
                device: torch.device | None = None) -> Tensor:
    """Angles of 2D axial rotary position encoding for a (height, width) grid, shape (H*W, dim/2).

    Rotation pair m (channels m and m + dim/2) turns by pos * theta^(-(m // 2) / (dim / 4)), with
    pos the row index for even m and the column index for odd m (ELoFTR's axial layout), so every
    frequency sees both axes.
    """
    if dim % 4:
        raise ValueError(f"2D RoPE needs a channel count divisible by 4, got {dim}")
    freqs = theta ** (-torch.arange(dim // 4, device=device, dtype=torch.float32) / (dim // 4))
    ys, xs = torch.meshgrid(torch.arange(height, device=device, dtype=torch.float32),
                            torch.arange(width, device=device, dtype=torch.float32), indexing="ij")
    ang_y = ys.reshape(-1, 1) * freqs  # (N, dim/4)
    ang_x = xs.reshape(-1, 1) * freqs
    return torch.stack([ang_y, ang_x], dim=-1).reshape(-1, dim // 2)  # pairs alternate y, x


@functools.lru_cache(maxsize=32)
def rope_tables(height: int, width: int, dim: int, theta: float = 10000.0,
                device: torch.device | None = None) -> tuple[Tensor, Tensor]:
    """Cached (cos, sin) of :func:`rope_angles`. Built outside inference mode, so that tables
    first made during evaluation can still be saved for backward in training."""
    with torch.inference_mode(False):
        angles = rope_angles(height, width, dim, theta, device)
        return angles.cos(), angles.sin()


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor, out: Tensor | None = None) -> Tensor:
    """Rotate channel pairs (m, m + dim/2) of x (..., N, dim) by the angles whose (N, dim/2) cos
    and sin are given (the "rotate half" layout: one concat, no interleaving copies).

    ``out`` (inference): write the rotation into this (..., N, dim) view, e.g. the first
    channels of a wider buffer, in four passes over half-width data and no temporaries.
    """
    x1, x2 = x.chunk(2, dim=-1)
    if out is None:
        return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)
    o1, o2 = out.chunk(2, dim=-1)
    torch.mul(x1, cos, out=o1).addcmul_(x2, sin, value=-1.0)
    torch.mul(x1, sin, out=o2).addcmul_(x2, cos)
    return out
