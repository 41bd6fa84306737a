"""The installed package finds its configuration files without ROS sourced: a plain `pip install .`
into a virtual environment, AMENT_PREFIX_PATH unset or empty, still reads the environment's own
share/stereonet_ros/config; a lookup that finds nothing says where it looked."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import sysconfig

import pytest

from stereonet_ros.pipeline import resources

BIN = pathlib.Path(sys.executable).parent


def _without_ros(env_extra: dict | None = None) -> dict:
    env = {key: value for key, value in os.environ.items()
           if key not in ("AMENT_PREFIX_PATH", "PYTHONPATH", "PYTHONSAFEPATH")}
    return {**env, **(env_extra or {})}


def test_demo_pair_only_runs_without_ament_prefix_path(tmp_path):
    demo = BIN / "stereonet_demo"
    if not demo.is_file():
        pytest.skip(f"{demo} is not installed (run scripts/setup_env.sh)")
    # cwd outside the checkout: the installed package, not the source tree, is what runs. Once:
    # unset and empty AMENT_PREFIX_PATH take the same lookup, checked for both below. TorchDynamo
    # off: the shipped YAML's compile (test_fast.py's and test_warm_up.py's subject) cost this test
    # 20-35 s of the suite's 15 minutes, and the lookup is what it checks.
    result = subprocess.run([str(demo), "--pair-only", "--output", str(tmp_path / "out")],
                            env=_without_ros({"TORCHDYNAMO_DISABLE": "1"}),
                            cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "AMENT_PREFIX_PATH" not in result.stderr
    assert list((tmp_path / "out").glob("bedroom_chair_*.png"))


@pytest.mark.parametrize("ament", [None, ""], ids=["unset", "empty"])
def test_the_installed_config_is_found_without_ament_prefix_path(tmp_path, ament):
    env = _without_ros({} if ament is None else {"AMENT_PREFIX_PATH": ament})
    where = subprocess.run([sys.executable, "-c", "from stereonet_ros.pipeline.resources import default_params_file;"
                            "print(default_params_file())"], env=env, cwd=tmp_path, capture_output=True, text=True)
    assert where.returncode == 0, where.stderr
    found = pathlib.Path(where.stdout.strip())
    share = pathlib.Path(sysconfig.get_paths()["data"]) / "share" / "stereonet_ros"
    assert found == share / "config" / "stereonet.yaml"


def test_a_file_found_nowhere_is_reported_with_every_place_looked_at(monkeypatch):
    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)
    with pytest.raises(FileNotFoundError) as raised:
        resources.config_file("no_such_file.yaml")
    message = str(raised.value)
    assert "AMENT_PREFIX_PATH: unset" in message
    for place in resources.config_places("no_such_file.yaml"):
        assert str(place) in message
    assert str(pathlib.Path(sysconfig.get_paths()["data"]) / "share" / "stereonet_ros" / "config") in message
