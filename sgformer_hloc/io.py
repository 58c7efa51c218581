"""hloc-compatible HDF5 and pairs-file helpers, plus the crash-safe file primitives of dense matching
and the jobs' reports (:func:`write_json_atomic`, :func:`write_text_atomic`; :func:`jsonable`
makes a report JSON-safe).

HDF5 layout (exactly hloc's; see ``notes/hloc-interop.md`` section 2):

- features: one group per image name (nested on ``/``) with ``keypoints`` (K, 2) and, for files
  written by dense matching, ``score`` (K,) (hloc's singular spelling);
- matches: one group per pair, key :func:`names_to_pair` (``name0/name1`` with ``/`` inside a name
  replaced by ``-``), holding ``matches0`` (int, -1 = unmatched) and ``matching_scores0``; dense
  matching adds the raw ``keypoints0``, ``keypoints1``, ``scores``.

Pairs files: one pair per line, ``#`` comments and blank lines skipped. A line is split on
whitespace and must give exactly two names, as hloc's ``parse_retrieval`` does. Names that contain
whitespace are written in double quotes (``"my image.jpg" other.jpg``; ``\\"`` and ``\\\\`` escape
inside quotes); hloc itself cannot read such lines, which is why :func:`write_pairs` quotes only the
names that need it. Anything else (one name, three names, an unclosed quote) is an error that lists
every bad line with its number.
"""

from __future__ import annotations

import contextlib
import hashlib
import errno
import json
import logging
import math
import os
import shlex
import shutil
import struct
import sys
import zlib
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

logger = logging.getLogger(__name__)

Pair = tuple[str, str]


class PairsFileError(ValueError):
    """A pairs file with malformed lines."""


class FileLockedError(RuntimeError):
    """An output file that another process holds open (HDF5 or sgformer lock)."""


# ----------------------------------------------------------------------------------------------
# Pair keys and readers (hloc semantics)


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's pair key: ``name0/name1`` with ``/`` inside each name replaced by ``-``."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """hloc's old flat pair key (``_`` separator), still accepted by the readers."""
    return names_to_pair(name0, name1, separator="_")


def pair_keys(name0: str, name1: str) -> list[tuple[str, bool]]:
    """The four keys under which hloc may have stored a pair, in lookup order, with ``reversed``."""
    return [(names_to_pair(name0, name1), False), (names_to_pair(name1, name0), True),
            (names_to_pair_old(name0, name1), False), (names_to_pair_old(name1, name0), True)]


def _has_group(hfile: h5py.File | h5py.Group, key: str) -> bool:
    try:
        return key in hfile
    except (KeyError, ValueError):  # e.g. a key whose parent is a dataset
        return False


def find_pair(hfile: h5py.File | h5py.Group, name0: str, name1: str) -> tuple[str, bool]:
    """Return ``(key, reverse)`` of a stored pair (new key, reversed new, old, reversed old)."""
    for key, reverse in pair_keys(name0, name1):
        if _has_group(hfile, key):
            return key, reverse
    raise ValueError(f"Could not find pair {(name0, name1)} in {hfile.file.filename}. "
                     "Maybe you matched with a different list of pairs?")


def has_pair(hfile: h5py.File | h5py.Group, name0: str, name1: str) -> bool:
    """Whether the pair is stored under any of hloc's four key forms."""
    return any(_has_group(hfile, key) for key, _ in pair_keys(name0, name1))


def list_h5_names(path: str | Path) -> list[str]:
    """Names of all groups that directly hold a dataset (image names or pair keys), sorted."""
    names: set[str] = set()
    with open_h5(path, "r") as fd:
        def visit(_: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset):
                names.add(obj.parent.name.strip("/"))
        fd.visititems(visit)
    return sorted(names)


def get_keypoints(path: str | Path, name: str, return_uncertainty: bool = False
                  ) -> np.ndarray | tuple[np.ndarray, float | None]:
    """Keypoints (K, 2) of ``name`` as stored, plus the ``uncertainty`` attribute if asked."""
    with open_h5(path, "r") as fd:
        dset = fd[name]["keypoints"]
        kpts = dset[()]
        uncertainty = dset.attrs.get("uncertainty")
    return (kpts, uncertainty) if return_uncertainty else kpts


