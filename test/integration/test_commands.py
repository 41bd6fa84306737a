"""Every console script, and every `stereonet_bench <what>`, answers --help after a plain
`pip install .` (the base requirements only), or names the extra it needs; with that extra it
answers. A benchmark whose work needs an extra (or torchao, which nothing declares) names it, with
how to install it, before that work starts.

"Only the base requirements" is made exact: in a fresh interpreter, every top-level module of an
installed distribution is hidden from import unless it belongs to the standard library, to this
package, or to the distributions that setup.py's install_requires (and the extras under test)
pull in, followed through their own requirements. So a module that only a test dependency or an
undeclared extra happens to install (scipy came with scikit-image) cannot pass unnoticed.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from importlib import metadata

import pytest
from packaging.requirements import Requirement

from stereonet_ros.tools import commands

SETUP_INSTALL_REQUIRES = ["numpy", "torch", "opencv-python-headless", "pyyaml", "rosbags", "tqdm", "mcap"]

# Every command line whose --help is checked: each console script, and each benchmark of
# stereonet_bench (NEEDS' keys are these lines).
COMMAND_LINES = [*commands.COMMANDS, *(f"stereonet_bench {what}" for what in commands.BENCHES)]

# Runs in the fresh interpreter: hide the given modules, then run each command line (its first
# word the console script) through the console scripts' own entry (commands.run), capturing what
# it prints.
DRIVER = r"""
import contextlib, importlib.abc, io, json, sys
hidden, runs = json.loads(sys.stdin.read())
hidden = set(hidden)

