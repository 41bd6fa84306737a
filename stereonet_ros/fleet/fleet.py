"""`stereonet_fleet`: a fleet's recordings through the replay on a Ray cluster, one Ray task per bag.

    stereonet_fleet INPUT... --output DIR [--params-file YAML] [--address auto|HOST:PORT]
                    [--gpus-per-bag 0|1] [--cpus-per-bag N] [--max-retries N] [--json PATH]

INPUT: rosbag2 bags, or folders searched for them (a folder holding metadata.yaml, or .mcap/.db3
files without one, is a bag, whatever its name, run.bag included; hidden folders are not
searched). Each bag runs the replay's own code (bag/replay.py, the function, not a subprocess)
with the same YAML, outputs and guarantees; its output is DIR/<its path relative to INPUT> (an
INPUT that is itself a bag: DIR/<its name>), a complete rosbag2 folder or absent, never partial.

Resumable: beside each finished output, OUTPUT.fleet.json records the input's files (sizes and
modification times) and the parameters; a later run skips the bags whose record matches and
redoes the others (a changed input, a changed YAML, an output without its record).

Faults: a worker process that dies inside a bag (killed, out of memory, its node lost) is retried
by Ray (--max-retries, Ray's task retries); its staging folder is removed by the next attempt on
that host. A damaged bag is replayed as stereonet_replay replays it (what precedes the damage, and
a warning); a bag that cannot be replayed (unreadable, or without a stereo pair: no message on its
stereo topics, or left and right never paired), or fails every retry, is failed with the replay's
reason, has no output and no record (a later run tries it again), and the others go on.

Ray: without --address a local Ray starts on this machine (all its cores, its GPUs; bound to
127.0.0.1, no dashboard, no usage statistics) and stops at the end; with --address the command
joins a running cluster (`ray start --head`), whose nodes must have this package installed and
see INPUT and DIR at the same paths.

Exit status: 0 every bag done, 3 every bag done but some inputs were damaged (their outputs hold
what preceded the damage), 1 some bags failed, 2 bad arguments, parameters or weights,
130 interrupted (finished bags are kept; run again to resume).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import io
import ipaddress
import json
import os
import pathlib
import socket
import sys
import time

import torch
import tqdm

from stereonet_ros.bag import replay
from stereonet_ros.core.checkpoint import CheckpointError, resolve_weights
from stereonet_ros.pipeline.parameters import NODE_ONLY_PARAMETERS, load_params_file, predictor_from_params

BAG_DATA_SUFFIXES = (".mcap", ".db3")
RECORD_SUFFIX = ".fleet.json"
RAY_MISSING = ("stereonet_fleet needs Ray: pip install 'stereonet_ros[fleet]' (or pip install 'ray>=2.40'), "
               "on every node of the cluster")


class FleetError(Exception):
    """Arguments or inputs the fleet cannot start with (exit status 2)."""


@dataclasses.dataclass(frozen=True)
class BagJob:
    """One bag to replay: ``name`` is its path relative to its INPUT, which its output mirrors."""

    input: pathlib.Path
    output: pathlib.Path
    name: str


@dataclasses.dataclass
class BagReport:
    """What became of one bag. status: done, damaged (done, the input read up to its damage) or
    failed; ``resumed``: finished by an earlier run (input and parameters unchanged), not redone."""

    name: str
    input: str
    output: str | None
    status: str
    frames: int = 0
    pairs_found: int = 0
    skipped: dict = dataclasses.field(default_factory=dict)  # kind -> pairs
    warnings: dict = dataclasses.field(default_factory=dict)
    seconds: float = 0.0
    model_ms: float | None = None  # median model time per frame
    node: str | None = None  # Ray node id that ran it
    host: str | None = None
    pid: int | None = None
    message: str = ""
    resumed: bool = False


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_fleet", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("inputs", nargs="+", type=pathlib.Path, metavar="INPUT", help="bags or folders of bags")
    parser.add_argument("--output", type=pathlib.Path, required=True, metavar="DIR", help="where the outputs go")
    parser.add_argument("--params-file", type=pathlib.Path, help="the node's parameter YAML, as for stereonet_replay")
    parser.add_argument("--address", help="join this Ray cluster (auto, or HOST:PORT of `ray start --head`); "
                                          "default: start a local Ray on this machine")
    parser.add_argument("--node-ip-address", help="this machine's address in the cluster (default: 127.0.0.1 for a "
                                                  "local Ray or a loopback --address, else Ray's choice)")
    parser.add_argument("--num-cpus", type=int, help="local Ray only: cores it may use (default: all)")
    parser.add_argument("--gpus-per-bag", type=int, choices=(0, 1), default=0,
                        help="1: each task asks Ray for a GPU and runs the model on it")
    parser.add_argument("--cpus-per-bag", type=int, default=1, help="cores Ray reserves per task, also its torch "
                                                                    "threads (default 1: one task per core)")
    parser.add_argument("--max-retries", type=int, default=3, help="Ray retries of a task whose worker died "
                                                                   "(default 3)")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="output storage")
    parser.add_argument("--copy-inputs", action="store_true", help="also copy the input topics into each output")
    parser.add_argument("--json", type=pathlib.Path, metavar="PATH", help="also write the report as JSON ('-': stdout)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar even on a terminal")
    return parser


def find_bags(root: pathlib.Path) -> list[pathlib.Path]:
    """The rosbag2 bags at or under ``root``, sorted: folders holding metadata.yaml, or data files
    (.mcap, .db3) without one (a recording whose recorder was killed before writing it). A bag's
    own subfolders and hidden folders (staging folders among them) are not searched."""
    if _is_bag(root):
        return [root]
    bags = []
    for folder, subfolders, _files in os.walk(root):
        subfolders[:] = sorted(name for name in subfolders if not name.startswith("."))
        for name in list(subfolders):
            if _is_bag(pathlib.Path(folder) / name):
                bags.append(pathlib.Path(folder) / name)
                subfolders.remove(name)
    return sorted(bags)


def _is_bag(folder: pathlib.Path) -> bool:
    return folder.is_dir() and ((folder / "metadata.yaml").is_file() or any(
        child.suffix in BAG_DATA_SUFFIXES and child.is_file() for child in folder.iterdir()))


def plan(inputs: list[pathlib.Path], output_dir: pathlib.Path) -> list[BagJob]:
    """One job per bag found; FleetError where an INPUT is missing or holds no bag, where DIR lies
    inside an INPUT (its outputs would be found as inputs), or where two bags would share an output."""
    output_dir = output_dir.resolve()
    jobs: dict[pathlib.Path, BagJob] = {}
    for given in inputs:
        root = given.resolve()
        if not root.exists():
            raise FleetError(f"input {given} does not exist")
        if output_dir == root or root in output_dir.parents:
            raise FleetError(f"--output {output_dir} is inside input {given}: choose a folder outside it")
        bags = find_bags(root)
        if not bags:
            raise FleetError(f"no rosbag2 bag in {given} (a bag is a folder with metadata.yaml or .mcap/.db3 files)")
        for bag in bags:
            name = bag.name if bag == root else bag.relative_to(root).as_posix()
            output = output_dir / name
            if output in jobs and jobs[output].input != bag:
                raise FleetError(f"{jobs[output].input} and {bag} would both write {output}; give their common "
                                 f"parent folder as INPUT so their outputs keep their own paths")
            jobs[output] = BagJob(input=bag, output=output, name=name)
    return sorted(jobs.values(), key=lambda job: job.name)


def run_settings(params: dict) -> dict:
    """What, besides its input, decides a bag's output: the parameters that the replay uses and the
    checkpoint's digest (so new weights under the same name, a package upgrade's, redo the bags)."""
    weights = resolve_weights(params["weights"], k=params["k"], refinement_levels=params["refinement_levels"])
    # The live node's parameters do not change a replay's output: not a reason to redo a bag.
    return {"params": {name: value for name, value in params.items() if name not in NODE_ONLY_PARAMETERS},
            "weights_sha256": hashlib.sha256(weights.read_bytes()).hexdigest()}


def fingerprint(job: BagJob, settings: dict) -> dict:
    """What a finished output is stamped with: the input's files (name, size, modification time)
    and the run's settings (``run_settings``)."""
    files = sorted(path for path in job.input.iterdir() if path.is_file())
    return {"input": str(job.input),
            "files": [[path.name, path.stat().st_size, path.stat().st_mtime_ns] for path in files], **settings}


