"""Scan sources: the readers of logs and recorded runs, and the scan-source type the pipeline takes."""
