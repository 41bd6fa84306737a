"""Every console script answers --help after a plain `pip install .` (the base requirements only),
or names the extra it needs; with that extra it answers.

"Only the base requirements" is made exact: in a fresh interpreter, every top-level module of an
installed distribution is hidden from import unless it belongs to the standard library, to this
package, or to the distributions that setup.py's install_requires (and the extras under test)
pull in, followed through their own requirements. So a module that only a test dependency or an
undeclared extra happens to install (scipy came with scikit-image) cannot pass unnoticed.
"""

from __future__ import annotations

import json
import subprocess
import sys
from importlib import metadata

import pytest
from packaging.requirements import Requirement

from stereonet_ros.tools import commands

SETUP_INSTALL_REQUIRES = ["numpy", "torch", "opencv-python-headless", "pyyaml", "rosbags", "tqdm", "mcap"]

# Runs in the fresh interpreter: hide the given modules, then run each command's --help through
# the console scripts' own entry (commands.run), capturing what it prints.
DRIVER = r"""
import contextlib, importlib.abc, io, json, sys
hidden, names = json.loads(sys.stdin.read())
hidden = set(hidden)

class Hide(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in hidden:
            raise ModuleNotFoundError(f"No module named {name!r} (hidden by the test)", name=name)
        return None

sys.meta_path.insert(0, Hide())
from stereonet_ros.tools import commands
results = {}
for name in names:
    out, err = io.StringIO(), io.StringIO()
    sys.argv = [name, "--help"]
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = commands.run(name)
        except SystemExit as stop:
            code = stop.code
        except BaseException:
            import traceback
            traceback.print_exc()
            code = "raised"
    results[name] = {"code": code, "stdout": out.getvalue(), "stderr": err.getvalue()}
print("RESULTS " + json.dumps(results))
"""


def _top_level_modules(dist: metadata.Distribution) -> set[str]:
    """The importable top-level names a distribution installs (from its file list)."""
    names = set()
    for file in dist.files or ():
        first = file.parts[0]
        if first in ("..", "__pycache__") or first.endswith((".dist-info", ".data", ".libs", ".pth")):
            continue
        if len(file.parts) > 1:
            names.add(first)
        elif first.endswith((".py", ".so", ".pyd")):
            names.add(first.split(".")[0])
    return names


def provided_modules(requirements: list[str]) -> set[str]:
    """Top-level modules of the distributions ``requirements`` install, with their requirements
    (markers and extras honoured), as installed in this environment."""
    modules, seen = set(), set()
    pending = [Requirement(text) for text in requirements]
    while pending:
        requirement = pending.pop()
        key = (requirement.name.lower().replace("_", "-"), frozenset(requirement.extras))
        if key in seen:
            continue
        seen.add(key)
        try:
            dist = metadata.distribution(requirement.name)
        except metadata.PackageNotFoundError:
            continue
        modules |= _top_level_modules(dist)
        for text in dist.requires or ():
            needed = Requirement(text)
            if needed.marker is None or any(needed.marker.evaluate({"extra": extra})
                                            for extra in {"", *requirement.extras}):
                pending.append(needed)
    return modules


def installed_modules() -> set[str]:
    return set().union(*(_top_level_modules(dist) for dist in metadata.distributions()))


def run_help(names: list[str], *, extras: tuple[str, ...]) -> dict:
    """Each command's --help in one fresh interpreter where only the base requirements and
    ``extras`` can be imported: {name: {"code", "stdout", "stderr"}}."""
    requirements = SETUP_INSTALL_REQUIRES + [r for extra in extras for r in commands.EXTRAS[extra]]
    allowed = provided_modules(requirements) | set(sys.stdlib_module_names) | {"stereonet_ros"}
    hidden = sorted(installed_modules() - allowed)
    result = subprocess.run([sys.executable, "-c", DRIVER], input=json.dumps([hidden, names]),
                            capture_output=True, text=True, timeout=300)
    lines = [line for line in result.stdout.splitlines() if line.startswith("RESULTS ")]
    assert result.returncode == 0 and lines, result.stdout[-2000:] + result.stderr[-4000:]
    return json.loads(lines[-1][len("RESULTS "):])


def test_setup_py_install_requires_is_what_this_test_assumes():
    import ast
    import pathlib
    tree = ast.parse((pathlib.Path(__file__).resolve().parents[2] / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == "install_requires":
            declared = [Requirement(text).name for text in ast.literal_eval(node.value)]
            assert declared == SETUP_INSTALL_REQUIRES
            return
    raise AssertionError("install_requires not found in setup.py")


def test_every_extra_module_is_hidden_without_its_extra():
    """The hiding itself can fail: without extras, scipy, skimage, rclpy and ray are hidden
    (they are installed here), numpy and torch are not."""
    base = provided_modules(SETUP_INSTALL_REQUIRES)
    assert {"numpy", "torch", "cv2", "yaml", "rosbags", "tqdm", "mcap"} <= base
    installed = installed_modules()
    for module in ("scipy", "skimage", "rclpy", "ray", "onnxruntime"):
        assert module in installed and module not in base, module
    assert "scipy" in provided_modules(list(commands.EXTRAS["train"]))


def test_every_command_answers_help_with_the_base_requirements_or_names_its_extra():
    results = run_help(list(commands.COMMANDS), extras=())
    problems = []
    for name, result in results.items():
        needs = commands.NEEDS.get(name, ())
        if not needs:
            if result["code"] != 0 or "usage" not in result["stdout"]:
                problems.append(f"{name}: exit {result['code']}\n{result['stderr'][-1500:]}")
        elif result["code"] != commands.EXIT_MISSING_EXTRA or "Traceback" in result["stderr"] or not any(
                f"stereonet_ros[{extra}]" in result["stderr"] for extra in needs):
            problems.append(f"{name}: expected the hint for {needs}, got exit {result['code']}\n"
                            f"{result['stderr'][-1500:]}")
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("extra", sorted({extra for needs in commands.NEEDS.values() for extra in needs}))
def test_commands_that_need_an_extra_answer_help_with_it(extra):
    names = [name for name, needs in commands.NEEDS.items() if extra in needs]
    results = run_help(names, extras=(extra,))
    failed = {name: r["stderr"][-1500:] for name, r in results.items() if r["code"] != 0 or "usage" not in r["stdout"]}
    assert not failed, failed


def test_run_names_the_extra_or_lets_any_other_import_error_through(tmp_path, monkeypatch, capsys):
    """A module of an extra missing while the command runs gives the hint; a module that no extra
    provides is a bug and keeps its traceback."""
    (tmp_path / "needs_textures_command.py").write_text(
        "def main():\n    raise ModuleNotFoundError(\"No module named 'skimage'\", name='skimage.data')\n")
    (tmp_path / "broken_command.py").write_text("import no_such_module_anywhere\n\ndef main():\n    return 0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(commands.COMMANDS, "needs_textures", "needs_textures_command:main")
    monkeypatch.setitem(commands.COMMANDS, "broken", "broken_command:main")
    assert commands.run("needs_textures") == commands.EXIT_MISSING_EXTRA
    assert "pip install 'stereonet_ros[train]'" in capsys.readouterr().err
    with pytest.raises(ModuleNotFoundError, match="no_such_module_anywhere"):
        commands.run("broken")
    assert commands.extra_of("rclpy") == "ros" and commands.extra_of("numpy") is None
