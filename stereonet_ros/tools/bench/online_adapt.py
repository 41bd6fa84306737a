"""`stereonet_bench online-adapt`: the node adapting to a camera while it serves, measured.

    stereonet_bench online-adapt --frames ../shared/data/adapt/drivingstereo --out runs/online
        [--rate 2] [--minutes 10,20,40] [--baseline-minutes 3] [--param adapt_batch_size:=1 ...]

`stereonet_node` runs as its own process with the shipped YAML (the shipped default weights; every
other parameter the YAML's unless --param sets it) and
`stereonet_fake_camera` loops the folder's real pairs into it at --rate, first with `adapt: false`
for --baseline-minutes, then with `adapt: true` (adapt_output OUT/adapted.pt) up to the last of
--minutes; at each of --minutes the served adapted file is copied to OUT/adapted_<m>min.pt. A
subscriber takes the disparity, so the node computes every frame it can. Prints a markdown table
from the node's own ~/status: frames published per second (over its last 100 frames), inference and
stamp-to-publish medians (last 100 frames),
and the adaptation's steps, switches and held-back figures; a minute-by-minute table of the node's
and the worker's resident memory (/proc), the hand-off files waiting in the worker's folder and the
times adapt_output was rewritten, against the switches. No ground truth is read here: judge
the copies afterwards with `stereonet_eval --weights OUT/adapted_<m>min.pt --data frames
--data-root FRAMES --baseline sgbm --reference --precision fp32` (the command is printed).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys
import time

from stereonet_ros.tools.bench.delivery import fastdds_env, running_node

WATCH_PERIOD_S = 5.0  # adapt_output's rewrites are counted at this period; memory once a minute


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_bench online-adapt", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=pathlib.Path, required=True,
                        help="one folder per frame with left.* and right.* (looped into the node)")
    parser.add_argument("--out", type=pathlib.Path, required=True, help="folder for the adapted copies and the log")
    parser.add_argument("--rate", type=float, default=2.0, help="pairs per second")
    parser.add_argument("--minutes", default="10,20", help="comma-separated minutes of adaptation to keep a copy at")
    parser.add_argument("--baseline-minutes", type=float, default=3.0, help="minutes with adapt off first (0: none)")
    parser.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="a node parameter other than the YAML's (repeatable), e.g. inference_threads:=1")
    return parser


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    args.out.mkdir(parents=True, exist_ok=True)
    marks = sorted(float(value) for value in args.minutes.split(","))
    common = tuple(args.param)
    rows = []
    if args.baseline_minutes > 0:
        rows += run_phase(args, minutes=args.baseline_minutes, marks=[args.baseline_minutes], adapt=False,
                          params=(*common, "adapt:=false"))
    output = args.out / "adapted.pt"
    output.unlink(missing_ok=True)
    rows += run_phase(args, minutes=marks[-1], marks=marks, adapt=True,
                      params=(*common, "adapt:=true", f"adapt_output:={output}"))
    (args.out / "rows.json").write_text(json.dumps(rows, indent=1))
    _print_health(rows)
    print("\n| adapt | minutes | published / s | inference median ms (threads) | stamp-to-publish median ms | "
          "dropped | adaptation | steps | steps / min | kpixel / s | switches | "
          "held-back EPE vs teacher: start / served px |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['adapt']} | {row['minutes']:g} | {row['published_per_s']:.2f} | {row['inference_ms']:.0f} "
              f"({row['inference_threads']}) | {row['latency_ms']:.0f} | {row['dropped']} | {row['state']} | "
              f"{row['steps']} | {row['steps_per_minute']} | {row['kpixels_per_second']} | {row['switches']} | "
              f"{_px(row['start_epe'])} / {_px(row['served_epe'])} |")
    for mark in marks:
        print(f"stereonet_eval --weights {args.out / f'adapted_{mark:g}min.pt'} --data frames --data-root "
              f"{args.frames} --baseline sgbm --reference --precision fp32")
    return 0


def run_phase(args, *, minutes: float, marks: list[float], adapt: bool, params: tuple[str, ...]) -> list[dict]:
    """One node run with the camera looping the frames for ``minutes``; a row at each mark."""
    rows, log = [], args.out / f"node_adapt_{str(adapt).lower()}.log"
    with running_node(qos="reliable", log=log, outputs=("disparity",), params=params) as (observer, node):
        observer.recording.set()
        count = int(minutes * 60 * args.rate) + 1
        camera = subprocess.Popen([sys.executable, "-m", "stereonet_ros.ros.fake_camera", "--frames", str(args.frames),
                                   "--count", str(count), "--rate", str(args.rate), "--reliability", "reliable"],
                                  env=fastdds_env(profile=True), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True)
        started, health = time.monotonic(), Health(args.out / "adapted.pt")
        try:
            for mark in marks:
                while time.monotonic() - started < mark * 60:
                    if node.poll() is not None or camera.poll() not in (None, 0):
                        raise RuntimeError(f"a process ended early: node {node.poll()}, camera {camera.poll()}")
                    time.sleep(min(WATCH_PERIOD_S, max(0.1, started + mark * 60 - time.monotonic())))
                    health.watch(node.pid, observer.latest_status(), time.monotonic() - started)
                status = observer.latest_status() or {}
                if adapt and (args.out / "adapted.pt").is_file():
                    shutil.copy2(args.out / "adapted.pt", args.out / f"adapted_{mark:g}min.pt")
                rows.append(_row(adapt, mark, status, health.minutes))
        finally:
            camera.kill()
            camera.wait()
    return rows


def _row(adapt: bool, mark: float, status: dict, minutes: list[dict]) -> dict:
    adaptation = status.get("adaptation", {})
    return {"adapt": "on" if adapt else "off", "minutes": mark,
            "published_per_s": status.get("fps", 0.0),  # the node's, over its last 100 frames
            "inference_ms": status.get("inference_ms_median", 0.0), "latency_ms": status.get("latency_ms_median", 0.0),
            "dropped": status.get("dropped_stale", 0), "state": adaptation.get("state", "off"),
            "steps": adaptation.get("steps", 0), "switches": adaptation.get("switches", 0),
            "steps_per_minute": adaptation.get("steps_per_minute"),
            "kpixels_per_second": adaptation.get("kpixels_per_second"),
            "inference_threads": status.get("inference_threads"),
            "start_epe": adaptation.get("start_teacher_epe_px"), "served_epe": adaptation.get("served_teacher_epe_px"),
            "status": status, "per_minute": list(minutes)}


class Health:
    """What an hour of adaptation must keep flat, sampled every WATCH_PERIOD_S: the node's and the
    worker's resident memory, hand-off files waiting, and how often adapt_output was rewritten."""

    def __init__(self, output: pathlib.Path) -> None:
        self.output, self.rewrites, self._mtime, self.minutes = output, 0, None, []
        self._next_minute = 1.0

    def watch(self, node_pid: int, status: dict | None, elapsed_s: float) -> None:
        mtime = self.output.stat().st_mtime_ns if self.output.is_file() else None
        if mtime is not None and mtime != self._mtime:
            self.rewrites += 1
        self._mtime = mtime
        if status is None or elapsed_s / 60 < self._next_minute:
            return
        self._next_minute += 1.0
        adaptation = status.get("adaptation", {})
        sample = {"minute": round(elapsed_s / 60, 1), "node_rss_mb": _rss_mb(node_pid),
                  "worker_rss_mb": _rss_mb(adaptation.get("worker_pid")),
                  "handoff_files": adaptation.get("handoff_files"),
                  "output_rewrites": self.rewrites, "switches": adaptation.get("switches", 0),
                  "steps": adaptation.get("steps", 0), "state": adaptation.get("state")}
        self.minutes.append(sample)
        _print_progress(status, elapsed_s, sample)


