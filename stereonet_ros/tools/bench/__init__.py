"""`stereonet_bench <what>`: the benchmarks, one command with a subcommand each, as `ros2 topic
hz|bw|echo` groups its verbs; `stereonet_bench <what> --help` gives that benchmark's flags.

Each benchmark is a module of this folder (bench/<what>.py; `python -m stereonet_ros.tools.bench`
runs this too). Only the chosen benchmark's module is imported (the list below is the commands
table's, in stereonet_ros/tools/commands.py), so this list answers with the base install, and so does each
benchmark's --help unless its module needs an extra to be imported at all (then it names that
extra). What a benchmark's work needs beyond the base install (an extra, or torchao for the int8
trial, which the package does not depend on) is named with how to install it before any of the
work starts (exit 2).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from stereonet_ros.tools import commands

PROG = "stereonet_bench"


def _needs_note(needs: tuple[str, ...]) -> str:
    names = [f"[{need}]" if need in commands.EXTRAS else f"{need}, not a dependency" for need in needs]
    return f" (needs {', '.join(names)})" if names else ""


def build_parser() -> argparse.ArgumentParser:
    """The subcommands and their one-line help; each one's own flags are its module's parser's."""
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=f"{PROG} <what> --help: that benchmark's flags.")
    subcommands = parser.add_subparsers(dest="what", metavar="<what>", required=True)
    for name, (_, needs, summary) in commands.BENCHES.items():
        # No arguments here: the rest of the command line goes to the module's own parser.
        subcommands.add_parser(name, help=summary + _needs_note(needs), add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    chosen, rest = build_parser().parse_known_args(sys.argv[1:] if argv is None else argv)
    module_name, needs, _ = commands.BENCHES[chosen.what]

    def work() -> int:
        module = importlib.import_module(module_name)
        args = module.build_parser().parse_args(rest)
        commands.require(needs)
        return module.run(args)
    return commands.guarded(f"{PROG} {chosen.what}", work)

