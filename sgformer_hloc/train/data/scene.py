"""One scene's photos, from a folder the user already has, ready for the teacher labeller.

``python -m sgformer_hloc.train.data.scene --from CLONE/images --out TRAIN/SCENE [--every K] [--max-side 1600] [--order exif]``

The source is an image folder of a cloned repository (a photogrammetry sample set, a video's
frames); nothing is downloaded. The photos go to ``OUT/images`` and a ``OUT/SOURCE.txt`` says what
was done, so that :mod:`.teacher` labels the pairs of ``OUT/images`` and a new machine rebuilds the
same folder with the same command:

- ``--every K``: every K-th image in name order (video frames: K times the baseline, 1/K the pairs);
- ``--max-side S``: decoded (JPEG EXIF orientation applied), scaled to a longest side of at most S
  with ``cv2.INTER_AREA`` and written as JPEG quality 95 (a 12-megapixel drone photo is decoded once
  here instead of at every training sample); without it the files are copied byte for byte;
- ``--order exif``: images renamed ``NNN_<name>`` in the order of the first EXIF date of each
  file (phone photos named by UUID come out in capture order, so that ``--window`` pairs
  neighbours); files without one come first, in name order.

Reserved evaluation sets are refused by name (:func:`.collect.reserved_reason`), and so are this
project's pose sets (:data:`.constants.EVALUATION_SETS`).
"""

from __future__ import annotations

import argparse
import logging
import re
import shutil
from pathlib import Path
from typing import Any

from ... import argtypes as A
from ... import datasets
from ... import io as hio
from ...errors import DatasetError
from .collect import read_color, reserved_reason, resize_long_side, write_jpeg
from .constants import EVALUATION_SETS, IMAGE_EXTENSIONS
from .homography import list_images

logger = logging.getLogger(__name__)

#: an EXIF date ("YYYY:MM:DD HH:MM:SS"), searched in a file's first bytes
EXIF_DATE = re.compile(rb"(\d{4}:\d\d:\d\d \d\d:\d\d:\d\d)")
EXIF_BYTES = 65536
#: the stamp of this tool's scene folders (:func:`sgformer_hloc.io.write_stamp`)
SCENE_JOB = "train.data.scene"


def exif_date(path: Path) -> str | None:
    """The first EXIF date string in ``path``'s first 64 kB (the APP1 block of a JPEG), or None."""
    with open(path, "rb") as f:
        m = EXIF_DATE.search(f.read(EXIF_BYTES))
    return m.group(1).decode() if m else None


def check_not_validation(source: Path) -> None:
    """Refuse the photos of a posed validation scene (a scene's ``images/``, or a folder that the
    validation scenes under :data:`.multiview.DEFAULT_VALIDATION` were built from), as
    :mod:`.multiview` does: a scene is either validation or training, never both."""
    from .multiview import DEFAULT_VALIDATION, validation_photo_folders

    if datasets.is_posed_scene(source.resolve().parent) or source.resolve() in validation_photo_folders(
            DEFAULT_VALIDATION):
        raise DatasetError(f"{source}: the photos of a validation scene; a scene is either validation or "
                           "training, never both")


def _targets(source: Path, files: list[Path], max_side: int | None, order: str) -> dict[str, Path]:
    """{file name in OUT/images: its source}; two sources that flatten (``a/b.jpg``, ``a_b.jpg``)
    or re-encode (``x.jpg``, ``x.png``) to one name are refused, naming both."""
    out: dict[str, Path] = {}
    for i, src in enumerate(files):
        name = src.relative_to(source).as_posix().replace("/", "_")
        name = f"{i:03d}_{name}" if order == "exif" else name
        name = Path(name).with_suffix(".jpg").name if max_side else name
        if name in out:
            raise DatasetError(f"{out[name]} and {src} would both be written as {name}: rename one of them")
        out[name] = src
    return out


