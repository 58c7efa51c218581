"""One interface over the matchers that the pipelines and benchmarks compare.

::

    matcher = sgformer_hloc.matchers.load("sift")                 # or "sgformer", "loftr:ckpt.pt"
    out = matcher.match(image0, image1)                          # numpy uint8, gray or RGB
    out["keypoints0"], out["keypoints1"], out["scores"]           # float32 (N, 2), (N, 2), (N,)

Keypoints are in original-image pixels in the **hloc frame** (pixel centres at integer
coordinates). Specs (``NAME[@PRESET][:WEIGHTS]``):

- ``sgformer`` / ``sgformer:PATH``: SGFormer with the shipped demo weights
  (``sgformer_hloc/weights/demo.pt``, preset ``tiny_disk``) or a checkpoint; ``sgformer:v2``: the
  earlier shipped ``tiny`` weights (``v2.pt``, no stem); ``sgformer@tiny`` / ``sgformer@outdoor``:
  a randomly initialised preset (tests, timing). ``match_threshold`` is the coarse confidence
  threshold.
- ``sift``: OpenCV SIFT, mutual nearest neighbours with Lowe's ratio test (``match_threshold`` =
  the ratio, 0.8). Always available. OpenCV's default SIFT puts keypoints +0.25 px off (its
  upsampled first octave uses half-pixel-centre interpolation but maps index x to x/2); we build it
  with ``enable_precise_upscale=True``, which removes the bias (measured: blob centres recovered to
  < 0.03 px), so no shift is applied to its keypoints.
- ``loftr:PATH``: kornia's LoFTR architecture with weights from PATH (``torch.load(weights_only=True)``;
  a LoFTR Lightning checkpoint, a plain state dict or ``{"state_dict"|"model": ..., "config": kornia
  config}``). Never downloads. Following kornia's documented convention, its keypoints are in the
  frame whose pixel centres are at +0.5, so 0.5 is subtracted (hloc's own LoFTR wrapper does not).
- ``disk_lg``, ``aliked_lg``, ``xfeat``, ``xfeat_lg``: the pretrained sparse baselines of
  :mod:`sgformer_hloc.baselines` (optional wheels; without them the spec fails with the install line).

Every matcher has ``.name``, ``.spec``, ``.weights_sha256`` (None when there are no weights),
``.resize_max`` (longest side given to the network/detector; None = original size) and
``.match_threshold``. The interface (:class:`Matcher`, :class:`MatcherError`, the resize and
rescale helpers) lives in :mod:`sgformer_hloc.matcher`, shared with :mod:`sgformer_hloc.baselines`;
it is re-exported here.
"""

from __future__ import annotations

import copy
import logging
from pathlib import Path

import cv2
import numpy as np

from . import baselines
from .io import file_sha256
from .matcher import Matcher, MatcherError, TorchMatcher, prepare_image, rescale_keypoints
from .model import build_model, match_pair, resolve_weights

logger = logging.getLogger(__name__)

DEMO_WEIGHTS = Path(__file__).resolve().parent / "weights" / "demo.pt"
SGFORMER_PRESETS = ("tiny", "outdoor")
BASELINES = baselines.NAMES  # disk_lg, aliked_lg, xfeat, xfeat_lg (optional wheels)
NAMES = ("sgformer", "sift", "loftr") + BASELINES
SPEC_HELP = "sgformer[:WEIGHTS], sgformer@PRESET, sgformer+rot[:WEIGHTS], sift, loftr:WEIGHTS, " + ", ".join(BASELINES)


