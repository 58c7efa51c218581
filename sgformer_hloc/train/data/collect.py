"""Collect freely licensed photographs from local folders into a homography training folder.

``python -m sgformer_hloc.train.data.collect --from /usr/share/backgrounds /usr/share/wallpapers --out PHOTOS``

Nothing is downloaded: the sources are folders already on the machine, e.g. the image folders of
installed Debian wallpaper packages (``/usr/share/backgrounds``, ``/usr/share/wallpapers``, ...) or
a cloned repository. The output folder is directly usable as the ``images:`` folder of a
``type: homography`` training source (see :mod:`.homography`): a flat folder of ``.jpg`` files (a
suffix of ``constants.IMAGE_EXTENSIONS``, so ``list_images`` finds them) plus ``manifest.json``.

Per source file (JPEG / PNG / WebP, folders walked recursively, symlinks followed once):

1. **Refused**: any path with a component holding a reserved evaluation-set name
   (``RESERVED_NAMES``, case-insensitive substring: hpatches, EVD, WxBS, Strecha,
   SfM_quality_evaluation, dino, sacre_coeur, scannet) or belonging to scikit-image's data folder
   (a ``skimage`` / ``scikit-image`` path component) -- these are held out for evaluation.
2. **Unreadable** files (cv2 cannot decode them) are skipped with one log line.
3. **Too small**: short side < ``--min-side``.
4. **Transparent**: more than 1 % of the pixels with alpha < 250 (cut-outs, logos).
5. **Not a photograph**, judged on a copy whose long side is ``ANALYSIS_SIDE`` px (exact definitions
   in :func:`photo_scores`, thresholds in ``DEFAULT_THRESHOLDS``, each one a command-line option):

   - ``colours`` >= ``min_colours``: distinct colours after keeping 5 bits per channel (vector art,
     flat renders and logos use few; skipped for monochrome images, whose ``chroma`` -- the mean
     max-min channel difference -- is below ``MONO_CHROMA``);
   - ``gray_levels`` >= ``min_gray_levels``: distinct 8-bit gray levels (paper / canvas textures
     and flat art span a narrow range);
   - ``grad`` >= ``min_grad``: mean Sobel gradient magnitude of the gray copy (gradients, soft
     renders and blurred, featureless wallpapers have little high-frequency energy; such images
     also give a homography loss few correspondences);
   - ``flat`` <= ``max_flat``: fraction of 8x8 blocks whose gray standard deviation is below
     ``FLAT_STD`` grey levels (photographs carry sensor / JPEG noise almost everywhere; vector art
     and renders have large noiseless areas);
   - ``channel_corr`` >= ``min_channel_corr``: mean correlation between the R, G and B channels of
     the fine detail (image minus its Gaussian blur, sigma 1). Camera noise and texture are
     luminance-dominated (demosaicing and JPEG chroma subsampling correlate the channels), while the
     grain / dither that digital paintings and renders add is drawn per channel.

   Tuned on the Debian wallpaper packages (see the report of issue #12): they keep the photographs
   with visible texture and reject the flat, gradient, paper-texture and grainy-render wallpapers;
   richly textured 3D renders and paintings can still pass, so choose the source folders too.
6. **Duplicates** (the same picture at several resolutions or aspect ratios): two files are the same
   picture when the Hamming distance of their 64-bit DCT perceptual hashes is at most
   ``--hash-distance``, computed on the whole image or on its central square, or when they lie in
   one folder and their names differ only by a ``WIDTHxHEIGHT`` token / an orientation word (the
   KDE ``contents/images/1920x1080.png`` and ``Name_3840x2160.jpg`` layouts). Of each group the file
   with the most pixels is kept (a colour one before a monochrome one of the same size). Crops that
   are not centred on the same point are not recognised.

Kept files are resized so that the long side is at most ``--max-side`` (``cv2.INTER_AREA``; never
upscaled), written as JPEG quality 95 under a name built from the owning package / folder, the file
stem and a hash of the source path, and recorded in ``manifest.json``: output name, source path,
the Debian package owning it (``dpkg -S``), the licence read from that package's
``/usr/share/doc/<pkg>/copyright`` (machine-readable DEP-5 paragraphs matched by file pattern, else
a free-text search), sizes and scores; rejected files are listed with their reason.

Every write (images and manifest) goes to a temporary ``.collect-*.part`` file renamed into place,
so an interrupted run leaves no half-written file. A rerun skips the sources the manifest already
lists as collected (their output present) and dedupes new files against them; to re-filter with
other thresholds, collect into a new folder.
"""

