"""Run the paper's four landmark experiments (same options as ``euclid-slam experiments``)."""

import sys

from mapping.cli import script_main

if __name__ == "__main__":
    sys.exit(script_main("mapping.commands.run_experiments"))
