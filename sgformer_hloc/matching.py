"""Matcher set-up of the hloc jobs (localize, aachen, reconstruct, demo): one dense pipeline,
SGFormer or SIFT or a pretrained sparse baseline through the same aggregation.

- :func:`matching_setup`: the dense conf (:mod:`sgformer_hloc.confs`) and, for SIFT, the sparse
  baselines and rotation TTA, the hook of :func:`sgformer_hloc.dense.main` (a
  :class:`MatchingSetup`); :func:`run_dense` runs dense matching with it.
- Hooks with the dense-matcher interface: :class:`SiftHook` (OpenCV SIFT), :class:`SparseHook`
  (``disk_lg``, ``aliked_lg``, ``xfeat``, ``xfeat_lg``), :class:`RotationTTA` (SGFormer on the
  pair and on image 1 rotated by 180 deg).
- :func:`matches_fingerprint`: the configuration fingerprint dense matching stored in a matches
  file (part of the reuse stamps of the triangulation and of the mapping).

Moved here from ``pipelines/localize.py``.
"""

from __future__ import annotations

import hashlib
import logging
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from . import confs, dense, matchers
from . import io as hio
from .errors import LocalizationError

logger = logging.getLogger(__name__)

MATCHER_NAMES = ("sgformer", "sift") + matchers.BASELINES


def _tensor_to_uint8(t: torch.Tensor) -> np.ndarray:
    a = t.detach().float().cpu().numpy()[0]
    a = a[0] if a.shape[0] == 1 else np.transpose(a, (1, 2, 0))
    return np.clip(np.round(a * 255.0), 0, 255).astype(np.uint8)


class SiftHook:
    """OpenCV SIFT + mutual NN + ratio test (:class:`sgformer_hloc.matchers.SIFTMatcher`) with the
    dense-matcher interface of :func:`sgformer_hloc.dense.main` (its ``matcher`` hook): the same
    aggregation, files and resume logic as SGFormer. Detections are cached per image content."""

    def __init__(self, ratio: float = 0.8, max_keypoints: int = 0, cache_size: int = 64):
        self.sift = matchers.SIFTMatcher(resize_max=None, match_threshold=ratio,
                                         max_keypoints=max_keypoints)
        self._detect = self.sift.detect
        self._cache: OrderedDict[str, Any] = OrderedDict()
        self.cache_size = cache_size
        self.sift.detect = self._cached_detect  # SIFTMatcher.match calls self.detect
        self.provenance = {"matcher": "sift-opencv", "ratio": ratio, "max_keypoints": max_keypoints,
                           "format": 1}

    def _cached_detect(self, image: np.ndarray):
        key = hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest() + str(image.shape)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        out = self._detect(image)
        self._cache[key] = out
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return out

    def __call__(self, data: dict) -> dict:
        out = self.sift.match(_tensor_to_uint8(data["image0"]), _tensor_to_uint8(data["image1"]))
        return {k: torch.from_numpy(np.asarray(v)) for k, v in out.items()}


class SparseHook:
    """A pretrained sparse baseline (:mod:`sgformer_hloc.baselines`: ``disk_lg``, ``aliked_lg``,
    ``xfeat``, ``xfeat_lg``) with the dense-matcher interface, as :class:`SiftHook`: each image is
    detected once (the matcher caches detections by content) and its keypoints are the detector's,
    so the files hold what hloc's ``extract_features`` + ``match_features`` would write."""

    def __init__(self, name: str, device: str | None = None):
        self.matcher = matchers.load(name, resize_max=None, device=device)  # images arrive resized by the conf
        self.provenance = {"matcher": name, "weights_sha256": self.matcher.weights_sha256,
                           "match_threshold": self.matcher.match_threshold,
                           "max_keypoints": self.matcher.max_keypoints, "format": 1}

    def __call__(self, data: dict) -> dict:
        out = self.matcher.match(_tensor_to_uint8(data["image0"]), _tensor_to_uint8(data["image1"]))
        return {k: torch.from_numpy(np.asarray(v)) for k, v in out.items()}


class RotationTTA:
    """Test-time rotation augmentation of a pair: the dense model runs on (image0, image1) and on
    (image0, image1 rotated by 180 deg); the orientation with more matches wins (ties: upright) and
    image-1 keypoints are rotated back (``x -> W - 1 - x``, hloc frame). SGFormer, like LoFTR, is not
    rotation invariant; this recovers pairs where one view is upside down (Middlebury temple)."""

    def __init__(self, model: dense.DenseModel):
        self.model = model
        self.provenance = {**model.provenance, "rotation_tta": [0, 180]}
        self.rotated = 0
        self.calls = 0

    def __call__(self, data: dict) -> dict:
        self.calls += 1
        up = self.model({"image0": data["image0"], "image1": data["image1"]})
        rot = self.model({"image0": data["image0"], "image1": torch.flip(data["image1"], (-2, -1))})
        if len(rot["scores"]) <= len(up["scores"]):
            return up
        self.rotated += 1
        h, w = data["image1"].shape[-2:]
        k1 = rot["keypoints1"].clone()
        k1[:, 0] = (w - 1) - k1[:, 0]
        k1[:, 1] = (h - 1) - k1[:, 1]
        return {"keypoints0": rot["keypoints0"], "keypoints1": k1, "scores": rot["scores"]}


@dataclass
class MatchingSetup:
    """What :func:`run_dense` needs: the dense conf and, for SIFT / rotation TTA, the hook."""

    name: str
    label: str
    conf: dict
    hook: Callable | None = None
    info: dict = field(default_factory=dict)


