"""Small generators, checkpoints and bundles for tests (needs torch and onnx).

    from helpers_export import make_small_bundle
    bundle, ckpt = make_small_bundle(tmp_path)   # about 5 s on a 2-core CPU

The generator is 32 px with 32-wide latents and two mapping layers, random weights with
non-zero noise strengths, biases and w_avg (so that every input of the graphs matters). Its
checkpoint carries one named latent, ``low_roughness``; the bundle adds ``mean``.
"""

from __future__ import annotations

from pathlib import Path

import torch

from mgan_export.onnx_export import export_bundle
from mgan_training.checkpoint import save_checkpoint
from mgan_training.networks import Generator, GeneratorConfig

SMALL = dict(resolution=32, z_dim=32, w_dim=32, mapping_layers=2, fmaps_base=256, fmaps_max=32)


def small_config(**overrides):
    return GeneratorConfig(**{**SMALL, **overrides})


def small_generator(seed: int = 0, **overrides):
    """A random small :class:`Generator` in eval mode (deterministic for a seed)."""
    torch.manual_seed(seed)
    G = Generator(small_config(**overrides))
    gen = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for name, p in G.named_parameters():
            if name.endswith("noise_strength"):
                p.copy_(torch.rand([], generator=gen) * 0.5 + 0.1)
            elif name.endswith("bias"):
                p.copy_(torch.randn(p.shape, generator=gen) * 0.1)
        G.w_avg.copy_(torch.randn(G.w_avg.shape, generator=gen) * 0.2)
    return G.eval().requires_grad_(False)


def small_latent(G, seed: int = 0):
    """``{"w_plus": [1, num_ws, w_dim], "noise": [...]}`` torch tensors for a checkpoint."""
    cfg = G.config
    gen = torch.Generator().manual_seed(seed + 2)
    with torch.no_grad():
        w = G.mapping(torch.randn(cfg.num_ws, cfg.z_dim, generator=gen))  # [num_ws, w_dim]
    return {"w_plus": w[None].clone(),
            "noise": [torch.randn(s, generator=gen) for s in cfg.noise_shapes]}


def make_small_checkpoint(path, seed: int = 0, **overrides) -> Path:
    """Write the checkpoint of :func:`small_generator` (with latent ``low_roughness``)."""
    G = small_generator(seed, **overrides)
    return save_checkpoint(path, G=G, latents={"low_roughness": small_latent(G, seed)})


def make_small_bundle(tmp_dir, seed: int = 0, name: str = "small-32") -> tuple[Path, Path]:
    """Checkpoint and bundle of a small random generator.

    Args:
        tmp_dir: an existing folder; ``small.pt`` and the bundle folder ``name`` go there.
        seed: weights seed (different seeds give different ``model_sha256``).
        name: bundle folder and manifest name.

    Returns:
        ``(bundle_path, ckpt_path)``.
    """
    tmp_dir = Path(tmp_dir)
    ckpt = make_small_checkpoint(tmp_dir / f"small-{seed}.pt", seed)
    bundle = tmp_dir / name
    export_bundle(ckpt, bundle, name=name)
    return bundle, ckpt
