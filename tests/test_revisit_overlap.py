"""scripts/revisit_overlap.py: the no-truth consistency check of an estimate against a log's own poses."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from mapping.outputs.export import write_tum
from tests.test_map_log import _synthetic_log

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "revisit_overlap.py"


@pytest.fixture(scope="module")
def revisit():
    spec = importlib.util.spec_from_file_location("revisit_overlap", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    return _synthetic_log(tmp_path_factory.mktemp("revisit") / "room.log")


def _figures(text: str) -> tuple[float, float]:
    first = text.splitlines()[0]
    ref = float(first.split("reference ")[1].split(",")[0])
    est = float(first.split("estimate ")[1].split(";")[0])
    return ref, est


ARGS = ["--min-separation", "8", "--radius", "3", "--within", "0.05", "--by-segment", "8"]


def test_the_reference_itself_places_every_pair_as_the_reference(revisit, room, tmp_path, capsys):
    path, times, poses = room
    write_tum(tmp_path / "same.tum", times, poses)
    assert revisit([str(path), str(tmp_path / "same.tum"), *ARGS]) == 0
    out = capsys.readouterr().out
    ref, est = _figures(out)
    assert ref == est and ref > 0.5  # noise-free scans of one room overlap well
    assert "better by 0.02 in 0.00 of the pairs, worse in 0.00" in out
    segments = [line for line in out.splitlines() if line.startswith("  scans ")]
    assert segments and all(line.split(":")[0] in {"  scans 8-15", "  scans 16-23"} for line in segments)


def test_a_shifted_stretch_overlaps_worse(revisit, room, tmp_path, capsys):
    path, times, poses = room
    est = poses.copy()
    est[16:, 0] += 0.2  # the last 8 scans 0.2 m off: every pair with a later scan there is misplaced
    write_tum(tmp_path / "shifted.tum", times, est)
    assert revisit([str(path), str(tmp_path / "shifted.tum"), *ARGS]) == 0
    out = capsys.readouterr().out
    ref, est_f = _figures(out)
    assert est_f < ref - 0.1  # the walls along x still overlap after a shift along x
    lines = out.splitlines()
    early = next(line for line in lines if line.startswith("  scans 8-15"))
    late = next(line for line in lines if line.startswith("  scans 16-23"))
    assert "better in 0.00, worse in 0.00" in early  # pairs within the first 16 scans are placed as before
    assert "worse in 1.00" in late


def test_a_wrong_pose_count_is_an_error(revisit, room, tmp_path):
    path, times, poses = room
    write_tum(tmp_path / "short.tum", times[:-1], poses[:-1])
    assert revisit([str(path), str(tmp_path / "short.tum")]) == 2
    assert np.isfinite(poses).all()
