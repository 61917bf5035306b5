from mapping.cli import script_main

raise SystemExit(script_main("mapping.commands.simulate"))
