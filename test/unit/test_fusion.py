"""The guide on the network's device (issue 49): the torch fusion (core/fusion.py) gives what the
numpy reference (core/matcher.py) gives, the matcher's range follows input_scale, and a failing
matcher costs the frame its hints, not its output."""

import threading
import time

import cv2
import numpy as np
import pytest
import torch

from stereonet_ros.core import fusion, guide
from stereonet_ros.core.checkpoint import shipped_weights_path
from stereonet_ros.core.matcher import (
    BAND_LINE_CONFIDENCE,
    BAND_LINE_REACH_PX,
    HINT_CONFIDENCE,
    OCCLUSION_CONFIDENCE,
    SNAP_PX,
    band_line,
    confident_disparity,
    fuse_with_hints,
    occlusion_fill,
    snap_to_hints,
)
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.data.sample import load_sample_pair
from stereonet_ros.data.synthetic import SceneConfig, generate_pair
from stereonet_ros.pipeline.frame import PreparedFrame, StereoPipeline


@pytest.fixture(scope="module")
def predictor():
    return StereoPredictor.from_checkpoint(shipped_weights_path(k=3, refinement_levels=3), device="cpu",
                                           precision="fp32")


def _prepared(left, right):
    return PreparedFrame(frame=None, left=left, right=right, color_order="rgb", geometry=None, calibration_error=None)


def _numpy_reference(disparity, confidence, hints):
    """The numpy fusion the torch one replaced (core/matcher.py), with the snap and the band line
    of issue 48."""
    background = occlusion_fill(hints)
    lined = np.where(np.isfinite(band_line(hints)), np.float32(BAND_LINE_CONFIDENCE), confidence)
    filled = np.where(np.isfinite(background), np.float32(OCCLUSION_CONFIDENCE), lined)
    return (fuse_with_hints(disparity, hints, background=background),
            np.where(np.isfinite(hints), np.float32(HINT_CONFIDENCE), filled).astype(np.float32))


def _pairs():
    sample = load_sample_pair()
    scene = generate_pair(11, SceneConfig(height=120, width=400, max_disparity=40))
    return {"bedroom": (sample.left, sample.right), "synthetic": (scene.left, scene.right)}


@pytest.mark.parametrize("name", ["bedroom", "synthetic"])
def test_the_torch_fusion_equals_the_numpy_one(name):
    left, right = _pairs()[name]
    hints = confident_disparity(left, right, guide.matcher_settings(192))
    rng = np.random.default_rng(0)
    disparity = (rng.random(hints.shape) * 60).astype(np.float32)
    confidence = rng.random(hints.shape).astype(np.float32)
    background = occlusion_fill(hints)
    assert np.isfinite(hints).mean() > 0.3 and np.isfinite(background).sum() > 50  # every rule has pixels to act on
    assert name != "bedroom" or np.isfinite(band_line(hints)).sum() > 500  # the band line too
    want_d, want_c = _numpy_reference(disparity, confidence, hints)
    # a batch of two, the second frame's hints flipped: each frame fused with its own hints
    batch = [torch.from_numpy(np.stack([a, a[:, ::-1].copy()])) for a in (disparity, confidence, hints)]
    got_d, got_c = fusion.fuse(*batch)
    np.testing.assert_allclose(got_d[0].numpy(), want_d, atol=1e-4, rtol=0)
    np.testing.assert_allclose(got_c[0].numpy(), want_c, atol=1e-6, rtol=0)
    flipped = _numpy_reference(disparity[:, ::-1], confidence[:, ::-1], hints[:, ::-1].copy())
    np.testing.assert_allclose(got_d[1].numpy(), flipped[0], atol=1e-4, rtol=0)


def test_the_fusion_refuses_maps_of_another_size():
    with pytest.raises(ValueError, match="hints of shape"):
        fusion.fuse(torch.zeros(1, 4, 6), torch.zeros(1, 4, 6), torch.zeros(1, 4, 5))


def _near_object_pair(*, background_d=30, object_d=250, height=96, width=640):
    """A textured wall at ``background_d`` px with a textured box at ``object_d`` px in front of
    it (columns 300-420 of the left view): beyond the shipped network's 192 px at full size."""
    rng = np.random.default_rng(5)
    wall = cv2.GaussianBlur(rng.integers(0, 255, (height, width + 400)).astype(np.uint8), (3, 3), 0)
    box = cv2.GaussianBlur(rng.integers(0, 255, (height, width + 400)).astype(np.uint8), (3, 3), 0)
    columns = np.arange(width)
    left = wall[:, :width].copy()
    inside = (columns >= 300) & (columns < 420)
    left[:, inside] = box[:, columns[inside]]
    right = wall[:, background_d:background_d + width].copy()
    seen = (columns + object_d >= 300) & (columns + object_d < 420)
    right[:, seen] = box[:, columns[seen] + object_d]
    truth = np.where(inside, object_d, background_d).astype(np.float32)
    return left, right, np.broadcast_to(truth, (height, width))


