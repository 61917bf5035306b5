"""Command implementations behind ``euclid-slam SUBCOMMAND`` and ``scripts/*.py``.

Each module defines ``add_arguments(parser)`` and ``run(args) -> int``; ``mapping.cli`` wires them.
"""
