"""The package's commands and optional dependencies, in one table each, and the one entry point
every console script goes through.

setup.py reads ``COMMANDS`` and ``EXTRAS`` from this file without importing the package (it runs
the file alone: standard library only here), so the console scripts, the ``ros2 run`` launchers
and the extras cannot drift from what the code imports. Each console script is
``stereonet_ros.tools.commands:<name>``; it imports the command's module and runs its ``main``.
A module of an extra that is not installed ends the command with the extra to install (exit 2)
instead of a traceback, whether it is imported with the module or later, while the command runs.
``test/integration/test_commands.py`` runs every command's ``--help`` with only the base
requirements importable, then with the extras ``NEEDS`` names, so an import that no requirement
declares cannot hide behind one that another package happens to pull in.
"""

from __future__ import annotations

import importlib
import sys

# name -> "module:function"
COMMANDS = {
    "stereonet_node": "stereonet_ros.ros.node:main",
    "stereonet_demo": "stereonet_ros.tools.demo:main",
    "stereonet_node_bench": "stereonet_ros.tools.node_bench:main",
    "stereonet_replay": "stereonet_ros.bag.replay:main",
    "stereonet_play": "stereonet_ros.ros.play:main",
    "stereonet_make_sample_bag": "stereonet_ros.bag.sample_bag:main",
    "stereonet_replay_bench": "stereonet_ros.tools.replay_bench:main",
    "stereonet_train": "stereonet_ros.training.train:main",
    "stereonet_eval": "stereonet_ros.training.evaluate:main",
    "stereonet_ship_weights": "stereonet_ros.training.ship:main",
    "stereonet_bench": "stereonet_ros.tools.bench:main",
    "stereonet_train_bench": "stereonet_ros.tools.train_bench:main",
    "stereonet_export": "stereonet_ros.tools.export:main",
    "stereonet_dds_bench": "stereonet_ros.tools.dds_bench:main",
    "stereonet_fake_camera": "stereonet_ros.ros.fake_camera:main",
    "stereonet_delivery_bench": "stereonet_ros.tools.delivery_bench:main",
    "stereonet_adapt": "stereonet_ros.tools.adapt:main",
    "stereonet_online_adapt_bench": "stereonet_ros.tools.online_adapt_bench:main",
    "stereonet_fleet": "stereonet_ros.fleet.fleet:main",
    "stereonet_fleet_bench": "stereonet_ros.tools.fleet_bench:main",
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

# command -> the extras its module needs to be imported at all (so that --help answers); what a
# command needs only for some of its work is named when that work starts.
NEEDS = {
    "stereonet_node": ("ros",),
    "stereonet_play": ("ros",),
    "stereonet_fake_camera": ("ros",),
    "stereonet_delivery_bench": ("ros",),
    "stereonet_online_adapt_bench": ("ros",),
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
    try:
        main = getattr(importlib.import_module(module_name), function)
        return main()
    except ModuleNotFoundError as error:
        missing = (error.name or "").split(".")[0]
        extra = extra_of(missing)
        if extra is None:
            raise
        requirements = ", ".join(EXTRAS[extra])
        print(f"{name}: needs the '{extra}' extra ({requirements}), which is not installed here (no module "
              f"{missing!r}).\n  Install it with: pip install 'stereonet_ros[{extra}]'  (from a source checkout: "
              f"pip install '.[{extra}]')", file=sys.stderr)
        return EXIT_MISSING_EXTRA


def __getattr__(name: str):
    """``commands.stereonet_node`` etc.: the console scripts' callables (entry points look them up
    by attribute)."""
    if name in COMMANDS:
        return lambda: run(name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
