"""`stereonet_eval`: the benchmarks' own metrics (training/metrics.py), per scene and overall,
for the network's output and for each of its levels, optionally beside classical matchers.

Per-level figures: the coarse cost-volume disparity and each refinement level, bilinearly
upsampled to full size, from the reference network in fp32, so every run shows whether each
refinement level earns its keep (each should be better than the one before).

By default (--guide sgbm, the node's default) the first row, stereonet+sgbm, is what the node
serves (core/guide.py: the matcher's confident pixels guide the frame; a hint-aware checkpoint also
refines with them) and the row stereonet beside it is the network alone; --guide none measures the
network alone only. --guide-ways adds a row per way of docs/guide.md, from the same hints: fusion
(a: the network alone, the hints where they are), fill-min (a, in the matcher's holes the smaller
of the network's value and the hints filled from the left), occlusion-fill (the served rule before
issue 48's snap and band line: the network's own value where it decides),
no-network (the guide's matcher alone: its pixels, the occlusion fill, the other holes filled from
the left, core/matcher.py: matcher_fill), volume and volume+fusion (b: the guided cost volume,
Poggi et al. 2019, k = 10, c = 1 coarse px), and for a hint-aware checkpoint aware (c: its
refinements take the hints, nothing replaced) and aware+fusion; and the served output's error
budget by where each pixel came from (hinted: the matcher answered; network: the matcher silent,
the network decides; occlusion: the occlusion fill decides; band: the band line left of a row's
first hint decides, core/matcher.py: band_line): each class's share of the
ground-truth pixels, its EPE and bad-2, and its share of the served bad-2 pixels.
--confidence-report and --confidence-thresholds measure, guided, the served confidence too (what
the node's confidence_threshold acts on), over every pixel and where the network decides.

--baseline sgbm and/or stereo_image_proc (training/baselines.py) run in the same process on the
same pairs. Their invalid pixels are filled from the nearest valid pixel to the left (KITTI devkit
style) for the main figures; their EPE over their own valid pixels and their density are shown too.

Ground truth counts up to the model's search range D (--max-disparity): pixels beyond it are
outside what the network can answer and are left out for every method alike.

Data: --data shared (the development scenes of ../shared/data/stereo, the default when present),
synthetic (a fixed test split of the generator: seeds no training run uses), or any reader of
data/readers.py with --data-root.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import numpy as np
import torch

from stereonet_ros.core import fusion
from stereonet_ros.core.checkpoint import CheckpointError
from stereonet_ros.core.guide import Guide
from stereonet_ros.core.matcher import fill_from_left, fuse_with_hints, matcher_fill
from stereonet_ros.core.model import pad_to_multiple, upsample_disparity
from stereonet_ros.core.predictor import Prediction, StereoPredictor, image_to_tensor
from stereonet_ros.data import readers
from stereonet_ros.data.readers import StereoSample
from stereonet_ros.data.synthetic import SceneConfig, generate_pair
from stereonet_ros.training import calibration
from stereonet_ros.training.baselines import BASELINES
from stereonet_ros.training.metrics import Accumulator

GUIDED = "stereonet+sgbm"  # --guide sgbm's row: what the node serves
# The node's default guide (pipeline/parameters.py: SPECS["guide"], which this layer may not
# import; a test holds the two equal): with no flag the evaluator measures what the node serves.
NODE_GUIDE = "sgbm"
# The served output's pixel classes (Evaluation.budget): the matcher answered, the network alone
# decided, the occlusion fill decided, the band line decided.
BUDGET_CLASSES = ("hinted", "network", "occlusion", "band")
VOLUME_GUIDE = (10.0, 1.0)  # (k, c) of the guided cost volume: Guided Stereo Matching's demo values
TEST_SEED = 20_000_000  # synthetic test split; training uses seed + index from 0, validation 10,000,000


def shared_root_candidates() -> list[pathlib.Path]:
    """Where ``--data shared`` looks: beside a source checkout (``<checkout>/../shared``), and
    beside the working directory, for an installed package run from the checkout or next to it."""
    relative = pathlib.Path("shared") / "data" / "stereo"
    places = [pathlib.Path(__file__).resolve().parents[3], pathlib.Path.cwd().parent, pathlib.Path.cwd()]
    return list(dict.fromkeys(place / relative for place in places))


class EvaluationError(RuntimeError):
    """Data or weights that cannot be evaluated; main() turns it into exit status 2."""


def _samples(args):
    if args.data == "synthetic":
        height, width = (int(v) for v in args.synthetic_size.split("x"))
        config = SceneConfig(height=height, width=width, max_disparity=args.synthetic_max_disparity)
        for index in range(args.count):
            pair = generate_pair(TEST_SEED + index, config)
            yield StereoSample(name=f"synthetic/{TEST_SEED + index}", left=pair.left, right=pair.right,
                               disparity=pair.disparity_left, nonoccluded=~pair.occlusion_left,
                               max_disparity=config.max_disparity)
        return
    if args.data == "shared":
        candidates = [args.data_root] if args.data_root else shared_root_candidates()
        root = next((path for path in candidates if path.is_dir()), None)
        if root is None:
            raise EvaluationError(f"shared benchmark folder not found at {' or '.join(map(str, candidates))}; "
                                  f"pass --data-root")
        yield from (found.load() for found in readers.read_shared_benchmarks(root))
        return
    if args.data_root is None:
        raise EvaluationError(f"--data {args.data} needs --data-root")
    if args.data not in readers.READERS:
        raise EvaluationError(f"unknown --data {args.data}; known: shared, synthetic, {', '.join(readers.READERS)}")
    yield from (found.load() for found in readers.READERS[args.data](args.data_root))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_eval", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights",
                        help="checkpoint to evaluate (default: the shipped one of --k/--refinement-levels)")
    parser.add_argument("--k", type=int, default=None, help="variant (default 3; checked against --weights if given)")
    parser.add_argument("--refinement-levels", type=int, default=None, help="default: k")
    parser.add_argument("--data", default="shared", help="shared, synthetic, " + ", ".join(readers.READERS))
    parser.add_argument("--data-root", type=pathlib.Path)
    parser.add_argument("--count", type=int, default=20, help="synthetic test scenes")
    parser.add_argument("--synthetic-size", default="256x512")
    parser.add_argument("--synthetic-max-disparity", type=float, default=160.0)
    parser.add_argument("--max-disparity", type=int, default=192, help="model search range D")
    parser.add_argument("--baseline", action="append", choices=tuple(BASELINES) + ("none",), default=[],
                        help="a classical matcher to run beside the network (repeat for several)")
    parser.add_argument("--guide", choices=("none", "sgbm"), default=NODE_GUIDE,
                        help="sgbm (the node's default): first the served output, the network guided by the "
                             "matcher's confident pixels (row stereonet+sgbm), then the network alone; none: the "
                             "network alone only")
    parser.add_argument("--guide-ways", action="store_true",
                        help="with --guide sgbm: also a row per way of combining the two, the matcher with no "
                             "network among them, and the served output's error budget by pixel class "
                             "(docs/guide.md)")
    parser.add_argument("--input-scale", type=float, default=1.0,
                        help="run the network at this fraction of the resolution, as the node's input_scale does")
    parser.add_argument("--matcher-scale", type=float, default=0.0,
                        help="with the guide: the matcher runs on the images scaled by this (the node's "
                             "matcher_scale; 0, the default: the network's --input-scale)")
    parser.add_argument("--no-levels", action="store_true", help="skip the per-level figures (one forward pass less)")
    parser.add_argument("--confidence-thresholds", default="", metavar="T,T,...",
                        help="also the network's figures (and, guided, the served output's) over the pixels whose "
                             "confidence is at least T, with the fraction of ground-truth pixels kept (what the "
                             "node's confidence_threshold buys)")
    parser.add_argument("--confidence-report", action="store_true",
                        help="also how confidence relates to errors: bad-2 per decile of confidence, the mean "
                             "confidence there (calibrated: the claimed probability of an error <= 2 px), AUROC and "
                             "the calibration error; guided, also for the served confidence, over every pixel and "
                             "where the network decides")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--precision", default="fp32", choices=("auto", "fp32", "fp16", "bf16"))
    parser.add_argument("--reference", action="store_true", help="the reference implementation (no fast path)")
    parser.add_argument("--compile", action="store_true", help="torch.compile the fast path")
    parser.add_argument("--json", type=pathlib.Path, help="also write the results as JSON here")
    return parser


def guide_ways(predictor: StereoPredictor) -> tuple[str, ...]:
    """The ways --guide-ways measures for this checkpoint (its hint-aware rows only when it is)."""
    ways = ("fusion", "fill-min", "occlusion-fill", "no-network", "volume", "volume+fusion")
    return ways + (("aware", "aware+fusion") if predictor.hint_aware else ())


def load_predictor(args) -> StereoPredictor:
    k = args.k if args.k is not None or args.weights else 3
    levels = args.refinement_levels if args.refinement_levels is not None or args.weights else k
    return StereoPredictor.from_weights(args.weights or "", k=k, refinement_levels=levels,
                                        max_disparity=args.max_disparity, device=args.device,
                                        precision=args.precision, optimize=not args.reference,
                                        compile_model=args.compile)


@torch.inference_mode()
def level_disparities(predictor: StereoPredictor, left: np.ndarray, right: np.ndarray) -> list[np.ndarray]:
    """Every level's disparity (coarse first), bilinearly upsampled to the input size (H, W), in
    pixels, from the reference network in fp32 on the predictor's device."""
    model = predictor.model.float()
    height, width = left.shape[:2]
    factor = model.config.downsample_factor
    batch = torch.stack([image_to_tensor(left), image_to_tensor(right)]).to(predictor.device)
    batch = pad_to_multiple(batch, factor)
    levels = model(batch[:1], batch[1:])["disparities"]
    size = tuple(batch.shape[-2:])
    return [upsample_disparity(level.float(), size)[0, 0, :height, :width].cpu().numpy() for level in levels]


