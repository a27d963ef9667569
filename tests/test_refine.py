"""The numpy map-space refinement (L-BFGS-B with the analytic VJP)."""

import numpy as np
import pytest

from mgan_runtime.capture import load_capture
from mgan_runtime.errors import MganError
from mgan_runtime.mapio import load_maps
from mgan_runtime.maps import PAPER_CLAMPS
from mgan_runtime.refine import RefineConfig, refine_maps

from helpers import REPO

EXAMPLE = REPO / "examples" / "metalplates006"


@pytest.fixture(scope="module")
def example():
    return load_capture(EXAMPLE, 48), load_maps(EXAMPLE / "maps", 48)


def test_refine_reduces_the_image_error_and_respects_bounds(example):
    cap, gt = example
    start = gt.copy()
    start[0:3] = np.clip(start[0:3] + 0.3, -1, 1)     # albedo too bright
    start[5] = np.clip(start[5] + 0.3, -0.3, 1)       # too rough
    seen = []
    r = refine_maps(start, cap.select(range(7)), holdout=cap.select([7, 8]),
                    config=RefineConfig(iterations=40, prior_weight=0.0),
                    callback=lambda i, loss: seen.append((i, loss)))
    assert r.fit_rmse_after < 0.5 * r.fit_rmse_before
    assert r.holdout_rmse_after < r.holdout_rmse_before
    assert r.iterations == len(r.loss_history) == len(seen) > 0
    assert r.loss_history[-1] < r.loss_history[0]
    lo, hi = PAPER_CLAMPS.bounds()
    assert np.all(r.maps >= lo[:, None, None] - 1e-6) and np.all(r.maps <= hi[:, None, None] + 1e-6)
    # albedo and roughness moved back towards the truth
    assert np.abs(r.maps[0:3] - gt[0:3]).mean() < np.abs(start[0:3] - gt[0:3]).mean()


def test_prior_weight_keeps_maps_near_the_prior(example):
    cap, gt = example
    start = np.clip(gt + 0.2, -1, 1)
    free = refine_maps(start, cap, config=RefineConfig(iterations=15, prior_weight=0.0))
    held = refine_maps(start, cap, config=RefineConfig(iterations=15, prior_weight=100.0))
    assert np.abs(held.maps - start).mean() < np.abs(free.maps - start).mean()


def test_callback_can_stop(example):
    cap, gt = example

    def stop(i, loss):
        if i >= 3:
            raise StopIteration

    r = refine_maps(np.clip(gt + 0.2, -1, 1), cap, config=RefineConfig(iterations=50),
                    callback=stop)
    assert r.iterations == 3


def test_size_mismatch(example):
    cap, gt = example
    with pytest.raises(MganError, match="48x48"):
        refine_maps(gt[:, :32, :32], cap)
