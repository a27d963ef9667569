"""Numpy GGX flash renderer: the reference implementation of the toolkit's image model.

The model is that of the official MaterialGAN code (reference section 2), term for term:

* geometry: orthographic rectified images of the plane z = 0 (cm), pixel (i, j) at
  x = ((j + 0.5) / W - 0.5) S, y = -((i + 0.5) / H - 0.5) S; point camera and point light;
* BRDF: f = albedo / pi (1 - F0) + D F G / (4 n.v n.l + 1e-6) with
  D = a^2 / (pi ((n.h)^2 (a^2 - 1) + 1)^2 + 1e-6), a = rho^2 (GGX; 1 - (n.h)^2 is computed
  as |n x h|^2, which is exact in float32 near the highlight),
  F = F0 + (1 - F0) 2^((-5.55473 v.h - 6.98316) v.h) (Schlick, spherical-Gaussian form),
  G = G1(n.v) G1(n.l), G1(c) = c / (c (1 - k) + k), k = a / 2 + 1e-6 (Smith-Schlick);
  all dot products clamped at 0;
* light: L = I f (n.l) / d^2, d in cm;
* output: clamp(L, 1e-6, 1) ** (1 / 2.2).

The renderer draws the maps it is given: by default it clamps only to the valid encoding range
[-1, 1] (``M.FULL_RANGE``). A generator's output clamps (the paper's roughness >= -0.3, the
newer code's [-0.5, 0.5]) are applied by whoever decodes the generator, or on request with
``clamps=``. The normal's z is computed as in :func:`mgan_runtime.maps.normal_z2`.

``mgan_training.render`` is the torch twin with the same functions and signatures; a test
holds the two equal to 1e-5. :func:`render_flash_vjp` gives the exact vector-Jacobian product
with respect to the maps, which the numpy optimizer (``mgan-render refine``) uses.
"""

from __future__ import annotations

import numpy as np

from . import maps as M
from .errors import CaptureError, MapsError

EPS = 1e-6                   # the official epsilon in D, G (k) and the specular denominator
FRESNEL_A = -5.55473         # Schlick spherical-Gaussian exponent: 2^((A v.h + B) v.h)
FRESNEL_B = -6.98316
OUT_MIN = 1e-6               # linear clamp before the gamma curve
INV_PI = 1.0 / np.pi


def pixel_positions(height: int, width: int, image_size: float, dtype=np.float32):
    """World x of each column ``[W]`` and y of each row ``[H]`` (cm) of a rectified image."""
    x = ((np.arange(width, dtype=np.float64) + 0.5) / width - 0.5) * image_size
    y = -((np.arange(height, dtype=np.float64) + 0.5) / height - 0.5) * image_size
    return x.astype(dtype), y.astype(dtype)


def _check_inputs(maps, camera_pos, light_pos, light_power, image_size):
    maps = M.check_maps(maps)
    squeeze = maps.ndim == 3
    if squeeze:
        maps = maps[None]
    dtype = maps.dtype
    cam = np.asarray(camera_pos, np.float64).reshape(-1, 3)
    light = np.asarray(light_pos, np.float64).reshape(-1, 3)
    if cam.shape != light.shape:
        raise CaptureError(f"render: {len(cam)} camera positions but {len(light)} light "
                           f"positions")
    n = len(cam)
    if maps.shape[0] not in (1, n):
        raise MapsError(f"render: {maps.shape[0]} materials for {n} views (expected 1 or {n})")
    power = np.broadcast_to(np.asarray(light_power, np.float64), (3,))
    if not (np.isfinite(image_size) and image_size > 0):
        raise CaptureError(f"render: image size must be > 0 cm, found {image_size}")
    return maps, squeeze, dtype, cam, light, power


