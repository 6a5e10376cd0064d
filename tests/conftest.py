import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")

import pytest  # noqa: E402


def pytest_addoption(parser):
    parser.addoption("--compile", action="store_true",
                     help="also run the torch.compile tests (each compiles for minutes on a CPU; "
                          "`make test-compile`, which CI runs after `make test`)")


def pytest_configure(config):
    config.addinivalue_line("markers", "compile: torch.compile tests, run only with --compile")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--compile"):
        return
    skip = pytest.mark.skip(reason="compiles for minutes on a CPU; run with --compile (make test-compile)")
    for item in items:
        if "compile" in item.keywords:
            item.add_marker(skip)
