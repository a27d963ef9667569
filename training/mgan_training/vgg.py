"""Feature extractors of the fitting loss: VGG-19 up to relu4_2, or a weight-free pyramid.

The paper's feature loss (reference section 3.2) compares the activations of relu1_1, relu1_2,
relu3_2 and relu4_2 of an ImageNet VGG-19. :class:`VGGFeatures` is that network truncated at
relu4_2 (10 convolutions of the 16; the authors' newer code ran all 37 layers), with frozen
weights, returning the four activations. Its weights come from a local file only, in one of
two layouts:

* ``torchvision``: the state dict of ``torchvision.models.vgg19`` (``vgg19-dcbb9e9d.pth``,
  keys ``features.{0,2,5,7,10,12,14,16,19,21,23,25,28,30,32,34}.weight`` / ``.bias``, and the
  ``classifier.*`` keys, which are ignored). Input normalization: RGB in [0, 1], minus the
  ImageNet mean (0.485, 0.456, 0.406), divided by the ImageNet std (0.229, 0.224, **0.225**).
  The authors' newer code used 0.255 for blue (a typo); we use the correct value.
* ``caffe``: Gatys' ``vgg_conv.pt`` (32 tensors ``conv1_1.weight`` ... ``conv5_4.bias``), the
  Caffe VGG-19 weights. These were trained on **BGR** images with the mean pixel subtracted in
  0-255 units: we reorder to BGR, subtract (B, G, R) = (0.40760392, 0.45795686, 0.48501961) and
  multiply by 255. The authors' older code fed RGB with the means reordered to RGB, so the first
  convolution saw red and blue swapped; we fix that.

The input of both is the gamma-encoded image in [0, 1], as the photos are stored (ImageNet
networks were trained on sRGB-encoded images). Pooling is max pooling, as VGG was trained and as
the paper-era code used (``pool="avg"`` gives the newer code's average pooling).

:func:`find_vgg_weights` looks for the file: an explicit path, then the environment variable
``MGAN_VGG``, then torch hub's checkpoint cache (``$TORCH_HOME/hub/checkpoints``, default
``~/.cache/torch/hub/checkpoints``) for ``vgg19-dcbb9e9d.pth`` or ``vgg_conv.pt``. Nothing is
ever downloaded.

Without weights, :class:`PyramidFeatures` is the documented fallback: a weight-free multi-scale
term with the same four slots, so that the paper's per-phase layer weights keep their meaning
(fine detail in slots 0-1, coarse structure in 2-3, like the VGG layers at full, full, 1/4 and
1/8 resolution):

* slot 0: horizontal and vertical finite differences of the image, full resolution;
* slot 1: the finest Laplacian-pyramid band ``g0 - up(g1)`` (``g_k`` = 2x2 box down-sampling
  applied k times, ``up`` bilinear), full resolution;
* slot 2: the band ``g2 - up(g3)`` at 1/4 resolution;
* slot 3: the band ``g3 - up(g4)`` at 1/8 resolution.

The fallback is a mild regularizer, nowhere near a substitute for VGG's perceptual features;
its default weight (:data:`DEFAULT_FEATURE_WEIGHTS` ``["pyramid"]``) is 0.5, the best held-out
value of ``bench/fit_quality.py --study fallback`` (its numbers are in docs/benchmarks.md, "Fit
quality on synthetic materials").

Each extractor is called on ``[N, 3, H, W]`` images and returns a list of four tensors
``[N, C_l, H_l, W_l]``; ``kind`` names it ("vgg19-torchvision", "vgg19-caffe", "pyramid") and
``source`` says where its weights came from.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType

import torch
from torch import nn
from torch.nn import functional

from mgan_runtime.errors import ModelError

from .device import onednn_bf16_available

log = logging.getLogger(__name__)

FEATURE_LAYERS = ("relu1_1", "relu1_2", "relu3_2", "relu4_2")
# (name, C_in, C_out) of the 16 convolutions of VGG-19, in order
VGG19_CONVS = (
    ("conv1_1", 3, 64), ("conv1_2", 64, 64),
    ("conv2_1", 64, 128), ("conv2_2", 128, 128),
    ("conv3_1", 128, 256), ("conv3_2", 256, 256), ("conv3_3", 256, 256), ("conv3_4", 256, 256),
    ("conv4_1", 256, 512), ("conv4_2", 512, 512), ("conv4_3", 512, 512), ("conv4_4", 512, 512),
    ("conv5_1", 512, 512), ("conv5_2", 512, 512), ("conv5_3", 512, 512), ("conv5_4", 512, 512),
)
# index of each conv in torchvision's vgg19().features
TORCHVISION_INDEX = dict(zip((c[0] for c in VGG19_CONVS),
                             (0, 2, 5, 7, 10, 12, 14, 16, 19, 21, 23, 25, 28, 30, 32, 34)))
USED_CONVS = tuple(c[0] for c in VGG19_CONVS[:10])       # conv1_1 ... conv4_2
TORCHVISION_FILE = "vgg19-dcbb9e9d.pth"
CAFFE_FILE = "vgg_conv.pt"
ENV_VAR = "MGAN_VGG"
NO_VGG = "none"   # --vgg none / MGAN_VGG=none: the weight-free loss, even where a file is found

IMAGENET_MEAN = (0.485, 0.456, 0.406)    # RGB
IMAGENET_STD = (0.229, 0.224, 0.225)     # RGB (the authors' newer code had 0.255 for blue)
CAFFE_MEAN_BGR = (0.40760392, 0.45795686, 0.48501961)   # B, G, R in [0, 1]

# lambda2 (weight of the feature term against pixel MSE weight 1) per extractor kind:
# torchvision: the newer code's 1 pix + 0.1 feat; caffe: the paper-era 1000 pix + 0.001 feat;
# pyramid: chosen by the measurement in the module docstring.
DEFAULT_FEATURE_WEIGHTS = MappingProxyType({"vgg19-torchvision": 0.1, "vgg19-caffe": 1e-6,
                                            "pyramid": 0.5})


# ---------------------------------------------------------------------------------------------
# Weight files


def expected_shapes(layout: str) -> dict[str, tuple[int, ...]]:
    """Key -> shape of the convolution tensors of a VGG-19 weights file.

    Args:
        layout: "torchvision" (``features.N.weight``) or "caffe" (``conv1_1.weight``).

    Returns:
        ``{key: shape}`` for all 16 convolutions (weights ``[C_out, C_in, 3, 3]``, biases
        ``[C_out]``); the torchvision classifier is not included.
    """
    if layout not in ("torchvision", "caffe"):
        raise ModelError(f"VGG layout must be 'torchvision' or 'caffe', got {layout!r}")
    out = {}
    for name, cin, cout in VGG19_CONVS:
        prefix = f"features.{TORCHVISION_INDEX[name]}" if layout == "torchvision" else name
        out[f"{prefix}.weight"] = (cout, cin, 3, 3)
        out[f"{prefix}.bias"] = (cout,)
    return out


def _detect_layout(state: Mapping, source: str) -> str:
    keys = [k for k in state if isinstance(k, str)]
    if any(k.startswith("features.") for k in keys):
        return "torchvision"
    if any(k.startswith("conv1_1.") for k in keys):
        return "caffe"
    shown = ", ".join(map(str, list(state)[:3]))
    raise ModelError(f"{source}: not a VGG-19 weights file (expected torchvision's "
                     f"{TORCHVISION_FILE} with keys features.0.weight ... or {CAFFE_FILE} with "
                     f"keys conv1_1.weight ...; found keys {shown or 'none'})")


def check_vgg_state(state, source: str = "VGG weights") -> str:
    """Check a VGG-19 state dict and return its layout.

    Args:
        state: a mapping of tensors loaded from a weights file.
        source: file name for the messages.

    Returns:
        "torchvision" or "caffe".

    Raises:
        ModelError: not a mapping, neither layout, or a missing / misshaped convolution (for
            example a VGG-16 file), or unexpected keys besides the torchvision classifier.
    """
    if not isinstance(state, Mapping):
        raise ModelError(f"{source}: not a VGG-19 weights file (a {type(state).__name__}, "
                         f"expected a state dict)")
    layout = _detect_layout(state, source)
    want = expected_shapes(layout)
    missing = [k for k in want if k not in state]
    bad = [f"{k} {list(state[k].shape) if isinstance(state[k], torch.Tensor) else type(state[k]).__name__}"
           f" (expected {list(want[k])})"
           for k in want if k in state
           and (not isinstance(state[k], torch.Tensor) or tuple(state[k].shape) != want[k])]
    extra = [k for k in state if k not in want
             and not (layout == "torchvision" and str(k).startswith("classifier."))]
    if missing or bad or extra:
        parts = []
        for label, items in (("missing", missing), ("misshaped", bad), ("unexpected", extra)):
            if items:
                more = f", ... ({len(items) - 3} more)" if len(items) > 3 else ""
                parts.append(f"{len(items)} {label} ({', '.join(map(str, items[:3]))}{more})")
        raise ModelError(f"{source}: not a VGG-19 file of the {layout} layout: "
                         + "; ".join(parts))
    return layout


def vgg_turned_off(path: str | os.PathLike | None, environ: Mapping[str, str]) -> bool:
    """Whether ``path`` (``--vgg``), or without it ``MGAN_VGG``, is ``none`` (:data:`NO_VGG`)."""
    return (str(path) if path is not None else environ.get(ENV_VAR)) == NO_VGG


def find_vgg_weights(path: str | os.PathLike | None = None,
                     environ: Mapping[str, str] | None = None) -> Path | None:
    """Locate a VGG-19 weights file without downloading anything.

    Args:
        path: an explicit file (``--vgg``); it must exist. ``"none"`` (:data:`NO_VGG`): no
            file, whatever the environment and the cache hold (``./none`` names a file).
        environ: environment (default ``os.environ``); ``MGAN_VGG`` names a file that must
            exist, or is ``none`` as above; ``TORCH_HOME`` moves torch hub's cache.

    Returns:
        The file, or None when ``none`` is asked for, or no explicit path is given and none is
        in the hub cache.

    Raises:
        ModelError: an explicit path or ``MGAN_VGG`` that is not a file.
    """
    env = os.environ if environ is None else environ
    if vgg_turned_off(path, env):
        return None
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ModelError(f"{p}: VGG weights file not found")
        return p
    if env.get(ENV_VAR):
        p = Path(env[ENV_VAR])
        if not p.is_file():
            raise ModelError(f"{p}: VGG weights file not found ({ENV_VAR} names it)")
        return p
    home = Path(env["TORCH_HOME"]) if env.get("TORCH_HOME") else \
        Path(env.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "torch"
    for name in (TORCHVISION_FILE, CAFFE_FILE, "vgg_conv.pth"):
        p = home / "hub" / "checkpoints" / name
        if p.is_file():
            return p
    return None


def load_vgg_state(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], str]:
    """Read a VGG-19 weights file and return the 10 used convolutions by name.

    Args:
        path: ``vgg19-dcbb9e9d.pth`` (torchvision layout) or ``vgg_conv.pt`` (caffe layout).

    Returns:
        ``({"conv1_1.weight": [64, 3, 3, 3], "conv1_1.bias": [64], ... "conv4_2.bias"}, layout)``.

    Raises:
        ModelError: unreadable, or of another layout (see :func:`check_vgg_state`).
    """
    p = Path(path)
    try:
        state = torch.load(p, map_location="cpu", weights_only=True, mmap=True)
    except Exception:
        try:  # legacy (non-zip) files cannot be memory-mapped
            state = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as exc:
            line = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
            raise ModelError(f"{p}: cannot read VGG weights (not a plain torch file): {line}") \
                from None
    layout = check_vgg_state(state, str(p))
    out = {}
    for name in USED_CONVS:
        prefix = f"features.{TORCHVISION_INDEX[name]}" if layout == "torchvision" else name
        out[f"{name}.weight"] = state[f"{prefix}.weight"].detach().float().clone()
        out[f"{name}.bias"] = state[f"{prefix}.bias"].detach().float().clone()
    return out, layout


def random_vgg_state(layout: str, seed: int = 0, classifier: bool = False) -> dict[str, torch.Tensor]:
    """A randomly initialized VGG-19 state dict in a file layout (tests and benchmarks).

    Args:
        layout: "torchvision" or "caffe".
        seed: seed of the He-normal initialization.
        classifier: add torchvision's classifier keys (as in the real file; 123M parameters).

    Returns:
        ``{key: tensor}`` with exactly the keys and shapes of the real file.
    """
    g = torch.Generator().manual_seed(seed)
    out = {}
    for key, shape in expected_shapes(layout).items():
        if key.endswith(".weight"):
            fan_in = shape[1] * 9
            out[key] = torch.randn(shape, generator=g) * (2.0 / fan_in) ** 0.5
        else:
            out[key] = torch.zeros(shape)
    if classifier and layout == "torchvision":
        for i, (o, n) in {0: (4096, 25088), 3: (4096, 4096), 6: (1000, 4096)}.items():
            out[f"classifier.{i}.weight"] = torch.randn((o, n), generator=g) * 0.01
            out[f"classifier.{i}.bias"] = torch.zeros(o)
    return out


# ---------------------------------------------------------------------------------------------
# Extractors


def conv_relu_fusable(conv: nn.Conv2d, x: torch.Tensor, fuse: bool = True) -> bool:
    """Whether :func:`conv_relu` takes oneDNN's fused path for ``conv`` and ``x``: a CPU with
    PyTorch's fused convolution, float32 or bf16 (where oneDNN runs bf16:
    :func:`onednn_bf16_available`), a frozen convolution."""
    return (fuse and x.device.type == "cpu" and torch.backends.mkldnn.is_available()
            and getattr(torch.ops.mkldnn, "_convolution_pointwise", None) is not None
            and (x.dtype == torch.float32
                 or (x.dtype == torch.bfloat16 and onednn_bf16_available()))
            and not conv.weight.requires_grad)


def fused_conv_relu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``relu(conv3x3(x))`` (stride 1, padding 1) as one oneDNN call (:func:`conv_relu_fusable`)."""
    return torch.ops.mkldnn._convolution_pointwise(x, weight, bias, [1, 1], [1, 1], [1, 1], 1,
                                                   "relu", [None], "")


