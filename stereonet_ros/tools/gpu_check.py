"""The CUDA path measured in one command (`scripts/gpu_check.sh`), for the day a GPU is at hand.

Five steps, each run as the user would run the tool, each written to one JSON report whether or
not the others succeed (a step that fails records why):

1. model only: `stereonet_bench model` for the four variants at 1280x720 and 960x540, fp16 and fp32,
   with SGBM in the same run;
2. the node end to end: `stereonet_node` (shipped YAML: the default variant, precision auto,
   compile) fed by `stereonet_fake_camera` (reliable, 1280x720), frames/s and latency as a
   subscriber and the node's ~/status see them;
3. training: a `stereonet_train --finetune` of the shipped default at batch 8 on full generated
   frames for 3 minutes, steps/s;
4. distributed training: `torchrun --nproc_per_node 1 -m stereonet_ros.training.train`, 20 steps
   under DistributedDataParallel with the trainer's process group (NCCL for the gradients on CUDA,
   gloo for its CPU tensors), the backend it used and steps/s;
5. the guide: the frame's work with `guide: sgbm` against `guide: none` (the shipped default,
   fp16 on CUDA, in this process, alternating on the same pair), at 1280x720 and 960x540, at
   input_scale 1 and 0.5, with the guided frame's stages apart (the matcher on its thread, the
   network, the wait for the matcher, the fusion on the device) and the rate a pipeline that
   matches the next frame while the network runs this one holds: which stage caps a GPU's rate
   (docs/speed.md).

On a GPU the whole check takes about 8 minutes. Where no CUDA device is found it says so and runs a
short form of the same steps on the CPU (tiny sizes, a few frames and steps), so the suite keeps it
working.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import pathlib
import re
import subprocess
import sys
import tempfile
import time
import traceback

import torch

from stereonet_ros.core.checkpoint import resolve_weights

VARIANTS = "k3_single,k3_multi,k4_single,k4_multi"
# name -> (GPU form, CPU short form)
FORMS = {
    "bench": ({"sizes": "1280x720,960x540", "options": "fp16,fp32", "repeats": 10, "warmup": 3},
              {"sizes": "320x192", "options": "fp32", "repeats": 1, "warmup": 0}),  # SGBM needs width > D
    "node": ({"size": "1280x720", "rate": 10.0, "count": 150, "params": []},
             {"size": "128x96", "rate": 2.0, "count": 4,
              "params": ["k:=4", "refinement_levels:=1", "compile:=false", "device:=cpu"]}),
    "finetune": ({"minutes": 3.0, "batch": 8, "size": "544x960", "steps": 1_000_000},
                 {"minutes": 1.0, "batch": 2, "size": "64x128", "steps": 2}),
    "guide": ({"sizes": "1280x720,960x540", "precision": "fp16", "repeats": 10, "input_scales": "1,0.5"},
              {"sizes": "320x192", "precision": "fp32", "repeats": 1, "input_scales": "1,0.5"}),
    "ddp": ({"steps": 20, "batch": 4, "size": "256x512", "model": []},
            {"steps": 2, "batch": 1, "size": "32x64",
             "model": ["--refinement-levels", "1", "--channels", "8", "--max-disparity", "31",
                       "--synthetic-max-disparity", "20"]}),
}


def model_only(form: dict, device: str, folder: pathlib.Path) -> dict:
    """stereonet_bench model's JSON for the four variants (rows with median ms and the ratio to SGBM)."""
    path = folder / "bench.json"
    _run([sys.executable, "-m", "stereonet_ros.tools.bench", "model", "--variants", VARIANTS, "--sizes", form["sizes"],
          "--device", device, "--options", form["options"], "--repeats", str(form["repeats"]),
          "--warmup", str(form["warmup"]), "--json", str(path)], timeout=300)
    return json.loads(path.read_text())


