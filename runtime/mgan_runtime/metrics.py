"""Image error metrics in gamma space: RMSE and SSIM (Wang et al. 2004).

SSIM uses the standard constants (Gaussian window sigma 1.5 truncated at 3.5 sigma,
K1 = 0.01, K2 = 0.03, data range 1, population covariances) and averages over channels and
pixels, which matches ``skimage.metrics.structural_similarity(..., gaussian_weights=True,
sigma=1.5, use_sample_covariance=False, data_range=1)``; it is computed with OpenCV's
Gaussian filter so that the runtime does not need scikit-image.
"""

from __future__ import annotations

import cv2
import numpy as np


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    """Root-mean-square difference of two images of equal shape."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"rmse: shapes differ: {list(a.shape)} vs {list(b.shape)}")
    return float(np.sqrt(np.mean((a - b) ** 2)))


def ssim(a: np.ndarray, b: np.ndarray, data_range: float = 1.0) -> float:
    """Mean structural similarity of two images ``[C, H, W]`` (or ``[H, W]``)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"ssim: shapes differ: {list(a.shape)} vs {list(b.shape)}")
    if a.ndim == 2:
        a, b = a[None], b[None]
    sigma = 1.5
    radius = int(3.5 * sigma + 0.5)
    ksize = (2 * radius + 1, 2 * radius + 1)
    c1 = (0.01 * data_range) ** 2
    c2 = (0.03 * data_range) ** 2
    vals = []
    for x, y in zip(a, b):
        def blur(z):
            return cv2.GaussianBlur(z, ksize, sigma, borderType=cv2.BORDER_REFLECT)
        mx, my = blur(x), blur(y)
        vx = blur(x * x) - mx * mx
        vy = blur(y * y) - my * my
        cxy = blur(x * y) - mx * my
        s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
        # like scikit-image, ignore the border where the window leaves the image
        vals.append(s[radius:-radius, radius:-radius].mean() if min(s.shape) > 2 * radius
                    else s.mean())
    return float(np.mean(vals))
