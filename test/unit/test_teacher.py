"""The teacher: SGBM's confident pixels as labels, cached by pixels and settings, and trained on
exactly like ground truth (same scaling, cropping and loss mask)."""

from __future__ import annotations

import pathlib

import cv2
import numpy as np
import pytest
import torch

from stereonet_ros.core import matcher
from stereonet_ros.data import teacher
from stereonet_ros.data.datasets import MixedStereo
from stereonet_ros.data.readers import BenchmarkDataset, SampleFile, StereoSample, read_unlabelled_pairs
from stereonet_ros.data.synthetic import SceneConfig, generate_pair
from stereonet_ros.training.train import main as train
from stereonet_ros.training.train.data import make_validation, split_validation_pairs
from stereonet_ros.training.train.options import build_parser
from stereonet_ros.training.train.steps import random_crop

TINY = ["--k", "3", "--refinement-levels", "1", "--channels", "8", "--max-disparity", "31", "--workers", "0",
        "--no-progress", "--threads", "1", "--precision", "fp32"]


@pytest.fixture(scope="module")
def scene():
    return generate_pair(5, SceneConfig(height=96, width=192, max_disparity=24.0))


def test_labels_are_sgbms_kept_pixels_and_nan_elsewhere(scene):
    settings = matcher.MatcherSettings(max_disparity=32)
    labels = matcher.confident_disparity(scene.left, scene.right, settings)
    grey = [cv2.cvtColor(view, cv2.COLOR_RGB2GRAY) for view in (scene.left, scene.right)]
    raw = cv2.StereoSGBM_create(minDisparity=0, numDisparities=32, blockSize=5, P1=200, P2=800, disp12MaxDiff=1,
                                uniquenessRatio=15, speckleWindowSize=100, speckleRange=2,
                                mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY).compute(*grey)
    kept = raw > 0
    assert 0.3 < kept.mean() < 1.0  # a real share is kept, and the left border (x < d) is not
    assert np.array_equal(np.isfinite(labels), kept)
    assert np.array_equal(labels[kept], raw[kept].astype(np.float32) / 16)
    # The labels are worth learning from: on the kept pixels they agree with the true disparity.
    assert np.median(np.abs(labels[kept] - scene.disparity_left[kept])) < 0.5


def test_a_stricter_uniqueness_keeps_fewer_pixels(scene):
    settings = {uniqueness: matcher.MatcherSettings(max_disparity=32, uniqueness=uniqueness) for uniqueness in (5, 40)}
    loose = matcher.confident_disparity(scene.left, scene.right, settings[5])
    strict = matcher.confident_disparity(scene.left, scene.right, settings[40])
    assert np.isfinite(strict).sum() < np.isfinite(loose).sum()


def test_search_range_is_a_multiple_of_16_below_the_width():
    settings = matcher.MatcherSettings(max_disparity=100)
    assert settings.search_range(1000) == 112 and settings.search_range(70) == 64
    with pytest.raises(ValueError, match="too narrow"):
        settings.search_range(16)


def test_cache_computes_once_and_a_changed_image_or_setting_is_a_new_label(scene, tmp_path):
    settings = matcher.MatcherSettings(max_disparity=32)
    cache = teacher.TeacherCache(tmp_path / "cache", settings)
    first = cache.labels(scene.left, scene.right)
    again = cache.labels(scene.left, scene.right)
    assert cache.computed == 1 and len(list((tmp_path / "cache").glob("*.npy"))) == 1
    np.testing.assert_array_equal(first, again)
    # A new object over the same folder reads the label instead of computing it.
    reader = teacher.TeacherCache(tmp_path / "cache", settings)
    np.testing.assert_array_equal(reader.labels(scene.left, scene.right), first)
    assert reader.computed == 0
    changed = scene.left.copy()
    changed[40:60, 80:120] = 255 - changed[40:60, 80:120]
    cache.labels(changed, scene.right)
    assert cache.computed == 2
    stricter = teacher.TeacherCache(tmp_path / "cache", matcher.MatcherSettings(max_disparity=32, uniqueness=30))
    stricter.labels(scene.left, scene.right)
    assert stricter.computed == 1 and len(list((tmp_path / "cache").glob("*.npy"))) == 3
    assert not list((tmp_path / "cache").glob("*.tmp"))  # written whole, then renamed
    # A damaged cache file is computed again, not trusted.
    for path in (tmp_path / "cache").glob("*.npy"):
        np.save(path, np.zeros((3, 3), np.int16))
    np.testing.assert_array_equal(reader.labels(scene.left, scene.right), first)
    assert reader.computed == 1


