"""The StyleGAN2 (config F) residual discriminator for 9-channel SVBRDF maps.

Its sizes are a :class:`~mgan_training.networks.DiscriminatorConfig`; the layers are
equalized-lr convolutions (:class:`Conv2dLayer`) with an FIR blur before each stride-2
down-sampling, residual blocks down to 4x4, then minibatch std and two dense layers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional

from mgan_runtime.errors import ModelError

from .layers import FullyConnected, fir_depthwise, fir_filter, lrelu
from .networks import DiscriminatorConfig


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
            x = functional.conv2d(x, w, stride=2)
        else:
            x = functional.conv2d(x, w, padding=self.kernel_size // 2)
        if self.bias is not None:
            x = x + self.bias[None, :, None, None]
        return lrelu(x) if self.activation == "lrelu" else x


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
