"""Compare a constructed map with the true floor plan (same as ``euclid-slam compare``)."""

from mapping.cli import script_main

raise SystemExit(script_main("mapping.commands.compare_maps"))
