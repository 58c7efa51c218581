"""SGFormer with hloc's dense-matcher interface (:class:`DenseModel`), and the identity of its
weights that the output files record."""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path

import torch

from .. import io as hio
from ..confs import MODEL_DEFAULTS
from ..model import build_model, load_checkpoint
from ..model import resolve_weights as _resolve_named
from .base import DenseMatchingError

RANDOM_WEIGHTS_ID = "random-init-seed0"


def resolve_weights(weights: str | Path | None) -> Path | None:
    """Path of a named ("demo") or given checkpoint; None for random initialisation."""
    return None if weights is None else _resolve_named(weights)


def weights_id(weights: str | Path | None) -> str:
    """sha256 of the checkpoint file, or a fixed id for (seeded) random weights."""
    path = resolve_weights(weights)
    if path is None:
        return RANDOM_WEIGHTS_ID
    if not path.is_file():
        raise DenseMatchingError(f"Checkpoint not found: {path}")
    return hio.file_sha256(path)


class DenseModel(torch.nn.Module):
    """SGFormer with hloc's dense-matcher interface.

    ``forward({"image0": (1,C,H,W), "image1": ...})`` returns unbatched torch tensors
    ``keypoints0`` (N, 2) sub-pixel refined, ``keypoints1`` (N, 2) on the coarse grid (both in the
    input tensors' pixel frame) and ``scores`` (N,). ``conf`` is the model part of a conf
    (:data:`sgformer_hloc.confs.MODEL_DEFAULTS`); random weights (``weights=None``) are seeded, so
    two builds give the same network. AMP (bf16, else fp16) is used on CUDA unless ``amp=False``.
    """

    def __init__(self, conf: dict | None = None, amp: bool | None = None):
        super().__init__()
        self.conf = conf = {**MODEL_DEFAULTS, **(conf or {})}
        overrides = {"match_threshold": conf["match_threshold"], "rotation_search": conf["rotation_search"]}
        rotation_provenance(conf)
        if conf["weights"] is None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(0)
                self.net = build_model(preset=conf["preset"], weights=None, **overrides)
        else:
            self.net = build_model(preset=conf["preset"], weights=conf["weights"], **overrides)
        self.net.eval()
        self.amp = amp
        self.weights_sha256 = weights_id(conf["weights"])

    @property
    def provenance(self) -> dict:
        """What determines this model's output (compared between runs)."""
        return {"name": self.conf["name"], "preset": self.net.conf.get("preset"),
                "match_threshold": self.conf["match_threshold"],
                "max_num_matches": self.conf["max_num_matches"],
                "weights_sha256": self.weights_sha256, **rotation_provenance(self.conf)}

    def forward(self, data: dict) -> dict:
        image0, image1 = data["image0"], data["image1"]
        net_data = {"image0": image1, "image1": image0}  # the network refines its image 1
        for i in (0, 1):
            if data.get(f"mask{i}") is not None:
                net_data[f"mask{1 - i}"] = data[f"mask{i}"]
        use_amp = image0.is_cuda and (self.amp is None or self.amp)
        dtype = torch.bfloat16 if use_amp and torch.cuda.is_bf16_supported() else torch.float16
        ctx = torch.autocast("cuda", dtype=dtype) if use_amp else nullcontext()
        with ctx:
            pred = self.net(net_data)
        keep = pred["batch_ids"] == 0 if "batch_ids" in pred else slice(None)
        kpts0 = pred["keypoints1"][keep].float()
        kpts1 = pred["keypoints0"][keep].float()
        scores = pred["scores"][keep].float()
        top_k = self.conf["max_num_matches"]
        if top_k is not None and len(scores) > top_k:
            idx = torch.argsort(scores, descending=True)[:top_k]
            kpts0, kpts1, scores = kpts0[idx], kpts1[idx], scores[idx]
        return {"keypoints0": kpts0, "keypoints1": kpts1, "scores": scores}



def rotation_provenance(model_conf: dict) -> dict:
    """``rotation_search`` as part of a run's identity when it is on (absent when off, so runs
    written before the option existed still resume)."""
    turns = int(model_conf.get("rotation_search", 1))
    if turns not in (1, 4):
        raise DenseMatchingError(f"rotation_search must be 1 (upright only) or 4 (all quarter turns), not {turns}")
    return {} if turns == 1 else {"rotation_search": turns}


def resolved_preset(model_conf: dict) -> str | None:
    """The preset a model conf builds: given, else the checkpoint's, else build_model's default."""
    if model_conf.get("preset") is not None:
        return model_conf["preset"]
    if model_conf.get("weights") is None:
        return "outdoor"
    return load_checkpoint(model_conf["weights"])[1].get("preset")