class SIFTMatcher(Matcher):
    """OpenCV SIFT + mutual nearest neighbour + ratio test. Scores are ``1 - d1 / d2`` (the ratio
    margin, in (1 - ratio, 1])."""

    name = "sift"

    def __init__(self, spec: str = "sift", resize_max: int | None = None, match_threshold: float | None = None,
                 max_keypoints: int = 0):
        super().__init__(spec, resize_max, 0.8 if match_threshold is None else match_threshold)
        self.max_keypoints = max_keypoints
        self._sift = cv2.SIFT_create(nfeatures=max_keypoints, enable_precise_upscale=True)

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Keypoints (N, 2) in original pixels (hloc frame) and descriptors (N, 128) float32."""
        gray, scale = prepare_image(image, self.resize_max)
        kps, desc = self._sift.detectAndCompute(gray, None)
        pts = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
        return rescale_keypoints(pts, scale), desc

    def match(self, image0: np.ndarray, image1: np.ndarray) -> dict[str, np.ndarray]:
        k0, d0 = self.detect(image0)
        k1, d1 = self.detect(image1)
        if d0 is None or d1 is None or len(d0) < 1 or len(d1) < 2:
            return self._empty()
        bf = cv2.BFMatcher(cv2.NORM_L2)
        knn = bf.knnMatch(d0, d1, k=2)
        back = {m.queryIdx: m.trainIdx for m in bf.match(d1, d0)}
        i0, i1, scores = [], [], []
        for pair in knn:
            if len(pair) < 2:
                continue
            best, second = pair
            ratio = best.distance / max(second.distance, 1e-12)
            if ratio < self.match_threshold and back.get(best.trainIdx) == best.queryIdx:
                i0.append(best.queryIdx)
                i1.append(best.trainIdx)
                scores.append(1.0 - ratio)
        if not i0:
            return self._empty()
        return {"keypoints0": k0[i0], "keypoints1": k1[i1], "scores": np.asarray(scores, np.float32)}


class SGFormerMatcher(TorchMatcher):
    """SGFormer through :func:`sgformer_hloc.build_model` and :func:`sgformer_hloc.match_pair`."""

    name = "sgformer"

    def __init__(self, spec: str, weights: str | None, preset: str | None, resize_max: int | None = None,
                 match_threshold: float | None = None, device: str | None = None):
        if weights is None and preset is None:
            if not DEMO_WEIGHTS.is_file():
                raise MatcherError(
                    f"The shipped SGFormer demo weights are missing ({DEMO_WEIGHTS}): this installation has "
                    "no trained model yet. Use 'sgformer:PATH' with a checkpoint (e.g. from "
                    "`python -m sgformer_hloc.train`), or 'sgformer@tiny' / 'sgformer@outdoor' for a "
                    "randomly initialised preset (meaningless matches; tests and timing only).")
            weights = str(DEMO_WEIGHTS)
        if weights is not None:  # a named file ("sgformer:v2": the shipped model without a stem) or a path
            weights = str(resolve_weights(weights))
            if not Path(weights).is_file():
                raise MatcherError(f"SGFormer checkpoint not found: {weights}")
        overrides = {} if match_threshold is None else {"match_threshold": float(match_threshold)}
        overrides.update(spec_overrides(spec))
        if weights is None:
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                model = build_model(preset=preset, **overrides)
            logger.warning("sgformer@%s: randomly initialised weights", preset)
        else:
            model = build_model(preset=preset, weights=weights, **overrides)
        super().__init__(spec, resize_max, model.conf.get("match_threshold", match_threshold),
                         file_sha256(weights) if weights else None, device)
        self.model = model.to(self.device).eval()

    def match(self, image0: np.ndarray, image1: np.ndarray) -> dict[str, np.ndarray]:
        out = match_pair(self.model, image0, image1, resize_max=self.resize_max, device=self.device)
        return {k: np.asarray(out[k], np.float32) for k in ("keypoints0", "keypoints1", "scores")}


def deep_update(base: dict, update: dict) -> dict:
    """Merge nested ``update`` into ``base`` in place (dicts merged, anything else replaced); returns ``base``."""
    for k, v in update.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            deep_update(base[k], v)
        else:
            base[k] = v
    return base


class LoFTRMatcher(TorchMatcher):
    """kornia's LoFTR with local weights (never downloaded). Image-1 keypoints are the refined ones."""

    name = "loftr"

    def __init__(self, spec: str, weights: str | None, resize_max: int | None = None,
                 match_threshold: float | None = None, device: str | None = None):
        import torch
        from kornia.feature import LoFTR
        from kornia.feature.loftr.loftr import default_cfg

        if not weights:
            raise MatcherError("'loftr' needs a weights file: use 'loftr:PATH' (e.g. loftr_outdoor.ckpt; "
                               "kornia's LoFTR architecture, weights are never downloaded)")
        path = Path(weights)
        if not path.is_file():
            raise MatcherError(f"LoFTR weights not found: {path}")
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:
            raise MatcherError(f"Cannot read LoFTR weights {path} with torch.load(weights_only=True): "
                               f"{type(err).__name__}: {err}") from None
        config = copy.deepcopy(default_cfg)
        state = payload
        if isinstance(payload, dict):
            # kornia-style {"config"...} files, or this package's trainer checkpoints (conf.kornia_config)
            for source in (payload, payload.get("conf") if isinstance(payload.get("conf"), dict) else {}):
                key = next((k for k in ("config", "kornia_config", "loftr_config") if isinstance(source.get(k), dict)), None)
                if key:
                    deep_update(config, copy.deepcopy(source[key]))
                    break
            for key in ("state_dict", "model"):
                if isinstance(payload.get(key), dict):
                    state = payload[key]
                    break
        if not isinstance(state, dict) or not state:
            raise MatcherError(f"{path} holds no LoFTR state dict")
        state = {(k[len("matcher."):] if k.startswith("matcher.") else k): v for k, v in state.items()}
        if match_threshold is not None:
            config["match_coarse"]["thr"] = float(match_threshold)
        net = LoFTR(pretrained=None, config=config)
        try:
            net.load_state_dict(state, strict=True)
        except RuntimeError as err:
            raise MatcherError(f"{path} does not fit kornia's LoFTR (config {config.get('backbone_type')}, "
                               f"resolution {config.get('resolution')}): {err}") from None
        super().__init__(spec, resize_max, float(config["match_coarse"]["thr"]), file_sha256(path), device)
        self.net = net.eval().to(self.device)
        self.config = config

    def match(self, image0: np.ndarray, image1: np.ndarray) -> dict[str, np.ndarray]:
        import torch

        grays, scales = zip(*(prepare_image(im, self.resize_max, dfactor=8) for im in (image0, image1)))
        data = {f"image{i}": torch.from_numpy(g).float()[None, None].to(self.device) / 255.0
                for i, g in enumerate(grays)}
        with torch.inference_mode():
            pred = self.net(data)
        out = {"scores": pred["confidence"].float().cpu().numpy().astype(np.float32)}
        for i in (0, 1):
            k = pred[f"keypoints{i}"].double().cpu().numpy() - 0.5  # kornia: reference frame -> hloc frame
            out[f"keypoints{i}"] = rescale_keypoints(k, scales[i])
        return out