def get_matches(path: str | Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """``(matches (M, 2) [idx0, idx1], scores (M,))`` of a pair, flipped if stored reversed."""
    with open_h5(path, "r") as fd:
        key, reverse = find_pair(fd, name0, name1)
        matches0 = fd[key]["matches0"][()]
        scores0 = fd[key]["matching_scores0"][()]
    idx = np.where(matches0 != -1)[0]
    matches = np.stack([idx, matches0[idx]], -1)
    if reverse:
        matches = np.flip(matches, -1)
    return matches, scores0[idx]


#: errno values of a full disk (ENOSPC, a quota, a file-size limit) and of a write that is not allowed
NO_SPACE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})
NOT_ALLOWED_ERRNOS = frozenset({errno.EROFS, errno.EACCES, errno.EPERM})


def disk_error_message(err: BaseException) -> str | None:
    """One line for an error of the disk (full, quota, read-only, not permitted), from its errno;
    None for any other error."""
    code = getattr(err, "errno", None)
    where = getattr(err, "filename", None)
    where = f" ({where})" if where else ""
    if code in NO_SPACE_ERRNOS:
        return (f"no space left on the device{where}: {err.strerror or os.strerror(code)}. Nothing written so far "
                "was lost; free some space and rerun the same command to resume.")
    if code in NOT_ALLOWED_ERRNOS:
        return f"cannot write{where}: {err.strerror or os.strerror(code)}."
    return None


def check_free_space(folder: str | Path, need: int, what: str) -> None:
    """Refuse to start writing ``need`` bytes into ``folder`` when its filesystem has less free
    (HDF5 cannot fail cleanly halfway through a file: a full disk there ends in a crash)."""
    folder = Path(folder)
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    free = shutil.disk_usage(folder).free
    if free < need:
        raise OSError(errno.ENOSPC, f"{what} needs about {need / 2**20:.1f} MB, {free / 2**20:.1f} MB free",
                      str(folder))


class HDF5FileError(OSError):
    """An HDF5 file that cannot be opened: not HDF5, damaged (e.g. truncated), or not permitted."""


def open_h5(path: str | Path, mode: str = "r", **kwargs: Any) -> h5py.File:
    """``h5py.File`` with one clear error naming the file, from the cause: :class:`FileLockedError`
    (another process holds HDF5's lock), :class:`HDF5FileError` (no HDF5 signature, a damaged file,
    no permission); a missing file stays ``FileNotFoundError``."""
    try:
        return h5py.File(str(path), mode, libver="latest" if mode == "r" else None, **kwargs)
    except FileNotFoundError:
        raise
    except OSError as err:
        reason = str(err).split("(", 1)[-1].rstrip(")") if "(" in str(err) else str(err)
        if err.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
            raise FileLockedError(
                f"{path} is locked: another process has it open for writing (HDF5 file lock). "
                "Wait for that process to finish or close the file, then retry. (Set "
                "HDF5_USE_FILE_LOCKING=FALSE only if you are sure nobody writes it.)") from None
        if err.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
            raise HDF5FileError(err.errno, f"{path} cannot be opened for "
                                f"{'reading' if mode == 'r' else 'writing'}: {os.strerror(err.errno)}") from None
        if Path(path).is_file() and not h5py.is_hdf5(str(path)):
            size = Path(path).stat().st_size
            raise HDF5FileError(f"{path} is not an HDF5 file ({size} bytes, no HDF5 signature"
                                f"{': empty' if size == 0 else ''}); delete it or write elsewhere.") from None
        raise HDF5FileError(f"{path} is a damaged HDF5 file ({reason}), e.g. cut short by a full disk "
                            "or a copy that did not finish; delete it (or restore it) and rerun.") from None


# ----------------------------------------------------------------------------------------------
# Pairs files


def split_quoted(line: str) -> list[str] | None:
    """The whitespace-separated fields of ``line``, double-quoted ones (:func:`quote_name`) kept whole;
    None for an unclosed quote."""
    if '"' in line or "'" in line:
        try:
            return shlex.split(line, comments=False, posix=True)
        except ValueError:
            return None
    return line.split()


