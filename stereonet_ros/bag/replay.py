"""`stereonet_replay`: a recorded rosbag2 in, a bag with disparity, depth and confidence out.

Needs only `rosbags` and this package (no ROS). Shares pairing (pipeline/sync.py), decoding and
checks (pipeline/frame.py, pipeline/messages.py) and the model (core/predictor.py) with the node.

Nothing half-written: the output is written in a hidden staging folder beside OUTPUT_BAG and
renamed at the end; the finished folder holds OUTPUT_BAG_0.mcap (or .db3) and metadata.yaml,
as rosbag2 names them. On Ctrl-C (SIGINT) or SIGTERM the bag of what was processed so far is
closed properly and kept as OUTPUT_BAG.interrupted (a valid, readable bag whose name says it is
partial); on any other error the temporary bag is deleted and nothing is left. The input bag is
only read.

A damaged input loses as little as it can: a message that cannot be deserialised costs its
pair, and an mcap recording whose end is missing or damaged (a recorder killed, a full disk) is
read from its start up to the damage.

Exit codes: 0 done, 1 input bag unreadable or a fatal error, 2 bad arguments/parameters/weights
or an input without a stereo pair (no such topics, no messages on them, or left and right never
paired by the sync rule; nothing is written), 3 done with a damaged input (the output holds what
preceded the damage), 130 interrupted.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import glob
import os
import pathlib
import shutil
import signal
import socket
import statistics
import sys
import time
from collections.abc import Iterator

import tqdm

from stereonet_ros.bag.io import (
    OUTPUT_TOPICS,
    POINTS_TOPIC,
    STORAGES,
    TOPIC_FLAGS,
    BagError,
    MessageDecodeError,
    MessageFactory,
    StereoTopics,
    bag_reader,
    bag_writer,
    decode_message,
    resolve_topics,
    topic_counts,
)
from stereonet_ros.core.checkpoint import CheckpointError
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.pipeline.frame import FrameSkipped, PreparedFrame, StereoPipeline, batchable
from stereonet_ros.pipeline.messages import depth_image_fields, float_image_fields, image_fields
from stereonet_ros.pipeline.parameters import load_params_file, predictor_from_params
from stereonet_ros.pipeline.rectify import RectificationCheck, Rectifier
from stereonet_ros.pipeline.sync import StereoSynchronizer

RECTIFIED_TOPICS = {"left/image_rect": "sensor_msgs/msg/Image", "right/image_rect": "sensor_msgs/msg/Image"}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_replay", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("input_bag", type=pathlib.Path, help="rosbag2 folder (mcap or sqlite3; a folder is "
                                                             "rosbag2 whatever its name, run.bag included)")
    parser.add_argument("output_bag", type=pathlib.Path, help="rosbag2 folder to create")
    parser.add_argument("--params-file", type=pathlib.Path, help="the node's parameter YAML (k, refinement_levels, "
                                                                 "weights, device, precision, sync and slop: the "
                                                                 "pairing tolerance, depth limits, guide)")
    for role in ("left-image", "right-image", "left-info", "right-info"):
        parser.add_argument(f"--{role}", metavar="TOPIC", help=f"{role.replace('-', ' ')} topic (default: the one "
                                                               f"ending in the node's name, e.g. {role.split('-')[0]}/"
                                                               f"{'image_rect' if 'image' in role else 'camera_info'})")
    parser.add_argument("--storage", choices=sorted(STORAGES), default="mcap", help="output storage (default mcap)")
    parser.add_argument("--copy-inputs", action="store_true", help="also copy the four input topics, so the output "
                                                                   "bag plays on its own")
    parser.add_argument("--overwrite", action="store_true", help="replace OUTPUT_BAG if it exists")
    parser.add_argument("--batch-size", type=int, default=0, help="pairs per forward pass (default: 1 on CPU, "
                                                                  "4 on CUDA)")
    parser.add_argument("--weights", help="override the YAML's weights")
    parser.add_argument("--device", help="override the YAML's device")
    parser.add_argument("--precision", choices=("auto", "fp32", "fp16", "bf16"), help="override the YAML's precision")
    parser.add_argument("--guide", choices=("none", "sgbm"), help="override the YAML's guide (sgbm: the classical "
                        "matcher's pixels guide each frame; none: the network alone)")
    parser.add_argument("--no-compile", action="store_true", help="do not torch.compile (override the YAML)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar even on a terminal")
    return parser


@dataclasses.dataclass
class Summary:
    pairs_found: int = 0
    processed: int = 0
    skipped: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    warnings: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    # Each frame's share of its batch's StereoPipeline.infer: the network at input_scale with its
    # confidence calibration and, with the guide, the matcher (overlapped) and the fusion; not the outputs.
    model_s: list = dataclasses.field(default_factory=list)
    guide: str = "none"  # the guide parameter the frames ran with
    matcher_s: list = dataclasses.field(default_factory=list)  # the guide's matcher, per frame (sgbm only)
    first_messages: dict = dataclasses.field(default_factory=dict)  # kind -> first message, for the report

    def note(self, counter: collections.Counter, kind: str, message: str) -> None:
        counter[kind] += 1
        self.first_messages.setdefault(kind, message)


class Interrupted(Exception):
    pass


class ReplayError(Exception):
    """A replay that cannot run or finish; ``code`` is the exit status main() returns."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