class Hide(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in hidden:
            raise ModuleNotFoundError(f"No module named {name!r} (hidden by the test)", name=name)
        return None

sys.meta_path.insert(0, Hide())
from stereonet_ros.tools import commands
results = {}
for key, argv in runs.items():
    out, err = io.StringIO(), io.StringIO()
    sys.argv = argv
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = commands.run(argv[0])
        except SystemExit as stop:
            code = stop.code
        except BaseException:
            import traceback
            traceback.print_exc()
            code = "raised"
    results[key] = {"code": code, "stdout": out.getvalue(), "stderr": err.getvalue()}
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


def run_commands(runs: dict[str, list[str]], *, extras: tuple[str, ...]) -> dict:
    """Each argv of ``runs`` (its first word a console script) in one fresh interpreter where only
    the base requirements and ``extras`` can be imported: {key: {"code", "stdout", "stderr"}}."""
    requirements = SETUP_INSTALL_REQUIRES + [r for extra in extras for r in commands.EXTRAS[extra]]
    allowed = provided_modules(requirements) | set(sys.stdlib_module_names) | {"stereonet_ros"}
    hidden = sorted(installed_modules() - allowed)
    result = subprocess.run([sys.executable, "-c", DRIVER], input=json.dumps([hidden, runs]),
                            capture_output=True, text=True, timeout=300)
    lines = [line for line in result.stdout.splitlines() if line.startswith("RESULTS ")]
    assert result.returncode == 0 and lines, result.stdout[-2000:] + result.stderr[-4000:]
    return json.loads(lines[-1][len("RESULTS "):])


def run_help(lines: list[str], *, extras: tuple[str, ...]) -> dict:
    """Each command line's --help (see run_commands): {line: result}."""
    return run_commands({line: [*line.split(), "--help"] for line in lines}, extras=extras)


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


def test_the_tables_agree():
    """NEEDS names command lines that exist; a benchmark's import-time extras are among what its
    work needs; every need is an extra or an UNDECLARED package; every benchmark module exists."""
    assert set(commands.NEEDS) <= set(COMMAND_LINES), set(commands.NEEDS) - set(COMMAND_LINES)
    for what, (module, needs, summary) in commands.BENCHES.items():
        assert set(commands.NEEDS.get(f"stereonet_bench {what}", ())) <= set(needs), what
        assert all(need in commands.EXTRAS or need in commands.UNDECLARED for need in needs), (what, needs)
        assert importlib.util.find_spec(module) is not None and summary, what
    # The old one-command-per-benchmark names are gone (no aliases before 1.0).
    assert [name for name in commands.COMMANDS if "bench" in name] == ["stereonet_bench"]


def test_every_command_answers_help_with_the_base_requirements_or_names_its_extra():
    results = run_help(COMMAND_LINES, extras=())
    problems = []
    for name, result in results.items():
        needs = commands.NEEDS.get(name, ())
        if not needs:
            if result["code"] != 0 or f"usage: {name} " not in result["stdout"]:
                problems.append(f"{name}: exit {result['code']}\n{result['stderr'][-1500:]}")
        elif result["code"] != commands.EXIT_MISSING_EXTRA or "Traceback" in result["stderr"] or not any(
                f"stereonet_ros[{extra}]" in result["stderr"] for extra in needs):
            problems.append(f"{name}: expected the hint for {needs}, got exit {result['code']}\n"
                            f"{result['stderr'][-1500:]}")
    assert not problems, "\n".join(problems)
    listing = results["stereonet_bench"]["stdout"]
    assert all(f"    {what} " in listing or f"    {what}\n" in listing for what in commands.BENCHES), listing
    words = " ".join(listing.split())  # argparse wraps the help lines
    assert "(needs [ros])" in words and "(needs [fleet])" in words and "(needs torchao, not a dependency)" in words


def test_a_benchmark_names_what_its_work_needs_before_it_starts(tmp_path):
    """With the base requirements only, each benchmark that needs an extra (or torchao) stops
    with the install hint (exit 2) before any of its work, instead of failing in a subprocess
    or with a traceback."""
    runs = {what: ["stereonet_bench", what, *(["--frames", str(tmp_path), "--out", str(tmp_path / "out")]
                                              if what == "online-adapt" else [])]
            for what, (_, needs, _) in commands.BENCHES.items() if needs}
    assert {"node", "delivery", "dds", "online-adapt", "fleet", "int8"} <= set(runs)
    results = run_commands(runs, extras=())
    problems = []
    for what, result in results.items():
        hints = [f"pip install 'stereonet_ros[{need}]'" if need in commands.EXTRAS
                 else f"pip install {commands.UNDECLARED[need]}" for need in commands.BENCHES[what][1]]
        if (result["code"] != commands.EXIT_MISSING_EXTRA or "Traceback" in result["stderr"]
                or not result["stderr"].startswith(f"stereonet_bench {what}: needs ")
                or not any(hint in result["stderr"] for hint in hints)):
            problems.append(f"{what}: exit {result['code']}\n{result['stdout'][-500:]}{result['stderr'][-1500:]}")
    assert not problems, "\n".join(problems)
    assert not (tmp_path / "out").exists()  # online-adapt did not start


@pytest.mark.parametrize("extra", sorted({extra for needs in commands.NEEDS.values() for extra in needs}))
def test_commands_that_need_an_extra_answer_help_with_it(extra):
    names = [name for name, needs in commands.NEEDS.items() if extra in needs]
    results = run_help(names, extras=(extra,))
    failed = {name: r["stderr"][-1500:] for name, r in results.items()
              if r["code"] != 0 or f"usage: {name} " not in r["stdout"]}
    assert not failed, failed


def test_run_names_the_extra_or_lets_any_other_import_error_through(tmp_path, monkeypatch, capsys):
    """A module of an extra missing while the command runs gives the hint; a module that no extra
    provides is a bug and keeps its traceback."""
    (tmp_path / "needs_textures_command.py").write_text(
        "def main():\n    raise ModuleNotFoundError(\"No module named 'skimage'\", name='skimage.data')\n")
    (tmp_path / "broken_command.py").write_text("import no_such_module_anywhere\n\ndef main():\n    return 0\n")
    (tmp_path / "trial_command.py").write_text(
        "def main():\n    raise ModuleNotFoundError(\"No module named 'torchao'\", name='torchao.quantization')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(commands.COMMANDS, "needs_textures", "needs_textures_command:main")
    monkeypatch.setitem(commands.COMMANDS, "broken", "broken_command:main")
    monkeypatch.setitem(commands.COMMANDS, "trial", "trial_command:main")
    assert commands.run("needs_textures") == commands.EXIT_MISSING_EXTRA
    assert "pip install 'stereonet_ros[train]'" in capsys.readouterr().err
    assert commands.run("trial") == commands.EXIT_MISSING_EXTRA
    assert "trial: needs torchao==0.18.0" in capsys.readouterr().err
    with pytest.raises(ModuleNotFoundError, match="no_such_module_anywhere"):
        commands.run("broken")
    assert commands.extra_of("rclpy") == "ros" and commands.extra_of("numpy") is None


def test_require_passes_what_is_installed_and_raises_for_what_is_not():
    commands.require(("ros", "fleet"))  # installed here (test_every_extra_module_is_hidden_without_its_extra)
    with pytest.raises(ModuleNotFoundError) as missing:
        commands.require(("ros", "no_such_module_anywhere"))
    assert missing.value.name == "no_such_module_anywhere"
