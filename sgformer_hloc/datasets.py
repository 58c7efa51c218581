"""On-disk readers of the evaluation datasets that several jobs read (hpatches, megadepth,
divergence): HPatches sequence folders and MegaDepth-1500 scene_info files. Errors are
:class:`sgformer_hloc.errors.DatasetError` naming what is missing.

- **HPatches** (D2-Net / immatch protocol, ``notes/loftr-protocols.md`` section 9): sequence
  folders ``i_*`` (illumination) and ``v_*`` (viewpoint) with ``1.ppm .. 6.ppm`` and
  ``H_1_2 .. H_1_6`` (:func:`find_sequences`, :func:`read_homography`, :func:`is_hpatches`); the
  eight sequences D2-Net drops for their size (:data:`HPATCHES_OVERSIZED`) are skipped unless
  ``keep_oversized``.
- **MegaDepth** (LoFTR's test index, ``notes/loftr-protocols.md`` section 6): scene_info files
  (pickled dicts or npz archives with ``image_paths``, ``intrinsics``, ``poses`` world-to-camera,
  ``pair_infos``) and the list ``megadepth_test_1500.txt`` (:func:`find_scene_info`,
  :func:`load_scene_info`, :func:`read_megadepth_pairs` -> :class:`PairInfo`).
- **Posed scenes** (the real relative-pose validation sets): one folder per scene with ``images/``,
  ``cameras.txt`` (``name fx fy cx cy r11 .. r33 t1 t2 t3``: pinhole intrinsics in pixels of the
  stored image, OpenCV / hloc pixel convention with the top-left pixel centre at (0, 0), and the
  world-to-camera pose ``x_cam = R x_world + t``) and ``pairs.txt`` (``nameA nameB`` a line)
  (:func:`find_posed_scenes`, :func:`read_posed_cameras`, :func:`read_posed_pairs` ->
  :class:`PairInfo`; :func:`write_posed_scene` writes the format).

Moved here from ``pipelines/hpatches.py`` and ``pipelines/megadepth.py``.
"""

from __future__ import annotations

import logging
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import geometry as geo
from . import io as hio
from .errors import DatasetError

logger = logging.getLogger(__name__)

HPATCHES_NUM_IMAGES = 6
# D2-Net's list of the sequences with images larger than 1600x1200
HPATCHES_OVERSIZED = ("i_contruction", "i_crownnight", "i_dc", "i_pencils", "i_whitebuilding",
                      "v_artisans", "v_astronautis", "v_talent")
MEGADEPTH_LIST_NAME = "megadepth_test_1500.txt"
SCENE_INFO_KEYS = ("image_paths", "intrinsics", "poses", "pair_infos")


# =============================================================================================
# HPatches
# =============================================================================================
def is_hpatches(root: Path) -> bool:
    """Whether ``root`` holds HPatches sequence folders (``i_*/``, ``v_*/``)."""
    return root.is_dir() and any(d.is_dir() and d.name[:2] in ("i_", "v_") for d in root.iterdir())


def find_sequences(root: Path, keep_oversized: bool = False, num_images: int = HPATCHES_NUM_IMAGES
                   ) -> list[Path]:
    """Validated HPatches sequence folders (sorted); :class:`DatasetError` naming what is missing."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"HPatches folder not found: {root}")
    seqs = sorted(d for d in root.iterdir() if d.is_dir() and d.name[:2] in ("i_", "v_"))
    if not seqs:
        inner = [d for d in root.iterdir() if d.is_dir() and any(s.name[:2] in ("i_", "v_") for s in d.iterdir()
                                                                     if s.is_dir())]
        hint = f" (did you mean {inner[0]}?)" if inner else ""
        raise DatasetError(
            f"{root} holds no HPatches sequence folder: expected i_*/ and v_*/ folders, each with "
            f"1.ppm..{num_images}.ppm and H_1_2..H_1_{num_images}{hint}")
    dropped = [s.name for s in seqs if s.name in HPATCHES_OVERSIZED]
    if dropped and not keep_oversized:
        logger.info("Skipping %d oversized sequences (D2-Net protocol): %s", len(dropped), ", ".join(dropped))
        seqs = [s for s in seqs if s.name not in HPATCHES_OVERSIZED]
    problems = []
    for seq in tqdm(seqs, desc="check sequences", unit="seq", leave=False):
        names = [f"{k}.ppm" for k in range(1, num_images + 1)] + [f"H_1_{k}" for k in range(2, num_images + 1)]
        missing = [n for n in names if not (seq / n).is_file()]
        if missing:
            problems.append(f"{seq.name}: missing {', '.join(missing)}")
    if problems:
        more = f" (and {len(problems) - 10} more sequences)" if len(problems) > 10 else ""
        raise DatasetError(f"{root}: incomplete HPatches sequences: " + "; ".join(problems[:10]) + more)
    if not seqs:
        raise DatasetError(f"{root}: only oversized sequences, all skipped (use --keep-oversized)")
    return seqs


def read_homography(path: Path) -> np.ndarray:
    """A sequence's ``H_1_k`` (image 1 -> image k, original pixels)."""
    try:
        H = np.loadtxt(path, dtype=np.float64)
    except ValueError as err:
        raise DatasetError(f"{path}: not a 3x3 homography ({err})") from None
    if H.shape != (3, 3) or not np.all(np.isfinite(H)):
        raise DatasetError(f"{path}: not a 3x3 homography (shape {H.shape})")
    return H


