"""`stereonet_eval`: the benchmarks' own metrics, per scene and overall, optionally next to SGBM.

Metrics over pixels with ground truth (finite, > 0):
  EPE: mean |d - d_gt| (px); EPE-noc: the same over non-occluded pixels, where a mask exists;
  bad-1/2/3: % of pixels with error > 1/2/3 px; D1 (KITTI): % with error > 3 px AND > 5 % of d_gt;
  subpixel precision (paper, section 4.2): mean error over the pixels matched correctly at
  integer level, i.e. with error < 1 px.
Overall figures are pixel-weighted over all scenes (every ground-truth pixel counts once).

--baseline sgbm runs OpenCV's StereoSGBM (what stereo_image_proc uses) on the same pairs in the
same run. Its invalid pixels are filled from the nearest valid pixel to the left (KITTI devkit
style) for the main figures; its EPE over its own valid pixels and its density are shown too.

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

import cv2
import numpy as np

from stereonet_ros.checkpoint import CheckpointError
from stereonet_ros.predictor import StereoPredictor

TEST_SEED = 20_000_000  # synthetic test split; training uses seed + index from 0, validation 10,000,000


@dataclasses.dataclass
class Accumulator:
    """Sums over pixels, so overall metrics weight every ground-truth pixel equally."""

    pixels: int = 0
    abs_error: float = 0.0
    noc_pixels: int = 0
    noc_error: float = 0.0
    bad: dict = dataclasses.field(default_factory=lambda: {1: 0, 2: 0, 3: 0})
    d1: int = 0
    subpixel_pixels: int = 0
    subpixel_error: float = 0.0

    def add(self, prediction: np.ndarray, target: np.ndarray, nonoccluded: np.ndarray | None = None) -> None:
        valid = np.isfinite(target) & (target > 0) & np.isfinite(prediction)
        error = np.abs(prediction[valid] - target[valid])
        self.pixels += int(valid.sum())
        self.abs_error += float(error.sum())
        for threshold in self.bad:
            self.bad[threshold] += int((error > threshold).sum())
        self.d1 += int(((error > 3) & (error > 0.05 * target[valid])).sum())
        correct = error < 1.0
        self.subpixel_pixels += int(correct.sum())
        self.subpixel_error += float(error[correct].sum())
        if nonoccluded is not None:
            noc = valid & nonoccluded
            self.noc_pixels += int(noc.sum())
            self.noc_error += float(np.abs(prediction[noc] - target[noc]).sum())

    def merge(self, other: "Accumulator") -> None:
        self.pixels += other.pixels
        self.abs_error += other.abs_error
        self.noc_pixels += other.noc_pixels
        self.noc_error += other.noc_error
        for threshold in self.bad:
            self.bad[threshold] += other.bad[threshold]
        self.d1 += other.d1
        self.subpixel_pixels += other.subpixel_pixels
        self.subpixel_error += other.subpixel_error

    def metrics(self) -> dict:
        pct = lambda count: 100.0 * count / self.pixels if self.pixels else float("nan")  # noqa: E731
        return {
            "epe": self.abs_error / self.pixels if self.pixels else float("nan"),
            "epe_noc": self.noc_error / self.noc_pixels if self.noc_pixels else None,
            "bad1": pct(self.bad[1]), "bad2": pct(self.bad[2]), "bad3": pct(self.bad[3]), "d1": pct(self.d1),
            "subpixel": self.subpixel_error / self.subpixel_pixels if self.subpixel_pixels else float("nan"),
            "pixels": self.pixels,
        }


def fill_from_left(disparity: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """KITTI devkit-style hole filling: each invalid pixel takes the nearest valid value to its left
    in the same row (rows starting invalid take the first valid value)."""
    filled = disparity.astype(np.float32).copy()
    height, width = filled.shape
    columns = np.where(valid, np.arange(width)[None, :], -1)
    last_valid = np.maximum.accumulate(columns, axis=1)
    rows = np.arange(height)[:, None]
    has_left = last_valid >= 0
    filled = np.where(has_left, filled[rows, np.maximum(last_valid, 0)], filled)
    first_valid = np.argmax(valid, axis=1)
    any_valid = valid.any(axis=1)
    leading = ~has_left & any_valid[:, None]
    filled[leading] = np.broadcast_to(filled[np.arange(height), first_valid][:, None], filled.shape)[leading]
    filled[~any_valid] = 0.0
    return filled


class SGBMBaseline:
    """OpenCV StereoSGBM with settings close to stereo_image_proc's SGBM defaults, scaled to the
    scene's disparity range. Returns (filled disparity, valid mask)."""

    def __init__(self, *, block_size: int = 5) -> None:
        self.block_size = block_size

    def __call__(self, left: np.ndarray, right: np.ndarray, max_disparity: float) -> tuple[np.ndarray, np.ndarray]:
        disparities = int(np.ceil(max(max_disparity, 16) / 16.0) * 16)
        channels = 1
        matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=disparities, blockSize=self.block_size,
                                        P1=8 * channels * self.block_size ** 2, P2=32 * channels * self.block_size ** 2,
                                        disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
        grey = [cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image for image in (left, right)]
        raw = matcher.compute(grey[0], grey[1]).astype(np.float32) / 16.0
        valid = raw > 0
        return fill_from_left(raw, valid), valid