def test_the_matchers_range_follows_the_networks_input_scale(predictor):
    """At input_scale 0.5 the network searches 384 px of the full image: the matcher does too,
    so the box at 250 px gets its true disparity, not a false one within 192 px."""
    left, right, truth = _near_object_pair()
    assert guide.matcher_settings(192, input_scale=0.5).max_disparity == 384
    assert guide.matcher_settings(192, input_scale=0.5, matcher_scale=0.5).max_disparity == 192
    hints, _ = guide.Guide(predictor).hints(left, right, input_scale=0.5)
    box = np.zeros(truth.shape, bool)
    box[8:-8, 310:410] = True
    found = np.isfinite(hints) & box
    assert found.mean() / box.mean() > 0.5
    error = np.abs(hints - truth)[found]
    assert np.mean(error <= 1.0) > 0.98, np.percentile(error, [50, 90, 99])
    # and never a hint beyond what was searched
    assert np.nanmax(hints) < 384


def test_a_failing_matcher_leaves_the_frame_to_the_network(predictor, monkeypatch):
    scene = generate_pair(3, SceneConfig(height=64, width=160, max_disparity=20))

    def broken(*args, **kwargs):
        raise cv2.error("OpenCV(4.x) stereosgbm.cpp: error: (-215:Assertion failed) in function 'compute'")
    monkeypatch.setattr(guide, "guide_hints", broken)
    pipeline = StereoPipeline(predictor, guide="sgbm")
    (served,), _ = pipeline.infer([_prepared(scene.left, scene.right)])
    alone = predictor.predict(scene.left, scene.right)
    np.testing.assert_array_equal(served.disparity, alone.disparity)
    np.testing.assert_array_equal(served.confidence, alone.confidence)
    assert pipeline.matcher_failures == 1 and "error" in pipeline.last_matcher_failure


def test_a_failed_network_leaves_no_matcher_work_queued(predictor, monkeypatch):
    """Three frames in a batch, the network fails at once: the matcher job already running
    finishes, the two queued behind it never run."""
    scene = generate_pair(4, SceneConfig(height=64, width=160, max_disparity=20))
    calls, started = [], threading.Event()

    def slow(*args, **kwargs):
        calls.append(1)
        started.set()
        time.sleep(0.3)
        return np.full(args[0].shape[:2], np.nan, np.float32)

    def failing(*args, **kwargs):
        started.wait(5.0)  # the first job is on the matcher's thread
        raise RuntimeError("CUDA out of memory")
    monkeypatch.setattr(guide, "guide_hints", slow)
    monkeypatch.setattr(predictor, "predict_tensors", failing)
    with pytest.raises(RuntimeError, match="out of memory"):
        guide.Guide(predictor).predict_batch([scene.left] * 3, [scene.right] * 3)
    guide._matcher_pool().submit(lambda: None).result(timeout=10)  # whatever was queued has run by now
    assert len(calls) == 1


def test_a_frames_matcher_started_early_is_the_one_its_inference_uses(predictor, monkeypatch):
    """The pipelined way (issue 49 item 4): match() starts frame N+1's matcher at once, infer
    (matched=...) takes its result without matching again, and gives what infer alone gives."""
    scene = generate_pair(9, SceneConfig(height=64, width=192, max_disparity=20))
    pipeline = StereoPipeline(predictor, guide="sgbm")
    prepared = [_prepared(scene.left, scene.right)]
    (alone,), _ = pipeline.infer(prepared)
    calls, matcher = [], guide.guide_hints

    def counted(*args, **kwargs):
        calls.append(1)
        return matcher(*args, **kwargs)
    monkeypatch.setattr(guide, "guide_hints", counted)
    matched = pipeline.match(prepared)
    matched[0].result(timeout=30)  # done before the network starts: the frame waits for nothing
    (early,), _ = pipeline.infer(prepared, matched=matched)
    assert len(calls) == 1 and pipeline.stages.wait < 0.05
    np.testing.assert_array_equal(early.disparity, alone.disparity)
    np.testing.assert_array_equal(early.confidence, alone.confidence)
    pipeline.guide = "none"  # turned off in between: the job is dropped, the network serves alone
    assert pipeline.match(prepared) is None


