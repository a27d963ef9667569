"""Writing frame sequences: MP4 through OpenCV, else an animated GIF, else PNG frames."""

from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path

import numpy as np

from .fileio import FILE_MODE, _cv2, to_uint, write_image

log = logging.getLogger(__name__)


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
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=ext)
        os.close(fd)
        writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*fourcc), float(fps), (w, h))
        if writer.isOpened():
            for f in bgr:
                writer.write(f)
            writer.release()
            if os.path.getsize(tmp) > 0:
                os.chmod(tmp, FILE_MODE)
                os.replace(tmp, path)
                return path
        else:
            writer.release()
        os.unlink(tmp)
        log.warning("%s: OpenCV cannot write %s video here; writing PNG frames instead", path,
                    ext)
    elif ext == ".gif" and hasattr(cv2, "imwriteanimation") and hasattr(cv2, "Animation"):
        anim = cv2.Animation()
        anim.frames = bgr
        anim.durations = [int(round(1000 / fps))] * len(bgr)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=ext)
        os.close(fd)
        try:
            if cv2.imwriteanimation(tmp, anim):
                os.chmod(tmp, FILE_MODE)
                os.replace(tmp, path)
                return path
        except cv2.error as e:
            log.warning("%s: GIF writer failed (%s); writing PNG frames instead", path, e)
        if os.path.exists(tmp):
            os.unlink(tmp)
    folder = path.with_name(path.stem + "_frames")
    for i, f in enumerate(frames):
        write_image(folder / f"{i:04d}.png", f)
    return folder
