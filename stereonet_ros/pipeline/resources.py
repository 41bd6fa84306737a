"""The package's installed configuration files (``config/``): the parameter YAML and the Fast DDS
profile. One lookup, the ament index's, which answers for a colcon install, a pip install whose
prefix is on AMENT_PREFIX_PATH and an apt install alike; a source checkout that is not installed
falls back to its own ``config/`` folder."""

from __future__ import annotations

import pathlib

PACKAGE = "stereonet_ros"
SOURCE_CONFIG = pathlib.Path(__file__).resolve().parents[2] / "config"


def config_file(name: str) -> pathlib.Path:
    """``share/stereonet_ros/config/<name>`` of the installed package, else the source tree's.
    Raises FileNotFoundError naming every place it looked."""
    places = []
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
        try:
            places.append(pathlib.Path(get_package_share_directory(PACKAGE)) / "config" / name)
        except PackageNotFoundError:
            pass
    except ImportError:  # ament_index_python is not installed: the replay runs without ROS
        pass
    places.append(SOURCE_CONFIG / name)
    for path in places:
        if path.is_file():
            return path
    raise FileNotFoundError(f"{name} not found at {' or '.join(map(str, places))} (is stereonet_ros installed, "
                            f"and its prefix on AMENT_PREFIX_PATH?)")


def default_params_file() -> pathlib.Path:
    return config_file("stereonet.yaml")


def fastdds_profile() -> pathlib.Path:
    """The Fast DDS profile with a 16 MiB shared-memory segment (large images over best effort)."""
    return config_file("fastdds_large_shm.xml")
