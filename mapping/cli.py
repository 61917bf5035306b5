"""The ``euclid-slam`` command line.

Each subcommand lives in ``mapping.commands.<module>`` with two functions,
``add_arguments(parser)`` and ``run(args) -> int``. Modules are imported only for the command
that runs, so ``euclid-slam --help`` stays fast. Any :class:`~mapping.core.errors.EuclidSlamError`
becomes one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import importlib
import importlib.util
import logging
import os
import sys
from collections.abc import Sequence

from mapping import __version__
from mapping.core.errors import EuclidSlamError

PROG = "euclid-slam"

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "map": ("mapping.commands.map_floorplan", "simulate a lidar run through a floor plan and map it"),
    "compare": ("mapping.commands.compare_maps", "compare a constructed map with the true one"),
    "simulate": ("mapping.commands.simulate", "simulate a lidar run through a floor plan and save it"),
    "convert": ("mapping.commands.convert", "convert a CARMEN or .gfs log into a ROS bag"),
    "evaluate-gates": ("mapping.commands.evaluate_gates", "score every gate on the same simulated runs"),
    "generate-plans": ("mapping.commands.generate_plans", "write a seeded set of varied floor plans"),
    "dataset": ("mapping.commands.dataset", "generate the paper's landmark benchmark datasets"),
    "experiments": ("mapping.commands.run_experiments", "run the paper's four landmark experiments"),
    "map-log": ("mapping.commands.map_log", "map a real lidar log (CARMEN, GMapping .gfs or a ROS bag)"),
    "relations": ("mapping.commands.relations_error", "score a trajectory with the Freiburg relations metric"),
    "ate": ("mapping.commands.ate", "SE(2)-aligned ATE of a trajectory against a reference (TUM or log)"),
    "bench": ("mapping.commands.bench", "run the benchmark suite"),
    "bench-rosbag": ("mapping.commands.bench_rosbag", "time reading ROS bags against the CARMEN reader"),
    "bench-logs": ("mapping.commands.bench_logs", "reproduce the real-log tables (Intel and CSAIL through map-log)"),
}


class DefaultsOnceFormatter(argparse.HelpFormatter):
    """Help that names each option's default once: appended only where the text does not say it already."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS) or not action.option_strings:
            return text
        if action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text
        return f"{text} (default: %(default)s)"


def add_verbosity_arguments(parser: argparse.ArgumentParser, default: int | str = 1) -> None:
    """``-q`` / ``-v``: one verbosity control. 0 prints only errors and no progress bar; 1 prints the summary
    and a progress bar on a terminal; 2 also logs progress details to stderr."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "-q", "--quiet", dest="verbosity", action="store_const", const=0, default=default, help="print only errors"
    )
    group.add_argument(
        "-v",
        "--verbose",
        dest="verbosity",
        action="store_const",
        const=2,
        default=default,
        help="log details to stderr",
    )


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are a single line (and exit code 2)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _available() -> dict[str, tuple[str, str]]:
    out = {}
    for name, (module, text) in COMMANDS.items():
        if importlib.util.find_spec(module) is not None:
            out[name] = (module, text)
    return out


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """Build the top-level parser; only ``command``'s module is imported for its options."""
    parser = OneLineParser(prog=PROG, description="2D lidar mapping in dynamic indoor spaces (UKF + Euclidean gate).")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    add_verbosity_arguments(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    for name, (module, text) in _available().items():
        p = sub.add_parser(name, help=text, description=text, formatter_class=DefaultsOnceFormatter)
        add_verbosity_arguments(p, default=argparse.SUPPRESS)
        if name == command:
            importlib.import_module(module).add_arguments(p)
            p.set_defaults(_module=module)
    return parser


def run_command(run, args: argparse.Namespace) -> int:
    """Call ``run(args)``, turning project errors into one line and exit code 2."""
    verbosity = getattr(args, "verbosity", 1)
    logging.basicConfig(
        level=logging.INFO if verbosity >= 2 else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        if verbosity == 0:
            with open(os.devnull, "w") as devnull, contextlib.redirect_stdout(devnull):
                return int(run(args) or 0)
        return int(run(args) or 0)
    except EuclidSlamError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        # A last resort for file-system failures outside the project's own checks.
        where = f"{exc.filename}: " if exc.filename else ""
        print(
            f"{PROG}: error: {where}{exc.strerror or exc}; check the path, permissions and free disk space",
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; no partial output was left under a final name", file=sys.stderr)
        return 130


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``euclid-slam`` console script."""
    argv_given = argv is not None
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    module = importlib.import_module(args._module)
    return _exiting(run_command(module.run, args), argv_given)


def _exiting(code: int, argv_given: bool) -> int:
    """``code``; first, when the command ran as this process's program (its arguments read from
    ``sys.argv``, so the interpreter exits next), every object frozen: the interpreter's exit then
    skips its collections over them (0.6-1.1 s with numba's code generator loaded, the lab demo's
    exit). Called with explicit arguments (tests, other Python code), the collector is left alone."""
    if not argv_given:
        gc.freeze()
    return code


def script_main(module_name: str, argv: Sequence[str] | None = None) -> int:
    """Entry point for ``scripts/<name>.py``: the same command with its own program name."""
    module = importlib.import_module(module_name)
    name = module_name.rsplit(".", 1)[-1] + ".py"
    parser = OneLineParser(
        prog=name,
        description=module.__doc__.strip().splitlines()[0] if module.__doc__ else None,
        formatter_class=DefaultsOnceFormatter,
    )
    add_verbosity_arguments(parser)
    module.add_arguments(parser)
    args = parser.parse_args(argv)
    return _exiting(run_command(module.run, args), argv is not None)


if __name__ == "__main__":
    sys.exit(main())
