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
[-1, 1] (``maps.FULL_RANGE``). A generator's output clamps (the paper's roughness >= -0.3, the
newer code's [-0.5, 0.5]) are applied by whoever decodes the generator, or on request with
``clamps=``. The normal's z is computed as in :func:`mgan_runtime.maps.normal_z2`.

``mgan_training.render`` is the torch twin with the same functions and signatures; a test
holds the two equal to 1e-5. :func:`render_flash_vjp` gives the exact vector-Jacobian product
with respect to the maps, which the numpy optimizer (``mgan-render refine``) uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import CaptureError, MapsError
from .maps import (
    ALBEDO,
    FULL_RANGE,
    GAMMA,
    NORMAL_Z2_MIN,
    ROUGHNESS,
    SPECULAR,
    Clamps,
    check_maps,
    clamp,
    normal_parts,
)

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
    maps = check_maps(maps)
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


# --------------------------------------------------------------------------------------------
# The image model in stages (material, angles, BRDF, radiance and gamma), each with its
# vector-Jacobian product; the forward stages keep what the backward ones reuse.


@dataclass
class _Material:
    """The maps decoded as :func:`mgan_runtime.maps.decode` does, with the intermediates of the
    backward pass: the ``(t + 1) / 2`` bases and the unnormalized normal ``(ux, uy, uz)``."""

    base_d: np.ndarray          # [B, 3, H, W]
    base_s: np.ndarray          # [B, 3, H, W]
    base_r: np.ndarray          # [B, 1, H, W]
    albedo: np.ndarray
    f0: np.ndarray
    rho: np.ndarray
    alpha: np.ndarray           # rho^2, GGX alpha
    a2: np.ndarray              # alpha^2
    ux: np.ndarray              # [B, 1, H, W] encoded normal x, y
    uy: np.ndarray
    r2: np.ndarray              # ux^2 + uy^2
    nx: np.ndarray              # unit normal
    ny: np.ndarray
    nz: np.ndarray
    uz: np.ndarray              # z before normalization
    inv_u: np.ndarray           # 1 / |(ux, uy, uz)|


def _decode_material(t: np.ndarray, f) -> _Material:
    base_d = np.maximum((t[:, ALBEDO] + f(1)) * f(0.5), f(0))        # [B, 3, H, W]
    base_s = np.maximum((t[:, SPECULAR] + f(1)) * f(0.5), f(0))
    base_r = np.maximum((t[:, ROUGHNESS] + f(1)) * f(0.5), f(0))     # [B, 1, H, W]
    albedo = np.power(base_d, f(GAMMA))
    f0 = np.power(base_s, f(GAMMA))
    rho = np.power(base_r, f(GAMMA))
    alpha = rho * rho
    a2 = alpha * alpha
    ux, uy = t[:, 3:4], t[:, 4:5]
    r2 = ux * ux + uy * uy
    nx, ny, nz, uz, inv_u = normal_parts(ux, uy)
    return _Material(base_d, base_s, base_r, albedo, f0, rho, alpha, a2, ux, uy, r2,
                     nx, ny, nz, uz, inv_u)


@dataclass
class _Angles:
    """The normal against the view, light and half vectors ``[N, 1, H, W]``: the dot products
    (``nv``, ``nl`` clamped at 0) and ``s2 = |n x h|^2``, the sine squared of the half angle
    (1 where n.h is clamped to 0)."""

    ndv: np.ndarray
    nv: np.ndarray
    ndl: np.ndarray
    nl: np.ndarray
    cx: np.ndarray              # n x h
    cy: np.ndarray
    cz: np.ndarray
    front: np.ndarray           # n.h > 0
    all_front: bool
    s2: np.ndarray


def _angles(m: _Material, g: FlashGeometry, f) -> _Angles:
    nx, ny, nz = m.nx, m.ny, m.nz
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
    return _Angles(ndv, nv, ndl, nl, cx, cy, cz, front, all_front, s2)


@dataclass
class _Brdf:
    """The BRDF's terms ``[N, 1 or 3, H, W]``: GGX ``D``, Smith ``G`` (with its two ``G1`` and
    their denominators ``d = c (1 - k) + k``), the specular denominator ``Q``, ``S = D G / Q``,
    Fresnel ``F`` (Schlick weight ``w``) and the diffuse term ``kd``."""

    bb: np.ndarray              # (n.h)^2 (a^2 - 1) + 1
    den: np.ndarray             # pi bb^2 + eps
    D: np.ndarray
    k: np.ndarray
    dv: np.ndarray
    g1v: np.ndarray
    dl: np.ndarray
    g1l: np.ndarray
    G: np.ndarray
    Q: np.ndarray
    S: np.ndarray
    w: np.ndarray
    F: np.ndarray
    kd: np.ndarray


