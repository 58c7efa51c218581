"""Unit tests of the SGFormer network: each would fail on a wrong model."""

import warnings

import numpy as np
import pytest
import torch

import sgformer_hloc as sg
from sgformer_hloc.model import CheckpointError, save_checkpoint
from sgformer_hloc.model.attention import apply_rope, elu_feature_map, linear_attention, rope_angles
from sgformer_hloc.model.backbone import TSABlock
from sgformer_hloc.model.coarse import blockwise_dual_softmax_stats, dual_softmax, mutual_matches
from sgformer_hloc.model.fine import FineMatching, gather_windows, spatial_expectation

warnings.filterwarnings("ignore", message="SGFormer built with random weights")


def tiny(**kw):
    torch.manual_seed(0)
    return sg.build_model(preset="tiny", **kw)


def test_parameter_counts_in_bands():
    n_tiny = sum(p.numel() for p in tiny().parameters())
    n_out = sum(p.numel() for p in sg.build_model(preset="outdoor").parameters())
    assert n_tiny < 3e6
    assert 10e6 <= n_out <= 40e6


@pytest.mark.parametrize("dx,dy", [(0, 0), (2, -1), (-2, 2), (1, 0)])
def test_fine_expectation_one_hot_gives_exact_offset(dx, dy):
    heat = torch.zeros(1, 5, 5)
    heat[0, dy + 2, dx + 2] = 1.0
    coords, std = spatial_expectation(heat)
    assert torch.allclose(coords, torch.tensor([[dx / 2, dy / 2]]))
    assert std.item() < 1e-4
    # through FineMatching: a centre vector equal to one window entry scaled up -> that offset in px
    c = 16
    win1 = torch.randn(1, 25, c) * 0.01
    win1[0, (dy + 2) * 5 + dx + 2] = torch.ones(c) * 50
    win0 = torch.zeros(1, 25, c)
    win0[0, 12] = torch.ones(c)
    data = {"mkpts0_c": torch.zeros(1, 2), "mkpts1_c": torch.tensor([[80.0, 40.0]])}
    FineMatching(5, 2)(win0, win1, data)
    assert torch.allclose(data["mkpts1_f"], torch.tensor([[80.0 + 2 * dx, 40.0 + 2 * dy]]), atol=1e-3)


def test_gather_windows_matches_unfold():
    feat = torch.randn(2, 3, 16, 20)
    cells = torch.tensor([0, 7, 19])
    b_ids = torch.tensor([0, 1, 1])
    win = gather_windows(feat, b_ids, cells, width=5, window=5, stride=4)
    unf = torch.nn.functional.unfold(feat, 5, padding=2, stride=4)  # (B, C*25, L)
    unf = unf.reshape(2, 3, 25, -1).permute(0, 3, 2, 1)  # (B, L, 25, C)
    assert torch.allclose(win, unf[b_ids, cells])


def test_mnn_and_threshold_on_hand_built_matrix():
    conf = torch.tensor([[[0.9, 0.05, 0.0],
                          [0.6, 0.1, 0.05],    # row max at column 0, but column 0 belongs to row 0
                          [0.0, 0.15, 0.5]]])  # mutual (2, 2)
    row_max, row_arg = conf.max(2)
    col_arg = conf.argmax(1)
    b, i, j, c = mutual_matches(row_max, row_arg, col_arg, threshold=0.2)
    assert i.tolist() == [0, 2] and j.tolist() == [0, 2]
    assert torch.allclose(c, torch.tensor([0.9, 0.5]))
    _, i, j, _ = mutual_matches(row_max, row_arg, col_arg, threshold=0.6)  # strict > threshold
    assert i.tolist() == [0] and j.tolist() == [0]


