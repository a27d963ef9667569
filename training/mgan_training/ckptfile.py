"""The checkpoint file's basics, shared by our checkpoints and the imported official ones.

Its format name and version, reading a torch file with one-line errors, and the checks of the
plain structure, the named latents and a state dict against the tensors expected.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from mgan_runtime.errors import CheckpointError

from ._version import __version__
from .networks import GeneratorConfig

FORMAT = "mgan-checkpoint"


FORMAT_VERSION = 1


_PLAIN = (str, int, float, bool, type(None), torch.Tensor)


def first_line(exc: BaseException, limit: int = 200) -> str:
    text = str(exc).strip().splitlines()
    msg = text[0] if text else type(exc).__name__
    return msg if len(msg) <= limit else msg[: limit - 3] + "..."


def load_torch_file(path: str | os.PathLike, what: str = "checkpoint") -> Any:
    """``torch.load`` on the CPU (``map_location="cpu"``, ``weights_only=True``).

    Files saved from CUDA tensors load on a machine without a GPU.

    Args:
        path: file to read.
        what: word used in error messages ("checkpoint", "latent file", ...).

    Returns:
        The unpickled object (plain containers and tensors only).

    Raises:
        CheckpointError: missing, unreadable, truncated, or not a plain torch file.
    """
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: no such {what} file")
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, UnpicklingError, EOFError, ...
        raise CheckpointError(f"{p}: cannot read {what} (truncated, corrupt or not a plain torch "
                              f"file): {first_line(exc)}") from exc


def check_plain(obj: Any, where: str) -> None:
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            if not isinstance(k, (str, int)):
                raise CheckpointError(f"{where}: key {k!r} is not a str or int")
            check_plain(v, f"{where}.{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            check_plain(v, f"{where}[{i}]")
    elif not isinstance(obj, _PLAIN):
        raise CheckpointError(f"{where}: {type(obj).__name__} is not a plain type "
                              "(allowed: dict, list, tuple, str, int, float, bool, None, tensor)")


def validate_latents(latents: Any, config: GeneratorConfig, source: str) -> dict:
    """Check a ``latents`` dict against a generator config.

    Args:
        latents: ``{name: {"w_plus": [N, num_ws, w_dim], "noise": [num_layers x [N, 1, r, r]]}}``.
        config: the generator's config.
        source: file name or label for error messages.

    Returns:
        The same dict with float32, detached, contiguous CPU tensors.

    Raises:
        CheckpointError: on any wrong name, type or shape.
    """
    if not isinstance(latents, Mapping):
        raise CheckpointError(f"{source}: latents must be a dict, got {type(latents).__name__}")
    out = {}
    for name, lat in latents.items():
        where = f"{source}: latent {name!r}"
        if not isinstance(name, str) or not name:
            raise CheckpointError(f"{source}: latent names must be non-empty str, got {name!r}")
        if not isinstance(lat, Mapping) or set(lat) != {"w_plus", "noise"}:
            raise CheckpointError(f"{where} must be a dict with keys 'w_plus' and 'noise'")
        w = lat["w_plus"]
        if (not isinstance(w, torch.Tensor) or w.ndim != 3
                or tuple(w.shape[1:]) != (config.num_ws, config.w_dim)):
            found = list(w.shape) if isinstance(w, torch.Tensor) else type(w).__name__
            raise CheckpointError(f"{where}: w_plus must be [N, {config.num_ws}, {config.w_dim}], "
                                  f"got {found}")
        n = w.shape[0]
        noise = lat["noise"]
        if not isinstance(noise, (list, tuple)) or len(noise) != config.num_layers:
            found = len(noise) if isinstance(noise, (list, tuple)) else type(noise).__name__
            raise CheckpointError(f"{where}: noise must be a list of {config.num_layers} tensors, "
                                  f"got {found}")
        for i, (nz, shape) in enumerate(zip(noise, config.noise_shapes)):
            want = (n,) + shape[1:]
            if not isinstance(nz, torch.Tensor) or tuple(nz.shape) != want:
                found = list(nz.shape) if isinstance(nz, torch.Tensor) else type(nz).__name__
                raise CheckpointError(f"{where}: noise[{i}] must be {list(want)}, got {found}")
        out[name] = {
            "w_plus": w.detach().to("cpu", torch.float32).contiguous(),
            "noise": [nz.detach().to("cpu", torch.float32).contiguous() for nz in noise],
        }
    return out


def check_state_dict(state: Any, expected: Mapping[str, torch.Tensor], source: str, what: str) -> None:
    """Raise :class:`CheckpointError` unless ``state`` has exactly the keys and shapes of ``expected``."""
    if not isinstance(state, Mapping):
        raise CheckpointError(f"{source}: {what} must be a state dict, got {type(state).__name__}")
    missing = [k for k in expected if k not in state]
    extra = [k for k in state if k not in expected]
    bad = [f"{k} (expected {list(expected[k].shape)}, found "
           f"{list(state[k].shape) if isinstance(state[k], torch.Tensor) else type(state[k]).__name__})"
           for k in expected if k in state
           and (not isinstance(state[k], torch.Tensor) or state[k].shape != expected[k].shape)]
    if missing or extra or bad:
        raise CheckpointError(f"{source}: {what} is of another architecture than its config: "
                              + describe_mismatch(missing, extra, bad))


def describe_mismatch(missing: list, extra: list, bad: list, show: int = 3) -> str:
    def part(label, items):
        more = f", ... ({len(items) - show} more)" if len(items) > show else ""
        return f"{len(items)} {label} ({', '.join(map(str, items[:show]))}{more})"
    parts = [part(label, items) for label, items in
             (("missing", missing), ("unexpected", extra), ("misshaped", bad)) if items]
    return "; ".join(parts)


def package_version() -> str:
    """The mgan_training version that writes checkpoints now."""
    return __version__