# =============================================================================================
# MegaDepth
# =============================================================================================
@dataclass
class PairInfo:
    """A MegaDepth pair: image paths (None when missing), intrinsics, relative pose, overlap."""

    scene: str
    key: tuple[str, str]  # image_paths entries, the cache key
    path0: Path | None  # None = image missing
    path1: Path | None
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray
    overlap: float
    depth0: Path | None = None  # depth h5 files when present (used by the divergence job)
    depth1: Path | None = None
    # added to hloc keypoints to reach the pixel frame of K: COLMAP's (MegaDepth), 0 for OpenCV's (posed)
    keypoint_offset: float = geo.HLOC_TO_COLMAP

    @property
    def has_images(self) -> bool:
        return self.path0 is not None and self.path1 is not None


def load_scene_info(path: Path) -> dict:
    """A LoFTR scene_info (pickled dict or npz archive) as a dict; errors name the missing keys."""
    try:
        data = np.load(path, allow_pickle=True)
    except (OSError, ValueError, pickle.UnpicklingError) as err:
        raise DatasetError(f"{path}: not a scene_info file ({err})") from None
    if hasattr(data, "files"):
        data = {k: data[k] for k in data.files}
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: not a scene_info file (a {type(data).__name__}, expected a dict)")
    missing = [k for k in SCENE_INFO_KEYS if k not in data]
    if missing:
        raise DatasetError(f"{path}: scene_info lacks {', '.join(missing)} (has {', '.join(sorted(data))})")
    return data


_SKIP_DIRS = {"Undistorted_SfM", "phoenix", "depth_undistorted", "images"}


def find_scene_info(dataset: Path, scene_info: Path | None = None) -> list[Path]:
    """The scene_info npz files to evaluate: ``scene_info`` a list file, a folder (its
    ``megadepth_test_1500.txt`` if present, else every ``*.npz`` in it) or one npz file; by default
    the list is looked for in ``dataset`` and its sub-folders, then npz files there."""
    def from_list(path: Path) -> list[Path]:
        stems = [s.strip() for s in path.read_text().split() if s.strip()]
        files = [path.parent / (s if s.endswith(".npz") else f"{s}.npz") for s in stems]
        missing = [f.name for f in files if not f.is_file()]
        if missing:
            raise DatasetError(f"{path} lists scene_info files missing from {path.parent}: {', '.join(missing)}")
        if not files:
            raise DatasetError(f"{path} lists no scene_info file")
        return files

    def from_dir(folder: Path) -> list[Path] | None:
        if (folder / MEGADEPTH_LIST_NAME).is_file():
            return from_list(folder / MEGADEPTH_LIST_NAME)
        files = sorted(folder.glob("*.npz"))
        return files or None

    if scene_info is not None:
        scene_info = Path(scene_info)
        if scene_info.is_file():
            return from_list(scene_info) if scene_info.suffix == ".txt" else [scene_info]
        if scene_info.is_dir():
            files = from_dir(scene_info)
            if files:
                return files
            raise DatasetError(f"{scene_info} holds neither {MEGADEPTH_LIST_NAME} nor any *.npz scene_info file")
        raise DatasetError(f"scene_info not found: {scene_info}")
    if not dataset.is_dir():
        raise DatasetError(f"MegaDepth data root not found: {dataset}")
    if (dataset / MEGADEPTH_LIST_NAME).is_file():
        return from_list(dataset / MEGADEPTH_LIST_NAME)
    subdirs = sorted(d for d in dataset.iterdir() if d.is_dir() and d.name not in _SKIP_DIRS)
    for sub in subdirs:
        if (sub / MEGADEPTH_LIST_NAME).is_file():
            return from_list(sub / MEGADEPTH_LIST_NAME)
    for folder in [dataset] + subdirs:
        files = sorted(folder.glob("*.npz"))
        if files:
            return files
    raise DatasetError(
        f"{dataset}: no MegaDepth index found: expected {MEGADEPTH_LIST_NAME} (with the scene_info npz files "
        f"beside it) in {dataset} or one of its sub-folders, or *.npz scene_info files there; or pass --scene-info")


