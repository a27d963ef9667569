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


def bits_of(img: np.ndarray) -> int:
    """Bit depth of the file a photo ``[3, H, W]`` in [0, 1] came from: 8 when every sampled
    value is a multiple of 1/255, else 16."""
    sample = img.reshape(-1)[::97] * 255.0
    return 8 if np.all(np.abs(sample - np.round(sample)) < 1e-3) else 16


def to_gray_u8(chw: np.ndarray) -> np.ndarray:
    """The mean of the channels of ``[C, H, W]`` in [0, 1] as uint8 ``[H, W]`` (the detector's
    input)."""
    g = chw.mean(axis=0)
    return np.clip(np.round(g * 255.0), 0, 255).astype(np.uint8)


def rot_points_cw(pts: np.ndarray, height: int) -> np.ndarray:
    """Pixel coordinates ``[..., 2]`` after turning an image ``height`` rows high 90 degrees
    clockwise (``np.rot90(image, k=-1)``)."""
    out = np.empty_like(pts)
    out[..., 0] = height - 1 - pts[..., 1]
    out[..., 1] = pts[..., 0]
    return out


@dataclass
class Photo:
    """Working record of one photo in :func:`process_raw_photos` (mutable): what the stages
    find, and the reason it was left out (empty while it is used)."""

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


def read_photo(path: Path) -> np.ndarray:
    """A photo as float32 ``[3, H, W]`` RGB in [0, 1] (EXIF orientation honoured).

    Raises:
        MarkerError: missing or unreadable file.
    """
    img = read_image(path, MarkerError, channels=3)
    return np.clip(img, 0.0, 1.0)