def test_blockwise_dual_softmax_equals_dense():
    torch.manual_seed(1)
    f0, f1 = torch.randn(2, 37, 8), torch.randn(2, 29, 8)
    m0, m1 = torch.rand(2, 37) > 0.2, torch.rand(2, 29) > 0.2
    dense = dual_softmax(f0, f1, 0.1, m0, m1)
    stats = blockwise_dual_softmax_stats(f0, f1, 0.1, m0, m1, block=5)
    assert torch.allclose(stats["row_max"][m0], dense.max(2).values[m0], rtol=1e-4, atol=1e-6)
    assert torch.allclose(stats["col_max"][m1], dense.max(1).values[m1], rtol=1e-4, atol=1e-6)
    assert (stats["row_max"][~m0] == 0).all() and (stats["col_max"][~m1] == 0).all()
    assert torch.equal(stats["row_arg"][m0], dense.argmax(2)[m0])
    assert torch.equal(stats["col_arg"][m1], dense.argmax(1)[m1])


def test_linear_attention_equals_explicit_quadratic():
    torch.manual_seed(2)
    q, k, v = torch.randn(2, 11, 4, 6), torch.randn(2, 13, 4, 6), torch.randn(2, 13, 4, 5)
    kv_mask = torch.rand(2, 13) > 0.3
    out = linear_attention(q, k, v, kv_mask=kv_mask)
    phq, phk = elu_feature_map(q), elu_feature_map(k)
    w = torch.einsum("blhd,bshd->bhls", phq, phk) * kv_mask[:, None, None, :]
    ref = torch.einsum("bhls,bshv->blhv", w, v) / (w.sum(-1).permute(0, 2, 1)[..., None] + 1e-6)
    assert torch.allclose(out, ref, atol=1e-5)


def test_rope_scores_depend_only_on_relative_position():
    torch.manual_seed(3)
    h, w, d = 9, 11, 16
    ang = rope_angles(h, w, d)
    q, k = torch.randn(d), torch.randn(d)
    rq = apply_rope(q.expand(h * w, d), ang.cos(), ang.sin())
    rk = apply_rope(k.expand(h * w, d), ang.cos(), ang.sin())
    idx = lambda y, x: y * w + x  # noqa: E731
    s1 = rq[idx(2, 3)] @ rk[idx(4, 7)]
    s2 = rq[idx(5, 1)] @ rk[idx(7, 5)]  # same offset (2, 4)
    s3 = rq[idx(5, 1)] @ rk[idx(6, 5)]  # another offset
    assert torch.allclose(s1, s2, atol=1e-4)
    assert not torch.allclose(s1, s3, atol=1e-3)
    assert torch.allclose(rq.norm(dim=1), q.norm().expand(h * w), atol=1e-4)  # a rotation


def test_tsa_structure_attention_weights_ignore_value_projection():
    torch.manual_seed(4)
    block = TSABlock(16, 4, 1, 2.0, attention="structure").eval()
    f = torch.randn(1, 6, 7, 16)
    q, k = block.query_key(f)
    assert torch.equal(q, k)  # Q = K = T_s
    out = block(f)
    with torch.no_grad():
        block.v_proj.weight.add_(torch.randn_like(block.v_proj.weight))
    q2, k2 = block.query_key(f)
    assert torch.equal(q, q2) and torch.equal(k, k2)
    assert not torch.allclose(out, block(f))  # V does change the output


def random_pair(b=1, h=96, w=128, seed=5):
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(b, 1, h, w + 16, generator=g)
    return base[..., :w], base[..., 16:]


def test_padded_areas_yield_no_matches():
    model = tiny(match_threshold=0.0, border_rm=0)
    img0, img1 = random_pair(h=96, w=128)
    mask0 = torch.zeros(1, 96, 128, dtype=torch.bool)
    mask0[:, :64, :80] = True  # valid top-left block, the rest is "padding"
    img0 = img0 * mask0[:, None]
    with torch.inference_mode():
        out = model({"image0": img0, "image1": img1[..., :112], "mask0": mask0}, return_heatmaps=True)
    k0, k1 = out["keypoints0"], out["keypoints1"]
    assert len(k0) > 0
    assert (k0[:, 0] < 80).all() and (k0[:, 1] < 64).all()
    assert (k1[:, 0] < 112 + 4).all()  # image 1 is 112 wide: its padding to 128 never matches
    assert out["heatmap1"].shape == (1, 96, 112)


