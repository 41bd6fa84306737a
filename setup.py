"""ament_python package: colcon builds it with setup.cfg's script_dir; pip installs it as a wheel."""

import pathlib

from setuptools import find_packages, setup

PACKAGE = "stereonet_ros"
HERE = pathlib.Path(__file__).resolve().parent

# name = module:function. Every tool of the package; each is also reachable by `ros2 run`.
CONSOLE_SCRIPTS = {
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
    "stereonet_export": "stereonet_ros.tools.export:main",
    "stereonet_dds_bench": "stereonet_ros.tools.dds_bench:main",
    "stereonet_fake_camera": "stereonet_ros.ros.fake_camera:main",
    "stereonet_delivery_bench": "stereonet_ros.tools.delivery_bench:main",
    "stereonet_adapt": "stereonet_ros.tools.adapt:main",
    "stereonet_fleet": "stereonet_ros.fleet.fleet:main",
    "stereonet_fleet_bench": "stereonet_ros.tools.fleet_bench:main",
}


def ros2_run_launchers() -> list[str]:
    """Small shell launchers installed as data into <prefix>/lib/stereonet_ros/.

    `ros2 run` looks for executables there; pip ignores setup.cfg's install_scripts and puts
    console scripts in <prefix>/bin, so each launcher execs its twin in bin/. Under colcon
    (`setup.py install`), setuptools runs install_scripts after install_data, so the real console
    script overwrites the launcher and nothing indirect is left.
    """
    folder = HERE / "build" / "ros2_run_launchers"
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in CONSOLE_SCRIPTS:
        path = folder / name
        path.write_text(
            "#!/bin/sh\n"
            "# Launcher for `ros2 run " + PACKAGE + " " + name + "` after a pip install (see setup.py).\n"
            'exec "$(dirname "$0")/../../bin/' + name + '" "$@"\n')
        path.chmod(0o755)
        paths.append(str(path.relative_to(HERE)))
    return paths


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={PACKAGE: ["weights/*.pt", "weights/*.md", "weights/*.csv", "sample_data/*.png", "sample_data/*.json",
                            "sample_data/*.txt", "sample_data/sample_bag/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", [str(p.relative_to(HERE)) for p in sorted((HERE / "config").glob("*"))]),
        ("lib/" + PACKAGE, ros2_run_launchers()),
    ],
    python_requires=">=3.10",
    # Unpinned on purpose: requirements.txt pins the versions we test; a ROS user's apt-installed
    # rclpy and messages satisfy the "ros" extra's role without pip.
    install_requires=["numpy", "torch>=2.2", "opencv-python-headless", "pyyaml", "rosbags", "tqdm", "mcap"],
    extras_require={
        "ros": ["ros-jazzy-rclpy[fastrtps]", "ros-jazzy-sensor-msgs", "ros-jazzy-stereo-msgs",
                "ros-jazzy-std-msgs", "ros-jazzy-diagnostic-msgs", "ros-jazzy-ament-index-python"],
        "train": ["scikit-image"],  # natural-image textures for the synthetic generator (bundled images)
        "export": ["onnx", "onnxruntime"],
        "fleet": ["ray>=2.40"],  # stereonet_fleet: many bags on a Ray cluster
        "test": ["pytest", "pytest-timeout", "hypothesis", "ruff"],
    },
    zip_safe=False,
    maintainer="stereonet_ros maintainers",
    maintainer_email="maintainers@stereonet-ros.invalid",
    description="StereoNet disparity and depth for ROS 2: node, rosbag replay, training and evaluation",
    license="Apache-2.0",
    entry_points={"console_scripts": [f"{name} = {target}" for name, target in CONSOLE_SCRIPTS.items()]},
)
