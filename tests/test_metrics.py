"""Image metrics: SSIM equals scikit-image's Gaussian SSIM; RMSE."""

import cv2
import numpy as np
import pytest

from mgan_runtime.metrics import rmse, ssim


def test_ssim_matches_scikit_image(rng):
    skm = pytest.importorskip("skimage.metrics")
    a = np.stack([cv2.GaussianBlur(rng.uniform(0, 1, (40, 48)), (5, 5), 1) for _ in range(3)])
    b = np.clip(a + rng.normal(0, 0.05, a.shape), 0, 1)
    ref = skm.structural_similarity(a, b, gaussian_weights=True, sigma=1.5,
                                    use_sample_covariance=False, data_range=1, channel_axis=0)
    assert ssim(a, b) == pytest.approx(ref, abs=1e-9)
    assert ssim(a, a) == pytest.approx(1.0)
    assert ssim(a[0], b[0]) < 1


def test_rmse():
    a = np.zeros((3, 4, 4))
    assert rmse(a, a + 0.5) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="shapes differ"):
        rmse(a, a[:2])
