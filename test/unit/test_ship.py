"""stereonet_ship_weights: a run's checkpoint becomes a shipped file with measured metrics, its
history, its log and a learning-curve row."""

from __future__ import annotations

import csv
import pathlib
import tempfile

import cv2
import numpy as np
import pytest
import torch
from ros_helpers import write_constant_checkpoint

from stereonet_ros.core.checkpoint import load_checkpoint, save_checkpoint, shipped_weights_path
from stereonet_ros.core.confidence import ConfidenceCalibration
from stereonet_ros.core.model import build_stereonet
from stereonet_ros.data.synthetic import SceneConfig, generate_pair
from stereonet_ros.tools import ship


def labelled_folder(root):
    """Two generated pairs with ground truth, as data/readers.py's ``folder`` reader reads them."""
    for folder in ("left", "right", "disparity"):
        (root / folder).mkdir(parents=True)
    for seed in (3, 4):
        pair = generate_pair(seed, SceneConfig(height=64, width=128, max_disparity=24))
        cv2.imwrite(str(root / "left" / f"{seed}.png"), pair.left[..., ::-1])
        cv2.imwrite(str(root / "right" / f"{seed}.png"), pair.right[..., ::-1])
        np.save(root / "disparity" / f"{seed}.npy", pair.disparity_left)
    return f"folder:{root}"


@pytest.fixture(scope="module")
def development_subset(shared_stereo, tmp_path_factory) -> pathlib.Path:
    """A data root with three of the development set's seven scenes (FlyingThings3D's, Middlebury
    2003's two real ones): the same reader, evaluation and metrics as the whole set, in a fraction
    of the time."""
    root = tmp_path_factory.mktemp("development")
    for benchmark in ("kitti2012", "kitti2015", "middlebury2014"):
        (root / benchmark).mkdir()  # present and empty: the reader's layout, no scenes
    # FlyingThings3D: where the constant network is right to a pixel somewhere (subpixel precision)
    for benchmark in ("flyingthings3d", "middlebury2003"):
        (root / benchmark).symlink_to(shared_stereo / benchmark, target_is_directory=True)
    return root


def test_ship_measures_and_records(tmp_path, development_subset):
    run = tmp_path / "run"
    run.mkdir()
    write_constant_checkpoint(run / "model.pt", levels=3)
    (run / "log.csv").write_text("step,loss,lr,val_epe_px,minutes,val_level_epe_px\n10,1,1e-4,,30.0,\n"
                                 "20,1,1e-4,,6.0,\n")  # resumed once: 30 + 6 minutes
    torch.save({"args": {"out": str(run), "resume": None, "lr": 2e-4, "crop": "128x320"}}, run / "train_state.pt")
    output = tmp_path / "weights" / "stereonet_k3_multi.pt"
    output.parent.mkdir()
    args = ["--run", str(run), "--stage", "test stage", "--hardware", "test CPU", "--output", str(output),
            "--data-root", str(development_subset), "--synthetic-count", "1", "--json", str(tmp_path / "e.json"),
            "--calibration-data", labelled_folder(tmp_path / "labelled")]
    assert ship.main(args) == 0
    assert ship.main(args) == 0  # shipped again further on: the same stage, not a new one
    metadata = load_checkpoint(output).metadata
    metrics = metadata["metrics"]
    for key in ("shared_real_epe_px", "sgbm_shared_real_epe_px", "stereo_image_proc_shared_real_bad2_pct",
                "subpixel_precision_px", "synthetic_test_epe_px"):
        assert metrics[key] >= 0, key
    assert len(metrics["shared_real_level_epe_px"]) == 4
    # The file carries its confidence calibration, and its thresholds were measured in those units.
    assert ConfidenceCalibration.from_metadata(metadata).fitted_on.startswith("folder labelled")
    assert [row["threshold"] for row in metrics["confidence_thresholds"]] == list(ship.CONFIDENCE_THRESHOLDS)
    assert len(metrics["confidence_deciles"]) == 10 and 0 <= metrics["confidence_calibration_error"] <= 1
    assert [stage["name"] for stage in metadata["training_history"]] == ["test stage"]
    assert metadata["training_history"][0]["options"] == {"lr": 2e-4, "crop": "128x320"}
    assert "not yet better than SGBM" in metadata["status"]
    assert (tmp_path / "weights" / "stereonet_k3_multi_log.csv").read_text().startswith("step,loss")
    rows = list(csv.DictReader(open(tmp_path / "weights" / "stereonet_k3_multi_curve.csv")))
    assert len(rows) == 2 and rows[0]["run_wall_hours"] == "0.60"


