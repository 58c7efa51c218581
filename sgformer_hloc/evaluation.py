"""The harness of the evaluation jobs (hpatches, megadepth, divergence).

- :func:`parse_methods`: ``SPEC[,SPEC...]`` with ``SPEC = NAME[@PRESET][:WEIGHTS]`` (the
  :func:`sgformer_hloc.matchers.load` specs) -> :class:`Method` (label, weights path and sha256).
- :class:`PairCache`: per method and per pair results, one append-only
  :class:`sgformer_hloc.io.PairJournal` per (method, settings) under ``<outputs>/cache/<job>/``; a
  record is complete once its checksum is on disk (a killed run loses at most the pair it was
  writing), and a run lock keeps two runs from writing the same file. The file name carries a hash
  of everything the results depend on (spec, weights sha256, job settings, dataset), so a rerun
  recomputes nothing and an added method computes only itself.
- :func:`run_method`: compute the pairs missing from a method's cache (tqdm), then read them all.
- :func:`write_results` (results.json with conf, weights sha256 and version), :func:`markdown_table`
  and :func:`fmt` (results.md).

Moved here from ``pipelines/_common.py``; its other parts went to their own homes: the dataset
readers to :mod:`sgformer_hloc.datasets`, ``DatasetError`` to :mod:`sgformer_hloc.errors`, the CLI
helpers to :mod:`sgformer_hloc.jobs`, ``compose_figures`` and ``correctness_colors`` to
:mod:`sgformer_hloc.viz`, ``jsonable``, ``finite_or_none`` and ``write_text_atomic`` to
:mod:`sgformer_hloc.io`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
from tqdm import tqdm

from . import __version__
from . import io as hio
from . import matchers
from .model import resolve_weights
from .progress import progress

logger = logging.getLogger(__name__)

CACHE_FORMAT = 1
# Sides of the resized images are floored to the network's multiple: SGFormer pads internally to
# 16 (its total stride), kornia LoFTR needs 8; SIFT takes immatch's default of 8.
DFACTOR = {"sgformer": 16, "loftr": 8, "sift": 8}


# =============================================================================================
# Methods
# =============================================================================================
@dataclass
class Method:
    """A matcher spec resolved: name, preset, weights path and their sha256 (the cache identity)."""

    spec: str
    name: str
    preset: str | None
    weights: str | None  # absolute path, None for random presets and sift
    weights_sha256: str | None

    @property
    def label(self) -> str:
        return self.spec

    @property
    def short_label(self) -> str:
        """For figure titles: the weights file's name instead of its path."""
        head, _, weights = self.spec.partition(":")
        return f"{head}:{Path(weights).name}" if weights else self.spec

    @property
    def dfactor(self) -> int:
        return DFACTOR.get(self.name, 8)

    def info(self) -> dict:
        return {"spec": self.spec, "name": self.name, "preset": self.preset, "weights": self.weights,
                "weights_sha256": self.weights_sha256,
                "random_init": self.name in ("sgformer",) and self.weights is None}


