"""`stereonet_replay_bench`: frames/s of `stereonet_replay` next to the model alone, same run.

For each size, writes a temporary bag of the bundled pair resized (raw mono8, mcap), replays it
with the given variant and reports the replay's frames/s and ms per frame next to the model-only
median measured in this process on the same frame: the gap is the bag I/O, decoding and
message building overhead.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import pathlib
import statistics
import sys
import tempfile
import time

import cv2

from stereonet_ros import replay
from stereonet_ros.checkpoint import save_checkpoint, shipped_weights_path
from stereonet_ros.make_sample_bag import write_bag
from stereonet_ros.model import build_stereonet
from stereonet_ros.predictor import StereoPredictor
from stereonet_ros.sample import load_sample_pair


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="stereonet_replay_bench", description=__doc__)
    parser.add_argument("--sizes", default="640x480,960x540")
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--k", type=int, default=3)
    parser.add_argument("--refinement-levels", type=int, default=3)
    parser.add_argument("--precision", default="auto")
    parser.add_argument("--no-compile", action="store_true")
    args = parser.parse_args(argv)
    workdir = pathlib.Path(tempfile.mkdtemp(prefix="stereonet_replay_bench_"))
    shipped = shipped_weights_path(k=args.k, refinement_levels=args.refinement_levels)
    weights = shipped if shipped.is_file() else save_checkpoint(
        workdir / "random.pt", build_stereonet(k=args.k, refinement_levels=args.refinement_levels))
    sample = load_sample_pair()
    rows = []
    for size in args.sizes.split(","):
        width, height = (int(v) for v in size.split("x"))
        folder = workdir / size
        folder.mkdir()
        for side, image in (("left", sample.left), ("right", sample.right)):
            cv2.imwrite(str(folder / f"s_{side}.png"), cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA))
        scale = width / sample.left.shape[1]
        calibration = {"fx": sample.fx * scale, "fy": sample.fx * scale, "cx_left": sample.cx_left * scale,
                       "cx_right": sample.cx_right * scale, "cy": sample.cy * scale, "baseline": sample.baseline}
        write_bag(folder / "in", [("s", folder / "s_left.png", folder / "s_right.png")], calibration,
                  frames=args.frames)
        predictor = StereoPredictor.from_checkpoint(weights, device="cpu", precision=args.precision,
                                                    compile_model=not args.no_compile)
        left = cv2.imread(str(folder / "s_left.png"), cv2.IMREAD_GRAYSCALE)
        right = cv2.imread(str(folder / "s_right.png"), cv2.IMREAD_GRAYSCALE)
        predictor.predict(left, right)
        model = []
        for _ in range(5):
            start = time.perf_counter()
            predictor.predict(left, right)
            model.append(time.perf_counter() - start)
        start = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            code = replay.main([str(folder / "in"), str(folder / "out"), "--weights", str(weights), "--device", "cpu",
                                "--precision", args.precision, "--no-progress"]
                               + (["--no-compile"] if args.no_compile else []))
        wall = time.perf_counter() - start
        if code != 0:
            print(f"replay failed at {size} (exit {code})", file=sys.stderr)
            return 1
        rows.append((size, statistics.median(model) * 1e3, args.frames / wall, wall / args.frames * 1e3))
    print(f"stereonet_replay_bench: K={args.k}, refinement_levels={args.refinement_levels}, {args.precision}"
          f"{'' if args.no_compile else ' compiled'}, "
          f"{args.frames} frames per size, weights {'shipped' if weights == shipped else 'random (timing only)'}")
    print(f"{'size':>9} | {'model-only ms':>13} | {'replay frames/s':>15} | {'replay ms/frame':>15} | overhead")
    for size, model_ms, fps, per_frame in rows:
        print(f"{size:>9} | {model_ms:13.0f} | {fps:15.2f} | {per_frame:15.0f} | {per_frame / model_ms - 1:+7.1%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