class Evaluation:
    """Accumulates per scene and overall metrics for the network, its levels and the baselines."""

    def __init__(self, predictor: StereoPredictor, baselines: list[str], *, levels: bool,
                 thresholds: tuple[float, ...] = (), input_scale: float = 1.0, confidence_report: bool = False,
                 guide: str = "none", guide_rows: bool = False, matcher_scale: float = 0.0) -> None:
        self.predictor, self.levels, self.input_scale = predictor, levels, input_scale
        self.confidence_pixels: list | None = [] if confidence_report else None
        self._pixel_rng = np.random.default_rng(0)
        self.kept = {threshold: Accumulator() for threshold in thresholds}
        self.guide = Guide(predictor, matcher_scale=matcher_scale) if guide == "sgbm" else None
        self._way_outputs: dict[str, tuple[str, np.ndarray]] = {}  # a way's network output, by its scene's name
        ways = guide_ways(predictor) if guide_rows and self.guide is not None else ()
        # the served output first, the network alone beside it (the ways start from its output)
        self.methods = {**({GUIDED: None} if self.guide is not None else {}), "stereonet": None,
                        **{f"sgbm:{way}": None for way in ways}, **{name: BASELINES[name]() for name in baselines}}
        # the served output's error by pixel class (with the ways: their hints are the served ones)
        self.budget = {name: Accumulator() for name in BUDGET_CLASSES} if ways else None
        # What the node's confidence_threshold does under the guide: the served confidence (the
        # hints', the occlusion fill's, the network's own where it decides) against the errors,
        # over every pixel and over those the network decides (issue 48 item 4)
        guided = self.guide is not None
        self.served_kept = {threshold: Accumulator() for threshold in thresholds} if guided else {}
        self.served_confidence: dict[str, list] | None = \
            {"served": [], "network-decided": []} if confidence_report and guided else None
        self.totals = {name: Accumulator() for name in self.methods}
        self.valid_only = {name: Accumulator() for name in baselines}
        self.level_totals: list[Accumulator] = []
        self.times: dict[str, list[float]] = {name: [] for name in self.methods}
        self.density: dict[str, list[float]] = {name: [] for name in baselines}
        self.scenes: list[dict] = []

    def add(self, sample: StereoSample) -> dict:
        row = {"scene": sample.name}
        search = sample.max_disparity or float(np.nanmax(sample.disparity)) * 1.1
        bound = self.predictor.config.max_disparity
        network = None  # the network's disparity of this scene, which the ways' rows start from
        served = None  # the served output of this scene (GUIDED), which the budget splits
        for name, method in self.methods.items():
            start = time.perf_counter()
            if name == GUIDED:  # ms: the frame as the node serves it, the matcher beside the network
                (output,) = self.guide.predict_batch([sample.left], [sample.right], input_scale=self.input_scale)
                prediction, valid, hints = output.disparity, None, None
                served, served_output = prediction, output
            elif name.startswith("sgbm:"):  # the ways: ms of the way's own work, the hints' excluded
                if hints is None:  # the served frame's hints (the same matcher, the same range)
                    hints = self.guide.hints(sample.left, sample.right, input_scale=self.input_scale)[0]
                    start = time.perf_counter()
                prediction, valid = self._way(name.partition(":")[2], sample, network, hints), None
            elif method is None:
                output = self.predictor.predict_batch([sample.left], [sample.right], input_scale=self.input_scale)[0]
                prediction, valid = output.disparity, None
                network = prediction
                if self.confidence_pixels is not None:
                    self.confidence_pixels.append(calibration.scene_pixels(output, sample, max_disparity=bound,
                                                                           rng=self._pixel_rng))
                for threshold, kept in self.kept.items():
                    kept.add(np.where(output.confidence >= threshold, prediction, np.nan), sample.disparity,
                             max_disparity=bound)
            else:
                prediction, valid = method(sample.left, sample.right, search)
            self.times[name].append(time.perf_counter() - start)
            scene = Accumulator()
            scene.add(prediction, sample.disparity, sample.nonoccluded, max_disparity=bound)
            self.totals[name].merge(scene)
            row[name] = {**scene.metrics(), "ms": self.times[name][-1] * 1e3}
            if valid is not None:
                own = Accumulator()
                own.add(np.where(valid, prediction, np.nan), sample.disparity, max_disparity=bound)
                self.valid_only[name].merge(own)
                self.density[name].append(float(valid.mean()))
                row[name].update(density=self.density[name][-1], epe_valid_only=own.metrics()["epe"])
        if self.budget is not None:
            row["budget"] = self._add_budget(sample, served, hints, bound)
        if self.served_kept or self.served_confidence is not None:
            if hints is None:
                hints = self.guide.hints(sample.left, sample.right, input_scale=self.input_scale)[0]
            self._add_served_confidence(sample, served_output, hints, bound)
        if self.levels:
            row["levels"] = self._add_levels(sample, bound)
        self.scenes.append(row)
        return row

    def _add_budget(self, sample: StereoSample, served: np.ndarray, hints: np.ndarray, bound: float) -> dict:
        """The scene's served output split by pixel class (BUDGET_CLASSES), each class's metrics;
        the classes partition the image, so their pixels and bad pixels sum to the served row's."""
        ready = fusion.prepare(torch.from_numpy(hints)[None])  # the served rule itself
        hinted, network, band = (mask[0].numpy() for mask in (ready.hinted, ready.decided(), ready.lined()))
        masks = {"hinted": hinted, "network": network, "occlusion": ~hinted & ~network & ~band, "band": band}
        metrics = {}
        for name, mask in masks.items():
            scene = Accumulator()
            scene.add(np.where(mask, served, np.nan), sample.disparity, max_disparity=bound)
            self.budget[name].merge(scene)
            metrics[name] = scene.metrics()
        return metrics

    def _add_served_confidence(self, sample: StereoSample, output: Prediction, hints: np.ndarray,
                               bound: float) -> None:
        for threshold, kept in self.served_kept.items():
            kept.add(np.where(output.confidence >= threshold, output.disparity, np.nan), sample.disparity,
                     max_disparity=bound)
        if self.served_confidence is None:
            return
        decided = fusion.network_decided(torch.from_numpy(hints)).numpy()
        own = Prediction(disparity=np.where(decided, output.disparity, np.nan), confidence=output.confidence)
        for name, prediction in (("served", output), ("network-decided", own)):
            self.served_confidence[name].append(calibration.scene_pixels(prediction, sample, max_disparity=bound,
                                                                         rng=self._pixel_rng))

    def budget_table(self) -> dict | None:
        """Per class of the served output: share of its ground-truth pixels (%), EPE (px), bad-2
        (% of the class) and share of the served bad-2 pixels (%), with the pixel counts."""
        if self.budget is None:
            return None
        pixels = sum(total.pixels for total in self.budget.values())
        bad = sum(total.bad[2] for total in self.budget.values())
        return {name: {**total.metrics(), "bad2_pixels": total.bad[2],
                       "share_pct": 100.0 * total.pixels / pixels if pixels else float("nan"),
                       "bad2_share_pct": 100.0 * total.bad[2] / bad if bad else float("nan")}
                for name, total in self.budget.items()}

    def _way(self, way: str, sample: StereoSample, network: np.ndarray, hints: np.ndarray) -> np.ndarray:
        """One way's disparity of the scene (see the module docstring)."""
        if way == "fusion":
            return fuse_with_hints(network, hints, occlusions=False, snap_px=None, band=False)
        if way == "occlusion-fill":  # the issue-43 served rule: the network's own value where it decides
            return fuse_with_hints(network, hints, snap_px=None, band=False)
        if way == "no-network":
            return matcher_fill(hints)
        if way == "fill-min":
            known = np.isfinite(hints)
            filled = fill_from_left(np.where(known, hints, 0).astype(np.float32), known)
            filled = np.where(known.any(axis=1, keepdims=True), filled, network)  # a row without hints: no fill
            return np.where(known, hints, np.minimum(network, filled)).astype(np.float32)
        base = way.removesuffix("+fusion")
        if self._way_outputs.get(base) is None or self._way_outputs[base][0] != sample.name:  # once per scene
            volume = VOLUME_GUIDE if base == "volume" else None
            self._way_outputs[base] = (sample.name, self.predictor.predict_batch(
                [sample.left], [sample.right], input_scale=self.input_scale, hints=[hints],
                volume_guide=volume)[0].disparity)
        output = self._way_outputs[base][1]
        if way.endswith("+fusion"):
            return fuse_with_hints(output, hints, occlusions=False, snap_px=None, band=False)
        return output

    def _add_levels(self, sample: StereoSample, bound: float) -> list[dict]:
        metrics = []
        for index, disparity in enumerate(level_disparities(self.predictor, sample.left, sample.right)):
            scene = Accumulator()
            scene.add(disparity, sample.disparity, max_disparity=bound)
            if index == len(self.level_totals):
                self.level_totals.append(Accumulator())
            self.level_totals[index].merge(scene)
            metrics.append(scene.metrics())
        return metrics

    def overall(self) -> dict:
        overall = {name: {**self.totals[name].metrics(), "ms_median": float(np.median(self.times[name]) * 1e3)}
                   for name in self.methods}
        for name in self.valid_only:
            overall[name].update(density=float(np.mean(self.density[name])),
                                 epe_valid_only=self.valid_only[name].metrics()["epe"])
        if self.level_totals:
            overall["levels"] = [total.metrics() for total in self.level_totals]
        if self.budget is not None:
            overall["budget"] = self.budget_table()
        for key, kept_by_threshold, whose in (("confidence_thresholds", self.kept, "stereonet"),
                                              ("served_confidence_thresholds", self.served_kept, GUIDED)):
            if kept_by_threshold:
                everything = self.totals[whose].pixels
                overall[key] = [{"threshold": threshold, **kept.metrics(),
                                 "kept_fraction": kept.pixels / everything if everything else 0.0}
                                for threshold, kept in kept_by_threshold.items()]
        if self.served_confidence:
            overall["served_confidence_report"] = {
                name: dataclasses.asdict(calibration.report(calibration.merge(scenes)))
                for name, scenes in self.served_confidence.items() if any(scene.error.size for scene in scenes)}
        if self.confidence_pixels:
            overall["confidence_report"] = dataclasses.asdict(calibration.report(calibration.merge(
                self.confidence_pixels)))
        return overall


