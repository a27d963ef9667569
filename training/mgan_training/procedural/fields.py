"""The building blocks of the families: noise fields, normals from heights, cell patterns, colour draws."""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from mgan_runtime.maps import srgb_to_linear


def normals_from_height(height_cm: np.ndarray, pitch_cm: float, strength: float = 1.0
                        ) -> np.ndarray:
    """Unit normals of a height field.

    Args:
        height_cm: float ``[S, S]`` height in cm (image rows downwards).
        pitch_cm: pixel size in cm (patch width / S), so slopes are physical.
        strength: multiplier of the slopes (1 is the true relief).

    Returns:
        float32 ``[3, S, S]`` unit normals in the maps frame (+x right, +y up, z > 0).
    """
    h = np.asarray(height_cm, np.float32)
    scale = strength / (8.0 * pitch_cm)                      # Sobel 3x3 sums to 8 x derivative
    dx = cv2.Sobel(h, cv2.CV_32F, 1, 0, ksize=3, scale=scale, borderType=cv2.BORDER_REFLECT)
    drow = cv2.Sobel(h, cv2.CV_32F, 0, 1, ksize=3, scale=scale, borderType=cv2.BORDER_REFLECT)
    # n ~ (-dh/dx, -dh/dy, 1) with y up = -row: -dh/dy = +dh/drow
    inv = 1.0 / np.sqrt(dx * dx + drow * drow + 1.0)
    return np.stack([-dx * inv, drow * inv, inv]).astype(np.float32)


