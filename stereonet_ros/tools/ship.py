"""`stereonet_ship_weights`: turn a training run's best.pt (or model.pt) into the package's default weights for
its variant, with the figures measured on the spot, so a shipped file always says how good it is.

It evaluates the run's checkpoint (fp32 reference) on the development scenes (``--data-root``,
default ../shared/data/stereo) beside SGBM and stereo_image_proc's block matcher, and on the
generator's fixed test split; writes ``stereonet_ros/weights/stereonet_<variant>.pt`` atomically
with those metrics, the training history (the stages of the checkpoint the run started from,
else of the file it replaces, with this run appended: its command, options, data, steps and
hardware) and a status line; copies the run's log.csv beside it; and appends a row to the
learning curve beside it (``<file>_curve.csv``: steps, CPU hours of the run, development EPE,
bad-2, D1 and each level's EPE). ``--json`` keeps the evaluations scene by scene.

Before it is measured, the file gets its confidence calibration (core/confidence.py): a monotone
map from the network's softmax mass to the probability of an error <= 2 px, fitted on labelled
training pairs (``--calibration-data``, default the pairs.csv of ../shared/data/train), so that the
figures and the node's confidence_threshold are in those units. ``--calibrate FILE`` fits and
measures only that, for a file already shipped, and rewrites it.

With ``--docs`` (default: the checkout's docs/ folder, where there is one), the reference pages
follow the shipped default: docs/node.md's confidence tables are rendered from the K = 3 multi
file's metrics, and docs/images/bedroom_chair_k3_multi.jpg is the demo's picture of the bundled
pair with it (left | StereoNet | SGBM | confidence, half size), the README's picture.

    stereonet_ship_weights --run runs/k3_multi --stage "real + synthetic mix" --hardware "2-core EPYC, fp32"
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import pathlib
import platform
import shutil
import sys
from collections.abc import Iterator

import torch

from stereonet_ros.core.checkpoint import (
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
    shipped_weights_path,
)
from stereonet_ros.core.confidence import DECIDED_METADATA_KEY, ConfidenceCalibration
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.data import readers
from stereonet_ros.data.readers import StereoSample
from stereonet_ros.training import calibration, evaluate
from stereonet_ros.training.train.options import INVOCATION_OPTIONS

# What the node's confidence_threshold buys, measured per file; calibrated: P(error <= 2 px)
CONFIDENCE_THRESHOLDS = (0.5, 0.7, 0.8, 0.9)
CHECKOUT_DOCS = pathlib.Path(__file__).resolve().parents[2] / "docs"
DEFAULT_VARIANT = {"k": 3, "refinement_levels": 3}  # the file whose figures and picture the docs show


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_ship_weights", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    target = parser.add_mutually_exclusive_group(required=True)
    target.add_argument("--run", type=pathlib.Path, help="training run folder (model.pt, log.csv)")
    target.add_argument("--calibrate", type=pathlib.Path, metavar="FILE",
                        help="only fit and measure the confidence calibration of this checkpoint, and rewrite it")
    parser.add_argument("--stage", help="what this run was, for the training history (with --run)")
    parser.add_argument("--checkpoint", choices=("best", "latest"), default="best",
                        help="with --run: best.pt (the best validation; default, model.pt where the run has none) "
                             "or model.pt (the latest weights)")
    parser.add_argument("--calibration-data", metavar="READER:FOLDER", default=None,
                        help="labelled pairs to fit the confidence calibration on (a reader of data/readers.py; "
                             "default pairs_csv:../shared/data/train)")
    parser.add_argument("--hardware", default=f"{platform.machine()} CPU", help="where it ran")
    parser.add_argument("--status", default="", help="one line on how far the file is from its targets")
    parser.add_argument("--data-root", type=pathlib.Path, help="development scenes (default: ../shared/data/stereo)")
    parser.add_argument("--synthetic-count", type=int, default=20, help="synthetic test scenes")
    parser.add_argument("--output", type=pathlib.Path, help="default: the shipped file of the run's variant")
    parser.add_argument("--json", type=pathlib.Path, help="also write both evaluations, scene by scene, here")
    parser.add_argument("--docs", type=pathlib.Path, default=None,
                        help="docs folder to bring up to date when the default (K = 3 multi) is shipped: node.md's "
                             "confidence tables and images/bedroom_chair_k3_multi.jpg (default: the checkout's docs/ "
                             "when the file goes to the package's weights, i.e. without --output)")
    parser.add_argument("--no-docs", action="store_true", help="leave the docs as they are")
    return parser


def default_calibration_data() -> str:
    candidates = [root.parent / "train" for root in evaluate.shared_root_candidates()]
    found = next((path for path in candidates if (path / "pairs.csv").is_file()), None)
    if found is None:
        raise ValueError(f"no training pairs to calibrate confidence on (looked for pairs.csv in "
                         f"{' and '.join(map(str, candidates))}); pass --calibration-data READER:FOLDER")
    return f"pairs_csv:{found}"


def _calibration_pairs(args) -> tuple[str, Iterator[StereoSample]]:
    """--calibration-data's name ("READER FOLDER") and its labelled pairs, loaded one by one."""
    reader, _, folder = (args.calibration_data or default_calibration_data()).partition(":")
    if reader not in readers.READERS or not folder:
        raise ValueError(f"--calibration-data {args.calibration_data}: expected READER:FOLDER with a reader of "
                         f"{', '.join(readers.READERS)}")
    return (f"{reader} {pathlib.Path(folder).name}",
            (found.load() for found in readers.READERS[reader](pathlib.Path(folder))))