def test_teacher_pairs_scale_and_crop_exactly_as_ground_truth(scene, tmp_path):
    """A teacher pair through MixedStereo's scaling and the trainer's crop gives the same tensors as
    a labelled pair whose ground truth is those labels: one code path, NaN kept NaN."""
    cache = teacher.TeacherCache(tmp_path / "cache", matcher.MatcherSettings(max_disparity=32))
    labels = cache.labels(scene.left, scene.right)
    pair = StereoSample(name="p", left=scene.left, right=scene.right, disparity=scene.disparity_left)
    teacher_files = teacher.with_teacher_labels([SampleFile("p", lambda: pair)], cache)
    as_ground_truth = SampleFile("p", lambda: StereoSample(name="p", left=scene.left, right=scene.right,
                                                           disparity=labels))
    kwargs = dict(synthetic=None, real_fraction=1.0, seed=4, scale_range=(0.75, 0.75))
    taught = MixedStereo(real=BenchmarkDataset([as_ground_truth]), teacher=BenchmarkDataset(teacher_files),
                         teacher_fraction=1.0, **kwargs)
    labelled = MixedStereo(real=BenchmarkDataset([as_ground_truth]), **kwargs)
    assert teacher_files[0].name == "teacher/p"
    for index in range(3):
        a, b = taught[index], labelled[index]
        expected = cv2.resize(labels, a["left"].shape[:0:-1], interpolation=cv2.INTER_NEAREST) * 0.75
        np.testing.assert_allclose(a["disparity"][0].numpy(), expected, rtol=1e-6)  # NaN where NaN
        for key in ("left", "right", "disparity"):  # the same draws: a teacher pair is a labelled pair
            np.testing.assert_array_equal(a[key].numpy(), b[key].numpy())
        crops = [random_crop({**item, "labelled": torch.tensor(True)}, "48x96",
                                   torch.Generator().manual_seed(index)) for item in (a, b)]
        np.testing.assert_array_equal(crops[0]["disparity"].numpy(), crops[1]["disparity"].numpy())
        assert crops[0]["disparity"].shape == (1, 48, 96) and crops[0]["left"].shape == (3, 48, 96)


def test_pairs_that_have_ground_truth_get_no_teacher_labels(scene, tmp_path):
    other = generate_pair(6, SceneConfig(height=96, width=192, max_disparity=24.0))
    for name, pair in (("same", scene), ("other", other)):
        (tmp_path / name).mkdir()
        cv2.imwrite(str(tmp_path / name / "im0.png"), pair.left[..., ::-1])
        cv2.imwrite(str(tmp_path / name / "im1.png"), pair.right[..., ::-1])
    labelled = [SampleFile("gt", lambda: StereoSample(name="gt", left=scene.left, right=scene.right,
                                                      disparity=scene.disparity_left))]
    kept, dropped = teacher.without_labelled_images(list(read_unlabelled_pairs(tmp_path)), labelled)
    assert [f.name for f in kept] == ["unlabelled/other"] and dropped == ["unlabelled/same"]


def write_pairs_csv(root: pathlib.Path, scenes: tuple[str, ...] = ("s0", "s1")) -> None:
    """A pairs.csv folder of generated Middlebury-2006-like scenes (48x96, d = value / 4)."""
    rows = ["benchmark,scene,left,right,disp_left,width,height,gt_format,disp_scale,source_repo"]
    for index, scene in enumerate(scenes):
        pair = generate_pair(index, SceneConfig(height=48, width=96, max_disparity=20.0))
        folder = root / "middlebury2006" / scene
        folder.mkdir(parents=True)
        cv2.imwrite(str(folder / "view1.png"), pair.left[..., ::-1])
        cv2.imwrite(str(folder / "view5.png"), pair.right[..., ::-1])
        cv2.imwrite(str(folder / "disp1.png"), np.clip(np.round(pair.disparity_left * 4), 1, 255).astype(np.uint8))
        rel = f"middlebury2006/{scene}"
        rows.append(f"middlebury2006,{scene},{rel}/view1.png,{rel}/view5.png,{rel}/disp1.png,96,48,png,"
                    "disparity=value/4,test")
    (root / "pairs.csv").write_text("\n".join(rows) + "\n")


def test_trainer_learns_from_teacher_pairs_and_validates_on_held_out_scenes(scene, tmp_path, capsys):
    data = tmp_path / "train"
    write_pairs_csv(data)
    sequence = tmp_path / "sequences" / "cam" / "seq"
    for side, view in (("left", scene.left), ("right", scene.right)):
        (sequence / side).mkdir(parents=True)
        cv2.imwrite(str(sequence / side / "000000.png"), view[..., ::-1])
    out = tmp_path / "run"
    assert train.main(["--out", str(out), "--data", "pairs_csv", "--data-root", str(data), "--steps", "4",
                       "--teacher-data", f"sequences:{tmp_path / 'sequences'}", "--teacher-fraction", "0.5",
                       "--teacher-cache", str(tmp_path / "cache"), "--validation-pairs", "s1", "--crop", "48x96",
                       "--log-every", "1", "--validate-every", "4", *TINY]) == 0
    printed = capsys.readouterr().out
    assert "teacher labels for 1 pairs (1 computed" in printed
    assert len(list((tmp_path / "cache").glob("*.npy"))) == 1
    args = build_parser().parse_args(["--out", str(out), "--data", "pairs_csv", "--data-root", str(data),
                                            "--validation-pairs", "s1", *TINY])
    training, held = split_validation_pairs(args)
    assert [f.name for f in held] == ["train/middlebury2006/s1/view1.png"] and len(training) == 1
    assert len(make_validation(args, None)) == 1
    for bad in (["--validation-pairs", "nowhere"], ["--teacher-fraction", "0.5"],
                ["--teacher-data", "nosuchreader:x", "--teacher-fraction", "0.5"]):
        assert train.main(["--out", str(tmp_path / "bad"), "--data", "pairs_csv", "--data-root", str(data),
                           "--steps", "1", *bad, *TINY]) == 2
