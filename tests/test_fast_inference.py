"""The fast inference paths compute what the plain ones do: same matches, same weights.

``tests/data/demo_matches_v1.npz`` holds a rendered pair (240x320 and 320x240: padding and
masks are exercised) and the matches the v2 weights (then ``demo.pt``, now ``v2.pt``) gave on it
before any speed work (commit 902f4fb); every path must still give them.
"""

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import sgformer_hloc as sg
from sgformer_hloc.model import match_pair, save_checkpoint
from sgformer_hloc.model.coarse import blockwise_dual_softmax_stats, dual_softmax, mutual_matches
from sgformer_hloc.model.fine import gather_windows
from sgformer_hloc.model.sgformer import default_conf

from conftest import run_python

warnings.filterwarnings("ignore", message="SGFormer built with random weights")

FIXTURE = Path(__file__).parent / "data" / "demo_matches_v1.npz"
HAS_V2 = (Path(sg.__file__).parent / "weights" / "v2.pt").is_file()
HAS_CXX = any(shutil.which(c) for c in ("g++", "c++", "clang++"))

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def assert_same_matches(out: dict, ref) -> None:
    """Identical match sets; image-1 keypoints (sub-pixel) within 1e-4 px, scores within 1e-4."""
    assert len(out["scores"]) == len(ref["scores"]) > 100
    assert np.array_equal(out["keypoints0"], ref["keypoints0"])  # coarse grid points, in order
    assert np.abs(out["keypoints1"] - ref["keypoints1"]).max() <= 1e-4
    assert np.abs(out["scores"] - ref["scores"]).max() <= 1e-4


@pytest.mark.skipif(not HAS_V2, reason="sgformer_hloc/weights/v2.pt is not in this checkout")
@pytest.mark.parametrize("fast", [True, False])
def test_v2_weights_give_the_matches_recorded_before(fast):
    ref = np.load(FIXTURE)
    model = sg.build_model(weights="v2", fast_inference=fast)
    assert_same_matches(match_pair(model, ref["image0"], ref["image1"]), ref)


@pytest.mark.parametrize("preset", ["tiny", "outdoor"])
def test_fast_backbone_and_fine_windows_equal_the_plain_ones(preset):
    """Both presets (random weights): coarse features, and the fine windows computed on the
    window pixels alone (Refine.windows) against those cut from the dense fine map, borders and
    padding included."""
    torch.manual_seed(0)
    plain = sg.build_model(preset=preset, fast_inference=False)
    fast = sg.build_model(preset=preset)
    fast.load_state_dict(plain.state_dict())
    g = torch.Generator().manual_seed(1)
    images = torch.nn.functional.avg_pool2d(torch.rand(2, 1, 96, 128, generator=g), 3, 1, 1)
    mask = torch.ones(2, 96, 128, dtype=torch.bool)
    mask[1, :, 96:] = False  # image 1 is 96 wide, padded to 128
    images = images * mask[:, None]
    with torch.inference_mode():
        c_plain, f_plain = plain.backbone(images, mask)
        c_fast, z = fast.backbone(images, mask, fine_input=True)
        scale = c_plain.abs().max()
        assert (c_fast - c_plain).abs().max() <= 1e-5 * scale
        hc, wc = c_plain.shape[-2:]
        cells = torch.tensor([0, wc - 1, (hc - 1) * wc, hc * wc - 1, 5 * wc + 7, 3 * wc + 11])
        b_ids = torch.tensor([0, 0, 1, 1, 0, 1])
        dense = gather_windows(f_plain, b_ids, cells, wc, 5, 4)
        sparse = fast.backbone.fpn.out1.windows(z, b_ids, cells, wc, 5, 4)
        assert (sparse - dense).abs().max() <= 1e-5 * dense.abs().max()


def test_single_pass_coarse_matching_equals_the_dense_dual_softmax():
    torch.manual_seed(2)
    f0, f1 = torch.randn(2, 300, 16), torch.randn(2, 260, 16)
    f1[:, :120] = f0[:, :120] + 0.2 * torch.randn(2, 120, 16)
    m0, m1 = torch.rand(2, 300) > 0.1, torch.rand(2, 260) > 0.1
    dense = dual_softmax(f0, f1, 0.1, m0, m1) * m0[:, :, None] * m1[:, None, :]
    row_max, row_arg = dense.max(2)
    want = mutual_matches(row_max, row_arg, dense.argmax(1), 0.2)
    for threshold in (0.2, None):  # candidate rows only / every row
        st = blockwise_dual_softmax_stats(f0, f1, 0.1, m0, m1, block=37, threshold=threshold)
        got = mutual_matches(st["row_max"], st["row_arg"], st["col_arg"], 0.2)
        assert len(want[0]) > 100
        for a, b in zip(got[:3], want[:3]):
            assert torch.equal(a, b)
        assert torch.allclose(got[3], want[3], atol=1e-5)
        assert torch.allclose(st["col_max"], dense.max(1).values, atol=1e-5)
    assert (st["row_max"][~m0] == 0).all()


def test_runtime_keys_are_never_taken_from_a_checkpoint(tmp_path):
    torch.manual_seed(0)
    model = sg.build_model(preset="tiny", fast_inference=False, coarse_block_rows=1024)
    again = sg.build_model(weights=save_checkpoint(tmp_path / "m.pt", model))
    assert again.conf["fast_inference"] is True
    assert again.conf["coarse_block_rows"] == default_conf["coarse_block_rows"]