def fit_confidence_calibration(checkpoint: Checkpoint, args) -> ConfidenceCalibration:
    """The calibration of ``checkpoint``'s raw confidence on the labelled pairs of --calibration-data."""
    name, pairs = _calibration_pairs(args)
    predictor = StereoPredictor(checkpoint.build_model(), device="cpu", precision="fp32", optimize=False)
    pixels = calibration.collect(predictor, pairs, raw=True)
    return calibration.fit(pixels, fitted_on=f"{name}: {pixels.error.size} pixels")


def fit_decided_calibration(checkpoint: Checkpoint, args) -> ConfidenceCalibration:
    """The second map of ``checkpoint`` (which carries its first): where the network decides under
    the default guide, its calibrated confidence against the served errors, on the same pairs."""
    name, pairs = _calibration_pairs(args)
    predictor = StereoPredictor(checkpoint.build_model(), device="cpu", precision="fp32", optimize=False,
                                metadata=checkpoint.metadata)
    pixels = calibration.collect_decided(predictor, pairs)
    return calibration.fit(pixels, fitted_on=f"{name}, where the network decides under the guide: "
                                             f"{pixels.error.size} pixels")


def with_calibration(checkpoint: Checkpoint, path: pathlib.Path, args) -> pathlib.Path:
    """``checkpoint`` with its fitted calibrations in its metadata (the network's, then the second
    map over the pixels it decides under the guide), written to ``path``."""
    metadata = {**checkpoint.metadata, **fit_confidence_calibration(checkpoint, args).to_metadata()}
    first = dataclasses.replace(checkpoint, metadata=metadata)
    decided = fit_decided_calibration(first, args)
    return save_checkpoint(path, checkpoint.build_model(),
                           metadata={**metadata, **decided.to_metadata(DECIDED_METADATA_KEY)})


def evaluate_development(model_path: pathlib.Path, args, *options: str) -> dict:
    """stereonet_eval of ``model_path`` on the development set (fp32 reference, the confidence
    thresholds and report) with ``options`` added; its JSON document."""
    return evaluate.evaluate(evaluate.build_parser().parse_args(
        ["--weights", str(model_path), "--device", "cpu", "--precision", "fp32", "--reference", "--data", "shared",
         "--confidence-thresholds", ",".join(map(str, CONFIDENCE_THRESHOLDS)), "--confidence-report", *options,
         *(["--data-root", str(args.data_root)] if args.data_root else [])]))


