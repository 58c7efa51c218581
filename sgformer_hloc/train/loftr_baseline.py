"""kornia's LoFTR architecture, trainable by this package's trainer: the retrained-LoFTR baseline of
the paper's comparisons, at the ``tiny`` scale.

kornia's ``LoFTR.forward`` builds its own data dict, so its training branch never sees the
ground truth (``spv_*``) it needs for padding the fine-level samples. :class:`TrainableLoFTR` is
kornia's module, unchanged parameters and state-dict keys, with a forward that runs the same
sub-modules on the trainer's LoFTR data dict (see docs/data_contract.md) and writes back what the losses
read: ``conf_matrix``, ``b_ids/i_ids/j_ids``, ``gt_mask``, ``mconf``, ``expec_f``. In eval mode it
returns ``keypoints0/1``, ``scores``, ``batch_ids`` like SGFormer. Its checkpoints (``conf``
holds the kornia config under ``kornia_config``) load with the ``loftr:PATH`` matcher.

Recipe: ``model: {arch: kornia_loftr, preset: tiny}``; any other ``model`` key is merged into the
kornia config (``model.coarse.nhead=4``, ...).
"""

from __future__ import annotations

import copy
from typing import Any, Mapping

import torch
from kornia.feature import LoFTR
from kornia.feature.loftr.loftr import default_cfg

from ..matchers import deep_update

ARCH = "kornia_loftr"

# About the parameter count of SGFormer `tiny` (2.62 M): LoFTR's ResNet-FPN at half width
# (64/96/128), 3 self/cross pairs at d=128 (LoFTR outdoor: 4 pairs at 256), fine d=64 -> 2.55 M.
# Matching constants as SGFormer's defaults (train_coarse_percent 0.3, thr 0.2, border 2).
LOFTR_PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {
        "resnetfpn": {"initial_dim": 64, "block_dims": [64, 96, 128]},
        "coarse": {"d_model": 128, "d_ffn": 128, "nhead": 8, "layer_names": ["self", "cross"] * 3},
        "match_coarse": {"train_coarse_percent": 0.3},
        "fine": {"d_model": 64, "d_ffn": 64},
    },
    "outdoor": {},  # kornia's default config (LoFTR outdoor, 11.6 M)
}


def loftr_config(preset: str = "tiny", **overrides: Any) -> dict[str, Any]:
    """kornia's LoFTR config for ``preset`` with nested ``overrides`` merged in."""
    if preset not in LOFTR_PRESETS:
        raise ValueError(f"Unknown LoFTR preset {preset!r}; choose from {sorted(LOFTR_PRESETS)}")
    cfg = deep_update(copy.deepcopy(default_cfg), copy.deepcopy(LOFTR_PRESETS[preset]))
    return deep_update(cfg, copy.deepcopy(overrides))


class TrainableLoFTR(LoFTR):
    """kornia's ``LoFTR(pretrained=None, config)`` with a forward on the trainer's data dict."""

    def __init__(self, config: Mapping[str, Any], preset: str = "custom"):
        super().__init__(pretrained=None, config=dict(config))
        mc = self.config["match_coarse"]
        stride_c, stride_f = self.config["resolution"]
        # the keys supervision, losses and the trainer read (SGFormer's names)
        self.conf: dict[str, Any] = {
            "arch": ARCH, "preset": preset, "kornia_config": copy.deepcopy(self.config),
            "coarse_scale": stride_c, "fine_scale": stride_f, "fine_window": self.config["fine_window_size"],
            "temperature": mc["dsmax_temperature"], "match_threshold": mc["thr"], "border_rm": mc["border_rm"],
            "train_coarse_percent": mc["train_coarse_percent"], "train_pad_num_gt_min": mc["train_pad_num_gt_min"],
        }

    def forward(self, data: dict[str, Any]) -> dict[str, Any]:  # type: ignore[override]
        """Training: fills ``data`` in place (LoFTR contract) and returns it. Eval: SGFormer-style
        ``keypoints0/1`` (LoFTR positions), ``scores``, ``batch_ids``."""
        if not self.training:
            pred = super().forward({k: data[k] for k in ("image0", "image1", "mask0", "mask1") if k in data})
            return {"keypoints0": pred["keypoints0"], "keypoints1": pred["keypoints1"],
                    "scores": pred["confidence"], "batch_ids": pred["batch_indexes"]}
        stride_c, stride_f = self.config["resolution"]
        f0, f1 = self._pair_features(data)
        inner: dict[str, Any] = {
            "bs": f0["coarse"].size(0), "stride_c": stride_c, "stride_f": stride_f,
            "hw0_c": f0["coarse"].shape[2:], "hw1_c": f1["coarse"].shape[2:],
            "hw0_f": f0["fine"].shape[2:], "hw1_f": f1["fine"].shape[2:],
            **{k: data[k] for k in ("spv_b_ids", "spv_i_ids", "spv_j_ids", "scale0", "scale1")},
        }
        masks = []
        for side, f in ((0, f0), (1, f1)):
            h, w = f["coarse"].shape[2:]
            full = data.get(f"mask{side}")
            m = (torch.ones(f["coarse"].size(0), h, w, dtype=torch.bool, device=f["coarse"].device)
                 if full is None else full[..., ::stride_c, ::stride_c][:, :h, :w].bool())
            inner[f"mask{side}"] = m
            masks.append(m.flatten(-2))
        c0, c1 = (f["coarse"].permute(0, 2, 3, 1).flatten(1, 2) for f in (f0, f1))
        c0, c1 = self.loftr_coarse(c0, c1, masks[0], masks[1])
        self.coarse_matching(c0, c1, inner, mask_c0=masks[0], mask_c1=masks[1])
        w0, w1 = self.fine_preprocess(f0["fine"], f1["fine"], c0, c1, inner)
        if w0.size(0):
            w0, w1 = self.loftr_fine(w0, w1)
        self.fine_matching(w0, w1, inner)
        for key in ("conf_matrix", "b_ids", "i_ids", "j_ids", "gt_mask", "expec_f",
                    "hw0_c", "hw1_c", "hw0_f", "hw1_f"):
            data[key] = inner[key]
        # kornia keeps only the predictions (mconf > 0) in its keypoints, scores and m_bids
        data.update(keypoints0=inner["mkpts0_f"], keypoints1=inner["mkpts1_f"], scores=inner["mconf"],
                    batch_ids=inner["m_bids"])
        return data


def build_loftr(model_cfg: Mapping[str, Any], init_weights: str | None = None) -> TrainableLoFTR:
    """The trainer's factory for ``model.arch: kornia_loftr`` (``preset`` + kornia config keys)."""
    conf = dict(model_cfg)
    conf.pop("arch", None)
    preset = conf.pop("preset", None) or "tiny"
    net = TrainableLoFTR(loftr_config(preset, **conf), preset=preset)
    if init_weights:
        payload = torch.load(init_weights, map_location="cpu", weights_only=True)
        net.load_state_dict(payload.get("model", payload.get("state_dict", payload)))
    return net
