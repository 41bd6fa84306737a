"""stereonet_ship_weights: a run's checkpoint becomes a shipped file with measured metrics, its
history, its log and a learning-curve row."""

from __future__ import annotations

import csv

import torch
from ros_helpers import write_constant_checkpoint

from stereonet_ros.core.checkpoint import load_checkpoint, save_checkpoint
from stereonet_ros.core.model import build_stereonet
from stereonet_ros.training import ship


def test_ship_measures_and_records(tmp_path, shared_stereo):
    run = tmp_path / "run"
    run.mkdir()
    write_constant_checkpoint(run / "model.pt", levels=3)
    (run / "log.csv").write_text("step,loss,lr,val_epe_px,minutes,val_level_epe_px\n10,1,1e-4,,30.0,\n"
                                 "20,1,1e-4,,6.0,\n")  # resumed once: 30 + 6 minutes
    torch.save({"args": {"out": str(run), "resume": None, "lr": 2e-4, "crop": "128x320"}}, run / "train_state.pt")
    output = tmp_path / "weights" / "stereonet_k3_multi.pt"
    output.parent.mkdir()
    args = ["--run", str(run), "--stage", "test stage", "--hardware", "test CPU", "--output", str(output),
            "--data-root", str(shared_stereo), "--synthetic-count", "1", "--json", str(tmp_path / "e.json")]
    assert ship.main(args) == 0
    assert ship.main(args) == 0  # shipped again further on: the same stage, not a new one
    metadata = load_checkpoint(output).metadata
    metrics = metadata["metrics"]
    for key in ("shared_real_epe_px", "sgbm_shared_real_epe_px", "stereo_image_proc_shared_real_bad2_pct",
                "subpixel_precision_px", "synthetic_test_epe_px"):
        assert metrics[key] >= 0, key
    assert len(metrics["shared_real_level_epe_px"]) == 4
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
