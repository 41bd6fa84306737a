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
import sys
import tempfile
import time

import cv2

from stereonet_ros.bag import replay
from stereonet_ros.bag.sample_bag import write_bag
from stereonet_ros.core.checkpoint import shipped_or_random_weights
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.tools.common import model_only_ms, scaled_sample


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
    weights, trained = shipped_or_random_weights(k=args.k, refinement_levels=args.refinement_levels, folder=workdir)
    rows = []
    for size in args.sizes.split(","):
        width, height = (int(v) for v in size.split("x"))
        row = _bench_size(args, weights, workdir / size, width, height)
        if row is None:
            print(f"replay failed at {size}", file=sys.stderr)
            return 1
        rows.append((size, *row))
    print(f"stereonet_replay_bench: K={args.k}, refinement_levels={args.refinement_levels}, {args.precision}"
          f"{'' if args.no_compile else ' compiled'}, "
          f"{args.frames} frames per size, weights {'shipped' if trained else 'random (timing only)'}")
    print(f"{'size':>9} | {'model-only ms':>13} | {'replay frames/s':>15} | {'replay ms/frame':>15} | overhead")
    for size, model_ms, fps, per_frame in rows:
        print(f"{size:>9} | {model_ms:13.0f} | {fps:15.2f} | {per_frame:15.0f} | {per_frame / model_ms - 1:+7.1%}")
    return 0


def _bench_size(args, weights, folder: pathlib.Path, width: int, height: int) -> tuple[float, float, float] | None:
    """(model-only ms, replay frames/s, replay ms/frame) for a bag of the pair at this size."""
    folder.mkdir()
    left, right, calibration = scaled_sample(width, height)
    for side, image in (("left", left), ("right", right)):
        cv2.imwrite(str(folder / f"s_{side}.png"), image)
    write_bag(folder / "in", [("s", folder / "s_left.png", folder / "s_right.png")], calibration, frames=args.frames)
    predictor = StereoPredictor.from_checkpoint(weights, device="cpu", precision=args.precision,
                                                compile_model=not args.no_compile)
    model_ms = model_only_ms(predictor, left, right)
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        code = replay.main([str(folder / "in"), str(folder / "out"), "--weights", str(weights), "--device", "cpu",
                            "--precision", args.precision, "--no-progress",
                            *(["--no-compile"] if args.no_compile else [])])
    wall = time.perf_counter() - start
    return None if code != 0 else (model_ms, args.frames / wall, wall / args.frames * 1e3)


if __name__ == "__main__":
    sys.exit(main())
