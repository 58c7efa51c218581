"""Crash safety of a dense-matching run: the work folder and its journals, the roll-forward of a
half-done commit, the provenance stored in the files, and the fault injection of the kill tests.

A run journals raw results per pair into ``<matches>.sgformer-work/journal*.bin``; the HDF5 files
are only replaced by complete new ones (two-phase commit with ``commit.json``), so a run killed at
any point leaves the previous files intact and the rerun resumes from the journals.

Fault injection for tests: ``SGFORMER_DENSE_CRASH_AFTER=K`` exits hard (``os._exit``) after K pairs
were journaled; ``SGFORMER_DENSE_CRASH_IN=journal`` exits in the middle of writing record K+1,
``=features`` / ``=matches`` in the middle of writing that HDF5 file, ``=commit`` between the two
renames; ``SGFORMER_DENSE_CRASH_RANK=r`` limits both to rank ``r`` of a sharded run.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import stat
from pathlib import Path
from typing import Any

import h5py

from .. import io as hio
from .base import DenseMatchingError

logger = logging.getLogger(__name__)

ENV_CRASH_AFTER = "SGFORMER_DENSE_CRASH_AFTER"
ENV_CRASH_IN = "SGFORMER_DENSE_CRASH_IN"
ENV_CRASH_RANK = "SGFORMER_DENSE_CRASH_RANK"
CRASH_EXIT_CODE = 75
PROVENANCE_ATTRS = ("sgformer_conf", "sgformer_fingerprint", "sgformer_weights_sha256",
                    "sgformer_version")


class Crash:
    """Deterministic hard exits for the kill tests (the ``SGFORMER_DENSE_CRASH_*`` variables)."""

    def __init__(self, rank: int = 0) -> None:
        after = os.environ.get(ENV_CRASH_AFTER)
        self.after = int(after) if after not in (None, "") else None
        self.where = os.environ.get(ENV_CRASH_IN, "").strip().lower() or None
        if self.where not in (None, "journal", "features", "matches", "commit"):
            raise ValueError(f"{ENV_CRASH_IN} must be journal|features|matches|commit, "
                             f"not {self.where!r}")
        self.count = 0
        only = os.environ.get(ENV_CRASH_RANK, "")
        if only != "" and int(only) != rank:  # sharded runs: crash one rank only
            self.after = self.where = None

    @staticmethod
    def exit(what: str) -> None:
        logger.error("Injected crash (%s).", what)
        logging.shutdown()
        os._exit(CRASH_EXIT_CODE)

    def journal_hook(self):  # noqa: ANN201
        if self.where != "journal":
            return None
        target = self.after or 0

        def hook(f: Any, blob: bytes) -> None:
            if self.count == target:
                f.write(blob[: len(blob) // 2])
                f.flush()
                self.exit(f"in the middle of journal record {target + 1}")
        return hook

    def pair_done(self) -> None:
        self.count += 1
        if self.where is None and self.after is not None and self.count >= self.after:
            self.exit(f"after {self.count} pairs")

    def before_finalize(self) -> None:
        if self.where is None and self.after is not None and self.count < self.after:
            self.exit(f"before writing ({self.count} pairs matched)")

    def in_write(self, which: str) -> None:
        if self.where == which:
            self.exit(f"in the middle of writing the {which} file")



def read_provenance(fd: h5py.File) -> dict | None:
    if "sgformer_fingerprint" not in fd.attrs:
        return None
    return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in fd.attrs.items()
            if k in PROVENANCE_ATTRS}


def check_provenance(path: Path, fd: h5py.File, fingerprint: str, version: str) -> None:
    stored = read_provenance(fd)
    if stored is None:
        if len(fd.keys()) == 0:
            return
        raise DenseMatchingError(
            f"{path} was not written by sgformer_hloc.dense (it has no provenance attributes), "
            "refusing to add SGFormer results to it. Write to another file or export_dir.")
    if stored["sgformer_fingerprint"] != fingerprint:
        raise DenseMatchingError(
            f"{path} was written with a different configuration or weights; refusing to mix them "
            f"in one file.\n  stored: {stored['sgformer_fingerprint']}\n  now:    {fingerprint}\n"
            "Use another output name / export_dir, or delete the file to start over.")
    if stored.get("sgformer_version") != version:
        logger.warning("%s was written by sgformer_hloc %s (this is %s).", path,
                       stored.get("sgformer_version"), version)


def write_provenance(fd: h5py.File, conf: dict, fingerprint: str, weights_sha: str,
                      version: str) -> None:
    fd.attrs["sgformer_conf"] = json.dumps(conf, sort_keys=True, default=str)
    fd.attrs["sgformer_fingerprint"] = fingerprint
    fd.attrs["sgformer_weights_sha256"] = weights_sha
    fd.attrs["sgformer_version"] = version



def h5_names(fd: h5py.File) -> list[str]:
    names: set[str] = set()

    def visit(_: str, obj: Any) -> None:
        if isinstance(obj, h5py.Dataset):
            names.add(obj.parent.name.strip("/"))
    fd.visititems(visit)
    return sorted(names)


def work_dir(matches: Path) -> Path:
    return matches.with_name(matches.name + ".sgformer-work")


def tmp_path(path: Path) -> Path:
    return path.with_name(path.name + ".sgformer-tmp")


def recover(matches: Path, features: Path | None = None) -> bool:
    """Finish a commit that a killed run left half done (roll forward), remove stale temp files.

    Returns True if a commit was rolled forward. Called by :func:`sgformer_hloc.dense.main` under the run locks.
    """
    work = work_dir(matches)
    marker = work / "commit.json"
    rolled = False
    if marker.exists():
        plan = json.loads(marker.read_text(encoding="utf-8"))
        for tmp, final in plan["replace"]:
            if Path(tmp).exists():
                hio.replace_file(tmp, final)
        logger.info("Completed the interrupted commit of %s.", matches)
        marker.unlink()
        remove_journals(work)
        rolled = True
    for tmp in [tmp_path(matches)] + ([tmp_path(features)] if features is not None else []):
        if tmp.exists():
            tmp.unlink()
    if work.exists() and not any(work.iterdir()):
        work.rmdir()
    return rolled


def journal_name(world_size: int, rank: int) -> str:
    """A rank's journal in the run's work folder (every ``journal*.bin`` there is the run's)."""
    return "journal.bin" if world_size == 1 else f"journal.rank{rank}.bin"


def journal_files(work: Path) -> list[Path]:
    return sorted(work.glob("journal*.bin")) if work.is_dir() else []


def remove_journals(work: Path) -> None:
    for path in journal_files(work):
        path.unlink()
    if work.exists() and not any(work.iterdir()):
        work.rmdir()


def check_writable(path: Path) -> None:
    """Refuse an existing output file that is write-protected (``chmod a-w``): the commit replaces
    files by rename, which a file's own mode does not stop, so the protection is honoured here."""
    if path.exists() and not path.stat().st_mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH):
        raise DenseMatchingError(f"{path} is write-protected (mode {stat.filemode(path.stat().st_mode)}): "
                                 "refusing to replace it. Make it writable (chmod u+w) or write elsewhere.")


def start_copy(final: Path) -> Path:
    """The temporary file a commit will rename onto ``final``: a copy of it (same mode) if it exists."""
    tmp = tmp_path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    if final.exists():
        shutil.copy2(final, tmp)
    return tmp
