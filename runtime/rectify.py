"""From raw phone flash photos of a sample inside the printed marker frame to a capture.

Pipeline (:func:`process_raw_photos`):

1. read each photo (JPEG/PNG/TIFF, EXIF orientation honoured, 8 or 16 bit), detect the 16
   AprilTag 36h11 markers with OpenCV's ArUco module and match their corners to the frame
   **by tag id** (the newer official code pairs them in detection order, reference 8.12);
   the corner order is checked against a homography of the tag centres, so a print whose tags
   are rotated is still matched; measure the blur at the tag borders;
2. calibrate the camera from all photos with enough markers (``cv2.calibrateCamera`` on the
   planar corners), or take the intrinsics of a file; photos whose reprojection error stays
   large are left out and the calibration is repeated without them;
3. estimate each pose with ``solvePnP`` (IPPE, then Levenberg-Marquardt) and compute the camera
   centre ``C = -R^T t``; the material plane lies ``depth`` cm below the marker paper, so in the
   capture frame (material at z = 0) the camera is at ``C + (0, 0, depth)`` (the newer official
   code forgets this offset, reference 8.11); the flash is ``C + R^T offset``;
4. rectify: each output pixel's point on the material plane (z = -depth in the marker frame) is
   projected through the full lens model into the photo and sampled there
   (undistortion and the plane homography fused into one ``cv2.remap``, supersampled and
   area-averaged when the photo is finer than the output); the crop is the centre
   ``crop * size`` cm of the marker square (the authors' 1024 of 1600 px, 0.64 * size);
5. quality checks; a photo that fails one is left out with its reason, never silently.

Scale: a wrong ``size`` cannot be detected from the photos. A planar target of unknown size
seen by a camera of unknown focal length is scale-ambiguous: intrinsics and reprojection
errors do not change, every translation (and so every camera and flash position) scales by
``size_given / size_true``, and so does ``image_size``. All directions, hence the shading
model's angles, stay the same; only the 1/d^2 falloff changes, as if the light power were
``(size_true / size_given)^2`` times the written one (and ``depth`` keeps its given cm). The
fit then absorbs the error into the albedo scale. A warning flags camera distances that no
phone capture has (a size in mm or inches instead of cm, for example); the printed ruler is
how a user checks the print scale.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import maps as M
from . import markers as MK
from .capture import DEFAULT_LIGHT_POWER, Capture, save_capture
from .errors import MarkerError
from .fileio import (
    atomic_write_bytes,
    jsonable,
    read_image,
    read_json,
    resize,
    write_image,
    write_json,
)

log = logging.getLogger(__name__)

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
    crop: float = MK.DEFAULT_CROP     # crop side as a fraction of size (authors: 1024/1600)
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
        if not (isinstance(self.min_markers, int) and 4 <= self.min_markers <= MK.NUM_TAGS):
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


# --------------------------------------------------------------------------------------------
# Intrinsics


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
        return Intrinsics(_tuple2(K), self.distortion, width, height, self.source)


def _tuple2(a: np.ndarray) -> tuple:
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
    return Intrinsics(_tuple2(K), tuple(map(float, dist)), int(size[0]), int(size[1]),
                      str(path))


# --------------------------------------------------------------------------------------------
# Detection


@dataclass(frozen=True)
class Detection:
    """The frame's tags found in one photo.

    Attributes:
        ids: int ``[M]`` tag ids, ascending.
        corners: float64 ``[M, 4, 2]`` pixel corners matched to :func:`markers.marker_corners_3d`
            order (top-left, top-right, bottom-right, bottom-left of the printed tag).
        corner_shift: how many places the detector's corner order was rotated to match the
            frame (0 for prints made by ``mgan-capture frame``).
        dropped: ids seen but not used, with why (duplicate, off the frame layout).
    """

    ids: np.ndarray
    corners: np.ndarray
    corner_shift: int = 0
    dropped: tuple = ()

    @property
    def count(self) -> int:
        return int(len(self.ids))


def _detector():
    import cv2
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(MK.aruco_dictionary(), params)


def detect_markers(gray: np.ndarray, detector=None) -> Detection:
    """Detect the frame's tags and match their corners to the frame by tag id.

    Args:
        gray: uint8 ``[H, W]`` photo.
        detector: a reusable ``cv2.aruco.ArucoDetector`` (made when ``None``).

    Returns:
        :class:`Detection`; ids outside 0-15, duplicated ids and tags far from the position
        the others predict are dropped (listed in ``dropped``).
    """
    import cv2
    detector = detector or _detector()
    corners, ids, _ = detector.detectMarkers(gray)
    empty = Detection(np.zeros(0, np.int64), np.zeros((0, 4, 2)))
    if ids is None or len(ids) == 0:
        return empty
    ids = np.asarray(ids).ravel().astype(np.int64)
    pts = np.asarray(corners, np.float64).reshape(-1, 4, 2)
    dropped = []
    keep = []
    for k in np.unique(ids):
        where = np.nonzero(ids == k)[0]
        if k >= MK.NUM_TAGS or k < 0:
            continue                              # a tag of the family that is not ours
        if len(where) > 1:
            dropped.append((int(k), "seen twice"))
            continue
        keep.append(where[0])
    if not keep:
        return Detection(empty.ids, empty.corners, 0, tuple(dropped))
    keep = np.array(keep)
    ids, pts = ids[keep], pts[keep]                # ascending ids (np.unique order)
    shift = 0
    if len(ids) >= 4:
        # match the corner order (and reject stray tags) with a homography of the centres,
        # in grid units; the centres do not depend on the corner order
        world = MK.marker_corners_3d(MK.GRID_UNITS)[ids][:, :, :2]          # [M, 4, 2]
        H, _ = cv2.findHomography(world.mean(1), pts.mean(1), cv2.RANSAC,
                                  0.3 * _side_px(pts).mean())
        if H is not None:
            pred = cv2.perspectiveTransform(world.reshape(-1, 1, 2), H).reshape(-1, 4, 2)
            errs = [np.linalg.norm(np.roll(pts, -s, axis=1) - pred, axis=2).mean()
                    for s in range(4)]
            shift = int(np.argmin(errs))
            pts = np.roll(pts, -shift, axis=1)
            err = np.linalg.norm(pts - pred, axis=2).max(1)
            good = err < 0.3 * _side_px(pts)
            for k in ids[~good]:
                dropped.append((int(k), "not where the frame layout puts it"))
            ids, pts = ids[good], pts[good]
            if shift:
                log.debug("tag corners rotated by %d places to match the frame", shift)
    return Detection(ids, pts, shift, tuple(dropped))


def _side_px(pts: np.ndarray) -> np.ndarray:
    """Mean side length of each quadrilateral ``[M, 4, 2]`` -> ``[M]`` px."""
    return np.linalg.norm(pts - np.roll(pts, 1, axis=1), axis=2).mean(1)


def coverage(ids: np.ndarray) -> float:
    """Area of the convex hull of the tags' frame corners over the frame square's area."""
    import cv2
    if len(ids) == 0:
        return 0.0
    pts = MK.marker_corners_3d(1.0)[np.asarray(ids)][:, :, :2].reshape(-1, 2)
    return float(cv2.contourArea(cv2.convexHull(pts.astype(np.float32))))


def edge_width(gray: np.ndarray, det: Detection) -> float:
    """Median 10-90 % width of the tags' outer black-to-white edges, in photo pixels.

    Profiles are sampled across the four outer edges of each tag (over +-0.75 of a tag cell,
    at 0.25 px steps, averaged over 5 places along the edge). A sharp photo measures about
    1.5-2.5 px; the measurement saturates near 1.5 tag cells (tiny tags).

    Args:
        gray: float32 ``[H, W]`` photo in [0, 1].
        det: its :class:`Detection`.

    Returns:
        the width, px (``nan`` without usable edges).
    """
    import cv2
    if det.count == 0:
        return float("nan")
    widths = []
    along = np.linspace(0.2, 0.8, 5)
    for quad in det.corners:
        cell = _side_px(quad[None])[0] / MK.TAG_CELLS
        if cell < 1.0:
            continue
        centre = quad.mean(0)
        s = np.arange(-0.75 * cell, 0.75 * cell + 1e-9, 0.25)           # [S]
        for e in range(4):
            a, b = quad[e], quad[(e + 1) % 4]
            d = (b - a) / max(np.linalg.norm(b - a), 1e-9)
            n = np.array([d[1], -d[0]])
            if np.dot(n, (a + b) / 2 - centre) < 0:
                n = -n                                                   # outwards
            base = a[None] + along[:, None] * (b - a)[None]               # [5, 2]
            p = base[:, None, :] + s[None, :, None] * n[None, None, :]  # [5, S, 2]
            prof = cv2.remap(gray, p[..., 0].astype(np.float32), p[..., 1].astype(np.float32),
                             cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).mean(0)
            k = max(2, len(s) // 8)
            lo, hi = prof[:k].mean(), prof[-k:].mean()
            if hi - lo < 0.05:
                continue                                   # no contrast: covered or clipped
            q = (prof - lo) / (hi - lo)
            s10, s90 = _crossing(s, q, 0.1), _crossing(s, q, 0.9)
            if s10 is not None and s90 is not None and s90 >= s10:
                widths.append(s90 - s10)
    return float(np.median(widths)) if widths else float("nan")


def _crossing(s: np.ndarray, q: np.ndarray, level: float):
    above = np.nonzero(q >= level)[0]
    if len(above) == 0 or above[0] == 0:
        return None
    i = above[0]
    t = (level - q[i - 1]) / max(q[i] - q[i - 1], 1e-9)
    return float(s[i - 1] + t * (s[i] - s[i - 1]))


# --------------------------------------------------------------------------------------------
# Calibration and pose


def _object_points(size: float, ids: np.ndarray) -> np.ndarray:
    return MK.marker_corners_3d(size)[ids].reshape(-1, 3).astype(np.float32)


@dataclass(frozen=True)
class Calibration:
    """Result of :func:`calibrate`.

    Attributes:
        intrinsics: the camera.
        rms_px: overall RMS reprojection error, px.
        per_photo_px: RMS reprojection error of each photo, px.
        focal_rel_std: standard deviation of the focal length over its value (OpenCV's
            estimate); camera distances are uncertain by about as much.
    """

    intrinsics: Intrinsics
    rms_px: float
    per_photo_px: tuple
    focal_rel_std: float


def calibrate(detections: list[Detection], width: int, height: int, size: float,
              lens_model: str = "simple") -> Calibration:
    """Calibrate a camera from planar views of the frame.

    ``"simple"`` estimates one focal length (square pixels), k1 and k2 with the principal point
    at the image centre and no tangential distortion: what a phone camera needs, and well
    posed with the few, nearly frontal views of a capture. ``"full"`` frees the principal
    point, both focal lengths, p1, p2 and k3 (OpenCV's 5-parameter model), starting from the
    simple solution; it needs views tilted in several directions.

    Args:
        detections: one :class:`Detection` per photo, each with at least 4 tags.
        width, height: photo size, px.
        size: frame size, cm (does not change the intrinsics, only the translations).
        lens_model: ``"simple"`` or ``"full"``.

    Raises:
        MarkerError: the optimisation fails.
    """
    import cv2
    obj = [_object_points(size, d.ids) for d in detections]
    img = [d.corners.reshape(-1, 1, 2).astype(np.float32) for d in detections]
    simple = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT
              | cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    best = None
    # several focal-length starts (fields of view 110 to 25 degrees): the views of a capture
    # are nearly frontal, where a single start can stall far from the solution
    for f0 in (0.35, 0.6, 1.0, 1.6, 2.4):
        K0 = np.array([[f0 * max(width, height), 0, (width - 1) / 2.0],
                       [0, f0 * max(width, height), (height - 1) / 2.0], [0, 0, 1]])
        try:
            res = cv2.calibrateCameraExtended(obj, img, (width, height), K0, np.zeros(5),
                                              flags=simple, criteria=crit)
        except cv2.error as e:
            log.debug("calibration start f=%.2f failed: %s", f0, e)
            continue
        if np.isfinite(res[0]) and (best is None or res[0] < best[0] - 1e-9):
            best = res
    if best is None:
        raise MarkerError("camera calibration failed on every start; give the camera intrinsics")
    if lens_model == "full":
        flags = cv2.CALIB_USE_INTRINSIC_GUESS
        try:
            res = cv2.calibrateCameraExtended(obj, img, (width, height), best[1], best[2],
                                              flags=flags, criteria=crit)
            if np.isfinite(res[0]):
                best = res
        except cv2.error as e:
            raise MarkerError(f"full lens-model calibration failed ({e.err}); use the simple "
                              f"lens model or give the camera intrinsics") from None
    rms, K, dist, _, _, std_int, _, per_view = best
    f = 0.5 * (K[0, 0] + K[1, 1])
    std = np.asarray(std_int).ravel()
    rel = float(max(std[0], std[1]) / f) if std.size >= 2 else float("nan")
    intr = Intrinsics(_tuple2(K), tuple(float(v) for v in np.ravel(dist)), width, height)
    return Calibration(intr, float(rms), tuple(float(v) for v in np.ravel(per_view)), rel)


@dataclass(frozen=True)
class Pose:
    """Pose of the marker frame in one photo (OpenCV: x_cam = R x_frame + t, cm).

    Attributes:
        rvec, tvec: Rodrigues rotation and translation ``[3]``.
        rms_px, max_px: RMS and largest corner reprojection error, px.
    """

    rvec: tuple
    tvec: tuple
    rms_px: float
    max_px: float

    @property
    def R(self) -> np.ndarray:                      # noqa: N802
        import cv2
        return cv2.Rodrigues(np.array(self.rvec, np.float64))[0]

    @property
    def t(self) -> np.ndarray:
        return np.array(self.tvec, np.float64)


def estimate_pose(det: Detection, intr: Intrinsics, size: float) -> Pose:
    """Pose of the frame from its matched tag corners (IPPE, then Levenberg-Marquardt)."""
    import cv2
    obj = _object_points(size, det.ids).astype(np.float64)
    img = det.corners.reshape(-1, 2).astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, intr.K, intr.dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise MarkerError("solvePnP failed")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, intr.K, intr.dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, intr.K, intr.dist)
    err = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
    return Pose(tuple(map(float, rvec.ravel())), tuple(map(float, tvec.ravel())),
                float(np.sqrt(np.mean(err ** 2))), float(err.max()))


def camera_position(pose: Pose, depth: float = 0.0) -> np.ndarray:
    """Camera centre in the capture frame (material plane z = 0), cm.

    ``C = -R^T t`` in the marker frame, whose paper is ``depth`` cm above the material, so
    ``depth`` is added to z.

    Returns:
        float64 ``[3]``.
    """
    c = -pose.R.T @ pose.t
    return c + np.array([0.0, 0.0, depth])


def light_position(pose: Pose, offset_cv: np.ndarray, depth: float = 0.0) -> np.ndarray:
    """Flash position in the capture frame, cm: the camera centre plus ``R^T offset``.

    Args:
        offset_cv: flash minus lens in OpenCV's camera frame (x right, y down, z forward), cm.
    """
    return camera_position(pose, depth) + pose.R.T @ np.asarray(offset_cv, np.float64)


def _turn_invariant(intr: Intrinsics) -> bool:
    """Whether a 90-degree turn of the photo leaves the camera model unchanged."""
    K, d = intr.K, intr.dist
    centred = (abs(K[0, 2] - (intr.width - 1) / 2) < 0.005 * intr.width
               and abs(K[1, 2] - (intr.height - 1) / 2) < 0.005 * intr.height)
    extra = d[5:] if d.size > 5 else np.zeros(0)
    return bool(centred and abs(K[0, 0] / K[1, 1] - 1) < 0.005 and np.all(np.abs(d[2:4]) < 1e-4)
                and np.all(extra == 0))


def _offset_to_cv(offset, rotated: bool) -> np.ndarray:
    """User offset (x right, y up, z forward in the photo as displayed) -> OpenCV frame."""
    x, y, z = (float(v) for v in offset)
    if rotated:                     # the photo was turned 90 degrees clockwise to match
        x, y = y, -x
    return np.array([x, -y, z])


# --------------------------------------------------------------------------------------------
# Rectification


def _plane_grid(n: int, image_size: float, z: float) -> np.ndarray:
    t = ((np.arange(n, dtype=np.float64) + 0.5) / n - 0.5) * image_size
    x, y = np.meshgrid(t, -t)                                # row 0 is +y
    return np.stack([x, y, np.full_like(x, z)], -1)          # [n, n, 3]


def _project_grid(intr: Intrinsics, pose: Pose, n: int, image_size: float, z: float,
                  step: int = 16) -> np.ndarray:
    """Photo pixel coordinates of the plane points of an ``n x n`` rectified grid.

    The projection (homography then lens distortion) is smooth, so it is evaluated exactly
    every ``step`` pixels and interpolated linearly in between (error below 0.005 px for a
    phone lens; ``cv2.projectPoints`` on every pixel of a 2048 px grid takes seconds).

    Returns:
        float32 ``[n, n, 2]`` (u, v), pixel centres at integer coordinates.
    """
    import cv2
    k = -(-(n - 1) // step) + 1
    t = ((np.arange(k) * step + 0.5) / n - 0.5) * image_size
    x, y = np.meshgrid(t, -t)
    pts = np.stack([x, y, np.full_like(x, z)], -1).reshape(-1, 3)
    coarse = cv2.projectPoints(pts, np.array(pose.rvec), np.array(pose.tvec), intr.K,
                               intr.dist)[0].reshape(k, k, 2).astype(np.float32)
    i = np.arange(n, dtype=np.float32) / step
    mx, my = np.meshgrid(i, i)
    return cv2.remap(coarse, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def rectify_photo(photo: np.ndarray, intr: Intrinsics, pose: Pose, config: RectifyConfig
                  ) -> tuple[np.ndarray, float]:
    """Resample the photo onto the material plane: the orthographic working crop.

    Each output pixel's point on the material plane (z = -depth in the marker frame) is
    projected through the lens model into the photo and sampled bilinearly; when the photo is
    finer than the output, an ``s x s`` supersampled grid is area-averaged (s <= 4).

    Args:
        photo: float32 ``[3, H, W]`` RGB in [0, 1].
        intr, pose: camera and frame pose of this photo.
        config: size, depth, crop and resolution.

    Returns:
        ``(image, outside)``: float32 ``[3, R, R]`` and the fraction of its pixels that fall
        outside the photo (filled with 0).
    """
    import cv2
    R = config.resolution
    z = -config.depth
    # photo pixels per output pixel, measured on a coarse grid of the crop
    g = _plane_grid(9, config.image_size, z).reshape(-1, 3)
    step = config.image_size / R
    probe = np.concatenate([g, g + [step, 0, 0], g + [0, step, 0]])
    uv = cv2.projectPoints(probe, np.array(pose.rvec), np.array(pose.tvec), intr.K,
                           intr.dist)[0].reshape(3, -1, 2)
    scale = max(np.linalg.norm(uv[1] - uv[0], axis=1).max(),
                np.linalg.norm(uv[2] - uv[0], axis=1).max())
    ss = int(np.clip(np.ceil(scale - 0.05), 1, 4))            # supersampling factor
    uv = _project_grid(intr, pose, R * ss, config.image_size, z)
    h, w = photo.shape[1:]
    mx, my = uv[..., 0], uv[..., 1]
    inside = (mx >= -0.5) & (mx <= w - 0.5) & (my >= -0.5) & (my <= h - 0.5)
    out = np.empty((3, R, R), np.float32)
    for c in range(3):
        ch = cv2.remap(np.ascontiguousarray(photo[c], dtype=np.float32), mx, my,
                       cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out[c] = cv2.resize(ch, (R, R), interpolation=cv2.INTER_AREA) if ss > 1 else ch
    return out, float(1.0 - inside.mean())


def saturated_fraction(image: np.ndarray) -> float:
    """Fraction of pixels of ``[3, H, W]`` with a channel at or above ``SATURATION_LEVEL``."""
    return float(np.mean(np.max(image, axis=0) >= SATURATION_LEVEL))


# --------------------------------------------------------------------------------------------
# The whole pipeline


@dataclass(frozen=True)
class PhotoReport:
    """What happened to one raw photo."""

    file: str                        # file name in the raw folder
    status: str                      # "used" or "left_out"
    reason: str = ""                 # why it was left out
    index: int | None = None         # its view index in the capture (NN.png)
    width: int = 0                   # photo size after EXIF orientation, px
    height: int = 0
    bits: int = 8                    # 8 or 16 (16 when the values are not all n/255)
    rotated: bool = False            # turned 90 degrees clockwise to match the other photos
    markers: tuple = ()              # tag ids used
    dropped_markers: tuple = ()      # (id, why) of tags seen but not used
    reprojection_px: float | None = None       # RMS corner reprojection error, px
    max_reprojection_px: float | None = None   # largest corner reprojection error, px
    camera_pos: tuple | None = None  # capture frame, cm
    light_pos: tuple | None = None   # capture frame, cm
    distance_cm: float | None = None  # camera to the centre of the material
    blur: float | None = None        # tag-edge 10-90 % width, px of a 256 px crop
    blur_mm: float | None = None     # the same on the paper, mm
    saturated: float | None = None   # fraction of crop pixels with a clipped channel


@dataclass(frozen=True)
class CaptureReport:
    """The calibration and per-photo outcome of :func:`process_raw_photos`."""

    config: RectifyConfig
    intrinsics: Intrinsics
    calibration_rms_px: float | None      # None when the intrinsics came from a file
    focal_rel_std: float | None
    photos: tuple                         # PhotoReport per raw photo, by name
    image_size: float                     # cm, written to image_size.txt
    warnings: tuple = ()
    seconds: tuple = ()                   # (stage, wall seconds): detect, calibrate, rectify

    @property
    def used(self) -> list[PhotoReport]:
        return [p for p in self.photos if p.status == "used"]

    @property
    def left_out(self) -> list[PhotoReport]:
        return [p for p in self.photos if p.status != "used"]

    def to_dict(self) -> dict:
        cfg = asdict(self.config)
        cfg["flash_offset"] = list(cfg["flash_offset"])
        return {
            "format": "mgan-capture-report",
            "format_version": 1,
            "config": cfg,
            "image_size_cm": self.image_size,
            "camera": self.intrinsics.to_dict(),
            "calibration_rms_px": self.calibration_rms_px,
            "focal_rel_std": self.focal_rel_std,
            "photos": [jsonable(asdict(p)) for p in self.photos],
            "warnings": list(self.warnings),
            "seconds": dict(self.seconds),
        }


@dataclass
class RawCaptureResult:
    """Output of :func:`process_raw_photos`, written by :func:`write_raw_capture`.

    Attributes:
        capture: the rectified views (``images`` ``[N, 3, R, R]``) and their geometry.
        report: calibration and per-photo outcome.
        overlays: file stem (the full name when two photos share a stem) -> uint8 BGR
            ``[h, w, 3]`` detection overlay, for every photo.
        bits: bit depth of the written images (16 when any used photo is 16-bit).
    """

    capture: Capture
    report: CaptureReport
    overlays: dict = field(default_factory=dict)
    bits: int = 8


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


def process_raw_photos(files: list[Path], config: RectifyConfig,
                       intrinsics: Intrinsics | None = None,
                       progress: ProgressFn | None = None) -> RawCaptureResult:
    """Detect, calibrate, pose, rectify and check raw photos; nothing is written.

    Args:
        files: the photos, in capture order (see :func:`list_photos`).
        config: frame size, depth, output and thresholds.
        intrinsics: a known camera (``--intrinsics``); calibrated from the photos when None.
        progress: called as ``progress(stage, done, total)`` with stage ``"detect"`` or
            ``"rectify"``.

    Returns:
        :class:`RawCaptureResult`; left-out photos are in ``report.photos`` with a reason.

    Raises:
        MarkerError: no photos, an unreadable photo, no usable photo, too few photos to
            calibrate, or a frame whose reprojection is inconsistent in every photo.
    """
    import cv2
    config.validate()
    if not files:
        raise MarkerError("no photos given")
    clock = [time.perf_counter()]

    def lap() -> float:
        clock.append(time.perf_counter())
        return round(clock[-1] - clock[-2], 4)

    detector = _detector()
    photos: list[_Photo] = []
    for k, path in enumerate(files):
        img = _read_photo(path)                                        # [3, H, W]
        h, w = img.shape[1:]
        gray = _to_gray_u8(img)
        det = detect_markers(gray, detector)
        scale = min(1.0, PREVIEW_MAX_SIDE / max(h, w))
        size_px = (max(1, round(w * scale)), max(1, round(h * scale)))
        preview = np.stack([cv2.resize(img[c], size_px, interpolation=cv2.INTER_AREA)
                            for c in (2, 1, 0)], -1)                       # BGR
        preview = np.clip(preview * 255 + 0.5, 0, 255).astype(np.uint8)
        p = _Photo(path, w, h, _bits_of(img), det, preview, scale)
        if det.count:
            width_px = edge_width(gray.astype(np.float32) / 255.0, det)
            side = float(np.median(_side_px(det.corners)))
            # edge width in cm on the paper, then in pixels of a 256 px image of the crop
            width_cm = width_px / side * (config.size * MK.TAG_UNITS / MK.GRID_UNITS)
            p.blur = width_cm / config.image_size * 256.0
            p.blur_mm = width_cm * 10.0
        if det.count < config.min_markers:
            p.reason = (f"only {det.count} of 16 markers found (need {config.min_markers})"
                        if det.count else "no markers found")
        elif coverage(det.ids) < config.min_coverage:
            p.reason = (f"the {det.count} markers found span only "
                        f"{100 * coverage(det.ids):.0f}% of the frame (need "
                        f"{100 * config.min_coverage:.0f}%)")
        elif not p.blur <= config.max_blur:
            p.reason = (f"blurred: tag edges {p.blur:.1f} px wide at 256 px "
                        f"({p.blur_mm:.2f} mm; limit {config.max_blur:g} px)")
        photos.append(p)
        log.info("%s: %d markers", path.name, det.count)
        if progress:
            progress("detect", k + 1, len(files))

    # one camera: photos are brought to one orientation (the intrinsics' or the most common
    # one). A photo turned by 90 degrees (phone held the other way) is turned back when the
    # lens model is symmetric under that turn (principal point at the centre, square pixels,
    # no tangential terms), as the direction of the turn is unknown after EXIF orientation.
    t_detect = lap()
    candidates = [p for p in photos if not p.reason]
    if intrinsics is not None:
        ref = (intrinsics.width, intrinsics.height)
        can_turn = _turn_invariant(intrinsics)
    else:
        sizes = [(p.width, p.height) for p in candidates] or [(photos[0].width,
                                                               photos[0].height)]
        canon = [tuple(sorted(s)) for s in sizes]
        common = max(set(canon), key=canon.count)
        landscape = sum(1 for s in sizes if tuple(sorted(s)) == common and s[0] >= s[1])
        ref = (common[1], common[0]) if 2 * landscape >= canon.count(common) else common
        can_turn = config.lens_model == "simple"
    ref_aspect = ref[0] / ref[1]
    for p in candidates:
        same = (abs(p.width / p.height / ref_aspect - 1) < 0.005 if intrinsics is not None
                else (p.width, p.height) == ref)
        turned = (abs(p.height / p.width / ref_aspect - 1) < 0.005 if intrinsics is not None
                  else (p.height, p.width) == ref)
        if same:
            continue
        if turned and can_turn:
            p.rotated = True
            p.det = Detection(p.det.ids, _rot_points_cw(p.det.corners, p.height),
                              p.det.corner_shift, p.det.dropped)
            p.width, p.height = p.height, p.width
        else:
            p.reason = (f"size {p.width}x{p.height} does not match the camera "
                        f"({ref[0]}x{ref[1]}{', intrinsics file' if intrinsics else ''}); "
                        f"one camera at one zoom is handled at a time")
    candidates = [p for p in photos if not p.reason]
    if not candidates:
        _no_usable(photos)

    warnings: list[str] = []
    calib = None
    if intrinsics is None:
        if len(candidates) < config.min_calibration_photos:
            raise MarkerError(f"only {len(candidates)} photo(s) with enough markers; "
                              f"calibration needs {config.min_calibration_photos} (or give the "
                              f"camera intrinsics)")
        calib_set = list(candidates)
        while True:
            calib = calibrate([p.det for p in calib_set], ref[0], ref[1], config.size,
                              config.lens_model)
            errs = np.array(calib.per_photo_px)
            if np.all(errs <= config.max_reprojection_px) or np.all(
                    errs > config.max_reprojection_px) \
                    or len(calib_set) <= config.min_calibration_photos:
                break
            worst = int(np.argmax(errs))
            log.info("%s: reprojection %.2f px, calibrating again without it",
                     calib_set[worst].path.name, errs[worst])
            calib_set.pop(worst)
        for p in candidates:
            p.intr = calib.intrinsics
    else:
        for p in candidates:
            p.intr = intrinsics.for_size(p.width, p.height)
    for p in candidates:
        pose = estimate_pose(p.det, p.intr, config.size)
        c = camera_position(pose, 0.0)
        if c[2] <= 0:
            p.reason = "the camera comes out below the frame (a mirrored print or photo?)"
        elif pose.rms_px > config.max_reprojection_px:
            p.reason = (f"reprojection error {pose.rms_px:.2f} px > "
                        f"{config.max_reprojection_px:g} px (the frame moved or bent, or "
                        f"misdetected tags)")
        p.pose = pose
    kept = [p for p in candidates if not p.reason]
    if not kept:
        errs = ", ".join(f"{p.path.name} {p.pose.rms_px:.1f} px" for p in candidates)
        raise MarkerError(f"the marker corners do not fit the 16-tag frame layout in any "
                          f"photo (reprojection {errs}): not an mgan-capture / tag36h11_print "
                          f"frame, or tags moved")
    intr = kept[0].intr
    if calib is not None:
        f = intr.K[0, 0]
        fov = math.degrees(2 * math.atan(max(intr.width, intr.height) / (2 * f)))
        if not calib.focal_rel_std <= 0.01:
            warnings.append(f"focal length uncertain by {100 * calib.focal_rel_std:.1f}% "
                            f"(camera distances as much): tilt the phone more between photos, "
                            f"use more photos, or pass --intrinsics")
        if not 20 <= fov <= 130:
            warnings.append(f"calibrated field of view {fov:.0f} degrees is unusual for a "
                            f"phone camera: check the photos or pass --intrinsics")

    t_calibrate = lap()
    for k, p in enumerate(kept):
        img = _read_photo(p.path)                                          # [3, H, W]
        if p.rotated:
            img = np.ascontiguousarray(np.rot90(img, k=-1, axes=(1, 2)))
        rect, outside = rectify_photo(img, p.intr, p.pose, config)
        p.saturated = saturated_fraction(rect)
        if outside > 0:
            p.reason = (f"{100 * outside:.1f}% of the crop lies outside the photo")
        elif p.saturated > config.max_saturated:
            p.reason = (f"over-exposed: {100 * p.saturated:.1f}% of the crop is clipped "
                        f"(saturated flash; limit {100 * config.max_saturated:.0f}%)")
        else:
            p.image = rect
            if p.saturated > min(config.warn_saturated, config.max_saturated):
                # a clipped highlight is data: the image model clamps at 1 as the camera does,
                # and near-normal views of glossy samples carry the specular lobe
                warnings.append(f"{p.path.name}: {100 * p.saturated:.1f}% of the crop is "
                                f"clipped (kept: the fit models the clipping; leave it out "
                                f"with --max-saturated {p.saturated * 0.99:.3g} if the "
                                f"highlight looks blown out)")
        if progress:
            progress("rectify", k + 1, len(kept))
    used = [p for p in kept if not p.reason]
    if not used:
        _no_usable(photos)
    t_rectify = lap()

    offset = np.asarray(config.flash_offset, np.float64)
    cams, lights, reports = [], [], []
    idx = 0
    for p in photos:
        common = dict(file=p.path.name, width=p.width, height=p.height, bits=p.bits,
                      rotated=p.rotated, markers=tuple(int(i) for i in p.det.ids),
                      dropped_markers=tuple(p.det.dropped),
                      blur=_num(p.blur), blur_mm=_num(p.blur_mm), saturated=p.saturated)
        if p.pose is not None:
            cam = camera_position(p.pose, config.depth)
            light = light_position(p.pose, _offset_to_cv(offset, p.rotated), config.depth)
            common.update(reprojection_px=p.pose.rms_px, max_reprojection_px=p.pose.max_px,
                          camera_pos=tuple(map(float, cam)), light_pos=tuple(map(float, light)),
                          distance_cm=float(np.linalg.norm(cam)))
        if p.reason:
            reports.append(PhotoReport(status="left_out", reason=p.reason, **common))
            log.info("%s left out: %s", p.path.name, p.reason)
        else:
            reports.append(PhotoReport(status="used", index=idx, **common))
            cams.append(cam)
            lights.append(light)
            idx += 1
    dist = np.median([r.distance_cm for r in reports if r.status == "used"])
    lo, hi = PLAUSIBLE_DISTANCE_CM
    if not lo <= dist <= hi:
        warnings.append(f"median camera distance {dist:.1f} cm is outside {lo:g}-{hi:g} cm, "
                        f"implausible for a phone flash capture: is --size ({config.size:g}) "
                        f"the frame side in cm?")
    if config.crop > MK.INNER_EDGE:
        warnings.append(f"--crop {config.crop:g} reaches into the tags (inner edge at "
                        f"{MK.INNER_EDGE:.3f})")
    for w_ in warnings:
        log.warning("%s", w_)

    capture = Capture(np.stack([p.image for p in used]), np.array(cams), np.array(lights),
                      np.full(3, config.light_power), config.image_size,
                      [f"{i:02d}" for i in range(len(used))], str(files[0].parent))
    report = CaptureReport(config, intr, calib.rms_px if calib else None,
                           calib.focal_rel_std if calib else None, tuple(reports),
                           config.image_size, tuple(warnings),
                           (("detect", t_detect), ("calibrate", t_calibrate),
                            ("rectify", t_rectify)))
    stems = [p.path.stem for p in photos]
    overlays = {(p.path.stem if stems.count(p.path.stem) == 1 else p.path.name):
                _overlay(p, r, config) for p, r in zip(photos, reports)}
    bits = 16 if any(p.bits == 16 for p in used) else 8
    return RawCaptureResult(capture, report, overlays, bits)


def _num(v):
    return None if v is None or not math.isfinite(v) else float(v)


def _no_usable(photos: list[_Photo]):
    reasons = "; ".join(f"{p.path.name}: {p.reason}" for p in photos[:6])
    more = f"; ... ({len(photos) - 6} more)" if len(photos) > 6 else ""
    raise MarkerError(f"no usable photo among {len(photos)}: {reasons}{more}")


# --------------------------------------------------------------------------------------------
# Overlays, montage, writing


def _overlay(p: _Photo, r: PhotoReport, config: RectifyConfig) -> np.ndarray:
    """Detected corners and ids (green), reprojected frame (red) and crop (blue), status."""
    import cv2
    img = p.gray_preview.copy()
    s = p.preview_scale
    corners = p.det.corners
    if p.rotated:                                   # drawn on the photo as stored
        c = np.empty_like(corners)
        c[..., 0] = corners[..., 1]
        c[..., 1] = p.width - 1 - corners[..., 0]
        corners = c
    thick = max(1, round(img.shape[1] / 800))
    for k, quad in zip(p.det.ids, corners):
        q = np.round((quad + 0.5) * s - 0.5).astype(np.int32)
        cv2.polylines(img, [q], True, (0, 200, 0), thick, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in q[0]), 2 * thick + 1, (0, 255, 0), -1)
        cv2.putText(img, str(int(k)), tuple(int(v) for v in q.mean(0)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5 * thick, (0, 200, 0), thick, cv2.LINE_AA)
    if p.pose is not None:
        def project(pts):
            uv = cv2.projectPoints(pts.reshape(-1, 3), np.array(p.pose.rvec),
                                   np.array(p.pose.tvec), p.intr.K,
                                   p.intr.dist)[0].reshape(-1, 2)
            if p.rotated:
                uv = np.stack([uv[:, 1], p.width - 1 - uv[:, 0]], 1)
            return np.round((uv + 0.5) * s - 0.5).astype(np.int32)
        for quad in MK.marker_corners_3d(config.size):
            cv2.polylines(img, [project(quad)], True, (0, 0, 255), thick, cv2.LINE_AA)
        h = config.image_size / 2
        edge = np.linspace(-h, h, 17)
        ring = np.concatenate([np.stack([edge, np.full(17, h)], 1),
                               np.stack([np.full(17, h), -edge], 1),
                               np.stack([-edge, np.full(17, -h)], 1),
                               np.stack([np.full(17, -h), edge], 1)])
        ring = np.concatenate([ring, np.full((len(ring), 1), -config.depth)], 1)
        cv2.polylines(img, [project(ring)], True, (255, 80, 0), thick, cv2.LINE_AA)
    status = f"used as {r.index:02d}" if r.status == "used" else "LEFT OUT"
    lines = [f"{r.file}: {status}, {len(r.markers)} markers"
             + (f", reprojection {r.reprojection_px:.2f} px" if r.reprojection_px is not None
                else "")]
    if r.reason:
        lines.append(r.reason)
    fs = 0.6 * thick
    y = 0
    for text in lines:
        (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, fs, thick)
        cv2.rectangle(img, (0, y), (tw + 12 * thick, y + th + base + 8 * thick), (0, 0, 0), -1)
        y += th + 4 * thick
        color = (80, 80, 255) if r.status != "used" else (255, 255, 255)
        cv2.putText(img, text, (6 * thick, y), cv2.FONT_HERSHEY_SIMPLEX, fs, color, thick,
                    cv2.LINE_AA)
        y += base + 4 * thick
    return img


def montage(images: np.ndarray, names: list[str], tile: int = 256) -> np.ndarray:
    """A labelled grid of the rectified views.

    Args:
        images: float32 ``[N, 3, R, R]``.
        names: a label per view.
        tile: side of each tile, px.

    Returns:
        float32 ``[3, rows * tile, cols * tile]``.
    """
    import cv2
    n = len(images)
    cols = int(math.ceil(math.sqrt(n)))
    rows = int(math.ceil(n / cols))
    out = np.zeros((rows * tile, cols * tile, 3), np.uint8)
    for k, (img, name) in enumerate(zip(images, names)):
        t = np.clip(resize(img, (tile, tile)).transpose(1, 2, 0) * 255 + 0.5, 0, 255)
        t = np.ascontiguousarray(t.astype(np.uint8))
        (tw, th), base = cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        cv2.rectangle(t, (0, 0), (tw + 8, th + base + 8), (0, 0, 0), -1)
        cv2.putText(t, name, (4, th + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
        r, c = divmod(k, cols)
        out[r * tile:(r + 1) * tile, c * tile:(c + 1) * tile] = t
    return np.transpose(out, (2, 0, 1)).astype(np.float32) / 255.0


def write_raw_capture(out_dir: str | os.PathLike, result: RawCaptureResult) -> Path:
    """Write the capture folder (txt format), ``montage.png``, ``overlays/`` and the report.

    Every file is written atomically; ``capture_report.json`` comes last.

    Returns:
        the folder.
    """
    import cv2
    out = Path(out_dir)
    cap = result.capture
    save_capture(out, cap, bits=result.bits)
    labels = [f"{r.index:02d} {Path(r.file).stem}" for r in result.report.used]
    write_image(out / "montage.png", montage(cap.images, labels))
    for stem, img in result.overlays.items():
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        if ok:
            atomic_write_bytes(out / "overlays" / f"{stem}.jpg", buf.tobytes())
    write_json(out / "capture_report.json", jsonable(result.report.to_dict()))
    return out


# --------------------------------------------------------------------------------------------
# Synthetic raw photos (tests and benchmarks)


def look_at(camera: np.ndarray, target=(0.0, 0.0, 0.0), roll_deg: float = 0.0) -> Pose:
    """The pose of a camera at ``camera`` (marker frame, cm) looking at ``target``.

    The photo's up direction is the frame's +y (tags 0-4 at the top) turned by ``roll_deg``.

    Returns:
        :class:`Pose` with zero errors.
    """
    import cv2
    c = np.asarray(camera, np.float64)
    fwd = np.asarray(target, np.float64) - c
    fwd /= np.linalg.norm(fwd)
    up = np.array([-math.sin(math.radians(roll_deg)), math.cos(math.radians(roll_deg)), 0.0])
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])                # rows: camera x, y, z in the frame
    t = -R @ c
    return Pose(tuple(map(float, cv2.Rodrigues(R)[0].ravel())), tuple(map(float, t)), 0.0, 0.0)


def simulate_photo(intr: Intrinsics, pose: Pose, size: float, depth: float,
                   material: np.ndarray, material_extent: float, opening: float | None = None,
                   light_power: float = DEFAULT_LIGHT_POWER, supersample: int = 2,
                   paper_albedo: float = 0.8, ink_albedo: float = 0.03) -> np.ndarray:
    """A raw flash photo of the printed frame and a material, through a distorted pinhole.

    The frame is printed paper at z = 0 (marker frame); the material is seen through a square
    opening of side ``opening`` cm centred in it, on the plane z = -depth. ``material`` is the
    material's gamma-encoded appearance over ``material_extent`` cm as rendered (for instance
    by :func:`mgan_runtime.render.render_flash`) for the flash at this camera's centre in the
    capture frame, which makes the warp exact for a collocated flash. The paper is Lambertian,
    lit by the same point flash (``light_power``, 1/d^2). Each photo pixel averages
    ``supersample^2`` rays.

    Args:
        intr, pose: the camera and the frame's pose.
        size, depth: the frame side and the material's depth below the paper, cm.
        material: float32 ``[3, M, M]`` gamma image of the material plane.
        material_extent: its side, cm (centred on the frame).
        opening: side of the window showing the material, cm (default 0.75 * size).

    Returns:
        float32 ``[3, H, W]`` in [0, 1], H, W = ``intr.height``, ``intr.width``.
    """
    import cv2
    opening = 0.75 * size if opening is None else opening
    W, H, ss = intr.width, intr.height, int(supersample)
    shape = (H * ss, W * ss)
    # the ray geometry is smooth: trace it exactly every g fine pixels, interpolate between
    g = 4
    cw, ch = -(-shape[1] // g), -(-shape[0] // g)
    u = ((np.arange(cw) + 0.5) * g - 0.5 + 0.5) / ss - 0.5      # fine pixel centre -> photo px
    v = ((np.arange(ch) + 0.5) * g - 0.5 + 0.5) / ss - 0.5
    uu, vv = np.meshgrid(u, v)
    pix = np.stack([uu, vv], -1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    xn = cv2.undistortPoints(pix, intr.K, intr.dist, criteria=crit).reshape(-1, 2)
    R, t = pose.R, pose.t
    c = -R.T @ t
    d = np.concatenate([xn, np.ones((len(xn), 1))], 1) @ R          # R^T [x, y, 1]
    s0 = -c[2] / d[:, 2:3]
    s1 = (-depth - c[2]) / d[:, 2:3]
    p0 = c + s0 * d                                                  # on the paper
    p1 = c + s1 * d                                                  # on the material
    r0 = p0 - c
    shade = light_power / math.pi * np.abs(r0[:, 2]) / np.linalg.norm(r0, axis=1) ** 3
    shade[s0[:, 0] <= 0] = 0.0
    coarse = np.stack([p0[:, 0], p0[:, 1], p1[:, 0], p1[:, 1], shade], 1)
    coarse = coarse.reshape(ch, cw, 5).astype(np.float32)
    fine = [cv2.resize(np.ascontiguousarray(coarse[..., k]), (cw * g, ch * g),
                       interpolation=cv2.INTER_LINEAR)[:shape[0], :shape[1]] for k in range(5)]
    x0, y0, x1, y1, shade = fine
    half = opening / 2
    seen = (np.abs(x1) < half) & (np.abs(y1) < half)
    if depth >= 0:
        seen &= (np.abs(x0) < half) & (np.abs(y0) < half)

    # canvas finer than the rays, with tag edges on whole pixels (px_per_cm * size / 18 whole)
    ppc = float(np.clip(2.0 * ss * intr.K[0, 0] / max(abs(t[2]), 1e-6), 20.0, 300.0))
    unit = size / MK.GRID_UNITS
    ppc = math.ceil(ppc * unit) / unit
    canvas = MK.draw_frame(size, ppc, margin_cm=0.3 * size, crop=0.0)
    n = canvas.shape[0]
    albedo = ink_albedo + (paper_albedo - ink_albedo) * canvas.astype(np.float32) / 255.0
    paper = cv2.remap(albedo, x0 * ppc + (n / 2 - 0.5), -y0 * ppc + (n / 2 - 0.5),
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.3)
    paper = np.clip(paper * shade, 1e-6, 1.0) ** (1 / M.GAMMA)

    m = material.shape[-1]
    mat = np.ascontiguousarray(np.transpose(material, (1, 2, 0)), dtype=np.float32)
    k = m / material_extent
    out = cv2.remap(mat, x1 * k + (m / 2 - 0.5), -y1 * k + (m / 2 - 0.5), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    for ch_ in range(3):
        out[..., ch_] = np.where(seen, out[..., ch_], paper)
    if ss > 1:
        out = cv2.resize(out, (W, H), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(np.transpose(np.clip(out, 0, 1), (2, 0, 1)))
