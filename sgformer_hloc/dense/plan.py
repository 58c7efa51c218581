"""Before a dense-matching run writes anything: its configuration checked and fingerprinted
(:class:`RunSpec`), then, under the run locks, what is stored, journaled and still to match
(:func:`plan_run`, with every image checked). A refused run leaves nothing behind."""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from .. import io as hio
from ..confs import MODEL_DEFAULTS, PREPROCESSING_DEFAULTS
from ..images import check_resize_max
from ..model import make_conf
from .base import DenseMatchingError, Matcher, Pair
from .images import check_images
from .model import resolved_preset, rotation_provenance, weights_id
from .recovery import (check_provenance, check_writable, h5_names, journal_files, recover,
                       work_dir)

logger = logging.getLogger(__name__)


def resolve_conf(conf: dict, max_error: float | None, cell_size: float | None) -> dict:
    """A deep copy of ``conf`` with the model and preprocessing defaults filled in and the
    overrides applied; a ValueError names the first bad value."""
    conf = copy.deepcopy(conf)
    conf["model"] = {**MODEL_DEFAULTS, **conf.get("model", {})}
    conf["preprocessing"] = {**PREPROCESSING_DEFAULTS, **conf.get("preprocessing", {})}
    if max_error is not None:
        conf["max_error"] = max_error
    if cell_size is not None:
        conf["cell_size"] = cell_size
    for key in ("output", "max_error", "cell_size"):
        if key not in conf:
            raise ValueError(f"conf lacks {key!r}: {conf}")
    if conf["max_error"] < 0:
        raise ValueError(f"max_error must be >= 0, got {conf['max_error']}")
    conf.setdefault("cell_keypoint", "mean")
    if conf["cell_keypoint"] not in ("mean", "center"):
        raise ValueError(f"cell_keypoint must be 'mean' (default) or 'center' (hloc's rule), got {conf['cell_keypoint']!r}")
    conf["preprocessing"]["resize_max"] = check_resize_max(conf["preprocessing"].get("resize_max"))
    return conf


def resolve_paths(conf: dict, pairs: Path, export_dir: Path | None, matches: Any, features: Any
                   ) -> tuple[Path, Path]:
    """hloc's rules: ``features`` is a Path (then ``matches`` must be given) or a name prefix."""
    if features is None:
        features = "feats_"
    if isinstance(features, Path):
        if matches is None:
            raise ValueError("Either provide both features and matches as Path or both as names.")
        return features, Path(matches)
    if export_dir is None:
        raise ValueError("Provide an export_dir if features and matches are not file paths: "
                         f"{features}, {matches}.")
    features_q = Path(export_dir, f"{features}{conf['output']}.h5")
    if matches is None:
        matches = Path(export_dir, f"{conf['output']}_{Path(pairs).stem}.h5")
    return features_q, Path(matches)




def normalize_refs(features_ref: Any) -> list[Path]:
    if features_ref is None:
        return []
    if isinstance(features_ref, (str, Path)):
        return [Path(features_ref)]
    if isinstance(features_ref, (list, tuple)):
        return [Path(p) for p in features_ref]
    raise TypeError(f"features_ref must be a Path or a list of Paths, not {type(features_ref)}")



@dataclasses.dataclass
class RunSpec:
    """A run's checked configuration, output paths and identity (compared with stored files and
    journals: a rerun with another conf or weights into the same files is refused)."""

    conf: dict
    features: Path
    matches: Path
    refs: list[Path]
    fingerprint: str
    journal_meta: dict
    weights_sha: str
    max_cells: int | None  # the model's coarse-cell limit (None: no limit, or a custom matcher)

    @classmethod
    def create(cls, conf: dict, pairs: Path, export_dir: Path | None, matches: Any, features: Any,
               features_ref: Any, max_error: float | None, cell_size: float | None,
               matcher: Matcher | None) -> RunSpec:
        conf = resolve_conf(conf, max_error, cell_size)
        features_q, matches_path = resolve_paths(conf, Path(pairs), export_dir, matches, features)
        refs = normalize_refs(features_ref)
        for path in refs:
            if not path.exists():
                raise FileNotFoundError(f"Reference feature file {path}.")
        max_cells = None
        if matcher is not None:
            model_prov = getattr(matcher, "provenance", None) or {
                "matcher": f"{type(matcher).__module__}.{type(matcher).__qualname__}"}
            weights_sha = "custom-matcher"
        else:
            weights_sha = weights_id(conf["model"]["weights"])
            model_prov = {k: conf["model"][k] for k in ("name", "preset", "match_threshold",
                                                        "max_num_matches")}
            model_prov["preset"] = resolved_preset(conf["model"])
            model_prov["weights_sha256"] = weights_sha
            model_prov.update(rotation_provenance(conf["model"]))
            arch = make_conf(model_prov["preset"] or "outdoor")
            if arch.get("oversize") != "downscale":
                max_cells = arch.get("max_coarse_tokens")
        fingerprint_obj = {"model": model_prov, "preprocessing": conf["preprocessing"],
                           "max_error": conf["max_error"], "cell_size": conf["cell_size"],
                           "cell_keypoint": conf["cell_keypoint"]}
        return cls(conf, features_q, matches_path, refs,
                   json.dumps(fingerprint_obj, sort_keys=True, default=str),
                   {"fingerprint": fingerprint_obj}, weights_sha, max_cells)


