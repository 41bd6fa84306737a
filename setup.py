"""ament_python package: colcon builds it with setup.cfg's script_dir; pip installs it as a wheel."""

import pathlib
import runpy

from setuptools import find_packages, setup

PACKAGE = "stereonet_ros"
HERE = pathlib.Path(__file__).resolve().parent

# The command and extras tables live beside the code that runs them (one home); the file uses
# only the standard library, so running it here imports nothing of the package.
_TABLES = runpy.run_path(str(HERE / PACKAGE / "tools" / "commands.py"))
CONSOLE_SCRIPTS = _TABLES["COMMANDS"]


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
    extras_require={**{extra: list(requirements) for extra, requirements in _TABLES["EXTRAS"].items()},
                    "test": ["pytest", "pytest-timeout", "hypothesis", "ruff"]},
    zip_safe=False,
    maintainer="stereonet_ros maintainers",
    maintainer_email="maintainers@stereonet-ros.invalid",
    description="StereoNet disparity and depth for ROS 2: node, rosbag replay, training and evaluation",
    license="Apache-2.0",
    entry_points={"console_scripts": [f"{name} = {PACKAGE}.tools.commands:{name}" for name in CONSOLE_SCRIPTS]},
)
