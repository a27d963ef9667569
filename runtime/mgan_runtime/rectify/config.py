"""Settings of the raw-capture pipeline and the camera intrinsics file."""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import markers
from ..capture import DEFAULT_LIGHT_POWER
from ..errors import MarkerError
from ..fileio import (
    read_json,
)

PHOTO_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff")


LENS_MODELS = ("simple", "full")


SATURATION_LEVEL = 0.99          # a channel at or above this counts as clipped


PREVIEW_MAX_SIDE = 1600          # overlays are drawn on a copy at most this large


PLAUSIBLE_DISTANCE_CM = (5.0, 100.0)   # camera distances a phone flash capture can have


ProgressFn = Callable[[str, int, int], None]


@dataclass(frozen=True)
class RectifyConfig:
    """Options of the raw-photo pipeline (:func:`process_raw_photos`)."""

    size: float                       # side of the marker square (outer tag edges), cm
    depth: float = 0.0                # material plane below the marker paper, cm (<0: above)
    resolution: int = 1024            # side of the rectified images, px
    crop: float = markers.DEFAULT_CROP     # crop side as a fraction of size (authors: 1024/1600)
    flash_offset: tuple = (0.0, 0.0, 0.0)  # flash minus lens, cm: +x right, +y up, +z forward
    light_power: float = DEFAULT_LIGHT_POWER  # written to light_power.txt, per channel
    lens_model: str = "simple"        # "simple": f, k1, k2, centred principal point; "full"
    min_markers: int = 4              # fewest tags a photo must show
    min_coverage: float = 0.2         # smallest hull of the seen corners / frame square area
    max_reprojection_px: float = 2.0  # largest RMS reprojection error of a kept photo, px
    max_blur: float = 2.5             # largest tag-edge 10-90 % width, px of a 256 px crop
    max_saturated: float = 0.5        # photos with more of the crop clipped are left out
    warn_saturated: float = 0.05      # kept photos with more clipped get a warning
    min_calibration_photos: int = 3   # photos needed to calibrate without --intrinsics

    def validate(self) -> RectifyConfig:
        """Raise :class:`MarkerError` for impossible values; return ``self``."""
        def bad(what, value, expected):
            raise MarkerError(f"{what} must be {expected}, found {value}")
        if not (math.isfinite(self.size) and self.size > 0):
            bad("--size", self.size, "a positive number of cm")
        if not (math.isfinite(self.depth) and abs(self.depth) < self.size):
            bad("--depth", self.depth, f"a number of cm smaller than the size ({self.size:g})")
        if not (isinstance(self.resolution, int) and 8 <= self.resolution <= 8192):
            bad("--resolution", self.resolution, "an integer in 8-8192")
        if not (0 < self.crop <= 1):
            bad("--crop", self.crop, "a fraction in (0, 1]")
        off = tuple(self.flash_offset)
        if len(off) != 3 or not all(math.isfinite(v) for v in off):
            bad("--flash-offset", off, "3 finite numbers of cm")
        if not (math.isfinite(self.light_power) and self.light_power > 0):
            bad("--light-power", self.light_power, "a positive number")
        if self.lens_model not in LENS_MODELS:
            bad("--lens", self.lens_model, " or ".join(LENS_MODELS))
        if not (isinstance(self.min_markers, int) and 4 <= self.min_markers <= markers.NUM_TAGS):
            bad("--min-markers", self.min_markers, "an integer in 4-16")
        if not (self.max_reprojection_px > 0 and self.max_blur > 0
                and 0 < self.max_saturated <= 1 and 0 <= self.min_coverage <= 1
                and 0 < self.warn_saturated <= 1):
            bad("the quality thresholds", (self.max_reprojection_px, self.max_blur,
                                           self.max_saturated, self.min_coverage,
                                           self.warn_saturated),
                "positive (fractions in (0, 1])")
        return self

    @property
    def image_size(self) -> float:
        """Physical side of the rectified images, cm."""
        return self.crop * self.size


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera with OpenCV lens distortion.

    Attributes:
        camera_matrix: ``[3, 3]`` K (pixels; pixel centres at integer coordinates).
        distortion: OpenCV coefficients ``(k1, k2, p1, p2[, k3, ...])``.
        width, height: photo size the matrix belongs to, px.
        source: ``"calibrated"`` or the file it was read from.
    """

    camera_matrix: tuple
    distortion: tuple
    width: int
    height: int
    source: str = "calibrated"

    @property
    def K(self) -> np.ndarray:                     # noqa: N802 (the usual name)
        return np.array(self.camera_matrix, np.float64).reshape(3, 3)

    @property
    def dist(self) -> np.ndarray:
        return np.array(self.distortion, np.float64).ravel()

    def to_dict(self) -> dict:
        return {"camera_matrix": [list(map(float, r)) for r in self.K],
                "distortion": [float(v) for v in self.dist],
                "image_size": [int(self.width), int(self.height)],
                "source": self.source}

    def for_size(self, width: int, height: int) -> Intrinsics:
        """The same camera at another photo size of the same aspect (a resized photo)."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        if abs(sx / sy - 1) > 0.005:
            raise MarkerError(f"the photos are {width}x{height} but the intrinsics "
                              f"({self.source}) are for {self.width}x{self.height} photos, of "
                              f"another aspect ratio")
        K = self.K.copy()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return Intrinsics(matrix_tuple(K), self.distortion, width, height, self.source)


