import json
import re

import cv2
import numpy as np
import pytest
from ros_helpers import write_constant_checkpoint

from stereonet_ros.core.matcher import (
    BAND_LINE_CONFIDENCE,
    HINT_CONFIDENCE,
    OCCLUSION_CONFIDENCE,
    confident_disparity,
    guide_matcher,
    matcher_fill,
)
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.data.readers import StereoSample
from stereonet_ros.data.synthetic import SceneConfig, generate_pair
from stereonet_ros.pipeline.parameters import SPECS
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
                                      "confidence_thresholds", "served_confidence_thresholds"}
    low, high = result["overall"]["confidence_thresholds"]  # the constant network is equally sure everywhere
    assert low["kept_fraction"] == 1.0 and low["epe"] == pytest.approx(result["overall"]["stereonet"]["epe"])
    assert high["kept_fraction"] == 0.0 and "stereonet confidence >= 0.99: keeps   0.0%" in printed
    # guided, the hints' confidence (0.93) is below 0.99 too: nothing served is kept there either
    served_low, served_high = result["overall"]["served_confidence_thresholds"]
    assert served_low["kept_fraction"] == 1.0 and served_high["kept_fraction"] == 0.0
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


def _occluding_box_pair():
    """A textured background at 6 px with a box at 16 px in front of it (rows 16-47, x 80-119): the
    left view's 10 px left of the box see background the right view does not (x 70-79).
    Returns (left, right RGB uint8 (64, 192, 3), disparity (64, 192) px, occluded (64, 192) bool)."""
    rng = np.random.default_rng(5)
    height, width, back_d, box_d = 64, 192, 6, 16

    def texture(w):
        return cv2.GaussianBlur((rng.random((height, w)) * 255).astype(np.float32), (3, 3), 0)
    back, front = texture(width + back_d), texture(width)
    left, right = back[:, :width].copy(), back[:, back_d:back_d + width].copy()  # x_right = x_left - 6
    rows, box = slice(16, 48), slice(80, 120)
    left[rows, box] = front[rows, box]
    right[rows, 80 - box_d:120 - box_d] = front[rows, box]
    truth = np.full((height, width), float(back_d), np.float32)
    truth[rows, box] = box_d
    occluded = np.zeros((height, width), bool)
    occluded[rows, 80 - (box_d - back_d):80] = True

    def rgb(grey):
        return np.repeat(grey.clip(0, 255).astype(np.uint8)[..., None], 3, axis=2)
    return rgb(left), rgb(right), truth, occluded


@pytest.fixture(scope="module")
def constant_predictor(tmp_path_factory):
    path = write_constant_checkpoint(tmp_path_factory.mktemp("w") / "c.pt", levels=3)  # 28 px everywhere
    return StereoPredictor.from_checkpoint(path, device="cpu", precision="fp32")


def test_the_evaluators_default_is_what_the_node_serves_first_and_the_network_beside_it(constant_predictor):
    args = evaluate.build_parser().parse_args([])
    assert args.guide == evaluate.NODE_GUIDE == SPECS["guide"].default
    evaluation = evaluate.Evaluation(constant_predictor, ["sgbm"], levels=False, guide=args.guide)
    assert list(evaluation.methods)[:2] == [evaluate.GUIDED, "stereonet"]
    assert list(evaluate.Evaluation(constant_predictor, [], levels=False, guide="none").methods) == ["stereonet"]


def test_the_no_network_row_is_the_matcher_filled_from_the_left():
    """Exact where the matcher answered, the background in the occlusion beside the box, every
    pixel answered; hand-made: holes from the left, a row's leading holes from the right."""
    left, right, truth, occluded = _occluding_box_pair()
    hints = confident_disparity(left, right, guide_matcher(63))
    filled = matcher_fill(hints)
    hinted = np.isfinite(hints)
    assert hinted.mean() > 0.8 and np.isfinite(filled).all()
    np.testing.assert_array_equal(filled[hinted], hints[hinted])
    holes = occluded & ~hinted
    assert holes.sum() > 200  # most of the 320 occluded pixels: SGBM's left-right check refuses them
    np.testing.assert_allclose(filled[holes], 6.0, atol=1.0)  # the background, not the box's 16 px
    nan = np.nan
    hand_made = np.array([[nan, 3, nan, nan, 9, nan],  # an occlusion-like hole: the background
                          [nan, 9, nan, nan, 3, nan],  # a fall: from the left too
                          [nan] * 6], np.float32)  # nothing to fill from
    np.testing.assert_array_equal(matcher_fill(hand_made), [[3, 3, 3, 3, 9, 9], [9, 9, 9, 9, 3, 3], [0] * 6])