def _brdf(m: _Material, a: _Angles, g: FlashGeometry, f) -> _Brdf:
    a2, nv, nl = m.a2, a.nv, a.nl
    bb = a.s2 * (f(1) - a2) + a2                               # (n.h)^2 (a^2 - 1) + 1
    den = f(np.pi) * bb * bb + f(EPS)
    D = a2 / den
    k = m.alpha * f(0.5) + f(EPS)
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
    F = m.f0 + (f(1) - m.f0) * w                               # [N or B, 3, H, W]
    kd = m.albedo * (f(1) - m.f0) * f(INV_PI)
    return _Brdf(bb, den, D, k, dv, g1v, dl, g1l, G, Q, S, w, F, kd)


def _brdf_vjp(gfr: np.ndarray, g_nl: np.ndarray, m: _Material, a: _Angles, b: _Brdf, f):
    """From d/d(BRDF) ``gfr`` ``[N, 3, H, W]`` and the n.l gradient of the falloff term to the
    gradients of albedo, F0 and rho, of ``s2`` and of the clamped dot products ``nv``, ``nl``.
    """
    nv, nl, a2 = a.nv, a.nl, m.a2
    g_albedo = gfr * (f(1) - m.f0) * f(INV_PI)
    g_f0 = gfr * (b.S * (f(1) - b.w) - m.albedo * f(INV_PI))
    gS = np.sum(gfr * b.F, axis=1, keepdims=True)
    gD = gS * b.G / b.Q
    gG = gS * b.D / b.Q
    gQ = -gS * b.S / b.Q
    g_nv = gQ * f(4) * nl
    g_nl = g_nl + gQ * f(4) * nv
    g_nv = g_nv + gG * b.g1l * b.k / (b.dv * b.dv)
    g_nl = g_nl + gG * b.g1v * b.k / (b.dl * b.dl)
    gk = gG * (b.g1l * (-nv * (f(1) - nv) / (b.dv * b.dv))
               + b.g1v * (-nl * (f(1) - nl) / (b.dl * b.dl)))
    dD_dbb = -a2 * f(2 * np.pi) * b.bb / (b.den * b.den)
    dD_da2 = f(1) / b.den + dD_dbb * (f(1) - a.s2)
    g_s2 = gD * dD_dbb * (f(1) - a2)
    if not a.all_front:
        g_s2[~a.front] = f(0)
    g_alpha = gD * dD_da2 * f(2) * m.alpha + gk * f(0.5)
    g_rho = g_alpha * f(2) * m.rho
    return g_albedo, g_f0, g_rho, g_s2, g_nv, g_nl


def _per_material(x: np.ndarray, num_materials: int) -> np.ndarray:
    """A per-view gradient summed over the views when one material is broadcast to all."""
    return x if num_materials == x.shape[0] else np.sum(x, axis=0, keepdims=True)


def _normal_vjp(g_s2, g_nv, g_nl, m: _Material, a: _Angles, g: FlashGeometry,
                num_materials: int, f) -> tuple[np.ndarray, np.ndarray]:
    """From the gradients of ``s2`` and the clamped dot products to those of the encoded
    normal channels ``x``, ``y`` (through the unit normal and its z)."""
    # dot-product clamps, then the normal: g_n = sum of g_dot * direction, plus
    # d|n x h|^2 / dn = 2 h x (n x h)
    nx, ny, nz = m.nx, m.ny, m.nz
    g_ndv = np.where(a.ndv >= 0, g_nv, f(0))
    two_gs2 = f(2) * g_s2
    gnx = two_gs2 * (g.hy * a.cz - g.hz * a.cy)
    gny = two_gs2 * (g.hz * a.cx - g.hx * a.cz)
    gnz = two_gs2 * (g.hx * a.cy - g.hy * a.cx)
    if g.collocated:
        g_ndv = g_ndv + np.where(a.ndv >= 0, g_nl, f(0))
        gnx += g_ndv * g.vx
        gny += g_ndv * g.vy
        gnz += g_ndv * g.vz
    else:
        g_ndl = np.where(a.ndl >= 0, g_nl, f(0))
        gnx += g_ndv * g.vx + g_ndl * g.lx
        gny += g_ndv * g.vy + g_ndl * g.ly
        gnz += g_ndv * g.vz + g_ndl * g.lz

    gnx = _per_material(gnx, num_materials)
    gny = _per_material(gny, num_materials)
    gnz = _per_material(gnz, num_materials)
    ndotg = nx * gnx + ny * gny + nz * gnz
    gux = (gnx - nx * ndotg) * m.inv_u
    guy = (gny - ny * ndotg) * m.inv_u
    guz = (gnz - nz * ndotg) * m.inv_u
    # z depends on x, y only inside the clamp (x^2 + y^2 < 1 - 1e-6)
    inside = (f(1) - m.r2) > f(NORMAL_Z2_MIN)
    dz = np.where(inside, -guz / np.maximum(m.uz, f(1e-12)), f(0))
    gx = gux + dz * m.ux
    gy = guy + dz * m.uy
    return gx, gy


