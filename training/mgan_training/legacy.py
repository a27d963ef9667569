"""Import of the authors' published MaterialGAN generator and initial latents.

``materialgan.pth`` is the plain state dict of HiGAN's StyleGAN2 port (reference section 1.6:
132 entries, 30,052,044 trainable parameters). :func:`official_key_table` lists every one of
its keys with its shape and what becomes of it in our :class:`~mgan_training.networks.Generator`:

==========================================  =====================================  ===========
authors' key                                our key                                rule
==========================================  =====================================  ===========
mapping.dense{i}.fc.weight   [512, 512]     mapping.fc{i}.weight                   copy [out, in]
mapping.dense{i}.bias        [512]          mapping.fc{i}.bias                     copy
truncation.w_avg             [512]          w_avg                                  copy
truncation.truncation        [1, 14, 1]     (optional; rebuilt from psi)           shape check
synthesis.early_layer.const  [1, 512, 4, 4] synthesis.const                        copy
synthesis.upsample.kernel    [1, 1, 4, 4]   (our fixed FIR)                        value check
synthesis.layer{L}.weight    [3, 3, I, O]   synthesis.layers.{L}.weight [O, I, 3, 3]  TF conv
synthesis.layer{L}.bias      [O]            synthesis.layers.{L}.bias              copy
synthesis.layer{L}.noise_strength []        synthesis.layers.{L}.noise_strength    copy
synthesis.layer{L}.noise     [1, 1, r, r]   (unused by the authors' runs)          shape check
synthesis.layer{L}.style.fc.weight [I, 512] synthesis.layers.{L}.affine.weight     copy [out, in]
synthesis.layer{L}.style.bias [I]           synthesis.layers.{L}.affine.bias       copy (+1 at run time)
synthesis.layer{L}.filter.kernel (L odd)    (our fixed FIR)                        value check
synthesis.output{k}.weight   [1, 1, I, 9]   synthesis.torgbs.{k}.weight [9, I, 1, 1]  TF conv
synthesis.output{k}.bias / style.fc.weight / style.bias   synthesis.torgbs.{k}.*   copy
==========================================  =====================================  ===========

Both networks store raw weights and apply the same run-time scales, so values are copied as
they are: only the TF conv layout ``[k, k, C_in, C_out]`` is permuted to ``[C_out, C_in, k, k]``.
The conversion fails on any missing, unexpected, misshaped or non-finite tensor, and on a FIR
buffer whose values differ from ours (the authors' forward pass uses those buffers).

The latent files: ``latent_avg_W+_256.pt`` and ``latent_const_W+_256.pt`` hold a tensor
``[1, 14, 512]``, ``latent_const_N_256.pt`` a list of 13 noise tensors ``[1, 1, r, r]``. All are
read with ``map_location="cpu"`` (the authors' code did not, so CUDA-saved files failed on CPU).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from mgan_runtime.errors import CheckpointError
from mgan_runtime.fileio import sha256_file

from .ckptfile import (
    FORMAT,
    FORMAT_VERSION,
    describe_mismatch,
    load_torch_file,
    package_version,
    validate_latents,
)
from .layers import fir_kernel_2d
from .networks import GeneratorConfig

log = logging.getLogger(__name__)

OFFICIAL_CONFIG = GeneratorConfig()  # the authors' network: 256 px, 9 channels, 512/512, 8 layers

# Rules of the key table.
COPY = "copy"              # same layout, copied
TF_CONV = "tf_conv"        # [k, k, C_in, C_out] -> [C_out, C_in, k, k]
FIR = "fir"                # fixed FIR buffer: values must equal ours
SHAPE_ONLY = "shape_only"  # buffer not used by the forward pass: shape checked, value dropped


@dataclass(frozen=True)
class KeyEntry:
    """One row of the import table."""

    src: str                         # key in the authors' state dict
    dst: str | None                  # key in our Generator state dict (None: not imported)
    shape: tuple[int, ...]           # shape in the authors' file
    rule: str                        # COPY, TF_CONV, FIR or SHAPE_ONLY
    optional: bool = False           # may be absent from the file


def official_key_table(config: GeneratorConfig = OFFICIAL_CONFIG) -> list[KeyEntry]:
    """The explicit key table from the authors' state dict to ours (132 rows at 256 px).

    Args:
        config: generator sizes; the authors' file is :data:`OFFICIAL_CONFIG`.

    Returns:
        list of :class:`KeyEntry`, in the authors' order.
    """
    c = config
    fir = (1, 1, len(c.fir_kernel), len(c.fir_kernel))
    t: list[KeyEntry] = []
    for i in range(c.mapping_layers):
        fin = c.z_dim if i == 0 else c.w_dim
        t.append(KeyEntry(f"mapping.dense{i}.fc.weight", f"mapping.fc{i}.weight", (c.w_dim, fin), COPY))
        t.append(KeyEntry(f"mapping.dense{i}.bias", f"mapping.fc{i}.bias", (c.w_dim,), COPY))
    t.append(KeyEntry("truncation.w_avg", "w_avg", (c.w_dim,), COPY))
    t.append(KeyEntry("truncation.truncation", None, (1, c.num_ws, 1), SHAPE_ONLY, optional=True))
    t.append(KeyEntry("synthesis.early_layer.const", "synthesis.const", (1, c.channels(4), 4, 4), COPY))
    t.append(KeyEntry("synthesis.upsample.kernel", None, fir, FIR))
    for L, res in enumerate(c.layer_resolutions):
        up = L % 2 == 1
        cin, cout = c.channels(res // 2 if up else res), c.channels(res)
        s, d = f"synthesis.layer{L}", f"synthesis.layers.{L}"
        t.append(KeyEntry(f"{s}.weight", f"{d}.weight", (3, 3, cin, cout), TF_CONV))
        t.append(KeyEntry(f"{s}.bias", f"{d}.bias", (cout,), COPY))
        t.append(KeyEntry(f"{s}.noise_strength", f"{d}.noise_strength", (), COPY))
        t.append(KeyEntry(f"{s}.noise", None, (1, 1, res, res), SHAPE_ONLY))
        t.append(KeyEntry(f"{s}.style.fc.weight", f"{d}.affine.weight", (cin, c.w_dim), COPY))
        t.append(KeyEntry(f"{s}.style.bias", f"{d}.affine.bias", (cin,), COPY))
        if up:
            t.append(KeyEntry(f"{s}.filter.kernel", None, fir, FIR))
    for k in range(c.num_torgb):
        cin = c.channels(4 * 2 ** k)
        s, d = f"synthesis.output{k}", f"synthesis.torgbs.{k}"
        t.append(KeyEntry(f"{s}.weight", f"{d}.weight", (1, 1, cin, c.img_channels), TF_CONV))
        t.append(KeyEntry(f"{s}.bias", f"{d}.bias", (c.img_channels,), COPY))
        t.append(KeyEntry(f"{s}.style.fc.weight", f"{d}.affine.weight", (cin, c.w_dim), COPY))
        t.append(KeyEntry(f"{s}.style.bias", f"{d}.affine.bias", (cin,), COPY))
    return t


def is_official_state_dict(obj: Any) -> bool:
    """True when ``obj`` looks like the authors' generator state dict (by its keys)."""
    return (isinstance(obj, Mapping) and "synthesis.early_layer.const" in obj
            and "mapping.dense0.fc.weight" in obj)


