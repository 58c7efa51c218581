"""reconstruct's model check and its failure messages (pipelines.reconstruct): a model of unrelated
images is no model, and a two-view set that cannot start says why."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import sgformer_hloc  # noqa: F401  (before pycolmap: the package binds the zlib users first)
import pycolmap
import pytest

from sgformer_hloc import matchers, synthetic

from conftest import load_job

Rc = load_job("reconstruct")

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def write_noise_images(folder: Path, num: int = 6, size=(240, 180)) -> Path:
    """``num`` images of uniform random noise (one seed each): nothing in common."""
    for s in range(num):
        img = np.random.default_rng(s).integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
        synthetic.write_image(folder / f"{s}.jpg", img)
    return folder


@pytest.mark.skipif(not matchers.DEMO_WEIGHTS.is_file(), reason="sgformer_hloc/weights/demo.pt not trained yet")
def test_unrelated_images_are_no_model(tmp_path):
    """Six noise images: SGFormer's matches of every pair pass verification (RANSAC finds some
    epipolar geometry in random matches) and mapping registers two of them with a few dozen
    two-view points. That is a relative pose, not a model: the job fails in one line naming the
    tests and their numbers, and the summary says the same (before the check: exit 0, "no
    suspected fold")."""
    images = write_noise_images(tmp_path / "noise")
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as err:
        Rc.cli(["--images", str(images), "--outputs", str(out), "--weights", "demo", "--max-attempts", "1",
                "--pairs", "sequential", "--overlap", "3"])
    msg = str(err.value)
    assert msg.startswith("reconstruct: error: no reliable model:") and "\n" not in msg, msg
    assert "images registered (needs >= 3" in msg and "seen in >= 3 images (needs >= 30" in msg, msg
    summary = json.loads((out / "summary.json").read_text())
    check = summary["model_check"]
    assert not check["passed"] and "registered images" in check["failed"]
    assert check["num_reg_images"] < Rc.MIN_REG_IMAGES and check["num_points_3plus_views"] < Rc.MIN_MULTIVIEW_POINTS
    assert "**FAILED** (registered images" in (out / "summary.md").read_text()
    # the Python API raises the same error
    with pytest.raises(Rc.ReconstructionError, match="no reliable model"):
        Rc.main(images, out, weights="demo", max_attempts=1, pairs="sequential", overlap=3)


def exact_model(num: int = 4, size=(160, 120)) -> pycolmap.Reconstruction:
    """The exact model (cameras, points with their true tracks) of ``num`` rendered views of a
    facade from an arc of 20 deg."""
    world = synthetic.town_square(0, texel_size=0.04)
    facade = next(p for p in world.planes if p.name.startswith("facade0"))
    target = facade.texel_to_world([[0.5 * facade.texture.shape[1], 0.6 * facade.texture.shape[0]]])[0]
    normal = facade.normal if facade.normal @ -target > 0 else -facade.normal
    base = np.arctan2(normal[1], normal[0])
    cams = [synthetic.Camera.looking_at(target + 11.0 * np.array([np.cos(base + a), np.sin(base + a), 0.15]),
                                        target, *size, 60.0, name=str(i))
            for i, a in enumerate(np.deg2rad(np.linspace(-10, 10, num)))]
    depths = [synthetic.render(world, c, None, 1).depth for c in cams]
    return synthetic.build_reconstruction(cams, [f"{c.name}.jpg" for c in cams], depths, None, "SIMPLE_RADIAL")


def test_model_check_of_real_and_two_view_models():
    """The thresholds on exact models: four rendered views pass; two of them do not (a two-view
    model of a larger set); an input of two images may give a two-view model."""
    rec = exact_model()
    check = Rc.model_check(rec, 4)
    assert check["passed"] and check["num_points_3plus_views"] >= Rc.MIN_MULTIVIEW_POINTS, check
    two = exact_model()
    for i in sorted(two.reg_image_ids())[2:]:
        two.deregister_frame(two.images[i].frame_id)
    check = Rc.model_check(two, 4)
    assert check["failed"] == ["registered images", "points seen in >= 3 images"], check
    assert check["reason"].startswith("2 of 4 images registered"), check
    assert Rc.model_check(two, 2)["passed"]


def write_two_close_views(folder: Path, baseline: float = 0.2) -> Path:
    """Two 320x240 views of a facade 11 m away, ``baseline`` metres apart side by side (1 deg of
    triangulation angle at 0.2 m): hundreds of good matches, no depth."""
    world = synthetic.town_square(0, texel_size=0.04)
    facade = next(p for p in world.planes if p.name.startswith("facade0"))
    target = facade.texel_to_world([[0.5 * facade.texture.shape[1], 0.6 * facade.texture.shape[0]]])[0]
    normal = facade.normal if facade.normal @ -target > 0 else -facade.normal
    phi = np.arctan2(normal[1], normal[0])
    centre = target + 11.0 * np.array([np.cos(phi), np.sin(phi), 0.0])
    centre[2] = 1.7
    side = np.array([-np.sin(phi), np.cos(phi), 0.0])
    rng = np.random.default_rng(0)
    for i, s in enumerate((-0.5, 0.5)):
        cam = synthetic.Camera.looking_at(centre + s * baseline * side, target, 320, 240, 60.0, name=str(i))
        synthetic.write_image(folder / f"{i}.jpg",
                              synthetic.render(world, cam, synthetic.Lighting.day(rng, 0.3), 1).image)
    return folder


def test_two_close_views_say_why(tmp_path):
    """Two views 0.2 m apart: the pair has ~280 inliers, so "an initial pair needs >= 100 inliers"
    (the message before) was no reason; COLMAP's initial-pair test fails on the triangulation
    angle, and the one-line message says so, with the numbers."""
    images = write_two_close_views(tmp_path / "two")
    with pytest.raises(SystemExit) as err:
        Rc.cli(["--images", str(images), "--outputs", str(tmp_path / "out"), "--matcher", "sift",
                "--max-attempts", "1"])
    msg = str(err.value)
    assert msg.startswith("reconstruct: error: Could not reconstruct any model") and "\n" not in msg, msg
    assert "needs >= 100 inliers" not in msg
    assert "0.jpg - 1.jpg" in msg and "fails COLMAP's initial-pair test: triangulation angle" in msg, msg
    assert "needs > 4 deg" in msg and "wider baseline" in msg, msg
