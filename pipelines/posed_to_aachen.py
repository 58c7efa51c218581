"""A posed scene (images, intrinsics, true poses) as an Aachen v1.1-layout dataset, to localize.

::

    python -m pipelines.posed_to_aachen --scene ../shared/data/posed/hololens_room \\
        --out datasets/posed_aachen/hololens_room --units metric
    python -m pipelines.aachen --dataset datasets/posed_aachen/hololens_room --outputs OUT \\
        --version 1.1 --matcher sift --resize-max 640 --num-covis 5 --num-retrieved 10
    python -m pipelines.score_localization --dataset datasets/posed_aachen/hololens_room \\
        --submission OUT/Aachen-v1.1_sift_vlad10.txt

Split rule: the views sorted by name, the 1st, 3rd, 5th ... are database images (their true
poses in a COLMAP text model without 3D points, ``3D-models/aachen_v_1_1/``), the 2nd, 4th ...
are day queries (``queries/day_time_queries_with_intrinsics.txt``, PINHOLE intrinsics). The true
query poses go to ``ground_truth/query_poses.txt`` (submission format), with the conversion facts
in ``ground_truth/conversion.json``; the aachen job never reads ``ground_truth/``. The library
function is :func:`sgformer_hloc.aachen.posed_to_aachen`; ``docs/localization_posed.md`` has the
measurements.
"""

from __future__ import annotations

from pathlib import Path

from sgformer_hloc import aachen, jobs

JOB = "posed_to_aachen"


def main(scene: str | Path, out: str | Path, units: str = "arbitrary", link: bool = False,
         overwrite: bool = False) -> dict:
    """Convert the posed scene ``scene`` into the Aachen v1.1 layout in ``out``
    (:func:`sgformer_hloc.aachen.posed_to_aachen`); returns the conversion facts."""
    return aachen.posed_to_aachen(scene, out, units=units, link=link, overwrite=overwrite)


def cli(argv: list[str] | None = None) -> dict:
    """``python -m pipelines.posed_to_aachen``: :func:`main` with the command-line options."""
    parser = jobs.job_parser(
        JOB, __doc__, "Writes OUT/images_upright/{db,query/day/posed}/, OUT/3D-models/aachen_v_1_1/*.txt "
                      "(*.bin when a db name holds whitespace), "
                      "OUT/queries/day_time_queries_with_intrinsics.txt, OUT/ground_truth/query_poses.txt "
                      "and OUT/ground_truth/conversion.json.",
        paths={"--scene": "posed scene folder (images/, cameras.txt, pairs.txt)",
               "--out": "the dataset folder to write"})
    parser.add_argument("--units", choices=aachen.UNITS, default="arbitrary",
                        help="the poses' units: metric (metres, e.g. hololens_room) or arbitrary (SfM "
                             "scale, e.g. fox: the scorer scales the position thresholds by the scene "
                             "size; default: arbitrary)")
    parser.add_argument("--link", action="store_true",
                        help="symbolic links to the scene's images instead of copies")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset in OUT")
    jobs.add_logging_arguments(parser)
    args = jobs.parse_job_args(parser, argv)
    facts = jobs.run_cli(JOB, lambda: main(args.scene, args.out, args.units, args.link, args.overwrite))
    print(f"{args.scene} -> {args.out}: {facts['num_db']} db images, {facts['num_queries']} day queries "
          f"(units: {facts['units']}); true query poses in {facts['ground_truth']}")
    return facts


if __name__ == "__main__":
    cli()
