"""What the fit minimizes: renders of the views, the pixel and feature loss, the map images and errors."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from mgan_runtime.fileio import resize
from mgan_runtime.mapio import maps_to_images
from mgan_runtime.maps import (
    ALBEDO,
    MAP_NAMES,
    NORMAL,
    PAPER_CLAMPS,
    ROUGHNESS,
    SPECULAR,
    Clamps,
    check_maps,
)

from ..device import (
    model_copy,
    precision_dtype,
)
from ..render import normal_from_xy, render_flash
from ..vgg import (
    DEFAULT_FEATURE_WEIGHTS,
    VGGFeatures,
    conv_relu,
    conv_relu_fusable,
    conv_relu_input_grad,
    fused_conv_relu,
)
from .config import Views
from .engine import float_tensor


def map_images(maps: torch.Tensor) -> list[torch.Tensor]:
    """The four encoded map images of ``[S, 9, H, W]`` maps (already clamped), each ``[S, 3, H, W]``
    in [0, 1]: albedo, normal ``(n + 1) / 2``, roughness (grey, 3 channels), specular."""
    enc = (maps + 1) * 0.5
    n = normal_from_xy(maps[:, NORMAL])
    return [enc[:, ALBEDO], (n + 1) * 0.5, enc[:, ROUGHNESS].expand(-1, 3, -1, -1),
            enc[:, SPECULAR]]


def map_rmse(pred: np.ndarray, target: np.ndarray) -> dict:
    """RMSE of the four encoded map images (albedo, normal (n+1)/2, roughness, specular).

    Args:
        pred, target: ``[9, H, W]`` maps in [-1, 1] (resized to the target's size if needed).

    Returns:
        ``{"albedo", "normal", "roughness", "specular", "mean"}`` (mean of the four).
    """
    pred = check_maps(pred, "predicted maps").reshape(9, *np.shape(pred)[-2:])
    target = check_maps(target, "target maps").reshape(9, *np.shape(target)[-2:])
    if pred.shape != target.shape:
        pred = np.clip(resize(pred, target.shape[1:]), -1, 1)
    a, b = maps_to_images(pred), maps_to_images(target)
    out = {k: float(np.sqrt(np.mean((a[k].astype(np.float64) - b[k]) ** 2))) for k in MAP_NAMES}
    out["mean"] = float(np.mean([out[k] for k in MAP_NAMES]))
    return out


def upsample_maps(maps: np.ndarray, resolution: int) -> np.ndarray:
    """Resize maps ``[9, H, W]`` to ``[9, R, R]`` (Lanczos, as the newer code), clipped to [-1, 1]."""
    maps = check_maps(maps).reshape(9, *np.shape(maps)[-2:])
    if maps.shape[1] == resolution and maps.shape[2] == resolution:
        return maps.copy()
    return np.clip(resize(maps, (resolution, resolution)), -1.0, 1.0).astype(np.float32)


def render_views(maps: torch.Tensor, views: Views, clamps: Clamps) -> torch.Tensor:
    """Render ``S`` materials ``[S, 9, R, R]`` at every view: ``[S * V, 3, R, R]`` (start-major)."""
    # each material broadcast over the views (decoding S·V repeated maps cost V times more)
    g = views.geometry(1)
    out = [render_flash(maps[i:i + 1], None, None, views.light_power, views.image_size,
                        clamps=clamps, geometry=g) for i in range(maps.shape[0])]
    return out[0] if len(out) == 1 else torch.cat(out)


def _distance(f: torch.Tensor, t: torch.Tensor, s: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(d, sums)``: ``d = f - t`` per start block of ``f [S·V, ...]`` (``t [V, ...]``), in
    ``f``'s dtype and memory layout, and ``sums [S]`` float32 of ``d²`` per start."""
    v = t.shape[0]
    if s == 1:
        d = f - t
    else:
        d = torch.empty_like(f)
        for i in range(s):
            torch.sub(f[i * v:(i + 1) * v], t, out=d[i * v:(i + 1) * v])
    return d, torch.stack([sum_of_squares(d[i * v:(i + 1) * v]) for i in range(s)])


def _distance_grad(g: torch.Tensor | None, d: torch.Tensor, g_sums: torch.Tensor | None,
                   s: int) -> torch.Tensor | None:
    """``g + 2 g_sums[i] d`` per start block ``i`` (the gradient of :func:`_distance`'s sums
    added to a gradient ``g`` of ``f`` from elsewhere; either may be None), in ``d``'s layout:
    one pass (``add`` with ``alpha``) instead of a product and an accumulation."""
    if g_sums is None:
        return g
    scale = 2 * g_sums
    v = d.shape[0] // s
    if g is None:
        scale = scale.to(d.dtype)
        if s == 1:
            return d * scale[0]
        out = torch.empty_like(d)
        for i in range(s):
            torch.mul(d[i * v:(i + 1) * v], scale[i], out=out[i * v:(i + 1) * v])
        return out
    if s == 1:
        return torch.add(g, d, alpha=float(scale[0]))
    out = torch.empty_like(d)
    for i in range(s):
        torch.add(g[i * v:(i + 1) * v], d[i * v:(i + 1) * v], alpha=float(scale[i]),
                  out=out[i * v:(i + 1) * v])
    return out


class _SquaredDistance(torch.autograd.Function):
    """Per start ``s``: ``sum((f[s·V:(s+1)·V] - t)²)`` in float32, for features ``f [S·V, ...]``
    and constant targets ``t [V, ...]``, with the backward ``2 g (f - t)`` in ``f``'s own memory
    layout. (``mse_loss`` on slices is slower on channels_last bf16 tensors: its backward and
    the slices' zero-filled gradients come back NCHW, and adding them to the channels_last
    gradients is slow.)"""

    @staticmethod
    def forward(ctx, f, t, s):
        d, sums = _distance(f, t, s)
        ctx.save_for_backward(d)
        ctx.s = s
        return sums

    @staticmethod
    def backward(ctx, g):
        (d,) = ctx.saved_tensors
        return _distance_grad(None, d, g, ctx.s), None, None


class _ConvReLUDistance(torch.autograd.Function):
    """A VGG layer and its feature term in one: ``y = relu(conv3x3(x))`` (oneDNN's fused call,
    ``vgg.fused_conv_relu``) and the per-start sums of ``(y - t)²`` (:func:`_distance`). The
    backward adds the sums' gradient to the gradient of ``y`` from the layers above in one
    pass (:func:`_distance_grad`) before the ReLU's and the convolution's: autograd would
    scale ``y - t`` and then accumulate it, two passes over the layer's largest tensors
    (relu1_1 and relu1_2: ``[V, 64, 256, 256]``). Same values as the separate calls."""

    @staticmethod
    def forward(ctx, x, weight, bias, t, s):
        y = fused_conv_relu(x, weight, bias)
        d, sums = _distance(y, t, s)
        ctx.save_for_backward(x, weight, y, d)
        ctx.s = s
        ctx.set_materialize_grads(False)
        return y, sums

    @staticmethod
    def backward(ctx, g_y, g_sums):
        x, weight, y, d = ctx.saved_tensors
        g = _distance_grad(g_y, d, g_sums, ctx.s)
        gx = None if g is None else conv_relu_input_grad(g, x, weight, y)
        return gx, None, None, None, None


SUM_CHUNK = 4096          # longest chunk of sum_of_squares
SUM_MIN_CHUNKS = 4096     # fewest chunks (each chunk's norm is rounded to x's dtype: averaged out)


def sum_of_squares(x: torch.Tensor) -> torch.Tensor:
    """``sum(x²)`` in float32 for a bf16 or float32 tensor: the norms of chunks of at most
    ``SUM_CHUNK`` elements (at least ``SUM_MIN_CHUNKS`` of them) in ``x``'s dtype, accumulated in
    float32 inside each, then their squares summed in float32; small tensors in float32.
    Measured 7x faster on a bf16 ``[9, 64, 256, 256]`` than ``vector_norm(x, dtype=float32)``
    (which makes a float32 copy) and closer to the float64 sum (3e-5 against 2e-3 relative).
    A float64 tensor is summed in float64."""
    if x.ndim == 4 and x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous():
        x = x.permute(0, 2, 3, 1)                 # memory order: reshape below is then a view
    acc = torch.float64 if x.dtype == torch.float64 else torch.float32   # float64 stays float64
    flat = x.reshape(-1)
    size = min(SUM_CHUNK, flat.numel() // SUM_MIN_CHUNKS)
    if size < 16:
        return flat.to(acc).square().sum()
    n = flat.numel() // size * size
    total = torch.linalg.vector_norm(flat[:n].view(-1, size), dim=1).to(acc).square().sum()
    if n < flat.numel():
        total = total + flat[n:].to(acc).square().sum()
    return total


def squared_distance(f: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``[S]`` float32 sums ``sum((f_s - t)²)`` of features ``f [S·V, ...]`` against ``t [V, ...]``."""
    return _SquaredDistance.apply(f, t.detach(), f.shape[0] // t.shape[0])


def feature_distances(extractor: nn.Module, images: torch.Tensor, targets: Sequence[torch.Tensor],
                      layer_weights: Sequence[float] | None = None) -> list[torch.Tensor | None]:
    """:func:`squared_distance` of every feature layer of ``images [S·V, 3, R, R]`` against
    ``targets`` (each ``[V, ...]``): ``[S]`` per layer, None where ``layer_weights`` is 0.

    With :class:`VGGFeatures` each term is computed inside its layer
    (:class:`_ConvReLUDistance`, where ``vgg.conv_relu_fusable``), which saves two passes over
    the layer's output in the backward; other extractors run forward, then the distances.
    """
    s = images.shape[0] // targets[0].shape[0]
    used = ([True] * len(targets) if layer_weights is None
            else [float(w) != 0 for w in layer_weights])
    if not isinstance(extractor, VGGFeatures):
        return [squared_distance(f, t) if u else None
                for f, t, u in zip(extractor(images), targets, used)]
    out: list[torch.Tensor | None] = [None] * len(targets)

    def tap(k, conv, x):
        if not used[k]:
            return conv_relu(conv, x, extractor.fuse_relu)
        if conv_relu_fusable(conv, x, extractor.fuse_relu):
            y, out[k] = _ConvReLUDistance.apply(x, conv.weight, conv.bias, targets[k].detach(), s)
            return y
        y = conv_relu(conv, x, extractor.fuse_relu)
        out[k] = squared_distance(y, targets[k])
        return y
    extractor(images, tap=tap)
    return out


class FitLoss:
    """``lambda1 · pixel MSE + lambda2 · feature loss`` against fixed photos (module docstring).

    The photos' features are computed once, at construction.

    Args:
        views: the photos to match.
        extractor: :mod:`mgan_training.vgg` extractor, or None for the pixel loss alone.
        pixel_weight, feature_weight: lambda1 and lambda2 (None: the extractor's default).
        precision: "bf16" runs the extractor in bf16 (a copy).
        channels_last: feed the extractor channels_last tensors.
        feature_views: 0 (default): the feature loss of every view at every iteration (exact).
            ``K`` < number of views: the feature loss of ``K`` views per iteration, taken in turn
            (iteration ``i`` uses views ``i·K … i·K + K - 1`` modulo their number), scaled as the
            mean over views, so that over any V consecutive iterations with the same layer
            weights every view counts K times (the phases of strategy 3 change the layer weights
            every 10 iterations, so within a phase the views count unevenly); the pixel
            loss always covers every view. The feature network then runs on ``K`` views instead
            of all: the opt-in cheaper schedule of ``mgan-fit --feature-views``.
    """

    def __init__(self, views: Views, extractor: nn.Module | None, pixel_weight: float = 1.0,
                 feature_weight: float | None = None, precision: str = "fp32",
                 channels_last: bool = False, feature_views: int = 0):
        self.views = views
        n = len(views)
        self.feature_views = int(feature_views) if 0 < int(feature_views) < n else 0
        self.device = views.images.device
        self.dtype = precision_dtype(precision)
        self.channels_last = channels_last
        self.pixel_weight = float(pixel_weight)
        if extractor is not None and feature_weight is None:
            feature_weight = DEFAULT_FEATURE_WEIGHTS.get(getattr(extractor, "kind", ""), 0.1)
        self.feature_weight = float(feature_weight or 0.0)
        self.extractor = None
        self.kind = getattr(extractor, "kind", "none")
        self.targets: list[torch.Tensor] = []
        self.numel = 1
        if extractor is not None and self.feature_weight > 0:
            self.extractor = model_copy(extractor.to(self.device), precision, channels_last)
            with torch.no_grad():
                self.targets = [t.detach() for t in self._features(views.images)]
            self.numel = sum(int(t.numel()) for t in self.targets)

    def _inputs(self, images: torch.Tensor) -> torch.Tensor:
        images = images.to(self.dtype)
        if self.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        return images

    def _features(self, images: torch.Tensor) -> list[torch.Tensor]:
        return self.extractor(self._inputs(images))

    def feature_subset(self, iteration: int) -> list[int] | None:
        """The views whose features count at ``iteration`` (None: all of them)."""
        if not self.feature_views:
            return None
        n, k = len(self.views), self.feature_views
        return [(iteration * k + j) % n for j in range(k)]

    def __call__(self, renders: torch.Tensor, layer_weights: Sequence[float], iteration: int = 0):
        """Loss of ``S`` renders at the views.

        Args:
            renders: ``[S * V, 3, R, R]`` start-major.
            layer_weights: the four feature-layer weights.
            iteration: selects the views of the feature loss with ``feature_views``.

        Returns:
            ``(total, pixel, feature)``, each ``[S]``.
        """
        v = len(self.views)
        s = renders.shape[0] // v
        photos = self.views.images
        # per start: the mean of (render - photo)² (:func:`squared_distance`: one pass back)
        pixel = squared_distance(renders, photos) / photos.numel()
        if self.extractor is None:
            return self.pixel_weight * pixel, pixel, torch.zeros_like(pixel)
        subset = self.feature_subset(iteration)
        targets, numel = self.targets, self.numel
        if subset is not None:
            sel = torch.tensor([a * v + b for a in range(s) for b in subset], device=renders.device)
            renders = renders.index_select(0, sel)
            idx = torch.tensor(subset, device=renders.device)
            targets = [t.index_select(0, idx) for t in self.targets]
            numel = self.numel * len(subset) / v
        feature = torch.zeros_like(pixel)
        for w, d in zip(layer_weights, feature_distances(self.extractor, self._inputs(renders),
                                                         targets, layer_weights)):
            if d is not None:
                feature = feature + (float(w) ** 2) * d
        feature = feature / numel
        return self.pixel_weight * pixel + self.feature_weight * feature, pixel, feature


@torch.no_grad()
def highlight_coverage(views: Views, sigma: float = 0.1) -> torch.Tensor:
    """How well the views see each pixel's specular lobe: ``[1, 1, R, R]`` in [0, 1].

    For a flat surface the lobe of pixel ``p`` in view ``v`` is strongest where its half vector
    is the normal; the coverage is ``max_v exp(-(θ_h / sigma)²)`` with ``θ_h`` the angle of the
    half vector from +z. Where it is near 0, no fitted photo had a highlight there, and the
    photos say little about that pixel's roughness and specular albedo.
    """
    h = views.geometry(1).h
    theta = torch.acos(h[:, 2:3].clamp(-1.0, 1.0))
    return torch.exp(-(theta / float(sigma)).square()).amax(0, keepdim=True)


def coverage_prior(maps: torch.Tensor, coverage: torch.Tensor,
                   groups: torch.Tensor | None = None) -> torch.Tensor:
    """``[S]``: mean over pixels of ``(1 - coverage) ·`` the squared distance of roughness and
    specular albedo from their coverage-weighted mean (a constant, not differentiated): pixels
    that no fitted highlight saw are drawn toward the specular behaviour of those it saw.

    ``groups`` (``[1, K, R, R]``, one-hot or soft, summing to 1 at each pixel; see
    :func:`albedo_groups`) takes that mean per group instead: a pixel is drawn toward the pixels
    of its own group that a highlight saw. A group that highlights saw little is shrunk toward
    the mean of all (a pseudo-count of ``GROUP_PSEUDO_PIXELS`` fully covered pixels).
    """
    w = coverage
    spec = maps[:, ROUGHNESS.start:SPECULAR.stop]             # roughness, specular: 4 channels
    mean = ((spec * w).sum(dim=(2, 3), keepdim=True) / w.sum().clamp(min=1e-6)).detach()
    if groups is not None:
        g = groups.to(spec.dtype)                                  # [1, K, R, R]
        mass = (w * g).sum(dim=(2, 3))                             # [1, K]
        sums = torch.einsum("sckl,gkl->scg", (spec * w).detach(), g[0])   # [S, 4, K]
        per = (sums + GROUP_PSEUDO_PIXELS * mean[..., 0]) / (mass[:, None] + GROUP_PSEUDO_PIXELS)
        mean = torch.einsum("scg,gkl->sckl", per, g[0])            # [S, 4, R, R]
    return ((1 - w) * (spec - mean).square()).mean(dim=(1, 2, 3))


GROUP_PSEUDO_PIXELS = 16.0


def noise_regularization(noise: Sequence[torch.Tensor], smallest: int = 8) -> torch.Tensor:
    """``[S]`` (or ``[1]``): how far the noise inputs are from spatially uncorrelated noise,
    the term of StyleGAN2's projector. For every noise map ``n`` and each of its 2x
    average-pooled versions down to ``smallest`` pixels, the squared mean of ``n`` times ``n``
    shifted by one pixel (circularly), along x and along y, summed. White noise scores about
    ``1 / pixels`` per term; noise that carries a shape (a blob of highlight, a tilt) scores
    its amplitude squared times its correlation, squared, so the term grows as the fourth power
    of structured noise and barely touches the grain that the generator was trained with.
    Unlike the projector, the fit does not renormalize the noise after each step, so the term
    can also be lowered by shrinking the noise's amplitude (which the photos' loss resists).
    """
    total = None
    for n in noise:
        x = n.float()
        while True:
            dims = tuple(range(1, x.dim()))
            term = ((x * x.roll(1, -1)).mean(dims).square()
                    + (x * x.roll(1, -2)).mean(dims).square())
            total = term if total is None else total + term
            if x.shape[-1] <= smallest or x.shape[-1] % 2:
                break
            x = torch.nn.functional.avg_pool2d(x, 2)
    if total is None:
        raise ValueError("noise_regularization: no noise maps")
    return total


@torch.no_grad()
def albedo_groups(maps: torch.Tensor, k: int, seed: int = 0, iterations: int = 20) -> torch.Tensor:
    """``[1, K, R, R]`` one-hot groups of the pixels of ``maps`` ``[1, 9, R, R]`` by diffuse
    albedo: k-means (k-means++ start, ``seed``) in the albedo's [-1, 1] units. Pixels of one
    material in a multi-material sample (the tiles and grout of a mosaic) fall into one group,
    so :func:`coverage_prior` can give each its own specular behaviour."""
    a = maps[0, ALBEDO].reshape(3, -1).T.float()                 # [P, 3]
    n = a.shape[0]
    k = max(1, min(int(k), n))
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    centers = a[torch.randint(n, (1,), generator=gen).to(a.device)]
    for _ in range(1, k):                                          # k-means++
        d = torch.cdist(a, centers).amin(1).square()
        if float(d.sum()) <= 0:
            centers = torch.cat([centers, centers[:1]])
            continue
        pick = torch.multinomial((d / d.sum()).cpu(), 1, generator=gen).to(a.device)
        centers = torch.cat([centers, a[pick]])
    for _ in range(iterations):
        label = torch.cdist(a, centers).argmin(1)
        for j in range(k):
            sel = label == j
            if bool(sel.any()):
                centers[j] = a[sel].mean(0)
    label = torch.cdist(a, centers).argmin(1)
    one_hot = torch.nn.functional.one_hot(label, k).T.to(maps.dtype)
    return one_hot.reshape(1, k, *maps.shape[-2:])


@torch.no_grad()
def views_mse(maps: torch.Tensor, views: Views, clamps: Clamps = PAPER_CLAMPS) -> float:
    """Pixel MSE (gamma space) of maps ``[1, 9, R, R]`` (a tensor on the views' device) rendered
    at ``views``."""
    return float((render_views(maps, views, clamps) - views.images).square().mean())


def image_loss(maps: np.ndarray, views: Views, clamps: Clamps = PAPER_CLAMPS) -> float:
    """Pixel MSE (gamma space) of maps ``[9, R, R]`` rendered at ``views``."""
    m = float_tensor(check_maps(maps).reshape(1, 9, *np.shape(maps)[-2:]), views.images.device)
    return views_mse(m, views, clamps)