def parse_pairs(path: str | Path) -> list[Pair]:
    """All pairs of a pairs file in file order (duplicates kept; see :func:`unique_pairs`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Pairs file not found: {path}")
    pairs: list[Pair] = []
    bad: list[str] = []
    with open(path, encoding="utf-8") as f:
        for lineno, raw in enumerate(f, 1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            names = split_quoted(line)
            if names is None or len(names) != 2 or not all(names):
                bad.append(f"line {lineno}: {raw.rstrip()!r}")
                continue
            pairs.append((names[0], names[1]))
    if bad:
        shown = "; ".join(bad[:10]) + (f" ... and {len(bad) - 10} more" if len(bad) > 10 else "")
        raise PairsFileError(
            f"{path}: {len(bad)} line(s) do not hold exactly two image names ({shown}). Each line must "
            "be 'name0 name1'; write a name that contains spaces in double quotes, e.g. "
            "'\"my image.jpg\" other.jpg'")
    return pairs


def unique_pairs(pairs: Iterable[Pair]) -> list[Pair]:
    """Drop exact and reversed duplicates (first occurrence wins, order kept) and self-pairs."""
    seen: set[Pair] = set()
    out: list[Pair] = []
    selfs = 0
    for name0, name1 in pairs:
        if name0 == name1:
            selfs += 1
            continue
        if (name0, name1) in seen or (name1, name0) in seen:
            continue
        seen.add((name0, name1))
        out.append((name0, name1))
    if selfs:
        logger.warning("Skipped %d pair(s) of an image with itself.", selfs)
    return out


def parse_retrieval(path: str | Path) -> dict[str, list[str]]:
    """hloc's ``parse_retrieval``: {name0: [name1, ...]} in file order (our name rules)."""
    out: dict[str, list[str]] = {}
    for name0, name1 in parse_pairs(path):
        out.setdefault(name0, []).append(name1)
    return out


def quote_name(name: str) -> str:
    """``name`` as a field of a whitespace-separated line: double-quoted when it holds whitespace or
    quotes (read back by :func:`split_quoted`)."""
    if not name or any(c.isspace() for c in name) or '"' in name or "'" in name:
        return '"' + name.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return name


def write_pairs(path: str | Path, pairs: Iterable[Pair]) -> Path:
    """Write a pairs file (atomically); names with whitespace or quotes are double-quoted."""
    path = Path(path)
    text = "".join(f"{quote_name(a)} {quote_name(b)}\n" for a, b in pairs)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path


def check_pair_keys(pairs: Sequence[Pair]) -> None:
    """Raise if two different pairs map to the same HDF5 key (e.g. ``a/b.jpg`` and ``a-b.jpg``)."""
    owners: dict[str, Pair] = {}
    clashes = []
    for pair in pairs:
        key = names_to_pair(*pair)
        other = owners.setdefault(key, pair)
        if other != pair:
            clashes.append(f"  {other} and {pair} -> {key!r}")
    if clashes:
        raise ValueError("These pairs share one hloc pair key ('/' in names becomes '-'); rename "
                         "the images:\n" + "\n".join(clashes[:20]))


# ----------------------------------------------------------------------------------------------
# Atomic files and locks


