"""The copy of a stage's ``last.pt`` kept in the repository (``train.campaign``), made small.

A kept stage only has to let the next stage resume on another machine, so it leaves out what that
machine rebuilds bit for bit, and stores the optimizer moments at half width:

- the frozen stem's weights (``stem.*``): the next run builds the stem from the same published
  weights; a SHA-256 of them is kept and checked, so a kept stage never resumes over another stem;
- AdamW's ``exp_avg`` / ``exp_avg_sq`` in bfloat16 (float32's range, so small second moments do not
  underflow as they would in float16; 8 bits of mantissa). ``Optimizer.load_state_dict`` casts them
  back to the parameters' float32. Resuming from the kept file therefore continues the run with
  moments rounded to a relative 2**-9; the resumed weights drift off an uninterrupted run's by a
  small fraction of the learning rate (measured 3.7e-5 after two steps at lr 1e-3;
  tests/test_stem.py bounds it at lr / 10). The model's own weights stay float32 and exact.

For ``tiny_disk`` this takes the kept file from 36.5 MB (the full ``last.pt``) to about 21 MB.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from .. import io as hio
from ..model.stem import FROZEN_PREFIX, restore_frozen, state_digest

MOMENTS = ("exp_avg", "exp_avg_sq")


def _frozen(model_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v for k, v in model_state.items() if k.startswith(FROZEN_PREFIX)}


def keep_stage(last: Path, keep: Path) -> Path:
    """Write the compact copy of the checkpoint ``last`` to ``keep`` (atomic)."""
    payload = torch.load(last, map_location="cpu", weights_only=True)
    frozen = _frozen(payload["model"])
    payload["model"] = {k: v for k, v in payload["model"].items() if k not in frozen}
    for state in payload["train_state"]["optimizer"]["state"].values():
        for k in MOMENTS:
            if k in state and state[k].is_floating_point():
                state[k] = state[k].to(torch.bfloat16)
    payload["campaign"] = {"frozen_prefix": FROZEN_PREFIX, "frozen_sha256": state_digest(frozen) if frozen else None,
                           "moments": "bfloat16"}
    keep.parent.mkdir(parents=True, exist_ok=True)
    with hio.atomic_path(keep) as tmp:
        torch.save(payload, tmp)
    return keep


def load_stage(path: Path, net: nn.Module) -> dict[str, Any]:
    """Read a checkpoint to resume from: a full ``last.pt`` as it is, a kept stage with the frozen
    weights it left out filled in from ``net`` (which must hold the same ones)."""
    payload = torch.load(path, map_location="cpu", weights_only=True)
    try:
        payload["model"] = restore_frozen(payload["model"], payload.get("campaign"), _frozen(net.state_dict()))
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    return payload
