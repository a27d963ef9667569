"""Rectifying a photo onto the material plane through the full lens model."""

from __future__ import annotations

import cv2
import numpy as np

from .calibrate import Pose
from .config import SATURATION_LEVEL, Intrinsics, RectifyConfig


def turn_invariant(intr: Intrinsics) -> bool:
    """Whether a 90-degree turn of the photo leaves the camera model unchanged."""
    K, d = intr.K, intr.dist
    centred = (abs(K[0, 2] - (intr.width - 1) / 2) < 0.005 * intr.width
               and abs(K[1, 2] - (intr.height - 1) / 2) < 0.005 * intr.height)
    extra = d[5:] if d.size > 5 else np.zeros(0)
    return bool(centred and abs(K[0, 0] / K[1, 1] - 1) < 0.005 and np.all(np.abs(d[2:4]) < 1e-4)
                and np.all(extra == 0))


def offset_to_cv(offset, rotated: bool) -> np.ndarray:
    """User offset (x right, y up, z forward in the photo as displayed) -> OpenCV frame."""
    x, y, z = (float(v) for v in offset)
    if rotated:                     # the photo was turned 90 degrees clockwise to match
        x, y = y, -x
    return np.array([x, -y, z])


def _plane_grid(n: int, image_size: float, z: float) -> np.ndarray:
    t = ((np.arange(n, dtype=np.float64) + 0.5) / n - 0.5) * image_size
    x, y = np.meshgrid(t, -t)                                # row 0 is +y
    return np.stack([x, y, np.full_like(x, z)], -1)          # [n, n, 3]


def _project_grid(intr: Intrinsics, pose: Pose, n: int, image_size: float, z: float,
                  step: int = 16) -> np.ndarray:
    """Photo pixel coordinates of the plane points of an ``n x n`` rectified grid.

    The projection (homography then lens distortion) is smooth, so it is evaluated exactly
    every ``step`` pixels and interpolated linearly in between (error below 0.005 px for a
    phone lens; ``cv2.projectPoints`` on every pixel of a 2048 px grid takes seconds).

    Returns:
        float32 ``[n, n, 2]`` (u, v), pixel centres at integer coordinates.
    """
    k = -(-(n - 1) // step) + 1
    t = ((np.arange(k) * step + 0.5) / n - 0.5) * image_size
    x, y = np.meshgrid(t, -t)
    pts = np.stack([x, y, np.full_like(x, z)], -1).reshape(-1, 3)
    coarse = cv2.projectPoints(pts, np.array(pose.rvec), np.array(pose.tvec), intr.K,
                               intr.dist)[0].reshape(k, k, 2).astype(np.float32)
    i = np.arange(n, dtype=np.float32) / step
    mx, my = np.meshgrid(i, i)
    return cv2.remap(coarse, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def rectify_photo(photo: np.ndarray, intr: Intrinsics, pose: Pose, config: RectifyConfig
                  ) -> tuple[np.ndarray, float]:
    """Resample the photo onto the material plane: the orthographic working crop.

    Each output pixel's point on the material plane (z = -depth in the marker frame) is
    projected through the lens model into the photo and sampled bilinearly; when the photo is
    finer than the output, an ``s x s`` supersampled grid is area-averaged (s <= 4).

    Args:
        photo: float32 ``[3, H, W]`` RGB in [0, 1].
        intr, pose: camera and frame pose of this photo.
        config: size, depth, crop and resolution.

    Returns:
        ``(image, outside)``: float32 ``[3, R, R]`` and the fraction of its pixels that fall
        outside the photo (filled with 0).
    """
    R = config.resolution
    z = -config.depth
    # photo pixels per output pixel, measured on a coarse grid of the crop
    g = _plane_grid(9, config.image_size, z).reshape(-1, 3)
    step = config.image_size / R
    probe = np.concatenate([g, g + [step, 0, 0], g + [0, step, 0]])
    uv = cv2.projectPoints(probe, np.array(pose.rvec), np.array(pose.tvec), intr.K,
                           intr.dist)[0].reshape(3, -1, 2)
    scale = max(np.linalg.norm(uv[1] - uv[0], axis=1).max(),
                np.linalg.norm(uv[2] - uv[0], axis=1).max())
    ss = int(np.clip(np.ceil(scale - 0.05), 1, 4))            # supersampling factor
    uv = _project_grid(intr, pose, R * ss, config.image_size, z)
    h, w = photo.shape[1:]
    mx, my = uv[..., 0], uv[..., 1]
    inside = (mx >= -0.5) & (mx <= w - 0.5) & (my >= -0.5) & (my <= h - 0.5)
    out = np.empty((3, R, R), np.float32)
    for c in range(3):
        ch = cv2.remap(np.ascontiguousarray(photo[c], dtype=np.float32), mx, my,
                       cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out[c] = cv2.resize(ch, (R, R), interpolation=cv2.INTER_AREA) if ss > 1 else ch
    return out, float(1.0 - inside.mean())


def saturated_fraction(image: np.ndarray) -> float:
    """Fraction of pixels of ``[3, H, W]`` with a channel at or above ``SATURATION_LEVEL``."""
    return float(np.mean(np.max(image, axis=0) >= SATURATION_LEVEL))
