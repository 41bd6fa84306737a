"""The package's commands and optional dependencies, in one table each, and the one entry point
every console script goes through.

setup.py reads ``COMMANDS`` and ``EXTRAS`` from this file without importing the package (it runs
the file alone: standard library only here), so the console scripts, the ``ros2 run`` launchers
and the extras cannot drift from what the code imports. Each console script is
``stereonet_ros.tools.commands:<name>``; it imports the command's module and runs its ``main``.
The benchmarks are one command with a subcommand each, ``stereonet_bench <what>`` (``BENCHES``;
tools/bench/ dispatches, importing only the chosen one's module). A module of an extra that is
not installed ends the command with the extra to install (exit 2) instead of a traceback, whether
it is imported with the module or later, while the command runs; so does a package that no
requirement declares, which a trial needs (``UNDECLARED``). ``test/integration/test_commands.py``
runs every command's and every ``stereonet_bench <what>``'s ``--help`` with only the base
requirements importable, then with the extras ``NEEDS`` names, so an import that no requirement
declares cannot hide behind one that another package happens to pull in.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys

# name -> "module:function"
COMMANDS = {
    "stereonet_node": "stereonet_ros.ros.node:main",
    "stereonet_demo": "stereonet_ros.tools.demo:main",
    "stereonet_replay": "stereonet_ros.bag.replay:main",
    "stereonet_play": "stereonet_ros.ros.play:main",
    "stereonet_make_sample_bag": "stereonet_ros.bag.sample_bag:main",
    "stereonet_train": "stereonet_ros.training.train.main:main",
    "stereonet_eval": "stereonet_ros.training.evaluate:main",
    "stereonet_ship_weights": "stereonet_ros.tools.ship:main",
    "stereonet_bench": "stereonet_ros.tools.bench:main",
    "stereonet_export": "stereonet_ros.tools.export:main",
    "stereonet_fake_camera": "stereonet_ros.ros.fake_camera:main",
    "stereonet_adapt": "stereonet_ros.tools.adapt:main",
    "stereonet_fleet": "stereonet_ros.fleet.fleet:main",
}

# stereonet_bench <what> -> (its module: build_parser() and run(args); what its work needs (extras,
# or UNDECLARED modules), checked once its arguments are parsed, so that its --help answers without
# them; its line in `stereonet_bench --help`).
BENCHES = {
    "model": ("stereonet_ros.tools.bench.model", (),
              "model-only latency of every variant and option, next to OpenCV SGBM in the same run"),
    "node": ("stereonet_ros.tools.bench.node", ("ros",),
             "the node end to end over loopback DDS (frames/s, latency), next to the model alone"),
    "guide": ("stereonet_ros.tools.bench.guide", (),
              "the guided frame's stages (matcher, network, fusion) per input_scale and matcher_scale, next to "
              "plain SGBM"),
    "replay": ("stereonet_ros.tools.bench.replay", (),
               "frames/s of stereonet_replay next to the model alone; --breakdown: the frame's stages"),
    "train": ("stereonet_ros.tools.bench.train", (), "the trainer's step speed for each option, in one process"),
    "delivery": ("stereonet_ros.tools.bench.delivery", ("ros",),
                 "how many of a camera driver's pairs reach stereonet_node, per QoS and Fast DDS setting"),
    "dds": ("stereonet_ros.tools.bench.dds", ("ros",),
            "large best-effort images between two processes: Fast DDS defaults against the shipped profile"),
    "online-adapt": ("stereonet_ros.tools.bench.online_adapt", ("ros",),
                     "the node adapting to a camera while it serves, measured"),
    "fleet": ("stereonet_ros.tools.bench.fleet", ("fleet",),
              "bags per minute of stereonet_fleet against stereonet_replay one bag after the other"),
    "int8": ("stereonet_ros.tools.bench.int8", ("torchao",),
             "the int8 CPU trial (PT2E, torchao's X86InductorQuantizer) against fp32 + compile: not shipped"),
}

# extra -> {requirement (setup.py's extras_require): top-level modules it provides}. Unpinned:
# requirements.txt pins what we test.
EXTRAS = {
    "ros": {"ros-jazzy-rclpy[fastrtps]": ("rclpy", "rcl_interfaces", "builtin_interfaces"),
            "ros-jazzy-sensor-msgs": ("sensor_msgs",), "ros-jazzy-stereo-msgs": ("stereo_msgs",),
            "ros-jazzy-std-msgs": ("std_msgs",), "ros-jazzy-diagnostic-msgs": ("diagnostic_msgs",),
            "ros-jazzy-ament-index-python": ("ament_index_python",)},
    # the generator's natural-image textures (bundled images); the confidence calibration's isotonic fit
    "train": {"scikit-image": ("skimage",), "scipy": ("scipy",)},
    "export": {"onnx": ("onnx",), "onnxruntime": ("onnxruntime",)},
    "fleet": {"ray>=2.40": ("ray",)},  # stereonet_fleet: many bags on a Ray cluster
}

# top-level module -> the requirement to install it: what a trial needs that neither the base
# requirements nor an extra declare (the package does not depend on it).
UNDECLARED = {"torchao": "torchao==0.18.0"}  # stereonet_bench int8 (the torchao release for torch 2.13)

# command line -> the extras its module needs to be imported at all (so that --help answers); what a
# command needs only for some of its work is named when that work starts.
NEEDS = {
    "stereonet_node": ("ros",),
    "stereonet_play": ("ros",),
    "stereonet_fake_camera": ("ros",),
    "stereonet_bench delivery": ("ros",),
    "stereonet_bench online-adapt": ("ros",),
}

EXIT_MISSING_EXTRA = 2


def extra_of(module: str) -> str | None:
    """The extra that provides top-level ``module`` ('skimage' -> 'train'), None for any other."""
    for extra, requirements in EXTRAS.items():
        if any(module in modules for modules in requirements.values()):
            return extra
    return None


def run(name: str) -> int:
    """Import command ``name``'s module and run its main() on sys.argv; a missing optional
    module is reported with its extra (exit 2), any other import error propagates."""
    module_name, function = COMMANDS[name].split(":")
    return guarded(name, lambda: getattr(importlib.import_module(module_name), function)())


def guarded(label: str, work) -> int:
    """``work()``'s exit status, or EXIT_MISSING_EXTRA with what to install printed (``label``
    first) where it stops on a module of an extra or of UNDECLARED; any other import error
    propagates."""
    try:
        return work()
    except ModuleNotFoundError as error:
        message = missing_message(label, (error.name or "").split(".")[0])
        if message is None:
            raise
        print(message, file=sys.stderr)
        return EXIT_MISSING_EXTRA


def missing_message(label: str, missing: str) -> str | None:
    """What to install for top-level module ``missing``, None where no extra or UNDECLARED entry
    provides it (a bug, not a missing option)."""
    extra = extra_of(missing)
    if extra is not None:
        requirements = ", ".join(EXTRAS[extra])
        return (f"{label}: needs the '{extra}' extra ({requirements}), which is not installed here (no module "
                f"{missing!r}).\n  Install it with: pip install 'stereonet_ros[{extra}]'  (from a source checkout: "
                f"pip install '.[{extra}]')")
    if missing in UNDECLARED:
        return (f"{label}: needs {UNDECLARED[missing]}, which is not installed here (no module {missing!r}) and which "
                f"stereonet_ros does not depend on.\n  Install it with: pip install {UNDECLARED[missing]}")
    return None


def require(needs: tuple[str, ...]) -> None:
    """Raise ModuleNotFoundError (for guarded() to report) unless every module of each extra or
    UNDECLARED module in ``needs`` can be imported; imports nothing."""
    for need in needs:
        for module in (m for modules in EXTRAS[need].values() for m in modules) if need in EXTRAS else (need,):
            if importlib.util.find_spec(module) is None:
                raise ModuleNotFoundError(f"No module named {module!r}", name=module)


def __getattr__(name: str):
    """``commands.stereonet_node`` etc.: the console scripts' callables (entry points look them up
    by attribute)."""
    if name in COMMANDS:
        return lambda: run(name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