def test_a_fine_tuned_variant_inherits_the_lineage_of_the_file_it_started_from(tmp_path):
    def write(path, stages):
        save_checkpoint(path, build_stereonet(k=3, refinement_levels=1),
                        metadata={"training_history": [{"stage": i + 1, "name": n} for i, n in enumerate(stages)]})
        return path

    default = write(tmp_path / "default.pt", ["synthetic", "real"])
    replaced = write(tmp_path / "stereonet_k3_single.pt", ["round one's own k3_single"])

    def names(stages):
        return [stage["name"] for stage in stages]

    assert names(ship.earlier_stages({"init_from": str(default)}, replaced)) == ["synthetic", "real"]
    assert names(ship.earlier_stages({"finetune": str(replaced)}, replaced)) == ["round one's own k3_single"]
    # No source recorded, or the source file is gone: the replaced file's history.
    assert names(ship.earlier_stages(None, replaced)) == ["round one's own k3_single"]
    gone = {"init_from": str(tmp_path / "gone.pt")}
    assert names(ship.earlier_stages(gone, replaced)) == ["round one's own k3_single"]
    assert ship.earlier_stages(None, tmp_path / "new.pt") == []


def test_calibrate_rewrites_a_shipped_file_with_its_calibration(tmp_path, development_subset):
    path = tmp_path / "stereonet_k3_single.pt"
    torch.manual_seed(0)
    save_checkpoint(path, build_stereonet(k=3, refinement_levels=1).eval(), metadata={"metrics": {"kept": 1.0}})
    assert ship.main(["--calibrate", str(path), "--data-root", str(development_subset),
                      "--calibration-data", labelled_folder(tmp_path / "labelled")]) == 0
    metadata = load_checkpoint(path).metadata
    calibration = ConfidenceCalibration.from_metadata(metadata)
    assert calibration is not None and list(calibration.probabilities) == sorted(calibration.probabilities)
    assert metadata["metrics"]["kept"] == 1.0 and "confidence_auroc_bad2" in metadata["metrics"]
    assert not list(tmp_path.glob(".*calibrating"))


def test_the_docs_confidence_tables_and_the_readme_picture_are_the_shipped_defaults():
    """docs/node.md's threshold and decile tables are rendered from the shipped K=3 multi's
    metadata, and the README's picture is the demo's picture with that file (what
    `stereonet_ship_weights` writes when it ships the default), so neither can drift from the file."""
    import cv2
    repo = pathlib.Path(__file__).resolve().parents[2]
    page = (repo / "docs" / "node.md").read_text()
    shipped = shipped_weights_path(k=3, refinement_levels=3)
    metrics = load_checkpoint(shipped).metadata["metrics"]
    for name, table in ship.doc_tables(metrics).items():
        assert f"<!-- {name} -->\n{table}\n<!-- /{name} -->" in page, f"docs/node.md's '{name}' is stale"
    committed = cv2.imread(str(repo / "docs" / "images" / "bedroom_chair_k3_multi.jpg")).astype(np.float32)
    assert "docs/images/bedroom_chair_k3_multi.jpg" in (repo / "README.md").read_text()
    with tempfile.TemporaryDirectory() as folder:
        rendered = cv2.imread(str(ship.write_picture(shipped, pathlib.Path(folder) / "p.jpg"))).astype(np.float32)
    assert rendered.shape == committed.shape
    assert float(np.abs(rendered - committed).mean()) < 3.0, "the README's picture is not the shipped default's"


def test_a_run_ships_its_best_validated_weights_unless_asked_for_the_latest(tmp_path):
    from stereonet_ros.tools.ship import run_checkpoint
    (tmp_path / "model.pt").write_bytes(b"latest")
    assert run_checkpoint(tmp_path, "best") == tmp_path / "model.pt"  # a run from before best.pt was kept
    (tmp_path / "best.pt").write_bytes(b"best")
    assert run_checkpoint(tmp_path, "best") == tmp_path / "best.pt"
    assert run_checkpoint(tmp_path, "latest") == tmp_path / "model.pt"
