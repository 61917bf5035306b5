"""Run the benchmark suite and print a table of figures and targets.

Usage: python scripts/bench.py [--quick | --full] [--json FILE]  (see --help)
"""

from mapping.cli import script_main

raise SystemExit(script_main("mapping.commands.bench"))
