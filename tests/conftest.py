"""Pytest configuration: the gpu marker skips without CUDA, the needs_shared marker without
../shared; a seeded rng fixture; the root logger as it was after every test."""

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
