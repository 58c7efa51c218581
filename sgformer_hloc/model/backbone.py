"""SGFormer backbone: PosPE, Triple-Structure-Attention stages (1/2, 1/4), interleaved softmax
self/cross stages (1/8, 1/16) and the FPN decoder to coarse (1/8) and fine (1/2) features.

Both images of a pair travel stacked in one batch of size 2B (image 0 first), as in MatchFormer;
cross-attention swaps the two halves.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .attention import apply_rope, linear_attention, rope_tables, softmax_attention
from .fine import gather_windows, window_coords, window_inside


class FastInference:
    """Mixin: ``fast`` (default on; the conf's ``fast_inference``) lets a module take its
    inference path, in-place element-wise steps and fewer temporaries, whenever autograd is off.
    The same operations as the plain path in the same order: its outputs agree to float
    rounding (tests/test_model.py compares both)."""

    fast: bool = True

    def inplace(self) -> bool:
        return self.fast and not torch.is_grad_enabled()


def act_(act: nn.Module, x: Tensor) -> Tensor:
    """The activation module ``act`` applied in place to x."""
    if isinstance(act, nn.LeakyReLU):
        return F.leaky_relu_(x, act.negative_slope)
    if isinstance(act, nn.GELU):
        return torch.ops.aten.gelu_(x, approximate=act.approximate)
    return act(x)


def downsample_mask(mask: Tensor | None, stride: int) -> Tensor | None:
    """(B, H, W) bool pixel mask -> (B, H/s, W/s): a cell is valid if its top-left pixel is (LoFTR)."""
    return None if mask is None else mask[:, ::stride, ::stride]


def nchw(x: Tensor) -> Tensor:
    """(B, H, W, C) tokens -> a (B, C, H, W) view in channels_last memory format (no copy)."""
    return x.permute(0, 3, 1, 2)


def nhwc(x: Tensor) -> Tensor:
    """(B, C, H, W) -> (B, H, W, C); free when x is channels_last."""
    return x.permute(0, 2, 3, 1)


class PosPE(FastInference, nn.Module):
    """Positional Patch Embedding (MatchFormer's PatchEmbed + Positional).

    conv(k, stride 2) -> x * sigmoid(DWConv3x3(x)) -> LayerNorm. The paper describes a depth-wise
    conv modulating a positional encoding; like MatchFormer's code we add no explicit encoding:
    the content-aware gate of the depth-wise conv, whose zero padding exposes the position, is it.
    """

    def __init__(self, in_dim: int, dim: int, kernel: int):
        super().__init__()
        self.proj = nn.Conv2d(in_dim, dim, kernel, stride=2, padding=kernel // 2)
        self.gate = nn.Conv2d(dim, dim, 3, padding=1, groups=dim)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: Tensor) -> Tensor:
        """x (B, C_in, H, W) -> (B, H/2, W/2, C)."""
        x = self.proj(x.contiguous(memory_format=torch.channels_last))
        if self.inplace():
            return self.norm(nhwc(self.gate(x).sigmoid_().mul_(x)))
        return self.norm(nhwc(x * torch.sigmoid(self.gate(x))))


class DWMlp(FastInference, nn.Module):
    """fc -> DWConv3x3 -> activation -> fc on (B, H, W, C) tokens (Eq. 6's MLP_dwconv,
    MatchFormer's MixFFN)."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int, act: type[nn.Module]):
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden)
        self.dwconv = nn.Conv2d(hidden, hidden, 3, padding=1, groups=hidden)
        self.act = act()
        self.fc2 = nn.Linear(hidden, out_dim)

    def forward(self, x: Tensor) -> Tensor:
        hidden = nhwc(self.dwconv(nchw(self.fc1(x))))
        return self.fc2(act_(self.act, hidden) if self.inplace() else self.act(hidden))


class StructureExtractor(FastInference, nn.Module):
    """Eq. (1)-(2): f_struct = sigmoid(Conv3x3(LeakyReLU(BN(DSConv(f))))), DSConv = 1x1(DW3x3)."""

    def __init__(self, dim: int, struct_dim: int):
        super().__init__()
        self.dw = nn.Conv2d(dim, dim, 3, padding=1, groups=dim)
        self.pw = nn.Conv2d(dim, dim, 1)
        self.bn = nn.BatchNorm2d(dim)
        self.act = nn.LeakyReLU(0.1)
        self.out = nn.Conv2d(dim, struct_dim, 3, padding=1)

    def forward(self, f: Tensor) -> Tensor:
        """(B, H, W, C) -> (B, H, W, struct_dim)."""
        if self.inplace() and not self.bn.training:
            # the 1x1 conv as a Linear on the channels-last tokens with the BatchNorm folded in:
            # one GEMM pass instead of conv2d's slow 1x1 path, its bias fill and the BN pass
            scale = self.bn.weight * (self.bn.running_var + self.bn.eps).rsqrt()
            weight = self.pw.weight.flatten(1) * scale[:, None]
            bias = (self.pw.bias - self.bn.running_mean) * scale + self.bn.bias
            x = F.linear(nhwc(self.dw(nchw(f))), weight, bias)
            return nhwc(self.out(nchw(act_(self.act, x))).sigmoid_())
        x = self.bn(self.pw(self.dw(nchw(f))))
        return nhwc(torch.sigmoid(self.out(self.act(x))))


class TSABlock(FastInference, nn.Module):
    """Triple-Structure-Attention block, Eq. (1)-(6), one multi-head linear self-attention.

    ``attention="structure"`` (the paper): Q = K = T_s = 1x1conv(concat(f_struct, RoPE(f))) and
    V = T_v = W_v f, so the attention weights depend on structure and position, never on V.
    ``attention="linear"`` (ablation 1, LoFTR-style): Q = W_q g, K = W_k g on the vision tokens
    (g = RoPE(f) or f). ``rope=False`` (ablation 2) drops the rotary encoding.

    RoPE reading: we implement the literal one, "RoPE(f)" as a feature, i.e. f's channels rotated
    pairwise by 2D axial angles of the pixel position, then concatenated with f_struct before the
    1x1 conv (a Linear on tokens). The rotation sits before the elu+1 map, which stays positive.
    Fusion, Eq. (5)-(6): T_out = T_v + MLP_dwconv(LN(concat(T_v, T_v^w))); LoFTR's encoder MLP
    width (2C hidden for the 2C concat) and a pre-norm (MatchFormer) where the paper is silent.
    """

    def __init__(self, dim: int, heads: int, struct_dim: int, mlp_ratio: float,
                 attention: str = "structure", rope: bool = True, rope_theta: float = 10000.0):
        super().__init__()
        if attention not in ("structure", "linear"):
            raise ValueError(f"tsa_attention must be 'structure' or 'linear', got {attention!r}")
        self.heads, self.attention, self.rope, self.rope_theta = heads, attention, rope, rope_theta
        if attention == "structure":
            self.extractor = StructureExtractor(dim, struct_dim)
            self.struct_token = nn.Linear(dim + struct_dim, dim)
        else:
            self.q_proj = nn.Linear(dim, dim, bias=False)
            self.k_proj = nn.Linear(dim, dim, bias=False)
        self.v_proj = nn.Linear(dim, dim, bias=False)
        self.norm = nn.LayerNorm(2 * dim)
        self.mlp = DWMlp(2 * dim, int(mlp_ratio * dim), dim, lambda: nn.LeakyReLU(0.1))

    def query_key(self, f: Tensor) -> tuple[Tensor, Tensor]:
        """Q and K tokens (B, H, W, C) of the feature map f (B, H, W, C)."""
        b, h, w, c = f.shape
        if self.attention == "structure" and self.inplace():
            # RoPE(f) and f_struct written side by side into one buffer: no concat copy
            both = f.new_empty(b, h * w, self.struct_token.in_features)
            src = f.reshape(b, h * w, c)
            if self.rope:
                apply_rope(src, *rope_tables(h, w, c, self.rope_theta, f.device), out=both[..., :c])
            else:
                both[..., :c] = src
            both[..., c:] = self.extractor(f).reshape(b, h * w, -1)
            t_s = self.struct_token(both).view(b, h, w, c)
            return t_s, t_s
        g = f
        if self.rope:
            g = apply_rope(f.reshape(b, h * w, c), *rope_tables(h, w, c, self.rope_theta, f.device))
            g = g.reshape(b, h, w, c)
        if self.attention == "linear":
            return self.q_proj(g), self.k_proj(g)
        t_s = self.struct_token(torch.cat([g, self.extractor(f)], dim=-1))
        return t_s, t_s

    def forward(self, f: Tensor, mask: Tensor | None = None) -> Tensor:
        b, h, w, c = f.shape
        q, k = self.query_key(f)
        m = None if mask is None else mask.flatten(1)
        split = lambda t: t.reshape(b, h * w, self.heads, c // self.heads)  # noqa: E731
        if self.inplace():
            # T_v and T_v^w written side by side into the buffer the 2C LayerNorm reads: no concat
            both = f.new_empty(b, h, w, 2 * c)
            torch.mm(f.reshape(-1, c), self.v_proj.weight.t(), out=both.view(-1, 2 * c)[:, :c])
            t_v = both[..., :c]
            linear_attention(split(q), split(k), split(t_v), m, m, inplace=True,
                             out=both.view(b, h * w, 2 * c)[..., c:])
            return self.mlp(self.norm(both)).add_(t_v)
        t_v = self.v_proj(f)
        t_vw = linear_attention(split(q), split(k), split(t_v), m, m).reshape(b, h, w, c)
        return t_v + self.mlp(self.norm(torch.cat([t_v, t_vw], dim=-1)))


class AttentionBlock(FastInference, nn.Module):
    """Pre-norm softmax self- or cross-attention block with a MixFFN (MatchFormer's layout)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, cross: bool):
        super().__init__()
        self.heads, self.cross = heads, cross
        self.norm1 = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = DWMlp(dim, int(mlp_ratio * dim), dim, nn.GELU)

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        if self.inplace():
            return self._forward_inference(x, mask)
        b, h, w, c = x.shape
        y = self.norm1(x).reshape(b, h * w, c)
        src, m = y, None if mask is None else mask.flatten(1)
        if self.cross:  # image 0 attends to image 1 and vice versa: swap the two batch halves
            src = torch.cat(y.chunk(2)[::-1])
            m = None if m is None else torch.cat(m.chunk(2)[::-1])
        q = self.q(y).reshape(b, -1, self.heads, c // self.heads)
        k, v = self.kv(src).reshape(b, -1, 2, self.heads, c // self.heads).unbind(2)
        x = x + self.proj(softmax_attention(q, k, v, m).reshape(b, h, w, c))
        return x + self.mlp(self.norm2(x))

    def _forward_inference(self, x: Tensor, mask: Tensor | None) -> Tensor:
        """Residual sums in place; cross-attention as one SDPA call per direction on the halves
        of Q and KV (no swapped copy of the tokens). With padding, one call per image: keys are
        its valid cells only (masked keys weigh exactly 0), queries the valid cells and their
        8-neighbours, the only padded cells whose output reaches a valid one (through the 3x3
        depth-wise conv of the MLP; the stage zeroes the rest before its next block)."""
        b, h, w, c = x.shape
        y = self.norm1(x).reshape(b, h * w, c)
        q = self.q(y).view(b, -1, self.heads, c // self.heads)
        k, v = self.kv(y).view(b, -1, 2, self.heads, c // self.heads).unbind(2)
        half = b // 2
        if mask is None and not self.cross:
            msg = softmax_attention(q, k, v).contiguous()
        elif mask is None:
            msg = torch.cat([softmax_attention(q[:half], k[half:], v[half:]),
                             softmax_attention(q[half:], k[:half], v[:half])])
        else:
            keys = mask.flatten(1)
            reach = F.max_pool2d(mask[:, None].float(), 3, 1, 1)[:, 0].flatten(1) > 0
            msg = q.new_zeros(q.shape)
            for i in range(b):
                j = (i + half) % b if self.cross else i
                rows, cols = reach[i].nonzero()[:, 0], keys[j].nonzero()[:, 0]
                msg[i, rows] = softmax_attention(q[i:i + 1, rows], k[j:j + 1, cols], v[j:j + 1, cols])[0]
        x = self.proj(msg.view(b, h, w, c)).add_(x)
        return self.mlp(self.norm2(x)).add_(x)


class Stage(nn.Module):
    """One backbone stage: PosPE (stride 2) then its blocks, features zeroed on padded cells."""

    def __init__(self, in_dim: int, dim: int, kernel: int, blocks: list[nn.Module]):
        super().__init__()
        self.embed = PosPE(in_dim, dim, kernel)
        self.blocks = nn.ModuleList(blocks)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: Tensor, mask: Tensor | None, inject: Tensor | None = None) -> Tensor:
        """x (B, C_in, H, W) -> (B, H/2, W/2, C); ``inject`` (B, H/2, W/2, C) is added to the
        embedding (a stem's features, see stem.py)."""
        x = self.embed(x)
        if inject is not None:
            x = x + inject
        for block in self.blocks:
            x = x if mask is None else x * mask[..., None]
            x = block(x, mask)
        x = self.norm(x)
        return x if mask is None else x * mask[..., None]


class Refine(FastInference, nn.Sequential):
    """FPN output head: conv3x3 -> BN -> LeakyReLU -> conv3x3 (MatchFormer / LoFTR); the
    activation in place at inference."""

    def __init__(self, in_dim: int, out_dim: int):
        super().__init__(nn.Conv2d(in_dim, in_dim, 3, padding=1, bias=False), nn.BatchNorm2d(in_dim),
                         nn.LeakyReLU(), nn.Conv2d(in_dim, out_dim, 3, padding=1, bias=False))

    def forward(self, x: Tensor) -> Tensor:
        if not self.inplace():
            return super().forward(x)
        conv, bn, act, out = self
        return out(act_(act, bn(conv(x))))

    def windows(self, x: Tensor, b_ids: Tensor, cells: Tensor, width: int, window: int,
                stride: int) -> Tensor:
        """The windows (M, window^2, C_out) that :func:`fine.gather_windows` would cut from
        ``self(x)``, computed on those pixels only: the two 3x3 convolutions run on
        (window + 4)^2 patches of x, with the zeros of their padding (the head's output and its
        hidden map are zero outside the map) restored by masks. Same weights, same sums: the
        dense map equals it to float rounding, and only its windows are ever read."""
        conv, bn, act, out = self
        size = window + 4
        m, c, (h, w) = len(b_ids), x.shape[1], x.shape[-2:]
        patches = gather_windows(x, b_ids, cells, width, size, stride)  # zeros outside x
        patches = nchw(patches.view(m, size, size, c))
        hidden = act_(act, bn(F.conv2d(patches, conv.weight, conv.bias)))  # (M, C, window + 2, ..)
        hidden = hidden.mul_(self._inside(cells, width, stride, window + 2, h, w))
        y = F.conv2d(hidden, out.weight, out.bias).mul_(self._inside(cells, width, stride, window, h, w))
        return nhwc(y).reshape(m, window * window, -1)

    @staticmethod
    def _inside(cells: Tensor, width: int, stride: int, size: int, h: int, w: int) -> Tensor:
        """(M, 1, size, size) float: 1 where the size x size patch centred on each cell's fine
        pixel lies inside the (h, w) map."""
        return window_inside(*window_coords(cells, width, size, stride), h, w)[:, None].float()


class FPN(FastInference, nn.Module):
    """Top-down decoder from the 4 stages to coarse (1/8, d_coarse) and fine (1/2, d_fine)."""

    def __init__(self, dims: list[int], d_coarse: int, d_fine: int):
        super().__init__()
        d1, d2, d3, d4 = dims
        self.lat4 = nn.Conv2d(d4, d4, 1, bias=False)
        self.lat3 = nn.Conv2d(d3, d4, 1, bias=False)
        self.out3 = Refine(d4, d_coarse)
        self.lat2 = nn.Conv2d(d2, d_coarse, 1, bias=False)
        self.out2 = Refine(d_coarse, d2)
        self.lat1 = nn.Conv2d(d1, d2, 1, bias=False)
        self.out1 = Refine(d2, d_fine)

    @staticmethod
    def up(x: Tensor, like: Tensor) -> Tensor:
        return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=True)

    def forward(self, x1: Tensor, x2: Tensor, x3: Tensor, x4: Tensor,
                fine_input: bool = False) -> tuple[Tensor, Tensor]:
        """-> (coarse, fine) maps; ``fine_input``: instead of the fine map, the input of its head
        ``out1``, for :meth:`Refine.windows` to compute the fine windows alone."""
        l4 = self.lat4(x4)
        if self.inplace():
            c3 = self.out3(self.lat3(x3).add_(self.up(l4, x3)))
            c2 = self.out2(self.lat2(x2).add_(self.up(c3, x2)))
            z = self.lat1(x1).add_(self.up(c2, x1))
            return c3, z if fine_input else self.out1(z)
        c3 = self.out3(self.lat3(x3) + self.up(l4, x3))
        c2 = self.out2(self.lat2(x2) + self.up(c3, x2))
        c1 = self.out1(self.lat1(x1) + self.up(c2, x1))
        return c3, c1


class Backbone(nn.Module):
    """Stages at 1/2, 1/4 (TSA) and 1/8, 1/16 (interleaved softmax self/cross) + FPN."""

    def __init__(self, conf: dict):
        super().__init__()
        dims, heads = conf["dims"], conf["heads"]
        stages = []
        for i in range(2):
            blocks = [TSABlock(dims[i], heads[i], conf["struct_dim"], conf["tsa_mlp_ratio"],
                               conf["tsa_attention"], conf["tsa_rope"], conf["rope_theta"])
                      for _ in range(conf["tsa_depths"][i])]
            stages.append(Stage(1 if i == 0 else dims[i - 1], dims[i], 7 if i == 0 else 3, blocks))
        for i, layers in zip((2, 3), conf["attn_layers"]):
            if any(t not in ("self", "cross") for t in layers):
                raise ValueError(f"attn_layers entries must be 'self' or 'cross', got {layers}")
            blocks = [AttentionBlock(dims[i], heads[i], conf["mlp_ratio"], t == "cross") for t in layers]
            stages.append(Stage(dims[i - 1], dims[i], 3, blocks))
        self.stages = nn.ModuleList(stages)
        self.fpn = FPN(dims, conf["d_coarse"], conf["d_fine"])

    def forward(self, images: Tensor, mask: Tensor | None = None, fine_input: bool = False,
                inject: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """images (2B, 1, H, W), H and W multiples of 16; mask (2B, H, W) -> (coarse, fine) maps
        (``fine_input``: see :meth:`FPN.forward`; ``inject``: added to the 1/8 stage's input)."""
        feats, x = [], images
        for i, stage in enumerate(self.stages):
            feats.append(stage(x, downsample_mask(mask, 2 ** (i + 1)), inject if i == 2 else None))
            x = nchw(feats[-1])
        return self.fpn(*map(nchw, feats), fine_input=fine_input)
