"""Test helpers shared by the test suite and by people checking a device."""

from __future__ import annotations

import warp as wp


def get_test_devices() -> list[str]:
    """Return the Warp devices to test on: ``cpu`` plus ``cuda:0`` when CUDA is available."""
    wp.init()
    devices = ["cpu"]
    if wp.is_cuda_available():
        devices.append("cuda:0")
    return devices