def conv_relu_input_grad(g: torch.Tensor, x: torch.Tensor, weight: torch.Tensor,
                         y: torch.Tensor) -> torch.Tensor:
    """The gradient to ``x`` of ``y = relu(conv3x3(x, weight))`` for the gradient ``g`` to ``y``."""
    g = torch.ops.aten.threshold_backward(g, y, 0)
    return torch.ops.aten.convolution_backward(g, x, weight, None, [1, 1], [1, 1], [1, 1], False,
                                               [0, 0], 1, [True, False, False])[0]


class _ConvReLU(torch.autograd.Function):
    """``relu(conv3x3(x, weight, bias))`` with the ReLU fused into oneDNN's convolution (one pass
    over the output instead of two); the backward gives the input's gradient only (the
    extractor is frozen). Same values as the two calls."""

    @staticmethod
    def forward(ctx, x, weight, bias):
        y = fused_conv_relu(x, weight, bias)
        ctx.save_for_backward(x, weight, y)
        return y

    @staticmethod
    def backward(ctx, g):
        x, weight, y = ctx.saved_tensors
        return conv_relu_input_grad(g, x, weight, y), None, None


def conv_relu(conv: nn.Conv2d, x: torch.Tensor, fuse: bool = True) -> torch.Tensor:
    """``relu(conv(x))`` for a frozen 3x3 convolution (stride 1, padding 1): with ``fuse``, fused
    on CPUs where PyTorch has oneDNN's fused convolution (measured faster, ``bench/fit_speed.py``),
    the two calls elsewhere."""
    if not conv_relu_fusable(conv, x, fuse):
        return functional.relu(conv(x), inplace=True)
    return _ConvReLU.apply(x, conv.weight, conv.bias)