def confidence_metrics(shared_overall: dict) -> dict:
    report = shared_overall["confidence_report"]
    return {"confidence_thresholds": [{key: row[key] for key in ("threshold", "kept_fraction", "epe", "bad2")}
                                      for row in shared_overall["confidence_thresholds"]],
            "confidence_auroc_bad2": report["auroc"], "confidence_calibration_error": report["calibration_error"],
            "confidence_deciles": [{key: row[key] for key in ("low", "high", "mean_confidence", "bad_pct")}
                                   for row in report["deciles"]]}


def recalibrate(path: pathlib.Path, args) -> pathlib.Path:
    """--calibrate: fit, measure the thresholds and deciles on the development set, rewrite ``path``."""
    candidate = with_calibration(load_checkpoint(path), path.with_name(f".{path.name}.calibrating"), args)
    try:
        shared = evaluate_development(candidate, args, "--no-levels")["overall"]
        calibrated = load_checkpoint(candidate)
        metrics = {**calibrated.metadata.get("metrics", {}), **confidence_metrics(shared)}
        save_checkpoint(path, calibrated.build_model(), metadata={**calibrated.metadata, "metrics": metrics})
    finally:
        candidate.unlink(missing_ok=True)
    return path


def measure(model_path: pathlib.Path, args) -> tuple[dict, dict]:
    """The metrics a shipped file carries: development set (network, its levels, both baselines)
    and the synthetic test split; pixels and percent. Also returns both evaluations whole."""
    evaluations = {
        "shared": evaluate_development(model_path, args, "--baseline", "sgbm", "--baseline", "stereo_image_proc"),
        "synthetic": evaluate.evaluate(evaluate.build_parser().parse_args(
            ["--weights", str(model_path), "--device", "cpu", "--precision", "fp32", "--reference", "--data",
             "synthetic", "--count", str(args.synthetic_count), "--baseline", "sgbm", "--no-levels"]))}
    shared, synthetic = evaluations["shared"]["overall"], evaluations["synthetic"]["overall"]
    metrics = {"synthetic_test_epe_px": synthetic["stereonet"]["epe"],
               "synthetic_test_bad2_pct": synthetic["stereonet"]["bad2"],
               "sgbm_synthetic_test_epe_px": synthetic["sgbm"]["epe"],
               "subpixel_precision_px": shared["stereonet"]["subpixel"],
               "shared_real_level_epe_px": [level["epe"] for level in shared["levels"]],
               "shared_real_level_bad1_pct": [level["bad1"] for level in shared["levels"]],
               **confidence_metrics(shared)}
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
    if not args.stage:
        raise ValueError("--run needs --stage (what the run was, for the training history)")
    source = run_checkpoint(args.run, args.checkpoint)
    print(f"stereonet_ship_weights: shipping {source}", file=sys.stderr)
    run_model = with_calibration(load_checkpoint(source), source.with_name(source.stem + "_calibrated.pt"), args)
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


def run_checkpoint(run: pathlib.Path, which: str) -> pathlib.Path:
    """The run's file to ship: ``best`` = best.pt, the best validated weights (model.pt where the
    run has none: runs from before the trainer kept it), ``latest`` = model.pt."""
    best = run / "best.pt"
    return best if which == "best" and best.is_file() else run / "model.pt"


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
    return {key: value for key, value in saved.items() if key not in INVOCATION_OPTIONS}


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


