"""Model construction, checkpoints and single-pair matching."""

from __future__ import annotations

import logging
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..images import as_image_array, image_to_tensor, resize_to, resized_size, size_problem, to_gray
from . import stem as stem_module
from .sgformer import ARCH_KEYS, PRESETS, RUNTIME_KEYS, SGFormer, check_runtime, default_conf, make_conf

logger = logging.getLogger(__name__)

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
# "demo": the shipped SGFormer (tiny_disk, stage 2 of the frozen-stem campaign); "v2": the earlier
# shipped tiny model without a stem, the campaign's starting point and the tiny preset's weights.
NAMED_WEIGHTS = {"demo": "demo.pt", "v2": "v2.pt"}
CHECKPOINT_FORMAT = 1


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, unreadable or does not fit the requested model."""


def resolve_weights(weights: str | Path) -> Path:
    """Map a named checkpoint ("demo", "v2") to its shipped file; other values are paths."""
    if isinstance(weights, str) and weights in NAMED_WEIGHTS:
        path = WEIGHTS_DIR / NAMED_WEIGHTS[weights]
        if not path.is_file():
            raise CheckpointError(
                f"The shipped '{weights}' weights are not in this installation ({path}). "
                "Pass weights=PATH to a checkpoint trained with `python -m sgformer_hloc.train`, "
                "or a preset with weights=None for random initialisation.")
        return path
    return Path(weights)


def save_checkpoint(path: str | Path, model: SGFormer, **extra) -> Path:
    """Write {"model": state_dict, "conf": conf, "format": 1, **extra}; atomic (temp + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    net = model.module if hasattr(model, "module") else model
    state = {k: v.detach().cpu() for k, v in net.state_dict().items()}
    payload = {"format": CHECKPOINT_FORMAT, "conf": dict(net.conf), "model": state, **extra}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(path: str | Path) -> tuple[dict, dict, dict]:
    """Load (state_dict, conf, payload) with ``weights_only=True``; one clear error if it fails."""
    path = resolve_weights(path)
    if not path.is_file():
        raise CheckpointError(f"Checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated zip, not a torch file, unsafe pickle...
        # torch's message advises weights_only=False, which would run the file's code: not passed on
        raise CheckpointError(f"Cannot read checkpoint {path} ({path.stat().st_size} bytes): not a "
                              f"PyTorch checkpoint of tensors and plain data ({type(err).__name__}); a "
                              "truncated download or another kind of file") from None
    if not isinstance(payload, dict) or "model" not in payload or "conf" not in payload:
        raise CheckpointError(f"{path} is not an sgformer-hloc checkpoint (no 'model'/'conf' entries)")
    return payload["model"], payload["conf"], payload


def average_checkpoints(paths: Sequence[str | Path],
                        alphas: Sequence[float] | None = None) -> tuple[dict, dict, list[float]]:
    """Weighted average of checkpoints of one architecture (a model soup; WiSE-FT for two).

    Args:
        paths: checkpoints (names or paths) whose architecture keys agree.
        alphas: one weight per checkpoint, summing to 1 (default: uniform).

    Returns:
        (state_dict, conf, alphas) of the average, alphas as used; integer buffers (BatchNorm's
        batch counters) are the first checkpoint's, floating tensors are averaged in float64 and
        cast back.
    """
    if len(paths) < 2:
        raise ValueError("Averaging needs at least two checkpoints")
    alphas = [1.0 / len(paths)] * len(paths) if alphas is None else [float(a) for a in alphas]
    if len(alphas) != len(paths) or abs(sum(alphas) - 1.0) > 1e-6 or min(alphas) < 0:
        raise ValueError(f"Need one non-negative weight per checkpoint, summing to 1; got {alphas}")
    loaded = [load_checkpoint(p)[:2] for p in paths]
    state0, conf0 = loaded[0]
    for path, (state, conf) in zip(paths[1:], loaded[1:]):
        clash = {k: (conf0.get(k), conf.get(k)) for k in ARCH_KEYS if conf0.get(k) != conf.get(k)}
        if clash or state.keys() != state0.keys():
            raise CheckpointError(f"{path} does not share {paths[0]}'s architecture: {clash or 'other tensors'}")
    average = {}
    for key, ref in state0.items():
        if ref.is_floating_point():
            mix = sum(a * s[key].double() for a, (s, _) in zip(alphas, loaded))
            average[key] = mix.to(ref.dtype)
        else:
            average[key] = ref.clone()
    return average, dict(conf0), alphas


def build_model(preset: str | None = None, weights: str | Path | None = None, **overrides) -> SGFormer:
    """Build SGFormer in eval mode.

    Args:
        preset: "outdoor" or "tiny". With ``weights`` the preset comes from the checkpoint (a
            different preset given here is an error); with neither, "outdoor".
        weights: "demo" (shipped, ``tiny_disk``), "v2" (shipped ``tiny``), a checkpoint path, or None
            for random initialisation (warns).
        overrides: conf keys, e.g. ``match_threshold=0.1`` or ablation keys ``tsa_attention="linear"``.
    """
    check_runtime(overrides)
    if weights is None:
        warnings.warn("SGFormer built with random weights (weights=None): matches are meaningless "
                      "until it is trained.", stacklevel=2)
        model = SGFormer(make_conf(preset or "outdoor", **overrides))
        if model.stem is not None:  # a pretrained stem even when SGFormer's parts are random
            model.stem.load_pretrained()
        return model.eval()
    state, conf, payload = load_checkpoint(weights)
    path = resolve_weights(weights)
    try:  # a campaign's kept stage leaves the frozen stem out (train/campaign.py)
        state = stem_module.restore_frozen(state, payload.get("campaign"))
    except ValueError as err:
        raise CheckpointError(f"{path}: {err}") from None
    if preset is not None and preset != conf.get("preset"):
        raise CheckpointError(f"{path} holds a '{conf.get('preset')}' model, not '{preset}'")
    clash = {k: (conf.get(k), v) for k, v in overrides.items() if k in ARCH_KEYS and conf.get(k) != v}
    if clash:
        raise CheckpointError(f"{path}: architecture keys differ from the checkpoint: {clash}")
    try:
        return model_from_state(state, conf, **overrides)
    except (RuntimeError, ValueError, KeyError) as err:
        raise CheckpointError(_misfit(path, state, conf, preset, err)) from None


def stem_model_from(weights: str | Path, preset: str, **overrides) -> SGFormer:
    """A stem preset (``tiny_disk``) whose SGFormer parts come from a checkpoint of the same
    SGFormer without a stem (``"v2"``) and whose stem is DISK's published weights; the
    fusion starts at zero (stem.py), so the result matches as the stem alone does."""
    state, conf, _ = load_checkpoint(weights)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="SGFormer built with random weights")
        model = build_model(preset=preset, **overrides)
    if conf.get("stem"):
        raise CheckpointError(f"{resolve_weights(weights)} holds a stem already: load it with build_model")
    own = {k: v for k, v in model.state_dict().items() if not k.startswith(("stem.", "stem_fusion."))}
    clash = {k: (conf.get(k), model.conf[k]) for k in ARCH_KEYS
             if k not in ("stem", "fine_scale", "fine_window") and conf.get(k) != model.conf[k]}
    if clash or set(own) != set(state):
        raise CheckpointError(f"{resolve_weights(weights)} is not {preset}'s SGFormer without its stem: "
                              f"{clash or 'other tensors'}")
    model.load_state_dict(state, strict=False)
    return model.eval()


def _misfit(path: Path, state: dict, conf: dict, preset: str | None, err: Exception) -> str:
    """One line on a checkpoint whose tensors do not fit SGFormer: the file, its architecture and
    the expected one, and a few of the keys (load_state_dict lists them all, kilobytes of them)."""
    expected = set(SGFormer(make_conf(conf.get("preset") or preset or "outdoor")).state_dict())
    missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected)
    arch = conf.get("arch") or conf.get("name") or conf.get("preset") or "unknown"
    detail = (f"{len(missing)} tensors missing (e.g. {', '.join(missing[:3])}), {len(unexpected)} unexpected "
              f"(e.g. {', '.join(unexpected[:3])})" if missing or unexpected else
              str(err).strip().splitlines()[0][:300])
    return (f"{path} does not fit SGFormer '{conf.get('preset') or preset or 'outdoor'}': the checkpoint holds "
            f"a '{arch}' model; {detail}")


