"""Rotation search (``rotation_search`` 4, spec flag ``sgformer+rot``, dense conf key): image 1
matched at each quarter turn, the turn with the most matches kept and its points turned back."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sgformer_hloc import matchers
from sgformer_hloc import synthetic as syn
from sgformer_hloc.dense.model import DenseModel
from sgformer_hloc.model import build_model, match_pair
from sgformer_hloc.model.sgformer import _unturn


@pytest.mark.parametrize("k", range(4))
def test_turned_points_map_back_to_the_same_pixels(k):
    h, w = 5, 7
    image = torch.arange(h * w, dtype=torch.float32).reshape(h, w)
    turned = torch.rot90(image, k, (-2, -1))
    ys, xs = torch.meshgrid(torch.arange(turned.shape[0]), torch.arange(turned.shape[1]), indexing="ij")
    back = _unturn(torch.stack([xs.flatten(), ys.flatten()], -1).float(), k, h, w).long()
    assert torch.equal(image[back[:, 1], back[:, 0]], turned.flatten())


@pytest.fixture(scope="module")
def turned_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A textured image, the same image turned 90 deg counter-clockwise (np.rot90), and the map of
    a point (x, y) of the first to the second."""
    tex = syn.procedural_texture(5, 240, 320).astype(np.float32)
    gray = tex.mean(-1) if tex.ndim == 3 else tex
    return gray, np.ascontiguousarray(np.rot90(gray, 1)), lambda p: np.stack([p[:, 1], gray.shape[1] - 1 - p[:, 0]], 1)


def _correct(out: dict, to1) -> float:
    err = np.linalg.norm(to1(out["keypoints0"]) - out["keypoints1"], axis=1)
    return float((err < 3).mean()) if len(err) else 0.0


def test_rotation_search_finds_the_turn(turned_pair, one_torch_thread):
    img0, img1, to1 = turned_pair
    upright = match_pair(build_model(weights="demo"), img0, img1)
    searched = build_model(weights="demo", rotation_search=4)
    out = match_pair(searched, img0, img1)
    assert _correct(upright, to1) < 0.2  # the network is not rotation invariant
    assert len(out["keypoints0"]) > 2 * len(upright["keypoints0"]) and _correct(out, to1) > 0.95
    # the upright pair is left as it was: the search keeps turn 0, the same matches
    same = match_pair(searched, img0, img0)
    plain = match_pair(build_model(weights="demo"), img0, img0)
    assert all(np.array_equal(same[k], plain[k]) for k in plain)
    with pytest.raises(ValueError, match="rotation_search is 1"):
        build_model(weights="demo", rotation_search=2)


def test_spec_flag_and_dense_conf(turned_pair, one_torch_thread):
    assert matchers.parse_spec("sgformer+rot@tiny:w.pt") == ("sgformer", "tiny", "w.pt")
    assert matchers.spec_overrides("sgformer+rot") == {"rotation_search": 4}
    assert matchers.spec_overrides("sgformer:w+rot.pt") == {}  # a '+' in the weights' name is a name
    for bad in ("sgformer+fast", "sift+rot"):
        with pytest.raises(matchers.MatcherError, match="the only flag is"):
            matchers.load(bad)
    m = matchers.load("sgformer+rot")
    assert m.model.conf["rotation_search"] == 4
    img0, img1, to1 = turned_pair
    dense = DenseModel({"weights": "demo", "rotation_search": 4})
    assert dense.provenance["rotation_search"] == 4 and "rotation_search" not in DenseModel({}).provenance
    t = lambda a: torch.from_numpy(a / 255.0).float()[None, None]  # noqa: E731
    with torch.inference_mode():  # hloc's order: the refined points are image 0's
        out = dense({"image0": t(img1), "image1": t(img0)})
    err = np.linalg.norm(to1(out["keypoints1"].numpy()) - out["keypoints0"].numpy(), axis=1)
    assert len(err) > 100 and (err < 3).mean() > 0.95
