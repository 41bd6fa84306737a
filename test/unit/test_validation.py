"""The trainer's validation by kind of scene: held-out pairs leave every training source, each kind
is scored on its own (ground truth or the teacher's confident pixels) and best.pt follows the
mean over kinds."""

from __future__ import annotations

import csv
import pathlib

import cv2
import numpy as np
import pytest
import torch
from test_teacher import write_pairs_csv

from stereonet_ros.core.checkpoint import load_checkpoint
from stereonet_ros.core.matcher import MatcherSettings
from stereonet_ros.data.readers import READERS
from stereonet_ros.data.synthetic import SceneConfig, generate_pair
from stereonet_ros.data.teacher import TeacherCache
from stereonet_ros.training import validation
from stereonet_ros.training.train import main as train
from stereonet_ros.training.validation import KINDS_SPLIT, ValidationGroup, resolve_split

TINY = ["--k", "3", "--refinement-levels", "1", "--channels", "8", "--max-disparity", "31", "--workers", "0",
        "--no-progress", "--threads", "1", "--precision", "fp32"]

# A split of the tiny folder below: one labelled scene, one sequence (every other frame scored),
# and a place held out of the unlabelled copies too.
TINY_SPLIT = (
    ValidationGroup("indoor", "pairs_csv", ".", r"/held_scene/"),
    ValidationGroup("driving", "sequences", "sequences", r"/cam/held_seq/", teacher=True, every=2),
    ValidationGroup("outdoor", "sequences", "sequences", r"/cam/forest_", teacher=True, holds_out=r"/forest_"),
)


def _write_training_folder(root: pathlib.Path) -> None:
    """pairs.csv with three labelled scenes, sequences/cam/{held_seq (3 frames), kept_seq, forest_1},
    unlabelled/forest_2 (the held-out place's other copy) and unlabelled/meadow."""
    write_pairs_csv(root, ("held_scene", "kept_a", "kept_b"))
    frames = {"held_seq": 3, "kept_seq": 2, "forest_1": 1}
    seed = 10
    for sequence, count in frames.items():
        for frame in range(count):
            pair = generate_pair(seed, SceneConfig(height=64, width=128, max_disparity=24.0))
            seed += 1
            for side, view in (("left", pair.left), ("right", pair.right)):
                (root / "sequences" / "cam" / sequence / side).mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(root / "sequences" / "cam" / sequence / side / f"{frame:06d}.png"), view[..., ::-1])
    for place in ("forest_2", "meadow"):
        pair = generate_pair(seed, SceneConfig(height=64, width=128, max_disparity=24.0))
        seed += 1
        (root / "unlabelled" / place).mkdir(parents=True)
        cv2.imwrite(str(root / "unlabelled" / place / "im0.png"), pair.left[..., ::-1])
        cv2.imwrite(str(root / "unlabelled" / place / "im1.png"), pair.right[..., ::-1])


def test_held_out_pairs_are_validated_by_kind_and_kept_out_of_every_source(tmp_path):
    root = tmp_path / "train"
    _write_training_folder(root)
    held = resolve_split(TINY_SPLIT, root, teacher_cache=TeacherCache(tmp_path / "cache", MatcherSettings(32)))
    assert [label for label, _ in held.groups] == ["indoor (ground truth)", "driving (teacher)", "outdoor (teacher)"]
    assert [len(dataset) for _, dataset in held.groups] == [1, 2, 1]  # frames 0 and 2 of held_seq
    driving = held.groups[1][1][0]
    labelled = torch.isfinite(driving["disparity"])
    assert 0.2 < float(labelled.float().mean()) < 1.0  # the teacher's confident pixels, NaN elsewhere
    names = [found.name for reader, folder in (("pairs_csv", "."), ("sequences", "sequences"),
                                               ("unlabelled", "unlabelled"))
             for found in READERS[reader](root / folder)]
    kept = [name for name in names if held.keeps(name)]
    assert kept == ["train/middlebury2006/kept_a/view1.png", "train/middlebury2006/kept_b/view1.png",
                    "sequences/cam/kept_seq/000000", "sequences/cam/kept_seq/000001", "unlabelled/meadow"]
    with pytest.raises(validation.ValidationSplitError, match="no sequences pair .* matches"):
        resolve_split((ValidationGroup("nowhere", "sequences", "sequences", r"/absent/", teacher=True),), root)


def test_score_is_the_mean_over_kinds_whatever_their_sizes():
    figures = {"a (ground truth)": [3.0, 2.0], "b (teacher)": [1.0, 1.0]}
    assert validation.score(figures) == [2.0, 1.5]
    assert validation.describe(figures) == "a (ground truth)=2.000;b (teacher)=1.000"


