"""What a fit writes besides the latent: renders and their metrics, the summary picture, maps."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mgan_runtime.capture import Capture
from mgan_runtime.figures import fit_summary
from mgan_runtime.mapio import maps_to_images, save_maps
from mgan_runtime.preview import view_metrics
from mgan_runtime.render import render_flash as np_render
from mgan_runtime.seams import tiled_thumbnail


def summary_image(maps: np.ndarray, photos: np.ndarray, renders: np.ndarray, held: Sequence[bool],
                  loss: Sequence[float], per_row: int = 9,
                  names: Sequence[str] | None = None) -> np.ndarray:
    """Named maps, the loss plot (axes, ticks) and the material repeated 2x2 under a head-on
    flash with its seam score, then rows "photos" / "renders" of every view
    with view names; held-out renders tagged "held out" in the picture and framed:
    float32 ``[3, H, W]`` (:func:`mgan_runtime.figures.fit_summary`)."""
    return fit_summary(maps_to_images(maps), photos, renders, held, loss, names=names,
                       per_row=per_row, extra=tiled_thumbnail(maps))


def evaluate(maps: np.ndarray, capture: Capture, fit_idx, hold_idx, clamps) -> tuple[np.ndarray, dict]:
    """Render maps at every view of a capture (numpy renderer): ``(renders, metrics)``."""
    renders = np_render(maps, capture.camera_pos, capture.light_pos, capture.light_power,
                        capture.image_size, clamps=clamps)
    out = {}
    for role, idx in (("fitted", fit_idx), ("holdout", hold_idx)):
        if idx:
            out[role] = view_metrics(capture.images[idx], renders[idx], [capture.names[i] for i in idx])
    return renders, out


def write_maps(folder: Path, maps: np.ndarray, both: bool = True) -> None:
    if both:
        save_maps(folder, maps, bits=8)
        save_maps(folder / "16bit", maps, bits=16)
    else:
        save_maps(folder, maps, bits=16)
