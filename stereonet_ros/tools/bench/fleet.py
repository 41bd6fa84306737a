"""`stereonet_bench fleet`: bags per minute of `stereonet_fleet` against `stereonet_replay` run
one bag after the other, on the same bags, in the same run.

Writes --bags bags of the bundled pair (--frames stereo frames each, raw, mcap), then times, each
as its own process, as a user runs them: the replay once per bag (every bag pays its process
start, model load and compilation), and the fleet on a local Ray with each worker count of
--workers (a worker per --cores / workers cores; Ray reuses a worker's process, so a worker loads
and compiles the model once). Every time is the wall clock of the whole command, Ray's start
included. Prints seconds, bags per minute and the ratio to the one-after-the-other replay.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

from stereonet_ros.bag.sample_bag import find_pairs, write_bag
from stereonet_ros.data.sample import SAMPLE_DIR, load_calibration


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_bench fleet", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bags", type=int, default=8)
    parser.add_argument("--frames", type=int, default=10, help="stereo frames per bag")
    parser.add_argument("--params-file", type=pathlib.Path, help="YAML for both (default: the parameters' defaults)")
    parser.add_argument("--workers", default="1,2", help="fleet worker counts to time (default 1,2)")
    parser.add_argument("--cores", type=int, default=os.cpu_count(), help="cores for Ray (default: all)")
    return parser


def run(args: argparse.Namespace) -> int:
    workdir = pathlib.Path(tempfile.mkdtemp(prefix="stereonet_bench_fleet_"))
    try:
        pairs, calibration = find_pairs(SAMPLE_DIR), load_calibration(next(iter(sorted(SAMPLE_DIR.glob("*.json")))))
        for index in range(args.bags):
            write_bag(workdir / "in" / f"robot{index % 2}" / f"bag{index}", pairs, calibration, frames=args.frames)
        yaml = ["--params-file", str(args.params_file)] if args.params_file else []
        rows = [("replay, one bag after the other", _replay_one_by_one(workdir, yaml))]
        for workers in (int(w) for w in args.workers.split(",")):
            command = [sys.executable, "-m", "stereonet_ros.fleet.fleet", str(workdir / "in"), "--output",
                       str(workdir / f"fleet{workers}"), "--num-cpus", str(args.cores), "--cpus-per-bag",
                       str(max(1, args.cores // workers)), "--no-progress", *yaml]
            rows.append((f"fleet, {workers} worker(s) x {max(1, args.cores // workers)} core(s)", _timed(command)))
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    baseline = rows[0][1]
    print(f"{args.bags} bags x {args.frames} frames of the bundled pair; {args.cores} cores")
    print(f"{'run':<36} {'seconds':>8} {'bags/min':>9} {'vs replay':>10}")
    for name, seconds in rows:
        print(f"{name:<36} {seconds:8.1f} {args.bags / seconds * 60:9.2f} {baseline / seconds:9.2f}x")
    return 0


def _replay_one_by_one(workdir: pathlib.Path, yaml: list[str]) -> float:
    started = time.perf_counter()
    for bag in sorted((workdir / "in").glob("*/*")):
        output = workdir / "replay" / bag.relative_to(workdir / "in")
        output.parent.mkdir(parents=True, exist_ok=True)
        _run([sys.executable, "-m", "stereonet_ros.bag.replay", str(bag), str(output), "--no-progress", *yaml])
    return time.perf_counter() - started


def _timed(command: list[str]) -> float:
    started = time.perf_counter()
    _run(command)
    return time.perf_counter() - started


def _run(command: list[str]) -> None:
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"stereonet_bench fleet: {' '.join(command)} failed ({done.returncode}):\n"
                         f"{done.stdout}{done.stderr}")

