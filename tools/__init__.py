"""Analysis and device helpers of warpmag: each script runs as ``python tools/<name>.py``."""
