"""Outputs: the rerun recording, map and trajectory files, configuration files."""