class FlashGeometry:
    """Per-view direction fields ``[N, 1, H, W]`` (components as separate arrays),
    independent of the material: make it once with :func:`flash_geometry` for fixed views."""

    def __init__(self, cam, light, height, width, image_size, dtype):
        px, py = pixel_positions(height, width, image_size, dtype)
        px = px.reshape(1, 1, 1, width)
        py = py.reshape(1, 1, height, 1)

        def unit(pos):
            pos = pos.astype(dtype)
            dx = pos[:, 0].reshape(-1, 1, 1, 1) - px           # [N, 1, 1, W]
            dy = pos[:, 1].reshape(-1, 1, 1, 1) - py           # [N, 1, H, 1]
            dz = pos[:, 2].reshape(-1, 1, 1, 1)                # [N, 1, 1, 1]
            d2 = dx * dx + dy * dy + dz * dz                   # [N, 1, H, W]
            inv = np.sqrt(d2)
            np.divide(1, inv, out=inv)
            return dx * inv, dy * inv, dz * inv, d2

        self.num_views, self.shape = len(cam), (height, width)
        self.vx, self.vy, self.vz, d2 = unit(cam)
        self.collocated = np.array_equal(cam, light)
        if self.collocated:
            # l = v = h exactly, v.h = 1: the Schlick weight is one constant
            self.lx, self.ly, self.lz = self.hx, self.hy, self.hz = self.vx, self.vy, self.vz
            self.fresnel_w = dtype(np.exp2(FRESNEL_A + FRESNEL_B))   # one scalar for all
        else:
            self.lx, self.ly, self.lz, d2 = unit(light)
            hx, hy, hz = self.vx + self.lx, self.vy + self.ly, self.vz + self.lz
            inv_h = 1.0 / np.maximum(np.sqrt(hx * hx + hy * hy + hz * hz), dtype(1e-12))
            self.hx, self.hy, self.hz = hx * inv_h, hy * inv_h, hz * inv_h
            vh = np.maximum(self.vx * self.hx + self.vy * self.hy + self.vz * self.hz, 0.0)
            # Schlick weight 2^((A v.h + B) v.h); F = F0 + (1 - F0) w
            self.fresnel_w = np.exp2((dtype(FRESNEL_A) * vh + dtype(FRESNEL_B)) * vh)
        np.divide(1, d2, out=d2)
        self.inv_d2 = d2


def flash_geometry(camera_pos, light_pos, image_size: float, height: int, width: int,
                   dtype=np.float32) -> FlashGeometry:
    """Direction fields of fixed views for ``render_flash(..., geometry=...)``."""
    cam = np.asarray(camera_pos, np.float64).reshape(-1, 3)
    light = np.asarray(light_pos, np.float64).reshape(-1, 3)
    if cam.shape != light.shape:
        raise CaptureError(f"render: {len(cam)} camera positions but {len(light)} light "
                           f"positions")
    return FlashGeometry(cam, light, height, width, float(image_size), np.dtype(dtype).type)