from __future__ import annotations

import argparse
import fnmatch
import hashlib
import json
import logging
import os
import re
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import cv2
import numpy as np

from .constants import IMAGE_EXTENSIONS

logger = logging.getLogger(__name__)

SOURCE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".webp")
#: the evaluation-reserved sources (DEVELOPERS.md), refused by name here and by the teacher labelling
RESERVED_NAMES = ("hpatches", "evd", "wxbs", "strecha", "sfm_quality_evaluation", "dino", "sacre_coeur", "scannet")
SKIMAGE_NAMES = ("skimage", "scikit-image", "scikit_image")
ANALYSIS_SIDE = 512
DEFAULT_THRESHOLDS: dict[str, float] = {
    "min_colours": 256,  # distinct 5-bit colours of the analysis copy (not for monochrome images)
    "min_gray_levels": 96,  # distinct 8-bit gray levels of the analysis copy
    "min_grad": 5.0,  # mean Sobel magnitude (grey levels / px) of the analysis copy
    "max_flat": 0.5,  # fraction of 8x8 blocks with gray std < FLAT_STD
    "min_channel_corr": 0.45,  # mean R/G/B correlation of the fine detail
}
FLAT_STD = 1.5
MONO_CHROMA = 3.0
MAX_TRANSPARENT = 0.01
MANIFEST = "manifest.json"
PART_PREFIX = ".collect-"
PART_SUFFIX = ".part"
JPEG_QUALITY = 95
OUTPUT_SUFFIX = ".jpg"
# outputs must be listed by homography.list_images, temporary files must not
assert OUTPUT_SUFFIX in IMAGE_EXTENSIONS and PART_SUFFIX not in IMAGE_EXTENSIONS
_RES_TOKEN = re.compile(r"(?<![0-9])[0-9]{3,5}[x×][0-9]{3,5}(?![0-9])", re.IGNORECASE)
_ORIENT_TOKEN = re.compile(r"portrait|landscape|vertical|horizontal", re.IGNORECASE)


# ----------------------------------------------------------------------------------------------
# Walking and refusal
# ----------------------------------------------------------------------------------------------

def reserved_reason(path: str | Path, exclude: Sequence[str] = ()) -> str | None:
    """Why ``path`` is refused: a reserved evaluation set, scikit-image's data or an ``exclude``
    name (case-insensitive substrings of a path component); None if it is not."""
    for part in Path(path).parts:
        low = part.lower()
        if low in SKIMAGE_NAMES:
            return f"scikit-image data ({part})"
        for name in RESERVED_NAMES:
            if name in low:
                return f"reserved evaluation set name '{name}' in '{part}'"
        for name in exclude:
            if name.lower() in low:
                return f"excluded name '{name}' in '{part}'"
    return None


def walk_images(roots: Sequence[str | Path], out_dir: str | Path, refused: list[dict[str, str]],
                exclude: Sequence[str] = ()) -> list[Path]:
    """Candidate image files under ``roots``, sorted, one path per real file (a path that is not a
    symlink preferred); refused paths are logged and appended to ``refused``; ``out_dir`` itself is
    never walked. Symlinked folders are followed, each real folder once."""
    out_real = os.path.realpath(out_dir)
    seen_dirs: set[str] = set()
    by_real: dict[str, str] = {}

    def refusal(path: str) -> str | None:
        return reserved_reason(path, exclude) or reserved_reason(os.path.realpath(path), exclude)

    def refuse(path: str, why: str) -> None:
        logger.warning("Refused %s: %s", path, why)
        refused.append({"source": path, "reason": f"refused: {why}"})

    for root in roots:
        root = os.path.abspath(root)
        why = refusal(root)
        if why:
            refuse(root, why)
            continue
        if os.path.isfile(root):
            walked: Iterable[tuple[str, list[str], list[str]]] = [
                (os.path.dirname(root), [], [os.path.basename(root)])]
        elif os.path.isdir(root):
            walked = os.walk(root, followlinks=True)
        else:
            logger.warning("Source %s does not exist; skipped", root)
            continue
        for dirpath, dirnames, filenames in walked:
            seen_dirs.add(os.path.realpath(dirpath))
            keep = []
            for d in sorted(dirnames):
                full = os.path.join(dirpath, d)
                real = os.path.realpath(full)
                why = refusal(full)
                if why:
                    refuse(full, why)
                elif real != out_real and real not in seen_dirs:
                    keep.append(d)
                    seen_dirs.add(real)
            dirnames[:] = keep
            for name in sorted(filenames):
                if Path(name).suffix.lower() not in SOURCE_EXTENSIONS:
                    continue
                full = os.path.join(dirpath, name)
                real = os.path.realpath(full)
                if not os.path.isfile(full) or os.path.dirname(real) == out_real:
                    continue
                why = refusal(full)
                if why:
                    refuse(full, why)
                    continue
                if real not in by_real or (os.path.islink(by_real[real]) and not os.path.islink(full)):
                    by_real[real] = full
    return sorted(Path(p) for p in by_real.values())