@dataclasses.dataclass
class ReplayResult:
    """One finished replay: ``code`` is the exit status main() returns (0 done, 3 done with a damaged
    input, 130 interrupted), ``output`` the finished bag (OUTPUT_BAG, or OUTPUT_BAG.interrupted),
    ``damage`` what was wrong with the input where it was read only up to the damage."""

    code: int
    output: pathlib.Path
    summary: Summary
    wall_s: float
    damage: str | None = None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return replay(args).code
    except ReplayError as error:
        print(f"stereonet_replay: error: {error}", file=sys.stderr)
        return error.code


def replay(args: argparse.Namespace, *, params: dict | None = None, predictor: StereoPredictor | None = None,
           handle_signals: bool = True) -> ReplayResult:
    """The whole replay for parsed arguments (``build_parser()``). Raises ReplayError for what
    cannot run or finish. ``params``: the parameters already read (``replay_params(args)``), and
    ``predictor`` one already built from them (a caller replaying many bags reads and builds once).
    ``handle_signals=False`` leaves SIGINT/SIGTERM alone (a worker process that is stopped then
    leaves only its staging folder, never a partial bag)."""
    params = replay_params(args) if params is None else params
    output = args.output_bag.resolve()
    if output.exists() and not args.overwrite:
        raise ReplayError(2, f"output bag {output} exists; pass --overwrite to replace it")
    if output == args.input_bag.resolve():
        raise ReplayError(2, "output bag and input bag are the same path")
    if predictor is None:
        try:
            predictor = predictor_from_params(params)
        except (CheckpointError, ValueError) as error:
            raise ReplayError(2, str(error)) from error
    signals = _signals_raise_interrupted() if handle_signals else contextlib.nullcontext()
    try:
        with bag_reader(args.input_bag) as reader:
            stereo = _topics(reader, args, params)
            _announce(predictor, stereo)
            summary, started = Summary(), time.perf_counter()
            try:
                with atomic_bag(output, args.storage) as target, signals:
                    try:
                        _replay(reader, target.writer, stereo, predictor, params, args, summary)
                    except Interrupted as signal_name:
                        print(f"\nstereonet_replay: {signal_name} received, closing the bag of what was processed",
                              file=sys.stderr)
                        target.final = output.with_name(output.name + ".interrupted")
                    if not summary.pairs_found and target.final == output:  # raised here: the staging goes
                        raise _no_pairs_error(reader, stereo, summary, params, args.input_bag)
            except (BagError, OSError, RuntimeError, ValueError) as error:
                raise ReplayError(1, f"{error} (no output written)") from error
            damage = getattr(reader, "damage", None)  # a salvaged recording: the part before the damage
    except BagError as error:
        raise ReplayError(1, str(error)) from error
    wall_s = time.perf_counter() - started
    interrupted = target.final != output
    _print_summary(summary, stereo, target.final, wall_s, interrupted=interrupted)
    if damage and not interrupted:
        print(f"WARNING: the input bag is damaged and was read up to the damage ({damage}); the output holds "
              f"the {summary.processed} pairs before it")
    code = 130 if interrupted else 3 if damage else 0
    return ReplayResult(code=code, output=target.final, summary=summary, wall_s=wall_s, damage=damage)


