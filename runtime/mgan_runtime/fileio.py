"""Image and file IO shared by the runtime: atomic writes, 8/16-bit PNG, EXR, JSON.

Images in memory are float32 ``[C, H, W]`` (RGB order, values in [0, 1] unless said otherwise);
OpenCV's BGR, HWC and integer conventions stay inside this module.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import struct
import tempfile
import zlib
from pathlib import Path

import cv2
import numpy as np
import OpenEXR

from .errors import MganError

FILE_MODE = 0o644  # mkstemp creates 0600 files; outputs are meant to be shared
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp", ".exr")


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, suffix: str = ".tmp"):
    """Yield a temporary path beside ``path``; on success it is renamed to ``path`` (0644),
    on any error it is removed, so ``path`` is never half-written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        f.write(data)


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj) -> None:
    write_text(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def jsonable(obj):
    """``obj`` with numpy scalars as Python numbers, NaN and infinities as None, paths as
    strings, tuples as lists and dict keys as strings: what :func:`write_json` accepts."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(float(obj)) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def read_json(path: str | os.PathLike, error=MganError) -> dict:
    """Read a JSON file; NaN/Infinity and syntax errors raise ``error`` naming the file."""
    path = Path(path)

    def no_constants(name):
        raise ValueError(f"{name} is not a number")

    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise error(f"{path}: cannot read ({e.strerror or e})") from None
    try:
        return json.loads(text, parse_constant=no_constants)
    except ValueError as e:
        raise error(f"{path}: not valid JSON ({e})") from None


def to_uint(img: np.ndarray, bits: int) -> np.ndarray:
    """[0, 1] floats -> rounded uint8 / uint16 (the official code truncated; we round)."""
    scale = 255.0 if bits == 8 else 65535.0
    dtype = np.uint8 if bits == 8 else np.uint16
    return np.round(np.clip(img, 0.0, 1.0) * scale).astype(dtype)


def encode_image(img: np.ndarray, ext: str = ".png", bits: int = 8) -> bytes:
    """Encode a float image ``[C, H, W]`` (C = 1 or 3, RGB) into file bytes.

    PNG/JPEG take values in [0, 1] quantized to ``bits`` (8 or 16, PNG only). EXR files
    (float32, stored as they are) are written by :func:`write_image`.
    """
    img = np.asarray(img, np.float32)
    if img.ndim == 2:
        img = img[None]
    if img.ndim != 3 or img.shape[0] not in (1, 3):
        raise MganError(f"encode_image: expected [1 or 3, H, W], found {list(img.shape)}")
    hwc = np.transpose(img, (1, 2, 0))
    if hwc.shape[2] == 3:
        hwc = hwc[:, :, ::-1]
    hwc = np.ascontiguousarray(hwc)
    if ext == ".exr":
        raise MganError("encode_image: EXR is written by write_image (through OpenEXR)")
    else:
        if bits not in (8, 16) or (bits == 16 and ext != ".png"):
            raise MganError(f"encode_image: {bits}-bit {ext} is not supported (8, or 16 for PNG)")
        ok, buf = cv2.imencode(ext, to_uint(hwc, bits))
    if not ok:
        raise MganError(f"encode_image: OpenCV could not encode a {ext} image")
    return buf.tobytes()


def write_image(path: str | os.PathLike, img: np.ndarray, bits: int = 8) -> None:
    """Write a float image ``[C, H, W]`` atomically; the format follows the extension."""
    path = Path(path)
    if path.suffix.lower() == ".exr":
        _write_exr(path, img)
    else:
        atomic_write_bytes(path, encode_image(img, path.suffix.lower(), bits))


def _write_exr(path: Path, img: np.ndarray) -> None:
    # OpenCV's wheels (5.x) are built without OpenEXR: use the ASWF OpenEXR bindings.
    img = np.asarray(img, np.float32)
    img = img[None] if img.ndim == 2 else img
    data = {"Y": np.ascontiguousarray(img[0])} if img.shape[0] == 1 else \
        {"RGB": np.ascontiguousarray(np.transpose(img, (1, 2, 0)))}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_output(path, ".exr") as tmp, OpenEXR.File(header, data) as f:
        f.write(tmp)


def _read_exr(path: Path, error) -> np.ndarray:
    try:
        with OpenEXR.File(str(path)) as f:
            ch = {k: np.asarray(v.pixels, np.float32) for k, v in f.channels().items()}
    except Exception as e:  # the bindings raise plain RuntimeError/OSError on bad files
        raise error(f"{path}: not a readable EXR image ({e})") from None
    if "RGB" in ch or "RGBA" in ch:
        hwc = ch.get("RGB", ch.get("RGBA"))[..., :3]
        return np.ascontiguousarray(np.transpose(hwc, (2, 0, 1)))
    if all(k in ch for k in "RGB"):
        return np.stack([ch["R"], ch["G"], ch["B"]])
    if "Y" in ch:
        return ch["Y"][None]
    if len(ch) == 1:
        return next(iter(ch.values()))[None]
    raise error(f"{path}: EXR channels {sorted(ch)} are not RGB or Y")


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_problem(data: bytes) -> str | None:
    """What is wrong with a PNG file's chunk structure (lengths, CRCs, IHDR first, IEND last),
    or ``None`` when it is sound. Checked before decoding so that a damaged file gives one
    line, without libpng's own messages on stderr."""
    if data[:8] != PNG_SIGNATURE:
        return "no PNG signature"
    pos, first = 8, True
    while True:
        if pos + 8 > len(data):
            return "truncated (no IEND chunk)"
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        end = pos + 12 + length
        if end > len(data):
            return f"truncated inside a {kind.decode('latin-1')!r} chunk"
        if first and kind != b"IHDR":
            return "the first chunk is not IHDR"
        crc = struct.unpack(">I", data[end - 4:end])[0]
        if zlib.crc32(data[pos + 4:end - 4]) & 0xFFFFFFFF != crc:
            return f"CRC error in a {kind.decode('latin-1')!r} chunk"
        if kind == b"IEND":
            return None
        pos, first = end, False


def read_image(path: str | os.PathLike, error=MganError, channels: int | None = 3) -> np.ndarray:
    """Read an image file as float32 ``[C, H, W]`` RGB.

    8-bit files are divided by 255, 16-bit by 65535, EXR is returned as stored. EXIF
    orientation is honoured (OpenCV's default). ``channels=3`` converts grey to RGB and drops
    alpha; ``channels=1`` returns the first channel of grey images or the mean of colour ones;
    ``None`` keeps what the file has (alpha dropped).

    Raises:
        ``error`` (a :class:`MganError` subclass) naming the file when it is missing or
        unreadable.
    """
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: file not found")
    if path.suffix.lower() == ".exr":
        chw = _read_exr(path, error)
        if channels == 3 and chw.shape[0] == 1:
            chw = np.repeat(chw, 3, axis=0)
        elif channels == 1 and chw.shape[0] == 3:
            chw = chw.mean(axis=0, keepdims=True)
        return chw
    buf = np.fromfile(str(path), dtype=np.uint8)
    if buf[:8].tobytes() == PNG_SIGNATURE:
        problem = png_problem(buf.tobytes())
        if problem:   # refused here: libpng would print its own message on stderr first
            raise error(f"{path}: not a readable image (corrupt PNG: {problem})")
    # ANYDEPTH keeps 16-bit and float data; ANYCOLOR keeps grey as grey; without
    # IMREAD_UNCHANGED OpenCV applies the EXIF orientation (and drops alpha).
    flags = cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR
    img = cv2.imdecode(buf, flags) if buf.size else None
    if img is None:
        raise error(f"{path}: not a readable image")
    if img.dtype == np.uint8:
        f = img.astype(np.float32) / 255.0
    elif img.dtype == np.uint16:
        f = img.astype(np.float32) / 65535.0
    elif np.issubdtype(img.dtype, np.floating):
        f = img.astype(np.float32)
    else:
        raise error(f"{path}: unsupported pixel type {img.dtype}")
    if f.ndim == 2:
        f = f[:, :, None]
    if f.shape[2] == 4:
        f = f[:, :, :3]
    if f.shape[2] == 3:
        f = f[:, :, ::-1]
    if f.shape[2] == 2:
        f = f[:, :, :1]
    chw = np.ascontiguousarray(np.transpose(f, (2, 0, 1)))
    if channels == 3 and chw.shape[0] == 1:
        chw = np.repeat(chw, 3, axis=0)
    elif channels == 1 and chw.shape[0] == 3:
        chw = chw.mean(axis=0, keepdims=True)
    return chw


def resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize ``[C, H, W]`` to ``size = (H, W)``: area when shrinking, Lanczos otherwise."""
    c, h, w = img.shape
    if (h, w) == tuple(size):
        return img.astype(np.float32, copy=False)
    interp = cv2.INTER_AREA if size[0] < h and size[1] < w else cv2.INTER_LANCZOS4
    img = np.asarray(img, np.float32)
    if c in (1, 3):
        hwc = np.ascontiguousarray(np.transpose(img, (1, 2, 0)))
        out = cv2.resize(hwc, (size[1], size[0]), interpolation=interp)
        out = out[:, :, None] if out.ndim == 2 else out
        return np.ascontiguousarray(np.transpose(out, (2, 0, 1)))
    # OpenCV resizes at most 4 channels at once: map tensors go channel by channel
    return np.stack([cv2.resize(np.ascontiguousarray(ch), (size[1], size[0]),
                                interpolation=interp) for ch in img])
