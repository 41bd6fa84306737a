"""scripts/gpu_check.sh keeps working on a machine without a GPU: it says so and runs the short
form of its three steps on the CPU, each with real figures in one JSON report."""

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
    assert set(steps) == {"bench", "node", "finetune"} and all(step["ok"] for step in steps.values()), steps
    variants = {row["variant"] for row in steps["bench"]["rows"] if row.get("option") == "fp32"}
    assert variants == {"k3_single", "k3_multi", "k4_single", "k4_multi"}, steps["bench"]["rows"]
    node = steps["node"]
    assert node["received"] >= 1 and node["frames_per_s"] >= 0 and node["latency_ms_median"] > 0, node
    assert node["node"]["device"] == "cpu" and node["node"]["variant"] == "k4_single"
    finetune = steps["finetune"]
    assert finetune["steps"] == 2 and finetune["steps_per_s"] > 0 and finetune["batch"] == 2
    assert not list(tmp_path.glob("*.partial"))