def replay_params(args: argparse.Namespace) -> dict:
    """The YAML's parameters (or the defaults) with the command line's overrides; ReplayError
    (exit status 2) where they are invalid."""
    try:
        params = load_params_file(args.params_file)
    except ValueError as error:
        raise ReplayError(2, str(error)) from error
    for name in ("weights", "device", "precision", "guide"):
        if getattr(args, name) is not None:
            params[name] = getattr(args, name)
    if args.no_compile:
        params["compile"] = False
    return params


def _topics(reader, args, params: dict) -> StereoTopics:
    try:
        return resolve_topics({c.topic: c.msgtype for c in reader.connections}, left_image=args.left_image,
                              right_image=args.right_image, left_info=args.left_info, right_info=args.right_info,
                              infos_optional=not params["rectify"],
                              image_name="image_raw" if params["rectify"] else "image_rect")
    except BagError as error:
        raise ReplayError(2, str(error)) from error


def sync_rule(params: dict) -> str:
    """The pairing rule in words, e.g. 'approximate, slop 0.01 s'."""
    return params["sync"] + (f", slop {params['slop']:g} s" if params["sync"] == "approximate" else " stamps")


def _no_pairs_error(reader, stereo: StereoTopics, summary: Summary, params: dict,
                    input_bag: pathlib.Path) -> ReplayError:
    """Exit status 2 for a bag in which no stereo pair was found, saying why, which image and
    camera_info topics the bag holds with their message counts, and the options to change."""
    counts = topic_counts(reader.connections)
    empty = [topic for topic in (stereo.left_image, stereo.right_image) if not counts["image"].get(topic)]
    if empty:
        why = f"{' and '.join(empty)} hold{'s' if len(empty) == 1 else ''} no message (a recording stopped " \
              "as soon as it started?)"
    elif summary.skipped.get("missing_camera_info"):
        why = f"left and right images paired, but {summary.first_messages['missing_camera_info']}"
    else:
        why = f"{stereo.left_image} and {stereo.right_image} never paired within the sync rule ({sync_rule(params)})"
    lines = [f"no stereo pair in {input_bag}: {why}"]
    lines += [f"  skipped {count} x {kind}: e.g. {summary.first_messages.get(kind, '')}"
              for kind, count in sorted(summary.skipped.items()) if kind != "missing_camera_info"]
    damage = getattr(reader, "damage", None)
    if damage:
        lines.append(f"the input is damaged and was read up to the damage ({damage})")
    for kind, topics in counts.items():
        listed = ", ".join(f"{topic} ({count} messages)" for topic, count in topics.items())
        lines.append(f"{kind} topics in the bag: {listed or 'none'}")
    lines.append(f"pick the stereo topics with {', '.join(TOPIC_FLAGS)}; the pairing tolerance is sync and slop "
                 "(seconds, with sync: approximate) in the YAML given with --params-file (no output written)")
    return ReplayError(2, "\n".join(lines))


def _announce(predictor: StereoPredictor, stereo: StereoTopics) -> None:
    print(f"stereonet_replay: {predictor.describe()}", file=sys.stderr)
    print(f"inputs: {stereo.left_image}, {stereo.right_image}, {stereo.left_info}, {stereo.right_info}; "
          f"outputs under '{stereo.namespace or '/'}'", file=sys.stderr)
    if stereo.left_info is None:
        print("stereonet_replay: warning: the bag has no camera_info topic: writing disparity in pixels "
              "(f = t = 0) and no depth", file=sys.stderr)


@dataclasses.dataclass
class OutputTarget:
    writer: object
    final: pathlib.Path  # the name the finished bag gets; the body may change it