def noise_fields(rng: np.random.Generator, size: int, count: int = 1, *, slope: float = 1.5,
                 fmin: float = 1.0, fmax: float | None = None, streak_angle: float | None = None,
                 streak_sigma: float = 2.0) -> np.ndarray:
    """Gaussian random fields with a power-law spectrum (fractal noise), one inverse FFT each.

    Frequencies are in cycles per patch, so a field has the same look at every resolution.

    Args:
        rng: the random generator.
        size: side S in pixels.
        count: number of independent fields.
        slope: amplitude falls as f^-slope (1: rough, 2: smooth).
        fmin: frequencies below this get the amplitude of ``fmin`` (sets the largest blobs).
        fmax: soft cut-off (Gaussian) in cycles per patch; ``None`` keeps all up to Nyquist.
        streak_angle: if set, the field is streaked along this direction (radians, image
            coordinates: 0 along +column, pi/2 along +row): frequencies along it are damped.
        streak_sigma: width of that damping, cycles per patch (small: long streaks).

    Returns:
        float32 ``[count, S, S]``, each field with zero mean and unit standard deviation.
    """
    fr = (np.fft.fftfreq(size) * size).astype(np.float32)[:, None]      # [S, 1]
    fc = (np.fft.rfftfreq(size) * size).astype(np.float32)[None, :]     # [1, S/2+1]
    f = np.sqrt(fr * fr + fc * fc)
    amp = np.maximum(f, fmin) ** np.float32(-slope)
    amp[0, 0] = 0.0
    if fmax is not None:
        amp *= np.exp(-(f / np.float32(fmax)) ** 2)
    if streak_angle is not None:
        along = fc * np.float32(math.cos(streak_angle)) + fr * np.float32(math.sin(streak_angle))
        amp *= np.exp(-(along / np.float32(streak_sigma)) ** 2)
    # random spectrum as interleaved float32 pairs (no complex128 detour); uniform coefficients
    # are 6x cheaper to draw than normal ones, and the field is Gaussian anyway (a sum of
    # many independent terms)
    pairs = rng.random((count, size, size // 2 + 1, 2), dtype=np.float32)
    pairs -= np.float32(0.5)
    spec = pairs.view(np.complex64)[..., 0]
    spec *= amp
    out = np.fft.irfft2(spec, s=(size, size)).astype(np.float32, copy=False)
    out -= out.mean(axis=(1, 2), keepdims=True)
    out /= out.std(axis=(1, 2), keepdims=True) + np.float32(1e-12)
    return out


def smoothstep(e0, e1, x):
    """Hermite step from 0 at ``e0`` to 1 at ``e1`` (``3t² - 2t³`` of the clipped ramp)."""
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def blur(img: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur with reflected borders (``img`` as is below 0.05 px)."""
    if sigma_px <= 0.05:
        return img
    return cv2.GaussianBlur(img, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)


def cavity(h: np.ndarray, sigma_px: float) -> np.ndarray:
    """Local concavity in [-1, 1]-ish: negative in crevices, positive on ridges."""
    c = h - blur(h, sigma_px)
    return c / (np.abs(c).max() + 1e-12)


def hsv(rng: np.random.Generator, h, s, v) -> np.ndarray:
    """A random colour, linear RGB float32 ``[3]``; each of h, s, v is a (lo, hi) range."""
    hh = rng.uniform(*h) % 1.0
    rgb = colorsys.hsv_to_rgb(hh, rng.uniform(*s), rng.uniform(*v))
    return srgb_to_linear(np.array(rgb, np.float32))


def vary(color: np.ndarray, rng: np.random.Generator, n: int, value: float, tint: float
         ) -> np.ndarray:
    """``n`` variations ``[n, 3]`` of a linear colour: brightness +-value, per-channel +-tint."""
    v = 1.0 + value * rng.uniform(-1, 1, (n, 1))
    t = 1.0 + tint * rng.uniform(-1, 1, (n, 3))
    return np.clip(color[None] * v * t, 0.0, 1.0).astype(np.float32)


def lerp(a, b, t):
    """``a + (b - a) · t``."""
    return a + (b - a) * t


def chw(color: np.ndarray, field_: np.ndarray) -> np.ndarray:
    """Colour ``[3]`` times a scalar field ``[S, S]`` -> ``[3, S, S]``."""
    return color.reshape(3, 1, 1) * field_[None]


def coords(size: int, width_cm: float):
    """Pixel-centre positions in cm: x ``[1, S]`` along columns, y ``[S, 1]`` along rows."""
    t = ((np.arange(size, dtype=np.float32) + 0.5) / size * width_cm)
    return t[None, :], t[:, None]


@dataclass
class Layers:
    """What a family function returns (a working record of linear quantities)."""

    albedo: np.ndarray        # [3, S, S] linear diffuse albedo
    height: np.ndarray        # [S, S] cm
    rough: np.ndarray         # [S, S] linear roughness rho
    spec: np.ndarray          # [3, S, S] or [S, S] (grey) linear F0
    width_cm: float
    strength: float = 1.0
    masks: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)


def cell_table(rng, ids_r, ids_c, k):
    """Random values ``[..., k]`` per cell of integer ids (rows, columns)."""
    r0, c0 = int(ids_r.min()), int(ids_c.min())
    table = rng.random((int(ids_r.max()) - r0 + 1, int(ids_c.max()) - c0 + 1, k),
                       dtype=np.float32)
    return table[ids_r - r0, ids_c - c0]


def grid(size, width_cm, cell_w, cell_h, row_offsets, warp):
    """Running-bond grid: per-pixel distance to the nearest cell edge (cm) and cell ids.

    ``row_offsets[row % len]`` is the horizontal shift of each row in cell widths; ``warp`` is
    ``(dx, dy)`` in cm added to the coordinates (irregular laying).
    """
    x, y = coords(size, width_cm)
    x = x + warp[0]
    y = y + warp[1]
    v = y / np.float32(cell_h)
    fv = v - np.floor(v)
    row = np.floor(v).astype(np.int32)
    u = x / np.float32(cell_w) + row_offsets[row % len(row_offsets)]
    fu = u - np.floor(u)
    col = np.floor(u).astype(np.int32)
    d = np.minimum(np.minimum(fu, 1 - fu) * np.float32(cell_w),
                   np.minimum(fv, 1 - fv) * np.float32(cell_h))
    return d, row, col, fu, fv


def voronoi(size: int, points: np.ndarray):
    """Labels of the nearest seed ``[S, S]`` int32 and distance (px) to the nearest cell edge.

    Args:
        points: float ``[K, 2]`` seed positions (column, row) in pixels.
    """
    seeds = np.full((size, size), 255, np.uint8)
    pts = np.clip(np.round(points).astype(np.int32), 0, size - 1)
    seeds[pts[:, 1], pts[:, 0]] = 0
    _, labels = cv2.distanceTransformWithLabels(seeds, cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    edge = np.zeros((size, size), np.uint8)
    edge[:, 1:] |= labels[:, 1:] != labels[:, :-1]
    edge[1:, :] |= labels[1:, :] != labels[:-1, :]
    dist = cv2.distanceTransform(np.where(edge > 0, 0, 255).astype(np.uint8), cv2.DIST_L2, 5)
    return labels.astype(np.int32), dist.astype(np.float32)


def label_values(rng, labels, k):
    """Random values ``[..., k]`` per integer label."""
    table = rng.random((int(labels.max()) + 1, k), dtype=np.float32)
    return table[labels]


def transpose(L: Layers) -> None:
    """Mirror the fields across the diagonal (before normals are derived, so it stays exact)."""
    L.albedo = np.ascontiguousarray(np.swapaxes(L.albedo, -1, -2))
    L.height = np.ascontiguousarray(L.height.T)
    L.rough = np.ascontiguousarray(np.swapaxes(L.rough, -1, -2))
    L.spec = np.ascontiguousarray(np.swapaxes(L.spec, -1, -2))
    L.masks = {k: np.ascontiguousarray(v.T) for k, v in L.masks.items()}
    L.params["transposed"] = True


def scratch_mask(rng, S, count, direction, spread, max_len):
    """Float ``[S, S]`` mask of anti-aliased random line scratches."""
    canvas = np.zeros((S, S), np.uint8)
    sub = 4                                                     # fixed-point bits of cv2.line
    for _ in range(count):
        ang = direction + rng.normal(0, spread) if direction is not None \
            else rng.uniform(0, math.pi)
        length = rng.uniform(0.05, 1.0) ** 2 * max_len * S
        cx, cy = rng.uniform(-0.1, 1.1, 2) * S
        dx, dy = math.cos(ang) * length / 2, math.sin(ang) * length / 2
        p0 = (int((cx - dx) * (1 << sub)), int((cy - dy) * (1 << sub)))
        p1 = (int((cx + dx) * (1 << sub)), int((cy + dy) * (1 << sub)))
        cv2.line(canvas, p0, p1, int(rng.integers(30, 200)), 1, cv2.LINE_AA, sub)
    return canvas.astype(np.float32) / 255.0
