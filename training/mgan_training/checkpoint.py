"""Our torch checkpoint format: writing, reading, validating, and :func:`load_generator`.

A checkpoint is a plain dict (loadable with ``torch.load(path, weights_only=True)``)::

    format            "mgan-checkpoint"
    format_version    1
    package_version   str, the mgan_training version that wrote it
    G_config          GeneratorConfig.to_dict()
    D_config          DiscriminatorConfig.to_dict() or None
    G, G_ema          generator state dicts (G_ema is what inference uses); the same tensors
                      when they are equal (torch.save stores shared storages once)
    D                 discriminator state dict or None
    G_opt, D_opt      optimizer state dicts or None
    kimg              float, thousands of training images shown (0 for imported weights)
    training_options  dict of plain types (the resolved training config, or import provenance)
    latents           {name: {"w_plus": [N, num_ws, w_dim], "noise": [num_layers x [N, 1, r, r]]}},
                      named initial latents such as "mean" and "low_roughness"

Files are written to a temporary file beside the target, then ``os.replace``d. Every reading
problem (missing, truncated, not a torch file, unknown format, another architecture) raises
:class:`mgan_runtime.errors.CheckpointError` with one line naming the file.
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

import torch

from mgan_runtime.errors import CheckpointError, ModelError

from .ckptfile import (
    FORMAT,
    FORMAT_VERSION,
    check_plain,
    check_state_dict,
    first_line,
    load_torch_file,
    package_version,
    validate_latents,
)
from .discriminator import Discriminator
from .legacy import is_official_state_dict, official_checkpoint
from .networks import DiscriminatorConfig, Generator, GeneratorConfig

log = logging.getLogger(__name__)


def build_checkpoint(
    *,
    G: Generator,
    G_ema: Generator | None = None,
    D: torch.nn.Module | None = None,
    G_opt: torch.optim.Optimizer | Mapping | None = None,
    D_opt: torch.optim.Optimizer | Mapping | None = None,
    kimg: float = 0.0,
    training_options: Mapping | None = None,
    latents: Mapping | None = None,
) -> dict:
    """Assemble a checkpoint dict (see the module docstring) from modules.

    Args:
        G: the trained generator.
        G_ema: its EMA copy (default: ``G`` itself, stored as the same tensors).
        D: the discriminator (its ``config`` must be a DiscriminatorConfig) or None.
        G_opt, D_opt: optimizers or their state dicts, or None.
        kimg: thousands of real images shown so far.
        training_options: plain-types dict (the resolved training config).
        latents: named initial latents, see :func:`~mgan_training.ckptfile.validate_latents`.

    Returns:
        The checkpoint dict.

    Raises:
        CheckpointError: a value that is not of a plain type, or latents of wrong shapes.
    """
    if not isinstance(G, Generator):
        raise CheckpointError(f"G must be a Generator, got {type(G).__name__}")
    G_ema = G if G_ema is None else G_ema
    if not isinstance(G_ema, Generator) or G_ema.config != G.config:
        raise CheckpointError("G_ema must be a Generator with the same config as G")
    g_state = G.state_dict()
    ema_state = g_state if G_ema is G else G_ema.state_dict()
    d_config = None
    if D is not None:
        cfg = getattr(D, "config", None)
        if not isinstance(cfg, DiscriminatorConfig):
            raise CheckpointError(f"D must carry a DiscriminatorConfig, got {type(cfg).__name__}")
        d_config = cfg.to_dict()
    ckpt = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "package_version": package_version(),
        "G_config": G.config.to_dict(),
        "D_config": d_config,
        "G": g_state,
        "G_ema": ema_state,
        "D": None if D is None else D.state_dict(),
        "G_opt": G_opt.state_dict() if isinstance(G_opt, torch.optim.Optimizer) else G_opt,
        "D_opt": D_opt.state_dict() if isinstance(D_opt, torch.optim.Optimizer) else D_opt,
        "kimg": float(kimg),
        "training_options": dict(training_options or {}),
        "latents": validate_latents(latents or {}, G.config, "checkpoint"),
    }
    check_plain(ckpt, "checkpoint")
    return ckpt



def write_checkpoint(path: str | os.PathLike, checkpoint: Mapping) -> Path:
    """Write a checkpoint dict atomically (temporary file in the same folder, then rename).

    Args:
        path: destination; its folder must exist.
        checkpoint: a dict from :func:`build_checkpoint` (or of that form), or one from
            :func:`load_checkpoint`: its GeneratorConfig / DiscriminatorConfig are written
            as plain dicts again.

    Returns:
        The destination path.

    Raises:
        CheckpointError: the dict is not of our format or holds non-plain values.
        OSError: the file cannot be written (nothing is left behind).
    """
    if not isinstance(checkpoint, Mapping) or checkpoint.get("format") != FORMAT:
        raise CheckpointError(f"not a {FORMAT} dict")
    checkpoint = {**checkpoint, **{k: checkpoint[k].to_dict() for k in ("G_config", "D_config")
                                   if isinstance(checkpoint.get(k), (GeneratorConfig, DiscriminatorConfig))}}
    check_plain(checkpoint, "checkpoint")
    dest = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(dict(checkpoint), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, dest)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    log.info("wrote checkpoint %s", dest)
    return dest


def save_checkpoint(path: str | os.PathLike, **kwargs) -> Path:
    """:func:`build_checkpoint` (same keyword arguments) then :func:`write_checkpoint`.

    Returns:
        The destination path.
    """
    return write_checkpoint(path, build_checkpoint(**kwargs))


def _validate_ours(ckpt: dict, source: str) -> dict:
    version = ckpt.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{source}: {FORMAT} format_version {version!r} is not supported "
                              f"(this toolkit reads version {FORMAT_VERSION})")
    try:
        g_config = GeneratorConfig.from_dict(ckpt.get("G_config"))
        d_config = None if ckpt.get("D_config") is None else DiscriminatorConfig.from_dict(ckpt["D_config"])
    except (ModelError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{source}: bad network config: {first_line(exc)}") from exc
    expected = _expected_generator_state(g_config)
    for key in ("G", "G_ema"):
        if ckpt.get(key) is not None:
            check_state_dict(ckpt[key], expected, source, key)
    if ckpt.get("G_ema") is None and ckpt.get("G") is None:
        raise CheckpointError(f"{source}: holds no generator weights (G and G_ema are empty)")
    if d_config is not None and ckpt.get("D") is not None:
        d_expected = Discriminator(d_config).state_dict()
        check_state_dict(ckpt["D"], d_expected, source, "D")
    out = dict(ckpt)
    out["G_config"] = g_config
    out["D_config"] = d_config
    out["latents"] = validate_latents(ckpt.get("latents") or {}, g_config, source)
    return out


def _expected_generator_state(config: GeneratorConfig) -> dict:
    # A CPU build (0.2 s at full size); the meta device would pull in sympy on first use (1.5 s).
    return Generator(config).state_dict()


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read and validate one of our checkpoints or the authors' raw ``materialgan.pth``.

    Args:
        path: the file (CUDA-saved files load on CPU).

    Returns:
        The checkpoint dict of the module docstring, with ``G_config`` / ``D_config`` turned
        into :class:`GeneratorConfig` / :class:`DiscriminatorConfig` (or None), state dicts on
        the CPU. An authors' file comes back converted (``G`` and ``G_ema`` the same tensors,
        no ``D``, latent "mean" = its w_avg repeated).

    Raises:
        CheckpointError: missing, truncated, unknown format, or another architecture.
    """
    source = str(path)
    obj = load_torch_file(path)
    if isinstance(obj, Mapping) and obj.get("format") == FORMAT:
        return _validate_ours(dict(obj), source)
    if is_official_state_dict(obj):
        return _validate_ours(official_checkpoint(obj, source=source), source)
    if isinstance(obj, Mapping) and "format" in obj:
        raise CheckpointError(f"{source}: unknown checkpoint format {obj['format']!r} "
                              f"(expected {FORMAT!r} or the authors' materialgan.pth)")
    kind = type(obj).__name__
    keys = ", ".join(map(str, list(obj)[:3])) if isinstance(obj, Mapping) else ""
    raise CheckpointError(f"{source}: not a MaterialGAN checkpoint (a {kind}"
                          + (f" with keys {keys}, ..." if keys else "")
                          + f"; expected {FORMAT!r} or the authors' materialgan.pth)")


