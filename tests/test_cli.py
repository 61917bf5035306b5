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


LOWER = {"floorplans": set(), "sim_lidar": {"floorplans"}, "mapping": {"floorplans", "sim_lidar"}}
APP_MODULES = {"cli.py", "recording.py", "export.py", "logreader.py", "commands"}
FORBIDDEN = {"rerun", "tqdm", "argparse"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", ["floorplans", "sim_lidar", "mapping"])
def test_imports_run_one_way(package):
    """floorplans -> sim_lidar -> mapping; estimators import no rerun, tqdm or argparse."""
    higher = {"floorplans": {"sim_lidar", "mapping"}, "sim_lidar": {"mapping"}, "mapping": set()}[package]
    folder = REPO / package
    for path in folder.rglob("*.py"):
        rel = path.relative_to(folder)
        names = _imports(path)
        assert not names & higher, f"{path} imports a higher layer: {names & higher}"
        if rel.parts[0] not in APP_MODULES:
            assert not names & FORBIDDEN, f"{path} imports {names & FORBIDDEN}"
