"""`stereonet_make_sample_bag`: write a small rosbag2 of rectified stereo pairs + CameraInfo.

Sources: a folder of pairs and a calibration file (--pairs-dir, --calibration), or, by default,
the pairs bundled with the package (OAK-D Lite captures, MIT licence).

A folder of pairs holds NAME_left.png / NAME_right.png files, left/NAME.png and right/NAME.png
(or .jpg), or one folder per frame with left.jpg and right.jpg (or .png); pairs are taken in name
order. The calibration is JSON with fx, cx0 (left),
cx1 (right), cy, baseline_meters and optionally fy, width, height (the OAK-D "stereodemo" format).

Topics, under --namespace (default /stereo): left/image_rect and right/image_rect
(sensor_msgs/Image mono8/bgr8, or CompressedImage on .../compressed with --compress), and
left/camera_info, right/camera_info, one per frame, stamped like the images.
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
import sys

import cv2
import numpy as np

from stereonet_ros.bag.io import STORAGES, MessageFactory, bag_writer
from stereonet_ros.data.sample import SAMPLE_DIR, load_calibration
from stereonet_ros.pipeline.messages import INPUT_ENCODINGS, ImageFields

START_NS = 1_700_000_000_000_000_000  # a fixed, recognisable start stamp (2023-11-14T22:13:20Z)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_make_sample_bag", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("output_bag", type=pathlib.Path)
    parser.add_argument("--pairs-dir", type=pathlib.Path, help="folder of pairs (default: the bundled pairs)")
    parser.add_argument("--calibration", type=pathlib.Path, help="calibration JSON (default: beside the pairs)")
    parser.add_argument("--storage", choices=sorted(STORAGES), default="mcap")
    parser.add_argument("--compress", choices=("none", "png", "jpeg"), default="none",
                        help="write CompressedImage (.../compressed) instead of raw Image")
    parser.add_argument("--rate", type=float, default=10.0, help="frame rate of the stamps, Hz")
    parser.add_argument("--frames", type=int, default=0, help="frames to write (default: one per pair; more "
                                                              "cycles through the pairs)")
    parser.add_argument("--namespace", default="/stereo")
    parser.add_argument("--colour", action="store_true", help="write bgr8 instead of mono8")
    parser.add_argument("--overwrite", action="store_true")
    return parser


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def find_pairs(folder: pathlib.Path) -> list[tuple[str, pathlib.Path, pathlib.Path]]:
    """(name, left, right) in name order, from NAME_left.png / NAME_right.png files, left/ and
    right/ folders with matching names, or one folder per frame holding left.* and right.*
    (DrivingStereo's layout in ../shared/data/adapt)."""
    pairs = [(p.name[: -len("_left.png")], p, p.with_name(p.name.replace("_left.png", "_right.png")))
             for p in sorted(folder.glob("*_left.png"))]
    if not pairs and (folder / "left").is_dir():
        pairs = [(p.stem, p, folder / "right" / p.name) for p in sorted((folder / "left").iterdir())
                 if p.suffix.lower() in IMAGE_SUFFIXES]
    if not pairs:
        for frame in sorted(p for p in folder.iterdir() if p.is_dir()):
            left = next((frame / f"left{suffix}" for suffix in IMAGE_SUFFIXES if (frame / f"left{suffix}").is_file()),
                        None)
            if left is not None:
                pairs.append((frame.name, left, left.with_name("right" + left.suffix)))
    missing = [str(right) for _, _, right in pairs if not right.is_file()]
    if missing:
        raise ValueError(f"right images missing for: {', '.join(missing)}")
    if not pairs:
        raise ValueError(f"no pairs in {folder} (expected NAME_left.png/NAME_right.png, left/ and right/ folders, or "
                         "one folder per frame with left.* and right.*)")
    return pairs


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    folder = args.pairs_dir or SAMPLE_DIR
    calibration_path = args.calibration or next(iter(sorted(folder.glob("*calibration*.json"))), None)
    try:
        if calibration_path is None:
            raise ValueError(f"no calibration JSON in {folder}; pass --calibration")
        pairs = find_pairs(folder)
        calibration = load_calibration(calibration_path)
    except ValueError as error:
        print(f"stereonet_make_sample_bag: error: {error}", file=sys.stderr)
        return 2
    if args.output_bag.exists():
        if not args.overwrite:
            print(f"stereonet_make_sample_bag: error: {args.output_bag} exists (--overwrite)", file=sys.stderr)
            return 2
        shutil.rmtree(args.output_bag)
    count = write_bag(args.output_bag, pairs, calibration, storage=args.storage, compress=args.compress,
                      rate=args.rate, frames=args.frames or len(pairs), namespace=args.namespace.rstrip("/"),
                      colour=args.colour)
    size = sum(f.stat().st_size for f in args.output_bag.rglob("*") if f.is_file())
    print(f"wrote {args.output_bag}: {count} stereo frames from {len(pairs)} pairs in {folder}, "
          f"{args.storage}, {'raw' if args.compress == 'none' else args.compress}, {size / 1e6:.2f} MB")
    return 0


def write_bag(path: pathlib.Path, pairs, calibration: dict, *, storage: str = "mcap", compress: str = "none",
              rate: float = 10.0, frames: int, namespace: str = "/stereo", colour: bool = False,
              with_info: bool = True) -> int:
    factory = MessageFactory()
    with bag_writer(path, storage) as writer:
        _write_pairs(writer, factory, pairs, calibration, compress=compress, rate=rate, frames=frames,
                     namespace=namespace, colour=colour, with_info=with_info)
    return frames


def _write_pairs(writer, factory: MessageFactory, pairs, calibration: dict, *, compress: str, rate: float, frames: int,
                 namespace: str, colour: bool, with_info: bool) -> None:
    image_type = "sensor_msgs/msg/CompressedImage" if compress != "none" else "sensor_msgs/msg/Image"
    suffix = "/compressed" if compress != "none" else ""
    connections = {}
    for side in ("left", "right"):
        connections[f"{side}_image"] = writer.add_connection(f"{namespace}/{side}/image_rect{suffix}", image_type,
                                                             typestore=factory.typestore)
        if with_info:
            connections[f"{side}_info"] = writer.add_connection(f"{namespace}/{side}/camera_info",
                                                                "sensor_msgs/msg/CameraInfo",
                                                                typestore=factory.typestore)
    images = {}
    for index in range(frames):
        name, left_path, right_path = pairs[index % len(pairs)]
        if name not in images:
            images[name] = [_read(p, colour) for p in (left_path, right_path)]
        stamp = START_NS + int(index * 1e9 / rate)
        for side, image in zip(("left", "right"), images[name]):
            header = factory.header(stamp, "stereo_left_optical")
            height, width = image.shape[:2]
            if compress == "none":
                encoding = "bgr8" if image.ndim == 3 else "mono8"
                channels = INPUT_ENCODINGS[encoding][1]
                msg = factory.image(header, ImageFields(height=height, width=width, encoding=encoding,
                                                        is_bigendian=0, step=width * channels,
                                                        data=np.ascontiguousarray(image).tobytes()))
            else:
                ok, encoded = cv2.imencode(".png" if compress == "png" else ".jpg", image)
                if not ok:
                    raise RuntimeError(f"could not encode {name} as {compress}")
                encoding = "bgr8" if image.ndim == 3 else "mono8"
                form = f"{encoding}; {compress} compressed {encoding}"
                msg = factory.compressed_image(header, encoded.tobytes(), form)
            writer.write(connections[f"{side}_image"], stamp, factory.serialize(msg))
            if with_info:
                tx = 0.0 if side == "left" else -calibration["fx"] * calibration["baseline"]
                info = factory.camera_info(header, width=width, height=height, fx=calibration["fx"],
                                           fy=calibration["fy"], cx=calibration[f"cx_{side}"],
                                           cy=calibration["cy"], tx=tx)
                writer.write(connections[f"{side}_info"], stamp, factory.serialize(info))


def _read(path: pathlib.Path, colour: bool) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR if colour else cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ValueError(f"cannot read image {path}")
    return image


if __name__ == "__main__":
    sys.exit(main())