def test_the_hints_part_of_the_fusion_runs_on_the_matchers_thread(predictor, monkeypatch):
    """fusion.prepare (everything the fusion needs of the hints alone) runs in the matcher's job,
    beside the network, and the frame's fusion after the network takes it up instead of preparing
    again; a batch, or a frame whose matcher failed, prepares after the network. The output is
    the one fuse() gives from the hints."""
    scene = generate_pair(5, SceneConfig(height=64, width=192, max_disparity=20))
    threads, prepare = [], fusion.prepare

    def watched(*args, **kwargs):
        threads.append(threading.current_thread().name)
        return prepare(*args, **kwargs)
    monkeypatch.setattr(fusion, "prepare", watched)
    served = guide.Guide(predictor)
    (one,) = served.predict_batch([scene.left], [scene.right])
    assert len(threads) == 1 and threads[0].startswith("stereonet_matcher")
    hints = served.hints(scene.left, scene.right)[0]
    network = predictor.predict(scene.left, scene.right)
    want_d, want_c = fusion.fuse(torch.from_numpy(network.disparity)[None], torch.from_numpy(network.confidence)[None],
                                 torch.from_numpy(hints)[None], decided=predictor.decided_calibration)
    np.testing.assert_array_equal(one.disparity, want_d[0].numpy())
    np.testing.assert_array_equal(one.confidence, want_c[0].numpy())
    threads.clear()
    served.predict_batch([scene.left] * 2, [scene.right] * 2)
    assert threads[-1] == threading.current_thread().name  # the batch's own, after the network


def test_the_network_picks_the_side_and_the_matcher_gives_the_value():
    """snap_to_hints on hand-made rows: the nearer side's hint (the left one on a tie), nothing
    beyond snap_px or where no hint lies on either side; the torch fusion serves it where the
    network decides, and the hints and their confidence stay as they were."""
    nan = np.nan
    hints = np.array([[30, nan, nan, nan, 10],   # 30 ... 10: the right side farther (a fall), no occlusion
                      [nan, nan, 5, nan, nan],   # one hint: either side of it takes it where near
                      [nan, nan, nan, nan, nan]], np.float32)  # nothing to snap to
    network = np.array([[12, 21, 19, 11, 30],
                        [40, 6, 5, 4.5, 29.5],
                        [7, 7, 7, 7, 7]], np.float32)
    got = snap_to_hints(network, hints, snap_px=SNAP_PX)
    # 21: 9 px from 30, 11 from 10 -> 30; 19: 11 and 9 -> 10; 40 and 29.5: 35 and 24.5 px from 5, beyond 24
    expected = np.array([[30, 30, 10, 10, 10], [nan, 5, 5, 5, nan], [nan] * 5], np.float32)
    np.testing.assert_array_equal(got, expected)
    tie_network, tie_hints = np.array([[0, 20, 0]], np.float32), np.array([[30, nan, 10]], np.float32)
    assert snap_to_hints(tie_network, tie_hints)[0, 1] == 30  # 30 and 10 are both 10 px from 20: the left one
    tied, _ = fusion.fuse(torch.from_numpy(tie_network)[None], torch.zeros(1, 1, 3), torch.from_numpy(tie_hints)[None])
    assert tied[0, 0, 1] == 30
    disparity, confidence = torch.from_numpy(network)[None], torch.full((1, 3, 5), 0.5)
    fused, trust = fusion.fuse(disparity, confidence, torch.from_numpy(hints)[None])
    np.testing.assert_array_equal(fused[0].numpy(), fuse_with_hints(network, hints))
    np.testing.assert_array_equal(fused[0].numpy(), np.where(np.isnan(expected), network, expected))
    np.testing.assert_array_equal(trust[0, 0].numpy(), np.float32([HINT_CONFIDENCE, 0.5, 0.5, 0.5, HINT_CONFIDENCE]))
    unsnapped, _ = fusion.fuse(disparity, confidence, torch.from_numpy(hints)[None], snap_px=None)
    np.testing.assert_array_equal(unsnapped[0, 0].numpy(), [30, 21, 19, 11, 10])


def _slanted_rows(height=40, width=160, first=48, slope=0.25):
    """A slanted plane d = 60 - slope * x, its hints from column ``first`` on (the band silent)."""
    truth = np.broadcast_to(60.0 - slope * np.arange(width, dtype=np.float32), (height, width)).astype(np.float32)
    hints = truth.copy()
    hints[:, :first] = np.nan
    return truth, hints


