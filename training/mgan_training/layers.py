"""Equalized-learning-rate building blocks of the StyleGAN2 networks (:mod:`.networks`,
:mod:`.discriminator`): FIR filters, the dense layer and the modulated convolution.

Weights are stored raw and scaled at run time (equalized learning rate): conv weights by
``1/sqrt(C_in·k²)``, fully-connected weights by ``lr_mult/sqrt(in)``. Conv weights are stored
in the PyTorch layout ``[C_out, C_in, k, k]``.

The modulated convolution has two numerically equal implementations: *fused* (the style folded
into a per-sample weight, one grouped convolution; fast for training) and *unfused* (one shared
weight, the input scaled by the style and the output by the demodulation coefficients; its graph
has no batch-dependent ``groups`` and is what the ONNX export uses, so the batch axis stays
dynamic). Select it with ``fused_modconv`` at call time. A fit's frozen copy
(:func:`~mgan_training.networks.precompute_weights`) evaluates one sample of the unfused form
with fewer passes over the activations (:meth:`ModulatedConv._frozen_single`): the same values
up to rounding.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional

from mgan_runtime.errors import ModelError

LRELU_SLOPE = 0.2
LRELU_GAIN = math.sqrt(2.0)
DEMOD_EPS = 1e-8


# ---------------------------------------------------------------------------------------------
# FIR helpers


def fir_kernel_2d(taps: Sequence[int], gain: float = 1.0) -> torch.Tensor:
    """Separable 2-D FIR ``gain · (f ⊗ f) / sum(f ⊗ f)``, float32 ``[k, k]``."""
    f = torch.tensor([float(t) for t in taps], dtype=torch.float64)
    k = torch.outer(f, f)
    return (k / k.sum() * gain).to(torch.float32)


def fir_depthwise(taps: Sequence[int], gain: float, channels: int) -> torch.Tensor:
    """Depthwise FIR weight ``[C, 1, k, k]`` for :func:`fir_filter` / :func:`fir_upsample_2x`.

    Built once per layer with a static channel count, so exported graphs see a constant weight.
    """
    return fir_kernel_2d(taps, gain)[None, None].repeat(channels, 1, 1, 1).contiguous()


def _as_depthwise(kernel: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    if kernel.ndim == 2:  # [k, k] -> [C, 1, k, k] (eager convenience)
        kernel = kernel[None, None].expand(x.shape[1], 1, -1, -1)
    return kernel.to(dtype=x.dtype)


def fir_filter(x: torch.Tensor, kernel: torch.Tensor, pad: tuple[int, int, int, int]) -> torch.Tensor:
    """Pad (left, right, top, bottom) then convolve every channel with the FIR.

    Args:
        x: ``[N, C, H, W]``.
        kernel: ``[k, k]`` or depthwise ``[C, 1, k, k]`` (see :func:`fir_depthwise`).
        pad: zero padding (left, right, top, bottom).

    Returns:
        ``[N, C, H + top + bottom - k + 1, W + left + right - k + 1]``.
    """
    k = _as_depthwise(kernel, x).flip(2, 3)  # conv2d correlates: flip for a true convolution
    if len(set(pad)) == 1:  # the same on every side: the convolution's own padding (no copy)
        return functional.conv2d(x, k, padding=pad[0], groups=k.shape[0])
    x = functional.pad(x, list(pad))
    return functional.conv2d(x, k, groups=k.shape[0])


def fir_filter_wrap(x: torch.Tensor, kernel: torch.Tensor, left: int, right: int) -> torch.Tensor:
    """:func:`fir_filter` of a periodic image: circular padding ``left`` before and ``right``
    after each axis (``left + right = k - 1`` keeps the size)."""
    k = _as_depthwise(kernel, x).flip(2, 3)
    x = functional.pad(x, [left, right, left, right], mode="circular")
    return functional.conv2d(x, k, groups=k.shape[0])


def conv_same(x: torch.Tensor, weight: torch.Tensor, wrap: bool = False,
              groups: int = 1) -> torch.Tensor:
    """A stride-1 convolution that keeps the size: zero padding of ``k // 2``, or circular
    padding (``wrap``: the image is one period of a repeating one)."""
    p = weight.shape[-1] // 2
    if wrap and p:
        return functional.conv2d(functional.pad(x, [p, p, p, p], mode="circular"), weight,
                                 groups=groups)
    return functional.conv2d(x, weight, padding=p, groups=groups)


def wrap_fold(x: torch.Tensor, size: int, offset: int = 0) -> torch.Tensor:
    """One period ``[N, C, size, size]`` of a transposed convolution's full output ``x`` of a
    periodic input: the rows and columns outside ``[offset, offset + size)`` are added onto
    those they wrap to (what the zero-padded output crops away)."""
    for dim in (2, 3):
        main = x.narrow(dim, offset, size)
        if offset:
            head = x.narrow(dim, 0, offset)                  # belongs to size-offset .. size-1
            main = torch.cat([main.narrow(dim, 0, size - offset),
                              main.narrow(dim, size - offset, offset) + head], dim)
        extra = x.shape[dim] - offset - size
        if extra > 0:
            tail = x.narrow(dim, offset + size, extra)       # belongs to 0 .. extra-1
            main = torch.cat([main.narrow(dim, 0, extra) + tail,
                              main.narrow(dim, extra, size - extra)], dim)
        x = main
    return x


def fir_upsample_2x(x: torch.Tensor, kernel: torch.Tensor, wrap: bool = False) -> torch.Tensor:
    """Zero-insertion x2, pad (k/2, k/2 - 1) per axis, FIR: ``[N, C, H, W] -> [N, C, 2H, 2W]``.

    ``kernel`` (``[k, k]`` or ``[C, 1, k, k]``) carries the gain (4 for the authors' skip
    up-sampling, whose padding is (2, 1) for k = 4). Done as one depthwise transposed
    convolution, which is the same arithmetic. ``wrap``: the input is one period of a
    repeating image and so is the output (:func:`wrap_fold`).
    """
    k = _as_depthwise(kernel, x)
    # conv_transpose2d(stride 2, padding p) = zero insertion (2H-1 samples), padding k-1-p per
    # side, true convolution with its weight. p = k/2 - 1 gives k/2 zeros on the left and
    # k/2 - 1 + the trailing inserted zero on the right.
    p = k.shape[-1] // 2 - 1
    if wrap:
        full = functional.conv_transpose2d(x, k, stride=2, groups=k.shape[0])
        return wrap_fold(full, 2 * x.shape[-1], p)
    return functional.conv_transpose2d(x, k, stride=2, padding=p, groups=k.shape[0])


# ---------------------------------------------------------------------------------------------
# Layers


def lrelu(x: torch.Tensor) -> torch.Tensor:
    """The networks' activation: leaky ReLU (slope 0.2) times sqrt 2."""
    return functional.leaky_relu(x, LRELU_SLOPE) * LRELU_GAIN