@dataclasses.dataclass
class Plan:
    """What rank 0 found in the files and journals, and what is to do (broadcast to every rank)."""

    pending: list[Pair]
    done: set[Pair]
    to_match: list[Pair]
    ref_names: dict[str, Path]
    existing_q: set[str]
    required: set[str]
    fixed: set[str]
    pairs_total: int
    pairs_from_journal: int


def _stored(run: RunSpec, all_pairs: list[Pair], version: str) -> tuple[set[str], set[Pair]]:
    """(images in the features file, listed pairs in the matches file); provenance checked."""
    existing_q: set[str] = set()
    done: set[Pair] = set()
    for path in (run.features, run.matches):
        if not path.exists():
            continue
        check_writable(path)
        with hio.open_h5(path, "r") as fd:
            check_provenance(path, fd, run.fingerprint, version)
            if path == run.matches:
                done = {p for p in all_pairs if hio.has_pair(fd, *p)}
            elif len(fd.keys()):
                existing_q = set(h5_names(fd))
    return existing_q, done


def _journaled(run: RunSpec, pending: list[Pair]) -> set[Pair]:
    """The pending pairs that the journals of an interrupted run already hold."""
    found: set[Pair] = set()
    for path in journal_files(work_dir(run.matches)) if pending else []:
        journal = hio.PairJournal(path, run.journal_meta)
        try:
            journal.open()  # checks the run's configuration, cuts a torn last record
        except hio.JournalError as err:
            raise DenseMatchingError(str(err)) from None
        found.update(p for p in pending if p in journal)
        journal.close()
    return found


def plan_run(stack: ExitStack, run: RunSpec, pairs: Path, image_dir: Path, overwrite: bool,
             num_workers: int, version: str) -> Plan:
    """Take the run locks, finish a half-done commit, read what is stored and journaled, check the
    images still to match (all bad ones in one error, sizes included). Writes nothing."""
    stack.enter_context(hio.RunLock(run.matches))
    if run.features.resolve() != run.matches.resolve():
        stack.enter_context(hio.RunLock(run.features))
    recover(run.matches, run.features)

    all_pairs = hio.unique_pairs(hio.parse_pairs(pairs))
    if not all_pairs:
        raise hio.PairsFileError(f"{pairs} lists no image pairs (only blank lines, comments or "
                                 "pairs of an image with itself): nothing to match.")
    hio.check_pair_keys(all_pairs)
    ref_names: dict[str, Path] = {}
    for path in run.refs:
        for name in hio.list_h5_names(path):
            ref_names.setdefault(name, path)
    existing_q, done = _stored(run, all_pairs, version)
    pending = list(all_pairs) if overwrite else [p for p in all_pairs if p not in done]
    images = {n for p in pending for n in p}
    required = images - set(ref_names)
    if not overwrite:
        required -= existing_q
    fixed = (set(ref_names) | existing_q) - required

    in_journal = _journaled(run, pending)
    to_match = [p for p in pending if p not in in_journal]
    if in_journal:
        logger.info("Resuming: %d of %d pairs are already matched in %s.", len(in_journal),
                    len(pending), work_dir(run.matches))
    if to_match:
        check_images(image_dir, {n for p in to_match for n in p}, max(1, num_workers),
                     preprocessing=run.conf["preprocessing"], max_cells=run.max_cells)
    return Plan(pending, done, to_match, ref_names, existing_q, required, fixed, len(all_pairs),
                len(in_journal))
