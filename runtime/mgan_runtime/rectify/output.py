"""Writing a raw capture: the capture folder, overlays, montage and report."""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np

from .. import markers
from ..capture import save_capture
from ..fileio import (
    atomic_write_bytes,
    jsonable,
    resize,
    write_image,
    write_json,
)
from .config import RectifyConfig
from .photos import Photo
from .report import PhotoReport, RawCaptureResult


def overlay(p: Photo, r: PhotoReport, config: RectifyConfig) -> np.ndarray:
    """Detected corners and ids (green), reprojected frame (red) and crop (blue), status."""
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
        for quad in markers.marker_corners_3d(config.size):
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