def generator_from_checkpoint(ckpt: Mapping, which: str = "G_ema", source: str = "checkpoint") -> Generator:
    """Build a :class:`Generator` from a dict returned by :func:`load_checkpoint`.

    Args:
        ckpt: validated checkpoint dict.
        which: "G_ema" (default; falls back to "G" when absent) or "G".
        source: label for error messages.

    Returns:
        The generator on the CPU, in train mode, parameters trainable.
    """
    if which not in ("G", "G_ema"):
        raise CheckpointError(f"which must be 'G' or 'G_ema', got {which!r}")
    state = ckpt.get(which)
    if state is None and which == "G_ema":
        state = ckpt.get("G")
    if state is None:
        raise CheckpointError(f"{source}: holds no {which} weights")
    G = Generator(ckpt["G_config"])
    check_state_dict(state, G.state_dict(), source, which)
    G.load_state_dict(state, strict=True)
    return G


def load_generator(path: str | os.PathLike, device: torch.device | str = "cpu",
                   which: str = "G_ema") -> Generator:
    """Load the generator (EMA weights) of one of our checkpoints or of the authors' ``.pth``.

    Args:
        path: our checkpoint or the authors' ``materialgan.pth`` (raw state dict).
        device: where to put it (the file is always read on the CPU first).
        which: "G_ema" (default) or "G".

    Returns:
        The :class:`Generator` in eval mode with ``requires_grad`` off (latents, not weights,
        are optimized downstream; call ``.requires_grad_(True)`` to train it).

    Raises:
        CheckpointError: missing, truncated, unknown format, or another architecture.
    """
    ckpt = load_checkpoint(path)
    G = generator_from_checkpoint(ckpt, which=which, source=str(path))
    return G.to(device).eval().requires_grad_(False)