def model_from_state(state: dict, conf: dict, **overrides) -> SGFormer:
    """SGFormer in eval mode from a checkpoint's state dict and saved conf (runtime keys left at
    their defaults unless given in ``overrides``)."""
    kept = {k: v for k, v in conf.items() if k in default_conf and k != "preset" and k not in RUNTIME_KEYS}
    model = SGFormer(make_conf(conf.get("preset", "outdoor"), **{**kept, **overrides}))
    model.load_state_dict(state, strict=True)
    return model.eval()


@torch.inference_mode()
def match_pair(model: SGFormer, image0: np.ndarray, image1: np.ndarray,
               resize_max: int | None = None, device: str | torch.device | None = None) -> dict:
    """Match two numpy images. Returns numpy keypoints0, keypoints1 (N, 2) in original pixels
    (hloc frame: pixel centres at integer coordinates) and scores (N,).

    Accepted (:func:`sgformer_hloc.images.as_image_array`): uint8, or floats in [0, 255] or in
    [0, 1] (by their range); gray (H, W) or (H, W, 1), RGB or RGBA; after resizing to
    ``resize_max`` (longest side; None or 0: no resizing) the shorter side must be at least
    :data:`sgformer_hloc.images.MIN_SIDE` px. Anything else is a ValueError naming the image.
    Image 1 carries the sub-pixel refined points; image-0 points sit on the coarse grid.
    """
    device = device or next(model.parameters()).device
    tensors, scales = [], []
    for name, image in (("image0", image0), ("image1", image1)):
        gray = to_gray(as_image_array(image, name))
        h, w = gray.shape
        size = resized_size(w, h, resize_max)
        problem = size_problem(w, h, size, resize_max)
        if problem:
            raise ValueError(f"{name} is {problem}")
        tensors.append(image_to_tensor(resize_to(gray, size)).to(device))
        scales.append(np.array([w / size[0], h / size[1]], dtype=np.float32))
    pred = model({"image0": tensors[0], "image1": tensors[1]})
    out = {"scores": pred["scores"].float().cpu().numpy()}
    for i in (0, 1):
        k = pred[f"keypoints{i}"].float().cpu().numpy()
        out[f"keypoints{i}"] = ((k + 0.5) * scales[i] - 0.5).astype(np.float32)
    return out


__all__ = ["SGFormer", "PRESETS", "default_conf", "make_conf", "build_model", "match_pair",
           "save_checkpoint", "load_checkpoint", "stem_model_from", "average_checkpoints", "model_from_state", "CheckpointError", "resolve_weights"]