def record_path(job: BagJob) -> pathlib.Path:
    return job.output.with_name(job.output.name + RECORD_SUFFIX)


def finished_report(job: BagJob, settings: dict) -> BagReport | None:
    """The report recorded by the run that finished this bag, if its output is there and its input
    and parameters are unchanged since; None otherwise (the bag is to be replayed)."""
    try:
        record = json.loads(record_path(job).read_text())
    except (OSError, ValueError):
        return None
    if record.get("fingerprint") != fingerprint(job, settings) or not (job.output / "metadata.yaml").is_file():
        return None
    return dataclasses.replace(BagReport(**record["report"]), resumed=True)


def _write_record(job: BagJob, report: BagReport, input_fingerprint: dict) -> None:
    """Atomically, after the output is in place: a run killed between the two redoes the bag."""
    path = record_path(job)
    temporary = path.with_name(f".{path.name}.{socket.gethostname()}-{os.getpid()}")
    temporary.write_text(json.dumps({"fingerprint": input_fingerprint, "report": dataclasses.asdict(report)},
                                    indent=1))
    os.replace(temporary, path)


_predictors: dict[str, object] = {}  # per worker process: Ray reuses workers, so later bags skip loading/compiling


def replay_bag(job: BagJob, params: dict, settings: dict, *, storage: str = "mcap", copy_inputs: bool = False,
               threads: int = 1) -> BagReport:
    """The body of one task: replay ``job`` as stereonet_replay does (same function, same staging
    and outputs), record it as finished, and report. Runs in a Ray worker process; the replay's
    own printout is kept in the report's message rather than interleaved on the driver."""
    torch.set_num_threads(threads)
    input_fingerprint = fingerprint(job, settings)  # taken before reading: a bag changed meanwhile is redone next time
    key = json.dumps({name: params[name] for name in ("weights", "k", "refinement_levels", "max_disparity",
                                                       "device", "precision", "compile")}, sort_keys=True)
    report = BagReport(name=job.name, input=str(job.input), output=None, status="failed", host=socket.gethostname(),
                       pid=os.getpid(), node=_node_id())
    argv = [str(job.input), str(job.output), "--storage", storage, "--overwrite", "--no-progress"]
    args = replay.build_parser().parse_args(argv + (["--copy-inputs"] if copy_inputs else []))
    printout = io.StringIO()
    try:
        with contextlib.redirect_stdout(printout), contextlib.redirect_stderr(printout):
            if key not in _predictors:
                _predictors[key] = predictor_from_params(params)
            result = replay.replay(args, params=params, predictor=_predictors[key], handle_signals=False)
    except replay.ReplayError as error:
        report.message = str(error)
        return report
    summary = result.summary
    report.output, report.status = str(result.output), "damaged" if result.damage else "done"
    report.frames, report.pairs_found, report.seconds = summary.processed, summary.pairs_found, result.wall_s
    report.skipped, report.warnings = dict(summary.skipped), dict(summary.warnings)
    if summary.model_s:
        report.model_ms = sorted(summary.model_s)[len(summary.model_s) // 2] * 1e3
    report.message = f"input damaged: {result.damage}" if result.damage else ""
    _write_record(job, report, input_fingerprint)
    return report


def _node_id() -> str | None:
    import ray  # noqa: PLC0415

    return ray.get_runtime_context().get_node_id() if ray.is_initialized() else None


def _import_ray():
    try:
        import ray  # noqa: PLC0415
    except ImportError as error:
        raise FleetError(RAY_MISSING) from error
    return ray


def _is_loopback(address: str) -> bool:
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@contextlib.contextmanager
def ray_session(args: argparse.Namespace):
    """Ray for this run: a local instance started and stopped here (bound to 127.0.0.1), or a
    connection to the cluster at --address (left running)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray = _import_ray()
    options = {"include_dashboard": False, "logging_level": "WARNING", "log_to_driver": True}
    if args.address is None:
        options.update(address="local", _node_ip_address=args.node_ip_address or "127.0.0.1", num_cpus=args.num_cpus)
    else:
        options = {"address": args.address, "logging_level": "WARNING"}
        node_ip = args.node_ip_address or ("127.0.0.1" if _is_loopback(args.address) else None)
        if node_ip:
            options["_node_ip_address"] = node_ip
    try:
        ray.init(**options)
    except (ConnectionError, RuntimeError, ValueError) as error:
        raise FleetError(f"cannot {'start a local Ray' if args.address is None else f'join {args.address}'}: "
                         f"{error}") from error
    try:
        yield ray
    finally:
        ray.shutdown()


def run(ray, jobs: list[BagJob], params: dict, args: argparse.Namespace) -> list[BagReport]:
    """Every job as one Ray task; reports in the jobs' order. Bags already finished are not sent."""
    settings = run_settings(params)
    reports: dict[str, BagReport] = {}
    for job in jobs:
        finished = finished_report(job, settings)
        if finished is not None:
            reports[job.name] = finished
    task_params = {**params, "device": "cuda"} if args.gpus_per_bag else params
    task = ray.remote(replay_bag).options(num_cpus=args.cpus_per_bag, num_gpus=args.gpus_per_bag,
                                          max_retries=args.max_retries, retry_exceptions=False)
    pending = {task.remote(job, task_params, settings, storage=args.storage, copy_inputs=args.copy_inputs,
                           threads=args.cpus_per_bag): job for job in jobs if job.name not in reports}
    started, frames = time.perf_counter(), 0
    with tqdm.tqdm(total=len(jobs), initial=len(reports), unit="bag", disable=True if args.no_progress else None,
                   file=sys.stderr) as bar:
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                job = pending.pop(ready[0])
                try:
                    report = ray.get(ready[0])
                except ray.exceptions.RayError as error:  # the task raised, or its worker died every retry
                    report = BagReport(name=job.name, input=str(job.input), output=None, status="failed",
                                       message=_first_line(error))
                reports[job.name] = report
                frames += report.frames
                bar.set_postfix_str(f"{frames / (time.perf_counter() - started):.1f} frames/s over the cluster")
                bar.update(1)
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
    return [reports[job.name] for job in jobs]


def _first_line(error: Exception) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[-1] if text else ''}"


