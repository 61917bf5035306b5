"""Start-up cost: the heavy optional libraries are imported only by the code that uses them."""

from __future__ import annotations

import subprocess
import sys

PROBE = """
import importlib, pkgutil, sys
import mapping.commands, mapping.estimation, mapping.evaluation
heavy = ("open3d", "kiss_icp", "matplotlib", "rerun", "gtsam")
for pkg in (mapping.estimation, mapping.evaluation):
    for m in pkgutil.iter_modules(pkg.__path__):
        importlib.import_module(pkg.__name__ + "." + m.name)
importlib.import_module("mapping.outputs.export")
importlib.import_module("mapping.pipeline")
importlib.import_module("mapping.outputs.recorder")
print("core", *sorted(h for h in heavy if h in sys.modules))
for m in pkgutil.iter_modules(mapping.commands.__path__):
    importlib.import_module("mapping.commands." + m.name)
print("commands", *sorted(h for h in heavy if h in sys.modules))
"""


def test_heavy_libraries_are_imported_only_where_used():
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True).stdout.split("\n")
    # the estimators, the evaluation, the file export, the scan loop and the null recorder import
    # none of open3d, KISS-ICP, matplotlib, rerun or GTSAM, and the commands none of them until they run
    # (a run with --no-record never loads rerun)
    assert out[0].split() == ["core"] and out[1].split() == ["commands"], out


SCIPY_PROBE = """
import sys
import mapping.commands.map_floorplan, mapping.evaluation.map_compare, mapping.evaluation.dynamics, sim_lidar.run
print(*sorted(m for m in ("scipy.sparse", "scipy.ndimage", "scipy.spatial") if m in sys.modules))
"""


def test_the_demo_modules_import_no_scipy_graph_image_or_spatial_modules():
    # path planning is the project's compiled Dijkstra and the distance transform OpenCV's
    # (sim_lidar.grid_search); the map comparison's nearest distances need no scipy.spatial either
    # (map_compare.nearest_distances; tests/test_demo_memory.py runs the demo and checks its process)
    out = subprocess.run([sys.executable, "-c", SCIPY_PROBE], capture_output=True, text=True, check=True).stdout
    assert out.split() == [], out
