"""Preview pictures and their numbers: image grids, material rows, per-view metrics, flash paths."""

from __future__ import annotations

import numpy as np

from .capture import DEFAULT_LIGHT_POWER
from .fileio import resize
from .mapio import maps_to_images
from .maps import MAP_NAMES, Clamps
from .metrics import rmse, ssim
from .render import render_flash

PREVIEW_VIEW = ((0.0, 0.0, 16.0),)      # the flash of contact sheets: centred, 16 cm above


def image_grid(rows: list[list[np.ndarray]], pad: int = 4, fill: float = 1.0) -> np.ndarray:
    """Tile ``[3, H, W]`` images into one ``[3, H', W']`` picture (rows of equal-size tiles)."""
    h, w = rows[0][0].shape[1:]
    ncol = max(len(r) for r in rows)
    out = np.full((3, len(rows) * (h + pad) - pad, ncol * (w + pad) - pad), fill, np.float32)
    for i, row in enumerate(rows):
        for j, img in enumerate(row):
            if img.shape[1:] != (h, w):
                img = resize(img, (h, w))
            out[:, i * (h + pad):i * (h + pad) + h, j * (w + pad):j * (w + pad) + w] = img
    return out


def material_row(maps: np.ndarray, image_size: float, clamps: Clamps,
                 views=PREVIEW_VIEW, light_power: float = DEFAULT_LIGHT_POWER) -> list:
    """[albedo, normal, roughness, specular, flash render(s)] tiles of one material."""
    imgs = maps_to_images(maps, clamps)
    pos = np.asarray(views, np.float64)
    renders = render_flash(maps, pos, pos, light_power, image_size, clamps=clamps)
    return [imgs[k] for k in MAP_NAMES] + list(renders)


def view_metrics(photos: np.ndarray, renders: np.ndarray, names: list[str]) -> dict:
    """Per-view RMSE and SSIM in gamma space, and their means."""
    views = [{"view": n, "rmse": rmse(p, r), "ssim": ssim(p, r)}
             for n, p, r in zip(names, photos, renders)]
    return {
        "space": "gamma-encoded [0, 1] (photo / 255 vs clamp(L, 1e-6, 1)^(1/2.2))",
        "views": views,
        "mean_rmse": float(np.mean([v["rmse"] for v in views])),
        "mean_ssim": float(np.mean([v["ssim"] for v in views])),
    }


def relight_positions(num: int, distance: float, radius: float) -> np.ndarray:
    """A flash path for relighting videos: a circle that spirals in to the centre and out."""
    t = np.linspace(0.0, 1.0, num, endpoint=False)
    r = radius * (0.35 + 0.65 * np.abs(np.cos(np.pi * t)))
    a = 2.0 * np.pi * 2.0 * t
    return np.stack([r * np.cos(a), r * np.sin(a), np.full(num, distance)], 1)