def fsync_path(path: str | Path) -> None:
    """fsync a file (or directory) by path; best effort on platforms without directory fsync."""
    flags = os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) if Path(path).is_dir() else os.O_RDONLY
    try:
        fd = os.open(str(path), flags)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def replace_file(src: str | Path, dst: str | Path) -> None:
    """Atomic rename ``src`` -> ``dst`` (same filesystem), then fsync the directory."""
    os.replace(str(src), str(dst))
    fsync_path(Path(dst).parent)


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it is fsynced and renamed onto ``path``.

    On error the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}{suffix}")
    try:
        yield tmp
        fsync_path(tmp)
        replace_file(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write JSON atomically (temp file, fsync, rename)."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=1, ensure_ascii=False), encoding="utf-8")


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write a text file atomically (temp file, fsync, rename); returns ``path``."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path


def read_text(path: str | Path, what: str = "file") -> str:
    """The UTF-8 text of ``path``; a binary or otherwise undecodable file is a
    :class:`~sgformer_hloc.errors.DatasetError` naming it and the first bad byte."""
    from .errors import DatasetError

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{what} not found: {path}")
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise DatasetError(f"{path}: not a UTF-8 text {what} (byte {err.start} is "
                           f"{err.object[err.start:err.start + 1]!r})") from None


# ----------------------------------------------------------------------------------------------
# Output folders: never one that is, holds or lies inside an input; replaced only when this job
# wrote it (its stamp)

#: the file by which a job marks an output folder as its own (``{"job": ..., "settings": ...}``)
JOB_STAMP = ".sgformer-job.json"


def _overlap(out: Path, path: Path) -> str | None:
    out, path = Path(os.path.realpath(out)), Path(os.path.realpath(path))
    if out == path:
        return "is"
    if path in out.parents:
        return "lies inside"
    if out in path.parents:
        return "holds"
    return None


def check_output_folder(out: str | Path, inputs: dict[str, str | Path | None]) -> None:
    """Refuse an output folder that is, holds or lies inside one of ``inputs`` (``{option: path}``;
    None entries skipped): a job must never write into (or replace) what it reads."""
    from .errors import DatasetError

    for option, path in inputs.items():
        if path is not None and (how := _overlap(Path(out), Path(path))):
            raise DatasetError(f"the output folder {out} {how} the input {option} {path}: "
                               "write to a folder of its own")


def read_stamp(out: str | Path) -> dict | None:
    """The stamp a job left in ``out`` (:data:`JOB_STAMP`), or None."""
    path = Path(out) / JOB_STAMP
    try:
        return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else None
    except (ValueError, UnicodeDecodeError):
        return None


def write_stamp(out: str | Path, job: str, settings: Any = None) -> None:
    """Mark ``out`` as written by ``job`` (with the settings that a rerun must match)."""
    Path(out).mkdir(parents=True, exist_ok=True)
    write_json_atomic(Path(out) / JOB_STAMP, {"job": job, "settings": jsonable(settings)})


def prepare_output_folder(out: str | Path, job: str, overwrite: bool, flag: str = "--overwrite",
                          remove: bool = True) -> bool:
    """Make ``out`` ready for a fresh run of ``job``: an empty or missing folder is used as is; a
    non-empty one is replaced only with ``overwrite`` and only when it carries ``job``'s stamp
    (:func:`write_stamp`); anything else is a :class:`~sgformer_hloc.errors.DatasetError`.
    Returns whether there was an old output; ``remove=False`` only checks (the caller removes
    it once the new one is ready to be written)."""
    from .errors import DatasetError

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out} exists and is not a folder")
    if not out.exists() or not any(out.iterdir()):
        return False
    stamp = read_stamp(out)
    if stamp is None or stamp.get("job") != job:
        writer = f"written by {stamp.get('job')}" if stamp else f"not written by {job}"
        raise DatasetError(f"{out} exists, is not empty and was {writer}: {job} replaces only its own "
                           "output; choose another folder")
    if not overwrite:
        raise DatasetError(f"{out} exists and is not empty (pass {flag} to replace it)")
    if remove:
        shutil.rmtree(out)
    return True


def finite_or_none(x: Any) -> Any:
    """JSON-safe value: NaN / inf -> None (JSON null), numpy scalars -> Python."""
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def jsonable(obj: Any) -> Any:
    """A JSON-safe copy of ``obj`` for :func:`write_json_atomic`: dicts (keys as strings), lists and
    tuples as lists, arrays as lists, paths as strings, poses (``pycolmap.Rigid3d``) as
    ``{"qvec_wxyz", "tvec"}`` and scalars through :func:`finite_or_none`."""
    pycolmap = sys.modules.get("pycolmap")  # a Rigid3d only exists once pycolmap is imported
    if pycolmap is not None and isinstance(obj, pycolmap.Rigid3d):
        return {"qvec_wxyz": np.asarray(obj.rotation.quat)[[3, 0, 1, 2]].tolist(),
                "tvec": np.asarray(obj.translation).tolist()}
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, Path):
        return str(obj)
    return finite_or_none(obj)


