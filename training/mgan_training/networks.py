"""StyleGAN2 config-F "skip" generator for 9-channel SVBRDF maps, and the configs of both networks.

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

The layers (FIR filters, :class:`~mgan_training.layers.FullyConnected`, the fused and unfused
forms of :class:`~mgan_training.layers.ModulatedConv`) are in :mod:`mgan_training.layers`; the
residual discriminator, whose :class:`DiscriminatorConfig` is here, in
:mod:`mgan_training.discriminator`. A fit's frozen copy (:func:`precompute_weights`) evaluates
one sample of the unfused form with fewer passes over the activations.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from mgan_runtime.errors import ModelError

from .layers import (
    FullyConnected,
    ModulatedConv,
    fir_depthwise,
    fir_upsample_2x,
    strictly_channels_last,
)

log = logging.getLogger(__name__)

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


PADDINGS = ("zeros", "circular")   # GeneratorConfig.padding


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
    padding: str = "zeros"                 # "zeros" (the paper's) or "circular": every padding
                                           # wraps, so the maps tile and have no rim (set_wrap)

    def __post_init__(self):
        _check_resolution("GeneratorConfig", self.resolution)
        for name in ("img_channels", "z_dim", "w_dim", "mapping_layers", "fmaps_base", "fmaps_max"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ModelError(f"GeneratorConfig.{name} must be a positive int, got {v!r}")
        if len(self.fir_kernel) < 2 or len(self.fir_kernel) % 2:
            raise ModelError(f"GeneratorConfig.fir_kernel must have an even length >= 2, "
                             f"got {self.fir_kernel!r}")
        if self.padding not in PADDINGS:
            raise ModelError(f"GeneratorConfig.padding must be one of {', '.join(PADDINGS)}, "
                             f"got {self.padding!r}")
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

    def summary(self) -> str:
        """One line naming the sizes, for messages."""
        return (f"{self.resolution}², z_dim {self.z_dim}, w_dim {self.w_dim}, "
                f"{self.mapping_layers} mapping layers, fmaps {self.fmaps_base}/{self.fmaps_max}, "
                f"{self.padding} padding")

    def same_weights(self, other: GeneratorConfig) -> bool:
        """Whether ``other`` builds the same weights: equal but perhaps for the padding, which
        changes no parameter (so a checkpoint fine-tunes with the other one)."""
        return dataclasses.replace(other, padding=self.padding) == self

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
        self.wrap = False   # circular padding everywhere (set_wrap): maps that tile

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
                img = y if img is None else y + fir_upsample_2x(img, self.skip_fir, self.wrap)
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
        set_wrap(self, config.padding == "circular")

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


# A channels_last CPU copy's layers with at most this many input and output channels run NCHW
# in the one-sample path: the default model's 256² layers (8 channels) and its 128² ones (16).
# There, channels_last ran slower on two threads than on one (the per-channel passes, e.g. the
# batch-norm kernel's backward, split 8 channels badly): the default generator's forward and
# backward took 59 ms channels_last against 39 ms with this rule (bf16 and fp32 alike, 2
# threads, Intel Xeon AMX); 47-49 ms either way on one thread. The paper's generator (128 or
# more channels) is unchanged: NCHW made it slower (260 -> 395 ms for its 128 -> 9 ToRGB).
NCHW_MAX_CHANNELS = 16


def set_wrap(module: nn.Module, wrap: bool = True) -> nn.Module:
    """Switch every padding of a generator (or its synthesis network) between zeros and
    circular, in place; returns the module. With ``wrap`` the convolutions, the transposed
    convolutions of the up-sampling layers with their FIR, and the skip up-sampling all treat
    their input as one period of a repeating image, so the maps tile exactly (TileGen, Zhou et
    al. 2022); the weights are the same, so a model trained with zero padding runs unchanged
    inside and without the border it learned at the edges. Copy first to keep the original."""
    for m in module.modules():
        if isinstance(m, (ModulatedConv, SynthesisNetwork)):
            m.wrap = bool(wrap)
    return module


def precompute_weights(module: nn.Module, nchw_max_channels: int = NCHW_MAX_CHANNELS) -> nn.Module:
    """Call :meth:`ModulatedConv.precompute` on every modulated convolution of ``module`` (a
    frozen copy that is only evaluated from now on, in its final dtype and memory format) and
    return it. Training a module after this would use stale weights: only for copies.

    In a channels_last copy on a CPU, a layer with at most ``nchw_max_channels`` input and
    output channels runs NCHW in the one-sample path (:data:`NCHW_MAX_CHANNELS`)."""
    convs = [m for m in module.modules() if isinstance(m, ModulatedConv)]
    # the copy's format, from its 3x3 weights (a 1x1 weight's strides fit both formats)
    cl = any(strictly_channels_last(m.weight) for m in convs)
    for m in convs:
        small = (m.weight.device.type == "cpu"
                 and max(m.in_channels, m.out_channels) <= nchw_max_channels)
        m.precompute(torch.channels_last if cl and not small else torch.contiguous_format)
    return module


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameter elements."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