def test_trainer_with_a_kind_split_reports_every_kind_and_keeps_best_by_their_mean(tmp_path, monkeypatch, capsys):
    root = tmp_path / "train"
    _write_training_folder(root)
    monkeypatch.setitem(validation.SPLITS, "tiny", TINY_SPLIT)
    out = tmp_path / "run"
    assert train.main(["--out", str(out), "--data", "pairs_csv", "--data-root", str(root), "--validation-split", "tiny",
                       "--teacher-data", f"sequences:{root / 'sequences'}", "--teacher-data",
                       f"unlabelled:{root / 'unlabelled'}", "--teacher-fraction", "0.5",
                       "--teacher-cache", str(tmp_path / "cache"), "--crop", "48x96", "--steps", "6",
                       "--validate-every", "3", "--log-every", "3", "--lr", "3e-3", *TINY]) == 0
    printed = capsys.readouterr().out
    # sequences: kept_seq's 2 frames; unlabelled: meadow (forest_2 is the held-out place)
    assert "teacher labels for 3 pairs" in printed and "5 held out for validation" in printed
    with open(out / "log.csv") as handle:
        rows = [row for row in csv.DictReader(handle) if row["val_epe_px"]]
    assert [int(row["step"]) for row in rows] == [3, 6]
    for row in rows:
        kinds = dict(entry.split("=") for entry in row["val_kinds"].split(";"))
        assert list(kinds) == ["indoor (ground truth)", "driving (teacher)", "outdoor (teacher)"]
        assert float(row["val_epe_px"]) == pytest.approx(np.mean([float(v) for v in kinds.values()]), abs=2e-3)
    best = load_checkpoint(out / "best.pt").metadata["best_validation"]
    assert best["epe_px"] == pytest.approx(min(float(row["val_epe_px"]) for row in rows), abs=1e-4)
    assert set(best["groups_level_epe_px"]) == {"indoor (ground truth)", "driving (teacher)", "outdoor (teacher)"}
    assert train.main(["--out", str(tmp_path / "bad"), "--data", "folder", "--data-root", str(root),
                       "--validation-split", "tiny", "--steps", "1", *TINY]) == 2


def test_the_kinds_split_fits_the_shared_training_folder(shared_train):
    """Every group of the shipped split finds its pairs in ../shared/data/train, and none of them,
    nor the other copies of the held-out places, is left in any training source."""
    held = resolve_split(KINDS_SPLIT, shared_train, teacher_cache=TeacherCache(settings=MatcherSettings()))
    assert {label.split(" (")[0] for label, _ in held.groups} == {"middlebury", "driving", "outdoor", "indoor grey"}
    assert all(len(dataset) > 0 for _, dataset in held.groups)
    held_names = [file.name for _, dataset in held.groups for part in getattr(dataset, "datasets", [dataset])
                  for file in part.files]
    assert not any(held.keeps(name.removeprefix("teacher/")) for name in held_names)
    training = [found.name for reader, folder in (("pairs_csv", "."), ("sequences", "sequences"),
                                                  ("unlabelled", "unlabelled"))
                for found in READERS[reader](shared_train / folder) if held.keeps(found.name)]
    for place in ("terrace_", "eth3d/forest_", "eth3d_ccj/forest_", "facade_", "KITTI_sequence_2/", "kitti2015/",
                  "lcd_test_frames/", "rtabmap/", "/Adirondack", "/Cloth3/", "/sawtooth/"):
        assert not any(place in name for name in training), place
    assert any("KITTI_sequence_1/" in name for name in training) and any("kitti2012/" in name for name in training)


def test_per_level_weights_and_the_photometric_term_on_the_teachers_silent_pixels_train(tmp_path, monkeypatch):
    """The recipe trials' options: each changes the weights the run ends with, and nothing goes
    non-finite; a weight count that is not the variant's levels is refused."""
    root = tmp_path / "train"
    _write_training_folder(root)
    monkeypatch.setitem(validation.SPLITS, "tiny", TINY_SPLIT)
    common = ["--data", "pairs_csv", "--data-root", str(root), "--validation-split", "tiny",
              "--teacher-data", f"sequences:{root / 'sequences'}", "--teacher-fraction", "1.0",
              "--teacher-cache", str(tmp_path / "cache"), "--crop", "48x96", "--steps", "3", "--batch-size", "2",
              "--validate-every", "3", "--lr", "3e-3", "--seed", "4", *TINY]
    ends = {}
    for name, extra in (("plain", []), ("levels", ["--level-weights", "0.25,2"]),
                        ("photometric", ["--photometric-weight", "1.0"])):
        assert train.main(["--out", str(tmp_path / name), *common, *extra]) == 0
        ends[name] = load_checkpoint(tmp_path / name / "model.pt").state_dict
        assert all(torch.isfinite(tensor).all() for tensor in ends[name].values() if tensor.is_floating_point())
    for name in ("levels", "photometric"):
        assert any(not torch.equal(ends[name][key], ends["plain"][key]) for key in ends["plain"]), name
    assert train.main(["--out", str(tmp_path / "bad"), *common, "--level-weights", "1,1,1"]) == 2
