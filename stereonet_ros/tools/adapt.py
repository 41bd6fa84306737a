"""`stereonet_adapt`: tune the network to your own camera from a recording, without ground truth.

    stereonet_adapt my_recording/ --output my_camera.pt [--params-file config/stereonet.yaml]
                    [--minutes 10] [--frames 60]

INPUT is a rosbag2 recording (mcap or sqlite3; its images read exactly as stereonet_replay reads
them: the same topics, raw or compressed, damaged messages skipped, a damaged mcap read up to the
damage) or, without ROS, a folder of pairs (left/ and right/ with matching names, or one folder
per frame holding left.* and right.*). The variant and the starting weights are the YAML's (the
shipped default when it names none). Frames are spread over the recording (at most --frames);
one in four is held back to judge the adaptation. Labels come from a classical matcher's
confident pixels (the teacher), never from ground truth. The result loads in the node and the
replay with `weights: my_camera.pt`; its metadata say what it was adapted on and what it bought.

Resumable: the run's state is kept beside the output (OUTPUT.adapt_state.pt); the same command
continues it (with --minutes more), --restart starts afresh. Ctrl-C writes the best weights so far.

Exit codes: 0 done, 1 the input cannot be read or holds no stereo pair, 2 bad arguments (a
missing output folder, a YAML naming a variant without weights, too few frames), 3 done with a
damaged input, 130 interrupted (the best weights so far were written).
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import torch
import tqdm

from stereonet_ros.adaptation.loop import (
    TEACHER_DESCRIPTION,
    Adaptation,
    AdaptationError,
    AdaptationSettings,
    image_pairs_from_samples,
    rgb_view,
)
from stereonet_ros.bag.io import BagError, bag_reader, resolve_topics
from stereonet_ros.bag.replay import BagFrames, Summary
from stereonet_ros.core.checkpoint import CheckpointError, load_checkpoint, resolve_weights, save_checkpoint
from stereonet_ros.core.predictor import resolve_device
from stereonet_ros.data.readers import read_frame_folders, read_sequence_pairs
from stereonet_ros.pipeline.frame import FrameSkipped, StereoPipeline
from stereonet_ros.pipeline.parameters import load_params_file, predictor_from_params
from stereonet_ros.pipeline.rectify import Rectifier


class AdaptError(Exception):
    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_adapt", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("input", type=pathlib.Path, help="a rosbag2 recording, or a folder of pairs")
    parser.add_argument("--output", type=pathlib.Path, required=True, help="the adapted checkpoint to write")
    parser.add_argument("--params-file", type=pathlib.Path, help="the node's YAML: variant, weights, topics' sync")
    parser.add_argument("--left-image", help="left image topic (default: found as stereonet_replay finds it)")
    parser.add_argument("--right-image", help="right image topic")
    parser.add_argument("--minutes", type=float, default=10.0, help="wall-clock budget of this run")
    parser.add_argument("--frames", type=int, default=60, help="use at most this many pairs, spread over the input")
    parser.add_argument("--max-steps", type=int, default=0, help="stop after this many steps in all (0: no limit)")
    parser.add_argument("--lr", type=float, default=AdaptationSettings.lr, help="AdamW learning rate")
    parser.add_argument("--evaluate-every", type=int, default=AdaptationSettings.evaluate_every,
                        help="steps between evaluations on the held-back frames")
    parser.add_argument("--patience", type=int, default=AdaptationSettings.patience,
                        help="stop after this many evaluations without a better held-back figure")
    parser.add_argument("--batch-size", type=int, default=AdaptationSettings.batch_size,
                        help="crops a step, each from its own frame draw")
    parser.add_argument("--crop", default="x".join(map(str, AdaptationSettings.crop)), metavar="HxW",
                        help="training crop (shrunk to fit small frames)")
    parser.add_argument("--scale-range", default="-".join(f"{v:g}" for v in AdaptationSettings.scale_range),
                        metavar="MIN-MAX", help="random rescaling of a frame for each crop (1-1: none)")
    parser.add_argument("--photometric-weight", type=float, default=AdaptationSettings.photometric_weight,
                        help="a photometric term on the pixels the teacher leaves unlabelled (0 = off)")
    parser.add_argument("--average-teacher-decay", type=float, default=AdaptationSettings.average_teacher_decay,
                        help="label the teacher's unlabelled pixels with the network's moving average (this decay) "
                             "where its left and right views agree (0 = off)")
    parser.add_argument("--weight-average-decay", type=float, default=AdaptationSettings.weight_average_decay,
                        help="evaluate, keep and write the weights' moving average of this decay a step "
                             "(0 = the trained weights)")
    parser.add_argument("--restart", action="store_true", help="ignore a saved state and start afresh")
    parser.add_argument("--precision", default=None, choices=("auto", "fp32", "bf16", "fp16"),
                        help="training precision (default: the YAML's; auto = bf16 where the CPU has it natively)")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        return adapt(args)
    except AdaptError as error:
        print(f"stereonet_adapt: error: {error}", file=sys.stderr)
        return error.code


def adapt(args: argparse.Namespace) -> int:
    output = args.output.resolve()
    if not output.parent.is_dir():
        raise AdaptError(2, f"the output folder {output.parent} does not exist")
    if args.frames < 4:
        raise AdaptError(2, f"--frames {args.frames}: at least 4 are needed")
    params = _params(args)
    settings = _settings(args, params)  # bad options fail before any frame is read
    try:
        predictor = predictor_from_params(params)  # checks the variant and its weights as the node does
        source = load_checkpoint(resolve_weights(params["weights"], k=params["k"],
                                                 refinement_levels=params["refinement_levels"]),
                                 expected={"k": params["k"], "refinement_levels": params["refinement_levels"]})
    except (CheckpointError, ValueError) as error:
        raise AdaptError(2, str(error)) from error
    pairs, damage = read_pairs(args.input, params, predictor, limit=args.frames,
                               topics={"left_image": args.left_image, "right_image": args.right_image})
    device = resolve_device(params["device"])
    state_path = output.with_name(output.name + ".adapt_state.pt")
    try:
        adaptation = Adaptation(source.build_model(max_disparity=params["max_disparity"]), pairs, settings,
                                state_path=state_path, device=device)
    except AdaptationError as error:
        raise AdaptError(2, str(error)) from error
    print(f"stereonet_adapt: {source.config.variant_name} from {source.path}, {len(pairs)} pairs "
          f"({len(adaptation.training_indices)} to adapt on, {len(adaptation.held_indices)} held back), "
          f"{settings.minutes:g} min on {device} ({adaptation.dtype or 'fp32'})", file=sys.stderr)
    try:
        result = _run(adaptation, resume=not args.restart, progress=not args.no_progress)
    except AdaptationError as error:
        raise AdaptError(2, str(error)) from error
    metadata = {key: value for key, value in source.metadata.items() if key not in ("metrics", "package_version")}
    metadata["adaptation"] = {
        "source": str(args.input.resolve()), "started_from": str(source.path), "frames_used": len(pairs),
        "frames_adapted_on": [adaptation.names[i] for i in adaptation.training_indices],
        "frames_held_back": [adaptation.names[i] for i in adaptation.held_indices], "minutes": round(result.minutes, 2),
        "steps": result.steps, "best_step": result.best_step, "stopped": result.stopped, "device": str(device),
        "skipped_steps": result.skipped_steps, "restores": result.restores,
        "precision": str(adaptation.dtype or "fp32"), "before": result.before, "after": result.after,
        "teacher": TEACHER_DESCRIPTION, "damaged_input": damage}
    metadata["data"] = f"{metadata.get('data', '')}; adapted to {args.input.name} (no ground truth)".lstrip("; ")
    save_checkpoint(output, adaptation.model, metadata=metadata)
    _print_result(result, output)
    if result.stopped == "interrupted":
        return 130
    return 3 if damage else 0


def _settings(args, params: dict) -> AdaptationSettings:
    try:
        crop = tuple(int(v) for v in args.crop.split("x"))
    except ValueError:
        raise AdaptError(2, f"--crop {args.crop}: expected HxW") from None
    try:
        low, high = (float(v) for v in args.scale_range.split("-"))
    except ValueError:
        raise AdaptError(2, f"--scale-range {args.scale_range}: expected MIN-MAX, e.g. 0.8-1.25") from None
    if not 0 < low <= high:
        raise AdaptError(2, f"--scale-range {args.scale_range}: expected 0 < MIN <= MAX")
    return AdaptationSettings(minutes=args.minutes, max_steps=args.max_steps, seed=args.seed, lr=args.lr,
                              evaluate_every=args.evaluate_every, patience=args.patience,
                              precision=params["precision"], batch_size=args.batch_size, crop=crop,
                              scale_range=(low, high),
                              photometric_weight=args.photometric_weight,
                              average_teacher_decay=args.average_teacher_decay,
                              weight_average_decay=args.weight_average_decay)


def _params(args) -> dict:
    try:
        params = load_params_file(args.params_file)
    except ValueError as error:
        raise AdaptError(2, str(error)) from error
    params["compile"] = False  # the predictor only checks the weights and decodes frames here
    if args.precision:
        params["precision"] = args.precision
    return params


def read_pairs(path: pathlib.Path, params: dict, predictor, *, limit: int,
               topics: dict[str, str | None] | None = None) -> tuple[list, str | None]:
    """(name, left, right) pairs (RGB uint8) spread over the input, at most ``limit``; and the
    damage of a salvaged recording (None when whole)."""
    if not path.exists():
        raise AdaptError(1, f"{path} does not exist")
    if path.is_dir() and not _is_bag(path):
        files = list(read_sequence_pairs(path)) or list(read_frame_folders(path))
        if not files:
            raise AdaptError(1, f"{path}: no stereo pairs (expected a rosbag2 folder, left/ and right/ folders, or "
                                "one folder per frame with left.* and right.*)")
        chosen = [files[i] for i in _spread(len(files), limit)]
        try:
            return image_pairs_from_samples([found.load() for found in chosen]), None
        except ValueError as error:
            raise AdaptError(1, str(error)) from error
    return _bag_pairs(path, params, predictor, limit=limit, topics=topics or {})


def _is_bag(path: pathlib.Path) -> bool:
    return (path / "metadata.yaml").is_file() or any(path.glob("*.mcap")) or any(path.glob("*.db3"))


def _spread(count: int, limit: int) -> list[int]:
    """``limit`` indices of ``count`` spread evenly over it (all of them when there are fewer)."""
    if count <= limit:
        return list(range(count))
    return sorted({int(round(i * (count - 1) / (limit - 1))) for i in range(limit)})


def _bag_pairs(path: pathlib.Path, params: dict, predictor, *, limit: int,
               topics: dict[str, str | None]) -> tuple[list, str | None]:
    summary, pipeline, pairs = Summary(), StereoPipeline(predictor, input_bit_depth=params["input_bit_depth"]), []
    rectifier = Rectifier() if params["rectify"] else None  # raw recordings are rectified as the replay does
    try:
        with bag_reader(path) as reader:
            try:
                stereo = resolve_topics({c.topic: c.msgtype for c in reader.connections},
                                        infos_optional=not params["rectify"],
                                        image_name="image_raw" if params["rectify"] else "image_rect", **topics)
            except BagError as error:
                raise AdaptError(1, f"{path}: no stereo pair to adapt on: {error}") from error
            frames = BagFrames(reader, stereo, params, summary)
            wanted = set(_spread(frames.left_images, limit))
            try:
                for ordinal, frame in enumerate(frames):
                    if ordinal not in wanted:
                        continue
                    try:
                        prepared = pipeline.prepare(frame, rectifier=rectifier)
                    except FrameSkipped as skipped:
                        summary.note(summary.skipped, skipped.kind, str(skipped))
                        continue
                    pairs.append((f"stamp_{frame.stamp_ns}", *(rgb_view(view, prepared.color_order)
                                                                 for view in (prepared.left, prepared.right))))
            except Exception as error:
                raise AdaptError(1, f"reading {path} failed after {len(pairs)} pairs (corrupt or truncated bag?): "
                                    f"{type(error).__name__}: {error}") from error
            damage = getattr(reader, "damage", None)
    except BagError as error:
        raise AdaptError(1, str(error)) from error
    for kind, count in summary.skipped.items():
        print(f"stereonet_adapt: skipped {count} ({kind}), e.g. {summary.first_messages.get(kind, '')}",
              file=sys.stderr)
    if damage:
        print(f"stereonet_adapt: warning: the recording is damaged and was read up to the damage ({damage})",
              file=sys.stderr)
    if len(pairs) < 4:
        raise AdaptError(2, f"{path}: {len(pairs)} usable stereo pairs found on {stereo.left_image} and "
                            f"{stereo.right_image}; adaptation needs at least 4")
    return pairs, damage


def _run(adaptation: Adaptation, *, resume: bool, progress: bool):
    total = adaptation.settings.max_steps or None
    with tqdm.tqdm(total=total, unit="step", disable=True if not progress else None, leave=False) as bar:
        def on_progress(step: int, figures: dict | None) -> None:
            bar.update(step - bar.n)
            if figures:
                bar.set_postfix_str(f"held-back EPE vs teacher {figures['teacher_epe_px']:.2f} px")
        return adaptation.run(on_progress=on_progress, resume=resume)


def _print_result(result, output: pathlib.Path) -> None:
    print(f"stereonet_adapt: {result.steps} steps in {result.minutes:.1f} min ({result.stopped}); best at step "
          f"{result.best_step}; wrote {output}")
    print("held-back frames        before   after")
    for key, label in (("teacher_epe_px", "EPE vs teacher (px)"), ("teacher_bad2", "bad-2 vs teacher (%)"),
                       ("photometric_error", "photometric error")):
        print(f"  {label:21} {result.before[key]:7.2f} {result.after[key]:7.2f}")


if __name__ == "__main__":
    sys.exit(main())
