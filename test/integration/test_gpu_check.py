"""scripts/gpu_check.sh keeps working on a machine without a GPU: it says so and runs the short
form of its five steps on the CPU, each with real figures in one JSON report."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest
import torch

REPO = pathlib.Path(__file__).resolve().parents[2]


@pytest.mark.skipif(torch.cuda.is_available(), reason="on a CUDA machine the check is the 7-minute GPU form")
def test_gpu_check_runs_its_short_form_on_the_cpu(tmp_path):
    report_path = tmp_path / "gpu_check.json"
    result = subprocess.run(["bash", str(REPO / "scripts" / "gpu_check.sh"), "--json", str(report_path)],
                            env={**os.environ, "PYTHON": sys.executable}, cwd=tmp_path, capture_output=True,
                            text=True, timeout=900)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "no CUDA GPU found" in result.stdout
    report = json.loads(report_path.read_text())
    assert report["short_form"] and report["gpu"] is None and report["device"] == "cpu"
    steps = report["steps"]
    assert set(steps) == {"bench", "node", "finetune", "ddp", "guide"} and all(step["ok"] for step in steps.values()), \
        steps
    rows = steps["guide"]["rows"]
    assert [(row["size"], row["input_scale"]) for row in rows] == [("320x192", 1.0), ("320x192", 0.5)]
    for guide in rows:  # each stage apart, and the pipelined rate
        assert guide["sgbm_ms"] > 0 and guide["matcher_ms"] > 0 and guide["ratio"] > 0
        assert guide["network_ms"] > 0 and guide["fusion_ms"] > 0 and guide["wait_ms"] >= 0
        assert guide["pipelined_fps"] > 0
    variants = {row["variant"] for row in steps["bench"]["rows"] if row.get("option") == "fp32"}
    assert variants == {"k3_single", "k3_multi", "k4_single", "k4_multi"}, steps["bench"]["rows"]
    assert all(row["median_ms"] > 0 for row in steps["bench"]["rows"]), steps["bench"]["rows"]
    node = steps["node"]
    # Reliable, 2 Hz, 128x96 on a node that takes well under 0.5 s a frame: every pair comes back,
    # at the camera's rate (within the arrival jitter of a busy machine), none counted lost.
    assert node["received"] == node["sent"] == 4, node
    assert node["rate_hz"] / 3 <= node["frames_per_s"] <= node["rate_hz"] * 3, node
    assert 0 < node["latency_ms_median"] < 10_000, node
    assert node["node"]["device"] == "cpu" and node["node"]["variant"] == "k4_single"
    assert all(node["node"]["received"][side] >= node["sent"] for side in ("left", "right")), node
    assert node["node"]["missing"] == {"left": 0, "right": 0}, node
    finetune = steps["finetune"]
    assert finetune["steps"] == 2 and finetune["batch"] == 2, finetune
    # the rates are the log's steps over the log's training time, which the wall time contains
    assert 0 < finetune["train_minutes"] * 60 <= finetune["wall_s"], finetune
    assert finetune["steps_per_s"] == pytest.approx(2 / (finetune["train_minutes"] * 60)), finetune
    ddp = steps["ddp"]  # torchrun with one process: the trainer's process group (gloo without CUDA)
    assert ddp["backend"] == "gloo" and ddp["steps"] == 2 and ddp["ranks_checksummed"] == 1, ddp
    assert not list(tmp_path.glob("*.partial"))