@pytest.mark.skipif(not HAS_CXX, reason="torch.compile needs a C++ compiler")
@pytest.mark.skipif(not HAS_V2, reason="sgformer_hloc/weights/v2.pt is not in this checkout")
def test_compiled_tiny_gives_the_recorded_matches():
    ref = np.load(FIXTURE)
    model = sg.build_model(weights="v2", compile=True)
    assert_same_matches(match_pair(model, ref["image0"], ref["image1"]), ref)
    assert model.compile_backbone()  # compiled, not a silent fallback


@pytest.mark.skipif(not HAS_CXX, reason="torch.compile needs a C++ compiler")
def test_compiled_outdoor_equals_eager():
    torch.manual_seed(0)
    eager = sg.build_model(preset="outdoor")
    compiled = sg.build_model(preset="outdoor", compile=True)
    compiled.load_state_dict(eager.state_dict())
    data = {"image0": torch.rand(1, 1, 64, 64), "image1": torch.rand(1, 1, 64, 64)}
    with torch.inference_mode():
        a = eager(dict(data), return_heatmaps=True)
        b = compiled(dict(data), return_heatmaps=True)
    assert compiled.compile_backbone()
    assert torch.allclose(a["heatmap0"], b["heatmap0"], rtol=1e-3, atol=1e-9)
    assert set(eager.state_dict()) == set(compiled.state_dict())  # nn.Module.compile keeps the keys


def test_compile_without_a_compiler_logs_and_stays_eager(monkeypatch, caplog):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    monkeypatch.delenv("CXX", raising=False)
    model = sg.build_model(preset="tiny", compile=True)
    with caplog.at_level("WARNING"):
        assert model.compile_backbone() is False
    assert "no C++ compiler" in caplog.text
    with torch.inference_mode():
        model({"image0": torch.rand(1, 1, 64, 64), "image1": torch.rand(1, 1, 64, 64)})


def test_attention_keeps_its_fast_kernel_when_another_library_turns_flash_off():
    """LightGlue(flash=False) calls torch.backends.cuda.enable_flash_sdp(False), which also turns
    off the CPU flash kernel: SDPA then takes the math path (3-4x slower at 4800 tokens). Our
    attention enables its backends per call."""
    from torch.utils.flop_counter import FlopCounterMode

    from sgformer_hloc.model.attention import softmax_attention

    q = torch.randn(1, 64, 2, 8)
    ref = softmax_attention(q, q, q)
    before = torch.backends.cuda.flash_sdp_enabled()
    torch.backends.cuda.enable_flash_sdp(False)
    try:
        with FlopCounterMode(display=False) as counter:
            out = softmax_attention(q, q, q)
        ops = {str(op) for op in counter.get_flop_counts().get("Global", {})}
    finally:
        torch.backends.cuda.enable_flash_sdp(before)
    assert torch.allclose(out, ref, atol=1e-6)
    assert not any("bmm" in op for op in ops), ops  # no math-path matmuls: the fused kernel ran


def _fresh_process(code: str, env: dict[str, str] | None = None) -> str:
    """stdout of ``code`` in a fresh interpreter that has no THP_MEM_ALLOC_ENABLE unless ``env`` sets it."""
    return run_python(code, env=env, unset=("THP_MEM_ALLOC_ENABLE",), check=True).stdout.strip()


FAULTS = ("import os, resource, torch\n"
          "r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
          "x = torch.empty(16 << 20).fill_(1.0)  # 64 MB\n"
          "print(os.environ.get('THP_MEM_ALLOC_ENABLE'), resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0)")


def test_importing_the_package_first_puts_large_tensors_on_huge_pages():
    """``import sgformer_hloc`` before torch sets THP_MEM_ALLOC_ENABLE=1 (a user's value wins; too
    late once torch is imported), and where the kernel allows madvised huge pages a 64 MB tensor
    then costs a few dozen page faults instead of ~16,000."""
    flag, faults = _fresh_process("import sgformer_hloc\n" + FAULTS).split()
    assert flag == "1"
    assert _fresh_process("import sgformer_hloc\n" + FAULTS, {"THP_MEM_ALLOC_ENABLE": "0"}).split()[0] == "0"
    late, faults_4k = _fresh_process("import torch, sgformer_hloc\n" + FAULTS).split()
    assert late == "None" and int(faults_4k) > 10000
    mode = Path("/sys/kernel/mm/transparent_hugepage/enabled")
    if not mode.is_file() or "[never]" in mode.read_text():
        pytest.skip("transparent huge pages are off in this kernel")
    assert int(faults) < 1000


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_linear_attention_writes_its_result_into_out(dtype):
    """``out`` (half of the TSA's 2C buffer) receives the normalised result, fp16/bf16 rescaling
    included, and the rest of the buffer is untouched."""
    from sgformer_hloc.model.attention import linear_attention

    torch.manual_seed(0)
    q, k, v = (torch.randn(2, 50, 4, 8, dtype=dtype) for _ in range(3))
    ref = linear_attention(q.clone(), k.clone(), v.clone()).float()
    buf = torch.zeros(2, 50, 64, dtype=dtype)
    got = linear_attention(q.clone(), k.clone(), v.clone(), inplace=True, out=buf[..., 32:])
    tol = 1e-5 if dtype == torch.float32 else 2e-2
    assert torch.allclose(buf[..., 32:].view(2, 50, 4, 8).float(), ref, atol=tol)
    assert torch.allclose(got.float(), ref, atol=tol)
    assert not buf[..., :32].any()
