"""Synthetic raw photos of a material inside the frame, for tests and benchmarks."""

from __future__ import annotations

import math

import cv2
import numpy as np

from .. import markers
from ..capture import DEFAULT_LIGHT_POWER
from ..maps import GAMMA
from .calibrate import Pose
from .config import Intrinsics


def look_at(camera: np.ndarray, target=(0.0, 0.0, 0.0), roll_deg: float = 0.0) -> Pose:
    """The pose of a camera at ``camera`` (marker frame, cm) looking at ``target``.

    The photo's up direction is the frame's +y (tags 0-4 at the top) turned by ``roll_deg``.

    Returns:
        :class:`Pose` with zero errors.
    """
    c = np.asarray(camera, np.float64)
    fwd = np.asarray(target, np.float64) - c
    fwd /= np.linalg.norm(fwd)
    up = np.array([-math.sin(math.radians(roll_deg)), math.cos(math.radians(roll_deg)), 0.0])
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])                # rows: camera x, y, z in the frame
    t = -R @ c
    return Pose(tuple(map(float, cv2.Rodrigues(R)[0].ravel())), tuple(map(float, t)), 0.0, 0.0)


def simulate_photo(intr: Intrinsics, pose: Pose, size: float, depth: float,
                   material: np.ndarray, material_extent: float, opening: float | None = None,
                   light_power: float = DEFAULT_LIGHT_POWER, supersample: int = 2,
                   paper_albedo: float = 0.8, ink_albedo: float = 0.03) -> np.ndarray:
    """A raw flash photo of the printed frame and a material, through a distorted pinhole.

    The frame is printed paper at z = 0 (marker frame); the material is seen through a square
    opening of side ``opening`` cm centred in it, on the plane z = -depth. ``material`` is the
    material's gamma-encoded appearance over ``material_extent`` cm as rendered (for instance
    by :func:`mgan_runtime.render.render_flash`) for the flash at this camera's centre in the
    capture frame, which makes the warp exact for a collocated flash. The paper is Lambertian,
    lit by the same point flash (``light_power``, 1/d^2). Each photo pixel averages
    ``supersample^2`` rays.

    Args:
        intr, pose: the camera and the frame's pose.
        size, depth: the frame side and the material's depth below the paper, cm.
        material: float32 ``[3, M, M]`` gamma image of the material plane.
        material_extent: its side, cm (centred on the frame).
        opening: side of the window showing the material, cm (default 0.75 * size).

    Returns:
        float32 ``[3, H, W]`` in [0, 1], H, W = ``intr.height``, ``intr.width``.
    """
    opening = 0.75 * size if opening is None else opening
    W, H, ss = intr.width, intr.height, int(supersample)
    shape = (H * ss, W * ss)
    # the ray geometry is smooth: trace it exactly every g fine pixels, interpolate between
    g = 4
    cw, ch = -(-shape[1] // g), -(-shape[0] // g)
    u = ((np.arange(cw) + 0.5) * g - 0.5 + 0.5) / ss - 0.5      # fine pixel centre -> photo px
    v = ((np.arange(ch) + 0.5) * g - 0.5 + 0.5) / ss - 0.5
    uu, vv = np.meshgrid(u, v)
    pix = np.stack([uu, vv], -1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    xn = cv2.undistortPoints(pix, intr.K, intr.dist, criteria=crit).reshape(-1, 2)
    R, t = pose.R, pose.t
    c = -R.T @ t
    d = np.concatenate([xn, np.ones((len(xn), 1))], 1) @ R          # R^T [x, y, 1]
    s0 = -c[2] / d[:, 2:3]
    s1 = (-depth - c[2]) / d[:, 2:3]
    p0 = c + s0 * d                                                  # on the paper
    p1 = c + s1 * d                                                  # on the material
    r0 = p0 - c
    shade = light_power / math.pi * np.abs(r0[:, 2]) / np.linalg.norm(r0, axis=1) ** 3
    shade[s0[:, 0] <= 0] = 0.0
    coarse = np.stack([p0[:, 0], p0[:, 1], p1[:, 0], p1[:, 1], shade], 1)
    coarse = coarse.reshape(ch, cw, 5).astype(np.float32)
    fine = [cv2.resize(np.ascontiguousarray(coarse[..., k]), (cw * g, ch * g),
                       interpolation=cv2.INTER_LINEAR)[:shape[0], :shape[1]] for k in range(5)]
    x0, y0, x1, y1, shade = fine
    half = opening / 2
    seen = (np.abs(x1) < half) & (np.abs(y1) < half)
    if depth >= 0:
        seen &= (np.abs(x0) < half) & (np.abs(y0) < half)

    # canvas finer than the rays, with tag edges on whole pixels (px_per_cm * size / 18 whole)
    ppc = float(np.clip(2.0 * ss * intr.K[0, 0] / max(abs(t[2]), 1e-6), 20.0, 300.0))
    unit = size / markers.GRID_UNITS
    ppc = math.ceil(ppc * unit) / unit
    canvas = markers.draw_frame(size, ppc, margin_cm=0.3 * size, crop=0.0)
    n = canvas.shape[0]
    albedo = ink_albedo + (paper_albedo - ink_albedo) * canvas.astype(np.float32) / 255.0
    paper = cv2.remap(albedo, x0 * ppc + (n / 2 - 0.5), -y0 * ppc + (n / 2 - 0.5),
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.3)
    paper = np.clip(paper * shade, 1e-6, 1.0) ** (1 / GAMMA)

    m = material.shape[-1]
    mat = np.ascontiguousarray(np.transpose(material, (1, 2, 0)), dtype=np.float32)
    k = m / material_extent
    out = cv2.remap(mat, x1 * k + (m / 2 - 0.5), -y1 * k + (m / 2 - 0.5), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    for ch_ in range(3):
        out[..., ch_] = np.where(seen, out[..., ch_], paper)
    if ss > 1:
        out = cv2.resize(out, (W, H), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(np.transpose(np.clip(out, 0, 1), (2, 0, 1)))
