"""The training loop: one entry point for a single process or ``torchrun --nproc_per_node=N``.

- DDP (gloo on CPU, nccl on CUDA; SyncBatchNorm on multi-GPU) when ``WORLD_SIZE`` > 1.
- AdamW, lr = ``optim.lr * total_batch / optim.reference_batch`` (4e-4 for a total batch of 4),
  linear warm-up from ``warmup_start * lr``, then constant / multi-step / cosine; gradient-norm
  clipping; AMP (bf16, or fp16 with a GradScaler) on CUDA.
- Checkpoints every ``train.ckpt_every`` steps and at exit (end, SIGTERM, Ctrl-C, time limit) in
  ``output_dir/last.pt``, written with the model module's ``save_checkpoint`` (so ``build_model(
  weights=...)`` loads them) and holding everything needed to resume exactly: optimizer, scheduler,
  grad scaler, step, epoch and position in the epoch (sampler state), and the torch / numpy / python
  RNG states of every rank -- all as tensors, lists and numbers, readable with
  ``torch.load(weights_only=True)``. Finished runs also write ``final.pt`` (model only).
- tqdm progress, ``log.csv`` (per ``log_every`` steps, means over the window), ``val.csv``
  (MMA@1/3/5 px on a fixed held-in homography set), ``curves.png``.

Per step (docs/data_contract.md): ``compute_supervision_coarse`` -> ``model(data)`` (train mode) ->
``compute_supervision_fine`` -> ``SGFormerLoss``.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import random
import signal
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader

from .. import distributed
from ..model.stem import state_digest
from . import campaign, supervision
from .config import load_config
from .stem_cache import TrainStemCache
from .data import BalancedSampler, HomographyPairs, build_train_set, collate_pairs
from .distill import DenseDistillation
from .losses import SGFormerLoss

logger = logging.getLogger(__name__)

LOG_FIELDS = ["step", "epoch", "lr", "loss", "loss_c", "loss_f", "loss_d", "n_gt", "n_pred", "grad_norm",
              "sec_per_step"]
VAL_FIELDS = ["step", "mma@1", "mma@3", "mma@5", "matches"]
_STAT_KEYS = ["loss", "loss_c", "loss_f", "loss_d", "n_gt", "n_pred", "grad_norm"]


# ---------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------
class StopRequest:
    """SIGTERM / SIGINT handler: the first signal asks for a clean stop after the current step
    (checkpoint included); a second Ctrl-C raises KeyboardInterrupt."""

    def __init__(self) -> None:
        self.reason: str | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        name = signal.Signals(signum).name
        if self.reason is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.reason = name
        logger.warning("%s received: stopping after this step (a checkpoint will be written)", name)

    def install(self) -> None:
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                self._previous[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread
                pass

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def get_rng_state() -> dict[str, Any]:
    """torch / cuda / numpy / python RNG states as tensors, lists and numbers (weights_only-safe)."""
    _, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "gauss": float(gauss)},
        "python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def param_digest(model: nn.Module) -> str:
    """SHA-256 of all parameters (bitwise identity check across DDP ranks). Buffers are left out:
    DDP broadcasts rank 0's BatchNorm statistics before each forward, so after the last step every
    rank holds the running statistics of its own batch (rank 0's are the ones saved)."""
    return state_digest(dict(model.named_parameters()))


def to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def lr_factor(step: int, o: Mapping[str, Any], warmup: int, steps_per_epoch: int, max_steps: int) -> float:
    """Learning-rate multiplier at ``step``: linear warm-up, then the decay schedule."""
    w = 1.0
    if warmup > 0 and step < warmup:
        w = o["warmup_start"] + (1.0 - o["warmup_start"]) * step / warmup
    kind = o["schedule"]
    if kind == "constant":
        d = 1.0
    elif kind == "multistep":
        d = o["gamma"] ** sum(step >= m * steps_per_epoch for m in o["milestones_epochs"])
    elif kind == "cosine":
        t = min(max(step - warmup, 0) / max(max_steps - warmup, 1), 1.0)
        d = o["min_lr_factor"] + (1 - o["min_lr_factor"]) * 0.5 * (1 + math.cos(math.pi * t))
    else:
        raise ValueError(f"Unknown schedule {kind!r} (constant | multistep | cosine)")
    return w * d


def default_model_factory(model_cfg: Mapping[str, Any], init_weights: str | None) -> nn.Module:
    """``build_model(preset, **overrides)`` or, with ``init_weights``, from that checkpoint;
    ``model.arch: kornia_loftr`` builds the LoFTR baseline instead (:mod:`.loftr_baseline`)."""
    from ..model import PRESETS, build_model, load_checkpoint, stem_model_from

    if model_cfg.get("arch", "sgformer") != "sgformer":
        from .loftr_baseline import ARCH, build_loftr

        if model_cfg["arch"] != ARCH:
            raise ValueError(f"Unknown model.arch {model_cfg['arch']!r}: 'sgformer' or {ARCH!r}")
        return build_loftr(model_cfg, init_weights)
    conf = dict(model_cfg)
    conf.pop("arch", None)
    preset = conf.pop("preset", None)
    if init_weights:
        if preset and PRESETS[preset].get("stem") and not load_checkpoint(init_weights)[1].get("stem"):
            return stem_model_from(init_weights, preset, **conf)  # SGFormer's parts from a stemless model
        return build_model(preset=preset, weights=init_weights, **conf)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="SGFormer built with random weights")
        return build_model(preset=preset or "outdoor", **conf)


