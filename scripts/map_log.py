"""Map a real 2D lidar log (CARMEN or GMapping .gfs): see ``mapping/commands/map_log.py``."""

from mapping.cli import script_main

raise SystemExit(script_main("mapping.commands.map_log"))
