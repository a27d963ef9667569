"""Pytest configuration: the gpu marker skips without CUDA, the needs_shared marker without
../shared; a seeded rng fixture; the root logger and torch's subnormal floats as they were,
after every test."""

import logging

import numpy as np
import pytest

from helpers import require_shared


def pytest_collection_modifyitems(config, items):
    try:
        import torch  # optional: the runtime's tests run without it
        has_cuda = torch.cuda.is_available()
    except ImportError:
        has_cuda = False
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords and not has_cuda:
            item.add_marker(skip)


def pytest_runtest_setup(item):
    for mark in item.iter_markers("needs_shared"):
        require_shared(*mark.args)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(autouse=True)
def root_logger_restored():
    """A CLI's ``main`` points the root logger at the stderr of its test (``setup_logging``);
    put the handlers back after the test, so that later tests never log to a closed stream."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


@pytest.fixture(autouse=True)
def denormals_kept():
    """``mgan-train`` and ``finish_cli`` flush subnormal floats for their whole process
    (``flush_denormals``); called in-process by a test, switch it off again afterwards, so
    that no later test's figures depend on the order the tests ran in."""
    yield
    import sys
    torch = sys.modules.get("torch")        # only where a test imported it
    if torch is not None:
        torch.set_flush_denormal(False)
