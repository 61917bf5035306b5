"""Score a trajectory with the Freiburg relations metric (same as ``euclid-slam relations``)."""

from mapping.cli import script_main

raise SystemExit(script_main("mapping.commands.relations_error"))