def _maps_vjp(maps, t, m: _Material, g_albedo, g_f0, g_rho, gx, gy, clamps, f) -> np.ndarray:
    """The gradients of the decoded quantities back through the gamma decode and the clamps
    to the maps: ``[B, 9, H, W]``."""
    num_materials = maps.shape[0]

    def d_gamma(base):                                         # d/dt ((t + 1) / 2)^2.2
        return f(0.5 * GAMMA) * np.power(base, f(GAMMA - 1))

    grad = np.empty_like(t)
    grad[:, ALBEDO] = _per_material(g_albedo, num_materials) * d_gamma(m.base_d)
    grad[:, 3:4] = gx
    grad[:, 4:5] = gy
    grad[:, ROUGHNESS] = _per_material(g_rho, num_materials) * d_gamma(m.base_r)
    grad[:, SPECULAR] = _per_material(g_f0, num_materials) * d_gamma(m.base_s)
    if clamps is not None:
        lo, hi = clamps.bounds()
        lo = lo.reshape(1, 9, 1, 1)
        hi = hi.reshape(1, 9, 1, 1)
        grad = np.where((maps >= lo) & (maps <= hi), grad, f(0))
    return grad


def _forward_backward(maps, cam, light, power, image_size, clamps, linear, grad_out,
                      geometry=None):
    """Shared forward pass; with ``grad_out`` also the VJP with respect to ``maps``."""
    dtype = maps.dtype
    B, _, H, W = maps.shape
    g = geometry if geometry is not None else \
        FlashGeometry(cam, light, H, W, image_size, dtype.type)
    f = dtype.type
    t = clamp(maps, clamps) if clamps is not None else maps
    m = _decode_material(t, f)
    a = _angles(m, g, f)
    b = _brdf(m, a, g, f)
    fr = b.S * b.F
    fr += b.kd                                                 # [N, 3, H, W]
    Ipow = power.astype(dtype).reshape(1, 3, 1, 1)
    geo = a.nl * g.inv_d2                                      # [N, 1, H, W]
    L = fr * geo
    L *= Ipow
    if linear:
        out = L
    else:
        Lc = np.clip(L, f(OUT_MIN), f(1), out=L if grad_out is None else None)
        out = np.power(Lc, f(1 / GAMMA), out=Lc if grad_out is None else None)
    if grad_out is None:
        return out, None

    # ---- backward: the gamma stage, the radiance, then the BRDF, the normal and the maps -----
    go = np.asarray(grad_out(out) if callable(grad_out) else grad_out, dtype)
    if linear:
        gL = go
    else:
        mask = (L >= f(OUT_MIN)) & (L <= f(1))
        gL = np.where(mask, go * f(1 / GAMMA) * out / Lc, f(0))
    gfr = gL * (Ipow * geo)                                    # [N, 3, H, W]
    g_nl = np.sum(gL * fr * Ipow, axis=1, keepdims=True) * g.inv_d2
    g_albedo, g_f0, g_rho, g_s2, g_nv, g_nl = _brdf_vjp(gfr, g_nl, m, a, b, f)
    gx, gy = _normal_vjp(g_s2, g_nv, g_nl, m, a, g, B, f)
    return out, _maps_vjp(maps, t, m, g_albedo, g_f0, g_rho, gx, gy, clamps, f)


def _check_geometry(geometry, maps, n):
    if geometry is not None and (geometry.num_views != n or
                                 geometry.shape != tuple(maps.shape[2:])):
        raise MapsError(f"render: the geometry is for {geometry.num_views} views of "
                        f"{geometry.shape}, not {n} views of {tuple(maps.shape[2:])}")


def render_flash(maps: np.ndarray, camera_pos, light_pos, light_power, image_size: float, *,
                 clamps: Clamps | None = FULL_RANGE, linear: bool = False,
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
            preset such as ``maps.PAPER_CLAMPS`` changes the material; ``None``: no clamping).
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
                     grad_output: np.ndarray, *, clamps: Clamps | None = FULL_RANGE,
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