def shared_root_candidates() -> list[pathlib.Path]:
    """Where ``--data shared`` looks: beside a source checkout (``<checkout>/../shared``), and
    beside the working directory, for an installed package run from the checkout or next to it."""
    relative = pathlib.Path("shared") / "data" / "stereo"
    places = [pathlib.Path(__file__).resolve().parents[2], pathlib.Path.cwd().parent, pathlib.Path.cwd()]
    return list(dict.fromkeys(place / relative for place in places))


def _samples(args):
    if args.data == "synthetic":
        from stereonet_ros.data.readers import StereoSample
        from stereonet_ros.data.synthetic import SceneConfig, generate_pair
        height, width = (int(v) for v in args.synthetic_size.split("x"))
        config = SceneConfig(height=height, width=width, max_disparity=args.synthetic_max_disparity)
        for index in range(args.count):
            pair = generate_pair(TEST_SEED + index, config)
            yield StereoSample(name=f"synthetic/{TEST_SEED + index}", left=pair.left, right=pair.right,
                               disparity=pair.disparity_left, nonoccluded=~pair.occlusion_left,
                               max_disparity=config.max_disparity)
        return
    from stereonet_ros.data import readers
    if args.data == "shared":
        candidates = [args.data_root] if args.data_root else shared_root_candidates()
        root = next((path for path in candidates if path.is_dir()), None)
        if root is None:
            raise SystemExit(f"shared benchmark folder not found at {' or '.join(map(str, candidates))}; "
                             f"pass --data-root")
        yield from readers.read_shared_benchmarks(root)
        return
    if args.data_root is None:
        raise SystemExit(f"--data {args.data} needs --data-root")
    yield from readers.READERS[args.data](args.data_root)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_eval", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", help="checkpoint to evaluate (default: the shipped K=3 multi)")
    parser.add_argument("--k", type=int, default=3)
    parser.add_argument("--refinement-levels", type=int, default=None)
    parser.add_argument("--data", default="shared", help="shared, synthetic, sceneflow, kitti2012, kitti2015, "
                                                         "middlebury2014, middlebury2003, folder")
    parser.add_argument("--data-root", type=pathlib.Path)
    parser.add_argument("--count", type=int, default=20, help="synthetic test scenes")
    parser.add_argument("--synthetic-size", default="256x512")
    parser.add_argument("--synthetic-max-disparity", type=float, default=160.0)
    parser.add_argument("--max-disparity", type=int, default=192, help="model search range D")
    parser.add_argument("--baseline", choices=("none", "sgbm"), default="none")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--precision", default="fp32", choices=("auto", "fp32", "fp16", "bf16"))
    parser.add_argument("--reference", action="store_true", help="the reference implementation (no fast path)")
    parser.add_argument("--compile", action="store_true", help="torch.compile the fast path")
    parser.add_argument("--json", type=pathlib.Path, help="also write the results as JSON here")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from stereonet_ros.checkpoint import resolve_weights
    levels = args.k if args.refinement_levels is None else args.refinement_levels
    try:
        weights = resolve_weights(args.weights or "", k=args.k, refinement_levels=levels)
        predictor = StereoPredictor.from_checkpoint(weights, max_disparity=args.max_disparity, device=args.device,
                                                    precision=args.precision, optimize=not args.reference,
                                                    compile_model=args.compile)
    except (CheckpointError, ValueError) as error:
        print(f"stereonet_eval: error: {error}", file=sys.stderr)
        return 2
    methods = {"stereonet": None}
    if args.baseline == "sgbm":
        methods["sgbm"] = SGBMBaseline()
    totals = {name: Accumulator() for name in methods}
    sgbm_valid_total = Accumulator()
    scenes, times, density = [], {name: [] for name in methods}, []
    for sample in _samples(args):
        row = {"scene": sample.name}
        search = sample.max_disparity or float(np.nanmax(sample.disparity)) * 1.1
        for name, method in methods.items():
            start = time.perf_counter()
            if method is None:
                prediction = predictor.predict(sample.left, sample.right).disparity
            else:
                prediction, valid = method(sample.left, sample.right, search)
            times[name].append(time.perf_counter() - start)
            scene = Accumulator()
            scene.add(prediction, sample.disparity, sample.nonoccluded)
            totals[name].merge(scene)
            row[name] = {**scene.metrics(), "ms": times[name][-1] * 1e3}
            if method is not None:
                own = Accumulator()
                own.add(np.where(valid, prediction, np.nan), sample.disparity)
                sgbm_valid_total.merge(own)
                density.append(float(valid.mean()))
                row[name]["density"] = density[-1]
                row[name]["epe_valid_only"] = own.metrics()["epe"]
        scenes.append(row)
        _print_row(row, methods)
    if not scenes:
        print("stereonet_eval: error: no scenes found", file=sys.stderr)
        return 1
    overall = {name: {**totals[name].metrics(), "ms_median": float(np.median(times[name]) * 1e3)} for name in methods}
    if "sgbm" in overall:
        overall["sgbm"]["density"] = float(np.mean(density))
        overall["sgbm"]["epe_valid_only"] = sgbm_valid_total.metrics()["epe"]
    _print_row({"scene": "OVERALL (pixel-weighted)", **overall}, methods)
    print(f"weights: {weights} ({predictor.config.variant_name}, {predictor.metadata.get('iterations', '?')} "
          f"iterations); {predictor.describe()}; model time per frame median "
          f"{overall['stereonet']['ms_median']:.0f} ms")
    if args.json:
        args.json.write_text(json.dumps({"weights": str(weights), "variant": predictor.config.variant_name,
                                         "data": args.data, "scenes": scenes, "overall": overall}, indent=2))
    return 0


def _print_row(row: dict, methods) -> None:
    for name in methods:
        m = row[name]
        noc = f"{m['epe_noc']:6.2f}" if m.get("epe_noc") is not None else "     -"
        extra = ""
        if "density" in m:
            extra = f" density {m['density'] * 100:5.1f}% EPE(valid) {m['epe_valid_only']:.2f}"
        print(f"{row['scene'][-48:]:48} {name:9} EPE {m['epe']:6.2f} noc {noc} bad1 {m['bad1']:5.1f} "
              f"bad2 {m['bad2']:5.1f} bad3 {m['bad3']:5.1f} D1 {m['d1']:5.1f} subpx {m['subpixel']:.3f}"
              f"{' ms %.0f' % m['ms'] if 'ms' in m else ''}{extra}")


if __name__ == "__main__":
    sys.exit(main())
