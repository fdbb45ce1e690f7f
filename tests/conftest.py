"""pytest set-up: every test that takes ``device`` runs once per requested Warp device.

CPU is the default (CI has no GPU); ``pytest --device cuda:0`` runs the same tests on a GPU.
"""

import os

import pytest

os.environ.setdefault("WARPMAG_QUIET", "1")


def pytest_addoption(parser):
    parser.addoption(
        "--device",
        action="append",
        default=None,
        help="Warp device(s) to test, e.g. --device cpu --device cuda:0 (default: cpu)",
    )


def pytest_generate_tests(metafunc):
    if "device" in metafunc.fixturenames:
        devices = metafunc.config.getoption("device") or ["cpu"]
        metafunc.parametrize("device", devices, scope="session")


def pytest_configure(config):
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
