"""What the fit tests share: a small random generator, a synthetic capture of a known latent,
a checkpoint and capture folder of them, and mgan-fit run in this process."""

from pathlib import Path

import numpy as np
import torch

from mgan_runtime.capture import Capture, grid_views, save_capture
from mgan_runtime.maps import clamp
from mgan_training import fit_cli
from mgan_training.checkpoint import save_checkpoint
from mgan_training.fit import LatentCode, Views, initial_latents, latent_fit, mean_latent
from mgan_training.networks import TOY_CONFIG, toy_generator
from mgan_training.render import render_flash

from helpers import REPO

EXAMPLE = REPO / "examples" / "metalplates006"
SMALL = TOY_CONFIG
SIZE = 6.848
POWER = [1500.0] * 3
small_generator = toy_generator   # a random 32-px generator whose noise matters


def single_torch_thread():
    """The body of a module's autouse fixture: one torch thread while its tests run, then the
    count as it was. On this shared 2-core machine two OpenMP threads wait on each other
    (measured 5x slower under load for these small networks)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def target_latent(G, alpha=0.5, seed=1) -> LatentCode:
    """A latent between the mean and a random mapped w, with random noise."""
    g = torch.Generator().manual_seed(seed)
    mean = mean_latent(G)
    with torch.no_grad():
        w = G.mapping(torch.randn(1, SMALL.z_dim, generator=g))[:, None]
    return LatentCode(mean.w_plus + alpha * (w - mean.w_plus), G.make_noise(1, "random", generator=g))


def synthetic_capture(G, code, views=9) -> tuple[Capture, np.ndarray]:
    """The renders of a latent's maps at the 3x3 grid of views (the first ``views``), and the
    maps ``[9, R, R]``."""
    pos = grid_views()[:views]
    with torch.no_grad():
        maps = G.synthesis(code.w_plus, code.noise)
        imgs = render_flash(maps, pos, pos, POWER, SIZE).numpy()
    return Capture(imgs, pos, pos, POWER, SIZE), clamp(maps[0].numpy())


def known_target(G) -> tuple[LatentCode, Capture, np.ndarray]:
    """:func:`target_latent` of ``G`` and its :func:`synthetic_capture`: ``(code, capture,
    maps)``."""
    code = target_latent(G)
    cap, maps = synthetic_capture(G, code)
    return code, cap, maps


def fit_files(G, capture: Capture, root: Path) -> dict:
    """A checkpoint of ``G`` with both initial latents (``ckpt``) and a capture folder
    (``capture``, 16-bit) under ``root``."""
    starts = initial_latents(G, None, embed_iterations=20)
    latents = {k: {"w_plus": v.w_plus, "noise": v.noise} for k, v in starts.items()}
    ckpt = root / "small.pt"
    save_checkpoint(ckpt, G=G, latents=latents)
    cap_dir = save_capture(root / "synth", capture, bits=16)
    return {"ckpt": ckpt, "capture": cap_dir, "root": root}


def views_of(cap, idx) -> Views:
    return Views.from_capture(cap.select(idx))


def run_fit_cli(args, capsys):
    """``mgan-fit args`` in this process: ``(exit status, stdout, stderr)``."""
    code = fit_cli.main([str(a) for a in args] + ["--threads", "1"])   # see one_thread()
    out, err = capsys.readouterr()
    return code, out, err


def tree_of(path):
    """Every file and folder under ``path`` with its modification time."""
    return sorted((str(p.relative_to(path)), p.stat().st_mtime_ns) for p in path.rglob("*")) \
        if path.exists() else []


def nan_renders_after(monkeypatch, calls: int) -> None:
    """Make the latent fit's ``render_views`` return NaN from its call ``calls + 1`` on."""
    real, count = latent_fit.render_views, [0]

    def flaky(maps, views, clamps):
        count[0] += 1
        out = real(maps, views, clamps)
        return out * float("nan") if count[0] > calls else out

    monkeypatch.setattr(latent_fit, "render_views", flaky)
