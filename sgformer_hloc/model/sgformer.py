"""SGFormer: Structure-Guided Transformer for local feature matching (the full network).

Backbone (PosPE, TSA at 1/2 and 1/4, interleaved softmax self/cross at 1/8 and 1/16, FPN) ->
coarse dual-softmax + MNN at 1/8 -> fine window expectation at 1/2. Where the paper leaves a value
open it comes from LoFTR / MatchFormer and is named in ``default_conf`` (see the README).
"""

from __future__ import annotations

import copy
import logging
import os
import shutil

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .backbone import Backbone, FastInference, downsample_mask
from .coarse import CoarseMatching
from .fine import FineMatching, FinePreprocess, gather_windows, window_coords
from .stem import STEMS, DiskStem, StemCache, StemFusion, image_key, pooled, sample_fine

logger = logging.getLogger(__name__)


ROTATION_SEARCH_SCALE = 0.5  # rotation search: the turns are compared at half the side


def _turned(data: dict, k: int) -> dict:
    """The images and masks of ``data`` with image 1 (and mask 1) turned by k quarter turns."""
    out = {key: v for key, v in data.items() if key in ("image0", "image1", "mask0", "mask1")}
    for key in ("image1", "mask1"):
        if out.get(key) is not None and k:
            out[key] = torch.rot90(out[key], k, (-2, -1))
    return out


def _unturn(points: Tensor, k: int, h: int, w: int) -> Tensor:
    """Points (N, 2) of an (h, w) image turned by ``torch.rot90(.., k, (-2, -1))`` (k quarter
    turns counter-clockwise; pixel centres at integers) -> the same points in the upright image."""
    x, y = points.unbind(-1)
    k %= 4
    if k == 1:
        x, y = (w - 1) - y, x
    elif k == 2:
        x, y = (w - 1) - x, (h - 1) - y
    elif k == 3:
        x, y = y, (h - 1) - x
    return torch.stack([x, y], -1)

default_conf: dict = {
    "preset": "outdoor",
    # backbone (MatchFormer-large widths and heads)
    "dims": [128, 192, 256, 512],
    "heads": [8, 8, 8, 8],
    "tsa_depths": [3, 3],  # TSA blocks at 1/2, 1/4 (MatchFormer's 3 blocks per stage)
    "attn_layers": [["self", "cross", "self", "cross"]] * 2,  # 1/8, 1/16: LoFTR's 8 interleaved layers
    "tsa_attention": "structure",  # "structure" (paper) | "linear" (ablation 1, Table 8)
    "tsa_rope": True,  # ablation 2 (Table 8)
    "rope_theta": 10000.0,
    "struct_dim": 1,  # width of f_struct: one "intensity map" channel
    "tsa_mlp_ratio": 2.0,  # MLP_dwconv hidden = 2C (LoFTR encoder MLP on concat(x, msg))
    "mlp_ratio": 4.0,  # MixFFN of the softmax stages (MatchFormer)
    "d_coarse": 256,
    "d_fine": 128,
    # matching (LoFTR's values)
    "coarse_scale": 8,
    "fine_scale": 2,
    "fine_window": 5,
    "temperature": 0.1,
    "match_threshold": 0.2,
    "border_rm": 2,
    "max_num_matches": None,
    "train_coarse_percent": 0.3,
    "train_pad_num_gt_min": 200,
    # speed (never change what is computed, beyond float rounding)
    "fast_inference": True,  # in-place inference paths of the backbone (False: the plain ones)
    "compile": None,  # torch.compile the backbone stages and FPN: None = $SGFORMER_HLOC_COMPILE == "1"
    # memory
    "coarse_block_rows": 256,  # rows of the score matrix per dual-softmax block (cache-sized)
    "max_coarse_tokens": 16384,  # per image: 1024 x 1024 px; beyond: error or downscale
    "oversize": "error",  # "error" | "downscale"
    # a frozen pretrained stem under the matching (not in the paper; see stem.py): None | "disk"
    "stem": None,
    "stem_coarse_temperature": 0.01,  # the stem-alone dual softmax at initialisation
    "stem_fine_temperature": 0.05,  # the stem-alone window softmax at initialisation
    "stem_cache_mb": 2048,  # inference: each image's stem map kept for its later pairs (0: off)
    # inference, not in the paper: image 1 matched upright only (1) or also turned by 90, 180 and 270
    # deg (4), keeping per pair the turn with the most matches (about 1.9x the time; for aerial and other
    # photos without an up direction, which no part of the network is trained to be invariant to)
    "rotation_search": 1,
}