class VGGFeatures(nn.Module):
    """VGG-19 up to relu4_2, frozen: ``[N, 3, H, W]`` in [0, 1] -> 4 feature maps.

    Outputs ``[N, 64, H, W]`` (relu1_1), ``[N, 64, H, W]`` (relu1_2), ``[N, 256, H/4, W/4]``
    (relu3_2), ``[N, 512, H/8, W/8]`` (relu4_2). H and W should be multiples of 8.
    """

    def __init__(
        self,
        state: Mapping[str, torch.Tensor],  # the 10 used convs by name (load_vgg_state)
        layout: str,                        # "torchvision" or "caffe": selects the normalization
        pool: str = "max",                  # "max" (VGG, paper-era code) or "avg" (newer code)
        source: str = "",                   # where the weights came from (reports)
    ):
        super().__init__()
        if layout not in ("torchvision", "caffe"):
            raise ModelError(f"VGG layout must be 'torchvision' or 'caffe', got {layout!r}")
        if pool not in ("max", "avg"):
            raise ModelError(f"VGG pooling must be 'max' or 'avg', got {pool!r}")
        self.layout = layout
        self.pool = pool
        self.fuse_relu = True       # conv_relu's fused path (False: separate calls, same values)
        self.kind = f"vgg19-{layout}"
        self.source = source or f"{self.kind} weights"
        dims = {c[0]: (c[1], c[2]) for c in VGG19_CONVS}
        for name in USED_CONVS:
            cin, cout = dims[name]
            conv = nn.Conv2d(cin, cout, 3, padding=1)
            w, b = state.get(f"{name}.weight"), state.get(f"{name}.bias")
            if w is None or b is None or tuple(w.shape) != (cout, cin, 3, 3) or tuple(b.shape) != (cout,):
                raise ModelError(f"{self.source}: {name} weights missing or misshaped")
            with torch.no_grad():
                conv.weight.copy_(w)
                conv.bias.copy_(b)
            self.add_module(name, conv)
        if layout == "torchvision":
            mean, scale = torch.tensor(IMAGENET_MEAN), 1.0 / torch.tensor(IMAGENET_STD)
        else:
            mean, scale = torch.tensor(CAFFE_MEAN_BGR), torch.full((3,), 255.0)
        self.register_buffer("mean", mean.reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("scale", scale.reshape(1, 3, 1, 1), persistent=False)
        self.requires_grad_(False)
        self.eval()

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """Gamma-encoded RGB ``[N, 3, H, W]`` in [0, 1] -> the network's input convention."""
        if self.layout == "caffe":
            x = x.flip(1)  # RGB -> BGR
        return (x - self.mean.to(x.dtype)) * self.scale.to(x.dtype)

    def _pool(self, x: torch.Tensor) -> torch.Tensor:
        return functional.max_pool2d(x, 2) if self.pool == "max" else functional.avg_pool2d(x, 2)

    def forward(self, x: torch.Tensor, tap=None) -> list[torch.Tensor]:
        """Features of images.

        Args:
            x: ``[N, 3, H, W]`` gamma-encoded RGB in [0, 1].
            tap: optional ``tap(k, conv, x)`` returning ``relu(conv(x))`` for the ``k``-th
                returned layer (0-3), called in place of :func:`conv_relu` there: a loss can
                compute its own term inside that layer (``mgan_training.fit.loss``).

        Returns:
            ``[relu1_1, relu1_2, relu3_2, relu4_2]``.
        """
        if x.ndim != 4 or x.shape[1] != 3:
            raise ModelError(f"VGG input must be [N, 3, H, W], got {list(x.shape)}")

        def cr(conv, x, k=None):
            if tap is not None and k is not None:
                return tap(k, conv, x)
            return conv_relu(conv, x, self.fuse_relu)
        x = self.normalize(x)
        r11 = cr(self.conv1_1, x, 0)
        r12 = cr(self.conv1_2, r11, 1)
        x = self._pool(r12)
        x = cr(self.conv2_1, x)
        x = cr(self.conv2_2, x)
        x = self._pool(x)
        x = cr(self.conv3_1, x)
        r32 = cr(self.conv3_2, x, 2)
        x = cr(self.conv3_3, r32)
        x = cr(self.conv3_4, x)
        x = self._pool(x)
        x = cr(self.conv4_1, x)
        r42 = cr(self.conv4_2, x, 3)
        return [r11, r12, r32, r42]


class PyramidFeatures(nn.Module):
    """Weight-free fallback with the four slots of :class:`VGGFeatures` (module docstring).

    Outputs ``[N, 6, H, W]`` (gradients), ``[N, 3, H, W]`` (band 0), ``[N, 3, H/4, W/4]``
    (band 2), ``[N, 3, H/8, W/8]`` (band 3). H and W should be multiples of 16.
    """

    def __init__(self):
        super().__init__()
        self.kind = "pyramid"
        self.source = "weight-free Laplacian-pyramid and gradient features (no VGG weights)"

    @staticmethod
    def _up(x: torch.Tensor, size) -> torch.Tensor:
        return functional.interpolate(x, size=size, mode="bilinear", align_corners=False)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Features of images ``[N, 3, H, W]`` in [0, 1]; see the class docstring."""
        if x.ndim != 4 or x.shape[1] != 3:
            raise ModelError(f"pyramid input must be [N, 3, H, W], got {list(x.shape)}")
        dx = functional.pad(x[..., :, 1:] - x[..., :, :-1], (0, 1, 0, 0))
        dy = functional.pad(x[..., 1:, :] - x[..., :-1, :], (0, 0, 0, 1))
        g = [x]
        for _ in range(4):
            g.append(functional.avg_pool2d(g[-1], 2))

        def band(k):
            return g[k] - self._up(g[k + 1], g[k].shape[-2:])

        return [torch.cat([dx, dy], 1), band(0), band(2), band(3)]


def load_feature_extractor(
    path: str | os.PathLike | None = None,
    *,
    environ: Mapping[str, str] | None = None,
    pool: str = "max",
    fallback: bool = True,
) -> nn.Module:
    """The feature extractor of the fitting loss: VGG-19 when a weights file is found.

    Args:
        path: explicit weights file (``--vgg``), else ``MGAN_VGG``, else the hub cache.
        environ: environment for the search (default ``os.environ``).
        pool: VGG pooling, "max" or "avg".
        fallback: return :class:`PyramidFeatures` when no file is found (else raise).

    Returns:
        A :class:`VGGFeatures` or :class:`PyramidFeatures` (frozen, on the CPU).

    Raises:
        ModelError: a named file that is missing, unreadable or of the wrong layout; or no
            file at all with ``fallback=False``.
    """
    found = find_vgg_weights(path, environ)
    if found is None:
        if not fallback:
            raise ModelError(f"no VGG-19 weights: give a weights file, set {ENV_VAR}, or put "
                             f"{TORCHVISION_FILE} in torch hub's checkpoints folder")
        if vgg_turned_off(path, os.environ if environ is None else environ):
            log.info("VGG-19 turned off (%s): the weight-free pyramid feature loss", NO_VGG)
        else:
            log.warning("no VGG-19 weights found (weights file, %s, torch hub cache): using the "
                        "weight-free pyramid feature loss instead", ENV_VAR)
        return PyramidFeatures()
    state, layout = load_vgg_state(found)
    log.info("VGG-19 weights: %s (%s layout)", found, layout)
    return VGGFeatures(state, layout, pool=pool, source=f"{found} ({layout} layout)")