def parse_methods(text: str | Sequence[str]) -> list[Method]:
    """``"sgformer,sift"`` (or a list of specs) -> methods; unknown names, missing weights and the
    missing demo checkpoint raise :class:`sgformer_hloc.matchers.MatcherError` before any work."""
    specs = [s.strip() for s in (text.split(",") if isinstance(text, str) else text) if s.strip()]
    if not specs:
        raise matchers.MatcherError("no method given (--methods SPEC[,SPEC...], e.g. sgformer,sift)")
    methods, seen = [], set()
    for spec in specs:
        if spec in seen:
            continue
        seen.add(spec)
        name, preset, weights = matchers.parse_spec(spec)
        matchers.spec_overrides(spec)
        if name not in matchers.NAMES:
            raise matchers.MatcherError(f"Unknown matcher {spec!r}: expected {matchers.SPEC_HELP}")
        if name == "sgformer" and preset is not None and preset not in matchers.SGFORMER_PRESETS:
            raise matchers.MatcherError(f"Unknown SGFormer preset {preset!r} (choose from {matchers.SGFORMER_PRESETS})")
        if name == "sgformer" and weights is None and preset is None:
            if not matchers.DEMO_WEIGHTS.is_file():
                matchers.load(spec)  # raises the matcher module's explanation of the missing demo weights
            weights = str(matchers.DEMO_WEIGHTS)
        if name == "loftr" and not weights:
            raise matchers.MatcherError("'loftr' needs a weights file: use 'loftr:PATH'")
        if name in ("sift",) + matchers.BASELINES and (weights or preset):
            raise matchers.MatcherError(f"{name!r} takes no weights or preset: {spec!r}")
        sha = None
        if name in matchers.BASELINES:
            from sgformer_hloc import baselines

            try:
                sha = baselines.weights_sha256(name)  # the wheel's weights: part of the cache identity
            except baselines.BaselineUnavailable as err:
                raise matchers.MatcherError(str(err)) from None
        path = None
        if weights:
            path = resolve_weights(weights).expanduser().resolve()  # "v2": the shipped file
            if not path.is_file():
                raise matchers.MatcherError(f"{spec}: weights file not found: {path}")
        methods.append(Method(spec, name, preset, str(path) if path else None,
                              matchers.file_sha256(path) if path else sha))
    return methods


def legend_labels(methods: Sequence[Method]) -> dict[str, str]:
    """label -> short label for figure legends (full labels where short ones would collide)."""
    short = [m.short_label for m in methods]
    return {m.label: (s if short.count(s) == 1 else m.label) for m, s in zip(methods, short)}


def load_matcher(method: Method, resize_max: int | None = None, match_threshold: float | None = None,
                 device: str | None = None) -> matchers.Matcher:
    """Build a method's matcher. ``match_threshold`` applies to the learned matchers only (SIFT
    keeps its 0.8 ratio). Random-init presets are seeded (torch seed 0) so that their cached
    results stay reproducible."""
    import torch

    thr = match_threshold if method.name in ("sgformer", "loftr") else None
    spec = method.spec
    if method.weights and method.name in ("sgformer", "loftr"):
        spec = f"{method.spec.partition(':')[0]}:{method.weights}"  # flags kept, weights resolved
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return matchers.load(spec, resize_max=resize_max, match_threshold=thr, device=device)


def method_threshold(method: Method, match_threshold: float | None) -> float | None:
    """The threshold override that applies to a method (None for SIFT, which keeps its ratio), as
    it goes into the cache identity: changing it recomputes the learned matchers only."""
    return match_threshold if method.name in ("sgformer", "loftr") else None



# =============================================================================================
# Per-method, per-pair cache
# =============================================================================================
def _slug(text: str, limit: int = 40) -> str:
    return re.sub(r"[^A-Za-z0-9@._-]+", "_", text)[:limit].strip("_") or "method"


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


class PairCache:
    """Results of one method under one set of settings, keyed by pair ``(name0, name1)``.

    ``get(pair) -> (arrays, extra)``, ``put(pair, arrays, **extra)`` (JSON-able extras).
    """

    def __init__(self, cache_dir: str | Path, job: str, method: Method, settings: dict):
        self.identity = {"format": CACHE_FORMAT, "job": job, "method": method.spec, "name": method.name,
                         "preset": method.preset, "weights_sha256": method.weights_sha256, "settings": settings}
        self.path = Path(cache_dir) / job / f"{_slug(method.spec)}-{_digest(self.identity)[:12]}.journal"
        self._journal: hio.PairJournal | None = None
        self._lock: hio.RunLock | None = None

    def open(self) -> PairCache:
        self._lock = hio.RunLock(self.path).acquire()
        try:
            self._journal = hio.PairJournal(self.path, self.identity).open()
        except Exception:
            self._lock.release()
            raise
        return self

    def close(self) -> None:
        if self._journal is not None:
            self._journal.sync()
            self._journal.close()
            self._journal = None
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self) -> PairCache:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def __contains__(self, pair: tuple[str, str]) -> bool:
        return tuple(pair) in self._journal

    def __len__(self) -> int:
        return len(self._journal.index)

    def get(self, pair: tuple[str, str]) -> tuple[dict[str, np.ndarray], dict]:
        arrays, header = self._journal.read(*pair)
        extra = {k: v for k, v in header.items() if k not in ("name0", "name1", "arrays")}
        return arrays, extra

    def put(self, pair: tuple[str, str], arrays: dict[str, np.ndarray], **extra: Any) -> None:
        self._journal.append(pair[0], pair[1], arrays, **extra)


