"""`stereonet_ship_weights`: turn a training run's model.pt into the package's default weights for
its variant, with the figures measured on the spot, so a shipped file always says how good it is.

It evaluates the run's checkpoint (fp32 reference) on the development scenes (``--data-root``,
default ../shared/data/stereo) beside SGBM and stereo_image_proc's block matcher, and on the
generator's fixed test split; writes ``stereonet_ros/weights/stereonet_<variant>.pt`` atomically
with those metrics, the training history (the stages of the checkpoint the run started from,
else of the file it replaces, with this run appended: its command, options, data, steps and
hardware) and a status line; copies the run's log.csv beside it; and appends a row to the
learning curve beside it (``<file>_curve.csv``: steps, CPU hours of the run, development EPE,
bad-2, D1 and each level's EPE). ``--json`` keeps the evaluations scene by scene.

    stereonet_ship_weights --run runs/k3_multi --stage "real + synthetic mix" --hardware "2-core EPYC, fp32"
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import platform
import shutil
import sys

import torch

from stereonet_ros.core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint, shipped_weights_path
from stereonet_ros.training import evaluate, train

CONFIDENCE_THRESHOLDS = (0.2, 0.4, 0.6, 0.8)  # what the node's confidence_threshold buys, measured per file


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_ship_weights", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=pathlib.Path, required=True, help="training run folder (model.pt, log.csv)")
    parser.add_argument("--stage", required=True, help="what this run was, for the training history")
    parser.add_argument("--hardware", default=f"{platform.machine()} CPU", help="where it ran")
    parser.add_argument("--status", default="", help="one line on how far the file is from its targets")
    parser.add_argument("--data-root", type=pathlib.Path, help="development scenes (default: ../shared/data/stereo)")
    parser.add_argument("--synthetic-count", type=int, default=20, help="synthetic test scenes")
    parser.add_argument("--output", type=pathlib.Path, help="default: the shipped file of the run's variant")
    parser.add_argument("--json", type=pathlib.Path, help="also write both evaluations, scene by scene, here")
    return parser


def measure(model_path: pathlib.Path, args) -> tuple[dict, dict]:
    """The metrics a shipped file carries: development set (network, its levels, both baselines)
    and the synthetic test split; pixels and percent. Also returns both evaluations whole."""
    common = ["--weights", str(model_path), "--device", "cpu", "--precision", "fp32", "--reference"]
    evaluations = {
        "shared": evaluate.evaluate(evaluate.build_parser().parse_args(
            [*common, "--data", "shared", "--baseline", "sgbm", "--baseline", "stereo_image_proc",
             "--confidence-thresholds", ",".join(map(str, CONFIDENCE_THRESHOLDS)),
             *(["--data-root", str(args.data_root)] if args.data_root else [])])),
        "synthetic": evaluate.evaluate(evaluate.build_parser().parse_args(
            [*common, "--data", "synthetic", "--count", str(args.synthetic_count), "--baseline", "sgbm",
             "--no-levels"]))}
    shared, synthetic = evaluations["shared"]["overall"], evaluations["synthetic"]["overall"]
    metrics = {"synthetic_test_epe_px": synthetic["stereonet"]["epe"],
               "synthetic_test_bad2_pct": synthetic["stereonet"]["bad2"],
               "sgbm_synthetic_test_epe_px": synthetic["sgbm"]["epe"],
               "subpixel_precision_px": shared["stereonet"]["subpixel"],
               "shared_real_level_epe_px": [level["epe"] for level in shared["levels"]],
               "shared_real_level_bad1_pct": [level["bad1"] for level in shared["levels"]],
               "confidence_thresholds": [{key: row[key] for key in ("threshold", "kept_fraction", "epe", "bad2")}
                                         for row in shared["confidence_thresholds"]]}
    for method, prefix in (("stereonet", ""), ("sgbm", "sgbm_"), ("stereo_image_proc", "stereo_image_proc_")):
        figures = shared[method]
        metrics.update({f"{prefix}shared_real_epe_px": figures["epe"], f"{prefix}shared_real_bad2_pct": figures["bad2"],
                        f"{prefix}shared_real_d1_pct": figures["d1"]})
    return metrics, evaluations


def run_wall_hours(log_path: pathlib.Path) -> float:
    """Wall-clock hours of training in a run's log.csv (on a machine shared with other work): its
    ``minutes`` column restarts at each resume, so the last value of each stretch is added up."""
    total, last = 0.0, 0.0
    with open(log_path, newline="") as handle:
        for row in csv.DictReader(handle):
            minutes = float(row["minutes"])
            if minutes < last:
                total += last
            last = minutes
    return (total + last) / 60.0


def append_curve(curve: pathlib.Path, steps: int, hours: float, metrics: dict) -> None:
    new = not curve.is_file()
    with open(curve, "a", newline="") as handle:
        writer = csv.writer(handle)
        if new:
            writer.writerow(["steps", "run_wall_hours", "epe_px", "bad2_pct", "d1_pct", "level_epe_px"])
        writer.writerow([steps, f"{hours:.2f}", f"{metrics['shared_real_epe_px']:.3f}",
                         f"{metrics['shared_real_bad2_pct']:.2f}", f"{metrics['shared_real_d1_pct']:.2f}",
                         "/".join(f"{e:.3f}" for e in metrics["shared_real_level_epe_px"])])


def ship(args) -> pathlib.Path:
    run_model = args.run / "model.pt"
    checkpoint = load_checkpoint(run_model)
    config = checkpoint.config
    target = args.output or shipped_weights_path(k=config.k, refinement_levels=config.refinement_levels)
    options = _run_options(args.run)
    history = earlier_stages(options, target)
    metrics, evaluations = measure(run_model, args)
    if args.json:
        args.json.write_text(json.dumps(evaluations, indent=2))
    stage = {"stage": len(history) + 1, "name": args.stage, "variant": config.variant_name,
             "steps": checkpoint.metadata.get("iterations"), "command": checkpoint.metadata.get("training_command"),
             "data": checkpoint.metadata.get("data"), "hardware": args.hardware}
    if options:
        stage["options"] = options
    if history and (history[-1].get("name") == stage["name"]
                    or _without_resume(history[-1].get("command")) == _without_resume(stage["command"])):
        history[-1] = {**stage, "stage": history[-1]["stage"]}  # the same run, shipped again further on
    else:
        history.append(stage)
    metadata = {**checkpoint.metadata, "metrics": metrics, "training_history": history,
                "status": args.status or _status(metrics)}
    model = checkpoint.build_model()
    save_checkpoint(target, model, metadata=metadata)
    if (args.run / "log.csv").is_file():
        shutil.copyfile(args.run / "log.csv", target.with_name(target.stem + "_log.csv"))
        append_curve(target.with_name(target.stem + "_curve.csv"), stage["steps"], run_wall_hours(args.run / "log.csv"),
                     metrics)
    return target


def earlier_stages(options: dict | None, target: pathlib.Path) -> list[dict]:
    """The training history before this run: that of the checkpoint the run started from
    (``--init-from`` or ``--finetune``), so a variant fine-tuned from the default inherits the
    default's lineage rather than the older stages of the file it replaces; else (no source
    recorded, or the source is gone) that of the file it replaces."""
    options = options or {}
    source = options.get("init_from") or options.get("finetune")
    for candidate in ([pathlib.Path(source)] if source else []) + [target]:
        if candidate.is_file():
            return list(load_checkpoint(candidate).metadata.get("training_history") or [])
    return []


def _run_options(run: pathlib.Path) -> dict | None:
    """Every option the run trained with, from its train_state.pt (a resumed run's command names
    only what it changed; the trainer keeps the whole recipe in the state file)."""
    state_path = run / "train_state.pt"
    if not state_path.is_file():
        return None
    saved = torch.load(state_path, map_location="cpu", weights_only=True).get("args") or {}
    return {key: value for key, value in saved.items() if key not in train.INVOCATION_OPTIONS}


def _without_resume(command: str | None) -> str:
    """A training command without its --resume argument: a resumed run is the same run."""
    words = (command or "").split()
    return " ".join(w for i, w in enumerate(words) if w != "--resume" and (i == 0 or words[i - 1] != "--resume"))


def _status(metrics: dict) -> str:
    better = (metrics["shared_real_epe_px"] < metrics["sgbm_shared_real_epe_px"]
              and metrics["shared_real_bad2_pct"] < metrics["sgbm_shared_real_bad2_pct"])
    return ("better than SGBM on the development set in EPE and bad-2" if better else
            f"not yet better than SGBM on the development set (EPE {metrics['shared_real_epe_px']:.2f} vs "
            f"{metrics['sgbm_shared_real_epe_px']:.2f} px, bad-2 {metrics['shared_real_bad2_pct']:.1f} vs "
            f"{metrics['sgbm_shared_real_bad2_pct']:.1f} %)")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        target = ship(args)
    except (CheckpointError, evaluate.EvaluationError, ValueError, OSError) as error:
        print(f"stereonet_ship_weights: error: {error}", file=sys.stderr)
        return 2
    metrics = load_checkpoint(target).metadata["metrics"]
    print(f"shipped {target}: development EPE {metrics['shared_real_epe_px']:.2f} px, bad-2 "
          f"{metrics['shared_real_bad2_pct']:.1f} % (SGBM {metrics['sgbm_shared_real_epe_px']:.2f} px, "
          f"{metrics['sgbm_shared_real_bad2_pct']:.1f} %); levels "
          + " / ".join(f"{e:.2f}" for e in metrics["shared_real_level_epe_px"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
