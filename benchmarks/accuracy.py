"""Accuracy of the shipped weights against OpenCV SIFT and the shipped LoFTR baseline, in one run
on the same pairs.

1. Held-out HPatches-format sequences generated from photographs that no shipped weights saw in
   training, two sets:
   - ``photos``: the real photographs of ../shared/data/aachen_subset and ../shared/data/maupertuis
     (1024-1919 px: like HPatches, the 640x480 views are sampled near the photos' own resolution);
   - ``skimage``: scikit-image's bundled photographs (`pip install scikit-image`, BSD; 191-1000 px,
     so the 640x480 views are blurry up-samplings, up to 6.7x -- a harder, less HPatches-like set).
   MMA@1/3/5, homography accuracy, match counts, through `pipelines/hpatches.py`.
2. The real validation set (``--validation``, default ../shared/data/posed and runs/validation, the
   scenes that ``python -m pipelines.build_posed`` makes): every posed scene and the pooled pairs,
   pose AUC@5/10/20 with 95 % bootstrap intervals and the paired AUC@10 difference of every method
   against the first, through ``pipelines/posed.py`` (longest side 640). Never trained on.
3. Real pose sets from ../shared/data when present: the MegaDepth sample pair (pose error, through
   `pipelines/megadepth.py`), adjacent views of Middlebury's templeSparseRing and every pair of
   maupertuis' four drone photos against its COLMAP reference model (pose AUC with the metrics
   module's LoFTR protocol). Never trained on.
4. Columns: the shipped SGFormer weights, OpenCV SIFT, the shipped LoFTR baseline, and the
   pretrained sparse baselines (`disk_lg`, `aliked_lg`, `xfeat`) when their wheels are installed.

The match thresholds are fixed in the confs before evaluating (0.2 for both networks, the default).

    python benchmarks/accuracy.py --outputs outputs/accuracy [--methods sgformer,sift,loftr:PATH]
    python benchmarks/accuracy.py --outputs outputs/validation --sets none --pose-sets none   # the validation set only
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # `pipelines` from the checkout

from pipelines import hpatches, megadepth, posed  # noqa: E402
from sgformer_hloc import baselines, matchers, metrics, synthetic  # noqa: E402
from sgformer_hloc.images import read_image  # noqa: E402

logger = logging.getLogger("benchmarks.accuracy")
SHARED = REPO.parent / "shared" / "data"
VALIDATION = (SHARED / "posed", REPO / "runs" / "validation")
LOFTR_BASELINE = REPO / "sgformer_hloc" / "weights" / "loftr_tiny.pt"
DEFAULT_METHODS = (["sgformer", "sift"] + ([f"loftr:{LOFTR_BASELINE.relative_to(REPO)}"] if LOFTR_BASELINE.is_file() else [])
                   + [b for b in ("disk_lg", "aliked_lg", "xfeat") if baselines.available(b)])
# scikit-image photographs used as held-out scenes (natural images with texture; not in training)
SKIMAGE_SCENES = ("astronaut.png", "brick.png", "camera.png", "chelsea.png", "coffee.png", "grass.png",
                  "gravel.png", "rocket.jpg", "hubble_deep_field.jpg", "motorcycle_left.png", "page.png",
                  "coins.png")


def held_out_textures(name: str) -> tuple[list[np.ndarray] | None, str]:
    """The textures of held-out set ``name`` ("photos" or "skimage") and a description; None when
    its source is missing."""
    if name == "photos":
        folders = [SHARED / "aachen_subset" / "images_upright", SHARED / "maupertuis" / "images"]
        if not all(f.is_dir() for f in folders):
            return None, "aachen_subset / maupertuis photographs (not found)"
        textures = [t for f in folders for t in synthetic.load_textures(f, max_size=2048)]
        return textures, f"{len(textures)} real photographs of aachen_subset and maupertuis"
    try:
        import skimage
    except ImportError:
        return None, "scikit-image photographs (scikit-image not installed)"
    folder = Path(skimage.__file__).parent / "data"
    textures = [read_image(folder / n, grayscale=False) for n in SKIMAGE_SCENES if (folder / n).is_file()]
    return textures or None, f"scikit-image photographs ({', '.join(SKIMAGE_SCENES)})"


def read_temple(folder: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """templeSR_par.txt: `name k11..k33 r11..r33 t1 t2 t3`, P = K [R t] -> {name: (K, T_w2c)}."""
    cams = {}
    lines = (folder / "templeSR_par.txt").read_text().split("\n")[1:]
    for line in lines:
        parts = line.split()
        if len(parts) != 22:
            continue
        vals = np.array(parts[1:], np.float64)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = vals[9:18].reshape(3, 3), vals[18:21]
        cams[parts[0]] = (vals[:9].reshape(3, 3), T)
    return cams


def read_colmap_cameras(folder: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """A COLMAP model (text or binary) -> {image name: (K, T_w2c)} (pinhole part of the camera)."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(folder))
    cams = {}
    for image in rec.images.values():
        T = np.eye(4)
        T[:3] = image.cam_from_world().matrix()
        cams[image.name] = (rec.cameras[image.camera_id].calibration_matrix(), T)
    return cams