@dataclass
class MethodRun:
    """A method's records of every pair and how many were computed / read from its cache."""

    method: Method
    records: dict  # pair -> (arrays, extra)
    computed: int
    cached: int
    cache_path: Path


def run_method(method: Method, pairs: Sequence[tuple[str, str]], job: str, settings: dict, cache_dir: Path,
               compute: Callable[[matchers.Matcher, tuple[str, str]], tuple[dict, dict]],
               matcher_kwargs: dict | None = None) -> MethodRun:
    """Compute what a method's cache lacks, then read every pair's record.

    ``compute(matcher, pair) -> (arrays, extra)``; the matcher is only built when something is
    missing. Each computed pair is written to the cache before the next one starts.
    """
    cache = PairCache(cache_dir, job, method, settings)
    with cache:
        missing = [p for p in pairs if p not in cache]
        if missing:
            logger.info("%s: %d of %d pairs to compute (cache %s)", method.label, len(missing), len(pairs), cache.path)
            matcher = load_matcher(method, **(matcher_kwargs or {}))
            for pair in progress(missing, desc=f"{job} {method.label}", unit="pair"):
                start = time.perf_counter()
                arrays, extra = compute(matcher, pair)
                extra.setdefault("time_s", time.perf_counter() - start)
                extra.setdefault("match_threshold", matcher.match_threshold)
                cache.put(pair, arrays, **extra)
        else:
            logger.info("%s: all %d pairs cached (%s)", method.label, len(pairs), cache.path)
        records = {p: cache.get(p) for p in tqdm(pairs, desc=f"read {method.label}", unit="pair", leave=False)}
    return MethodRun(method, records, len(missing), len(pairs) - len(missing), cache.path)


def cache_counts(runs: Sequence[MethodRun]) -> dict[str, dict[str, int]]:
    """{method label: {"computed": n, "cached": n}}: what a run recomputed and what it reused."""
    return {r.method.label: {"computed": r.computed, "cached": r.cached} for r in runs}


def method_summary(run: MethodRun, **settings: Any) -> dict:
    """The per-method block of results.json."""
    thresholds = list({repr(e.get("match_threshold")): e.get("match_threshold") for _, e in run.records.values()}
                      .values())
    times = [e.get("time_s", float("nan")) for _, e in run.records.values()]
    return {**run.method.info(), **settings,
            "match_threshold": thresholds[0] if len(thresholds) == 1 else thresholds,
            "cache": str(run.cache_path), "computed_pairs": run.computed, "cached_pairs": run.cached,
            "mean_time_s": hio.finite_or_none(float(np.mean(times))) if times else None}


# =============================================================================================
# Outputs
# =============================================================================================
def write_results(outputs: Path, job: str, conf: dict, methods: list[dict], results: dict,
                  **extra: Any) -> Path:
    """``outputs/results.json``: job, version, conf, per-method info (weights sha256, cache,
    computed / cached pairs) and results. Non-finite numbers are written as null."""
    payload = {"job": job, "sgformer_hloc_version": __version__,
               "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "conf": conf, "methods": methods,
               "results": results, **extra}
    path = Path(outputs) / "results.json"
    hio.write_json_atomic(path, hio.jsonable(payload))
    return path


def markdown_table(headers: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """A GitHub markdown table (first column left-aligned, the others right-aligned)."""
    rows = [[str(c) for c in r] for r in rows]
    lines = ["| " + " | ".join(headers) + " |",
             "|" + "|".join([":---"] + ["---:"] * (len(headers) - 1)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def fmt(x: Any, digits: int = 3, scientific: bool = False) -> str:
    """Table cell: ``-`` for None / NaN, fixed or scientific notation."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, str):
        return x
    return f"{x:.{digits}e}" if scientific else f"{x:.{digits}f}"

