"""What a training run writes besides checkpoints: sample sheets, stats lines, snapshot names, status."""

from __future__ import annotations

import json
import os
import resource
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from mgan_runtime.capture import PREVIEW_IMAGE_SIZE
from mgan_runtime.fileio import write_image, write_text
from mgan_runtime.mapio import tex_strip
from mgan_runtime.preview import image_grid

from ..networks import (
    GeneratorConfig,
)
from ..render import render_flash

SAMPLE_VIEWS = ((0.0, 0.0, 16.0), (-3.0, 3.0, 16.0))  # collocated flash positions, cm


SAMPLE_IMAGE_SIZE = PREVIEW_IMAGE_SIZE               # material width, cm (the authors' captures)


SAMPLE_LIGHT_POWER = 1500.0


def map_sheet(maps: np.ndarray | torch.Tensor, image_size: float = SAMPLE_IMAGE_SIZE,
              views: Sequence[Sequence[float]] = SAMPLE_VIEWS,
              light_power: float = SAMPLE_LIGHT_POWER) -> np.ndarray:
    """One row per material: albedo, normal, roughness, specular, then one flash render per view.

    Args:
        maps: ``[N, 9, R, R]`` in [-1, 1] (unclamped generator output is fine).
        image_size: material width in cm.
        views: collocated camera/flash positions (cm).
        light_power: flash intensity.

    Returns:
        float32 ``[3, H, W]`` in [0, 1].
    """
    t = torch.as_tensor(maps).detach().float().cpu()
    pos = torch.tensor(views, dtype=torch.float32)
    rows = []
    for m in t:
        strip = tex_strip(m.numpy())  # [3, R, 4R]
        r = m.shape[-1]
        tiles = [strip[:, :, k * r:(k + 1) * r] for k in range(4)]
        with torch.no_grad():
            renders = render_flash(m[None], pos, pos, light_power, image_size)  # [V, 3, R, R]
        rows.append(tiles + [x for x in renders.numpy()])
    return image_grid(rows, pad=max(1, r // 64), fill=1.0)


def peak_rss_gb() -> float:
    """The peak resident memory of this process so far, GiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux: KiB


def make_noise_cpu(config: GeneratorConfig, n: int, generator: torch.Generator) -> list[torch.Tensor]:
    """``num_layers`` noise tensors ``[n, 1, r, r]`` from a CPU generator."""
    return [torch.randn((n,) + s[1:], generator=generator) for s in config.noise_shapes]


def kimg_tag(cur_nimg: int) -> str:
    """The kimg in snapshot and sample file names: ``000012`` at whole kimg, ``000000.080`` in
    between (images are counted one by one, so three decimals are exact and names unique)."""
    whole, rest = divmod(int(cur_nimg), 1000)
    return f"{whole:06d}" if rest == 0 else f"{whole:06d}.{rest:03d}"


def snapshot_kimg(path: str | os.PathLike) -> float | None:
    """The kimg of a ``network-snapshot-<tag>.pt`` name (:func:`kimg_tag`), else None."""
    name = Path(path).name
    if not (name.startswith("network-snapshot-") and name.endswith(".pt")):
        return None
    try:
        return float(name[len("network-snapshot-"):-3])
    except ValueError:
        return None


def write_sheet(path: Path, maps: torch.Tensor) -> None:
    """Write :func:`map_sheet` of ``maps [N, 9, R, R]`` as an image file."""
    write_image(path, map_sheet(maps))


def append_jsonl(path: Path, row: Mapping) -> None:
    """Append one JSON line to ``path`` and sync it to disk."""
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(row, allow_nan=False) + "\n")
        f.flush()
        os.fsync(f.fileno())


def truncate_stats(path: Path, cur_nimg: int) -> None:
    """On resume, drop the stats rows written after the checkpoint (atomic rewrite)."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            if int(json.loads(line).get("cur_nimg", 0)) <= cur_nimg:
                keep.append(line)
        except (ValueError, AttributeError):
            continue  # a line cut by a kill
    write_text(path, "".join(k + "\n" for k in keep))


def status_line(s: Mapping) -> str:
    """The one-line log summary of a tick's stats row."""
    def f(k, fmt):
        v = s.get(k)
        return "-" if v is None else format(v, fmt)
    parts = [f"tick {s['tick']:<4d}", f"kimg {s['kimg']:<9.3f}", f"time {_fmt_time(s['time'])}",
             f"sec/kimg {s['sec_per_kimg']:.1f}", f"img/s {s['imgs_per_s']:.2f}",
             f"G {f('loss/G', '.3f')}", f"D {f('loss/D', '.3f')}",
             f"r1 {f('loss/r1_penalty', '.4f')}", f"pl {f('pl_mean', '.4f')}",
             f"mem {s.get('mem_gpu_peak_gb', s['mem_cpu_peak_gb']):.2f}GB"]
    return "  ".join(parts)


def _fmt_time(sec: float) -> str:
    sec = int(sec)
    if sec < 60:
        return f"{sec}s"
    if sec < 3600:
        return f"{sec // 60}m{sec % 60:02d}s"
    return f"{sec // 3600}h{sec // 60 % 60:02d}m"