@contextlib.contextmanager
def atomic_bag(output: pathlib.Path, storage: str) -> Iterator[OutputTarget]:
    """A bag writer in a hidden staging folder beside ``output``. When the body ends normally, the
    finished bag is renamed to ``target.final`` (an existing bag there is replaced only then);
    when it raises, the staging folder is deleted and nothing is left.

    The bag is written as ``<staging>/<output name>_0`` so that rosbags names its data file
    ``<output name>_0.mcap`` (or ``.db3``), as rosbag2 does, and the finished folder reads like
    any recording. Staging folders left by a replay that was killed (SIGKILL, power loss) are
    removed first, once their process is gone."""
    _remove_stale_staging(output)
    staging = output.parent / f".{output.name}.partial-{socket.gethostname()}-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    try:
        with bag_writer(staging / f"{output.name}_0", storage) as writer:
            target = OutputTarget(writer=writer, final=output)
            yield target
        _move_into_place(staging / f"{output.name}_0", target.final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _remove_stale_staging(output: pathlib.Path) -> None:
    """Staging folders are named after the host and process that write them, so on a filesystem
    shared by several machines (a fleet replay) only this host's dead processes' folders go."""
    prefix = f".{output.name}.partial-{socket.gethostname()}-"
    for staging in output.parent.glob(f"{glob.escape(prefix)}*"):
        pid = staging.name[len(prefix):]
        if pid.isdigit() and not _process_alive(int(pid)):
            shutil.rmtree(staging, ignore_errors=True)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


@contextlib.contextmanager
def _signals_raise_interrupted() -> Iterator[None]:
    """SIGINT and SIGTERM raise Interrupted inside the body (so the bag is closed properly)."""
    def interrupt(signum, _frame):
        raise Interrupted(signal.Signals(signum).name)
    previous = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class _Replayer:
    """One bag's frames: pairing, batching, inference and writing, counted in the Summary."""

    def __init__(self, writer, stereo: StereoTopics, predictor: StereoPredictor, params: dict, batch_size: int,
                 summary: Summary, progress, sync: StereoSynchronizer) -> None:
        self.writer, self.stereo, self.params, self.summary, self.progress = writer, stereo, params, summary, progress
        self.factory = MessageFactory()
        self.pipeline = StereoPipeline.from_params(predictor, params)
        summary.guide = params["guide"]
        self.batch_size = batch_size
        self.sync = sync
        topics = {**OUTPUT_TOPICS, **(dict([POINTS_TOPIC]) if params["publish_points"] else {}),
                  **(RECTIFIED_TOPICS if params["rectify"] and params["publish_rectified"] else {})}
        self.rectifier = Rectifier() if params["rectify"] else None
        self.check = None if params["rectify"] else RectificationCheck()
        self.outputs = {name: writer.add_connection(stereo.output(name), msgtype, typestore=self.factory.typestore)
                        for name, msgtype in topics.items()}
        self.pending: list[PreparedFrame] = []

    def offer(self, frame) -> None:
        if frame is None:
            return
        self.summary.pairs_found += 1
        try:
            prepared = self.pipeline.prepare(frame, rectifier=self.rectifier, check=self.check)
        except FrameSkipped as skipped:
            self.summary.note(self.summary.skipped, skipped.kind, str(skipped))
            return
        if prepared.calibration_error and self.stereo.left_info is not None:
            self.summary.note(self.summary.warnings, "camera_info (disparity without f/T, no depth)",
                              prepared.calibration_error)
        if self.check is not None and self.check.not_rectified and not self.summary.warnings["input not rectified"]:
            self.summary.note(self.summary.warnings, "input not rectified", self.check.message(
                "If the bag holds raw camera images, replay it with rectify: true in the YAML (the images are "
                "then read from left/image_raw and right/image_raw and rectified with their camera_info)."))
        if self.pending and not batchable(self.pending[0], prepared):
            self.run_batch()
        self.pending.append(prepared)
        if len(self.pending) >= self.batch_size:
            self.run_batch()

    def run_batch(self) -> None:
        pending, self.pending = self.pending, []
        if not pending:
            return
        try:
            predictions, seconds = self.pipeline.infer(pending, input_scale=self.params["input_scale"])
        except (ValueError, RuntimeError) as error:
            for prepared in pending:
                self.summary.note(self.summary.skipped, "inference",
                                  f"frame at stamp {prepared.frame.stamp_ns} ns: {error}")
            return
        for prepared, prediction in zip(pending, predictions):
            self.summary.model_s.append(seconds / len(pending))
            if self.pipeline.guide != "none":
                self.summary.matcher_s.append(self.pipeline.matcher_seconds / len(pending))
            _write_outputs(self.writer, self.outputs, self.factory, self.pipeline, prepared, prediction, self.params)
            self.summary.processed += 1
        self.progress.update(len(pending))

    def finish(self) -> None:
        if self.sync.waiting_for_info:
            self.summary.note(self.summary.skipped, "missing_camera_info", "an image pair never got a CameraInfo on "
                              + ", ".join(self.sync.missing_info_sides()))
        self.run_batch()
        unmatched = self.sync.unmatched_images
        if unmatched:
            self.summary.note(self.summary.skipped, "unmatched_images",
                              f"{unmatched} images had no partner within the sync rule ({sync_rule(self.params)})")
            self.summary.skipped["unmatched_images"] = unmatched


class BagFrames:
    """A bag's stereo frames in bag order, paired by the parameters' sync rule, as the replay reads
    them (``stereonet_adapt`` reads bags through this too). A message that cannot be deserialised
    costs its pair, noted in ``summary``; the pair still waiting for its CameraInfo at the end is
    flushed. ``on_message(connection, bag_time_ns, raw)`` sees every input message first."""

    def __init__(self, reader, stereo: StereoTopics, params: dict, summary: Summary, *, on_message=None) -> None:
        self.reader, self.stereo, self.summary, self.on_message = reader, stereo, summary, on_message
        slop_ns = int(params["slop"] * 1e9) if params["sync"] == "approximate" else 0
        self.sync = StereoSynchronizer(slop_ns=slop_ns, queue_size=params["queue_size"],
                                       require_info=stereo.left_info is not None)
        self.roles = {stereo.left_image: ("image", "left"), stereo.right_image: ("image", "right"),
                      stereo.left_info: ("info", "left"), stereo.right_info: ("info", "right")}
        self.connections = [c for c in reader.connections if c.topic in self.roles]

    @property
    def left_images(self) -> int:
        """Left images the bag's index lists (the frames to expect, before pairing)."""
        return sum(c.msgcount for c in self.connections if c.topic == self.stereo.left_image)

    def __iter__(self) -> Iterator:
        for connection, timestamp, raw in self.reader.messages(connections=self.connections):
            if self.on_message is not None:
                self.on_message(connection, timestamp, raw)
            try:
                msg, stamp = decode_message(self.reader, raw, connection.msgtype)
            except MessageDecodeError as error:
                # One damaged message costs its pair, not the recording: the pairs around it go on.
                self.summary.note(self.summary.skipped, "undecodable_message", f"{connection.topic} at bag time "
                                  f"{timestamp} ns: {error}")
                continue
            kind, side = self.roles[connection.topic]
            frame = self.sync.add_image(side, stamp, msg) if kind == "image" else self.sync.add_info(side, stamp, msg)
            if frame is not None:
                yield frame
        frame = self.sync.flush_waiting()
        if frame is not None:
            yield frame


def _replay(reader, writer, stereo: StereoTopics, predictor, params, args, summary: Summary) -> None:
    batch_size = args.batch_size or (4 if predictor.device.type == "cuda" else 1)
    copies = {}

    def copy_input(connection, timestamp: int, raw: bytes) -> None:
        if connection.id in copies:
            writer.write(copies[connection.id], timestamp, raw)

    frames = BagFrames(reader, stereo, params, summary, on_message=copy_input)
    if args.copy_inputs:
        copies.update({c.id: writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, rihs01=c.digest,
                                                   serialization_format="cdr") for c in frames.connections})
    # tqdm draws only on a terminal (disable=None) and never with --no-progress.
    with tqdm.tqdm(total=frames.left_images, unit="frame", disable=True if args.no_progress else None,
                   leave=False) as progress:
        replayer = _Replayer(writer, stereo, predictor, params, batch_size, summary, progress, frames.sync)
        try:
            for frame in frames:
                replayer.offer(frame)
        except Interrupted:
            replayer.run_batch()  # what was decoded before the signal is finished and kept
            raise
        except Exception as error:
            raise BagError(f"reading {args.input_bag} failed after {summary.pairs_found} pairs (corrupt or truncated "
                           f"bag?): {type(error).__name__}: {error}") from error
        replayer.finish()


