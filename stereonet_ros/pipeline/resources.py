"""The package's installed configuration files (``config/``): the parameter YAML and the Fast DDS
profile. First the ament index's lookup, which answers for a colcon install, a pip install whose
prefix is on AMENT_PREFIX_PATH and an apt install alike; then, for a pip install used without ROS
sourced (AMENT_PREFIX_PATH unset or empty), the environment's own ``share/stereonet_ros/`` where
pip put the data files; then a source checkout's own ``config/`` folder."""

from __future__ import annotations

import os
import pathlib
import sysconfig

PACKAGE = "stereonet_ros"
SOURCE_CONFIG = pathlib.Path(__file__).resolve().parents[2] / "config"


def config_places(name: str) -> list[pathlib.Path]:
    """Where ``config/<name>`` may be, in the order it is looked for."""
    places = []
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
        try:
            places.append(pathlib.Path(get_package_share_directory(PACKAGE)) / "config" / name)
        except (PackageNotFoundError, OSError):  # OSError: AMENT_PREFIX_PATH unset or empty
            pass
    except ImportError:  # ament_index_python is not installed: the replay runs without ROS
        pass
    # pip installs setup.py's data_files under the scheme's data directory (the venv's prefix).
    places.append(pathlib.Path(sysconfig.get_paths()["data"]) / "share" / PACKAGE / "config" / name)
    places.append(SOURCE_CONFIG / name)
    return list(dict.fromkeys(places))


def config_file(name: str) -> pathlib.Path:
    """``share/stereonet_ros/config/<name>`` of the installed package, else the source tree's.
    Raises FileNotFoundError naming every place it looked."""
    places = config_places(name)
    for path in places:
        if path.is_file():
            return path
    ament = os.environ.get("AMENT_PREFIX_PATH") or "unset"
    raise FileNotFoundError(f"{name} not found; looked at {', '.join(map(str, places))} (AMENT_PREFIX_PATH: "
                            f"{ament}). Is stereonet_ros installed (pip install . or colcon build)?")


def default_params_file() -> pathlib.Path:
    return config_file("stereonet.yaml")


def fastdds_profile() -> pathlib.Path:
    """The Fast DDS profile with a 16 MiB shared-memory segment (large images over best effort)."""
    return config_file("fastdds_large_shm.xml")