def convert_official_state_dict(
    state_dict: Mapping[str, torch.Tensor],
    source: str = "state dict",
    config: GeneratorConfig = OFFICIAL_CONFIG,
) -> dict[str, torch.Tensor]:
    """Convert the authors' state dict into ours through :func:`official_key_table`.

    Args:
        state_dict: the authors' 132-entry dict (``truncation.truncation`` optional).
        source: file name for error messages.
        config: the sizes to expect (the authors' are the defaults).

    Returns:
        Our ``Generator(config).state_dict()`` contents: float32, contiguous, CPU.

    Raises:
        CheckpointError: any missing, unexpected, misshaped, non-float or non-finite tensor, or a
            FIR buffer that differs from ours; the message lists them.
    """
    if not isinstance(state_dict, Mapping):
        raise CheckpointError(f"{source}: expected the authors' generator state dict, got "
                              f"{type(state_dict).__name__}")
    table = official_key_table(config)
    known = {e.src for e in table}
    missing = [e.src for e in table if e.src not in state_dict and not e.optional]
    extra = [k for k in state_dict if k not in known]
    bad, nonfinite, firs = [], [], []
    for e in table:
        if e.src not in state_dict:
            continue
        v = state_dict[e.src]
        if not isinstance(v, torch.Tensor) or not v.is_floating_point():
            bad.append(f"{e.src} (expected a float tensor {list(e.shape)}, found "
                       f"{v.dtype if isinstance(v, torch.Tensor) else type(v).__name__})")
        elif tuple(v.shape) != e.shape:
            bad.append(f"{e.src} (expected {list(e.shape)}, found {list(v.shape)})")
        elif e.rule != SHAPE_ONLY and not bool(torch.isfinite(v).all()):
            nonfinite.append(e.src)
        elif e.rule == FIR:
            want = fir_kernel_2d(config.fir_kernel, gain=4.0)[None, None]
            if not torch.allclose(v.float(), want, rtol=0, atol=1e-6):
                firs.append(e.src)
    if missing or extra or bad:
        raise CheckpointError(f"{source}: not the authors' MaterialGAN generator "
                              f"({config.resolution} px, {config.img_channels} channels, "
                              f"{len(table)} tensors): " + describe_mismatch(missing, extra, bad))
    if nonfinite:
        raise CheckpointError(f"{source}: {len(nonfinite)} tensor(s) hold NaN or Inf: "
                              + ", ".join(nonfinite[:3]))
    if firs:
        raise CheckpointError(f"{source}: FIR buffer(s) {', '.join(firs[:3])} differ from the "
                              f"[1,3,3,1] up-sampling filter (gain 4) this network implements")
    out: dict[str, torch.Tensor] = {}
    for e in table:
        if e.dst is None:
            continue
        v = state_dict[e.src].detach().to("cpu", torch.float32)
        if e.rule == TF_CONV:
            v = v.permute(3, 2, 0, 1)  # [k, k, I, O] -> [O, I, k, k]
        out[e.dst] = v.contiguous()
    return out