def _channel_affine(x: torch.Tensor, scale: torch.Tensor | None,
                    shift: torch.Tensor | None) -> torch.Tensor:
    """``x [1, C, H, W] · scale [C] + shift [C]`` (either may be None) in one pass over ``x``,
    and one pass back: the eval-mode batch norm kernel with mean 0, variance 1 and eps 0, whose
    backward gives the input and ``scale`` gradients together (``x * s`` in autograd costs three
    passes back: two products and a sum). bf16 ``x`` takes float32 ``scale``/``shift``, as that
    kernel requires, and accumulates the ``scale`` gradient in float32."""
    c = x.shape[1]
    stat = torch.float32 if x.dtype in (torch.bfloat16, torch.float16) else x.dtype
    mean = torch.zeros(c, dtype=stat, device=x.device)
    var = torch.ones(c, dtype=stat, device=x.device)
    return functional.batch_norm(x, mean, var, None if scale is None else scale.to(stat),
                        None if shift is None else shift.to(stat), False, 0.0, 0.0)


def _demodulation(styles: torch.Tensor, wsq: torch.Tensor) -> torch.Tensor:
    """The unfused form's demodulation coefficients ``[N, O]`` from the styles ``[N, I]`` and
    ``wsq [I, O] = sum_kk W[o, i]²``: ``sum_{i,k,k} (W[o,i,k,k] s[n,i])² = sum_i s[n,i]² wsq``."""
    return torch.rsqrt(styles.square() @ wsq + DEMOD_EPS)


