"""Torch GGX flash renderer: the differentiable twin of ``mgan_runtime.render``.

Same model, functions and signatures as the numpy reference (see its docstring for the
formulas); gradients come from autograd (the gamma encoding's backward is written out,
:func:`gamma_encode`), in float32 or float64, on any device. Constants and
the channel layout are imported from the runtime so that both sides share one definition.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch.autograd.function import once_differentiable

from mgan_runtime.errors import CaptureError, MapsError
from mgan_runtime.maps import (
    ALBEDO,
    FULL_RANGE,
    GAMMA,
    NORMAL,
    NORMAL_Z2_MIN,
    NUM_CHANNELS,
    PAPER_CLAMPS,
    ROUGHNESS,
    SPECULAR,
    Clamps,
)
from mgan_runtime.render import EPS, FRESNEL_A, FRESNEL_B, OUT_MIN


def _as_tensor(x, like: torch.Tensor) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(device=like.device, dtype=like.dtype)
    return torch.as_tensor(np.asarray(x, np.float64), dtype=like.dtype, device=like.device)


def pixel_positions(height: int, width: int, image_size: float, dtype=torch.float32,
                    device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """World x of each column ``[W]`` and y of each row ``[H]`` (cm) of a rectified image."""
    j = torch.arange(width, dtype=torch.float64, device=device)
    i = torch.arange(height, dtype=torch.float64, device=device)
    x = ((j + 0.5) / width - 0.5) * image_size
    y = -((i + 0.5) / height - 0.5) * image_size
    return x.to(dtype), y.to(dtype)


def clamp_maps(maps: torch.Tensor, clamps: Clamps | None = PAPER_CLAMPS) -> torch.Tensor:
    """Clamp each channel group of ``[..., 9, H, W]`` to its range (gradient 0 outside)."""
    if clamps is None:
        return maps
    lo, hi = clamps.bounds()
    shape = (NUM_CHANNELS, 1, 1)
    lo = torch.as_tensor(lo, dtype=maps.dtype, device=maps.device).reshape(shape)
    hi = torch.as_tensor(hi, dtype=maps.dtype, device=maps.device).reshape(shape)
    return torch.maximum(torch.minimum(maps, hi), lo)


def normal_from_xy(xy: torch.Tensor) -> torch.Tensor:
    """Torch twin of ``mgan_runtime.maps.normal_from_xy``: ``[..., 2, H, W]`` -> unit normal
    ``[..., 3, H, W]``, z from ``mgan_runtime.maps.normal_z2``."""
    x = xy[..., 0:1, :, :]
    y = xy[..., 1:2, :, :]
    z = torch.sqrt((1 - (x * x + y * y)).clamp(min=NORMAL_Z2_MIN))
    n = torch.cat([x, y, z], dim=-3)
    return n * torch.rsqrt((n * n).sum(dim=-3, keepdim=True))


def decode(maps: torch.Tensor, clamps: Clamps | None = FULL_RANGE):
    """Torch twin of ``mgan_runtime.maps.decode``: ``(albedo, normal, rho, alpha, f0)``."""
    t = clamp_maps(maps, clamps)
    albedo = ((t[..., ALBEDO, :, :] + 1) * 0.5).clamp(min=0) ** GAMMA
    f0 = ((t[..., SPECULAR, :, :] + 1) * 0.5).clamp(min=0) ** GAMMA
    rho = ((t[..., ROUGHNESS, :, :] + 1) * 0.5).clamp(min=0) ** GAMMA
    n = normal_from_xy(t[..., NORMAL, :, :])
    return albedo, n, rho, rho * rho, f0


def _unit(pos: torch.Tensor, px: torch.Tensor, py: torch.Tensor):
    d = torch.stack(torch.broadcast_tensors(
        pos[:, 0, None, None] - px[None, None, :],
        pos[:, 1, None, None] - py[None, :, None],
        pos[:, 2, None, None].expand(-1, py.shape[0], px.shape[0])), dim=1)  # [N, 3, H, W]
    d2 = (d * d).sum(dim=1, keepdim=True)
    return d / torch.sqrt(d2), d2


def cross_norm2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``|a x b|²`` of ``[N, 3, H, W]`` vector fields (broadcast), ``[N, 1, H, W]``; by
    components, since ``torch.linalg.cross`` is several times slower on CPU (bench/render.py)."""
    ax, ay, az = a[:, 0:1], a[:, 1:2], a[:, 2:3]
    bx, by, bz = b[:, 0:1], b[:, 1:2], b[:, 2:3]
    return (ay * bz - az * by).square() + (az * bx - ax * bz).square() + (ax * by - ay * bx).square()