def test_the_band_line_carries_a_slanted_surface_into_the_band():
    """Left of the row's first hint the band line serves the plane the hints lie on (the snap would
    hold the first hint's value: 12 px short at the image edge here), up to BAND_LINE_REACH_PX from
    it; a row whose first hints hold a step, or whose neighbours disagree on the slope, gets none;
    torch gives what numpy gives, and the pixels it serves are not the network's."""
    truth, hints = _slanted_rows()
    network = np.full(hints.shape, 45.0, np.float32)
    np.testing.assert_allclose(fuse_with_hints(network, hints)[:, :48], truth[:, :48], atol=1e-4)
    assert np.abs(fuse_with_hints(network, hints, band=False)[:, 0] - truth[:, 0]).min() == pytest.approx(12.0)
    far = _slanted_rows(first=100)[1]  # beyond the reach: the band line stops 64 px left of the first hint
    line = band_line(far)
    reached = 100 - BAND_LINE_REACH_PX
    assert np.isnan(line[:, :reached]).all() and np.isfinite(line[:, reached:100]).all()
    stepped = hints.copy()
    stepped[:, 58:] += 5.0  # a step 10 px into the window: no line fits it
    assert np.isnan(band_line(stepped)).all()
    zigzag = hints.copy()  # every other row falls the other way: the neighbours disagree on the slope
    zigzag[1::2, 48:] = 48.0 + 0.25 * np.arange(160 - 48, dtype=np.float32)
    assert np.isnan(band_line(zigzag)).all()
    for case in (hints, far, stepped, zigzag):
        np.testing.assert_array_equal(fusion.band_line(torch.from_numpy(case)[None])[0].numpy(), band_line(case))
    fused, trust = fusion.fuse(torch.from_numpy(network)[None], torch.full((1, *hints.shape), 0.5),
                               torch.from_numpy(hints)[None])
    np.testing.assert_array_equal(fused[0].numpy(), fuse_with_hints(network, hints))
    assert (trust[0, :, :48] == np.float32(BAND_LINE_CONFIDENCE)).all()
    assert not fusion.network_decided(torch.from_numpy(hints))[:, :48].any()


def test_the_second_map_reaches_only_the_pixels_the_network_decides():
    """A checkpoint's decided map (core/confidence.py: DECIDED_METADATA_KEY) reaches the served
    confidence where the network decides, and nowhere else; it round-trips through the metadata."""
    from stereonet_ros.core.confidence import DECIDED_METADATA_KEY, METADATA_KEY, ConfidenceCalibration
    decided = ConfidenceCalibration(scores=(0.0, 6.0), probabilities=(0.6, 0.6))  # a flat 0.6
    metadata = decided.to_metadata(DECIDED_METADATA_KEY)
    assert METADATA_KEY not in metadata and ConfidenceCalibration.from_metadata(metadata) is None
    assert ConfidenceCalibration.from_metadata(metadata, key=DECIDED_METADATA_KEY) == decided
    left, right = _pairs()["synthetic"]
    hints = torch.from_numpy(confident_disparity(left, right, guide.matcher_settings(192)))[None]
    disparity, confidence = torch.full_like(hints, 20.0), torch.full_like(hints, 0.3)
    _, plain = fusion.fuse(disparity, confidence, hints)
    _, mapped = fusion.fuse(disparity, confidence, hints, decided=decided)
    own = fusion.network_decided(hints)
    assert own.any()
    assert torch.equal(mapped[~own], plain[~own])
    assert torch.allclose(mapped[own], torch.tensor(0.6)) and torch.allclose(plain[own], torch.tensor(0.3))


def test_the_shipped_second_map_through_its_lookup_table_is_the_map():
    """The fusion applies the decided map through a lookup table (core/confidence.py): within
    3e-3 of the map itself over 0..1 (1e-4 on average), and the shipped default carries one."""
    decided = StereoPredictor.from_checkpoint(shipped_weights_path(k=3, refinement_levels=3), device="cpu",
                                              precision="fp32").decided_calibration
    assert decided is not None and "where the network decides" in decided.fitted_on
    values = torch.rand(100_000, generator=torch.Generator().manual_seed(0))
    exact, looked_up = decided.apply(values), decided.apply_to_probabilities(values)
    assert float((exact - looked_up).abs().max()) < 3e-3 and float((exact - looked_up).abs().mean()) < 1e-4
    assert torch.all(looked_up[1:][values[1:] > values[:-1]] >= 0)  # probabilities