def test_ablation_variants_run_and_differ():
    img0, img1 = random_pair()
    heat = {}
    for name, kw in {"full": {}, "linear": {"tsa_attention": "linear"}, "norope": {"tsa_rope": False}}.items():
        model = tiny(match_threshold=0.0, **kw)
        with torch.inference_mode():
            heat[name] = model({"image0": img0, "image1": img1}, return_heatmaps=True)["heatmap0"]
    assert not torch.allclose(heat["full"], heat["linear"])
    assert not torch.allclose(heat["full"], heat["norope"])


def test_batch_of_two_equals_two_single_runs():
    model = tiny(match_threshold=0.0)
    a0, a1 = random_pair(seed=6)
    b0, b1 = random_pair(seed=7)
    with torch.inference_mode():
        both = model({"image0": torch.cat([a0, b0]), "image1": torch.cat([a1, b1])}, return_heatmaps=True)
        singles = [model({"image0": x0, "image1": x1}, return_heatmaps=True) for x0, x1 in ((a0, a1), (b0, b1))]
    for bi, single in enumerate(singles):
        sel = both["batch_ids"] == bi
        assert sel.sum() == len(single["scores"])
        assert torch.allclose(both["keypoints0"][sel], single["keypoints0"], atol=1e-4)
        assert torch.allclose(both["keypoints1"][sel], single["keypoints1"], atol=1e-3)
        assert torch.allclose(both["scores"][sel], single["scores"], atol=1e-5)
        assert torch.allclose(both["heatmap0"][bi], single["heatmap0"][0], atol=1e-5)


def test_keypoint_convention_and_any_size_rgb_input():
    model = tiny(match_threshold=0.0, border_rm=0)
    g = torch.Generator().manual_seed(8)
    with torch.inference_mode():
        out = model({"image0": torch.rand(1, 3, 90, 123, generator=g),
                     "image1": torch.rand(1, 3, 77, 101, generator=g)})
    k0 = out["keypoints0"]
    assert len(k0) > 0
    assert torch.equal(k0 % 8, torch.zeros_like(k0))  # image 0 on LoFTR's grid (cell index x 8)
    assert (k0[:, 0] < 123).all() and (k0[:, 1] < 90).all()


def test_match_pair_numpy_and_rescaling():
    model = tiny(match_threshold=0.0, border_rm=0)
    rng = np.random.default_rng(0)
    im0 = rng.integers(0, 255, (120, 200, 3), dtype=np.uint8)
    im1 = rng.integers(0, 255, (100, 160), dtype=np.uint8)
    out = sg.match_pair(model, im0, im1, resize_max=80)
    assert out["keypoints0"].dtype == np.float32 and len(out["keypoints0"]) == len(out["scores"])
    assert (out["keypoints0"][:, 0] <= 200).all() and (out["keypoints1"][:, 1] <= 100).all()


def test_oversized_input_clear_error_or_downscale():
    model = tiny(max_coarse_tokens=64)
    x = torch.rand(1, 1, 128, 128)
    with pytest.raises(ValueError, match="max_coarse_tokens"):
        model({"image0": x, "image1": x})
    model = tiny(max_coarse_tokens=64, oversize="downscale", match_threshold=0.0, border_rm=0)
    with torch.inference_mode():
        out = model({"image0": x, "image1": x}, return_heatmaps=True)
    assert out["heatmap0"].shape == (1, 128, 128)


