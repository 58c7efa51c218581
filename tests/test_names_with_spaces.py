"""Photos named with spaces and unicode (``vue é 3.jpg``) through every job that takes a folder:
reconstruct (both mappers), build_posed, posed, and posed_to_aachen -> aachen -> score_localization,
with the same results as the same photos under plain names (case 11 of the hostile-input issue).

The scenes are the rendered ones of ``tests/test_pipeline_reconstruct.py`` (8 facade photos) and
``tests/test_localization_posed.py`` (9 views of a ring), matched with SIFT.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import sgformer_hloc  # noqa: F401  (before pycolmap: the package binds the zlib users first)
import pytest

from sgformer_hloc import aachen, datasets, matching
from sgformer_hloc import io as hio

from conftest import load_job
from test_localization_posed import write_ring_scene
from test_pipeline_reconstruct import write_photo_set

AJ = load_job("aachen")
BP = load_job("build_posed")
PJ = load_job("posed")
Rc = load_job("reconstruct")
SL = load_job("score_localization")

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def spaced(name: str) -> str:
    """``v0003.jpg`` -> ``vue é 0003.jpg`` (the same sort order as the plain names)."""
    return "vue é " + name.lstrip("v")


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """The facade photos under plain names, and a copy where every second one is renamed."""
    root = tmp_path_factory.mktemp("photos")
    plain = write_photo_set(root / "plain")["images"]
    renamed = root / "spaced"
    shutil.copytree(plain, renamed)
    for i, p in enumerate(sorted(renamed.iterdir())):
        if i % 2:
            p.rename(renamed / f"vue é {p.stem}.jpg")
    return {"plain": plain, "spaced": renamed}


@pytest.mark.parametrize("mapper", ["incremental", "global"])
def test_reconstruct_registers_every_photo(photos, tmp_path, mapper):
    got = {kind: Rc.main(photos[kind], tmp_path / kind, matcher="sift", mapper_type=mapper)
           for kind in ("plain", "spaced")}
    assert got["plain"]["num_images"] == got["spaced"]["num_images"] == 8
    assert got["spaced"]["num_reg_images"] == got["plain"]["num_reg_images"] == 8, got["spaced"]["unregistered"]
    assert any(" " in n for n in got["spaced"]["registered"])
    if mapper == "incremental":  # the model gives a posed scene that the posed job reads
        scene = tmp_path / "posed"
        facts = BP.main(tmp_path / "spaced", photos["spaced"], scene, num_pairs=6, min_pairs=1, min_common=20,
                        min_angle=1.0)
        assert facts["images_used"] >= 4
        pairs, _ = datasets.read_posed_pairs(scene)
        assert all(p.has_images for p in pairs) and any(" " in k for p in pairs for k in p.key)
        out = PJ.main(scene, tmp_path / "posed_out", methods="sift", replicates=20)
        assert out["results"]["sift"]["pose_failures"] == 0


def _renamed_scene(plain: Path, to: Path) -> Path:
    """The posed scene ``plain`` with every image renamed by :func:`spaced`."""
    cams = datasets.read_posed_cameras(plain / datasets.POSED_CAMERAS)
    (to / datasets.POSED_IMAGES).mkdir(parents=True)
    for name in cams:
        shutil.copy(plain / datasets.POSED_IMAGES / name, to / datasets.POSED_IMAGES / spaced(name))
    pairs = [(spaced(a), spaced(b)) for a, b in hio.parse_pairs(plain / datasets.POSED_PAIRS)]
    return datasets.write_posed_scene(to, {spaced(n): c for n, c in cams.items()}, pairs)


def test_localize_with_the_same_recall(tmp_path):
    plain = write_ring_scene(tmp_path / "plain")
    scenes = {"plain": plain, "spaced": _renamed_scene(plain, tmp_path / "spaced")}
    scores = {}
    for kind, scene in scenes.items():
        ds = tmp_path / f"{kind}_aachen"
        aachen.posed_to_aachen(scene, ds, units="metric")
        report = AJ.main(ds, tmp_path / f"{kind}_out", "1.1", num_covis=5, num_retrieved=50,
                         setup=matching.matching_setup("sift"), estimate=False)
        assert report["num_queries"] == 4
        scores[kind] = next(iter(SL.main([report["submission"]], ds)["scores"].values()))
    assert all(" é " in n for n in scores["spaced"]["queries"])
    assert scores["spaced"]["num_localized"] == scores["plain"]["num_localized"] == 4
    assert scores["spaced"]["recall"] == scores["plain"]["recall"] and scores["plain"]["recall"][0] == 1.0
