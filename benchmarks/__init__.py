"""Benchmarks of warpmag: each script runs as ``python benchmarks/<name>.py`` (see harness.py)."""
