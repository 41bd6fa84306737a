"""Lint in the suite, as ROS packages run ament_flake8 and ament_pep257: ruff with the repository's
ruff.toml (pyflakes, pycodestyle, import order, pep257 docstring rules), clean on the whole tree;
and no function longer than 50 lines."""

from __future__ import annotations

import ast
import pathlib
import shutil
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]
MAX_FUNCTION_LINES = 50  # issue 35: a function reads on one screen


def _ruff() -> list[str]:
    beside = pathlib.Path(sys.executable).with_name("ruff")
    if beside.is_file():
        return [str(beside)]
    if shutil.which("ruff"):
        return ["ruff"]
    pytest.fail("ruff is not installed (requirements.txt pins it; run scripts/setup_env.sh)")


def test_ruff_is_clean_on_the_whole_tree():
    result = subprocess.run([*_ruff(), "check", "--no-cache", "."], cwd=REPO, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr


def test_ruff_reports_a_violation(tmp_path):
    """The linter as configured can fail: an unused import and an unsorted block are reported."""
    (tmp_path / "bad.py").write_text('"""Doc."""\nimport sys\nimport os\n')
    result = subprocess.run([*_ruff(), "check", "--no-cache", "--config", str(REPO / "ruff.toml"), "bad.py"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert result.returncode == 1 and "F401" in result.stdout and "I001" in result.stdout


def test_no_function_is_longer_than_a_screen():
    long = []
    for path in sorted((REPO / "stereonet_ros").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(REPO)}:{node.lineno} {node.name} ({lines} lines)")
    assert not long, "split these: " + ", ".join(long)