def node_end_to_end(form: dict, folder: pathlib.Path) -> dict:
    """Frames/s a subscriber receives and the node's latencies, the fake camera sending ``count``
    pairs at ``rate`` after a warm-up run (the node compiles for the size on its first frame)."""
    from stereonet_ros.tools.bench.delivery import running_node  # here: the other steps run without rclpy

    with running_node(qos="auto", log=folder / "node.log", startup_timeout=180, outputs=("disparity",),
                      params=tuple(form["params"])) as (observer, node):
        # Warm-up, not recorded: until a disparity comes back (the compilation for this size).
        deadline = time.monotonic() + 240
        while not observer.unrecorded and time.monotonic() < deadline and node.poll() is None:
            _camera(form["size"], count=2, rate=2.0)
            observer.wait_until(lambda: observer.unrecorded > 0, timeout=30)
        if not observer.unrecorded:
            raise RuntimeError(f"no disparity during the warm-up: {(folder / 'node.log').read_text()[-1500:]}")
        time.sleep(2.0)  # a warm-up frame still in the model must not be counted
        observer.recording.set()
        started = time.monotonic()
        _camera(form["size"], count=form["count"], rate=form["rate"])
        observer.wait_until(lambda: len(observer.messages()) >= form["count"], timeout=10)
        seconds = time.monotonic() - started
        arrivals = observer.arrivals()
        status = observer.latest_status() or {}
    span = (arrivals[-1][1] - arrivals[0][1]) / 1e9 if len(arrivals) > 1 else 0.0
    latencies = sorted((at - stamp) / 1e6 for stamp, at in arrivals)
    return {"size": form["size"], "sent": form["count"], "rate_hz": form["rate"], "received": len(arrivals),
            "frames_per_s": (len(arrivals) - 1) / span if span else 0.0, "seconds": seconds,
            "latency_ms_median": latencies[len(latencies) // 2] if latencies else None,
            "node": {key: status.get(key) for key in ("variant", "device", "precision", "inference_ms_median",
                                                      "pipeline_ms_median", "dropped_stale", "received", "missing")}}


def finetune(form: dict, device: str, folder: pathlib.Path) -> dict:
    """stereonet_train --finetune of the shipped default on generated full frames: steps/s."""
    out = folder / "finetune"
    height, width = (int(v) for v in form["size"].split("x"))
    command = [sys.executable, "-m", "stereonet_ros.training.train", "--out", str(out),
               "--finetune", str(resolve_weights("", k=3, refinement_levels=3)), "--data", "synthetic",
               "--synthetic-size", form["size"], "--batch-size", str(form["batch"]), "--steps", str(form["steps"]),
               "--time-limit", str(form["minutes"]), "--validate-every", "1000000", "--checkpoint-every", "1000000",
               "--log-every", "1", "--workers", "2", "--no-progress"]
    started = time.monotonic()
    _run(command, timeout=form["minutes"] * 60 + 180, env={"CUDA_VISIBLE_DEVICES": ""} if device == "cpu" else None)
    wall = time.monotonic() - started
    with open(out / "log.csv", newline="") as handle:
        rows = [row for row in csv.DictReader(handle) if row["step"]]
    steps, minutes = int(rows[-1]["step"]), float(rows[-1]["minutes"])
    return {"batch": form["batch"], "frame": f"{width}x{height}", "steps": steps, "train_minutes": minutes,
            "steps_per_s": steps / (minutes * 60) if minutes else None,
            "frames_per_s": steps * form["batch"] / (minutes * 60) if minutes else None, "wall_s": wall}


def distributed_training(form: dict, device: str, folder: pathlib.Path) -> dict:
    """Runs torchrun with one process: the trainer's DDP path (its process group, the agreed stop,
    the gathered crop generator states), the backend it reported and steps/s."""
    out = folder / "ddp"
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "1",
               "-m", "stereonet_ros.training.train", "--out", str(out), "--data", "synthetic",
               "--synthetic-size", form["size"], "--batch-size", str(form["batch"]), "--steps", str(form["steps"]),
               "--checkpoint-every", str(form["steps"]), "--validate-every", "1000000", "--log-every", "1",
               "--workers", "0", "--no-progress", "--report-rank-checksums", *form["model"]]
    started = time.monotonic()
    printed = _run(command, timeout=600, env={"CUDA_VISIBLE_DEVICES": ""} if device == "cpu" else None)
    wall = time.monotonic() - started
    backend = re.search(r"process group ([\w:,]+)", printed)
    with open(out / "log.csv", newline="") as handle:
        rows = [row for row in csv.DictReader(handle) if row["step"]]
    steps, minutes = int(rows[-1]["step"]), float(rows[-1]["minutes"])
    return {"processes": 1, "backend": backend.group(1) if backend else None, "steps": steps,
            "batch": form["batch"], "frame": form["size"], "steps_per_s": steps / (minutes * 60) if minutes else None,
            "ranks_checksummed": len((out / "rank_checksums.txt").read_text().splitlines()), "wall_s": wall}