def _rss_mb(pid: int | None) -> float | None:
    """Resident memory of a process in MB (/proc/PID/status VmRSS), None when it is gone."""
    try:
        with open(f"/proc/{int(pid)}/status") as handle:
            line = next(line for line in handle if line.startswith("VmRSS:"))
        return round(int(line.split()[1]) / 1024, 1)
    except (TypeError, ValueError, OSError, StopIteration):
        return None


def _print_health(rows: list[dict]) -> None:
    samples = [sample for row in rows if row["adapt"] == "on" for sample in row["per_minute"]]
    samples = list({sample["minute"]: sample for sample in samples}.values())
    if not samples:
        return
    print("\n| minute | node RSS MB | worker RSS MB | hand-off files | adapt_output rewrites | switches | steps |")
    print("|---|---|---|---|---|---|---|")
    for sample in samples:
        print(f"| {sample['minute']:g} | {sample['node_rss_mb']} | {sample['worker_rss_mb']} | "
              f"{sample['handoff_files']} | {sample['output_rewrites']} | {sample['switches']} | {sample['steps']} |")


def _print_progress(status: dict | None, elapsed_s: float, sample: dict | None = None) -> None:
    if not status:
        return
    adaptation = status.get("adaptation", {})
    print(f"[{elapsed_s / 60:5.1f} min] {status['frames']} frames, {status['fps']:.2f} fps, inference "
          f"{status['inference_ms_median']:.0f} ms, adaptation {adaptation.get('state')}: steps "
          f"{adaptation.get('steps', 0)}, switches {adaptation.get('switches', 0)}, held-back EPE vs teacher start "
          f"{_px(adaptation.get('start_teacher_epe_px'))}, served {_px(adaptation.get('served_teacher_epe_px'))}, "
          f"now {_px(adaptation.get('teacher_epe_px'))}; {adaptation.get('steps_per_minute')} steps/min, "
          f"{adaptation.get('kpixels_per_second')} kpixel/s; inference on {status.get('inference_threads')} thread(s)"
          + (f"; node {sample['node_rss_mb']} MB, worker {sample['worker_rss_mb']} MB, hand-off files "
             f"{sample['handoff_files']}, adapt_output rewritten {sample['output_rewrites']} time(s)"
             if sample else ""),
          flush=True)


def _px(value) -> str:
    return f"{value:.2f}" if isinstance(value, float) else "-"

