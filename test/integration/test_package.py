"""The package installs as ROS users expect: ament index entry, share/ files, and
<prefix>/lib/stereonet_ros/<exe> for `ros2 run`, after a colcon-style build and after pip."""

from __future__ import annotations

import os
import pathlib
import shutil
import subprocess
import sys
import sysconfig
import xml.etree.ElementTree as ElementTree

import pytest

from stereonet_ros.tools.commands import COMMANDS

REPO = pathlib.Path(__file__).resolve().parents[2]

EXECUTABLES = list(COMMANDS)  # every console script setup.py declares (it reads this table)


@pytest.fixture(scope="module")
def source_copy(tmp_path_factory):
    """A clean copy of the source tree, so builds never write into the checkout under test."""
    target = tmp_path_factory.mktemp("src") / "stereonet_ros"
    shutil.copytree(REPO, target, ignore=shutil.ignore_patterns(
        ".venv", "build", "install", "log", "*.egg-info", "__pycache__", ".git", ".pytest_cache", ".hypothesis",
        "demo_output"))
    return target


def site_packages(prefix: pathlib.Path) -> pathlib.Path:
    relative = pathlib.Path(sysconfig.get_path("purelib")).relative_to(sysconfig.get_path("data"))
    return prefix / relative


def check_layout(prefix: pathlib.Path) -> None:
    env = {**os.environ, "AMENT_PREFIX_PATH": str(prefix),
           "PYTHONPATH": os.pathsep.join([str(site_packages(prefix)), os.environ.get("PYTHONPATH", "")])}
    env.pop("PYTHONSAFEPATH", None)
    script = ("from ament_index_python.packages import get_package_prefix, get_package_share_directory;"
              "print(get_package_prefix('stereonet_ros')); print(get_package_share_directory('stereonet_ros'))")
    found = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, cwd="/")
    assert found.returncode == 0, found.stderr
    package_prefix, share = found.stdout.split()
    assert pathlib.Path(package_prefix) == prefix
    assert (pathlib.Path(share) / "package.xml").is_file()
    assert (pathlib.Path(share) / "config" / "stereonet.yaml").is_file()
    for name in EXECUTABLES:
        executable = prefix / "lib" / "stereonet_ros" / name
        assert executable.is_file() and os.access(executable, os.X_OK), f"{executable} missing or not executable"
    # Every launcher answers --help, and `ros2 run stereonet_ros stereonet_bench model --help` hands
    # the subcommand on; all at once (each one is an interpreter start, most of its time waiting on imports).
    commands = [[name, "--help"] for name in EXECUTABLES] + [["stereonet_bench", "model", "--help"]]
    for command, (code, out, err) in zip(commands, _run_all(prefix, commands, env)):
        assert code == 0, err
        expected = "usage: stereonet_bench model" if "model" in command else command[0]
        assert expected in out, (command, out, err)
    installed = subprocess.run([sys.executable, "-c", "import stereonet_ros, pathlib; p = pathlib.Path("
                                "stereonet_ros.__file__).parent; print(p); "
                                "assert (p / 'sample_data' / 'bedroom_chair_left.png').is_file()"],
                               env=env, capture_output=True, text=True, cwd="/")
    assert installed.returncode == 0, installed.stderr
    assert pathlib.Path(installed.stdout.strip()).is_relative_to(prefix)


def _run_all(prefix: pathlib.Path, commands: list[list[str]], env: dict) -> list[tuple[int, str, str]]:
    """Each of ``commands`` (an executable of prefix/lib/stereonet_ros and its arguments) run at the
    same time; (exit status, stdout, stderr) of each, in order. Every one is ended before returning."""
    processes = [subprocess.Popen([str(prefix / "lib" / "stereonet_ros" / name), *arguments], env=env, cwd="/",
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for name, *arguments in commands]
    try:
        outputs = [process.communicate(timeout=300) for process in processes]
        return [(process.returncode, out, err) for process, (out, err) in zip(processes, outputs)]
    finally:
        for process in processes:
            if process.poll() is None:
                process.kill()
            process.wait()


def _installed_from_this_checkout(prefix: pathlib.Path) -> bool:
    """Whether ``prefix`` holds a plain (non-editable) install of this checkout's package, file for file."""
    source, installed = REPO / "stereonet_ros", site_packages(prefix) / "stereonet_ros"
    files = [path.relative_to(source) for path in source.rglob("*.py")]
    return bool(files) and all((installed / name).is_file() and (installed / name).read_bytes() ==
                               (source / name).read_bytes() for name in files)


def test_package_xml_declares_ros_dependencies():
    root = ElementTree.parse(REPO / "package.xml").getroot()
    assert root.get("format") == "3" and root.findtext("name") == "stereonet_ros"
    assert root.find("export/build_type").text == "ament_python"
    exec_deps = {e.text for e in root.findall("exec_depend")}
    assert {"rclpy", "sensor_msgs", "stereo_msgs", "std_msgs", "python3-numpy", "python3-opencv",
            "python3-torch"} <= exec_deps
    assert "python3-pytest" in {e.text for e in root.findall("test_depend")}
    assert (REPO / "resource" / "stereonet_ros").is_file()


def test_pip_install_layout(source_copy, tmp_path):
    # The suite's environment is already a pip install of this checkout (scripts/setup_env.sh): its
    # layout is the one checked, without installing a second time. Any other gets an install of its own.
    prefix = pathlib.Path(sys.prefix)
    if not _installed_from_this_checkout(prefix):
        prefix = tmp_path / "venv_prefix"
        result = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation",
                                 "--ignore-installed", "--no-warn-script-location", "--prefix", str(prefix), "."],
                                cwd=source_copy, capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stdout + result.stderr
    assert (prefix / "bin" / "stereonet_node").is_file()
    check_layout(prefix)


def test_colcon_style_install_layout(source_copy, tmp_path):
    # What colcon's ament_python build runs: setup.py install with setup.cfg's install_scripts.
    prefix = tmp_path / "install" / "stereonet_ros"
    result = subprocess.run([sys.executable, "setup.py", "-q", "build", "--build-base", str(tmp_path / "build"),
                             "install", "--prefix", str(prefix), "--record", str(tmp_path / "record.txt"),
                             "--single-version-externally-managed"],
                            cwd=source_copy, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    # Under colcon the real console script (not the pip launcher) sits in lib/stereonet_ros.
    node = (prefix / "lib" / "stereonet_ros" / "stereonet_node").read_text()
    assert "load_entry_point" in node and "Launcher for" not in node
    check_layout(prefix)