@dataclass(frozen=True)
class FlashGeometry:
    """Direction fields of a set of views (independent of the material): precompute them once
    with :func:`flash_geometry` when the views are fixed, as in fitting."""

    v: torch.Tensor          # [N, 3, H, W] unit vectors to the camera
    l: torch.Tensor          # [N, 3, H, W] unit vectors to the light
    h: torch.Tensor          # [N, 3, H, W] half vectors
    inv_d2: torch.Tensor     # [N, 1, H, W] 1 / |light - p|^2
    fresnel_w: torch.Tensor  # [N, 1, H, W] Schlick weight 2^((A v.h + B) v.h)

    @property
    def num_views(self) -> int:
        return int(self.v.shape[0])


def flash_geometry(camera_pos, light_pos, image_size: float, height: int, width: int, *,
                   dtype=torch.float32, device=None) -> FlashGeometry:
    """Direction fields for ``render_flash(..., geometry=...)``; differentiable in the
    positions when they are tensors that require grad.

    Args:
        camera_pos: ``[N, 3]`` cm.
        light_pos: ``[N, 3]`` cm.
        image_size: width of the material, cm.
        height, width: image size in pixels.
    """
    like = torch.empty(0, dtype=dtype, device=device)
    cam = _as_tensor(camera_pos, like).reshape(-1, 3)
    light = _as_tensor(light_pos, like).reshape(-1, 3)
    if cam.shape != light.shape:
        raise CaptureError(f"render: {len(cam)} camera positions but {len(light)} lights")
    if not (math.isfinite(float(image_size)) and float(image_size) > 0):
        raise CaptureError(f"render: image size must be > 0 cm, found {image_size}")
    px, py = pixel_positions(height, width, float(image_size), dtype, device)
    v, _ = _unit(cam, px, py)
    l, d2 = _unit(light, px, py)
    h = v + l
    h = h / torch.linalg.vector_norm(h, dim=1, keepdim=True)
    vh = (v * h).sum(1, keepdim=True).clamp(min=0)
    w = torch.exp2((FRESNEL_A * vh + FRESNEL_B) * vh)
    return FlashGeometry(v, l, h, 1.0 / d2, w)