def _forward_backward(maps, cam, light, power, image_size, clamps, linear, grad_out,
                      geometry=None):
    """Shared forward pass; with ``grad_out`` also the VJP with respect to ``maps``."""
    dtype = maps.dtype
    B, _, H, W = maps.shape
    g = geometry if geometry is not None else \
        FlashGeometry(cam, light, H, W, image_size, dtype.type)
    f = dtype.type
    t = M.clamp(maps, clamps) if clamps is not None else maps

    # decode (as mgan_runtime.maps.decode, keeping intermediates for the backward pass)
    base_d = np.maximum((t[:, M.ALBEDO] + f(1)) * f(0.5), f(0))      # [B, 3, H, W]
    base_s = np.maximum((t[:, M.SPECULAR] + f(1)) * f(0.5), f(0))
    base_r = np.maximum((t[:, M.ROUGHNESS] + f(1)) * f(0.5), f(0))   # [B, 1, H, W]
    albedo = np.power(base_d, f(M.GAMMA))
    f0 = np.power(base_s, f(M.GAMMA))
    rho = np.power(base_r, f(M.GAMMA))
    alpha = rho * rho
    a2 = alpha * alpha
    ux, uy = t[:, 3:4], t[:, 4:5]
    r2 = ux * ux + uy * uy
    nx, ny, nz, uz, inv_u = M.normal_parts(ux, uy)             # inv_u = 1 / |(x, y, z)|

    ndv = nx * g.vx + ny * g.vy + nz * g.vz                    # [N, 1, H, W]
    nv = np.maximum(ndv, f(0))
    if g.collocated:
        ndl = ndh = ndv
        nl = nv
    else:
        ndl = nx * g.lx + ny * g.ly + nz * g.lz
        ndh = nx * g.hx + ny * g.hy + nz * g.hz
        nl = np.maximum(ndl, f(0))
    # 1 - (n.h)^2 as |n x h|^2: the same quantity without the float32 cancellation near the
    # highlight, where the GGX lobe of a glossy material is steep (both renderers do this).
    cx = ny * g.hz - nz * g.hy
    cy = nz * g.hx - nx * g.hz
    cz = nx * g.hy - ny * g.hx
    front = ndh > 0
    s2 = cx * cx                                               # sin^2 of the half angle
    s2 += cy * cy
    s2 += cz * cz
    all_front = bool(front.all())
    if not all_front:
        s2[~front] = f(1)                                      # n.h clamped to 0: (.) = 1
    bb = s2 * (f(1) - a2) + a2                                 # (n.h)^2 (a^2 - 1) + 1
    den = f(np.pi) * bb * bb + f(EPS)
    D = a2 / den
    k = alpha * f(0.5) + f(EPS)
    one_k = f(1) - k
    dv = nv * one_k + k
    g1v = nv / dv
    if g.collocated:
        dl, g1l = dv, g1v
        G = g1v * g1v
        Q = f(4) * (nv * nv) + f(EPS)
    else:
        dl = nl * one_k + k
        g1l = nl / dl
        G = g1v * g1l
        Q = f(4) * nv * nl + f(EPS)
    S = D * G / Q                                              # [N, 1, H, W]
    w = g.fresnel_w
    F = f0 + (f(1) - f0) * w                                   # [N or B, 3, H, W]
    kd = albedo * (f(1) - f0) * f(INV_PI)
    fr = S * F
    fr += kd                                                   # [N, 3, H, W]
    Ipow = power.astype(dtype).reshape(1, 3, 1, 1)
    geo = nl * g.inv_d2                                        # [N, 1, H, W]
    L = fr * geo
    L *= Ipow
    if linear:
        out = L
    else:
        Lc = np.clip(L, f(OUT_MIN), f(1), out=L if grad_out is None else None)
        out = np.power(Lc, f(1 / M.GAMMA), out=Lc if grad_out is None else None)
    if grad_out is None:
        return out, None

    # ---- backward -------------------------------------------------------------------------
    go = np.asarray(grad_out(out) if callable(grad_out) else grad_out, dtype)
    if linear:
        gL = go
    else:
        mask = (L >= f(OUT_MIN)) & (L <= f(1))
        gL = np.where(mask, go * f(1 / M.GAMMA) * out / Lc, f(0))
    gfr = gL * (Ipow * geo)                                    # [N, 3, H, W]
    g_nl = np.sum(gL * fr * Ipow, axis=1, keepdims=True) * g.inv_d2
    g_albedo = gfr * (f(1) - f0) * f(INV_PI)
    g_f0 = gfr * (S * (f(1) - w) - albedo * f(INV_PI))
    gS = np.sum(gfr * F, axis=1, keepdims=True)
    gD = gS * G / Q
    gG = gS * D / Q
    gQ = -gS * S / Q
    g_nv = gQ * f(4) * nl
    g_nl = g_nl + gQ * f(4) * nv
    g_nv = g_nv + gG * g1l * k / (dv * dv)
    g_nl = g_nl + gG * g1v * k / (dl * dl)
    gk = gG * (g1l * (-nv * (f(1) - nv) / (dv * dv)) + g1v * (-nl * (f(1) - nl) / (dl * dl)))
    dD_dbb = -a2 * f(2 * np.pi) * bb / (den * den)
    dD_da2 = f(1) / den + dD_dbb * (f(1) - s2)
    g_s2 = gD * dD_dbb * (f(1) - a2)
    if not all_front:
        g_s2[~front] = f(0)
    g_alpha = gD * dD_da2 * f(2) * alpha + gk * f(0.5)
    g_rho = g_alpha * f(2) * rho

    # dot-product clamps, then the normal: g_n = sum of g_dot * direction, plus
    # d|n x h|^2 / dn = 2 h x (n x h)
    g_ndv = np.where(ndv >= 0, g_nv, f(0))
    two_gs2 = f(2) * g_s2
    gnx = two_gs2 * (g.hy * cz - g.hz * cy)
    gny = two_gs2 * (g.hz * cx - g.hx * cz)
    gnz = two_gs2 * (g.hx * cy - g.hy * cx)
    if g.collocated:
        g_ndv = g_ndv + np.where(ndv >= 0, g_nl, f(0))
        gnx += g_ndv * g.vx
        gny += g_ndv * g.vy
        gnz += g_ndv * g.vz
    else:
        g_ndl = np.where(ndl >= 0, g_nl, f(0))
        gnx += g_ndv * g.vx + g_ndl * g.lx
        gny += g_ndv * g.vy + g_ndl * g.ly
        gnz += g_ndv * g.vz + g_ndl * g.lz

    def per_material(x):
        return x if B == x.shape[0] else np.sum(x, axis=0, keepdims=True)

    gnx, gny, gnz = per_material(gnx), per_material(gny), per_material(gnz)
    ndotg = nx * gnx + ny * gny + nz * gnz
    gux = (gnx - nx * ndotg) * inv_u
    guy = (gny - ny * ndotg) * inv_u
    guz = (gnz - nz * ndotg) * inv_u
    # z depends on x, y only inside the clamp (x^2 + y^2 < 1 - 1e-6)
    inside = (f(1) - r2) > f(M.NORMAL_Z2_MIN)
    dz = np.where(inside, -guz / np.maximum(uz, f(1e-12)), f(0))
    gx = gux + dz * ux
    gy = guy + dz * uy

    def d_gamma(base):                                         # d/dt ((t + 1) / 2)^2.2
        return f(0.5 * M.GAMMA) * np.power(base, f(M.GAMMA - 1))

    grad = np.empty_like(t)
    grad[:, M.ALBEDO] = per_material(g_albedo) * d_gamma(base_d)
    grad[:, 3:4] = gx
    grad[:, 4:5] = gy
    grad[:, M.ROUGHNESS] = per_material(g_rho) * d_gamma(base_r)
    grad[:, M.SPECULAR] = per_material(g_f0) * d_gamma(base_s)
    if clamps is not None:
        lo, hi = clamps.bounds()
        lo = lo.reshape(1, 9, 1, 1)
        hi = hi.reshape(1, 9, 1, 1)
        grad = np.where((maps >= lo) & (maps <= hi), grad, f(0))
    return out, grad


