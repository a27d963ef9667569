"""Finding the AprilTag markers of the printed frame in a photo, and how sharp their edges are."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from .. import markers

log = logging.getLogger(__name__)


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


def make_detector():
    """A ``cv2.aruco.ArucoDetector`` of the frame's dictionary with sub-pixel corner refinement
    (one serves all the photos of a capture)."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(markers.aruco_dictionary(), params)


def detect_markers(gray: np.ndarray, detector=None) -> Detection:
    """Detect the frame's tags and match their corners to the frame by tag id.

    Args:
        gray: uint8 ``[H, W]`` photo.
        detector: a reusable ``cv2.aruco.ArucoDetector`` (made when ``None``).

    Returns:
        :class:`Detection`; ids outside 0-15, duplicated ids and tags far from the position
        the others predict are dropped (listed in ``dropped``).
    """
    detector = detector or make_detector()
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
        if k >= markers.NUM_TAGS or k < 0:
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
        world = markers.marker_corners_3d(markers.GRID_UNITS)[ids][:, :, :2]          # [M, 4, 2]
        H, _ = cv2.findHomography(world.mean(1), pts.mean(1), cv2.RANSAC,
                                  0.3 * side_px(pts).mean())
        if H is not None:
            pred = cv2.perspectiveTransform(world.reshape(-1, 1, 2), H).reshape(-1, 4, 2)
            errs = [np.linalg.norm(np.roll(pts, -s, axis=1) - pred, axis=2).mean()
                    for s in range(4)]
            shift = int(np.argmin(errs))
            pts = np.roll(pts, -shift, axis=1)
            err = np.linalg.norm(pts - pred, axis=2).max(1)
            good = err < 0.3 * side_px(pts)
            for k in ids[~good]:
                dropped.append((int(k), "not where the frame layout puts it"))
            ids, pts = ids[good], pts[good]
            if shift:
                log.debug("tag corners rotated by %d places to match the frame", shift)
    return Detection(ids, pts, shift, tuple(dropped))


def side_px(pts: np.ndarray) -> np.ndarray:
    """Mean side length of each quadrilateral ``[M, 4, 2]`` -> ``[M]`` px."""
    return np.linalg.norm(pts - np.roll(pts, 1, axis=1), axis=2).mean(1)


def coverage(ids: np.ndarray) -> float:
    """Area of the convex hull of the tags' frame corners over the frame square's area."""
    if len(ids) == 0:
        return 0.0
    pts = markers.marker_corners_3d(1.0)[np.asarray(ids)][:, :, :2].reshape(-1, 2)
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
    if det.count == 0:
        return float("nan")
    widths = []
    along = np.linspace(0.2, 0.8, 5)
    for quad in det.corners:
        cell = side_px(quad[None])[0] / markers.TAG_CELLS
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