def guide_cost(form: dict, device: str) -> dict:
    """Median ms of the frame without and with the guide, and of the guided frame's stages, per
    size and input_scale (tools/bench/common.py: guide_frame_ms)."""
    from stereonet_ros.core.checkpoint import shipped_weights_path
    from stereonet_ros.core.predictor import StereoPredictor
    from stereonet_ros.tools.bench.common import guide_frame_ms, scaled_sample
    predictor = StereoPredictor.from_checkpoint(shipped_weights_path(k=3, refinement_levels=3), device=device,
                                                precision=form["precision"])
    rows = []
    for size in form["sizes"].split(","):
        width, height = (int(v) for v in size.split("x"))
        left, right, _ = scaled_sample(width, height)
        for scale in (float(value) for value in form["input_scales"].split(",")):
            timing = guide_frame_ms(predictor, left, right, repeats=form["repeats"], input_scale=scale)
            rows.append({"size": size, "input_scale": scale, **{f"{name}_ms": value for name, value in timing.items()},
                         "ratio": timing["sgbm"] / timing["none"], "pipelined_fps": 1e3 / timing["pipelined"]})
    return {"rows": rows}


def _camera(size: str, *, count: int, rate: float) -> None:
    _run([sys.executable, "-m", "stereonet_ros.ros.fake_camera", "--size", size, "--count", str(count),
          "--rate", str(rate), "--reliability", "reliable"], timeout=count / rate + 120)


def _run(command: list[str], *, timeout: float, env: dict | None = None) -> str:
    """Runs ``command``; returns what it printed (stdout), raises with its stderr if it failed."""
    result = subprocess.run(command, capture_output=True, text=True, timeout=timeout,
                            env={**os.environ, **(env or {})})
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(command[2:4])} exited {result.returncode}: {result.stderr[-1500:]}")
    return result.stdout


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gpu_check", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", type=pathlib.Path, default=pathlib.Path("gpu_check.json"),
                        help="the report (default ./gpu_check.json)")
    parser.add_argument("--short", action="store_true", help="the CPU's short form even where a GPU is found")
    parser.add_argument("--steps", default="bench,node,finetune,ddp,guide", help="comma list of the steps to run")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cuda = torch.cuda.is_available()
    short = args.short or not cuda
    device = "cpu" if short else "cuda"
    report = {"gpu": torch.cuda.get_device_name(0) if cuda else None, "torch": torch.__version__,
              "short_form": short, "device": device, "steps": {}}
    if not cuda:
        report["note"] = "no CUDA GPU found: ran the short form of every step on the CPU"
        print(f"gpu_check: {report['note']}", flush=True)
    steps = {"bench": lambda form, folder: model_only(form, device, folder),
             "node": lambda form, folder: node_end_to_end(form, folder),
             "finetune": lambda form, folder: finetune(form, device, folder),
             "ddp": lambda form, folder: distributed_training(form, device, folder),
             "guide": lambda form, folder: guide_cost(form, device)}
    with tempfile.TemporaryDirectory(prefix="gpu_check_") as scratch:
        for name in args.steps.split(","):
            form = FORMS[name][1 if short else 0]
            started = time.monotonic()
            try:
                result = {"ok": True, **steps[name](form, pathlib.Path(scratch))}
            except Exception as error:  # one failing step must not cost the others' figures
                result = {"ok": False, "error": f"{type(error).__name__}: {error}",
                          "traceback": traceback.format_exc()[-2000:]}
            result["step_seconds"] = time.monotonic() - started
            report["steps"][name] = result
            print(f"gpu_check: {name}: {'ok' if result['ok'] else 'FAILED ' + result['error']} "
                  f"({result['step_seconds']:.0f} s)", flush=True)
    partial = args.json.with_name(args.json.name + ".partial")
    partial.write_text(json.dumps(report, indent=2))
    partial.replace(args.json)
    print(f"gpu_check: wrote {args.json}")
    return 0 if all(step["ok"] for step in report["steps"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
