"""The matching loop of a run: the matcher over this rank's pairs, raw results into its journal."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import io as hio
from ..progress import progress
from .base import DenseMatchingError, Pair
from .images import PairDataset, worker_init
from .recovery import Crash


def to_numpy(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().float().cpu().numpy()
    return np.asarray(x, dtype=np.float32)


def match_pairs(call: Callable, pairs: list[Pair], image_dir: Path, preprocessing: dict,
                 fixed: set[str], journal: hio.PairJournal, device: torch.device,
                 num_workers: int, crash: Crash, pass_names: bool, min_pairs_for_workers: int) -> float:
    """Run the matcher over ``pairs`` and journal the raw results; returns forward seconds."""
    dataset = PairDataset(image_dir, pairs, preprocessing)
    # workers pay for their start-up (a fresh interpreter each, about 2-4 s) on longer runs only
    workers = min(num_workers, len(pairs)) if len(pairs) >= min_pairs_for_workers else 0
    # "spawn", not fork: a forked worker inherits OpenCV's (and OpenMP's) thread-pool state
    # without its threads, and its first cv2 call can hang forever once the parent has used that
    # pool (SIFT, retrieval, resizing before matching). A spawned worker starts clean.
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=None, shuffle=False, num_workers=workers,
        pin_memory=device.type == "cuda", prefetch_factor=2 if workers else None,
        multiprocessing_context="spawn" if workers else None,
        worker_init_fn=worker_init if workers else None, persistent_workers=False)
    forward = 0.0
    for item in progress(loader, total=len(pairs), unit="pair", smoothing=0.1, desc="dense matching"):
        name0, name1 = pairs[item["index"]]
        image0 = item["image0"].to(device, non_blocking=True)
        image1 = item["image1"].to(device, non_blocking=True)
        scale0, scale1 = np.asarray(item["scale0"]), np.asarray(item["scale1"])
        flip = name0 in fixed  # hloc: refine the side whose keypoints are not fixed yet
        t0 = time.perf_counter()
        if flip:
            data = {"image0": image1, "image1": image0}
            if pass_names:
                data.update(name0=name1, name1=name0, scale0=scale1, scale1=scale0)
            pred = call(data)
            pred = {**pred, "keypoints0": pred["keypoints1"], "keypoints1": pred["keypoints0"]}
        else:
            data = {"image0": image0, "image1": image1}
            if pass_names:
                data.update(name0=name0, name1=name1, scale0=scale0, scale1=scale1)
            pred = call(data)
        kpts0 = to_numpy(pred["keypoints0"]).reshape(-1, 2)
        kpts1 = to_numpy(pred["keypoints1"]).reshape(-1, 2)
        scores = to_numpy(pred["scores"]).reshape(-1)
        forward += time.perf_counter() - t0
        if not (len(kpts0) == len(kpts1) == len(scores)):
            raise DenseMatchingError(f"matcher returned inconsistent lengths for {(name0, name1)}")
        kpts0 = ((kpts0 + 0.5) * scale0.astype(np.float32) - 0.5).astype(np.float32)
        kpts1 = ((kpts1 + 0.5) * scale1.astype(np.float32) - 0.5).astype(np.float32)
        journal.append(name0, name1, {"keypoints0": kpts0, "keypoints1": kpts1,
                                      "scores": scores.astype(np.float32)},
                       scale0=scale0.tolist(), scale1=scale1.tolist(), flipped=flip)
        crash.pair_done()
    return forward