def parse_spec(spec: str) -> tuple[str, str | None, str | None]:
    """``"NAME[+FLAG][@PRESET][:WEIGHTS]"`` -> (name, preset, weights); flags: :func:`spec_overrides`."""
    name, _, weights = spec.partition(":")
    name, _, preset = name.partition("@")
    return name.partition("+")[0].strip().lower(), (preset.strip() or None), (weights.strip() or None)


def spec_overrides(spec: str) -> dict:
    """The model options a spec's flags set: ``sgformer+rot`` = ``rotation_search`` 4 (image 1
    also matched turned by 90, 180, 270 deg; the turn with the most matches is kept)."""
    name, *flags = spec.partition(":")[0].partition("@")[0].split("+")
    unknown = [f for f in flags if f.strip().lower() != "rot"]
    if unknown or (flags and name.strip().lower() != "sgformer"):
        raise MatcherError(f"{spec!r}: the only flag is +rot, for sgformer (e.g. sgformer+rot:WEIGHTS)")
    return {"rotation_search": 4} if flags else {}


def load(spec: str, resize_max: int | None = None, match_threshold: float | None = None,
         device: str | None = None, **kwargs) -> Matcher:
    r"""Build a matcher from a spec string.

    Args:
        spec: ``sgformer``, ``sgformer:PATH``, ``sgformer@tiny``, ``sgformer@outdoor``,
            ``sgformer+rot[:PATH]`` (rotation search, :func:`spec_overrides`), ``sift``,
            ``loftr:PATH``, ``disk_lg``, ``aliked_lg``, ``xfeat``, ``xfeat_lg``.
        resize_max: longest image side given to the model (None = original size; never upscales).
        match_threshold: model-specific threshold (coarse confidence for sgformer / loftr, ratio for sift).
        device: torch device for the learned matchers (default: CUDA if available).
        kwargs: matcher-specific options (``max_keypoints`` for sift and the sparse baselines).

    Returns:
        a :class:`Matcher`.
    """
    name, preset, weights = parse_spec(spec)
    spec_overrides(spec)  # unknown flags, or flags on a matcher that has none: an error
    if name == "sift":
        if weights or preset:
            raise MatcherError(f"'sift' takes no weights or preset: {spec!r}")
        return SIFTMatcher(spec, resize_max, match_threshold, **kwargs)
    if name == "sgformer":
        if preset is not None and preset not in SGFORMER_PRESETS:
            raise MatcherError(f"Unknown SGFormer preset {preset!r} (choose from {SGFORMER_PRESETS})")
        return SGFormerMatcher(spec, weights, preset, resize_max, match_threshold, device)
    if name == "loftr":
        if preset:
            raise MatcherError(f"'loftr' takes no preset: {spec!r}")
        return LoFTRMatcher(spec, weights, resize_max, match_threshold, device)
    if name in BASELINES:
        if weights or preset:
            raise MatcherError(f"{name!r} uses the weights shipped in its wheel; it takes no weights or preset: {spec!r}")
        try:
            return baselines.load(spec, name, resize_max, match_threshold, device, **kwargs)
        except baselines.BaselineUnavailable as err:
            raise MatcherError(str(err)) from None
    raise MatcherError(f"Unknown matcher {spec!r}: expected {SPEC_HELP}")


__all__ = ["Matcher", "MatcherError", "TorchMatcher", "BASELINES", "NAMES", "SIFTMatcher", "SGFormerMatcher", "LoFTRMatcher", "load", "parse_spec", "spec_overrides",
           "file_sha256", "DEMO_WEIGHTS"]
