"""The recording in the real rerun viewer (headless: Xvfb and Mesa's software Vulkan).

A short lab run is recorded, opened in ``.venv/bin/rerun`` and put at its last scan (paused);
then: no view reports a warning or an error, every view's screenshot has content (plots: their
series' colour), the map view is in greys (at most 0.25 of its lit pixels strongly coloured) and
the plan's outer walls appear inside the map view's picture on all four sides. The screenshots are
kept under the test's temporary folder (the path is printed).

The system packages are installed with apt-get when the test runs as root (like the set-up's
libusb); otherwise the tests are skipped, with the reason.

``-m viewer_full`` (or ``EUCLID_VIEWER_FULL=1``) runs the acceptance cases on the full runs as
well: ``map lab.png`` (which also writes the README's screenshot, docs/images/viewer_lab.png),
``map lab.png --movers 5`` and ``map-log`` on the Intel log (a few minutes).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from mapping.cli import main
from tests.conftest import REPO, SHARED_LIDAR
from tests.viewer_check import WINDOW_FAST, check_recording, ensure_system_packages, problems

FULL = os.environ.get("EUCLID_VIEWER_FULL") == "1"


@pytest.fixture(scope="module")
def viewer_ready() -> None:
    reason = ensure_system_packages()
    if reason:
        pytest.skip(f"SKIPPED the real-viewer checks: {reason}")


def _record(out: Path, *args: str) -> Path:
    assert main(["map", "lab.png", "--out", str(out), "-q", *args]) == 0
    return out / "recording.rrd"


def _report(result) -> str:
    lines = [f"viewer start-up {result.startup_s:.1f} s, recording loaded after {result.load_s:.1f} s"]
    lines += [f"  {v.name}: {v.screenshot}" for v in result.views]
    return "\n".join(lines)


def test_short_lab_recording_reads_well_in_the_viewer(viewer_ready, tmp_path: Path) -> None:
    rrd = _record(tmp_path / "lab", "--steps", "250")
    result = check_recording(rrd, tmp_path / "shots", window=WINDOW_FAST)
    print(_report(result))
    assert problems(result) == []
    assert result.last_scan == 249
    names = [v.name for v in result.views]
    assert any(n.startswith("Follow robot") for n in names) and any(n.startswith("Map comparison") for n in names)
    # the map fills its panel on the limiting side (fitted bounds, not a fixed camera)
    (view,) = [v for v in result.views if v.name.startswith("Map:")]
    x0, x1, y0, y1 = view.map_box
    w, h = view.size
    assert max((x1 - x0) / w, (y1 - y0) / h) > 0.85


full = pytest.mark.skipif(not FULL, reason="full-run viewer acceptance: set EUCLID_VIEWER_FULL=1 (minutes)")


@pytest.mark.viewer_full
@full
def test_full_lab_run_in_the_viewer_and_readme_screenshot(viewer_ready, tmp_path: Path) -> None:
    rrd = _record(tmp_path / "lab")
    result = check_recording(rrd, tmp_path / "shots")
    print(_report(result))
    assert problems(result) == []
    shutil.copyfile(result.window, REPO / "docs" / "images" / "viewer_lab.png")


@pytest.mark.viewer_full
@full
def test_full_lab_run_with_five_movers_in_the_viewer(viewer_ready, tmp_path: Path) -> None:
    rrd = _record(tmp_path / "lab5", "--movers", "5")
    result = check_recording(rrd, tmp_path / "shots")
    print(_report(result))
    assert problems(result) == []


@pytest.mark.viewer_full
@full
def test_intel_map_log_in_the_viewer(viewer_ready, tmp_path: Path) -> None:
    log = SHARED_LIDAR / "intel.gfs.log"
    if not log.exists():
        pytest.skip("../shared/data/lidar/intel.gfs.log is absent")
    out = tmp_path / "intel"
    assert main(["map-log", str(log), "--out", str(out), "-q"]) == 0
    result = check_recording(out / "recording.rrd", tmp_path / "shots")
    print(_report(result))
    # a real log has no plan outline: its outer walls are the building's, which a lidar sees only in parts
    assert problems(result, min_wall_fraction=0.5) == []
    assert not result.truth