def _write_outputs(writer, outputs, factory: MessageFactory, pipeline: StereoPipeline, prepared: PreparedFrame,
                   prediction, params) -> None:
    frame = prepared.frame
    result = pipeline.outputs(prepared, prediction, points=params["publish_points"], min_depth=params["min_depth"],
                              max_depth=params["max_depth"], confidence_threshold=params["confidence_threshold"],
                              input_scale=params["input_scale"])
    header = frame.left_image.header
    stamp = frame.stamp_ns  # bag time = input stamp, so outputs line up with inputs on replay
    if params["publish_disparity"]:
        writer.write(outputs["disparity"], stamp, factory.serialize(factory.disparity(header, result.disparity)))
    if params["publish_depth"] and result.depth is not None:
        depth = depth_image_fields(result.depth, params["depth_encoding"])
        writer.write(outputs["depth/image"], stamp, factory.serialize(factory.image(header, depth)))
        writer.write(outputs["depth/camera_info"], stamp,
                     factory.serialize(factory.depth_camera_info(header, prepared)))
    for side in ("left", "right"):
        if f"{side}/image_rect" in outputs:
            view = prepared.left if side == "left" else prepared.right
            writer.write(outputs[f"{side}/image_rect"], stamp,
                         factory.serialize(factory.image(header, image_fields(view, prepared.color_order))))
    if params["publish_confidence"]:
        writer.write(outputs["confidence"], stamp,
                     factory.serialize(factory.image(header, float_image_fields(result.confidence))))
    if result.points is not None:
        writer.write(outputs[POINTS_TOPIC[0]], stamp, factory.serialize(factory.point_cloud(header, result.points)))