def _check_geometry(geometry, maps, n):
    if geometry is not None and (geometry.num_views != n or
                                 geometry.shape != tuple(maps.shape[2:])):
        raise MapsError(f"render: the geometry is for {geometry.num_views} views of "
                        f"{geometry.shape}, not {n} views of {tuple(maps.shape[2:])}")


def render_flash(maps: np.ndarray, camera_pos, light_pos, light_power, image_size: float, *,
                 clamps: M.Clamps | None = M.FULL_RANGE, linear: bool = False,
                 geometry: FlashGeometry | None = None) -> np.ndarray:
    """Render a material under point-light (flash) views.

    Args:
        maps: ``[1, 9, H, W]`` (one material for all views), ``[N, 9, H, W]`` (one per view)
            or ``[9, H, W]``; values in [-1, 1]. float64 input gives float64 output.
        camera_pos: ``[N, 3]`` camera centres, cm.
        light_pos: ``[N, 3]`` light positions, cm (equal to ``camera_pos`` for a flash).
        light_power: scalar or ``[3]`` intensity per RGB channel (1500 for a phone flash).
        image_size: width of the material, cm.
        clamps: ranges applied to the maps first (default: [-1, 1] for every channel; a
            preset such as ``M.PAPER_CLAMPS`` changes the material; ``None``: no clamping).
        linear: return the linear radiance (not clamped) instead of the gamma image.
        geometry: :func:`flash_geometry` of these views, to skip recomputing it (it must
            match ``camera_pos``, ``light_pos``, ``image_size`` and the maps' size).

    Returns:
        float32 ``[N, 3, H, W]``: clamp(L, 1e-6, 1) ** (1/2.2) in [0.0019, 1], or linear L.
    """
    maps, _, _, cam, light, power = _check_inputs(maps, camera_pos, light_pos, light_power,
                                                  image_size)
    _check_geometry(geometry, maps, len(cam))
    out, _ = _forward_backward(maps, cam, light, power, float(image_size), clamps, linear, None,
                               geometry)
    return out


def render_flash_vjp(maps: np.ndarray, camera_pos, light_pos, light_power, image_size: float,
                     grad_output: np.ndarray, *, clamps: M.Clamps | None = M.FULL_RANGE,
                     linear: bool = False, geometry: FlashGeometry | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Render and back-propagate: the vector-Jacobian product with respect to the maps.

    Args:
        maps, camera_pos, light_pos, light_power, image_size, clamps, linear, geometry: as
            :func:`render_flash`.
        grad_output: ``[N, 3, H, W]``, d(loss)/d(image); or a function of the image that
            returns it (one render for loss and gradient, as an optimizer needs).

    Returns:
        ``(image, grad_maps)``: the image of :func:`render_flash` and d(loss)/d(maps) with the
        shape of ``maps`` (summed over views when one material is broadcast). Gradients are
        zero where a clamp (maps, dot products, output) is active, as in autograd.
    """
    maps_in = np.asarray(maps)
    maps, squeeze, _, cam, light, power = _check_inputs(maps, camera_pos, light_pos,
                                                        light_power, image_size)
    n = len(cam)
    expected = (n, 3) + maps.shape[2:]
    if not callable(grad_output) and np.shape(grad_output) != expected:
        raise MapsError(f"render_flash_vjp: grad_output must have shape {list(expected)}, "
                        f"found {list(np.shape(grad_output))}")
    _check_geometry(geometry, maps, n)
    out, grad = _forward_backward(maps, cam, light, power, float(image_size), clamps, linear,
                                  grad_output, geometry)
    return out, (grad[0] if squeeze else grad).reshape(maps_in.shape)