def exit_status(reports: list[BagReport]) -> int:
    statuses = {report.status for report in reports}
    if "failed" in statuses:
        return 1
    if "damaged" in statuses:
        return 3
    return 0


def print_report(reports: list[BagReport], wall_s: float, file=sys.stdout) -> None:
    """One row per bag (frames, pairs skipped and why, seconds, output), then the totals."""
    rows = [("bag", "status", "frames", "skipped", "seconds", "output / reason")]
    for r in reports:
        skipped = ", ".join(f"{count} {kind}" for kind, count in sorted(r.skipped.items())) or "-"
        message = r.message.strip().splitlines()[0] if r.message.strip() else ""  # the whole of it is in --json
        detail = f"{r.output} ({message})" if r.output and message else r.output or message
        status = f"{r.status} (earlier run)" if r.resumed else r.status
        rows.append((r.name, status, str(r.frames), skipped, f"{r.seconds:.1f}", detail))
    widths = [max(len(row[i]) for row in rows) for i in range(5)]
    for row in rows:
        print("  ".join(cell.ljust(width) for cell, width in zip(row, widths)) + "  " + row[5], file=file)
    counts = {status: sum(r.status == status and not r.resumed for r in reports)
              for status in ("done", "damaged", "failed")}
    counts["resumed"] = sum(r.resumed for r in reports)
    ran = [r for r in reports if r.status in ("done", "damaged") and not r.resumed]
    frames = sum(r.frames for r in ran)
    per_minute = len(ran) / wall_s * 60 if wall_s > 0 else 0.0
    print(f"total: {len(reports)} bags: {counts['done']} done, {counts['damaged']} done from damaged inputs, "
          f"{counts['resumed']} already done, {counts['failed']} failed; {frames} frames in {wall_s:.1f} s "
          f"({per_minute:.1f} bags/min, {frames / wall_s if wall_s > 0 else 0:.2f} frames/s)", file=file)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    started = time.perf_counter()
    try:
        if args.cpus_per_bag < 1 or args.max_retries < 0:
            raise FleetError("--cpus-per-bag must be at least 1 and --max-retries at least 0")
        try:
            params = load_params_file(args.params_file)
        except ValueError as error:
            raise FleetError(str(error)) from error
        try:  # wrong weights are found here, once, not by every task
            # on this CPU and in fp32 whatever the YAML says: only the checkpoint is being checked here
            predictor_from_params({**params, "device": "cpu", "compile": False, "precision": "fp32"})
        except (CheckpointError, ValueError) as error:
            raise FleetError(str(error)) from error
        jobs = plan(args.inputs, args.output)
        args.output.mkdir(parents=True, exist_ok=True)
        with ray_session(args) as ray:
            if args.gpus_per_bag and ray.cluster_resources().get("GPU", 0) < args.gpus_per_bag:
                raise FleetError("--gpus-per-bag 1, but the Ray cluster has no GPU")
            print(f"stereonet_fleet: {len(jobs)} bags; Ray {ray.__version__}, "
                  f"{ray.cluster_resources().get('CPU', 0):g} CPUs and {ray.cluster_resources().get('GPU', 0):g} "
                  f"GPUs on {len(ray.nodes())} node(s)", file=sys.stderr)
            reports = run(ray, jobs, params, args)
    except (FleetError, replay.ReplayError) as error:
        print(f"stereonet_fleet: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("stereonet_fleet: interrupted; finished bags are kept, run again to resume", file=sys.stderr)
        return 130
    wall_s = time.perf_counter() - started
    print_report(reports, wall_s)
    if args.json is not None:
        document = json.dumps({"bags": [dataclasses.asdict(r) for r in reports], "wall_s": wall_s,
                               "exit_status": exit_status(reports)}, indent=1)
        sys.stdout.write(document + "\n") if str(args.json) == "-" else args.json.write_text(document + "\n")
    return exit_status(reports)


if __name__ == "__main__":
    sys.exit(main())