def read_megadepth_pairs(dataset: str | Path, scene_info: str | Path | None = None) -> tuple[list[PairInfo], dict]:
    """Every pair listed by the scene_info files (deduplicated) with its calibration, and counts.
    ``image_paths`` are relative to ``dataset`` (the data root; also tried relative to the npz's
    folder).

    Returns ``(pairs, stats)``; ``pairs[i].has_images`` tells whether both images exist.
    """
    dataset = Path(dataset)
    files = find_scene_info(dataset, scene_info)
    pairs, seen, incomplete = [], set(), 0
    listed = 0
    for path in tqdm(files, desc="read scene_info", unit="file", leave=False):
        info = load_scene_info(path)
        scene = path.stem
        roots = [dataset, path.parent]
        exists: dict[str, Path | None] = {}

        def locate(rel: str) -> Path | None:
            if rel not in exists:
                exists[rel] = next((r / rel for r in roots if (r / rel).is_file()), None)
            return exists[rel]

        for entry in info["pair_infos"]:
            listed += 1
            idx = np.asarray(entry[0]).astype(int).ravel()
            i0, i1 = int(idx[0]), int(idx[1])
            p0, p1 = info["image_paths"][i0], info["image_paths"][i1]
            K0, K1 = info["intrinsics"][i0], info["intrinsics"][i1]
            T0, T1 = info["poses"][i0], info["poses"][i1]
            if any(v is None for v in (p0, p1, K0, K1, T0, T1)):
                incomplete += 1
                continue
            key = (str(p0), str(p1))
            if key in seen:
                continue
            seen.add(key)
            depths = info.get("depth_paths")
            d0, d1 = (locate(str(depths[i])) if depths is not None and depths[i] is not None else None
                      for i in (i0, i1))
            pairs.append(PairInfo(scene, key, locate(str(p0)), locate(str(p1)), np.asarray(K0, np.float64),
                                  np.asarray(K1, np.float64),
                                  geo.relative_pose(np.asarray(T0, np.float64), np.asarray(T1, np.float64)),
                                  float(entry[1]), d0, d1))
    stats = {"scene_info_files": [str(f) for f in files], "listed_pairs": listed, "unique_pairs": len(pairs),
             "pairs_with_images": sum(p.has_images for p in pairs),
             "pairs_missing_images": sum(not p.has_images for p in pairs),
             "pairs_without_calibration": incomplete, "scenes": sorted({p.scene for p in pairs})}
    return pairs, stats


# =============================================================================================
# Posed scenes
# =============================================================================================
POSED_CAMERAS, POSED_PAIRS, POSED_IMAGES = "cameras.txt", "pairs.txt", "images"
POSED_HEADER = ("# name fx fy cx cy r11 r12 r13 r21 r22 r23 r31 r32 r33 t1 t2 t3 (world-to-camera "
                "x_cam = R x_world + t, OpenCV axes, pixels of images/<name>, top-left pixel centre at 0,0)")


def is_posed_scene(folder: Path) -> bool:
    """Whether ``folder`` is one posed scene (``cameras.txt``, ``pairs.txt`` and ``images/``)."""
    folder = Path(folder)
    return all((folder / f).exists() for f in (POSED_CAMERAS, POSED_PAIRS, POSED_IMAGES))