# ----------------------------------------------------------------------------------------------
# Reading and scoring
# ----------------------------------------------------------------------------------------------

def read_color(path: str | Path) -> tuple[np.ndarray, float]:
    """(BGR uint8 image, fraction of transparent pixels) of ``path``; raises ValueError if cv2
    cannot decode it. JPEGs honour their EXIF orientation (the output carries no EXIF)."""
    data = np.fromfile(str(path), dtype=np.uint8)
    if data.size == 0:
        raise ValueError("empty file")
    jpeg = Path(path).suffix.lower() in (".jpg", ".jpeg")
    image = cv2.imdecode(data, cv2.IMREAD_COLOR if jpeg else cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError("cv2 cannot decode it")
    transparent = 0.0
    if image.dtype == np.uint16:
        image = (image.astype(np.float32) / 257.0).round().astype(np.uint8)
    elif image.dtype != np.uint8:
        image = cv2.normalize(image.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.shape[2] == 4:
        transparent = float(np.mean(image[..., 3] < 250))
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    elif image.shape[2] == 1:
        image = cv2.cvtColor(image[..., 0], cv2.COLOR_GRAY2BGR)
    return np.ascontiguousarray(image), transparent


def resize_long_side(image: np.ndarray, side: int) -> np.ndarray:
    """``image`` scaled (``cv2.INTER_AREA``) so that its long side is at most ``side``."""
    h, w = image.shape[:2]
    s = side / max(h, w)
    if s >= 1.0:
        return image
    return cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def photo_scores(image: np.ndarray) -> dict[str, float]:
    """Photograph-likeness scores of a BGR image, on a copy whose long side is ``ANALYSIS_SIDE``.

    - ``colours``: distinct colours after keeping the 5 high bits of each channel;
    - ``chroma``: mean over pixels of (max - min) channel value (monochrome if < ``MONO_CHROMA``);
    - ``gray_levels``: distinct 8-bit values of the gray copy;
    - ``grad``: mean Sobel gradient magnitude of the gray copy (grey levels per pixel);
    - ``lap_var``: variance of its Laplacian (recorded only, not thresholded);
    - ``flat``: fraction of its 8x8 blocks whose gray standard deviation is below ``FLAT_STD``;
    - ``channel_corr``: mean pairwise correlation of the B, G, R channels of ``copy - blur(copy)``
      (Gaussian, sigma 1); 1 where a channel has no detail at all.
    """
    small = resize_long_side(image, ANALYSIS_SIDE)
    q = (small >> 3).astype(np.int32)
    colours = int(np.unique((q[..., 0] << 10) | (q[..., 1] << 5) | q[..., 2]).size)
    chroma = float(np.mean(small.max(axis=2).astype(np.int16) - small.min(axis=2)))
    gray8 = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)
    gray = gray8.astype(np.float32)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3) / 4.0
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3) / 4.0
    grad = float(np.mean(np.sqrt(gx * gx + gy * gy)))
    lap_var = float(cv2.Laplacian(gray, cv2.CV_32F).var())
    h8, w8 = gray.shape[0] // 8 * 8, gray.shape[1] // 8 * 8
    if h8 and w8:
        blocks = gray[:h8, :w8].reshape(h8 // 8, 8, w8 // 8, 8).std(axis=(1, 3))
        flat = float(np.mean(blocks < FLAT_STD))
    else:
        flat = 1.0
    f = small.astype(np.float32)
    detail = (f - cv2.GaussianBlur(f, (0, 0), 1.0)).reshape(-1, 3)
    std = detail.std(axis=0)
    if std.min() < 1e-6:
        corr = 1.0
    else:
        c = np.corrcoef(detail.T)
        corr = float((c[0, 1] + c[0, 2] + c[1, 2]) / 3.0)
    return {"colours": colours, "chroma": round(chroma, 2), "gray_levels": int(np.unique(gray8).size),
            "grad": round(grad, 3), "lap_var": round(lap_var, 2), "flat": round(flat, 4),
            "channel_corr": round(corr, 3)}


def photo_rejection(scores: dict[str, float], thresholds: dict[str, float]) -> str | None:
    """Why ``scores`` do not look like a photograph (None if they do)."""
    t = {**DEFAULT_THRESHOLDS, **thresholds}
    why = []
    if scores["chroma"] >= MONO_CHROMA and scores["colours"] < t["min_colours"]:
        why.append(f"few colours ({scores['colours']} < {t['min_colours']:g})")
    if scores["gray_levels"] < t["min_gray_levels"]:
        why.append(f"narrow tonal range ({scores['gray_levels']} gray levels < {t['min_gray_levels']:g})")
    if scores["grad"] < t["min_grad"]:
        why.append(f"little texture (grad {scores['grad']:.2f} < {t['min_grad']:g})")
    if scores["flat"] > t["max_flat"]:
        why.append(f"large flat areas (flat {scores['flat']:.2f} > {t['max_flat']:g})")
    if scores["channel_corr"] < t["min_channel_corr"]:
        why.append(f"per-channel grain (channel_corr {scores['channel_corr']:.2f} < {t['min_channel_corr']:g})")
    return "not a photograph: " + "; ".join(why) if why else None


def phash(gray: np.ndarray) -> int:
    """64-bit DCT perceptual hash: the 8x8 lowest frequencies of a 32x32 copy vs their median."""
    small = cv2.resize(gray, (32, 32), interpolation=cv2.INTER_AREA).astype(np.float32)
    low = cv2.dct(small)[:8, :8].flatten()
    bits = low > np.median(low[1:])
    return int("".join("1" if b else "0" for b in bits), 2)


def image_hashes(image: np.ndarray) -> tuple[int, int]:
    """(perceptual hash of the whole image, of its central square)."""
    gray = cv2.cvtColor(resize_long_side(image, ANALYSIS_SIDE), cv2.COLOR_BGR2GRAY)
    h, w = gray.shape
    s = min(h, w)
    y0, x0 = (h - s) // 2, (w - s) // 2
    return phash(gray), phash(gray[y0:y0 + s, x0:x0 + s])


def hamming(a: int, b: int) -> int:
    """Number of differing bits."""
    return bin(a ^ b).count("1")


def version_key(path: Path) -> tuple[str, str]:
    """(folder, name with resolution / orientation tokens removed): files sharing it are one picture."""
    stem = _ORIENT_TOKEN.sub("", _RES_TOKEN.sub("", path.stem))
    stem = re.sub(r"[\s_.\-]+", "_", stem).strip("_").lower()
    return str(path.parent), stem


# ----------------------------------------------------------------------------------------------
# Debian package and licence
# ----------------------------------------------------------------------------------------------

def dpkg_owners(paths: Iterable[str | Path]) -> dict[str, str]:
    """{path: owning package} for the paths (or their real paths) that ``dpkg -S`` knows."""
    queries: dict[str, str] = {}
    for p in paths:
        p = str(p)
        queries[p] = p
        queries.setdefault(os.path.realpath(p), p)
    if not queries:
        return {}
    owners: dict[str, str] = {}
    items = [q for q in queries if not any(c in q for c in "*?[]\\")]
    for i in range(0, len(items), 200):
        try:
            res = subprocess.run(["dpkg-query", "-S", *items[i:i + 200]], capture_output=True, text=True,
                                 timeout=120, check=False)
        except (OSError, subprocess.SubprocessError) as err:
            logger.info("dpkg-query unavailable (%s): no package names", err)
            return owners
        for line in res.stdout.splitlines():
            if line.startswith("diversion ") or ": " not in line:
                continue
            pkgs, path = line.split(": ", 1)
            pkg = pkgs.split(",")[0].strip().split(":")[0]
            if path in queries:
                owners.setdefault(queries[path], pkg)
    return owners


_LICENCE_PATTERNS: list[tuple[re.Pattern[str], str]] = [
    (re.compile(r"creative\s+commons\s+attribution[- ]+share[- ]?alike\s*(\d\.\d)?", re.I), "CC-BY-SA"),
    (re.compile(r"creative\s+commons\s+attribution\s*(\d\.\d)?", re.I), "CC-BY"),
    (re.compile(r"\bCC[- ]?BY[- ]SA[- ]?(\d\.\d)?", re.I), "CC-BY-SA"),
    (re.compile(r"\bCC[- ]?BY[- ]?(\d\.\d)?", re.I), "CC-BY"),
    (re.compile(r"\bCC0\b|public\s+domain\s+dedication", re.I), "CC0-1.0"),
    (re.compile(r"GNU\s+(?:Lesser|Library)\s+General\s+Public\s+License", re.I), "LGPL"),
    (re.compile(r"GNU\s+General\s+Public\s+License|\bGNU\s+GPL\b|\bGPL\b", re.I), "GPL"),
    (re.compile(r"public\s+domain", re.I), "public-domain"),
]


def licences_in_text(text: str) -> list[str]:
    """SPDX-like names of the licences free text names, in order of first mention, e.g.
    ``['GPL-2+', 'CC-BY-SA-3.0']``."""
    found: list[tuple[int, int, int, str]] = []
    for rank, (pattern, name) in enumerate(_LICENCE_PATTERNS):
        for m in pattern.finditer(text):
            full = name
            if name in ("GPL", "LGPL"):
                tail = text[m.start():m.start() + 400]
                v = re.search(r"version\s+(\d(?:\.\d)?)|(?:GPL|LGPL)[- ]?v?(\d(?:\.\d)?)", tail, re.I)
                if v:
                    full += "-" + (v.group(1) or v.group(2))
                    if re.search(r"any\s+later\s+version|\bor\s+later\b|\(at\s+your\s+option\)", tail, re.I):
                        full += "+"
            elif m.groups() and m.group(1):
                full += "-" + m.group(1)
            found.append((m.start(), rank, m.end(), full))
    names: list[str] = []
    end = -1
    for start, _, stop, name in sorted(found):
        if start < end:  # inside a longer match of a more specific pattern
            continue
        end = stop
        if name not in names:
            names.append(name)
    # a bare family name adds nothing when a versioned one of the family is there
    return [n for n in names if not any(o.startswith(n + "-") for o in names)]


def _dep5_paragraphs(text: str) -> list[dict[str, str]]:
    paragraphs, current, key = [], {}, None
    for line in text.splitlines():
        if not line.strip():
            if current:
                paragraphs.append(current)
            current, key = {}, None
        elif line[0] in " \t" and key:
            current[key] += "\n" + line.strip()
        elif ":" in line:
            key, value = line.split(":", 1)
            key = key.strip().lower()
            current[key] = value.strip()
    if current:
        paragraphs.append(current)
    return paragraphs


def _pattern_rank(pattern: str, path: Path) -> int:
    """How specifically a DEP-5 ``Files`` pattern matches ``path``: 3 a path tail, 2 the file name,
    1 the catch-all ``*``, 0 no match."""
    if pattern in ("*", "./*"):
        return 1
    pattern = pattern.lstrip("./")
    if pattern.startswith("debian/"):  # the packaging itself
        return 0
    parts = path.parts[1:] if path.is_absolute() else path.parts
    # a DEP-5 "*" also matches "/": try the pattern on every tail of the installed path
    if any(fnmatch.fnmatchcase("/".join(parts[-k:]), pattern) for k in range(1, len(parts) + 1)):
        return 3
    if "/" in pattern and fnmatch.fnmatchcase(path.name, pattern.split("/")[-1]) and "*" not in pattern.split("/")[-1]:
        return 2
    return 0


def licence_for(package: str, path: str | Path,
                doc_root: str | Path = "/usr/share/doc") -> tuple[str | None, str | None]:
    """(licence, how it was found) of ``path`` per ``<doc_root>/<package>/copyright``.

    DEP-5 files: the most specific matching ``Files`` paragraph (a path tail beats a bare file name
    beats ``*``; the last one among equals, as DEP-5 says). Free-text files: the licence named
    nearest after the file's name if it occurs, else the first licence named in the file.
    """
    copyright_file = Path(doc_root) / package / "copyright"
    try:
        text = copyright_file.read_text(errors="replace")
    except OSError:
        return None, None
    path = Path(path)
    if text.lstrip().lower().startswith("format:"):
        best: tuple[int, str, dict[str, str]] | None = None
        for para in _dep5_paragraphs(text):
            if "files" not in para or "license" not in para:
                continue
            rank, pattern = max((_pattern_rank(p, path), p) for p in para["files"].split())
            if rank and (best is None or rank >= best[0]):
                best = (rank, pattern, para)
        if best:
            lic = best[2]["license"].split("\n", 1)[0].strip()
            return lic or None, f"DEP-5 Files: {best[1]}"
        return None, None
    idx = text.find(path.name)
    if idx >= 0:
        names = licences_in_text(text[idx:idx + 1500])
        if names:
            return names[0], f"free text after '{path.name}'"
    names = licences_in_text(text)
    return (" / ".join(names), "free text, package-wide") if names else (None, None)


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------

def _atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file renamed into place."""
    fd, tmp = tempfile.mkstemp(prefix=PART_PREFIX, suffix=PART_SUFFIX, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def write_jpeg(path: Path, image: np.ndarray, quality: int = JPEG_QUALITY) -> None:
    """Atomically write a BGR image as JPEG."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"cv2 cannot encode {path}")
    _atomic_write(path, buf.tobytes())


def write_manifest(out_dir: Path, manifest: dict[str, Any]) -> None:
    """Atomically write ``out_dir/manifest.json``."""
    _atomic_write(out_dir / MANIFEST, (json.dumps(manifest, indent=1, ensure_ascii=False) + "\n").encode())


_GENERIC_DIRS = {"usr", "share", "contents", "images", "backgrounds", "wallpapers", "wallpaper", "pictures"}


def output_name(source: Path, package: str | None, taken: set[str]) -> str:
    """A safe, unique, deterministic output file name for ``source``."""
    dirs = [d for d in source.parent.parts[-3:] if d.lower() not in _GENERIC_DIRS and d not in ("/",)]
    parts = ([package] if package else []) + dirs[-2:] + [source.stem]
    slug = re.sub(r"[^A-Za-z0-9]+", "_", "_".join(p for p in parts if p)).strip("_")[:72] or "image"
    digest = hashlib.sha1(str(source).encode("utf-8", "surrogateescape")).hexdigest()
    for n in range(8, 41):
        name = f"{slug}_{digest[:n]}{OUTPUT_SUFFIX}"
        if name not in taken:
            return name
    raise RuntimeError(f"no unique name for {source}")


# ----------------------------------------------------------------------------------------------
# Collection
# ----------------------------------------------------------------------------------------------

@dataclass
class Candidate:
    """A source file that passed the size and photograph checks."""

    source: Path
    width: int
    height: int
    scores: dict[str, float]
    hashes: tuple[int, int]
    key: tuple[str, str] = field(default=("", ""))

    @property
    def area(self) -> int:
        return self.width * self.height


def _load_manifest(out_dir: Path) -> dict[str, Any]:
    path = out_dir / MANIFEST
    if not path.is_file():
        return {"kept": [], "rejected": []}
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise SystemExit(f"{path} is unreadable ({err}); move it away or choose another --out") from err
    manifest.setdefault("kept", [])
    manifest.setdefault("rejected", [])
    return manifest


def _signature(path: str | Path) -> str:
    """``size:mtime_ns`` of a file: a rerun re-judges a source whose signature changed."""
    st = os.stat(path)
    return f"{st.st_size}:{st.st_mtime_ns}"


def _same_picture(a: Candidate | dict[str, Any], b: Candidate, max_distance: int) -> bool:
    if isinstance(a, Candidate):
        if a.key == b.key:
            return True
        ha = a.hashes
    else:
        ha = (int(a["phash"], 16), int(a["phash_center"], 16))
    return min(hamming(x, y) for x in ha for y in b.hashes) <= max_distance


def collect(sources: Sequence[str | Path], out_dir: str | Path, min_side: int = 480, max_side: int = 1024,
            max_images: int | None = None, thresholds: dict[str, float] | None = None,
            hash_distance: int = 10, exclude: Sequence[str] = (), progress: bool | None = None,
            doc_root: str | Path = "/usr/share/doc") -> dict[str, Any]:
    """Collect the photographs of ``sources`` into ``out_dir`` (see the module doc); returns the
    manifest written to ``out_dir/manifest.json``."""
    from tqdm import tqdm

    thresholds = {**DEFAULT_THRESHOLDS, **(thresholds or {})}
    settings = {"min_side": min_side, "max_side": max_side, "max_images": max_images,
                "hash_distance": hash_distance, "exclude": sorted(exclude), "analysis_side": ANALYSIS_SIDE,
                "flat_std": FLAT_STD, "mono_chroma": MONO_CHROMA, "max_transparent": MAX_TRANSPARENT,
                "jpeg_quality": JPEG_QUALITY, **thresholds}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in out_dir.glob(f"{PART_PREFIX}*{PART_SUFFIX}"):  # left by an interrupted run
        stale.unlink()
    previous = _load_manifest(out_dir)
    kept_before = [k for k in previous["kept"] if (out_dir / k["file"]).is_file()]
    if len(kept_before) < len(previous["kept"]):
        logger.info("%d manifest entries lost their output file; they are collected again",
                    len(previous["kept"]) - len(kept_before))
    done = {k["source"] for k in kept_before}
    same_settings = previous.get("settings") == settings
    judged = {r["source"]: r for r in previous["rejected"] if "sig" in r} if same_settings else {}

    refused: list[dict[str, Any]] = []
    files = walk_images(sources, out_dir, refused, exclude)
    walked = {str(f) for f in files} | {r["source"] for r in refused}
    rejected: list[dict[str, Any]] = list(refused)
    todo: list[Path] = []
    for f in files:
        if str(f) in done:
            continue
        old = judged.get(str(f))
        if old is not None and old["sig"] == _signature(f):
            rejected.append(old)  # same file, same settings: same verdict
        else:
            todo.append(f)
    logger.info("%d image files found: %d already collected, %d already rejected, %d to judge; %d paths refused",
                len(files), len(done & {str(f) for f in files}), len(rejected) - len(refused), len(todo),
                len(refused))

    candidates: list[Candidate] = []
    disable = None if progress is None else not progress  # None: bars only on a terminal
    for path in tqdm(todo, desc="scoring", unit="file", disable=disable):
        entry: dict[str, Any] = {"source": str(path), "sig": _signature(path)}
        try:
            image, transparent = read_color(path)
        except (ValueError, OSError, cv2.error) as err:
            logger.warning("Skipped %s: cannot decode (%s)", path, err)
            rejected.append({**entry, "reason": f"unreadable: {err}"})
            continue
        h, w = image.shape[:2]
        entry.update(width=w, height=h)
        if min(h, w) < min_side:
            rejected.append({**entry, "reason": f"too small (short side {min(h, w)} < {min_side})"})
            continue
        if transparent > MAX_TRANSPARENT:
            rejected.append({**entry, "reason": f"transparent ({transparent:.0%} of the pixels)"})
            continue
        scores = photo_scores(image)
        why = photo_rejection(scores, thresholds)
        if why:
            rejected.append({**entry, "reason": why, "scores": scores})
            continue
        candidates.append(Candidate(path, w, h, scores, image_hashes(image), version_key(path)))

    # Dedupe: largest first (colour before monochrome), each against the pictures collected before
    # and those chosen so far.
    candidates.sort(key=lambda c: (-c.area, c.scores["chroma"] < MONO_CHROMA, str(c.source)))
    chosen: list[Candidate] = []
    for cand in candidates:
        dup = next((k["source"] for k in kept_before if _same_picture(k, cand, hash_distance)), None)
        dup = dup or next((str(c.source) for c in chosen if _same_picture(c, cand, hash_distance)), None)
        if dup:
            rejected.append({"source": str(cand.source), "sig": _signature(cand.source), "width": cand.width,
                             "height": cand.height, "reason": f"duplicate of {dup}", "scores": cand.scores})
        else:
            chosen.append(cand)
    chosen.sort(key=lambda c: str(c.source))
    if max_images is not None:
        room = max(0, max_images - len(kept_before))
        for cand in chosen[room:]:
            rejected.append({"source": str(cand.source), "sig": _signature(cand.source), "width": cand.width,
                             "height": cand.height, "reason": f"over --max-images {max_images}",
                             "scores": cand.scores})
        chosen = chosen[:room]

    owners = dpkg_owners(c.source for c in chosen)
    kept = list(kept_before)
    taken = {k["file"] for k in kept}
    carried = [r for r in previous["rejected"]
               if r["source"] not in walked and not r["reason"].startswith("refused")]
    manifest: dict[str, Any] = {
        "tool": "python -m sgformer_hloc.train.data.collect",
        "settings": settings,
        "sources": sorted({*previous.get("sources", []), *(os.path.abspath(s) for s in sources)}),
    }

    def save() -> dict[str, Any]:
        manifest["counts"] = {"kept": len(kept), "rejected": len(carried) + len(rejected)}
        manifest["kept"] = sorted(kept, key=lambda k: k["file"])
        manifest["rejected"] = sorted(carried + rejected, key=lambda r: (r["source"], r["reason"]))
        write_manifest(out_dir, manifest)
        return manifest

    for i, cand in enumerate(tqdm(chosen, desc="writing", unit="image", disable=disable)):
        try:
            image, _ = read_color(cand.source)
        except (ValueError, OSError, cv2.error) as err:  # changed since it was judged
            logger.warning("Skipped %s: cannot decode (%s)", cand.source, err)
            continue
        out = resize_long_side(image, max_side)
        package = owners.get(str(cand.source))
        name = output_name(cand.source, package, taken)
        write_jpeg(out_dir / name, out)
        taken.add(name)
        lic, how = licence_for(package, cand.source, doc_root) if package else (None, None)
        if package and lic is None:
            logger.info("No licence found for %s in %s's copyright file", cand.source, package)
        kept.append({"file": name, "source": str(cand.source), "sig": _signature(cand.source),
                     "package": package, "licence": lic, "licence_match": how,
                     "width": out.shape[1], "height": out.shape[0],
                     "source_width": cand.width, "source_height": cand.height, "scores": cand.scores,
                     "phash": f"{cand.hashes[0]:016x}", "phash_center": f"{cand.hashes[1]:016x}"})
        if (i + 1) % 25 == 0:
            save()  # an interrupted run keeps what it wrote
    manifest = save()
    logger.info("Collected %d new photographs (%d in %s), %d files rejected", len(kept) - len(kept_before),
                len(kept), out_dir, len(manifest["rejected"]))
    return manifest


def summarize(manifest: dict[str, Any]) -> list[str]:
    """Log lines: kept photographs per package (with licences) and rejections per reason kind."""
    per: dict[str, dict[str, Any]] = {}
    for k in manifest["kept"]:
        d = per.setdefault(k.get("package") or "(no package)", {"n": 0, "licences": set()})
        d["n"] += 1
        d["licences"].add(k.get("licence") or "?")
    lines = [f"{pkg}: {d['n']} ({', '.join(sorted(d['licences']))})" for pkg, d in sorted(per.items())]
    reasons: dict[str, int] = {}
    for r in manifest["rejected"]:
        kind = r["reason"].split(":")[0].split(" (")[0].split(" of ")[0]
        reasons[kind] = reasons.get(kind, 0) + 1
    lines += [f"rejected, {kind}: {n}" for kind, n in sorted(reasons.items())]
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point."""
    p = argparse.ArgumentParser(prog="python -m sgformer_hloc.train.data.collect", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--from", dest="sources", required=True, nargs="+", metavar="DIR",
                   help="folders (or files) to collect from, walked recursively")
    p.add_argument("--out", required=True, metavar="FOLDER", help="output folder (created; reruns add to it)")
    p.add_argument("--min-side", type=int, default=480,
                   help="reject images whose short side is below this (default: %(default)s px)")
    p.add_argument("--max-side", type=int, default=1024,
                   help="resize so that the long side is at most this, never upscaling (default: %(default)s px)")
    p.add_argument("--max-images", type=int, default=None, metavar="N",
                   help="stop at N photographs in the folder (default: no limit)")
    for key, help_ in (("min_colours", "distinct 5-bit colours at least (colour images)"),
                       ("min_gray_levels", "distinct gray levels at least"),
                       ("min_grad", "mean Sobel gradient magnitude at least"),
                       ("max_flat", f"fraction of 8x8 blocks with std < {FLAT_STD} at most"),
                       ("min_channel_corr", "R/G/B correlation of the fine detail at least")):
        p.add_argument("--" + key.replace("_", "-"), type=float, default=DEFAULT_THRESHOLDS[key],
                       help=f"photograph test: {help_} (default: %(default)g)")
    p.add_argument("--hash-distance", type=int, default=10,
                   help="duplicates: perceptual-hash Hamming distance at most (default: %(default)s of 64 bits)")
    p.add_argument("--exclude", nargs="+", default=[], metavar="NAME",
                   help="also refuse paths with a component containing NAME (case-insensitive), "
                        f"besides the reserved {', '.join(RESERVED_NAMES)} and scikit-image's data")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bars")
    p.add_argument("--log-level", default="info", help="logging level (default: %(default)s)")
    args = p.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper()), format="%(levelname)s %(name)s: %(message)s")
    thresholds = {key: getattr(args, key) for key in DEFAULT_THRESHOLDS}
    manifest = collect(args.sources, args.out, args.min_side, args.max_side, args.max_images, thresholds,
                       args.hash_distance, exclude=args.exclude, progress=False if args.no_progress else None)
    for line in summarize(manifest):
        logger.info("%s", line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
