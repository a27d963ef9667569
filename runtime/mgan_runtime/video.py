"""Writing frame sequences: MP4 through OpenCV, else an animated GIF, else PNG frames."""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np

from .fileio import atomic_output, to_uint, write_image

log = logging.getLogger(__name__)


class _Unsupported(Exception):
    """This OpenCV build cannot write the requested container."""


VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".gif")


def _bgr(f: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.transpose(to_uint(f, 8), (1, 2, 0))[:, :, ::-1])


def _frame_source(frames) -> Callable[[], Iterator[np.ndarray]]:
    """A function that yields ``[3, H, W]`` frames each time it is called (to write them once
    more in the PNG fallback): an array is wrapped, a callable is used as it is."""
    if callable(frames):
        return frames
    arr = np.asarray(frames, np.float32)
    if arr.ndim != 4 or arr.shape[1] != 3 or len(arr) == 0:
        raise ValueError(f"write_video: expected frames [T, 3, H, W], found {list(arr.shape)}")
    return lambda: iter(arr)


def _checked(frames: Iterable[np.ndarray]) -> Iterator[np.ndarray]:
    shape = None
    for f in frames:
        f = np.asarray(f, np.float32)
        if f.ndim != 3 or f.shape[0] != 3 or (shape is not None and f.shape != shape):
            raise ValueError(f"write_video: expected frames [3, H, W] of one size, found "
                             f"{list(f.shape)}")
        shape = f.shape
        yield f


def write_video(path: str | os.PathLike, frames, fps: float = 24.0) -> Path:
    """Write float frames in [0, 1] as a video, one frame in memory at a time.

    ``frames`` is an array ``[T, 3, H, W]``, or a function that returns an iterator of
    ``[3, H, W]`` frames (called again when the PNG fallback below needs them once more), so
    that long videos are streamed. ``.mp4`` / ``.avi`` go through OpenCV's video writer (mp4v /
    MJPG); ``.gif`` through OpenCV's animation writer. When the requested format cannot be
    written here, the frames go to ``<path stem>_frames/NNNN.png`` instead and that folder is
    returned (and logged).

    Returns:
        the file or folder written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    source = _frame_source(frames)
    ext = path.suffix.lower()
    if ext in (".mp4", ".avi", ".mov"):
        fourcc = "MJPG" if ext == ".avi" else "mp4v"
        try:
            with atomic_output(path, ext) as tmp:
                writer, n = None, 0
                try:
                    for f in _checked(source()):
                        if writer is None:
                            h, w = f.shape[1:]
                            writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*fourcc),
                                                     float(fps), (w, h))
                            if not writer.isOpened():
                                raise _Unsupported
                        writer.write(_bgr(f))
                        n += 1
                finally:
                    if writer is not None:
                        writer.release()
                if n == 0:
                    raise ValueError("write_video: no frames")
                if os.path.getsize(tmp) == 0:
                    raise _Unsupported
            return path
        except _Unsupported:
            log.warning("%s: OpenCV cannot write %s video here; writing PNG frames instead",
                        path, ext)
    elif ext == ".gif" and hasattr(cv2, "imwriteanimation") and hasattr(cv2, "Animation"):
        bgr = [_bgr(f) for f in _checked(source())]   # the animation writer takes them all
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
    for i, f in enumerate(_checked(source())):
        write_image(folder / f"{i:04d}.png", f)
    return folder
