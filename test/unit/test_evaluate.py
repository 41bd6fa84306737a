import json
import re

import numpy as np
import pytest
from ros_helpers import write_constant_checkpoint

from stereonet_ros.training import evaluate
from stereonet_ros.training.baselines import SGBMBaseline, StereoImageProcBaseline, fill_from_left
from stereonet_ros.training.metrics import Accumulator


def test_metrics_on_hand_made_inputs():
    target = np.array([[10.0, 10.0, 100.0, np.nan], [20.0, 0.0, 4.0, 50.0]], np.float32)
    prediction = np.array([[10.5, 12.5, 104.0, 7.0], [20.2, 9.0, 8.0, 50.9]], np.float32)
    # errors over valid pixels (6 of them): 0.5, 2.5, 4.0, 0.2, 4.0, 0.9
    accumulator = Accumulator()
    nonoccluded = np.array([[True, False, True, True], [True, True, False, True]])
    accumulator.add(prediction, target, nonoccluded)
    m = accumulator.metrics()
    assert m["pixels"] == 6
    assert m["epe"] == pytest.approx((0.5 + 2.5 + 4.0 + 0.2 + 4.0 + 0.9) / 6, rel=1e-5)
    assert m["epe_noc"] == pytest.approx((0.5 + 4.0 + 0.2 + 0.9) / 4, rel=1e-5)
    assert m["bad1"] == pytest.approx(100 * 3 / 6)
    assert m["bad2"] == pytest.approx(100 * 3 / 6)
    assert m["bad3"] == pytest.approx(100 * 2 / 6)
    # D1: > 3 px and > 5 %: 4.0 on 100 (4 %) no; 4.0 on 4 (100 %) yes.
    assert m["d1"] == pytest.approx(100 * 1 / 6)
    assert m["subpixel"] == pytest.approx((0.5 + 0.2 + 0.9) / 3, rel=1e-5)
    merged = Accumulator()
    merged.merge(accumulator)
    merged.merge(accumulator)
    assert merged.metrics()["epe"] == pytest.approx(m["epe"]) and merged.metrics()["pixels"] == 12


def test_fill_from_left():
    disparity = np.array([[0, 5, 0, 0, 7, 0], [0, 0, 0, 0, 0, 0], [0, 0, 3, 0, 0, 0]], np.float32)
    filled = fill_from_left(disparity, disparity > 0)
    np.testing.assert_array_equal(filled, [[5, 5, 5, 5, 7, 7], [0, 0, 0, 0, 0, 0], [3, 3, 3, 3, 3, 3]])


@pytest.mark.parametrize("baseline", [SGBMBaseline(), StereoImageProcBaseline()], ids=["sgbm", "stereo_image_proc"])
def test_baselines_recover_a_shift(baseline):
    rng = np.random.default_rng(0)
    texture = (rng.random((80, 200)) * 255).astype(np.uint8)
    left, right = texture[:, 20:180], texture[:, 28:188]  # a point at x in the left view is at x - 8 in the right
    filled, valid = baseline(left, right, 32)
    assert valid.mean() > 0.4
    assert np.median(filled[:, 60:]) == pytest.approx(8.0, abs=0.5)


def test_cli_on_synthetic_split_with_sgbm_and_json(tmp_path, capsys):
    weights = write_constant_checkpoint(tmp_path / "c.pt", levels=3)
    out = tmp_path / "r.json"
    assert evaluate.main(["--weights", str(weights), "--data", "synthetic", "--count", "2", "--synthetic-size",
                          "64x128", "--synthetic-max-disparity", "30", "--baseline", "sgbm",
                          "--baseline", "stereo_image_proc", "--confidence-thresholds", "0.01,0.99",
                          "--device", "cpu", "--guide", "sgbm",
                          "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "OVERALL (pixel-weighted)" in printed and "sgbm" in printed and "density" in printed
    result = json.loads(out.read_text())
    assert len(result["scenes"]) == 2 and result["variant"] == "k3_multi"
    assert set(result["overall"]) == {"stereonet", "stereonet+sgbm", "sgbm", "stereo_image_proc", "levels",
                                      "confidence_thresholds"}
    low, high = result["overall"]["confidence_thresholds"]  # the constant network is equally sure everywhere
    assert low["kept_fraction"] == 1.0 and low["epe"] == pytest.approx(result["overall"]["stereonet"]["epe"])
    assert high["kept_fraction"] == 0.0 and "confidence >= 0.99: keeps   0.0%" in printed
    # The constant network passes the mean candidate through every level unchanged.
    assert len(result["overall"]["levels"]) == 4
    for level in result["overall"]["levels"]:
        assert level["epe"] == pytest.approx(result["overall"]["stereonet"]["epe"], abs=1e-3)
    assert 0 < result["overall"]["sgbm"]["density"] <= 1
    # The constant network predicts 92 px everywhere on scenes below 30 px: its EPE must show it.
    assert result["overall"]["stereonet"]["epe"] > 50
    assert result["overall"]["sgbm"]["epe"] < result["overall"]["stereonet"]["epe"]
    # The guide's fusion keeps SGBM's confident pixels (few on scenes this small): better than the network alone.
    guided = result["overall"]["stereonet+sgbm"]
    assert guided["epe"] < result["overall"]["stereonet"]["epe"] - 1.0
    assert guided["ms_median"] > 0.5 * result["overall"]["stereonet"]["ms_median"]  # it runs the network too


def test_cli_on_shared_scenes(tmp_path, shared_stereo, capsys):
    weights = write_constant_checkpoint(tmp_path / "c.pt", levels=3)
    assert evaluate.main(["--weights", str(weights), "--data", "kitti2015", "--data-root",
                          str(shared_stereo / "kitti2015"), "--device", "cpu", "--precision", "bf16"]) == 0
    assert "kitti2015/000000_10" in capsys.readouterr().out


def test_shared_scenes_are_found_beside_the_working_directory(tmp_path, monkeypatch, capsys):
    """An installed package (site-packages, not the checkout) still finds ../shared when run from
    the checkout, and a missing folder is a clear error naming where it looked."""
    checkout = tmp_path / "checkout"
    checkout.mkdir()
    monkeypatch.chdir(checkout)
    assert tmp_path / "shared" / "data" / "stereo" in evaluate.shared_root_candidates()
    assert evaluate.main(["--data", "shared", "--data-root", str(tmp_path / "missing"), "--weights",
                          str(write_constant_checkpoint(tmp_path / "c.pt", levels=3))]) == 2
    assert re.search("shared benchmark folder not found at .*missing", capsys.readouterr().err)
