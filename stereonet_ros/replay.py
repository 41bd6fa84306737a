"""`stereonet_replay`: a recorded rosbag2 in, a bag with disparity, depth and confidence out.

Needs only `rosbags` and this package (no ROS). Shares pairing (sync.py), decoding and checks
(pipeline.py, messages.py) and the model (predictor.py) with the live node.

Nothing half-written: the output is written under a hidden temporary name beside OUTPUT_BAG
and renamed at the end. On Ctrl-C (SIGINT) or SIGTERM the bag of what was processed so far is
closed properly and kept as OUTPUT_BAG.interrupted (a valid, readable bag whose name says it is
partial); on any other error the temporary bag is deleted and nothing is left. The input bag is
only read.

Exit codes: 0 done, 1 input bag unreadable or a fatal error, 2 bad arguments/parameters/weights,
130 interrupted.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import os
import pathlib
import shutil
import signal
import statistics
import sys
import time

from stereonet_ros.bag import (OUTPUT_TOPICS, STORAGES, BagError, MessageFactory, StereoTopics, decode_image,
                               open_reader, open_writer, resolve_topics)
from stereonet_ros.checkpoint import CheckpointError, resolve_weights
from stereonet_ros.messages import float_image_fields, stamp_to_ns
from stereonet_ros.parameters import PARAMETERS, load_params_file
from stereonet_ros.pipeline import FrameSkipped, PreparedFrame, StereoPipeline, batchable
from stereonet_ros.predictor import StereoPredictor
from stereonet_ros.sync import StereoSynchronizer


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_replay", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("input_bag", type=pathlib.Path, help="rosbag2 folder (mcap or sqlite3)")
    parser.add_argument("output_bag", type=pathlib.Path, help="rosbag2 folder to create")
    parser.add_argument("--params-file", type=pathlib.Path, help="the node's parameter YAML (k, refinement_levels, "
                                                                 "weights, device, precision, sync, depth limits)")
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
    parser.add_argument("--no-compile", action="store_true", help="do not torch.compile (override the YAML)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar even on a terminal")
    return parser


@dataclasses.dataclass
class Summary:
    pairs_found: int = 0
    processed: int = 0
    skipped: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    warnings: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    model_s: list = dataclasses.field(default_factory=list)
    first_messages: dict = dataclasses.field(default_factory=dict)  # kind -> first message, for the report

    def note(self, counter: collections.Counter, kind: str, message: str) -> None:
        counter[kind] += 1
        self.first_messages.setdefault(kind, message)


class Interrupted(Exception):
    pass


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        params = load_params_file(args.params_file) if args.params_file else {s.name: s.default for s in PARAMETERS}
    except ValueError as error:
        return _fail(2, str(error))
    for name in ("weights", "device", "precision"):
        if getattr(args, name) is not None:
            params[name] = getattr(args, name)
    if args.no_compile:
        params["compile"] = False
    output = args.output_bag.resolve()
    if output.exists() and not args.overwrite:
        return _fail(2, f"output bag {output} exists; pass --overwrite to replace it")
    if output == args.input_bag.resolve():
        return _fail(2, "output bag and input bag are the same path")
    try:
        path = resolve_weights(params["weights"], k=params["k"], refinement_levels=params["refinement_levels"])
        predictor = StereoPredictor.from_checkpoint(
            path, expected={"k": params["k"], "refinement_levels": params["refinement_levels"]},
            max_disparity=params["max_disparity"], device=params["device"], precision=params["precision"],
            compile_model=params["compile"])
    except (CheckpointError, ValueError) as error:
        return _fail(2, str(error))
    batch_size = args.batch_size or (4 if predictor.device.type == "cuda" else 1)

    try:
        reader = open_reader(args.input_bag)
    except BagError as error:
        return _fail(1, str(error))
    with contextlib.closing(reader):
        topics = {c.topic: c.msgtype for c in reader.connections}
        try:
            stereo = resolve_topics(topics, left_image=args.left_image, right_image=args.right_image,
                                    left_info=args.left_info, right_info=args.right_info, infos_optional=True)
        except BagError as error:
            return _fail(2, str(error))
        print(f"stereonet_replay: {predictor.describe()}", file=sys.stderr)
        print(f"inputs: {stereo.left_image}, {stereo.right_image}, {stereo.left_info}, {stereo.right_info}; "
              f"outputs under '{stereo.namespace or '/'}'", file=sys.stderr)
        if stereo.left_info is None:
            print("stereonet_replay: warning: the bag has no camera_info topic: writing disparity in pixels "
                  "(f = t = 0) and no depth", file=sys.stderr)
        temporary = output.parent / f".{output.name}.partial-{os.getpid()}"
        shutil.rmtree(temporary, ignore_errors=True)
        output.parent.mkdir(parents=True, exist_ok=True)
        summary = Summary()
        started = time.perf_counter()
        previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

        def interrupt(signum, _frame):
            raise Interrupted(signal.Signals(signum).name)
        for sig in previous:
            signal.signal(sig, interrupt)
        outcome = 0
        writer = open_writer(temporary, args.storage)
        try:
            try:
                _replay(reader, writer, stereo, predictor, params, batch_size, args, summary)
            except Interrupted as signal_name:
                outcome = 130
                print(f"\nstereonet_replay: {signal_name} received, closing the bag of what was processed",
                      file=sys.stderr)
            finally:
                for sig, handler in previous.items():
                    signal.signal(sig, handler)
            writer.close()
        except Exception as error:
            _close_quietly(writer)
            shutil.rmtree(temporary, ignore_errors=True)
            return _fail(1, f"{error} (no output written)")
        except BaseException:
            _close_quietly(writer)
            shutil.rmtree(temporary, ignore_errors=True)
            raise
        final = output if outcome == 0 else output.with_name(output.name + ".interrupted")
        _move_into_place(temporary, final)
        _print_summary(summary, stereo, final, time.perf_counter() - started, interrupted=outcome != 0)
        return outcome


def _replay(reader, writer, stereo: StereoTopics, predictor, params, batch_size, args, summary: Summary) -> None:
    factory = MessageFactory()
    pipeline = StereoPipeline(predictor)
    slop_ns = int(params["slop"] * 1e9) if params["sync"] == "approximate" else 0
    sync = StereoSynchronizer(slop_ns=slop_ns, queue_size=params["queue_size"],
                              require_info=stereo.left_info is not None)
    roles = {stereo.left_image: ("image", "left"), stereo.right_image: ("image", "right"),
             stereo.left_info: ("info", "left"), stereo.right_info: ("info", "right")}
    inputs = [c for c in reader.connections if c.topic in roles]
    outputs = {name: writer.add_connection(stereo.output(name), msgtype, typestore=factory.typestore)
               for name, msgtype in OUTPUT_TOPICS.items()}
    copies = {}
    if args.copy_inputs:
        for connection in inputs:
            copies[connection.id] = writer.add_connection(
                connection.topic, connection.msgtype, msgdef=connection.msgdef.data,
                rihs01=connection.digest, serialization_format="cdr")
    total = sum(c.msgcount for c in inputs if c.topic == stereo.left_image)
    progress = Progress(total, enabled=sys.stderr.isatty() and not args.no_progress)
    pending: list[PreparedFrame] = []

    def run_batch():
        if not pending:
            return
        try:
            predictions, seconds = pipeline.infer(pending)
        except (ValueError, RuntimeError) as error:
            for prepared in pending:
                summary.note(summary.skipped, "inference", f"frame at stamp {prepared.frame.stamp_ns} ns: {error}")
            pending.clear()
            return
        for prepared, prediction in zip(pending, predictions):
            summary.model_s.append(seconds / len(pending))
            _write_outputs(writer, outputs, factory, pipeline, prepared, prediction, params)
            summary.processed += 1
        progress.update(summary.processed + sum(summary.skipped.values()))
        pending.clear()

    def offer(frame):
        if frame is None:
            return
        summary.pairs_found += 1
        try:
            prepared = pipeline.prepare(frame, decode=decode_image)
        except FrameSkipped as skipped:
            summary.note(summary.skipped, skipped.kind, str(skipped))
            return
        if prepared.calibration_error and stereo.left_info is not None:
            summary.note(summary.warnings, "camera_info (disparity without f/T, no depth)", prepared.calibration_error)
        if pending and not batchable(pending[0], prepared):
            run_batch()
        pending.append(prepared)
        if len(pending) >= batch_size:
            run_batch()

    try:
        for connection, timestamp, raw in reader.messages(connections=inputs):
            if connection.id in copies:
                writer.write(copies[connection.id], timestamp, raw)
            msg = reader.deserialize(raw, connection.msgtype)
            kind, side = roles[connection.topic]
            stamp = stamp_to_ns(msg.header.stamp)
            offer(sync.add_image(side, stamp, msg) if kind == "image" else sync.add_info(side, stamp, msg))
    except Interrupted:
        run_batch()  # what was decoded before the signal is finished and kept
        raise
    except Exception as error:
        raise BagError(f"reading {args.input_bag} failed after {summary.pairs_found} pairs (corrupt or truncated "
                       f"bag?): {type(error).__name__}: {error}") from error
    offer(sync.flush_waiting())
    if sync.waiting_for_info:
        summary.note(summary.skipped, "missing_camera_info", "an image pair never got a CameraInfo on "
                     + ", ".join(sync.missing_info_sides()))
    run_batch()
    progress.finish()
    unmatched = sync.counters.unmatched_images
    if unmatched:
        summary.note(summary.skipped, "unmatched_images", f"{unmatched} images had no partner within the sync rule "
                     f"({params['sync']}{', slop %gs' % params['slop'] if params['sync'] == 'approximate' else ''})")
        summary.skipped["unmatched_images"] = unmatched


def _write_outputs(writer, outputs, factory: MessageFactory, pipeline: StereoPipeline, prepared: PreparedFrame,
                   prediction, params) -> None:
    frame = prepared.frame
    result = pipeline.outputs(prepared, prediction, min_depth=params["min_depth"], max_depth=params["max_depth"])
    header = frame.left_image.header
    stamp = frame.stamp_ns  # bag time = input stamp, so outputs line up with inputs on replay
    if params["publish_disparity"]:
        writer.write(outputs["disparity"], stamp, factory.serialize(factory.disparity(header, result.disparity)))
    if params["publish_depth"] and result.depth is not None:
        writer.write(outputs["depth/image"], stamp, factory.serialize(factory.image(header,
                                                                                      float_image_fields(result.depth))))
        writer.write(outputs["depth/camera_info"], stamp,
                     factory.serialize(factory.with_header(frame.left_info, header)))
    if params["publish_confidence"]:
        writer.write(outputs["confidence"], stamp,
                     factory.serialize(factory.image(header, float_image_fields(result.confidence))))


class Progress:
    """A one-line progress bar on stderr: frames, frames/s, time left."""

    def __init__(self, total: int, *, enabled: bool) -> None:
        self.total, self.enabled = max(total, 1), enabled
        self.start = time.perf_counter()
        self.last_draw = 0.0

    def update(self, done: int) -> None:
        now = time.perf_counter()
        if not self.enabled or now - self.last_draw < 0.2:
            return
        self.last_draw = now
        rate = done / max(now - self.start, 1e-9)
        left = (self.total - done) / rate if rate > 0 else float("inf")
        filled = int(30 * min(done / self.total, 1.0))
        sys.stderr.write(f"\r[{'#' * filled}{'.' * (30 - filled)}] {done}/{self.total} frames, {rate:.2f} frames/s, "
                         f"{left:.0f} s left ")
        sys.stderr.flush()

    def finish(self) -> None:
        if self.enabled:
            self.last_draw = 0.0
            self.update(self.total)
            sys.stderr.write("\n")


def _print_summary(summary: Summary, stereo: StereoTopics, final: pathlib.Path, wall_s: float, *,
                   interrupted: bool) -> None:
    model_ms = statistics.median(summary.model_s) * 1e3 if summary.model_s else float("nan")
    print(f"{'INTERRUPTED: partial ' if interrupted else ''}output bag: {final}")
    print(f"pairs found: {summary.pairs_found}, processed: {summary.processed}, "
          f"skipped: {sum(summary.skipped.values())}")
    for kind, count in sorted(summary.skipped.items()):
        print(f"  skipped {count} x {kind}: e.g. {summary.first_messages.get(kind, '')}")
    for kind, count in sorted(summary.warnings.items()):
        print(f"  warning {count} x {kind}: e.g. {summary.first_messages.get(kind, '')}")
    frames_per_s = summary.processed / wall_s if wall_s > 0 else 0.0
    print(f"model time per frame (median): {model_ms:.1f} ms; wall time {wall_s:.1f} s "
          f"({frames_per_s:.2f} frames/s end to end)")
    print(f"topics written: {', '.join(stereo.output(name) for name in OUTPUT_TOPICS)}")


def _move_into_place(temporary: pathlib.Path, final: pathlib.Path) -> None:
    """Rename the finished bag to its name; an existing one (--overwrite) is replaced only now."""
    if final.exists():
        backup = final.with_name(f".{final.name}.old-{os.getpid()}")
        final.rename(backup)
        temporary.rename(final)
        shutil.rmtree(backup, ignore_errors=True) if backup.is_dir() else backup.unlink()
    else:
        temporary.rename(final)


def _close_quietly(writer) -> None:
    try:
        writer.close()
    except Exception:
        pass


def _fail(code: int, message: str) -> int:
    print(f"stereonet_replay: error: {message}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