class TransposedConvStride2(torch.autograd.Function):
    """``conv_transpose2d(x, weight, stride=2)`` for a frozen ``weight [I, O, k, k]``, computed
    as the input gradient of the stride-2 convolution with that weight (the same arithmetic:
    the transposed convolution is that convolution's adjoint). On bf16 channels_last tensors
    oneDNN runs it 2.5x faster this way than as ``conv_transpose2d`` (12 against 30 ms for
    256 -> 128 channels at 128², one thread, Intel AMX). The backward to ``x`` is the
    stride-2 convolution itself."""

    @staticmethod
    def forward(ctx, x, weight):
        n, _, h, w = x.shape
        k = weight.shape[-1]
        fmt = (torch.channels_last if x.is_contiguous(memory_format=torch.channels_last)
               and not x.is_contiguous() else torch.contiguous_format)
        like = torch.empty((n, weight.shape[1], 2 * (h - 1) + k, 2 * (w - 1) + k), dtype=x.dtype,
                           device=x.device, memory_format=fmt)  # its sizes only: not read
        ctx.save_for_backward(weight)
        return torch.ops.aten.convolution_backward(
            x, like, weight, None, [2, 2], [0, 0], [1, 1], False, [0, 0], 1,
            [True, False, False])[0]

    @staticmethod
    def backward(ctx, g):
        (weight,) = ctx.saved_tensors
        return functional.conv2d(g, weight, stride=2), None


class FullyConnected(nn.Module):
    """Equalized-lr dense layer: ``act(x·Wᵀ·lr_mult/sqrt(in) + b·lr_mult + bias_offset)``.

    ``weight`` is stored ``[out, in]``, ``bias`` ``[out]`` (raw values).
    """

    def __init__(
        self,
        in_features: int,                  # input features
        out_features: int,                 # output features
        lr_mult: float = 1.0,              # learning-rate multiplier (run-time scale)
        bias_offset: float = 0.0,          # constant added at run time (1 for styles)
        activation: str = "linear",        # "linear" or "lrelu" (slope 0.2, gain sqrt 2)
    ):
        super().__init__()
        if activation not in ("linear", "lrelu"):
            raise ModelError(f"activation must be 'linear' or 'lrelu', got {activation!r}")
        self.weight = nn.Parameter(torch.randn(out_features, in_features) / lr_mult)
        self.bias = nn.Parameter(torch.zeros(out_features))
        self.weight_gain = lr_mult / math.sqrt(in_features)
        self.lr_mult = lr_mult
        self.bias_offset = bias_offset
        self.activation = activation

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = functional.linear(x, self.weight) * self.weight_gain  # [N, out]
        b = self.bias * self.lr_mult
        if self.bias_offset:
            b = b + self.bias_offset
        x = x + b
        return lrelu(x) if self.activation == "lrelu" else x

    def extra_repr(self) -> str:
        o, i = self.weight.shape
        return f"in={i}, out={o}, lr_mult={self.lr_mult}, act={self.activation}"


