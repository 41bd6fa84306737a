"""The guide parameter in the frame's work (pipeline/frame.py, issue 43): `none` is the network
alone, `sgbm` puts the matcher's confident pixels in the result (exact where they are), a blank
pair (the matcher finds nothing) leaves the network's answer, and the guide changes between
frames without a new predictor."""

import time

import numpy as np
import pytest
import torch

from stereonet_ros.core.checkpoint import load_checkpoint, save_checkpoint, shipped_weights_path
from stereonet_ros.core.guide import Guide
from stereonet_ros.core.matcher import (
    BAND_LINE_CONFIDENCE,
    HINT_CONFIDENCE,
    OCCLUSION_CONFIDENCE,
    band_line,
    confident_disparity,
    fuse_with_hints,
    guide_matcher,
    occlusion_fill,
    snap_to_hints,
)
from stereonet_ros.core.model import make_hint_aware
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.data.synthetic import SceneConfig, generate_pair
from stereonet_ros.pipeline.frame import PreparedFrame, StereoPipeline

SHIPPED = shipped_weights_path(k=3, refinement_levels=3)


@pytest.fixture(scope="module")
def predictor():
    return StereoPredictor.from_checkpoint(SHIPPED, device="cpu", precision="fp32")


@pytest.fixture(scope="module")
def scene():
    return generate_pair(7, SceneConfig(height=96, width=448, max_disparity=24))


def _prepared(left, right, order="rgb"):
    return PreparedFrame(frame=None, left=left, right=right, color_order=order, geometry=None, calibration_error=None)


def test_guide_none_is_the_network_alone(predictor, scene):
    pipeline = StereoPipeline(predictor)
    assert pipeline.guide == "none"
    (got,), _ = pipeline.infer([_prepared(scene.left, scene.right)])
    want = predictor.predict(scene.left, scene.right)
    np.testing.assert_array_equal(got.disparity, want.disparity)
    np.testing.assert_array_equal(got.confidence, want.confidence)
    assert pipeline.matcher_seconds == 0.0


def test_the_guide_puts_the_matchers_pixels_in_and_changes_at_run_time(predictor, scene):
    pipeline = StereoPipeline(predictor)
    network = predictor.predict(scene.left, scene.right)
    pipeline.guide = "sgbm"  # between frames, the same predictor
    (guided,), _ = pipeline.infer([_prepared(scene.left, scene.right)])
    hints = confident_disparity(scene.left, scene.right, guide_matcher(192))
    hinted = np.isfinite(hints)
    assert hinted.mean() > 0.6  # the leftmost columns too (pad_left)
    background = occlusion_fill(hints)
    filled = np.isfinite(background)
    assert filled.any() and not (filled & hinted).any()
    line = band_line(hints)
    lined = np.isfinite(line)
    assert not (lined & (hinted | filled)).any()
    network_px = ~hinted & ~filled & ~lined
    np.testing.assert_array_equal(guided.disparity[hinted], hints[hinted])  # exact where the hints are
    np.testing.assert_array_equal(guided.disparity[filled], background[filled])
    np.testing.assert_array_equal(guided.disparity[lined], line[lined])
    np.testing.assert_array_equal(guided.confidence[lined], np.float32(BAND_LINE_CONFIDENCE))
    # where the network decides: the nearer side's hint when one is within SNAP_PX of its value, else its value
    snapped = snap_to_hints(network.disparity, hints)
    assert (np.isfinite(snapped) & network_px).any()
    np.testing.assert_array_equal(guided.disparity[network_px],
                                  np.where(np.isfinite(snapped), snapped, network.disparity)[network_px])
    np.testing.assert_array_equal(guided.confidence[hinted], np.float32(HINT_CONFIDENCE))
    np.testing.assert_array_equal(guided.confidence[filled], np.float32(OCCLUSION_CONFIDENCE))
    # where the network decides, its confidence through the file's second map (core/confidence.py)
    decided = predictor.decided_calibration
    own = network.confidence if decided is None else \
        decided.apply_to_probabilities(torch.from_numpy(network.confidence)).numpy()
    np.testing.assert_array_equal(guided.confidence[network_px], own[network_px])
    assert pipeline.matcher_seconds > 0
    visible = hinted & ~scene.occlusion_left
    truth = scene.disparity_left
    assert (np.abs(guided.disparity - truth)[visible].mean() < np.abs(network.disparity - truth)[visible].mean())
    pipeline.guide = "none"
    (back,), _ = pipeline.infer([_prepared(scene.left, scene.right)])
    np.testing.assert_array_equal(back.disparity, network.disparity)
    with pytest.raises(ValueError, match="guide must be one of"):
        pipeline.guide = "elas"


def test_a_blank_pair_leaves_the_networks_answer(predictor):
    """No hint anywhere: the network's disparity and its own confidence (the second map is for the
    holes of a matched frame; test_fusion.py)."""
    assert predictor.decided_calibration is not None  # the shipped file has one: this can fail
    blank = np.full((64, 96, 3), 128, np.uint8)
    pipeline = StereoPipeline(predictor, guide="sgbm")
    (guided,), _ = pipeline.infer([_prepared(blank, blank)])
    network = predictor.predict(blank, blank)
    np.testing.assert_array_equal(guided.disparity, network.disparity)
    np.testing.assert_array_equal(guided.confidence, network.confidence)