PRESETS: dict[str, dict] = {
    "outdoor": {},
    "tiny": {
        "preset": "tiny",
        "dims": [32, 64, 128, 192],
        "heads": [4, 4, 4, 4],
        "tsa_depths": [1, 1],
        "attn_layers": [["self", "cross"], ["self", "cross"]],
        "d_coarse": 128,
        "d_fine": 64,
    },
}
# tiny's SGFormer over a frozen DISK stem; its fine windows are full-resolution 9 x 9 (stem.py)
PRESETS["tiny_disk"] = {**PRESETS["tiny"], "preset": "tiny_disk", "stem": "disk", "fine_scale": 1,
                        "fine_window": 9}

# Keys of speed and memory alone: the current defaults apply, never a checkpoint's stored value.
RUNTIME_KEYS = ("fast_inference", "compile", "coarse_block_rows", "stem_cache_mb", "rotation_search")

# Keys that change the weights; everything else may differ between a checkpoint and its use.
ARCH_KEYS = ("dims", "heads", "tsa_depths", "attn_layers", "tsa_attention", "tsa_rope", "struct_dim",
             "tsa_mlp_ratio", "mlp_ratio", "d_coarse", "d_fine", "fine_window", "coarse_scale",
             "fine_scale", "stem")


def check_runtime(conf: dict) -> None:
    """ValueError for a runtime option out of its range (checked before any weights are read)."""
    if conf.get("rotation_search", 1) not in (1, 4):
        raise ValueError(f"rotation_search is 1 (upright only) or 4 (all quarter turns), not {conf['rotation_search']!r}")