class ModulatedConv(nn.Module):
    """Style-modulated convolution with optional x2 up-sampling, noise and activation.

    ``forward(x [N, C_in, H, W], w [N, w_dim], noise [N|1, 1, H', W'] or None)`` returns
    ``[N, C_out, H', W']`` with H' = 2H for ``up``. Parameters: ``affine`` (the style dense layer,
    ``weight`` [C_in, w_dim], ``bias`` [C_in]), ``weight`` [C_out, C_in, k, k], ``bias`` [C_out],
    ``noise_strength`` [] (when ``add_noise``).
    """

    def __init__(
        self,
        in_channels: int,                  # C_in
        out_channels: int,                 # C_out
        w_dim: int,                        # style input size
        kernel_size: int,                  # 3 for convs, 1 for ToRGB
        up: bool = False,                  # x2 up-sampling (conv_transpose + FIR)
        demodulate: bool = True,           # weight demodulation
        add_noise: bool = True,            # per-layer noise input with learned strength
        activation: str = "lrelu",         # "lrelu" or "linear"
        fir_kernel: Sequence[int] = (1, 3, 3, 1),  # blur taps after the up-sampling
    ):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.up = up
        self.demodulate = demodulate
        self.add_noise = add_noise
        self.activation = activation
        self.affine = FullyConnected(w_dim, in_channels, bias_offset=1.0)
        self.weight = nn.Parameter(torch.randn(out_channels, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.zeros(out_channels))
        if add_noise:
            self.noise_strength = nn.Parameter(torch.zeros([]))
        self.weight_gain = 1.0 / math.sqrt(in_channels * kernel_size * kernel_size)
        self._precomputed: tuple[torch.Tensor, torch.Tensor] | None = None  # precompute()
        self._memory_format: torch.memory_format | None = None  # precompute(): _frozen_single's
        self._fir_weight: torch.Tensor | None = None             # precompute(): fir, that format
        self.one_sample_path = True  # precomputed, one sample: _frozen_single (False: unfused)
        self.wrap = False            # circular padding: the maps are one period of a tiling
        if up:
            # FIR after the transposed conv: gain 4 (= up**2), padding 1 on every side.
            self.register_buffer("fir", fir_depthwise(fir_kernel, 4.0, out_channels), persistent=False)
            k = len(fir_kernel)
            self._fir_pad = ((k - 2) // 2, (k - 2) // 2, (k - 2) // 2, (k - 2) // 2)

    def extra_repr(self) -> str:
        return (f"in={self.in_channels}, out={self.out_channels}, k={self.kernel_size}, "
                f"up={self.up}, demod={self.demodulate}, noise={self.add_noise}, "
                f"act={self.activation}" + (", wrap" if self.wrap else ""))

    def _up_blur(self, x: torch.Tensor, fir: torch.Tensor, size: int) -> torch.Tensor:
        """The FIR after the transposed convolution ``x`` ``[N, O, 2H+1, 2W+1]``: ``[N, O,
        size, size]`` (size = 2H), zero-padded, or folded and circular with ``wrap``."""
        if not self.wrap:
            return fir_filter(x, fir, self._fir_pad)
        left = self._fir_pad[0]
        return fir_filter_wrap(wrap_fold(x, size), fir, left, fir.shape[-1] - 1 - left)

    def _fused(self, x: torch.Tensor, styles: torch.Tensor) -> torch.Tensor:
        n, c, h, w_ = x.shape
        k = self.kernel_size
        wt = self.weight[None] * self.weight_gain * styles[:, None, :, None, None]  # [N, O, I, k, k]
        if self.demodulate:
            wt = wt / torch.sqrt(wt.square().sum(dim=(2, 3, 4), keepdim=True) + DEMOD_EPS)
        x = x.reshape(1, n * c, h, w_)  # [1, N*I, H, W]
        if self.up:
            # conv_transpose weight layout [N*I, O, k, k], spatially flipped (reference 1.2)
            wt = wt.flip(3, 4).transpose(1, 2).reshape(n * c, self.out_channels, k, k)
            x = functional.conv_transpose2d(x, wt, stride=2, groups=n)  # [1, N*O, 2H+1, 2W+1]
        else:
            wt = wt.reshape(n * self.out_channels, c, k, k)
            x = conv_same(x, wt, self.wrap, groups=n)  # [1, N*O, H, W]
        return x.reshape(n, self.out_channels, x.shape[2], x.shape[3])

    def _weight_terms(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The weight-only terms of the unfused form: the scaled weight (for ``up`` in the
        transposed convolution's layout, spatially flipped) and ``sum_kk W[o, i]²`` as
        ``[I, O]``; the ones :meth:`precompute` stored, when it was called."""
        if self._precomputed is not None:
            return self._precomputed
        wt = self.weight * self.weight_gain  # [O, I, k, k]
        wsq = wt.square().sum(dim=(2, 3)).t()  # [I, O]
        if self.up:
            wt = wt.flip(2, 3).transpose(0, 1)  # [I, O, k, k]
        return wt, wsq

    @torch.no_grad()
    def precompute(self, memory_format: torch.memory_format | None = None) -> None:
        """Compute the weight-only terms of the unfused form once, for a copy whose weights will
        not change again (a fit's frozen generator,
        :func:`~mgan_training.networks.precompute_weights`): they are otherwise recomputed, and
        the transposed weight copied, at every call. Same values.

        ``memory_format`` (``torch.channels_last`` or ``torch.contiguous_format``; default:
        the weight's) is the one the one-sample path (:meth:`_frozen_single`) runs this layer
        in: it converts its input to it."""
        self._precomputed = None
        if memory_format is None:
            memory_format = (torch.channels_last if strictly_channels_last(self.weight)
                             else torch.contiguous_format)
        wt, wsq = self._weight_terms()
        self._memory_format = memory_format
        # clone, not contiguous: a 1x1 or depthwise weight of a channels_last copy is also
        # "contiguous", and its strides would still make the convolution's output channels_last
        self._precomputed = (wt.clone(memory_format=memory_format), wsq.contiguous())
        if self.up:
            self._fir_weight = self.fir.clone(memory_format=memory_format)

    @property
    def one_sample_ready(self) -> bool:
        """Whether an unfused call with one input and one latent takes :meth:`_frozen_single`
        (the weights are precomputed and ``one_sample_path`` is on)."""
        return self._precomputed is not None and self.one_sample_path

    def _unfused(self, x: torch.Tensor, styles: torch.Tensor) -> torch.Tensor:
        wt, wsq = self._weight_terms()
        x = x * styles[:, :, None, None]  # [N, I, H, W]
        if self.up:
            x = functional.conv_transpose2d(x, wt, stride=2)  # [N, O, 2H+1, 2W+1]
        else:
            x = conv_same(x, wt, self.wrap)  # [N, O, H, W]
        if self.demodulate:
            x = x * _demodulation(styles, wsq)[:, :, None, None]
        return x

    def _frozen_single(self, x: torch.Tensor, styles: torch.Tensor,
                       noise: torch.Tensor | None) -> torch.Tensor:
        """The unfused form for one sample of a precomputed (frozen) copy, as a fit evaluates
        it, with fewer passes over the activations: the style and the demodulation (moved after
        the FIR, with which a per-channel factor commutes) as :func:`_channel_affine`, the bias
        with the demodulation, the lrelu gain folded into the factors (``lrelu(g z) = g lrelu(z)``
        for ``g > 0``) and the activation in place. Same values as :meth:`forward`'s other path
        up to rounding."""
        wt, wsq = self._weight_terms()
        size = 2 * x.shape[-1]
        x = _channel_affine(x.contiguous(memory_format=self._memory_format), styles[0], None)
        if self.up:
            if x.dtype == torch.bfloat16 and x.device.type == "cpu":  # [1, O, 2H+1, 2W+1]
                x = TransposedConvStride2.apply(x, wt)
            else:   # fp32 (as fast) or a GPU (not measured): conv_transpose2d
                x = functional.conv_transpose2d(x, wt, stride=2)
            x = self._up_blur(x, self._fir_weight, size)  # [1, O, 2H, 2W]
        else:
            x = conv_same(x, wt, self.wrap)  # [1, O, H, W]
        gain = LRELU_GAIN if self.activation == "lrelu" else 1.0
        scale = _demodulation(styles, wsq)[0] if self.demodulate else None
        if gain != 1.0:
            scale = (torch.full_like(self.bias, gain) if scale is None else scale * gain)
        x = _channel_affine(x, scale, self.bias * gain if gain != 1.0 else self.bias)
        if self.add_noise and noise is not None:
            x = x + noise * (self.noise_strength * gain)
        return functional.leaky_relu(x, LRELU_SLOPE, inplace=True) if self.activation == "lrelu" else x

    def forward(
        self,
        x: torch.Tensor,
        w: torch.Tensor,
        noise: torch.Tensor | None = None,
        fused_modconv: bool = True,
    ) -> torch.Tensor:
        styles = self.affine(w)  # [N, I]
        if (self.one_sample_ready and not fused_modconv
                and x.shape[0] == 1 and styles.shape[0] == 1):
            return self._frozen_single(x, styles, noise)
        size = 2 * x.shape[-1]
        x = self._fused(x, styles) if fused_modconv else self._unfused(x, styles)
        if self.up:
            x = self._up_blur(x, self.fir, size)  # [N, O, 2H, 2W]
        if self.add_noise and noise is not None:
            x = x + noise * self.noise_strength
        x = x + self.bias[None, :, None, None]
        return lrelu(x) if self.activation == "lrelu" else x



def strictly_channels_last(t: torch.Tensor) -> bool:
    """Whether ``t`` is channels_last and not also contiguous (a 1x1 weight can be both)."""
    return t.is_contiguous(memory_format=torch.channels_last) and not t.is_contiguous()