def test_checkpoint_roundtrip_and_clear_errors(tmp_path):
    model = tiny(tsa_rope=False)
    path = save_checkpoint(tmp_path / "m.pt", model, step=3)
    again = sg.build_model(weights=path)
    assert again.conf["preset"] == "tiny" and again.conf["tsa_rope"] is False
    for k, v in model.state_dict().items():
        assert torch.equal(v, again.state_dict()[k])
    with pytest.raises(CheckpointError, match="not 'outdoor'"):
        sg.build_model(preset="outdoor", weights=path)
    with pytest.raises(CheckpointError, match="architecture keys"):
        sg.build_model(weights=path, tsa_rope=True)
    truncated = tmp_path / "trunc.pt"
    truncated.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="trunc.pt"):
        sg.build_model(weights=truncated)
    with pytest.raises(CheckpointError, match="not found"):
        sg.build_model(weights=tmp_path / "missing.pt")
    other = tmp_path / "other.pt"
    torch.save({"model": {"x": torch.zeros(1)}, "conf": {"preset": "tiny"}}, other)
    with pytest.raises(CheckpointError, match="does not fit"):
        sg.build_model(weights=other)


def test_soup_is_the_weighted_average_and_refuses_other_architectures(tmp_path):
    from sgformer_hloc.train.soup import soup
    a, b = save_checkpoint(tmp_path / "a.pt", tiny()), tmp_path / "b.pt"
    torch.manual_seed(1)
    second = sg.build_model(preset="tiny")
    for m in second.modules():  # BatchNorm statistics differ too
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-1, 1)
            m.num_batches_tracked.fill_(7)
    save_checkpoint(b, second)
    out = soup([a, b], tmp_path / "s.pt", alphas=[0.25, 0.75])
    mixed = sg.build_model(weights=out).state_dict()
    sa, sb = tiny().state_dict(), second.state_dict()
    for k, v in mixed.items():
        if v.is_floating_point():
            torch.testing.assert_close(v, 0.25 * sa[k] + 0.75 * sb[k], rtol=0, atol=1e-6)
        else:
            assert torch.equal(v, sa[k])
    assert [s["alpha"] for s in torch.load(out, weights_only=True)["soup"]] == [0.25, 0.75]
    with pytest.raises(ValueError, match="summing to 1"):
        soup([a, b], tmp_path / "x.pt", alphas=[0.5, 0.6])
    other = save_checkpoint(tmp_path / "o.pt", tiny(tsa_rope=False))
    with pytest.raises(CheckpointError, match="architecture"):
        soup([a, other], tmp_path / "x.pt")
    assert not (tmp_path / "x.pt").exists()


def test_training_mode_gt_padding_contract():
    model = tiny()
    model.train()
    img0, img1 = random_pair(b=2, h=128, w=128)
    L = (128 // 8) ** 2
    data = {"image0": img0, "image1": img1,
            "spv_b_ids": torch.tensor([0, 1, 1]), "spv_i_ids": torch.tensor([5, 6, 7]),
            "spv_j_ids": torch.tensor([5, 9, 7])}
    model(data)
    assert data["conf_matrix"].shape == (2, L, L) and data["conf_matrix"].requires_grad
    n = len(data["b_ids"])
    assert data["expec_f"].shape == (n, 3) and data["gt_mask"].shape == (n,)
    assert data["gt_mask"].sum() >= min(200, int(2 * L * 0.3))
    pads = data["gt_mask"]
    assert set(data["i_ids"][pads].tolist()) <= {5, 6, 7}
    assert not pads[: (~pads).sum()].any()  # predictions first
    data["expec_f"].sum().backward()


def test_train_after_inference_mode():
    """Cached tables made under inference_mode must not break a later backward pass."""
    model = tiny()
    img0, img1 = random_pair(h=64, w=64)
    with torch.inference_mode():
        model({"image0": img0, "image1": img1})
    model.train()
    data = {"image0": img0, "image1": img1, "spv_b_ids": torch.tensor([0]),
            "spv_i_ids": torch.tensor([9]), "spv_j_ids": torch.tensor([9])}
    model(data)
    (data["conf_matrix"].sum() + data["expec_f"].sum()).backward()