def official_checkpoint(
    state_dict: Mapping[str, torch.Tensor],
    source: str = "state dict",
    latents: Mapping | None = None,
    provenance: Mapping | None = None,
) -> dict:
    """Our checkpoint dict (``mgan_training.checkpoint`` format) for the authors' weights.

    Args:
        state_dict: the authors' generator state dict.
        source: file name for errors and provenance.
        latents: named latents (see ``ckptfile.validate_latents``); when it has no "mean",
            "mean" is w_avg repeated over the W+ rows with zero noise.
        provenance: extra plain-types info stored under ``training_options``.

    Returns:
        The checkpoint dict (``G`` and ``G_ema`` the same tensors, no discriminator).

    Raises:
        CheckpointError: see :func:`convert_official_state_dict`.
    """
    config = OFFICIAL_CONFIG
    state = convert_official_state_dict(state_dict, source=source, config=config)
    lat = dict(latents or {})
    if "mean" not in lat:
        lat["mean"] = {
            "w_plus": state["w_avg"][None, None, :].repeat(1, config.num_ws, 1),  # [1, 14, 512]
            "noise": [torch.zeros(s) for s in config.noise_shapes],
        }
    options = {"source": "authors' MaterialGAN weights (materialgan.pth)", "generator_file": source}
    options.update(provenance or {})
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "package_version": package_version(),
        "G_config": config.to_dict(),
        "D_config": None,
        "G": state,
        "G_ema": state,
        "D": None,
        "G_opt": None,
        "D_opt": None,
        "kimg": 0.0,
        "training_options": options,
        "latents": validate_latents(lat, config, source),
    }


def load_official_w_plus(path: str | os.PathLike, config: GeneratorConfig = OFFICIAL_CONFIG) -> torch.Tensor:
    """Read ``latent_avg_W+_256.pt`` / ``latent_const_W+_256.pt``.

    Returns:
        float32 ``[1, num_ws, w_dim]`` on the CPU.

    Raises:
        CheckpointError: unreadable file or a tensor of another shape.
    """
    obj = load_torch_file(path, "latent")
    want = (1, config.num_ws, config.w_dim)
    if not isinstance(obj, torch.Tensor) or tuple(obj.shape) != want or not obj.is_floating_point():
        found = f"a tensor {list(obj.shape)}" if isinstance(obj, torch.Tensor) else f"a {type(obj).__name__}"
        raise CheckpointError(f"{path}: expected a W+ latent float tensor {list(want)}, found {found}")
    if not bool(torch.isfinite(obj).all()):
        raise CheckpointError(f"{path}: W+ latent holds NaN or Inf")
    return obj.detach().to(torch.float32).contiguous()


