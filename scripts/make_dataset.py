"""Generate the paper's landmark benchmark datasets (same options as ``euclid-slam dataset``)."""

import sys

from mapping.cli import script_main

if __name__ == "__main__":
    sys.exit(script_main("mapping.commands.dataset"))