def make_conf(preset: str = "outdoor", **overrides) -> dict:
    """The full conf of a preset with overrides applied (unknown keys are an error)."""
    if preset not in PRESETS:
        raise ValueError(f"Unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    conf = {**copy.deepcopy(default_conf), **copy.deepcopy(PRESETS[preset])}
    unknown = set(overrides) - set(conf)
    if unknown:
        raise ValueError(f"Unknown SGFormer conf keys: {sorted(unknown)}")
    conf.update(overrides)
    return conf


class SGFormer(nn.Module):
    """The SGFormer matcher. Call with {"image0", "image1"} (B, 1|3, H, W) in [0, 1]."""

    dfactor = 16  # the backbone's total stride: inputs are padded to a multiple of it

    def __init__(self, conf: dict | None = None):
        super().__init__()
        self.conf = make_conf(**(conf or {}))
        c = self.conf
        if c["coarse_scale"] != 8 or c["fine_scale"] != (1 if c["stem"] else 2):
            raise ValueError("the backbone produces coarse 1/8 and fine 1/2 features (a stem: fine 1/1)")
        check_runtime(c)
        if c["stem"] is not None and c["stem"] not in STEMS:
            raise ValueError(f"Unknown stem {c['stem']!r}; choose one of {STEMS} or None")
        self.stem = DiskStem() if c["stem"] else None
        self.stem_fusion = StemFusion(c) if c["stem"] else None
        self.stem_cache = StemCache(c["stem_cache_mb"] << 20) if c["stem"] and c["stem_cache_mb"] else None
        self.backbone = Backbone(c)
        self._compile_state: bool | None = None  # decided on the first inference call
        for module in self.backbone.modules():
            if isinstance(module, FastInference):
                module.fast = c["fast_inference"]
        self.coarse_matching = CoarseMatching(c)
        self.fine_preprocess = FinePreprocess(c["d_coarse"], c["d_fine"], c["fine_window"])
        self.fine_matching = FineMatching(c["fine_window"], c["fine_scale"])

    @staticmethod
    def _gray(image: Tensor) -> Tensor:
        if image.shape[1] == 3:
            w = image.new_tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
            return (image * w).sum(1, keepdim=True)
        if image.shape[1] != 1:
            raise ValueError(f"images must have 1 or 3 channels, got shape {tuple(image.shape)}")
        return image

    def compile_backbone(self) -> bool:
        """Compile the backbone's stages and FPN in place (``nn.Module.compile``: the state dict
        keeps its keys) when the conf (or ``$SGFORMER_HLOC_COMPILE=1``) asks and a C++ compiler is
        present; otherwise, or if compiling fails, say so in one log line and stay eager. Each new
        input size compiles anew (tens of seconds): worth it for long runs at one size."""
        if self._compile_state is not None:
            return self._compile_state
        want = self.conf["compile"]
        want = os.environ.get("SGFORMER_HLOC_COMPILE", "0") == "1" if want is None else bool(want)
        self._compile_state = False
        if not want:
            return False
        cxx = os.environ.get("CXX") or next((c for c in ("g++", "c++", "clang++") if shutil.which(c)), None)
        if not cxx or not shutil.which(cxx):
            logger.warning("compile requested but no C++ compiler found (set CXX): running eager.")
            return False
        for module in self._compiled_parts():
            module.compile(dynamic=False)
        self._compile_state = True
        return True

    def _compiled_parts(self) -> list[nn.Module]:
        return [*self.backbone.stages, self.backbone.fpn]

    def _backbone(self, images: Tensor, mask: Tensor | None, fine_input: bool,
                  inject: Tensor | None = None) -> tuple[Tensor, Tensor]:
        if self.training or not self.compile_backbone():
            return self.backbone(images, mask, fine_input=fine_input, inject=inject)
        try:
            return self.backbone(images, mask, fine_input=fine_input, inject=inject)
        except Exception as err:  # inductor / compiler failure: eager from now on
            logger.warning("torch.compile failed (%s: %s): running eager.", type(err).__name__,
                           str(err).splitlines()[0] if str(err) else "")
            for module in self._compiled_parts():
                module._compiled_call_impl = None
            self._compile_state = False
            return self.backbone(images, mask, fine_input=fine_input, inject=inject)

    def _check_size(self, h: int, w: int) -> float:
        """Returns the downscale factor (1 if none) for an (h, w) input, or raises."""
        tokens = (h // 8) * (w // 8)
        limit = self.conf["max_coarse_tokens"]
        if limit is None or tokens <= limit:
            return 1.0
        if self.conf["oversize"] == "downscale":
            return (limit / tokens) ** 0.5
        raise ValueError(
            f"Image of {w}x{h} px gives {tokens} coarse cells, above max_coarse_tokens={limit} "
            f"(memory grows as cells^2). Resize it (e.g. resize_max 1024), raise the limit, "
            f"or set oversize='downscale'.")

    def forward(self, data: dict, return_heatmaps: bool = False) -> dict:
        """Match a batch of pairs. Returns (and writes into ``data``) keypoints0, keypoints1 (N, 2)
        in the input pixel frame, scores (N,), batch_ids (N,); with ``return_heatmaps`` also
        heatmap0, heatmap1 (B, H, W): per pixel the max dual-softmax confidence over the other image.
        With ``rotation_search`` 4 (inference, no heatmaps) also rotation1 (B,): the quarter turns
        counter-clockwise of image 1 whose matches are returned."""
        turns = int(self.conf["rotation_search"])
        if turns > 1 and not self.training and not return_heatmaps:
            return self._match_turned(data, turns)
        return self._match(data, return_heatmaps)

    def _match(self, data: dict, return_heatmaps: bool = False) -> dict:
        img0, img1 = self._gray(data["image0"]), self._gray(data["image1"])
        b = img0.shape[0]
        (h0, w0), (h1, w1) = img0.shape[-2:], img1.shape[-2:]
        factor = min(self._check_size(h0, w0), self._check_size(h1, w1))
        if factor < 1.0:
            if self.training:
                raise ValueError("oversized images in training")
            return self._forward_downscaled(data, factor, return_heatmaps)
        # pad both images to one common multiple of 16 (bottom-right), masks mark valid pixels
        hp = -(-max(h0, h1) // self.dfactor) * self.dfactor
        wp = -(-max(w0, w1) // self.dfactor) * self.dfactor
        mask0, mask1 = data.get("mask0"), data.get("mask1")
        needs_mask = mask0 is not None or (h0, w0, h1, w1) != (hp, wp, hp, wp)
        images = torch.cat([F.pad(img0, (0, wp - w0, 0, hp - h0)), F.pad(img1, (0, wp - w1, 0, hp - h1))])
        mask = None
        if needs_mask:
            full = lambda m, h, w: (torch.ones(b, h, w, dtype=torch.bool, device=img0.device)  # noqa: E731
                                    if m is None else m.bool())
            mask = torch.cat([F.pad(full(mask0, h0, w0), (0, wp - w0, 0, hp - h0)),
                              F.pad(full(mask1, h1, w1), (0, wp - w1, 0, hp - h1))])
        # inference: the fine map is computed only in the windows that the matches read
        sparse_fine = self.conf["fast_inference"] and not torch.is_grad_enabled() and self.stem is None
        stem = p = inject = None
        if self.stem is not None:
            stem = torch.cat([self._stem_map(data, i, img, hp, wp) for i, img in enumerate((img0, img1))])
            p = pooled(stem, self.conf["coarse_scale"])
            inject = self.stem_fusion.stage3_input(p)
        coarse, fine = self._backbone(images, mask, sparse_fine, inject)
        hc, wc = coarse.shape[-2:]
        hw_f = tuple(fine.shape[-2:]) if stem is None else (hp, wp)
        data.update(hw0_i=(h0, w0), hw1_i=(h1, w1), hw0_c=(hc, wc), hw1_c=(hc, wc), hw0_f=hw_f, hw1_f=hw_f)
        c0, c1 = tokens = coarse.flatten(2).transpose(1, 2).chunk(2)
        if stem is not None:
            c0, c1 = self.stem_fusion.coarse(p.flatten(2).transpose(1, 2), coarse.flatten(2).transpose(1, 2)).chunk(2)
        mc0 = mc1 = None
        if mask is not None:
            mc0, mc1 = downsample_mask(mask, 8).flatten(1).chunk(2)
        data.update(mask_c0=mc0, mask_c1=mc1)
        if self.training:  # the coarse maps, for training terms on them (dense distillation)
            data.update(feat_c0=c0, feat_c1=c1)
        self.coarse_matching(c0, c1, data, mc0, mc1, all_rows=return_heatmaps)
        f0, f1 = fine.chunk(2)
        if stem is None:
            win0, win1 = self.fine_preprocess(f0, f1, c0, c1, data,
                                              self.backbone.fpn.out1 if sparse_fine else None)
        else:
            win0, win1 = self._stem_windows(stem.chunk(2), (f0, f1), tokens, data)
        self.fine_matching(win0, win1, data)
        pred = ~data["gt_mask"]
        out = {"keypoints0": data["mkpts0_f"][pred], "keypoints1": data["mkpts1_f"][pred],
               "scores": data["mconf"], "batch_ids": data["b_ids"][pred]}
        if return_heatmaps:
            out.update(self._heatmaps(data, (hc, wc), (h0, w0), (h1, w1)))
        data.update(out)
        return out

    def describe(self, image: Tensor) -> Tensor:
        """The stem's map (B, d, H, W) of images (B, 1|3, H, W): what ``data["stem0"]`` /
        ``data["stem1"]`` may hold to skip the stem (a per-image cache, :class:`stem.StemCache`)."""
        if self.stem is None:
            raise ValueError("this model has no stem")
        return self.stem(self._gray(image))

    def _stem_map(self, data: dict, i: int, img: Tensor, hp: int, wp: int) -> Tensor:
        """Image i's stem map (precomputed in ``data["stem{i}"]`` or computed), zero-padded to (hp, wp)."""
        h, w = img.shape[-2:]
        m = data.get(f"stem{i}")
        if m is None and self.stem_cache is not None and not torch.is_grad_enabled():
            m = self.stem_cache.get(image_key(img), lambda: self.stem(img))
        elif m is None:
            m = self.stem(img)
        elif tuple(m.shape[-2:]) != (h, w) or m.shape[0] != img.shape[0]:
            raise ValueError(f"stem{i} has shape {tuple(m.shape)}, image{i} {tuple(img.shape)}")
        return F.pad(m.to(img.dtype), (0, wp - w, 0, hp - h))

    def _stem_windows(self, stems: tuple[Tensor, Tensor], fines: tuple[Tensor, Tensor],
                      coarse: tuple[Tensor, Tensor], data: dict) -> tuple[Tensor, Tensor]:
        """Full-resolution fine windows of the stem model: stem descriptors fused with SGFormer's
        fine features sampled at the same pixels (stem.py)."""
        b_ids, i_ids, j_ids = data["b_ids"], data["i_ids"], data["j_ids"]
        window, scale = self.conf["fine_window"], self.conf["coarse_scale"]
        if len(b_ids) == 0:
            empty = stems[0].new_empty(0, window**2, stems[0].shape[1])
            return empty, empty
        out = []
        for stem, fine, cells, (_, width) in zip(stems, fines, (i_ids, j_ids), (data["hw0_c"], data["hw1_c"])):
            ys, xs = window_coords(cells, width, window, scale)
            out.append((gather_windows(stem, b_ids, cells, width, window, scale),
                        sample_fine(fine, b_ids, ys, xs, stem.shape[-1] // fine.shape[-1])))
        m0, m1 = self.fine_preprocess.merge(out[0][1], out[1][1], *coarse, b_ids, i_ids, j_ids)
        return self.stem_fusion.fine(out[0][0], m0), self.stem_fusion.fine(out[1][0], m1)

    def _heatmaps(self, data: dict, hw_c: tuple[int, int], hw0: tuple[int, int],
                  hw1: tuple[int, int]) -> dict:
        if "coarse_stats" in data:
            row, col = data["coarse_stats"]["row_max"], data["coarse_stats"]["col_max"]
        else:
            row, col = data["conf_matrix"].amax(2), data["conf_matrix"].amax(1)
            if data.get("mask_c0") is not None:  # padded cells carry no confidence
                row, col = row * data["mask_c0"], col * data["mask_c1"]
        out = {}
        for key, val, (h, w) in (("heatmap0", row, hw0), ("heatmap1", col, hw1)):
            grid = val.reshape(-1, 1, *hw_c).float()
            up = F.interpolate(grid, scale_factor=self.conf["coarse_scale"], mode="bilinear",
                               align_corners=False)
            out[key] = up[:, 0, :h, :w].detach()
        return out

    def _match_turned(self, data: dict, turns: int) -> dict:
        """Image 1 turned by k quarter turns (torch.rot90), k < turns: each turn matched at half
        the side (``ROTATION_SEARCH_SCALE``), the turn with the most matches per pair matched at
        full size and its keypoints1 turned back to image 1's frame. 1.85x one matching at 640 px
        instead of 4x; a pair whose upright turn wins gets exactly the upright matches."""
        h1, w1 = data["image1"].shape[-2:]
        b = data["image0"].shape[0]
        small = self._downscaled_inputs(data, ROTATION_SEARCH_SCALE)
        counts = torch.stack([torch.bincount(self._match(_turned(small, k))["batch_ids"], minlength=b)
                              for k in range(turns)])  # (turns, B)
        best = counts.argmax(0)
        parts = []
        for k in best.unique().tolist():
            out = self._match(_turned(data, k))
            out["keypoints1"] = _unturn(out["keypoints1"], k, h1, w1)
            parts.append({key: v[best[out["batch_ids"]] == k] for key, v in out.items()
                          if key in ("keypoints0", "keypoints1", "scores", "batch_ids")})
        out = {key: torch.cat([part[key] for part in parts]) for key in parts[0]}
        order = torch.argsort(out["batch_ids"], stable=True)
        out = {key: v[order] for key, v in out.items()}
        out["rotation1"] = best
        data.update(out)
        return out

    def _downscaled_inputs(self, data: dict, factor: float) -> dict:
        small = {}
        for i in "01":
            img = data[f"image{i}"]
            size = (max(16, int(img.shape[-2] * factor)), max(16, int(img.shape[-1] * factor)))
            small[f"image{i}"] = F.interpolate(img, size=size, mode="bilinear", antialias=True,
                                               align_corners=False)
            if data.get(f"mask{i}") is not None:
                small[f"mask{i}"] = F.interpolate(data[f"mask{i}"][:, None].float(), size=size)[:, 0] > 0.5
        return small

    def _forward_downscaled(self, data: dict, factor: float, return_heatmaps: bool) -> dict:
        small = self._downscaled_inputs(data, factor)
        logger.warning("Downscaling the inputs by %.3f to stay within max_coarse_tokens.", factor)
        out = self._match(small, return_heatmaps)
        for i in "01":
            s = torch.tensor(data[f"image{i}"].shape[-2:][::-1], dtype=torch.float32) / torch.tensor(
                small[f"image{i}"].shape[-2:][::-1], dtype=torch.float32)
            out[f"keypoints{i}"] = (out[f"keypoints{i}"] + 0.5) * s.to(out[f"keypoints{i}"]) - 0.5
            if return_heatmaps:
                out[f"heatmap{i}"] = F.interpolate(out[f"heatmap{i}"][:, None],
                                                   size=data[f"image{i}"].shape[-2:], mode="bilinear",
                                                   align_corners=False)[:, 0]
        data.update(out)
        return out