def test_a_pair_too_narrow_for_the_matcher_is_served_by_the_network(predictor):
    rng = np.random.default_rng(3)
    left, right = (rng.integers(0, 255, (16, 16), dtype=np.uint8) for _ in range(2))
    (guided,), _ = StereoPipeline(predictor, guide="sgbm").infer([_prepared(left, right)])
    np.testing.assert_array_equal(guided.disparity, predictor.predict(left, right).disparity)


def test_a_hint_aware_network_gets_the_hints_at_every_input_scale(tmp_path, scene):
    """Hint weights that are not zero (make_hint_aware's are, so any hints would change nothing):
    at each input_scale the served network pixels are the hinted network's, not the hint-free one's."""
    checkpoint = load_checkpoint(SHIPPED)
    model = make_hint_aware(checkpoint.build_model())
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for module in model.modules():
            if getattr(module, "hint_input", None) is not None:
                module.hint_input.weight.copy_(torch.randn(module.hint_input.weight.shape, generator=generator) * 0.1)
    path = tmp_path / "aware.pt"
    save_checkpoint(path, model, metadata=dict(checkpoint.metadata))
    aware = StereoPredictor.from_checkpoint(path, device="cpu", precision="fp32")
    pipeline = StereoPipeline(aware, guide="sgbm")
    for scale in (1.0, 0.5):
        # the frame's hints as the guide makes them at this scale (its matcher at the network's scale,
        # its range covering the network's: test_fusion.py checks those)
        hints = Guide(aware).hints(scene.left, scene.right, input_scale=scale)[0]
        network_px = ~np.isfinite(hints) & ~np.isfinite(occlusion_fill(hints))
        assert network_px.mean() > 0.02
        (guided,), _ = pipeline.infer([_prepared(scene.left, scene.right)], input_scale=scale)
        assert guided.disparity.shape == scene.left.shape[:2]
        hinted = aware.predict_batch([scene.left], [scene.right], input_scale=scale, hints=[hints])[0].disparity
        hint_free = aware.predict_batch([scene.left], [scene.right], input_scale=scale)[0].disparity
        np.testing.assert_array_equal(guided.disparity[network_px], fuse_with_hints(hinted, hints)[network_px])
        # these weights move the network's pixels by about 1 px on average (measured 0.95 and 0.88)
        assert np.abs(hinted - hint_free)[network_px].mean() > 0.3, scale


def test_the_bench_times_the_frame_with_and_without_the_guide(predictor, scene, monkeypatch):
    """The matcher made slower than the network by a known delay (the real matcher, then a sleep):
    the guided frame and the matcher's figure hold the delay, and only the guided frames ran it."""
    from stereonet_ros.core import guide
    from stereonet_ros.tools.bench.common import guide_frame_ms
    delay_s, calls, matcher = 0.5, [], guide.guide_hints

    def slow_matcher(*args, **kwargs):
        calls.append(1)
        time.sleep(delay_s)
        return matcher(*args, **kwargs)
    monkeypatch.setattr(guide, "guide_hints", slow_matcher)
    # a small crop: the network (tens of ms here, hundreds on a loaded machine) is quicker than the delay
    left, right = scene.left[:32, :64], scene.right[:32, :64]
    timing = guide_frame_ms(predictor, left, right, repeats=2)
    assert set(timing) == {"none", "sgbm", "matcher", "network", "wait", "fusion", "pipelined"}
    assert len(calls) == 3  # the warm-up and two guided frames; the unguided ones run no matcher
    assert timing["matcher"] >= delay_s * 1e3
    assert timing["sgbm"] >= delay_s * 1e3  # the frame waits for its matcher
    assert timing["none"] > 0
    # the stages add up to the guided frame (issue 49: within 10 %), and the wait holds the delay
    parts = timing["network"] + timing["wait"] + timing["fusion"]
    assert abs(parts - timing["sgbm"]) <= 0.1 * timing["sgbm"], timing
    assert timing["wait"] >= delay_s * 1e3 - timing["network"] - 50
    assert timing["pipelined"] >= timing["matcher"]  # the slower stage sets the rate


def test_the_guide_bench_prints_a_row_per_setting_with_plain_sgbm_beside_it(capsys):
    """`stereonet_bench guide`: one row per input_scale and matcher_scale (full size once), each
    with its stages and the plain SGBM frame of the same process."""
    from stereonet_ros.tools.bench import guide as bench_guide
    args = bench_guide.build_parser().parse_args(["--sizes", "256x96", "--input-scales", "1,0.5",
                                                  "--matcher-scales", "0,1", "--repeats", "1", "--precision", "fp32"])
    assert bench_guide.run(args) == 0
    rows = [line.split("|") for line in capsys.readouterr().out.splitlines() if line.strip().startswith("256x96")]
    assert [(float(row[1]), float(row[2])) for row in rows] == [(1.0, 0.0), (0.5, 0.0), (0.5, 1.0)]
    for row in rows:
        assert float(row[3]) > 0 and float(row[4]) > 0 and float(row[11]) > 0  # none, sgbm, plain SGBM ms