def _save_checkpoint(path: Path, model: nn.Module, **extra: Any) -> Path:
    from ..model import save_checkpoint

    return save_checkpoint(path, model, **extra)


# ---------------------------------------------------------------------------------------------
# the trainer
# ---------------------------------------------------------------------------------------------
@dataclass
class TrainResult:
    """What :func:`train` returns (on every rank)."""

    step: int
    epoch: int
    stop_reason: str
    output_dir: Path
    last_checkpoint: Path | None
    final_checkpoint: Path | None
    model: nn.Module
    history: list[dict[str, float]]  # this run's log rows (rank 0; empty elsewhere)


class Trainer:
    """Builds everything from a config dict (see :mod:`.config`) and runs :meth:`fit`."""

    def __init__(self, cfg: Mapping[str, Any],
                 model_factory: Callable[[Mapping[str, Any], str | None], nn.Module] | None = None,
                 callbacks: Sequence[Callable[["Trainer", dict[str, float]], None]] = ()):
        self.cfg = json.loads(json.dumps(load_config(cfg), default=str))  # plain, weights_only-safe
        c = self.cfg
        self.callbacks = list(callbacks)
        self.dist = distributed.setup(c["device"], c["train"]["ddp_timeout_min"])
        d = self.dist
        self.device = d.device
        self._threads_before = torch.get_num_threads()
        if c["num_threads"]:
            torch.set_num_threads(int(c["num_threads"]))
        elif d.enabled and d.device.type == "cpu":
            torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(os.environ.get("LOCAL_WORLD_SIZE", d.world_size))))
        self.out = Path(c["output_dir"])
        if d.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
        seed_everything(int(c["seed"]) + d.rank)

        # data (rank 0 first: it may render scenes once)
        dc = c["data"]
        for entry in dc["train"]:  # rendered scenes default to a folder of the run
            if entry.get("type") == "rendered" and not entry.get("dir"):
                entry["dir"] = str(self.out / "rendered")
        if d.enabled and not d.is_main:
            dist.barrier()
        self.dataset, counts = build_train_set(dc["train"], dc["n_samples_per_subset"], dc["min_subset_pairs"])
        if d.enabled and d.is_main:
            dist.barrier()
        self.batch_size = int(dc["batch_size"])
        self.sampler = BalancedSampler(self.dataset.subset_sizes, counts, seed=int(c["seed"]),
                                       replacement=dc["replacement"], repeat=dc["repeat"],
                                       rank=d.rank, world_size=d.world_size)
        self.loader_generator = torch.Generator()
        self.loader = DataLoader(self.dataset, batch_size=self.batch_size, sampler=self.sampler,
                                 num_workers=int(dc["num_workers"]), collate_fn=collate_pairs,
                                 drop_last=True, generator=self.loader_generator,
                                 pin_memory=self.device.type == "cuda",
                                 persistent_workers=False)
        self.steps_per_epoch = len(self.sampler) // self.batch_size
        if self.steps_per_epoch == 0:
            raise ValueError("An epoch has fewer samples than one batch")

        # model, loss, optimizer
        factory = model_factory or default_model_factory
        net = factory(c["model"], c["init_weights"]).to(self.device)
        net.train()
        self.net = net
        self.model_conf = dict(net.conf)
        if d.enabled and self.device.type == "cuda" and c["train"]["sync_bn"]:
            net = nn.SyncBatchNorm.convert_sync_batchnorm(net)
            self.net = net
        self.model: nn.Module = net
        if d.enabled:
            self.model = nn.parallel.DistributedDataParallel(
                net, device_ids=None, find_unused_parameters=c["train"]["find_unused_parameters"])
        self.loss_fn = SGFormerLoss(c["loss"])
        self.distill_weight = float(c["distill"]["weight"])
        self.distill = None
        if self.distill_weight > 0:  # its head trains with the network, outside the matcher's weights
            self.distill = DenseDistillation(int(self.model_conf["d_coarse"]), c["distill"]["teacher"]).to(self.device)
        o = c["optim"]
        self.total_batch = self.batch_size * d.world_size
        self.lr = float(o["lr"]) * self.total_batch / float(o["reference_batch"])
        # a frozen stem stays out; learnt log-scales (stem fusion) take no weight decay toward 1
        named = [(n, p) for n, p in net.named_parameters() if p.requires_grad]
        params = [p for n, p in named if ".log_" not in n]
        params += list(self.distill.head.parameters()) if self.distill else []
        groups = [{"params": params}, {"params": [p for n, p in named if ".log_" in n], "weight_decay": 0.0}]
        self.optimizer = torch.optim.AdamW([g for g in groups if g["params"]], lr=self.lr,
                                           betas=tuple(o["betas"]), weight_decay=float(o["weight_decay"]))
        self.stem_cache = None
        if getattr(net, "stem", None) is not None and c["train"]["stem_cache"]:
            folder = c["train"]["stem_cache"]
            self.stem_cache = TrainStemCache(net, self.out / "stem_cache" if folder is True else folder)
        t = c["train"]
        limits = [int(t["max_steps"])] if t["max_steps"] else []
        if t["epochs"]:
            limits.append(int(math.ceil(float(t["epochs"]) * self.steps_per_epoch)))
        if not limits:
            raise ValueError("Set train.max_steps or train.epochs")
        self.max_steps = min(limits)
        self.warmup = int(o["warmup_steps"]) if o["warmup_steps"] is not None else \
            int(round(float(o["warmup_epochs"]) * self.steps_per_epoch))
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: lr_factor(s, o, self.warmup, self.steps_per_epoch, self.max_steps))
        self.amp_dtype = self._amp_dtype(o["amp"])
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp_dtype == torch.float16)

        self.step = 0
        self.epoch = 0
        self.epoch_batches = 0
        self.window: dict[str, float] = {}
        self.history: list[dict[str, float]] = []
        self.val_samples = self._build_val(c["val"]) if d.is_main else []
        self.stop = StopRequest()
        self._resume(t["resume"])
        logger.info("Training: %d process(es) x batch %d, lr %.3g, %d steps/epoch, %d steps (warm-up %d), "
                    "%d parameters, device %s, AMP %s", d.world_size, self.batch_size, self.lr,
                    self.steps_per_epoch, self.max_steps, self.warmup,
                    sum(p.numel() for p in net.parameters()), self.device, self.amp_dtype)

    # -- setup helpers ---------------------------------------------------------------------------
    def _amp_dtype(self, amp: str) -> torch.dtype | None:
        if self.device.type != "cuda" or amp in ("off", False, None):
            return None
        if amp == "auto":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return {"bf16": torch.bfloat16, "fp16": torch.float16}[amp]

    def _build_val(self, vc: Mapping[str, Any] | None) -> list[dict[str, Any]]:
        if not vc:
            return []
        vc = dict(vc)
        n, seed = int(vc.pop("num_pairs", 16)), int(vc.pop("seed", 1234))
        ds = HomographyPairs(vc.pop("images"), **vc)
        return [collate_pairs([ds.get(k % len(ds), seed + k)]) for k in range(n)]

    def _resume(self, resume: str | None) -> None:
        if not resume:
            return
        path = self.out / "last.pt" if resume == "auto" else Path(resume)
        kept = self.cfg["train"]["campaign"]
        if resume == "auto" and not path.is_file() and kept and Path(kept).is_file():
            path = Path(kept)  # a new machine: the campaign goes on from its kept stage
        if not path.is_file():
            if resume != "auto":
                raise FileNotFoundError(f"Cannot resume: {path} not found")
            return
        payload = campaign.load_stage(path, self.net)
        if "train_state" not in payload:
            raise ValueError(f"{path} has no training state (a model-only checkpoint?)")
        self.net.load_state_dict(payload["model"])
        ts = payload["train_state"]
        if self.distill is not None and ts.get("distill_head"):
            self.distill.head.load_state_dict(ts["distill_head"])
        self.optimizer.load_state_dict(ts["optimizer"])
        self.scheduler.load_state_dict(ts["scheduler"])
        if ts.get("scaler"):
            self.scaler.load_state_dict(ts["scaler"])
        self.step, self.epoch, self.epoch_batches = int(ts["step"]), int(ts["epoch"]), int(ts["epoch_batches"])
        self.window = dict(ts.get("window", {}))
        if int(ts["world_size"]) != self.dist.world_size:
            logger.warning("Resuming with %d processes instead of %d: the data order and the RNG "
                           "streams differ from an uninterrupted run", self.dist.world_size, ts["world_size"])
        if self.dist.rank < len(ts["rng"]):
            set_rng_state(ts["rng"][self.dist.rank])
        if self.dist.is_main:
            for name in ("log.csv", "val.csv"):
                self._truncate_csv(self.out / name, self.step)
        logger.info("Resumed from %s at step %d (epoch %d, batch %d)", path, self.step, self.epoch,
                    self.epoch_batches)

    @staticmethod
    def _truncate_csv(path: Path, step: int) -> None:
        """Drop rows logged after ``step`` (written after the checkpoint we resume from)."""
        if not path.is_file():
            return
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
            fields = rows[0].keys() if rows else None
        if fields is None:
            return
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(fields))
            w.writeheader()
            w.writerows(r for r in rows if int(r["step"]) <= step)

    # -- one step ------------------------------------------------------------------------------
    def train_step(self, batch: Mapping[str, Any]) -> dict[str, float]:
        """Supervision, forward, loss, backward, clip, optimizer + scheduler step."""
        data = to_device(batch, self.device)
        if self.stem_cache is not None:
            self.stem_cache.fill(data)
        with torch.no_grad():
            supervision.compute_supervision_coarse(data, self.model_conf, **self.cfg["supervision"])
        with torch.autocast(self.device.type, dtype=self.amp_dtype or torch.float32,
                            enabled=self.amp_dtype is not None):
            self.model(data)
        supervision.compute_supervision_fine(data, self.model_conf)
        losses = self.loss_fn(data)
        loss_d = self.distill(data) if self.distill is not None else torch.zeros(())
        total = losses["loss"] + self.distill_weight * loss_d
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(total).backward()
        self.scaler.unscale_(self.optimizer)
        clip = self.cfg["optim"]["grad_clip"]
        params = [p for group in self.optimizer.param_groups for p in group["params"] if p.grad is not None]
        grad_norm = torch.nn.utils.clip_grad_norm_(params, float(clip) if clip else float("inf"))
        if torch.isfinite(grad_norm) or self.scaler.is_enabled():
            self.scaler.step(self.optimizer)  # GradScaler skips non-finite steps itself
        else:  # grads are all-reduced, so every rank skips this step alike
            logger.warning("Non-finite gradient at step %d: update skipped", self.step)
        self.scaler.update()
        self.scheduler.step()
        n_gt = float(data["conf_matrix_gt"].sum())
        return {"loss": float(total.detach()), "loss_c": float(losses["loss_c"]),
                "loss_f": float(losses["loss_f"]), "loss_d": float(loss_d.detach()), "n_gt": n_gt,
                "n_pred": float((~data["gt_mask"]).sum()) if "gt_mask" in data else 0.0,
                "grad_norm": float(grad_norm)}

    def _reduce(self, stats: dict[str, float], stop: bool) -> tuple[dict[str, float], bool]:
        """Average the stats over ranks and agree on stopping (one all-reduce)."""
        if not self.dist.enabled:
            return stats, stop
        t = torch.tensor([stats[k] for k in _STAT_KEYS] + [float(stop)], dtype=torch.float64,
                         device=self.device if self.device.type == "cuda" else "cpu")
        flags = t[-1:].clone()
        dist.all_reduce(t)
        dist.all_reduce(flags, op=dist.ReduceOp.MAX)
        vals = (t[:-1] / self.dist.world_size).tolist()
        return dict(zip(_STAT_KEYS, vals)), bool(flags.item() > 0)

    # -- validation ----------------------------------------------------------------------------
    @torch.no_grad()
    def validate(self) -> dict[str, float] | None:
        """MMA@1/3/5 px and the mean match count on the fixed homography set (rank 0)."""
        if not self.val_samples:
            return None
        from ..metrics import homography_errors, mean_matching_accuracy

        net = self.net
        net.eval()
        errors, matches = [], 0.0
        try:
            for s in self.val_samples:
                pred = net({"image0": s["image0"].to(self.device), "image1": s["image1"].to(self.device)})
                k0, k1 = pred["keypoints0"].float().cpu().numpy(), pred["keypoints1"].float().cpu().numpy()
                errors.append(homography_errors(k0, k1, s["H_0to1"][0].double().numpy()))
                matches += len(k0)
        finally:
            net.train()
        mma = mean_matching_accuracy(errors, (1, 3, 5))
        return {"step": self.step, "mma@1": float(mma[0]), "mma@3": float(mma[1]), "mma@5": float(mma[2]),
                "matches": matches / len(self.val_samples)}

    # -- outputs -------------------------------------------------------------------------------
    def _append_csv(self, name: str, fields: Sequence[str], row: Mapping[str, Any]) -> None:
        path = self.out / name
        new = not path.is_file()
        if not new:  # a run resumed by a version with other fields keeps its file's columns
            with open(path, newline="") as f:
                fields = next(csv.reader(f), None) or list(fields)
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(fields))
            if new:
                w.writeheader()
            w.writerow({k: row.get(k, "") for k in fields})

    def plot(self) -> Path | None:
        """curves.png from log.csv and val.csv (whole history, resumed runs included)."""
        from .plot import plot_curves

        return plot_curves(self.out)

    def train_state(self) -> dict[str, Any]:
        rng = get_rng_state()
        if self.dist.enabled:
            states: list[Any] = [None] * self.dist.world_size
            dist.all_gather_object(states, rng)
            rng_all = states
        else:
            rng_all = [rng]
        return {
            "step": self.step, "epoch": self.epoch, "epoch_batches": self.epoch_batches,
            "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else {},
            "rng": rng_all, "world_size": self.dist.world_size, "window": dict(self.window),
            "config": self.cfg, "format": 1,
            "distill_head": self.distill.head.state_dict() if self.distill is not None else {},
        }

    def save(self, name: str = "last.pt") -> Path | None:
        """Collective on all ranks; rank 0 writes ``output_dir/name`` (atomic)."""
        state = self.train_state()
        if self.dist.enabled:
            digests: list[Any] = [None] * self.dist.world_size
            dist.all_gather_object(digests, param_digest(self.net))
            state["param_digests"] = digests
            if len(set(digests)) > 1:
                logger.error("DDP ranks hold different parameters at step %d", self.step)
        if not self.dist.is_main:
            return None
        path = _save_checkpoint(self.out / name, self.net, train_state=state)
        if self.cfg["train"]["keep_checkpoints"] and name == "last.pt":
            _save_checkpoint(self.out / f"step_{self.step:07d}.pt", self.net, train_state=state)
        logger.info("Checkpoint %s (step %d)", path, self.step)
        return path

    # -- loop ----------------------------------------------------------------------------------
    def _log(self, stats: dict[str, float], seconds: float) -> None:
        w = self.window
        for k in _STAT_KEYS:
            w[k] = w.get(k, 0.0) + stats[k]
        w["n"] = w.get("n", 0.0) + 1
        w["seconds"] = w.get("seconds", 0.0) + seconds
        t = self.cfg["train"]
        if self.step % int(t["log_every"]) and self.step != self.max_steps:
            return
        n = w["n"]
        row = {"step": self.step, "epoch": self.epoch, "lr": self.optimizer.param_groups[0]["lr"],
               **{k: w[k] / n for k in _STAT_KEYS}, "sec_per_step": w["seconds"] / n}
        self.window = {}
        if self.dist.is_main:
            self._append_csv("log.csv", LOG_FIELDS, row)
            self.history.append(row)

    def _batches(self):
        """The rest of this epoch's batches; ends early (``_loader_broken``) if a stop signal
        killed the loader workers (Ctrl-C reaches the whole process group)."""
        self._loader_broken = False
        iterator = iter(self.loader)
        while True:
            try:
                batch = next(iterator)
            except StopIteration:
                return
            except Exception:
                if self.stop.reason:
                    self._loader_broken = True
                    return
                raise
            yield batch

    def fit(self) -> TrainResult:
        """Train until ``max_steps`` / ``epochs``, a signal or ``max_minutes``; always checkpoints."""
        t = self.cfg["train"]
        d = self.dist
        every = {k: int(t[k]) for k in ("val_every", "ckpt_every", "plot_every")}
        self.stop.install()
        start_time = time.time()
        max_seconds = float(t["max_minutes"]) * 60 if t["max_minutes"] else None
        reason = "finished" if self.step >= self.max_steps else ""
        # stages end on multiples of stage_steps (1,000, 2,000, ...), so that a recipe and its
        # control are compared at the same steps however often a stage was interrupted and resumed
        stage_end = (self.step // int(t["stage_steps"]) + 1) * int(t["stage_steps"]) if t["stage_steps"] else None
        bar = None
        in_update = False
        try:
            from ..progress import progress

            bar = progress(total=self.max_steps, initial=self.step, disable=not (t["progress"] and d.is_main),
                           dynamic_ncols=True, desc="train", unit="step")
            while not reason:
                self.sampler.set_epoch(self.epoch, start=self.epoch_batches * self.batch_size)
                self.loader_generator.manual_seed(int(self.cfg["seed"]) * 1000 + self.epoch)
                tic = time.time()
                for batch in self._batches():
                    in_update = True
                    stats = self.train_step(batch)
                    self.step += 1
                    self.epoch_batches += 1
                    in_update = False
                    timed_out = max_seconds is not None and time.time() - start_time > max_seconds
                    stats, stop = self._reduce(stats, bool(self.stop.reason) or timed_out)
                    self._log(stats, time.time() - tic)
                    bar.update(1)
                    bar.set_postfix(loss=f"{stats['loss']:.3f}", lr=f"{self.optimizer.param_groups[0]['lr']:.2e}")
                    for cb in self.callbacks:
                        cb(self, stats)
                    if self.step % every["val_every"] == 0:
                        if d.is_main:
                            self._run_val()
                        if d.enabled:
                            dist.barrier()  # the others wait for rank 0's validation
                    if self.step % every["ckpt_every"] == 0 and self.step < self.max_steps:
                        self.save()
                    if self.step % every["plot_every"] == 0 and d.is_main:
                        self.plot()
                    if self.step >= self.max_steps:
                        reason = "finished"
                    elif stage_end is not None and self.step >= stage_end:
                        reason = "stage end"  # the schedule goes on in the next stage
                    elif stop:
                        reason = self.stop.reason or ("time limit" if timed_out else "stop on another rank")
                    if reason:
                        break
                    tic = time.time()
                else:
                    if self._loader_broken:
                        reason = self.stop.reason or "interrupted"
                    else:
                        self.epoch += 1
                        self.epoch_batches = 0
        except BaseException:
            if not d.enabled and not in_update and self.step > 0:
                logger.exception("Training failed at step %d; saving a checkpoint before re-raising", self.step)
                self.save()
            raise
        finally:
            if bar is not None:
                bar.close()
            self.stop.restore()
        last = self.save()
        final = None
        if t["campaign"] and d.is_main and last is not None:  # the stage kept for any later machine
            keep = campaign.keep_stage(last, Path(t["campaign"]))
            logger.info("Campaign checkpoint kept: %s (step %d, %.1f MB)", keep, self.step, keep.stat().st_size / 1e6)
        if reason in ("finished", "time limit", "stage end") and d.is_main:  # planned ends
            if self.val_samples and self.step % every["val_every"]:
                self._run_val()
            final = _save_checkpoint(self.out / "final.pt", self.net,
                                     train_summary={"step": self.step, "config": self.cfg})
        if d.is_main:
            self.plot()
        if d.enabled:  # leave together: a rank tearing its process group down while rank 0 still
            dist.barrier()  # writes final.pt was seen to abort ("terminate called ...") at exit
        logger.info("Stopped (%s) at step %d, epoch %d", reason, self.step, self.epoch)
        return TrainResult(self.step, self.epoch, reason, self.out, last, final, self.net, self.history)

    def _run_val(self) -> None:
        res = self.validate()
        if res is None:
            return
        self._append_csv("val.csv", VAL_FIELDS, res)
        logger.info("val step %d: MMA@1/3/5 %.3f/%.3f/%.3f, %.0f matches/pair", self.step,
                    res["mma@1"], res["mma@3"], res["mma@5"], res["matches"])

    def close(self) -> None:
        """Leave the process as found: process group, torch thread count."""
        self.dist.close()
        torch.set_num_threads(self._threads_before)


def train(cfg: Mapping[str, Any] | str | Path, overrides: Sequence[str] = (),
          model_factory: Callable[[Mapping[str, Any], str | None], nn.Module] | None = None,
          callbacks: Sequence[Callable[[Trainer, dict[str, float]], None]] = ()) -> TrainResult:
    """Run a training recipe (a config dict, a YAML path or a shipped recipe name)."""
    trainer = Trainer(load_config(cfg, overrides), model_factory, callbacks)
    try:
        return trainer.fit()
    finally:
        trainer.close()