def load_official_noise(path: str | os.PathLike,
                        config: GeneratorConfig = OFFICIAL_CONFIG) -> list[torch.Tensor]:
    """Read ``latent_const_N_256.pt``, a list of ``num_layers`` tensors ``[1, 1, r, r]``.

    Returns:
        list of float32 CPU tensors in layer order.

    Raises:
        CheckpointError: unreadable file, wrong count or a wrong shape.
    """
    obj = load_torch_file(path, "noise")
    if not isinstance(obj, (list, tuple)) or len(obj) != config.num_layers:
        found = f"{len(obj)} items" if isinstance(obj, (list, tuple)) else f"a {type(obj).__name__}"
        raise CheckpointError(f"{path}: expected a list of {config.num_layers} noise tensors, found {found}")
    out = []
    for i, (t, shape) in enumerate(zip(obj, config.noise_shapes)):
        if not isinstance(t, torch.Tensor) or tuple(t.shape) != shape or not t.is_floating_point():
            found = list(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
            raise CheckpointError(f"{path}: noise[{i}] must be a float tensor {list(shape)}, found {found}")
        if not bool(torch.isfinite(t).all()):
            raise CheckpointError(f"{path}: noise[{i}] holds NaN or Inf")
        out.append(t.detach().to(torch.float32).contiguous())
    return out


def import_official(
    generator_path: str | os.PathLike,
    latent_avg: str | os.PathLike | None = None,
    latent_const: str | os.PathLike | None = None,
    noise_const: str | os.PathLike | None = None,
) -> dict:
    """Convert the authors' files into our checkpoint dict (not written; see ``write_checkpoint``).

    Args:
        generator_path: ``materialgan.pth``.
        latent_avg: ``latent_avg_W+_256.pt`` -> latent "mean" (with zero noise, as the newer
            official code's single-latent start). Without it "mean" is w_avg repeated.
        latent_const: ``latent_const_W+_256.pt`` -> latent "low_roughness" (needs noise_const).
        noise_const: ``latent_const_N_256.pt``, the noise of "low_roughness".

    Returns:
        The checkpoint dict, latents "mean" and (when given) "low_roughness".

    Raises:
        CheckpointError: any unreadable or mismatching file, or latent_const / noise_const
            given without the other.
    """
    if (latent_const is None) != (noise_const is None):
        raise CheckpointError("the low-roughness latent needs both latent_const and noise_const")
    config = OFFICIAL_CONFIG
    paths = {"generator": generator_path, "latent_avg": latent_avg,
             "latent_const": latent_const, "noise_const": noise_const}
    latents = {}
    if latent_avg is not None:
        latents["mean"] = {"w_plus": load_official_w_plus(latent_avg, config),
                           "noise": [torch.zeros(s) for s in config.noise_shapes]}
    if latent_const is not None:
        latents["low_roughness"] = {"w_plus": load_official_w_plus(latent_const, config),
                                    "noise": load_official_noise(noise_const, config)}
    state_dict = load_torch_file(generator_path, "generator")  # after the small files: fail fast
    if isinstance(state_dict, Mapping) and state_dict.get("format") == FORMAT:
        raise CheckpointError(f"{generator_path}: is already a {FORMAT} file, not the authors' weights")
    provenance = {"files": {k: {"name": Path(p).name, "sha256": sha256_file(p)}
                            for k, p in paths.items() if p is not None}}
    if latent_avg is None:
        provenance["mean_latent"] = "w_avg of the generator file repeated over W+, zero noise"
    ckpt = official_checkpoint(state_dict, source=str(generator_path), latents=latents,
                               provenance=provenance)
    log.info("imported %s: %d tensors, latents %s", generator_path, len(ckpt["G"]),
             ", ".join(ckpt["latents"]))
    return ckpt
