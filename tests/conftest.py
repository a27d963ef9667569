"""Pytest configuration: the gpu marker skips without CUDA, the needs_shared marker without
../shared; a seeded rng fixture."""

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
