"""Reading raw photos: the folder listing, bit depth, orientation and grey copies."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import MarkerError
from ..fileio import (
    read_image,
)
from .calibrate import Pose
from .config import PHOTO_EXTENSIONS, Intrinsics
from .detect import Detection


def list_photos(raw_dir: str | os.PathLike) -> list[Path]:
    """The photos of a raw folder (JPEG, PNG, TIFF; hidden files skipped), sorted by name.

    Raises:
        MarkerError: the folder does not exist or has no photos.
    """
    raw = Path(raw_dir)
    if not raw.is_dir():
        raise MarkerError(f"{raw}: raw photo folder not found")
    files = sorted(p for p in raw.iterdir()
                   if p.is_file() and not p.name.startswith(".")
                   and p.suffix.lower() in PHOTO_EXTENSIONS)
    if not files:
        raise MarkerError(f"{raw}: no photos (expected {', '.join(PHOTO_EXTENSIONS)} files)")
    return files


def _bits_of(img: np.ndarray) -> int:
    sample = img.reshape(-1)[::97] * 255.0
    return 8 if np.all(np.abs(sample - np.round(sample)) < 1e-3) else 16


def _to_gray_u8(chw: np.ndarray) -> np.ndarray:
    g = chw.mean(axis=0)
    return np.clip(np.round(g * 255.0), 0, 255).astype(np.uint8)


def _rot_points_cw(pts: np.ndarray, height: int) -> np.ndarray:
    """Pixel coordinates ``[..., 2]`` after turning an image ``height`` rows high 90 degrees
    clockwise (``np.rot90(image, k=-1)``)."""
    out = np.empty_like(pts)
    out[..., 0] = height - 1 - pts[..., 1]
    out[..., 1] = pts[..., 0]
    return out


@dataclass
class _Photo:                      # working record of one photo (private, mutable)
    path: Path
    width: int
    height: int
    bits: int
    det: Detection
    gray_preview: np.ndarray       # uint8 BGR, at most PREVIEW_MAX_SIDE
    preview_scale: float
    blur: float = float("nan")
    blur_mm: float = float("nan")
    rotated: bool = False
    reason: str = ""
    intr: Intrinsics | None = None
    pose: Pose | None = None
    image: np.ndarray | None = None
    saturated: float | None = None


def _read_photo(path: Path) -> np.ndarray:
    img = read_image(path, MarkerError, channels=3)
    return np.clip(img, 0.0, 1.0)