def find_posed_scenes(root: str | Path) -> list[Path]:
    """``root`` itself when it is a posed scene, else its sub-folders that are (sorted)."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"Posed scene folder not found: {root}")
    if is_posed_scene(root):
        return [root]
    scenes = sorted(d for d in root.iterdir() if d.is_dir() and is_posed_scene(d))
    if not scenes:
        raise DatasetError(f"{root}: neither a posed scene nor a folder of them (each needs {POSED_IMAGES}/, "
                           f"{POSED_CAMERAS} and {POSED_PAIRS})")
    return scenes


def read_posed_cameras(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``cameras.txt`` -> ``{name: (K 3x3, T_w2c 4x4)}``; bad lines raise naming the line."""
    path = Path(path)
    cams, bad, first = {}, [], {}
    for lineno, raw in enumerate(hio.read_text(path, "cameras file").splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.rsplit(maxsplit=16)  # the name may hold spaces; the 16 numbers may not
        try:
            if len(parts) != 17:
                raise ValueError(f"{len(parts)} fields")
            v = np.array([float(x) for x in parts[1:]])
            if not np.all(np.isfinite(v)) or v[0] <= 0 or v[1] <= 0:
                raise ValueError("non-finite values or a focal length <= 0")
            R = v[4:13].reshape(3, 3)
            if abs(np.linalg.det(R) - 1) > 1e-3 or np.abs(R @ R.T - np.eye(3)).max() > 1e-3:
                raise ValueError("r11..r33 is not a rotation")
            if parts[0] in first:  # never let the last line win silently
                raise ValueError(f"{parts[0]} listed again (first on line {first[parts[0]]})")
        except ValueError as err:
            bad.append(f"{path}:{lineno}: {err}")
            continue
        first[parts[0]] = lineno
        cams[parts[0]] = (geo.intrinsics_matrix(*v[:4]), geo.pose_matrix(R, v[13:16]))
    if bad:
        more = f" (and {len(bad) - 5} more)" if len(bad) > 5 else ""
        raise DatasetError("Bad camera lines (expected 'name fx fy cx cy r11 .. r33 t1 t2 t3'): "
                           + "; ".join(bad[:5]) + more)
    if not cams:
        raise DatasetError(f"No cameras in {path}")
    return cams


def read_posed_pairs(root: str | Path) -> tuple[list[PairInfo], dict]:
    """Every pair of every posed scene under ``root`` (:func:`find_posed_scenes`).

    Keys are ``scene/images/name`` relative to ``root``'s scenes' parent, so pooled scenes never
    collide; a pair naming an image without a camera raises, a missing image file leaves
    ``path0`` / ``path1`` None. Returns ``(pairs, stats)`` with per-scene pair counts.
    """
    scenes = find_posed_scenes(root)
    pairs, per_scene = [], {}
    for folder in scenes:
        cams = read_posed_cameras(folder / POSED_CAMERAS)
        listed = hio.unique_pairs(hio.parse_pairs(folder / POSED_PAIRS))
        unknown = sorted({n for p in listed for n in p if n not in cams})
        if unknown:
            raise DatasetError(f"{folder / POSED_PAIRS} names images without a line in {POSED_CAMERAS}: "
                               f"{', '.join(unknown[:10])}")
        for a, b in listed:
            (K0, T0), (K1, T1) = cams[a], cams[b]
            p0, p1 = folder / POSED_IMAGES / a, folder / POSED_IMAGES / b
            key = (f"{folder.name}/{POSED_IMAGES}/{a}", f"{folder.name}/{POSED_IMAGES}/{b}")
            pairs.append(PairInfo(folder.name, key, p0 if p0.is_file() else None, p1 if p1.is_file() else None,
                                  K0, K1, geo.relative_pose(T0, T1), float("nan"), keypoint_offset=0.0))
        per_scene[folder.name] = len(listed)
    if len(set(per_scene)) < len(scenes):
        raise DatasetError(f"{root}: two posed scenes share a folder name")
    stats = {"scenes": per_scene, "unique_pairs": len(pairs), "pairs_with_images": sum(p.has_images for p in pairs),
             "pairs_missing_images": sum(not p.has_images for p in pairs), "roots": [str(s) for s in scenes]}
    return pairs, stats


def write_posed_scene(folder: str | Path, cameras: dict[str, tuple[np.ndarray, np.ndarray]],
                      pairs: list[tuple[str, str]], source: str | None = None) -> Path:
    """Write ``cameras.txt`` and ``pairs.txt`` (and ``SOURCE.txt`` when given) of a posed scene
    whose images are (or will be) in ``folder/images``; ``cameras`` as :func:`read_posed_cameras`
    returns them. Atomic per file."""
    folder = Path(folder)
    (folder / POSED_IMAGES).mkdir(parents=True, exist_ok=True)
    lines = [POSED_HEADER]
    for name, (K, T) in cameras.items():
        vals = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *np.asarray(T)[:3, :3].ravel(), *np.asarray(T)[:3, 3]]
        lines.append(" ".join([name] + [f"{v:.10g}" for v in vals]))
    hio.write_text_atomic(folder / POSED_CAMERAS, "\n".join(lines) + "\n")
    hio.write_pairs(folder / POSED_PAIRS, pairs)
    if source is not None:
        hio.write_text_atomic(folder / "SOURCE.txt", source.rstrip() + "\n")
    return folder