def evaluate(args) -> dict:
    """The evaluation the arguments ask for, printed scene by scene; returns the JSON document.
    Raises EvaluationError, CheckpointError or ValueError for data or weights that cannot be used."""
    predictor = load_predictor(args)
    baselines = [name for name in dict.fromkeys(args.baseline) if name != "none"]
    thresholds = tuple(float(v) for v in args.confidence_thresholds.split(",") if v)
    if args.input_scale < 1.0 and not args.no_levels:
        raise EvaluationError("--input-scale below 1 goes with --no-levels (the levels are measured at full size)")
    evaluation = Evaluation(predictor, baselines, levels=not args.no_levels, thresholds=thresholds,
                            input_scale=args.input_scale, confidence_report=args.confidence_report, guide=args.guide,
                            guide_rows=args.guide_ways, matcher_scale=args.matcher_scale)
    for sample in _samples(args):
        _print_row(evaluation.add(sample), evaluation.methods)
    if not evaluation.scenes:
        raise EvaluationError("no scenes found")
    overall = evaluation.overall()
    _print_row({"scene": "OVERALL (pixel-weighted)", **overall}, evaluation.methods)
    for key, whose in (("confidence_thresholds", "stereonet"), ("served_confidence_thresholds", GUIDED)):
        for row in overall.get(key, []):
            print(f"{whose} confidence >= {row['threshold']:.2f}: keeps {row['kept_fraction'] * 100:5.1f}% of the "
                  f"ground-truth pixels; over them EPE {row['epe']:.2f} bad-2 {row['bad2']:.1f}% "
                  f"bad-1 {row['bad1']:.1f}%")
    if "confidence_report" in overall:
        print("the network alone (stereonet):")
        _print_confidence_report(overall["confidence_report"], calibrated=predictor.calibration is not None)
    for name, report in overall.get("served_confidence_report", {}).items():
        print(f"what the node serves ({GUIDED}), {'every pixel' if name == 'served' else 'where the network decides'}:")
        _print_confidence_report(report, calibrated=predictor.calibration is not None)
    if "budget" in overall:
        _print_budget(overall["budget"])
    print(f"weights: {predictor.metadata.get('path')} ({predictor.config.variant_name}, "
          f"{predictor.metadata.get('iterations', '?')} iterations); {predictor.describe()}; model time per frame "
          f"median {overall['stereonet']['ms_median']:.0f} ms")
    return {"weights": predictor.metadata.get("path"), "variant": predictor.config.variant_name, "data": args.data,
            "scenes": evaluation.scenes, "overall": overall}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        result = evaluate(args)
    except (EvaluationError, CheckpointError, ValueError) as error:
        print(f"stereonet_eval: error: {error}", file=sys.stderr)
        return 2
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


