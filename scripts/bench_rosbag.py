"""Time reading ROS bags against the CARMEN reader: see ``mapping/commands/bench_rosbag.py``."""

from mapping.cli import script_main

raise SystemExit(script_main("mapping.commands.bench_rosbag"))
