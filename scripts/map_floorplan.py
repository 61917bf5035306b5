"""Simulate a 2D lidar run through a floor plan, map it, and compare the map with the true one.

Usage: python scripts/map_floorplan.py lab.png [--gate adaptive] [--out DIR] ...  (see --help)
"""

from mapping.cli import script_main

raise SystemExit(script_main("mapping.commands.map_floorplan"))