def test_the_no_network_row_and_the_error_budget_in_the_evaluation(constant_predictor):
    """The no-network row scores the matcher alone (the constant network is 10-22 px off); the
    budget's classes (hinted, network, occlusion) partition the served output: their pixels and
    bad-2 pixels sum to the served row's, their shares to 100 %, and each class is what it says."""
    left, right, truth, occluded = _occluding_box_pair()
    evaluation = evaluate.Evaluation(constant_predictor, [], levels=False, guide="sgbm", guide_rows=True)
    scene = SceneConfig(height=64, width=192, max_disparity=24)
    generated = generate_pair(3, scene)
    samples = [StereoSample(name="box", left=left, right=right, disparity=truth, nonoccluded=~occluded),
               StereoSample(name="generated", left=generated.left, right=generated.right,
                            disparity=generated.disparity_left, nonoccluded=~generated.occlusion_left)]
    rows = [evaluation.add(sample) for sample in samples]
    alone = Accumulator()
    alone.add(matcher_fill(confident_disparity(left, right, guide_matcher(63))), truth, max_disparity=63)
    assert rows[0]["sgbm:no-network"]["epe"] == pytest.approx(alone.metrics()["epe"]) and alone.metrics()["epe"] < 0.5
    assert rows[0]["stereonet"]["epe"] > 10
    budget = evaluation.overall()["budget"]
    served = evaluation.totals[evaluate.GUIDED]
    assert set(budget) == set(evaluate.BUDGET_CLASSES)
    assert sum(m["pixels"] for m in budget.values()) == served.pixels
    assert sum(m["bad2_pixels"] for m in budget.values()) == served.bad[2] > 0
    assert sum(m["share_pct"] for m in budget.values()) == pytest.approx(100.0)
    assert sum(m["bad2_share_pct"] for m in budget.values()) == pytest.approx(100.0)
    assert sum(m["epe"] * m["pixels"] for m in budget.values()) == pytest.approx(served.abs_error, rel=1e-5)
    assert budget["hinted"]["share_pct"] > 50 and budget["hinted"]["epe"] < 1.0  # the matcher's own pixels
    assert budget["network"]["epe"] > 10  # the constant network's 28 px decides there
    assert budget["occlusion"]["pixels"] > 0 and budget["occlusion"]["epe"] < 2.0  # the background, 6 px


def test_the_served_confidence_report_and_thresholds_cover_what_the_node_serves(constant_predictor):
    """Guided, --confidence-report and --confidence-thresholds measure the served confidence: the
    hinted pixels carry HINT_CONFIDENCE and are nearly all within 2 px; the network-decided report
    covers exactly the budget's network pixels with their errors, and a threshold above the
    network's confidence keeps the hinted and the occlusion-filled pixels only."""
    left, right, truth, occluded = _occluding_box_pair()
    evaluation = evaluate.Evaluation(constant_predictor, [], levels=False, guide="sgbm", guide_rows=True,
                                     confidence_report=True, thresholds=(0.0, OCCLUSION_CONFIDENCE))
    evaluation.add(StereoSample(name="box", left=left, right=right, disparity=truth, nonoccluded=~occluded))
    overall = evaluation.overall()
    served, network = (overall["served_confidence_report"][name] for name in ("served", "network-decided"))
    assert sum(row["pixels"] for row in served["deciles"]) == evaluation.totals[evaluate.GUIDED].pixels
    assert sum(row["pixels"] for row in network["deciles"]) == overall["budget"]["network"]["pixels"] > 0
    within = sum(row["within_px"] * row["pixels"] for row in network["deciles"]) / \
        overall["budget"]["network"]["pixels"]
    assert within == pytest.approx(1 - overall["budget"]["network"]["bad2"] / 100)  # the same pixels, the same errors
    top = served["deciles"][-1]
    assert top["low"] == pytest.approx(HINT_CONFIDENCE) and top["within_px"] > 0.9
    everything, trusted = overall["served_confidence_thresholds"]
    assert everything["kept_fraction"] == pytest.approx(1.0)
    budget = overall["budget"]
    assert BAND_LINE_CONFIDENCE < OCCLUSION_CONFIDENCE  # the band line's pixels fall below this threshold
    assert trusted["pixels"] == budget["hinted"]["pixels"] + budget["occlusion"]["pixels"]