def _print_budget(budget: dict) -> None:
    names = {"hinted": "hinted (the matcher answered)", "network": "network (the matcher silent)",
             "occlusion": "occlusion fill", "band": "band line (left of the first hint)"}
    print(f"error budget of the served output ({GUIDED}), by where each pixel came from:")
    print(f"  {'class':32} {'share of pixels':>15} {'EPE':>6} {'bad-2':>7} {'share of the served bad-2':>26}")
    for name, m in budget.items():
        print(f"  {names[name]:32} {m['share_pct']:14.1f}% {m['epe']:6.2f} {m['bad2']:6.1f}% "
              f"{m['bad2_share_pct']:25.1f}%")


def _print_confidence_report(report: dict, *, calibrated: bool) -> None:
    kind = "calibrated: P(error <= 2 px)" if calibrated else "raw softmax mass, not calibrated"
    print(f"confidence ({kind}): AUROC against bad-2 {report['auroc']:.3f}, calibration error "
          f"{report['calibration_error']:.3f}")
    for index, row in enumerate(report["deciles"]):
        print(f"  decile {index + 1:2d}: confidence {row['low']:.4f}-{row['high']:.4f} "
              f"(mean {row['mean_confidence']:.3f})  within 2 px {row['within_px'] * 100:5.1f}%  "
              f"bad-2 {row['bad_pct']:5.1f}%")


def _print_row(row: dict, methods) -> None:
    for name in methods:
        m = row[name]
        noc = f"{m['epe_noc']:6.2f}" if m.get("epe_noc") is not None else "     -"
        extra = ""
        if "density" in m:
            extra = f" density {m['density'] * 100:5.1f}% EPE(valid) {m['epe_valid_only']:.2f}"
        timing = f" ms {m['ms']:.0f}" if "ms" in m else ""
        print(f"{row['scene'][-48:]:48} {name:17} EPE {m['epe']:6.2f} noc {noc} bad1 {m['bad1']:5.1f} "
              f"bad2 {m['bad2']:5.1f} bad3 {m['bad3']:5.1f} D1 {m['d1']:5.1f} subpx {m['subpixel']:.3f}"
              f"{timing}{extra}")
    if row.get("levels"):
        print(f"{'':48} {'levels (EPE/bad1)':17} " + "  ".join(
            f"{'coarse' if index == 0 else f'L{index}'} {m['epe']:.2f}/{m['bad1']:.0f}%"
            for index, m in enumerate(row["levels"])))


if __name__ == "__main__":
    sys.exit(main())