def _print_summary(summary: Summary, stereo: StereoTopics, final: pathlib.Path, wall_s: float, *,
                   interrupted: bool) -> None:
    print(f"{'INTERRUPTED: partial ' if interrupted else ''}output bag: {final}")
    print(f"pairs found: {summary.pairs_found}, processed: {summary.processed}, "
          f"skipped: {sum(summary.skipped.values())}")
    for kind, count in sorted(summary.skipped.items()):
        print(f"  skipped {count} x {kind}: e.g. {summary.first_messages.get(kind, '')}")
    for kind, count in sorted(summary.warnings.items()):
        print(f"  warning {count} x {kind}: e.g. {summary.first_messages.get(kind, '')}")
    frames_per_s = summary.processed / wall_s if wall_s > 0 else 0.0
    work = "network + confidence calibration" if summary.guide == "none" else \
        f"network + guide {summary.guide}: matcher and fusion + confidence calibration"
    print(f"frame time ({work}; outputs not included): {_frame_times(summary.model_s)}; wall time {wall_s:.1f} s "
          f"({frames_per_s:.2f} frames/s end to end)")
    if summary.guide != "none":
        matcher = f"{statistics.median(summary.matcher_s) * 1e3:.1f} ms" if summary.matcher_s else "none"
        print(f"guide: {summary.guide} (its confident pixels guide each frame; matcher time per frame (median): "
              f"{matcher})")
    print(f"topics written: {', '.join(stereo.output(name) for name in OUTPUT_TOPICS)}")


def _frame_times(seconds: list[float]) -> str:
    """The frames' median, the first frame apart (it waits for the compilation when compile is on);
    "none" when no frame went through the model, rather than "nan ms"."""
    if not seconds:
        return "none (no frame processed)"
    if len(seconds) == 1:
        return f"{seconds[0] * 1e3:.1f} ms (one frame, the first: compilation included when compile is on)"
    others = "frame 2" if len(seconds) == 2 else f"frames 2-{len(seconds)}"
    return (f"median {statistics.median(seconds[1:]) * 1e3:.1f} ms over {others}, the first "
            f"{seconds[0] * 1e3:.1f} ms (compilation included when compile is on)")


def _move_into_place(temporary: pathlib.Path, final: pathlib.Path) -> None:
    """Rename the finished bag to its name; an existing one (--overwrite) is replaced only now."""
    if final.exists():
        backup = final.with_name(f".{final.name}.old-{os.getpid()}")
        final.rename(backup)
        temporary.rename(final)
        shutil.rmtree(backup, ignore_errors=True) if backup.is_dir() else backup.unlink()
    else:
        temporary.rename(final)


if __name__ == "__main__":
    sys.exit(main())
