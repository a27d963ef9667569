"""Writing frame sequences: MP4 through OpenCV, else an animated GIF, else PNG frames."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from .fileio import _cv2, atomic_output, to_uint, write_image

log = logging.getLogger(__name__)


class _Unsupported(Exception):
    """This OpenCV build cannot write the requested container."""


def _bgr_frames(frames: np.ndarray) -> list[np.ndarray]:
    return [np.ascontiguousarray(np.transpose(to_uint(f, 8), (1, 2, 0))[:, :, ::-1])
            for f in frames]


def write_video(path: str | os.PathLike, frames: np.ndarray, fps: float = 24.0) -> Path:
    """Write float frames ``[T, 3, H, W]`` in [0, 1] as a video.

    ``.mp4`` / ``.avi`` go through OpenCV's video writer (mp4v / MJPG); ``.gif`` through
    OpenCV's animation writer. When the requested format cannot be written here, the frames go
    to ``<path stem>_frames/NNNN.png`` instead and that folder is returned (and logged).

    Returns:
        the file or folder written.
    """
    cv2 = _cv2()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = np.asarray(frames, np.float32)
    if frames.ndim != 4 or frames.shape[1] != 3 or len(frames) == 0:
        raise ValueError(f"write_video: expected frames [T, 3, H, W], found {list(frames.shape)}")
    h, w = frames.shape[2:]
    ext = path.suffix.lower()
    bgr = _bgr_frames(frames)
    if ext in (".mp4", ".avi", ".mov"):
        fourcc = "MJPG" if ext == ".avi" else "mp4v"
        try:
            with atomic_output(path, ext) as tmp:
                writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*fourcc), float(fps),
                                         (w, h))
                try:
                    if not writer.isOpened():
                        raise _Unsupported
                    for f in bgr:
                        writer.write(f)
                finally:
                    writer.release()
                if os.path.getsize(tmp) == 0:
                    raise _Unsupported
            return path
        except _Unsupported:
            log.warning("%s: OpenCV cannot write %s video here; writing PNG frames instead",
                        path, ext)
    elif ext == ".gif" and hasattr(cv2, "imwriteanimation") and hasattr(cv2, "Animation"):
        anim = cv2.Animation()
        anim.frames = bgr
        anim.durations = [int(round(1000 / fps))] * len(bgr)
        try:
            with atomic_output(path, ext) as tmp:
                if not cv2.imwriteanimation(tmp, anim):
                    raise _Unsupported
            return path
        except (_Unsupported, cv2.error) as e:
            log.warning("%s: GIF writer failed (%s); writing PNG frames instead", path, e)
    folder = path.with_name(path.stem + "_frames")
    for i, f in enumerate(frames):
        write_image(folder / f"{i:04d}.png", f)
    return folder