def real_pose_sets() -> dict[str, tuple[Path, list[tuple[str, str]], dict]]:
    """The real pose sets present under ../shared/data: name -> (image folder, pairs, cameras)."""
    sets = {}
    temple = SHARED / "middlebury_temple"
    if (temple / "templeSR_par.txt").is_file():
        names = sorted(read_temple(temple))[:11]  # 1-11 upright; 12-16 are upside down
        sets["temple"] = (temple, list(zip(names[:-1], names[1:])), read_temple(temple))
    maup = SHARED / "maupertuis"
    if (maup / "reconstruction").is_dir():
        cams = read_colmap_cameras(maup / "reconstruction")
        names = sorted(cams)
        sets["maupertuis"] = (maup / "images", [(a, b) for i, a in enumerate(names) for b in names[i + 1:]], cams)
    return sets


def pose_auc(folder: Path, pairs: list[tuple[str, str]], cams: dict, specs: list[str], desc: str,
             resize_max: int = 1024) -> dict[str, dict]:
    """Relative pose error of each pair (essential matrix, LoFTR's protocol) and its AUC@5/10/20;
    every method sees images of at most ``resize_max`` px (keypoints back in original pixels)."""
    results = {}
    for spec in specs:
        matcher = matchers.load(spec, resize_max=resize_max)
        errors, counts = [], []
        for a, b in tqdm(pairs, desc=f"{desc} {spec}", leave=False):
            im0, im1 = read_image(folder / a, grayscale=False), read_image(folder / b, grayscale=False)
            out = matcher.match(im0, im1)
            (K0, T0), (K1, T1) = cams[a], cams[b]
            T_0to1 = T1 @ np.linalg.inv(T0)
            # hloc frame (integer centres) -> the pixel frame of the reference K (+0.5, COLMAP-like)
            est = metrics.estimate_pose(out["keypoints0"] + 0.5, out["keypoints1"] + 0.5, K0, K1)
            errors.append(metrics.pose_error(T_0to1, *(est[:2] if est else (None, None))))
            counts.append(len(out["scores"]))
        auc = metrics.pose_auc(errors, (5, 10, 20))
        results[spec] = {"auc": {f"{k:g}": v for k, v in auc.items()}, "errors": errors,
                         "mean_matches": float(np.mean(counts))}
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--outputs", type=Path, default=REPO / "outputs" / "accuracy")
    parser.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                        help="matcher specs (default: sgformer = the shipped demo weights, sift, and the "
                             "shipped LoFTR baseline when present: %(default)s)")
    parser.add_argument("--sets", default="photos,skimage",
                        help="held-out texture sets, or 'none' for the real pose sets only (default: %(default)s)")
    parser.add_argument("--sequences", type=int, default=6, help="held-out i_ and v_ sequences each (default: 6)")
    parser.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    parser.add_argument("--validation", type=Path, nargs="*", default=[v for v in VALIDATION if v.is_dir()],
                        help="posed scenes or folders of them, pooled (default: ../shared/data/posed and "
                             "runs/validation where present; the flag with no folder skips it)")
    parser.add_argument("--pose-sets", choices=("all", "none"), default="all",
                        help="the MegaDepth sample pair, the temple and maupertuis (default: all)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    specs = args.methods.split(",")

    for name in [n for n in args.sets.split(",") if n and n != "none"]:
        textures, source = held_out_textures(name)
        if textures is None:
            logger.warning("Skipping the %s set: %s", name, source)
            continue
        data = args.outputs / f"hpatches_{name}"
        if not data.exists():
            synthetic.write_hpatches_dataset(data, args.sequences, args.sequences, tuple(args.size), seed=2024,
                                             textures=textures)
        res = hpatches.main(data, args.outputs / f"hpatches_{name}_results", specs, short_side=480)
        print(f"\n## Held-out HPatches-format pairs, {name}: {source}, {args.size[0]}x{args.size[1]}\n")
        print(res["table"])

    if args.validation:
        res = posed.main(args.validation, args.outputs / "validation", specs)
        print("\n## Real validation set (posed scenes)\n")
        print(res["table"])
    if args.pose_sets == "none":
        return
    mega = SHARED / "megadepth_sample"
    if (mega / "sample.npz").is_file():
        res = megadepth.main(mega, args.outputs / "megadepth_sample", specs, scene_info=mega / "sample.npz")
        print("\n## Real MegaDepth sample pair (../shared/data/megadepth_sample)\n")
        print(res["table"])
    titles = {"temple": "Middlebury templeSparseRing, 10 adjacent upright pairs",
              "maupertuis": "maupertuis, all 6 pairs of its 4 drone photos (COLMAP reference model)"}
    for name, (folder, pairs, cams) in real_pose_sets().items():
        res = pose_auc(folder, pairs, cams, specs, name)
        print(f"\n## {titles[name]}: pose AUC@5/10/20 (LoFTR protocol)\n")
        print("| method | AUC@5 | AUC@10 | AUC@20 | median error (deg) | matches/pair |")
        print("|---|---|---|---|---|---|")
        for spec, r in res.items():
            a = r["auc"]
            print(f"| {spec} | {100 * a['5']:.1f} | {100 * a['10']:.1f} | {100 * a['20']:.1f} | "
                  f"{np.median(r['errors']):.2f} | {r['mean_matches']:.0f} |")


if __name__ == "__main__":
    main()
