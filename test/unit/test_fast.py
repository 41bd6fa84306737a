"""The fast path gives the reference output within tolerance, for every variant; export round trip;
the benchmark runs end to end at a tiny size (no timing assertions)."""

import json

import cv2
import numpy as np
import pytest
import torch

from stereonet_ros.core.checkpoint import save_checkpoint
from stereonet_ros.core.fast import fold_batchnorm
from stereonet_ros.core.model import build_stereonet
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.data.sample import load_sample_pair
from stereonet_ros.tools import bench
from stereonet_ros.tools.export import check_against_torch, export_onnx

VARIANTS = [(3, 1), (3, 3), (4, 1), (4, 4), (3, 0)]


def random_model(k, levels, seed=0):
    """Random weights and non-trivial batch-norm statistics, as after training."""
    torch.manual_seed(seed)
    model = build_stereonet(k=k, refinement_levels=levels, max_disparity=63, channels=16)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
                module.running_mean.uniform_(-0.3, 0.3)
                module.running_var.uniform_(0.5, 2.0)
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.2, 0.2)
    return model.eval()


def real_pair(width=128, height=96):
    sample = load_sample_pair()
    return [cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA) for image in (sample.left, sample.right)]


def random_pair(seed=1, width=120, height=72):
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    return left, np.roll(left, -6, axis=1)


@pytest.mark.parametrize("k,levels", VARIANTS)
def test_folded_batchnorm_matches_the_reference(k, levels):
    model = random_model(k, levels)
    folded = fold_batchnorm(model)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    left, right = torch.randn(2, 1, 3, 2 ** k * 4, 2 ** k * 6)
    with torch.no_grad():
        a, b = model(left, right), folded(left, right)
    for x, y in zip(a["disparities"], b["disparities"]):
        torch.testing.assert_close(x, y, atol=2e-3, rtol=1e-4)


@pytest.mark.parametrize("k,levels", VARIANTS)
@pytest.mark.parametrize("inputs", ["random", "real"])
def test_fast_paths_match_the_reference(k, levels, inputs):
    model = random_model(k, levels)
    left, right = random_pair() if inputs == "random" else real_pair()
    reference = StereoPredictor(model, device="cpu", precision="fp32", optimize=False).predict(left, right)
    fast32 = StereoPredictor(model, device="cpu", precision="fp32").predict(left, right)
    np.testing.assert_allclose(fast32.disparity, reference.disparity, atol=2e-3)
    np.testing.assert_allclose(fast32.confidence, reference.confidence, atol=1e-3)
    fast16 = StereoPredictor(model, device="cpu", precision="bf16").predict(left, right)
    error = np.abs(fast16.disparity - reference.disparity)
    # bf16 keeps ~3 significant digits in the features; the disparity path itself stays fp32.
    assert np.median(error) < 0.25 and np.percentile(error, 99) < 2.0, (np.median(error), error.max())
    assert fast16.disparity.dtype == np.float32


def test_compiled_path_matches_eager():
    model = random_model(4, 1)
    left, right = random_pair(width=96, height=64)
    eager = StereoPredictor(model, device="cpu", precision="fp32").predict(left, right)
    compiled = StereoPredictor(model, device="cpu", precision="fp32", compile_model=True).predict(left, right)
    np.testing.assert_allclose(compiled.disparity, eager.disparity, atol=2e-3)


@pytest.mark.parametrize("k,levels", [(3, 3), (4, 1)])
def test_onnx_export_round_trip(tmp_path, k, levels):
    import onnxruntime  # noqa: F401  (pinned in requirements.txt: its absence fails here, never skips)
    path = save_checkpoint(tmp_path / "w.pt", random_model(k, levels))
    wrapper = export_onnx(path, tmp_path / "m.onnx")
    assert (tmp_path / "m.onnx").stat().st_size > 10_000
    for size in ((128, 96), (2 ** k * 9, 2 ** k * 5)):  # dynamic height and width
        check = check_against_torch(wrapper, tmp_path / "m.onnx", size=size, factor=2 ** k)
        assert check["shape"][-2:] == [size[1] + (-size[1]) % 2 ** k, size[0] + (-size[0]) % 2 ** k]
        assert check["max_px"] < 1e-2 and check["mean_px"] < 1e-3, check


def test_benchmark_runs_end_to_end_at_a_tiny_size(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["model", "--sizes", "160x96", "--variants", "k4_single,k3_l2", "--repeats", "1", "--warmup",
                       "0", "--options", "reference-fp32,fp32,bf16", "--max-disparity", "63", "--breakdown",
                       "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    options = {(row["variant"], row["option"]) for row in result["rows"]}
    assert {("sgbm", "opencv"), ("k4_single", "bf16"), ("k3_l2", "reference-fp32")} <= options
    assert all(row["median_ms"] > 0 for row in result["rows"])
    stages = result["breakdowns"][0]["stages_ms"]
    assert {"features", "cost volume", "filtering", "soft argmin"} <= set(stages)
    assert "x SGBM" in capsys.readouterr().out