def render_flash(maps: torch.Tensor, camera_pos, light_pos, light_power, image_size: float, *,
                 clamps: Clamps | None = FULL_RANGE, linear: bool = False,
                 geometry: FlashGeometry | None = None) -> torch.Tensor:
    """Render a material under point-light views, differentiably.

    Args:
        maps: ``[1 or N, 9, H, W]`` or ``[9, H, W]`` tensor in [-1, 1].
        camera_pos: ``[N, 3]`` cm (tensor or array; a tensor may require grad).
        light_pos: ``[N, 3]`` cm.
        light_power: scalar or ``[3]`` per-channel intensity (a tensor may require grad).
        image_size: width of the material, cm.
        clamps: ranges applied to the maps first (``None``: none).
        linear: return the linear radiance instead of clamp(L, 1e-6, 1) ** (1/2.2).
        geometry: precomputed :func:`flash_geometry` of these views (then ``camera_pos``,
            ``light_pos`` and ``image_size`` are not used).

    Returns:
        ``[N, 3, H, W]`` with the dtype and device of ``maps``.
    """
    if not isinstance(maps, torch.Tensor):
        maps = torch.as_tensor(np.asarray(maps))
    if maps.ndim == 3:
        maps = maps[None]
    if maps.ndim != 4 or maps.shape[1] != NUM_CHANNELS:
        raise MapsError(f"render: expected maps [N, 9, H, W], found {list(maps.shape)}")
    _, _, H, W = maps.shape
    g = geometry if geometry is not None else flash_geometry(
        camera_pos, light_pos, image_size, H, W, dtype=maps.dtype, device=maps.device)
    if g.v.shape[2:] != (H, W):
        raise MapsError(f"render: geometry is for {g.v.shape[3]}x{g.v.shape[2]} images, maps "
                        f"are {W}x{H}")
    if maps.shape[0] not in (1, g.num_views):
        raise MapsError(f"render: {maps.shape[0]} materials for {g.num_views} views")
    power = _as_tensor(light_power, maps).reshape(-1)
    power = power.expand(3) if power.numel() == 1 else power

    albedo, n, rho, alpha, f0 = decode(maps, clamps)
    nv = (n * g.v).sum(1, keepdim=True).clamp(min=0)          # [N, 1, H, W]
    nl = (n * g.l).sum(1, keepdim=True).clamp(min=0)
    ndh = (n * g.h).sum(1, keepdim=True)

    a2 = alpha * alpha
    # (n.h)^2 (a^2 - 1) + 1 with 1 - (n.h)^2 = |n x h|^2 (stable near the highlight)
    s2 = torch.where(ndh > 0, cross_norm2(n, g.h), torch.ones_like(ndh))
    D = a2 / (math.pi * (s2 * (1 - a2) + a2) ** 2 + EPS)
    k = alpha * 0.5 + EPS
    G = nv / (nv * (1 - k) + k) * (nl / (nl * (1 - k) + k))
    S = D * G / (4 * nv * nl + EPS)                           # [N, 1, H, W]
    # L = (diffuse + S F) (n.l / d²) P with F = f0 + (1 - f0) w = f0 (1 - w) + w, grouped as
    # q P diffuse + (S q (1 - w)) (P f0) + (S q w) P: the per-view factors are one channel and
    # the per-material ones one image, so that only the two products with addcmul pass over
    # [N, 3, H, W] (the same value up to rounding; fewer passes forward and back)
    P = power.reshape(1, 3, 1, 1)
    q = nl * g.inv_d2                                          # [N, 1, H, W]
    sq = S * q
    L = torch.addcmul(torch.addcmul(q * (albedo * (1 - f0) * (P / math.pi)),
                                    sq * (1 - g.fresnel_w), f0 * P),
                      sq * g.fresnel_w, P)                     # [N, 3, H, W]
    if linear:
        return L
    return gamma_encode(L)


class _GammaEncode(torch.autograd.Function):
    """``clamp(L, OUT_MIN, 1) ** (1 / 2.2)`` whose backward is one product with a slope kept
    from the forward, ``r / (2.2 Lc)`` where the clamp passes ``L`` and 0 where it clips
    (autograd's pow backward computes a second pow, and the clamp's backward two masks).
    Differentiable once (a second derivative raises)."""

    @staticmethod
    def forward(ctx, x):
        lc = x.clamp(OUT_MIN, 1.0)
        r = lc.pow(1 / GAMMA)
        if ctx.needs_input_grad[0]:
            # (a product with the mask: 1.7x faster than where with a scalar on a CPU)
            slope = (r / lc).mul_(lc == x).mul_(1 / GAMMA)
            ctx.save_for_backward(slope)
        return r

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        (slope,) = ctx.saved_tensors
        return g * slope


def gamma_encode(linear: torch.Tensor) -> torch.Tensor:
    """The image model's output encoding, ``clamp(L, OUT_MIN, 1) ** (1 / 2.2)`` (reference
    section 2), with a one-pass backward (:class:`_GammaEncode`); the gradient where the clamp
    clips is 0, as autograd's."""
    return _GammaEncode.apply(linear)


def render_flash_vjp(maps, camera_pos, light_pos, light_power, image_size: float, grad_output,
                     *, clamps: Clamps | None = FULL_RANGE, linear: bool = False):
    """Autograd counterpart of ``mgan_runtime.render.render_flash_vjp``: ``(image, grad)``."""
    m = torch.as_tensor(maps).detach().clone().requires_grad_(True)
    img = render_flash(m, camera_pos, light_pos, light_power, image_size, clamps=clamps,
                       linear=linear)
    (grad,) = torch.autograd.grad(img, m, torch.as_tensor(grad_output, dtype=img.dtype))
    return img.detach(), grad
