"""The inputs of mapping: the photos of a folder, their pairs, and the COLMAP database of verified
matches (dense or sparse-baseline matches imported, or pycolmap's own SIFT), seeded so that the
same input gives the same database."""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import pycolmap

from .. import colmap, retrieval
from .. import io as hio
from ..errors import ReconstructionError
from .options import reader_options, verification_options

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")
PAIR_STRATEGIES = ("auto", "exhaustive", "sequential", "retrieval")


def list_images(image_dir: Path, image_list: Path | Sequence[str] | None = None) -> list[str]:
    """Image names relative to ``image_dir`` (recursive, sorted), or the given list (checked)."""
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise ReconstructionError(f"Image folder not found: {image_dir}")
    if image_list is not None:
        names = ([line.strip() for line in Path(image_list).read_text().splitlines() if line.strip()]
                 if isinstance(image_list, (str, Path)) else list(image_list))
        missing = [n for n in names if not (image_dir / n).is_file()]
        if missing:
            raise ReconstructionError(f"{len(missing)} listed images are missing in {image_dir}: {missing[:10]}")
        return list(dict.fromkeys(names))
    names = sorted(p.relative_to(image_dir).as_posix() for p in image_dir.rglob("*")
                   if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
    if len(names) < 2:
        raise ReconstructionError(f"{image_dir} holds {len(names)} images ({', '.join(IMAGE_EXTENSIONS)}); "
                                  "SfM needs at least 2")
    return names


def make_pairs(names: Sequence[str], strategy: str, image_dir: Path, outputs: Path,
               num_matched: int = 20, overlap: int = 10, loop: bool = False,
               exhaustive_max: int = 40, seed: int = 0) -> tuple[list[tuple[str, str]], str]:
    """(unique pairs, strategy used)."""
    if strategy not in PAIR_STRATEGIES:
        raise ReconstructionError(f"--pairs must be one of {PAIR_STRATEGIES}, not {strategy!r}")
    if strategy == "auto":
        strategy = "exhaustive" if len(names) <= exhaustive_max else "retrieval"
    if strategy == "exhaustive":
        pairs = retrieval.exhaustive_pairs(names)
    elif strategy == "sequential":
        pairs = retrieval.sequential_pairs(names, overlap, quadratic=False, loop=loop)
    else:
        pairs = retrieval.retrieve(image_dir, names, names, min(num_matched, len(names) - 1),
                                   descriptors=outputs / "global-vlad.h5", seed=seed)
    return hio.unique_pairs(pairs), strategy


def database_sgformer(database: Path, image_dir: Path, names: Sequence[str], pairs_path: Path,
                      features: Path, matches: Path, camera_mode: str, camera_model: str,
                      seed: int, camera_params: str | None = None) -> dict[str, float]:
    """The database of dense (or sparse-baseline) matches + seeded verification; returns the wall
    time (s) of the import and of the verification."""
    t0 = time.perf_counter()
    colmap.create_empty_db(database)
    ids = colmap.import_images(database, image_dir, camera_mode, names,
                               options=reader_options(camera_model, camera_params))
    missing = [n for n in names if n not in ids]
    if missing:
        raise ReconstructionError(f"COLMAP could not import {len(missing)} images: {missing[:10]}")
    colmap.import_features({n: ids[n] for n in names}, database, features)
    colmap.import_matches(ids, database, pairs_path, matches)
    t1 = time.perf_counter()
    colmap.verify_ransac(database, pairs_path, options=verification_options(seed))
    return {"import": t1 - t0, "verification": time.perf_counter() - t1}


def database_sift(database: Path, image_dir: Path, names: Sequence[str], pairs_path: Path,
                  camera_mode: str, camera_model: str, seed: int, num_threads: int = -1,
                  camera_params: str | None = None) -> dict[str, float]:
    """pycolmap SIFT extraction + matching of the listed pairs + seeded verification; returns the
    wall time (s) of each. Matching and verification run one after the other (the matcher's own
    verification skipped, then ``pycolmap.verify_matches`` with the same options, which gives the
    same geometries: checked pair by pair on the rendered facade set) so that each has its time."""
    colmap.create_empty_db(database)
    mode = getattr(pycolmap.CameraMode, camera_mode.upper())
    t0 = time.perf_counter()
    with colmap.quiet_colmap():
        pycolmap.extract_features(
            str(database), str(image_dir), image_names=list(names), camera_mode=mode,
            reader_options=pycolmap.ImageReaderOptions(reader_options(camera_model, camera_params)),
            extraction_options=pycolmap.FeatureExtractionOptions({"num_threads": num_threads}),
            device=pycolmap.Device.cpu)
        t1 = time.perf_counter()
        with colmap.colmap_pairs_file(database, pairs_path) as colmap_pairs:  # names with spaces
            pycolmap.match_image_pairs(
                str(database),
                matching_options=pycolmap.FeatureMatchingOptions({"num_threads": num_threads,
                                                                  "skip_geometric_verification": True}),
                pairing_options=pycolmap.ImportedPairingOptions({"match_list_path": str(colmap_pairs)}),
                device=pycolmap.Device.cpu)
    t2 = time.perf_counter()
    ids = colmap.get_image_ids(database)
    missing = [n for n in names if n not in ids]
    if missing:
        raise ReconstructionError(f"COLMAP could not import {len(missing)} images: {missing[:10]}")
    colmap.verify_ransac(database, pairs_path, options=verification_options(seed))
    return {"extraction": t1 - t0, "matching": t2 - t1, "verification": time.perf_counter() - t2}


def verified_pairs(database: Path) -> list[tuple[int, int, int]]:
    """(id0, id1, inliers) of the verified pairs, most inliers first (ties by ids)."""
    with colmap.open_database(database) as db:
        out = [(a, b, len(g.inlier_matches)) for a, b, g in colmap.verified_two_view_geometries(db)]
    return sorted(out, key=lambda x: (-x[2], x[0], x[1]))