def doc_tables(metrics: dict) -> dict[str, str]:
    """docs/node.md's confidence tables (marker name -> markdown) from a shipped file's metrics."""
    thresholds = ["| confidence_threshold | ground-truth pixels kept | EPE over them px | bad-2 over them % |",
                  "|---|---|---|---|",
                  f"| 0 (off) | 100.0 % | {metrics['shared_real_epe_px']:.2f} | "
                  f"{metrics['shared_real_bad2_pct']:.1f} |"]
    thresholds += [f"| {row['threshold']:g} | {row['kept_fraction'] * 100:.1f} % | {row['epe']:.2f} | "
                   f"{row['bad2']:.1f} |" for row in metrics["confidence_thresholds"]]
    deciles = ["| decile of confidence | confidence | mean confidence (claimed P) | observed within 2 px "
               "| bad-2 % |", "|---|---|---|---|---|"]
    deciles += [f"| {index} | {row['low']:.3f}-{row['high']:.3f} | {row['mean_confidence']:.3f} | "
                f"{1 - row['bad_pct'] / 100:.3f} | {row['bad_pct']:.1f} |"
                for index, row in enumerate(metrics["confidence_deciles"], start=1)]
    deciles.append(f"\nAUROC of confidence against bad-2: {metrics['confidence_auroc_bad2']:.3f}; calibration error "
                   f"(mean gap between claimed and observed, over the deciles): "
                   f"{metrics['confidence_calibration_error']:.3f}.")
    return {"confidence table": "\n".join(thresholds), "confidence deciles": "\n".join(deciles)}


def update_tables(page: pathlib.Path, metrics: dict) -> None:
    """Rewrite the blocks between ``<!-- NAME -->`` and ``<!-- /NAME -->`` of ``page`` from the metrics."""
    text = page.read_text()
    for name, table in doc_tables(metrics).items():
        start, end = f"<!-- {name} -->", f"<!-- /{name} -->"
        if start not in text or end not in text:
            raise ValueError(f"{page} has no '{start}' ... '{end}' block")
        head, rest = text.split(start, 1)
        text = f"{head}{start}\n{table}\n{end}{rest.split(end, 1)[1]}"
    page.write_text(text)


def update_docs(docs: pathlib.Path, shipped: pathlib.Path) -> list[pathlib.Path]:
    """The docs that follow the shipped default (``shipped``, when it is the K = 3 multi file):
    node.md's confidence tables and the README's picture. Returns what was written."""
    checkpoint = load_checkpoint(shipped)
    if {"k": checkpoint.config.k, "refinement_levels": checkpoint.config.refinement_levels} != DEFAULT_VARIANT:
        return []
    update_tables(docs / "node.md", checkpoint.metadata["metrics"])
    return [docs / "node.md", write_picture(shipped, docs / "images" / "bedroom_chair_k3_multi.jpg")]


def _follow_in_docs(args, shipped: pathlib.Path) -> None:
    docs = args.docs or (CHECKOUT_DOCS if args.output is None and args.calibrate is None and CHECKOUT_DOCS.is_dir()
                         else None)
    if args.no_docs or docs is None:
        return
    for written in update_docs(docs, shipped):
        print(f"stereonet_ship_weights: updated {written}", file=sys.stderr)


def write_picture(weights: pathlib.Path, path: pathlib.Path) -> pathlib.Path:
    """The demo's picture of the bundled pair with ``weights`` (fp32) and the default guide, at half
    size, as JPEG."""
    import cv2

    from stereonet_ros.data.sample import load_sample_pair
    from stereonet_ros.pipeline.parameters import SPECS
    from stereonet_ros.tools.visualize import picture_of
    sample = load_sample_pair()
    predictor = StereoPredictor.from_checkpoint(weights, device="cpu", precision="fp32")
    picture, _ = picture_of(predictor, sample.left, sample.right, guide=SPECS["guide"].default)  # the default
    picture = cv2.resize(picture, (picture.shape[1] // 2, picture.shape[0] // 2), interpolation=cv2.INTER_AREA)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), picture, [cv2.IMWRITE_JPEG_QUALITY, 90]):
        raise OSError(f"could not write {path}")
    return path


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.calibrate is not None:
            target = recalibrate(args.calibrate, args)
            metrics = load_checkpoint(target).metadata["metrics"]
            print(f"calibrated {target}: confidence AUROC against bad-2 {metrics['confidence_auroc_bad2']:.3f}, "
                  f"calibration error {metrics['confidence_calibration_error']:.3f} on the development set")
            _follow_in_docs(args, target)
            return 0
        target = ship(args)
        _follow_in_docs(args, target)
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