class RunLock:
    """Exclusive advisory lock (``fcntl.flock``) on a side file ``<path>.sgformer-lock``.

    Two sgformer runs that write the same output refuse each other with a clear message instead of
    interleaving. The lock dies with the process (also on SIGKILL).
    """

    def __init__(self, path: str | Path):
        self.target = Path(path)
        self.path = self.target.with_name(self.target.name + ".sgformer-lock")
        self._fd: int | None = None

    def acquire(self) -> RunLock:
        import fcntl
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(str(self.path), os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            if err.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise FileLockedError(
                    f"{self.target} is being written by another sgformer_hloc run (lock "
                    f"{self.path}). Wait for it to finish; two runs must not write the same "
                    "file.") from None
            raise
        self._fd = fd
        return self

    def release(self, remove: bool = True) -> None:
        if self._fd is None:
            return
        if remove:
            with contextlib.suppress(OSError):
                self.path.unlink()
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


# ----------------------------------------------------------------------------------------------
# Append-only journal of raw dense matches


class JournalError(RuntimeError):
    """A journal that belongs to a different run configuration, or is not a journal."""


_MAGIC = b"SGFJRNL1"
_REC = b"RECD"
_REC_HEAD = struct.Struct("<4sIQ")  # tag, header bytes, payload bytes
_CRC = struct.Struct("<I")


class PairJournal:
    """Crash-tolerant append-only store of per-pair raw dense matches.

    File: ``SGFJRNL1`` + u32 length + JSON meta (the run's provenance), then records
    ``RECD`` + u32 header length + u64 payload length + JSON header + payload + u32 CRC32
    (of header and payload). A record is complete once its CRC is on disk; a torn tail (the
    process died mid-record) fails the length or CRC check and is cut off when the journal is
    reopened. Records are flushed to the OS after each pair, so a killed process loses at most the
    pair it was writing (``fsync`` at :meth:`sync` protects against power loss as well).
    """

    def __init__(self, path: str | Path, meta: dict):
        self.path = Path(path)
        self.meta = json.loads(json.dumps(meta, sort_keys=True, default=str))
        self.index: dict[Pair, tuple[int, dict]] = {}
        self._f = None
        self._r = None
        self._crash_hook = None
        self._broken = False

    # -- opening
    def open(self) -> PairJournal:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() and self.path.stat().st_size > 0:
            stored, end = self._scan()
            if stored != self.meta and not self.index:  # holds no pair: nothing to lose
                logger.info("%s: discarded an empty journal of another configuration.", self.path)
                self.path.unlink()
                return self.open()
            if stored != self.meta:
                raise JournalError(
                    f"{self.path} holds the partial results of an interrupted run with a "
                    f"different configuration or weights:\n  journal: {json.dumps(stored, sort_keys=True)}"
                    f"\n  now:     {json.dumps(self.meta, sort_keys=True)}\nRerun with the original "
                    "configuration to finish it, or delete the journal to discard it.")
            self._f = open(self.path, "r+b")
            self._f.truncate(end)
            self._f.seek(end)
        else:
            self._f = open(self.path, "wb")
            meta = json.dumps(self.meta, sort_keys=True).encode()
            self._f.write(_MAGIC + struct.pack("<I", len(meta)) + meta)
            self._f.flush()
        return self

    def _scan(self) -> tuple[dict, int]:
        with open(self.path, "rb") as f:
            head = f.read(len(_MAGIC) + 4)
            if len(head) < len(_MAGIC) + 4 or head[:len(_MAGIC)] != _MAGIC:
                raise JournalError(f"{self.path} is not an sgformer_hloc journal; delete it.")
            (n,) = struct.unpack("<I", head[len(_MAGIC):])
            raw = f.read(n)
            try:
                meta = json.loads(raw.decode())
            except (UnicodeDecodeError, json.JSONDecodeError):
                raise JournalError(f"{self.path}: unreadable journal header; delete it.") from None
            end = f.tell()
            size = os.fstat(f.fileno()).st_size
            last = None  # (start, header, payload offset, payload bytes) of the last record
            while end < size:
                rec = f.read(_REC_HEAD.size)
                if len(rec) < _REC_HEAD.size:
                    break
                tag, nh, npl = _REC_HEAD.unpack(rec)
                stop = end + _REC_HEAD.size + nh + npl + _CRC.size
                if tag != _REC or stop > size:
                    break
                header = f.read(nh)
                try:
                    info = json.loads(header.decode())
                except (UnicodeDecodeError, json.JSONDecodeError):
                    break
                last = (end, header, end + _REC_HEAD.size + nh, npl)
                self.index[(info["name0"], info["name1"])] = (last[2], info)
                f.seek(stop)
                end = stop
            if last is not None:  # only the tail can be torn: verify the last record's CRC
                f.seek(last[2])
                body = f.read(last[3])
                (crc,) = _CRC.unpack(f.read(_CRC.size))
                if zlib.crc32(body, zlib.crc32(last[1])) != crc:
                    info = json.loads(last[1].decode())
                    del self.index[(info["name0"], info["name1"])]
                    end = last[0]
            if end < size:
                logger.warning("%s: dropped a torn last record (the previous run was killed "
                               "while writing it).", self.path)
        return meta, end

    # -- records
    def __contains__(self, pair: Pair) -> bool:
        return pair in self.index

    def append(self, name0: str, name1: str, arrays: dict[str, np.ndarray], **extra: Any) -> None:
        """Append one pair: ``arrays`` name -> ndarray (stored with dtype and shape)."""
        specs, chunks = [], []
        for key, arr in arrays.items():
            arr = np.ascontiguousarray(arr)
            specs.append([key, arr.dtype.str, list(arr.shape)])
            chunks.append(arr.tobytes())
        header = json.dumps({"name0": name0, "name1": name1, "arrays": specs, **extra}).encode()
        body = b"".join(chunks)
        crc = zlib.crc32(body, zlib.crc32(header))
        blob = _REC_HEAD.pack(_REC, len(header), len(body)) + header + body + _CRC.pack(crc)
        offset = self._f.tell()
        if self._crash_hook is not None:
            self._crash_hook(self._f, blob)
        try:
            self._f.write(blob)
            self._f.flush()
        except OSError as err:  # a full disk: the torn record is cut off when the journal reopens
            self._broken = True
            raise OSError(err.errno, err.strerror, str(self.path)) from None
        self.index[(name0, name1)] = (offset + _REC_HEAD.size + len(header),
                                      json.loads(header.decode()))

    def read(self, name0: str, name1: str) -> tuple[dict[str, np.ndarray], dict]:
        """Arrays and header of a stored pair."""
        offset, info = self.index[(name0, name1)]
        if self._f is not None:
            self._f.flush()
        if self._r is None:
            self._r = open(self.path, "rb")
        self._r.seek(offset)
        arrays = {}
        for key, dtype, shape in info["arrays"]:
            dt = np.dtype(dtype)
            count = int(np.prod(shape)) if shape else 1
            arrays[key] = np.frombuffer(self._r.read(count * dt.itemsize), dtype=dt).reshape(shape)
        return arrays, info

    def sync(self) -> None:
        if self._f is not None:
            self._f.flush()
            os.fsync(self._f.fileno())

    def close(self) -> None:
        for f in (self._f, self._r):
            if f is not None:
                try:
                    f.close()
                except OSError:  # the buffer of a failed append cannot be flushed either
                    if not self._broken:
                        raise
        self._f = self._r = None


class JournalSet:
    """Read access to the journals of one run (sharded dense matching: one journal per rank);
    each pair is read from the journal that holds it."""

    def __init__(self, journals: Sequence[PairJournal]):
        self.journals = list(journals)

    def __contains__(self, pair: Pair) -> bool:
        return any(pair in j for j in self.journals)

    def read(self, name0: str, name1: str) -> tuple[dict[str, np.ndarray], dict]:
        for journal in self.journals:
            if (name0, name1) in journal:
                return journal.read(name0, name1)
        raise KeyError(f"no journal holds the pair {(name0, name1)}")

    def close(self) -> None:
        for journal in self.journals:
            journal.close()


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    """SHA-256 hex digest of a file (weights provenance)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()