def matrix_tuple(a: np.ndarray) -> tuple:
    """A matrix as a tuple of rows of floats (how :class:`Intrinsics` holds its matrix)."""
    return tuple(tuple(float(v) for v in row) for row in np.asarray(a))


def load_intrinsics(path: str | os.PathLike) -> Intrinsics:
    """Read camera intrinsics from JSON.

    The file holds ``camera_matrix`` (3 x 3), ``distortion`` (4, 5, 8, 12 or 14 numbers) and
    ``image_size`` (``[width, height]`` px), at the top level or under ``"camera"``; the
    ``capture_report.json`` of an earlier run is such a file.

    Raises:
        MarkerError: unreadable, or values missing, mis-shaped or impossible.
    """
    path = Path(path)
    d = read_json(path, MarkerError)
    if isinstance(d, dict) and isinstance(d.get("camera"), dict):
        d = d["camera"]
    if not isinstance(d, dict):
        raise MarkerError(f"{path}: expected a JSON object with camera_matrix, distortion and "
                          f"image_size")
    missing = [k for k in ("camera_matrix", "distortion", "image_size") if k not in d]
    if missing:
        raise MarkerError(f"{path}: missing {', '.join(missing)} (expected camera_matrix 3x3, "
                          f"distortion, image_size [w, h])")
    try:
        K = np.array(d["camera_matrix"], np.float64)
        dist = np.array(d["distortion"], np.float64).ravel()
        size = np.array(d["image_size"], np.float64).ravel()
    except (TypeError, ValueError):
        raise MarkerError(f"{path}: camera_matrix, distortion and image_size must be "
                          f"numbers") from None
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 \
            or not np.allclose(K[2], [0, 0, 1]):
        raise MarkerError(f"{path}: camera_matrix must be [[fx,0,cx],[0,fy,cy],[0,0,1]] with "
                          f"fx, fy > 0, found {K.tolist()}")
    if dist.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
        raise MarkerError(f"{path}: distortion must have 4, 5, 8, 12 or 14 finite numbers, "
                          f"found {dist.size}")
    if size.shape != (2,) or not np.all(size >= 1) or not np.all(size == np.round(size)):
        raise MarkerError(f"{path}: image_size must be [width, height] in px, found "
                          f"{d['image_size']}")
    return Intrinsics(matrix_tuple(K), tuple(map(float, dist)), int(size[0]), int(size[1]),
                      str(path))
