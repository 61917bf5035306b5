"""Reproduce the real-log tables of BENCHMARKS.md: see ``mapping/commands/bench_logs.py``."""

from mapping.cli import script_main

raise SystemExit(script_main("mapping.commands.bench_logs"))
