"""The bottom of the import graph: SE(2) poses and angles, the exception tree, atomic file writes."""
