"""The command line: --help, --version, one-line errors with exit code 2, import direction."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from mapping import __version__
from mapping.cli import COMMANDS, main

REPO = Path(__file__).resolve().parent.parent


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"euclid-slam {__version__}"


def test_help_lists_the_commands_that_exist(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    import importlib.util

    present = [name for name, (mod, _) in COMMANDS.items() if importlib.util.find_spec(mod) is not None]
    for name in present:
        assert name in out


def test_console_script_help_runs():
    exe = Path(sys.executable).parent / "euclid-slam"
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    assert "usage: euclid-slam" in out.stdout


def test_unknown_option_is_one_line_and_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--no-such-option"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error" in err


# The import graph, layer by layer (docs/ARCHITECTURE.md): each layer may import the ones listed for it
# and nothing else of the project. ``mapping.core`` is the bottom; the estimators never see the simulator.
ALLOWED = {
    "mapping.core": set(),
    "floorplans": {"mapping.core"},
    "sim_lidar": {"mapping.core", "floorplans"},
    "mapping.estimation": {"mapping.core", "floorplans"},
    "mapping.evaluation": {"mapping.core", "floorplans", "mapping.estimation"},
    "mapping.sources": {"mapping.core", "floorplans", "sim_lidar", "mapping.evaluation"},
    "mapping.study": {"mapping.core", "floorplans", "sim_lidar", "mapping.estimation", "mapping.evaluation"},
    "mapping.outputs": {"mapping.core", "floorplans", "mapping.estimation", "mapping.evaluation"},
    "mapping.pipeline": {
        "mapping.core",
        "floorplans",
        "mapping.estimation",
        "mapping.evaluation",
        "mapping.sources",
        "mapping.outputs",
    },
    "mapping.config": {"mapping.core", "sim_lidar", "mapping.estimation", "mapping.outputs", "mapping.pipeline"},
    "mapping.log_mapping": {
        "mapping.core",
        "floorplans",
        "mapping.config",
        "mapping.estimation",
        "mapping.evaluation",
        "mapping.outputs",
        "mapping.pipeline",
        "mapping.sources",
    },
    "mapping.benchmarks": {
        "mapping.core",
        "floorplans",
        "sim_lidar",
        "mapping.config",
        "mapping.estimation",
        "mapping.evaluation",
        "mapping.outputs",
        "mapping.pipeline",
        "mapping.sources",
        "mapping.study",
    },
}
LIBRARY = {"mapping.core", "floorplans", "sim_lidar", "mapping.estimation", "mapping.evaluation", "mapping.study"}
FORBIDDEN = {"rerun", "tqdm", "argparse"}
PROJECT = ("mapping", "floorplans", "sim_lidar")


def _layer(module: str) -> str:
    """The layer of a dotted module name: ``mapping.estimation.gate`` -> ``mapping.estimation``."""
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "mapping" and len(parts) > 1 else parts[0]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            if node.module in ("mapping", "mapping.commands"):
                names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_imports_run_one_way(layer):
    """Each layer imports only the layers below it; library layers import no rerun, tqdm or argparse."""
    folder = REPO.joinpath(*layer.split("."))
    files = list(folder.rglob("*.py")) if folder.is_dir() else [folder.with_suffix(".py")]
    assert files, f"no modules in {folder}"
    for path in files:
        names = _imports(path)
        project = {_layer(n) for n in names if n.split(".")[0] in PROJECT} - {layer, "mapping"}
        assert project <= ALLOWED[layer], f"{path} imports a higher layer: {project - ALLOWED[layer]}"
        if layer in LIBRARY:
            top = {n.split(".")[0] for n in names}
            assert not top & FORBIDDEN, f"{path} imports {top & FORBIDDEN}"


def test_no_command_imports_another_command():
    """Commands share only mapping.commands.common and argtypes; the library does the work."""
    shared = {"mapping.commands.common", "mapping.commands.argtypes", "mapping.commands"}
    for path in (REPO / "mapping" / "commands").glob("*.py"):
        own = f"mapping.commands.{path.stem}"
        others = {n for n in _imports(path) if n.startswith("mapping.commands")} - shared - {own}
        assert not others, f"{path} imports the command(s) {others}"