def prepare_scene(source: str | Path, out: str | Path, every: int = 1, max_side: int | None = None,
                  order: str = "name", note: str = "") -> dict[str, Any]:
    """Copy (or resize) the images of ``source`` into ``out/images``; returns what was written.

    Reruns with the same settings skip images already there, so an interrupted run resumes; a
    folder written with other settings (or not by this tool) is refused, never mixed."""
    source, out = Path(source), Path(out)
    if not source.is_dir():
        raise FileNotFoundError(f"Image folder not found: {source}")
    reason = reserved_reason(source.resolve(), exclude=EVALUATION_SETS)
    if reason:
        raise DatasetError(f"{source}: {reason}: reserved for evaluation, never used for training")
    check_not_validation(source)
    if every < 1:
        raise DatasetError(f"--every must be >= 1, not {every}")
    if max_side is not None and max_side < 1:
        raise DatasetError(f"--max-side must be >= 1, not {max_side}")
    if order not in ("name", "exif"):
        raise DatasetError(f"order must be 'name' or 'exif', not {order!r}")
    hio.check_output_folder(out, {"--from": source})
    try:
        files = list_images(source)[::every]
    except ValueError as err:  # no image files
        raise DatasetError(f"{err} ({', '.join(IMAGE_EXTENSIONS)})") from None
    if order == "exif":
        dated = [(exif_date(p), p) for p in files]
        files = [p for _, p in sorted(dated, key=lambda d: (d[0] or "", d[1]))]
    targets = _targets(source, files, max_side, order)
    settings = {"source": str(source.resolve()), "every": every, "max_side": max_side, "order": order}
    images = out / "images"
    if images.is_dir() and any(images.iterdir()):
        stamp = hio.read_stamp(out)
        if stamp is None or stamp.get("job") != SCENE_JOB:
            raise DatasetError(f"{images} holds files this tool did not write; choose another --out")
        if stamp.get("settings") != settings:
            raise DatasetError(f"{out} was written with other settings ({stamp.get('settings')}); this run "
                               f"asks {settings}: choose another --out (or delete it) rather than mix them")
    hio.write_stamp(out, SCENE_JOB, settings)  # first: an interrupted run resumes with these settings
    images.mkdir(parents=True, exist_ok=True)
    for name, src in targets.items():
        dst = images / name
        if dst.exists():
            continue
        try:  # decoded either way: a file that is not an image is refused, not copied
            image, _ = read_color(src)
        except ValueError as err:
            raise DatasetError(f"{src}: not a readable image ({err})") from None
        if max_side:
            write_jpeg(dst, resize_long_side(image, max_side))
        else:  # through a temporary file, so that an interrupted copy is never taken for a done one
            with hio.atomic_path(dst) as tmp:
                shutil.copyfile(src, tmp)
    steps = [f"{len(files)} images of {source}" + (f" ({note})" if note else "")]
    if every > 1:
        steps.append(f"1 in {every} in name order")
    if max_side:
        steps.append(f"longest side <= {max_side} px (cv2.INTER_AREA, JPEG 95)")
    if order == "exif":
        steps.append("renamed NNN_<name> in EXIF date order")
    (out / "SOURCE.txt").write_text(", ".join(steps) + "\n")
    logger.info("%s: %d images in %s", out.name, len(targets), images)
    return {"images": list(targets), "source": str(source), "every": every, "max_side": max_side, "order": order}


def cli(argv: list[str] | None = None) -> dict[str, Any]:
    from ... import jobs

    parser = argparse.ArgumentParser(prog="python -m sgformer_hloc.train.data.scene",
                                     description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--from", dest="source", type=Path, required=True,
                        help="image folder of one scene (e.g. a cloned repository's images/)")
    parser.add_argument("--out", type=Path, required=True, help="scene folder: OUT/images and OUT/SOURCE.txt")
    parser.add_argument("--every", type=A.positive_int, default=1,
                        help=A.range_help(A.positive_int, "keep every K-th image in name order"))
    parser.add_argument("--max-side", type=A.positive_int, default=None,
                        help=A.range_help(A.positive_int, "longest side in px; the images are re-encoded as "
                                          "JPEG (default: copied as they are)"))
    parser.add_argument("--order", choices=("name", "exif"), default="name",
                        help="'exif': rename NNN_<name> in EXIF date order")
    parser.add_argument("--note", default="", help="where the folder comes from (repository @ commit), for SOURCE.txt")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return jobs.run_cli("scene", lambda: prepare_scene(args.source, args.out, args.every, args.max_side,
                                                       args.order, args.note),
                        jobs.EVALUATION_ERRORS + (FileNotFoundError,))


if __name__ == "__main__":
    cli()