def missing_demo_weights_message(path: Path | None = None) -> str:
    """What to do when the shipped demo checkpoint (or ``path``) is missing."""
    path = matchers.DEMO_WEIGHTS if path is None else path
    return (f"The shipped SGFormer demo weights are missing: {path}. Train or copy a checkpoint "
            "there, pass another one with --weights PATH, or use --preset tiny for randomly "
            "initialised weights (meaningless matches; for testing the pipeline only).")


#: the SGFormer settings of a conf blanked for a matcher that does not use them (SIFT, the sparse
#: baselines, whose own settings are in ``MatchingSetup.info``): logs and reports then do not show
#: the SGFormer conf's 0.2 (the files' fingerprint holds the hook's provenance either way)
NO_SGFORMER_MODEL = {"weights": None, "preset": None, "match_threshold": None, "max_num_matches": None}


def matching_setup(matcher: str = "sgformer", conf_name: str = "sgformer_aachen",
                   weights: str | Path | None = "demo", preset: str | None = None,
                   match_threshold: float | None = None, rotation_tta: bool = False,
                   device: str | None = None, resize_max: int | None = None) -> MatchingSetup:
    """Dense conf + hook for ``matcher`` = ``sgformer`` (the network; ``weights`` "demo", a path,
    or None with ``preset`` for random weights), ``sift`` (OpenCV SIFT through the same dense
    aggregation, exact keypoints: 0.5 px cells, no sub-bins) or a pretrained sparse baseline
    (``disk_lg``, ``aliked_lg``, ``xfeat``, ``xfeat_lg``; same rule as SIFT). ``resize_max`` overrides the conf's
    longest image side (1024)."""
    if matcher not in MATCHER_NAMES:
        raise LocalizationError(f"--matcher must be one of {MATCHER_NAMES}, not {matcher!r}")
    if conf_name not in confs:
        raise LocalizationError(f"Unknown dense conf {conf_name!r}; known: {sorted(confs.confs)}")
    conf = confs.get(conf_name)
    if resize_max is not None:
        conf["preprocessing"]["resize_max"] = int(resize_max)
    if matcher == "sift":
        conf["output"] = conf["output"].replace("sgformer", "sift")
        conf["max_error"], conf["cell_size"] = 0.5, 0.5
        conf["model"] = {**conf["model"], **NO_SGFORMER_MODEL, "name": "sift"}
        return MatchingSetup("sift", "sift", conf, SiftHook(), {"matcher": "sift-opencv"})
    if matcher in matchers.BASELINES:
        try:
            hook = SparseHook(matcher, device)
        except matchers.MatcherError as err:
            raise LocalizationError(str(err)) from None
        conf["output"] = conf["output"].replace("sgformer", matcher)
        conf["max_error"], conf["cell_size"] = 0.5, 0.5  # detector keypoints, kept as detected
        conf["preprocessing"]["grayscale"] = matcher.startswith("xfeat")  # DISK / ALIKED look at colour
        conf["preprocessing"]["dfactor"] = 8
        conf["model"] = {**conf["model"], **NO_SGFORMER_MODEL, "name": matcher}
        return MatchingSetup(matcher, matcher, conf, hook, dict(hook.provenance))
    if weights in (None, "") and preset is None:
        weights = "demo"
    if weights == "demo":
        if not matchers.DEMO_WEIGHTS.is_file():
            raise LocalizationError(missing_demo_weights_message())
        label = "sgformer"
    elif weights is not None:
        weights = str(Path(weights).expanduser().resolve())
        if not Path(weights).is_file():
            raise LocalizationError(f"SGFormer checkpoint not found: {weights}")
        label = f"sgformer:{Path(weights).name}"
    else:
        label = f"sgformer@{preset}(random)"
        logger.warning("SGFormer with randomly initialised weights (--preset %s without --weights): "
                       "the matches are meaningless; use this to test the pipeline only.", preset)
    conf["model"].update(weights=weights, preset=preset)
    if match_threshold is not None:
        conf["model"]["match_threshold"] = float(match_threshold)
    hook = None
    if rotation_tta:
        model = dense.DenseModel(conf["model"]).eval()
        if device is not None:
            model = model.to(device)
        hook = RotationTTA(model)
        conf["output"] += "-rot"
        label += "+rot180"
    return MatchingSetup("sgformer", label, conf, hook,
                         {"weights": weights, "preset": preset, "rotation_tta": rotation_tta})


def run_dense(setup: MatchingSetup, pairs: Path, image_dir: Path, export_dir: Path | None = None,
              features: Path | None = None, matches: Path | None = None, max_kps: int | None = 8192,
              overwrite: bool = False, num_workers: int | None = None) -> tuple[Path, Path]:
    """:func:`sgformer_hloc.dense.main` with the set-up's conf and hook. Images are decoded by
    dense's spawned DataLoader workers on runs of 16 pairs or more (``num_workers`` None: the
    machine's default; 0: in this process)."""
    return dense.main(setup.conf, pairs, image_dir, export_dir=export_dir, features=features,
                      matches=matches, max_kps=max_kps, overwrite=overwrite, matcher=setup.hook,
                      num_workers=num_workers)


def matches_fingerprint(matches: Path) -> str:
    """The ``sgformer_fingerprint`` that :func:`sgformer_hloc.dense.main` wrote into a matches file
    (model, weights sha256, preprocessing and cell settings), "" for a file without one."""
    with hio.open_h5(matches, "r") as fd:
        v = fd.attrs.get("sgformer_fingerprint", "")
    return v.decode() if isinstance(v, bytes) else str(v)
