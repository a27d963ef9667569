"""StyleGAN2 config-F "skip" generator and residual discriminator for 9-channel SVBRDF maps.

The generator is the architecture of the authors' MaterialGAN network (HiGAN's port of
StyleGAN2, reference section 1.2) with every size a :class:`GeneratorConfig` field:

* mapping: PixelNorm, then ``mapping_layers`` equalized fully-connected layers with
  lr multiplier 0.01 and lrelu(0.2)·√2 (the last one included);
* synthesis: a learned constant ``[1, C, 4, 4]``; then per layer ``L`` a modulated 3x3 conv
  (``L`` odd: up-sampling, conv_transpose stride 2 with flipped weights then a 4x4 FIR
  ``[1,3,3,1]`` blur of gain 4), style ``s = A·w / sqrt(w_dim) + b + 1``, demodulation,
  ``+ noise · noise_strength``, ``+ bias``, lrelu(0.2)·√2; after every even layer a 1x1 ToRGB
  (no demodulation, no noise, linear) reading W+ row ``L + 1`` (so ToRGB ``k`` reads row
  ``2k + 1``), summed with the FIR-up-sampled previous image ("skip" architecture);
* no output activation: the maps are raw values, clamped afterwards (``mgan_runtime.maps``).

Weights are stored raw and scaled at run time (equalized learning rate): conv weights by
``1/sqrt(C_in·k²)``, fully-connected weights by ``lr_mult/sqrt(in)``, mapping biases by
``lr_mult``. Conv weights are stored in the PyTorch layout ``[C_out, C_in, k, k]``; the authors'
TF layout ``[k, k, C_in, C_out]`` is permuted by the importer (``mgan_training.legacy``). The
style biases are stored without the +1 (the TF convention, as in the authors' file): a new
network starts with ``b = 0``, i.e. styles around 1.

Noise is an explicit argument of :meth:`Synthesis.forward`: a list of ``num_layers`` tensors
``[N or 1, 1, r, r]`` in layer order; the network keeps no noise state.

The modulated convolution has two numerically equal implementations: *fused* (the style folded
into a per-sample weight, one grouped convolution; fast for training) and *unfused* (one shared
weight, the input scaled by the style and the output by the demodulation coefficients; its graph
has no batch-dependent ``groups`` and is what the ONNX export uses, so the batch axis stays
dynamic). Select it with ``fused_modconv`` at call time. A fit's frozen copy
(:func:`precompute_weights`) evaluates one sample of the unfused form with fewer passes over
the activations (:meth:`ModulatedConv._frozen_single`): the same values up to rounding.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mgan_runtime.errors import ModelError

log = logging.getLogger(__name__)

LRELU_SLOPE = 0.2
LRELU_GAIN = math.sqrt(2.0)
DEMOD_EPS = 1e-8
PIXELNORM_EPS = 1e-8


def _check_resolution(name: str, resolution: int) -> int:
    if not isinstance(resolution, int) or resolution < 4 or resolution & (resolution - 1):
        raise ModelError(f"{name}.resolution must be a power of two >= 4, got {resolution!r}")
    return int(math.log2(resolution))


def config_from_dict(cls, d, error=ModelError):
    """A frozen config dataclass from a plain dict (JSON, checkpoint): unknown fields raise
    ``error``; lists become tuples (of the element type of the field's default)."""
    if not isinstance(d, Mapping):
        raise error(f"{cls.__name__} must be a dict, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise error(f"{cls.__name__}: unknown field(s) {', '.join(unknown)}")
    kw = dict(d)
    for name, value in kw.items():
        default = fields[name].default
        if isinstance(default, tuple) and isinstance(value, (list, tuple)):
            kind = type(default[0]) if default else (lambda v: v)
            kw[name] = tuple(kind(v) for v in value)
    return cls(**kw)



def _config_to_dict(cfg) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()}


# ---------------------------------------------------------------------------------------------
# Configs


@dataclass(frozen=True)
class GeneratorConfig:
    """Sizes of the generator. The defaults are the authors' MaterialGAN network."""

    resolution: int = 256                  # output size R (power of two >= 4)
    img_channels: int = 9                  # output channels (the 9-channel SVBRDF maps)
    z_dim: int = 512                       # input latent z size
    w_dim: int = 512                       # intermediate latent w size (and mapping width)
    mapping_layers: int = 8                # fully-connected layers of the mapping network
    mapping_lr_mult: float = 0.01          # learning-rate multiplier of the mapping layers
    fmaps_base: int = 32768                # channels at resolution r: min(fmaps_base // r, fmaps_max)
    fmaps_max: int = 512                   # channel cap
    fir_kernel: tuple[int, ...] = (1, 3, 3, 1)  # separable FIR of the up-sampling (even length)
    w_avg_beta: float = 0.995              # EMA decay of w_avg when tracked during training

    def __post_init__(self):
        _check_resolution("GeneratorConfig", self.resolution)
        for name in ("img_channels", "z_dim", "w_dim", "mapping_layers", "fmaps_base", "fmaps_max"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ModelError(f"GeneratorConfig.{name} must be a positive int, got {v!r}")
        if len(self.fir_kernel) < 2 or len(self.fir_kernel) % 2:
            raise ModelError(f"GeneratorConfig.fir_kernel must have an even length >= 2, "
                             f"got {self.fir_kernel!r}")
        if self.fmaps_base // self.resolution < 1:
            raise ModelError(f"GeneratorConfig.fmaps_base {self.fmaps_base} gives no channels at "
                             f"resolution {self.resolution}")

    @property
    def log2_resolution(self) -> int:
        return int(math.log2(self.resolution))

    @property
    def num_layers(self) -> int:
        """Number of modulated 3x3 convs = number of noise inputs (13 at 256 px)."""
        return 2 * self.log2_resolution - 3

    @property
    def num_ws(self) -> int:
        """Rows of W+ (14 at 256 px): one per conv layer plus one for the last ToRGB."""
        return self.num_layers + 1

    @property
    def num_torgb(self) -> int:
        return self.log2_resolution - 1

    def channels(self, res: int) -> int:
        """Feature channels at resolution ``res``."""
        return min(self.fmaps_base // res, self.fmaps_max)

    @property
    def layer_resolutions(self) -> tuple[int, ...]:
        """Output resolution of each conv layer: 4, 8, 8, 16, 16, ..., R, R."""
        return (4,) + tuple(2 ** (i // 2 + 3) for i in range(self.num_layers - 1))

    @property
    def noise_shapes(self) -> tuple[tuple[int, int, int, int], ...]:
        """Shape of each noise input at batch 1, ``(1, 1, r, r)``, in layer order."""
        return tuple((1, 1, r, r) for r in self.layer_resolutions)

    def to_dict(self) -> dict:
        """Plain-types dict (lists for tuples) for checkpoints and manifests."""
        return _config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> GeneratorConfig:
        """Inverse of :meth:`to_dict`; unknown fields raise :class:`ModelError`."""
        return config_from_dict(cls, d)


@dataclass(frozen=True)
class DiscriminatorConfig:
    """Sizes of the residual discriminator (StyleGAN2 config F)."""

    resolution: int = 256                  # input size R (power of two >= 4)
    img_channels: int = 9                  # input channels (the 9-channel SVBRDF maps)
    fmaps_base: int = 32768                # channels at resolution r: min(fmaps_base // r, fmaps_max)
    fmaps_max: int = 512                   # channel cap
    mbstd_group_size: int = 4              # minibatch-std group size (min'ed with the batch)
    mbstd_num_features: int = 1            # minibatch-std feature channels appended
    fir_kernel: tuple[int, ...] = (1, 3, 3, 1)  # separable FIR of the down-sampling

    def __post_init__(self):
        _check_resolution("DiscriminatorConfig", self.resolution)
        for name in ("img_channels", "fmaps_base", "fmaps_max", "mbstd_group_size",
                     "mbstd_num_features"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ModelError(f"DiscriminatorConfig.{name} must be a positive int, got {v!r}")
        if len(self.fir_kernel) < 2 or len(self.fir_kernel) % 2:
            raise ModelError(f"DiscriminatorConfig.fir_kernel must have an even length >= 2, "
                             f"got {self.fir_kernel!r}")

    @property
    def log2_resolution(self) -> int:
        return int(math.log2(self.resolution))

    def channels(self, res: int) -> int:
        """Feature channels at resolution ``res``."""
        return max(1, min(self.fmaps_base // res, self.fmaps_max))

    def to_dict(self) -> dict:
        return _config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DiscriminatorConfig:
        return config_from_dict(cls, d)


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
        return F.conv2d(x, k, padding=pad[0], groups=k.shape[0])
    x = F.pad(x, list(pad))
    return F.conv2d(x, k, groups=k.shape[0])


def fir_upsample_2x(x: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """Zero-insertion x2, pad (k/2, k/2 - 1) per axis, FIR: ``[N, C, H, W] -> [N, C, 2H, 2W]``.

    ``kernel`` (``[k, k]`` or ``[C, 1, k, k]``) carries the gain (4 for the authors' skip
    up-sampling, whose padding is (2, 1) for k = 4). Done as one depthwise transposed
    convolution, which is the same arithmetic.
    """
    k = _as_depthwise(kernel, x)
    # conv_transpose2d(stride 2, padding p) = zero insertion (2H-1 samples), padding k-1-p per
    # side, true convolution with its weight. p = k/2 - 1 gives k/2 zeros on the left and
    # k/2 - 1 + the trailing inserted zero on the right.
    p = k.shape[-1] // 2 - 1
    return F.conv_transpose2d(x, k, stride=2, padding=p, groups=k.shape[0])


# ---------------------------------------------------------------------------------------------
# Layers


def _lrelu(x: torch.Tensor) -> torch.Tensor:
    return F.leaky_relu(x, LRELU_SLOPE) * LRELU_GAIN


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
    return F.batch_norm(x, mean, var, None if scale is None else scale.to(stat),
                        None if shift is None else shift.to(stat), False, 0.0, 0.0)


def _demodulation(styles: torch.Tensor, wsq: torch.Tensor) -> torch.Tensor:
    """The unfused form's demodulation coefficients ``[N, O]`` from the styles ``[N, I]`` and
    ``wsq [I, O] = sum_kk W[o, i]²``: ``sum_{i,k,k} (W[o,i,k,k] s[n,i])² = sum_i s[n,i]² wsq``."""
    return torch.rsqrt(styles.square() @ wsq + DEMOD_EPS)


class _TransposedConvStride2(torch.autograd.Function):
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
        return F.conv2d(g, weight, stride=2), None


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
        x = F.linear(x, self.weight) * self.weight_gain  # [N, out]
        b = self.bias * self.lr_mult
        if self.bias_offset:
            b = b + self.bias_offset
        x = x + b
        return _lrelu(x) if self.activation == "lrelu" else x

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
        if up:
            # FIR after the transposed conv: gain 4 (= up**2), padding 1 on every side.
            self.register_buffer("fir", fir_depthwise(fir_kernel, 4.0, out_channels), persistent=False)
            k = len(fir_kernel)
            self._fir_pad = ((k - 2) // 2, (k - 2) // 2, (k - 2) // 2, (k - 2) // 2)

    def extra_repr(self) -> str:
        return (f"in={self.in_channels}, out={self.out_channels}, k={self.kernel_size}, "
                f"up={self.up}, demod={self.demodulate}, noise={self.add_noise}, "
                f"act={self.activation}")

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
            x = F.conv_transpose2d(x, wt, stride=2, groups=n)  # [1, N*O, 2H+1, 2W+1]
        else:
            wt = wt.reshape(n * self.out_channels, c, k, k)
            x = F.conv2d(x, wt, padding=k // 2, groups=n)  # [1, N*O, H, W]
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
        not change again (a fit's frozen generator, :func:`precompute_weights`): they are
        otherwise recomputed, and the transposed weight copied, at every call. Same values.

        ``memory_format`` (``torch.channels_last`` or ``torch.contiguous_format``; default:
        the weight's) is the one the one-sample path (:meth:`_frozen_single`) runs this layer
        in: it converts its input to it."""
        self._precomputed = None
        if memory_format is None:
            memory_format = (torch.channels_last if _strictly_channels_last(self.weight)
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
            x = F.conv_transpose2d(x, wt, stride=2)  # [N, O, 2H+1, 2W+1]
        else:
            x = F.conv2d(x, wt, padding=self.kernel_size // 2)  # [N, O, H, W]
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
        x = _channel_affine(x.contiguous(memory_format=self._memory_format), styles[0], None)
        if self.up:
            if x.dtype == torch.bfloat16 and x.device.type == "cpu":  # [1, O, 2H+1, 2W+1]
                x = _TransposedConvStride2.apply(x, wt)
            else:   # fp32 (as fast) or a GPU (not measured): conv_transpose2d
                x = F.conv_transpose2d(x, wt, stride=2)
            x = fir_filter(x, self._fir_weight, self._fir_pad)  # [1, O, 2H, 2W]
        else:
            x = F.conv2d(x, wt, padding=self.kernel_size // 2)  # [1, O, H, W]
        gain = LRELU_GAIN if self.activation == "lrelu" else 1.0
        scale = _demodulation(styles, wsq)[0] if self.demodulate else None
        if gain != 1.0:
            scale = (torch.full_like(self.bias, gain) if scale is None else scale * gain)
        x = _channel_affine(x, scale, self.bias * gain if gain != 1.0 else self.bias)
        if self.add_noise and noise is not None:
            x = x + noise * (self.noise_strength * gain)
        return F.leaky_relu(x, LRELU_SLOPE, inplace=True) if self.activation == "lrelu" else x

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
        x = self._fused(x, styles) if fused_modconv else self._unfused(x, styles)
        if self.up:
            x = fir_filter(x, self.fir, self._fir_pad)  # [N, O, 2H, 2W]
        if self.add_noise and noise is not None:
            x = x + noise * self.noise_strength
        x = x + self.bias[None, :, None, None]
        return _lrelu(x) if self.activation == "lrelu" else x


class MappingNetwork(nn.Module):
    """z ``[N, z_dim]`` -> w ``[N, w_dim]``: PixelNorm then ``mapping_layers`` dense lrelu layers.

    Parameters ``fc{i}.weight`` [out, in] and ``fc{i}.bias`` [out], i = 0 … mapping_layers-1.
    """

    def __init__(self, config: GeneratorConfig):
        super().__init__()
        self.z_dim = config.z_dim
        self.num_layers = config.mapping_layers
        for i in range(config.mapping_layers):
            fin = config.z_dim if i == 0 else config.w_dim
            self.add_module(f"fc{i}", FullyConnected(fin, config.w_dim, lr_mult=config.mapping_lr_mult,
                                                     activation="lrelu"))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Map z to w.

        Args:
            z: ``[N, z_dim]`` latent codes (any scale: they are pixel-normalized).

        Returns:
            w: ``[N, w_dim]``.
        """
        if z.ndim != 2 or z.shape[1] != self.z_dim:
            raise ModelError(f"z must be [N, {self.z_dim}], got {list(z.shape)}")
        x = z * torch.rsqrt(z.square().mean(dim=1, keepdim=True) + PIXELNORM_EPS)
        for i in range(self.num_layers):
            x = getattr(self, f"fc{i}")(x)
        return x


class SynthesisNetwork(nn.Module):
    """W+ ``[N, num_ws, w_dim]`` and noise -> maps ``[N, img_channels, R, R]``.

    Parameters: ``const`` [1, C(4), 4, 4]; ``layers.{L}`` (L = 0 … num_layers-1, odd L
    up-sample) and ``torgbs.{k}`` (k = 0 … num_torgb-1) :class:`ModulatedConv` modules.
    """

    def __init__(self, config: GeneratorConfig):
        super().__init__()
        self.config = config
        cfg = config
        self.const = nn.Parameter(torch.randn(1, cfg.channels(4), 4, 4))
        layers, torgbs = [], []
        for idx, res in enumerate(cfg.layer_resolutions):
            up = idx % 2 == 1
            cin = cfg.channels(res // 2 if up else res)
            cout = cfg.channels(res)
            layers.append(ModulatedConv(cin, cout, cfg.w_dim, 3, up=up, fir_kernel=cfg.fir_kernel))
            if idx % 2 == 0:
                torgbs.append(ModulatedConv(cout, cfg.img_channels, cfg.w_dim, 1, demodulate=False,
                                            add_noise=False, activation="linear"))
        self.layers = nn.ModuleList(layers)
        self.torgbs = nn.ModuleList(torgbs)
        self.register_buffer("skip_fir", fir_depthwise(cfg.fir_kernel, 4.0, cfg.img_channels),
                             persistent=False)

    def forward(
        self,
        w_plus: torch.Tensor,
        noise: Sequence[torch.Tensor | None],
        fused_modconv: bool = True,
    ) -> torch.Tensor:
        """Synthesize maps.

        Args:
            w_plus: ``[N, num_ws, w_dim]``; row L drives conv layer L, ToRGB k reads row 2k+1.
            noise: ``num_layers`` tensors ``[N or 1, 1, r, r]`` in layer order (shapes
                :attr:`GeneratorConfig.noise_shapes`); an entry may be None for no noise.
            fused_modconv: grouped-conv modulation (True) or the unfused form (False, for
                export with a dynamic batch); numerically equal.

        Returns:
            maps: ``[N, img_channels, R, R]`` raw (unclamped) values, nominally in [-1, 1].
        """
        cfg = self.config
        if w_plus.ndim != 3 or w_plus.shape[1] != cfg.num_ws or w_plus.shape[2] != cfg.w_dim:
            raise ModelError(f"w_plus must be [N, {cfg.num_ws}, {cfg.w_dim}], got {list(w_plus.shape)}")
        if len(noise) != cfg.num_layers:
            raise ModelError(f"noise must be a list of {cfg.num_layers} tensors, got {len(noise)}")
        n = w_plus.shape[0]
        for i, (nz, res) in enumerate(zip(noise, cfg.layer_resolutions)):
            if nz is not None and (nz.ndim != 4 or nz.shape[0] not in (1, n) or nz.shape[1] != 1
                                   or nz.shape[2] != res or nz.shape[3] != res):
                raise ModelError(f"noise[{i}] must be [{n} or 1, 1, {res}, {res}], got {list(nz.shape)}")
        x = self.const.expand(n, -1, -1, -1)  # [N, C, 4, 4]
        img = None
        for idx, layer in enumerate(self.layers):
            x = layer(x, w_plus[:, idx], noise[idx], fused_modconv)  # [N, C, r, r]
            if idx % 2 == 0:
                y = self.torgbs[idx // 2](x, w_plus[:, idx + 1], None, fused_modconv)  # [N, 9, r, r]
                img = y if img is None else y + fir_upsample_2x(img, self.skip_fir)
        return img


class Generator(nn.Module):
    """Mapping + synthesis, with a tracked ``w_avg`` [w_dim] buffer for truncation.

    ``G.mapping(z) -> w [N, w_dim]``; ``G.synthesis(w_plus [N, num_ws, w_dim], noise) -> maps``;
    ``G(z, noise, truncation_psi)`` chains them.
    """

    def __init__(self, config: GeneratorConfig = GeneratorConfig()):
        super().__init__()
        if not isinstance(config, GeneratorConfig):
            raise ModelError(f"config must be a GeneratorConfig, got {type(config).__name__}")
        self.config = config
        self.mapping = MappingNetwork(config)
        self.synthesis = SynthesisNetwork(config)
        self.register_buffer("w_avg", torch.zeros(config.w_dim))

    def make_noise(
        self,
        batch: int = 1,
        mode: str = "zero",
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> list[torch.Tensor]:
        """Noise inputs for :meth:`SynthesisNetwork.forward`; see :func:`make_noise`."""
        if device is None:
            device = self.w_avg.device
        return make_noise(self.config, batch, mode, generator=generator, device=device, dtype=dtype)

    def truncate(self, w: torch.Tensor, truncation_psi: float = 1.0,
                 truncation_cutoff: int | None = None) -> torch.Tensor:
        """Broadcast w to W+ and pull rows < cutoff towards ``w_avg``.

        Args:
            w: ``[N, w_dim]``.
            truncation_psi: 1 = none, 0 = ``w_avg``.
            truncation_cutoff: number of leading W+ rows truncated (None = all).

        Returns:
            w_plus: ``[N, num_ws, w_dim]``.
        """
        w_plus = w[:, None, :].expand(-1, self.config.num_ws, -1)  # [N, num_ws, w_dim]
        if truncation_psi == 1.0:
            return w_plus
        cutoff = self.config.num_ws if truncation_cutoff is None else truncation_cutoff
        rows = torch.arange(self.config.num_ws, device=w.device)[None, :, None] < cutoff
        trunc = self.w_avg.lerp(w_plus, truncation_psi)
        return torch.where(rows, trunc, w_plus)

    @torch.no_grad()
    def update_w_avg(self, w: torch.Tensor, beta: float | None = None) -> None:
        """EMA update ``w_avg <- lerp(mean_N(w), w_avg, beta)`` (training; in place).

        Args:
            w: ``[N, w_dim]`` mapping outputs of the current batch.
            beta: decay, default ``config.w_avg_beta``.
        """
        beta = self.config.w_avg_beta if beta is None else beta
        self.w_avg.copy_(w.detach().mean(dim=0).to(self.w_avg.dtype).lerp(self.w_avg, beta))

    def forward(
        self,
        z: torch.Tensor,
        noise: Sequence[torch.Tensor | None],
        truncation_psi: float = 1.0,
        truncation_cutoff: int | None = None,
        fused_modconv: bool = True,
    ) -> torch.Tensor:
        """``z [N, z_dim]`` -> maps ``[N, img_channels, R, R]`` (mapping, truncation, synthesis)."""
        w = self.mapping(z)  # [N, w_dim]
        w_plus = self.truncate(w, truncation_psi, truncation_cutoff)
        return self.synthesis(w_plus, noise, fused_modconv=fused_modconv)


def make_noise(
    config: GeneratorConfig,
    batch: int = 1,
    mode: str = "zero",
    generator: torch.Generator | None = None,
    device: torch.device | str | None = "cpu",
    dtype: torch.dtype = torch.float32,
) -> list[torch.Tensor]:
    """Make the ``num_layers`` noise inputs ``[batch, 1, r, r]`` in layer order.

    Args:
        config: the generator's config.
        batch: leading size N.
        mode: "zero" (the newer official code's "avg" start) or "random" (N(0, 1)).
        generator: torch.Generator for "random" (on ``device``); None uses torch's default RNG.
        device, dtype: of the tensors.

    Returns:
        list of ``config.num_layers`` tensors.
    """
    if mode == "zero":
        return [torch.zeros((batch,) + s[1:], device=device, dtype=dtype) for s in config.noise_shapes]
    if mode == "random":
        return [torch.randn((batch,) + s[1:], generator=generator, device=device, dtype=dtype)
                for s in config.noise_shapes]
    raise ModelError(f"noise mode must be 'zero' or 'random', got {mode!r}")


TOY_CONFIG = GeneratorConfig(resolution=32, z_dim=32, w_dim=32, mapping_layers=2, fmaps_base=512,
                             fmaps_max=32)


def toy_generator(seed: int = 0) -> Generator:
    """A random 32-px generator (:data:`TOY_CONFIG`) whose noise matters and whose maps mostly
    stay in [-1, 1]: for tests and studies of the fitting that need no trained model.

    Noise strengths are set to 0.2, ToRGB weights scaled by 0.4 and ``w_avg`` set to the mean
    of 2048 mapped draws; the global RNG state is left as it was. Frozen, in eval mode.
    """
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        G = Generator(TOY_CONFIG)
        with torch.no_grad():
            for layer in G.synthesis.layers:
                layer.noise_strength.fill_(0.2)
            for t in G.synthesis.torgbs:
                t.weight.mul_(0.4)
            G.w_avg.copy_(G.mapping(torch.randn(2048, TOY_CONFIG.z_dim)).mean(0))
    return G.eval().requires_grad_(False)


# ---------------------------------------------------------------------------------------------
# Discriminator


class Conv2dLayer(nn.Module):
    """Equalized-lr conv with optional FIR x2 down-sampling; ``weight`` [C_out, C_in, k, k]."""

    def __init__(
        self,
        in_channels: int,                  # C_in
        out_channels: int,                 # C_out
        kernel_size: int,                  # k
        bias: bool = True,                 # learned bias
        activation: str = "lrelu",         # "lrelu" or "linear"
        down: bool = False,                # FIR blur then stride-2 conv
        fir_kernel: Sequence[int] = (1, 3, 3, 1),
    ):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(out_channels, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.weight_gain = 1.0 / math.sqrt(in_channels * kernel_size * kernel_size)
        self.kernel_size = kernel_size
        self.activation = activation
        self.down = down
        if down:
            self.register_buffer("fir", fir_depthwise(fir_kernel, 1.0, in_channels), persistent=False)
            p = len(fir_kernel) - 2 + kernel_size - 1  # TF conv_downsample_2d padding
            self._fir_pad = ((p + 1) // 2, p // 2, (p + 1) // 2, p // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.weight * self.weight_gain
        if self.down:
            x = fir_filter(x, self.fir, self._fir_pad)
            x = F.conv2d(x, w, stride=2)
        else:
            x = F.conv2d(x, w, padding=self.kernel_size // 2)
        if self.bias is not None:
            x = x + self.bias[None, :, None, None]
        return _lrelu(x) if self.activation == "lrelu" else x


class DiscriminatorBlock(nn.Module):
    """Residual block at resolution r: ``[N, C(r), r, r] -> [N, C(r/2), r/2, r/2]``."""

    def __init__(self, cin: int, cout: int, fir_kernel: Sequence[int]):
        super().__init__()
        self.conv0 = Conv2dLayer(cin, cin, 3, fir_kernel=fir_kernel)
        self.conv1 = Conv2dLayer(cin, cout, 3, down=True, fir_kernel=fir_kernel)
        self.skip = Conv2dLayer(cin, cout, 1, bias=False, activation="linear", down=True,
                                fir_kernel=fir_kernel)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.skip(x)
        x = self.conv1(self.conv0(x))
        return (x + y) * math.sqrt(0.5)


def minibatch_std(x: torch.Tensor, group_size: int, num_features: int) -> torch.Tensor:
    """Append the minibatch standard deviation: ``[N, C, H, W] -> [N, C + F, H, W]``."""
    n, c, h, w = x.shape
    g = min(group_size, n)
    if n % g:
        raise ModelError(f"batch size {n} must be divisible by the minibatch-std group size {g}")
    if c % num_features:
        raise ModelError(f"{c} channels are not divisible into {num_features} mbstd features")
    y = x.reshape(g, -1, num_features, c // num_features, h, w)  # [G, M, F, c, H, W]
    y = y - y.mean(dim=0)
    y = (y.square().mean(dim=0) + 1e-8).sqrt()  # [M, F, c, H, W]
    y = y.mean(dim=(2, 3, 4))  # [M, F]
    y = y.reshape(-1, num_features, 1, 1).repeat(g, 1, h, w)  # [N, F, H, W]
    return torch.cat([x, y], dim=1)


class Discriminator(nn.Module):
    """StyleGAN2 residual discriminator: maps ``[N, img_channels, R, R]`` -> logits ``[N, 1]``.

    ``fromrgb`` (1x1) at R, one :class:`DiscriminatorBlock` per resolution R … 8 (``b{r}``),
    then at 4x4: minibatch std, 3x3 conv, dense (C·16 -> C), dense (C -> 1).
    """

    def __init__(self, config: DiscriminatorConfig = DiscriminatorConfig()):
        super().__init__()
        if not isinstance(config, DiscriminatorConfig):
            raise ModelError(f"config must be a DiscriminatorConfig, got {type(config).__name__}")
        self.config = config
        cfg = config
        r = cfg.resolution
        self.fromrgb = Conv2dLayer(cfg.img_channels, cfg.channels(r), 1, fir_kernel=cfg.fir_kernel)
        while r > 4:
            self.add_module(f"b{r}", DiscriminatorBlock(cfg.channels(r), cfg.channels(r // 2),
                                                        cfg.fir_kernel))
            r //= 2
        c4 = cfg.channels(4)
        self.conv = Conv2dLayer(c4 + cfg.mbstd_num_features, c4, 3, fir_kernel=cfg.fir_kernel)
        self.fc = FullyConnected(c4 * 16, c4, activation="lrelu")
        self.out = FullyConnected(c4, 1)

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        """Score maps.

        Args:
            maps: ``[N, img_channels, R, R]``, N divisible by min(mbstd_group_size, N).

        Returns:
            logits: ``[N, 1]`` (real > fake).
        """
        cfg = self.config
        if maps.ndim != 4 or maps.shape[1:] != (cfg.img_channels, cfg.resolution, cfg.resolution):
            raise ModelError(f"maps must be [N, {cfg.img_channels}, {cfg.resolution}, {cfg.resolution}], "
                             f"got {list(maps.shape)}")
        x = self.fromrgb(maps)  # [N, C(R), R, R]
        r = cfg.resolution
        while r > 4:
            x = getattr(self, f"b{r}")(x)
            r //= 2
        x = minibatch_std(x, cfg.mbstd_group_size, cfg.mbstd_num_features)  # [N, C+F, 4, 4]
        x = self.conv(x)  # [N, C, 4, 4]
        x = self.fc(x.flatten(1))  # [N, C]
        return self.out(x)  # [N, 1]


# A channels_last CPU copy's layers with at most this many input and output channels run NCHW
# in the one-sample path: the default model's 256² layers (8 channels) and its 128² ones (16).
# There, channels_last ran slower on two threads than on one (the per-channel passes, e.g. the
# batch-norm kernel's backward, split 8 channels badly): the default generator's forward and
# backward took 59 ms channels_last against 39 ms with this rule (bf16 and fp32 alike, 2
# threads, Intel Xeon AMX); 47-49 ms either way on one thread. The paper's generator (128 or
# more channels) is unchanged: NCHW made it slower (260 -> 395 ms for its 128 -> 9 ToRGB).
NCHW_MAX_CHANNELS = 16


def precompute_weights(module: nn.Module, nchw_max_channels: int = NCHW_MAX_CHANNELS) -> nn.Module:
    """Call :meth:`ModulatedConv.precompute` on every modulated convolution of ``module`` (a
    frozen copy that is only evaluated from now on, in its final dtype and memory format) and
    return it. Training a module after this would use stale weights: only for copies.

    In a channels_last copy on a CPU, a layer with at most ``nchw_max_channels`` input and
    output channels runs NCHW in the one-sample path (:data:`NCHW_MAX_CHANNELS`)."""
    convs = [m for m in module.modules() if isinstance(m, ModulatedConv)]
    # the copy's format, from its 3x3 weights (a 1x1 weight's strides fit both formats)
    cl = any(_strictly_channels_last(m.weight) for m in convs)
    for m in convs:
        small = (m.weight.device.type == "cpu"
                 and max(m.in_channels, m.out_channels) <= nchw_max_channels)
        m.precompute(torch.channels_last if cl and not small else torch.contiguous_format)
    return module


def _strictly_channels_last(t: torch.Tensor) -> bool:
    return t.is_contiguous(memory_format=torch.channels_last) and not t.is_contiguous()


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameter elements."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
