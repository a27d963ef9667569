"""Camera calibration from the marker corners, and each photo's pose, camera and flash position."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from .. import markers
from ..errors import MarkerError
from .config import Intrinsics, matrix_tuple
from .detect import Detection

log = logging.getLogger(__name__)


def _object_points(size: float, ids: np.ndarray) -> np.ndarray:
    return markers.marker_corners_3d(size)[ids].reshape(-1, 3).astype(np.float32)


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
    intr = Intrinsics(matrix_tuple(K), tuple(float(v) for v in np.ravel(dist)), width, height)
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
        return cv2.Rodrigues(np.array(self.rvec, np.float64))[0]

    @property
    def t(self) -> np.ndarray:
        return np.array(self.tvec, np.float64)


def estimate_pose(det: Detection, intr: Intrinsics, size: float) -> Pose:
    """Pose of the frame from its matched tag corners (IPPE, then Levenberg-Marquardt)."""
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
