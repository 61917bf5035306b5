"""Score every moving-point gate on the same simulated runs (see mapping/commands/evaluate_gates.py)."""

from mapping.cli import script_main

raise SystemExit(script_main("mapping.commands.evaluate_gates"))
