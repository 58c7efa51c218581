"""Training recipes: YAML files merged over :data:`DEFAULTS`, plus ``key.sub=value`` overrides.

A recipe names only what differs from the defaults. Overrides take dotted paths and YAML values
(``optim.lr=1e-3``, ``model.tsa_attention=linear``, ``model.tsa_rope=false``,
``data.train=[...]``, list items by index: ``data.train.0.root=DIR``); a path that is not in the defaults is an error, except under ``model``
(free-form keys checked by ``build_model``). ``model`` holds ``preset`` plus any model conf key
(the ablation switches of Table 8 are ``model.tsa_attention=linear`` and ``model.tsa_rope=false``).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"

DEFAULTS: dict[str, Any] = {
    "seed": 66,  # LoFTR's
    "output_dir": "runs/train",
    "device": "auto",  # "auto" (cuda if available) | "cpu" | "cuda"
    "num_threads": None,  # torch CPU threads per process (None = torch's default)
    "model": {"preset": "outdoor"},
    "init_weights": None,  # checkpoint to start from (fine-tuning); conf keys must agree
    "supervision": {"depth_check": False, "depth_thr": 0.2, "half_pixel": True},
    "loss": {},  # see losses.DEFAULT_LOSS_CONF
    "distill": {"weight": 0.0, "teacher": "xfeat"},  # dense distillation (train/distill.py); 0 = off
    "data": {
        "train": [],  # list of dataset entries, see data.build_dataset
        "batch_size": 1,  # per process
        "num_workers": 0,
        "n_samples_per_subset": 100,  # scene-balanced sampling (LoFTR: 100 with the 840 recipe)
        "min_subset_pairs": 1,  # drop scene_info subsets with fewer pairs
        "replacement": True,
        "repeat": 1,
    },
    "optim": {
        "lr": 4e-4,  # for reference_batch; scaled linearly with the total batch
        "reference_batch": 4,
        "weight_decay": 0.1,  # LoFTR's ADAMW_DECAY
        "betas": [0.9, 0.999],
        "warmup_steps": None,  # linear warm-up length; None -> warmup_epochs
        "warmup_epochs": 3.0,  # the paper's 3-epoch warm-up
        "warmup_start": 0.1,  # lr factor at step 0 (LoFTR's WARMUP_RATIO)
        "schedule": "multistep",  # "constant" | "multistep" | "cosine"
        "milestones_epochs": [8, 12, 16, 20, 24],  # LoFTR outdoor MSLR_MILESTONES
        "gamma": 0.5,
        "min_lr_factor": 0.01,  # cosine floor
        "grad_clip": 0.5,  # max grad norm (LoFTR's GRADIENT_CLIPPING); null = off
        "amp": "auto",  # "auto" (bf16 on CUDA if supported, else fp16) | "off" | "bf16" | "fp16"
    },
    "train": {
        "max_steps": None,  # stop after this many optimizer steps ...
        "epochs": 30,  # ... or epochs (whichever comes first)
        "max_minutes": None,  # graceful stop (checkpoint) after this wall time
        "ckpt_every": 1000,
        "keep_checkpoints": False,  # also keep step_XXXXXXX.pt copies
        "stage_steps": None,  # stop at the next multiple of this step count (a campaign stage); the schedule spans max_steps
        "campaign": None,  # a file kept in the repository: each stage's last.pt is copied there, and a run
        # with resume "auto" and no OUT/last.pt resumes from it (a campaign that survives a new machine)
        "stem_cache": True,  # a stem model's maps of fixed views: True (OUT/stem_cache), a folder, or false
        "log_every": 10,
        "val_every": 1000,
        "plot_every": 1000,
        "progress": True,  # tqdm on rank 0
        "resume": "auto",  # "auto" (output_dir/last.pt if present) | PATH | null
        "sync_bn": True,  # SyncBatchNorm under multi-GPU DDP
        "find_unused_parameters": False,
        "ddp_timeout_min": 30,
    },
    "val": None,  # {"images": DIR, "size": 256, "num_pairs": 16, "seed": 1234, ...} or null
}


def deep_merge(base: Mapping[str, Any], update: Mapping[str, Any], path: str = "",
               free: Sequence[str] = ("model", "loss", "val")) -> dict[str, Any]:
    """``base`` updated with ``update``; unknown keys are an error outside the ``free`` sections."""
    out = copy.deepcopy(dict(base))
    for key, value in update.items():
        full = f"{path}{key}"
        if key not in out and path.split(".")[0] not in free and full not in free:
            raise KeyError(f"Unknown config key {full!r}")
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value, full + ".", free)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _parse_value(text: str) -> Any:
    """YAML value; also "1e-3", which YAML 1.1 leaves a string, becomes a float."""
    if not text.strip():
        return None
    value = yaml.safe_load(text)
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            pass
    return value


def parse_overrides(overrides: Sequence[str]) -> dict[str, Any]:
    """``["a.b=1", "c=x"]`` -> ``{"a": {"b": 1}, "c": "x"}`` (values parsed as YAML)."""
    out: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"Override {item!r} is not key=value")
        key, value = item.split("=", 1)
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = _parse_value(value)
    return out


def resolve_recipe(name: str | Path) -> Path:
    """A recipe path, or the name of a shipped recipe (``megadepth_outdoor`` etc.)."""
    p = Path(name)
    if p.is_file():
        return p
    shipped = CONFIG_DIR / (p.name if p.suffix else f"{p.name}.yaml")
    if shipped.is_file():
        return shipped
    raise FileNotFoundError(f"No recipe {name} (nor {shipped})")


def recipe_layers(recipe: str | Path | Mapping[str, Any], _seen: tuple[Path, ...] = ()) -> list[dict[str, Any]]:
    """A recipe and, first, the recipes it builds on (``base: OTHER_RECIPE``): merged in this order
    over the defaults, later ones win; lists such as ``data.train`` are replaced, not merged."""
    if not isinstance(recipe, Mapping):
        path = resolve_recipe(recipe).resolve()
        if path in _seen:
            raise ValueError(f"Recipe base cycle: {' -> '.join(map(str, _seen + (path,)))}")
        recipe, _seen = yaml.safe_load(path.read_text()) or {}, _seen + (path,)
    recipe = dict(recipe)
    base = recipe.pop("base", None)
    return ([] if base is None else recipe_layers(base, _seen)) + [recipe]


def load_config(recipe: str | Path | Mapping[str, Any] | None = None,
                overrides: Sequence[str] | Mapping[str, Any] = ()) -> dict[str, Any]:
    """DEFAULTS <- recipe (YAML path, shipped name or dict) <- overrides."""
    cfg = copy.deepcopy(DEFAULTS)
    if recipe is not None:
        for layer in recipe_layers(recipe):
            cfg = deep_merge(cfg, layer)
    if isinstance(overrides, Mapping):
        return deep_merge(cfg, overrides)
    plain = []
    for item in overrides:  # list items are addressed by index: data.train.0.root=DIR
        key = item.split("=", 1)[0]
        if any(part.isdigit() for part in key.split(".")):
            _set_indexed(cfg, key, parse_overrides([f"x={item.split('=', 1)[1] if '=' in item else ''}"])["x"])
        else:
            plain.append(item)
    return deep_merge(cfg, parse_overrides(plain)) if plain else cfg


def _set_indexed(cfg: dict[str, Any], key: str, value: Any) -> None:
    """Set ``a.0.b`` (dicts by key, lists by index); the leaf may be new only in a dict entry of a
    list (dataset entries are free-form)."""
    node: Any = cfg
    parts = key.split(".")
    for part in parts[:-1]:
        try:
            node = node[int(part)] if isinstance(node, list) else node[part]
        except (KeyError, IndexError, ValueError):
            raise KeyError(f"Unknown config key {key!r}") from None
    last = parts[-1]
    if isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
