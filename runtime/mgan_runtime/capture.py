"""Capture folders: rectified flash photos of a planar sample and their geometry.

Three on-disk formats are read (DESIGN.md, "Capture folders"); the first is written:

1. txt (original code): ``00.png ...``, ``camera_pos.txt``, ``light_pos.txt`` (one ``x,y,z``
   row per image, cm), ``light_power.txt`` (``r,g,b``), ``image_size.txt`` (cm).
2. JSON (newer code): a JSON file with ``im_size``, ``idx``, ``camera_pos``, ``light_pos``,
   ``light_pow`` and ``target_dir`` (images ``NN.png`` relative to the JSON's folder).
3. older JSON: ``image_size``, ``camera_pos``, ``light_pos``, ``light_pow``, with the images
   beside it under ``images/reference/<res>/``.

Geometry: cm, material plane z = 0 centred at the origin, +z towards the camera, image row 0
is +y. Photos are gamma-encoded values / 255 (never linearized), resized to the working
resolution with area interpolation when shrinking and Lanczos otherwise.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CaptureError
from .fileio import IMAGE_EXTENSIONS, read_image, read_json, resize, write_image, write_text
from .outputs import refuse_incomplete

log = logging.getLogger(__name__)

DEFAULT_LIGHT_POWER = 1500.0  # the official "smartphone flash" intensity, per RGB channel
PREVIEW_IMAGE_SIZE = 6.848    # cm: material width of synthetic views and sheets (the authors' captures)


@dataclass
class Capture:
    """A calibrated capture at a working resolution.

    Attributes:
        images: float32 ``[N, 3, R, R]`` gamma-encoded photos in [0, 1].
        camera_pos: float64 ``[N, 3]`` camera centres, cm.
        light_pos: float64 ``[N, 3]`` flash positions, cm.
        light_power: float64 ``[3]`` point-light intensity per RGB channel.
        image_size: physical width (= height) of the images, cm.
        names: one name per view (file stem, e.g. ``"00"``).
        source: the folder or file it was read from (informational).
    """

    images: np.ndarray
    camera_pos: np.ndarray
    light_pos: np.ndarray
    light_power: np.ndarray
    image_size: float
    names: list[str] = field(default_factory=list)
    source: str = ""

    def __post_init__(self):
        self.images = np.asarray(self.images, np.float32)
        self.camera_pos = np.asarray(self.camera_pos, np.float64).reshape(-1, 3)
        self.light_pos = np.asarray(self.light_pos, np.float64).reshape(-1, 3)
        self.light_power = np.broadcast_to(
            np.asarray(self.light_power, np.float64), (3,)).copy()
        self.image_size = float(self.image_size)
        if not self.names:
            self.names = [f"{i:02d}" for i in range(len(self.camera_pos))]
        validate_geometry(self.camera_pos, self.light_pos, self.light_power, self.image_size,
                          len(self.images), self.source or "capture")
        if self.images.ndim != 4 or self.images.shape[1] != 3:
            raise CaptureError(f"{self.source or 'capture'}: expected images [N, 3, H, W], "
                               f"found {list(self.images.shape)}")
        if len(self.names) != len(self.images):
            raise CaptureError(f"{self.source or 'capture'}: {len(self.names)} names for "
                               f"{len(self.images)} images")

    @property
    def num_views(self) -> int:
        return len(self.images)

    @property
    def resolution(self) -> int:
        return int(self.images.shape[-1])

    def select(self, indices) -> Capture:
        """A capture with only the views ``indices`` (in that order)."""
        idx = [int(i) for i in indices]
        bad = [i for i in idx if not 0 <= i < self.num_views]
        if bad:
            raise CaptureError(f"{self.source or 'capture'}: view indices {bad} out of range "
                               f"0-{self.num_views - 1}")
        return Capture(self.images[idx], self.camera_pos[idx], self.light_pos[idx],
                       self.light_power, self.image_size, [self.names[i] for i in idx],
                       self.source)


def validate_geometry(camera_pos, light_pos, light_power, image_size, num_images, where):
    """Check capture geometry for consistency; raise :class:`CaptureError` naming ``where``."""
    cam = np.asarray(camera_pos, np.float64)
    light = np.asarray(light_pos, np.float64)
    for name, a in (("camera_pos", cam), ("light_pos", light)):
        if a.ndim != 2 or a.shape[1] != 3:
            raise CaptureError(f"{where}: {name} must have one x,y,z row per image, "
                               f"found shape {list(a.shape)}")
        if not np.all(np.isfinite(a)):
            raise CaptureError(f"{where}: {name} contains NaN or infinite values")
        if len(a) != num_images:
            raise CaptureError(f"{where}: {name} has {len(a)} rows but there are "
                               f"{num_images} images")
        if np.any(a[:, 2] <= 0):
            rows = np.nonzero(a[:, 2] <= 0)[0].tolist()
            raise CaptureError(f"{where}: {name} rows {rows} are not above the material plane "
                               f"(z must be > 0 cm)")
    power = np.asarray(light_power, np.float64)
    if power.shape != (3,) or not np.all(np.isfinite(power)) or np.any(power <= 0):
        raise CaptureError(f"{where}: light power must be 3 positive numbers, found "
                           f"{power.tolist()}")
    if not (math.isfinite(image_size) and image_size > 0):
        raise CaptureError(f"{where}: image size must be a positive number of cm, "
                           f"found {image_size}")


# --------------------------------------------------------------------------------------------
# Reading


def _read_rows(path: Path, cols: int) -> np.ndarray:
    if not path.is_file():
        raise CaptureError(f"{path}: file not found")
    rows = []
    for k, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p for p in line.replace(",", " ").split() if p]
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise CaptureError(f"{path}: line {k} is not numbers: {line!r}") from None
        if len(vals) != cols:
            raise CaptureError(f"{path}: line {k} has {len(vals)} values, expected {cols}")
        rows.append(vals)
    if not rows:
        raise CaptureError(f"{path}: empty")
    arr = np.array(rows, np.float64)
    if not np.all(np.isfinite(arr)):
        raise CaptureError(f"{path}: contains NaN or infinite values")
    return arr


def _image_files(folder: Path) -> list[Path]:
    """Digit-named images in numeric order (10.png after 9.png); duplicate numbers refused."""
    files = sorted((p for p in folder.iterdir()
                    if p.suffix.lower() in IMAGE_EXTENSIONS and p.stem.isdigit()),
                   key=lambda p: (int(p.stem), p.name))
    for a, b in zip(files, files[1:]):
        if int(a.stem) == int(b.stem):
            raise CaptureError(f"{folder}: {a.name} and {b.name} are the same view number")
    return files


def _find_indexed(folder: Path, i: int, where: str) -> Path:
    for stem in (f"{i:02d}", f"{i}", f"{i:03d}"):
        for ext in IMAGE_EXTENSIONS:
            p = folder / f"{stem}{ext}"
            if p.is_file():
                return p
    raise CaptureError(f"{where}: image {i:02d}.png not found in {folder}")


def _load_images(files: list[Path], resolution: int | None) -> np.ndarray:
    imgs, first = [], None
    for f in files:
        img = read_image(f, CaptureError)
        if first is None:
            first = img.shape[1:]
        elif img.shape[1:] != first:
            raise CaptureError(f"{f}: size {img.shape[2]}x{img.shape[1]} differs from "
                               f"{files[0].name} ({first[1]}x{first[0]})")
        if img.shape[1] != img.shape[2]:
            raise CaptureError(f"{f}: rectified photos must be square, found "
                               f"{img.shape[2]}x{img.shape[1]}")
        if resolution:
            img = resize(img, (resolution, resolution))
        imgs.append(np.clip(img, 0.0, 1.0))
    return np.stack(imgs).astype(np.float32)


def _json_num(d: dict, keys: tuple[str, ...], where: str):
    for k in keys:
        if k in d:
            return d[k]
    raise CaptureError(f"{where}: missing key {' or '.join(repr(k) for k in keys)}")


def _as_array(value, where: str, key: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CaptureError(f"{where}: {key} is not an array of numbers") from None
    if not np.all(np.isfinite(arr)):
        raise CaptureError(f"{where}: {key} contains NaN or infinite values")
    return arr


def _load_json_capture(json_path: Path, resolution: int | None) -> Capture:
    d = read_json(json_path, CaptureError)
    where = str(json_path)
    if not isinstance(d, dict):
        raise CaptureError(f"{where}: expected a JSON object")
    cam = _as_array(_json_num(d, ("camera_pos",), where), where, "camera_pos")
    light = _as_array(d.get("light_pos", cam), where, "light_pos")
    power = _as_array(d.get("light_pow", d.get("light_power", DEFAULT_LIGHT_POWER)),
                      where, "light_pow")
    size = float(_as_array(_json_num(d, ("im_size", "image_size"), where), where, "im_size"))
    base = json_path.parent
    if "target_dir" in d:
        if not isinstance(d["target_dir"], str):
            raise CaptureError(f"{where}: target_dir must be a folder name, found "
                               f"{d['target_dir']!r}")
        folder = base / d["target_dir"]
        if not folder.is_dir():
            raise CaptureError(f"{where}: target_dir {folder} is not a folder")
        idx = d.get("idx")
        if idx is None:
            files = _image_files(folder)
        else:
            if not (isinstance(idx, list) and idx and
                    all(isinstance(i, int) and not isinstance(i, bool) and i >= 0
                        for i in idx)):
                raise CaptureError(f"{where}: idx must be a list of image numbers, found "
                                   f"{idx!r}")
            if cam.ndim == 2 and len(cam) > len(idx) and max(idx) >= len(cam):
                raise CaptureError(f"{where}: idx {max(idx)} has no camera_pos row "
                                   f"({len(cam)} rows)")
            files = [_find_indexed(folder, int(i), where) for i in idx]
            if cam.ndim == 2 and len(cam) > len(idx):
                # idx selects rows as well as files (the newer code's convention)
                cam, light = cam[list(map(int, idx))], np.asarray(light)[list(map(int, idx))]
    else:
        ref = base / "images" / "reference"
        if not ref.is_dir():
            raise CaptureError(f"{where}: no 'target_dir' key and no images/reference/<res>/ "
                               f"folder beside it")
        res_dirs = sorted((p for p in ref.iterdir() if p.is_dir() and p.name.isdigit()),
                          key=lambda p: int(p.name))
        if not res_dirs:
            raise CaptureError(f"{ref}: no <resolution> sub-folder with images")
        # the smallest folder at or above the working resolution, else the largest
        pick = [p for p in res_dirs if resolution and int(p.name) >= resolution]
        folder = pick[0] if pick else res_dirs[-1]
        files = _image_files(folder)
    if not files:
        raise CaptureError(f"{where}: no images found in {folder}")
    light = np.broadcast_to(light, cam.shape) if np.asarray(light).ndim == 1 else light
    validate_geometry(cam, light, np.broadcast_to(power, (3,)), size, len(files), where)
    images = _load_images(files, resolution)
    return Capture(images, cam, light, np.broadcast_to(power, (3,)), size,
                   [f.stem for f in files], str(json_path))


def _load_txt_capture(folder: Path, resolution: int | None) -> Capture:
    where = str(folder)
    cam = _read_rows(folder / "camera_pos.txt", 3)
    light_file = folder / "light_pos.txt"
    light = _read_rows(light_file, 3) if light_file.is_file() else cam.copy()
    power_file = folder / "light_power.txt"
    power = (_read_rows(power_file, 3)[0] if power_file.is_file()
             else np.full(3, DEFAULT_LIGHT_POWER))
    size_file = folder / "image_size.txt"
    if not size_file.is_file():
        raise CaptureError(f"{size_file}: file not found")
    size = _read_rows(size_file, 1)[0, 0]
    files = _image_files(folder)
    if not files:
        raise CaptureError(f"{where}: no images named 00.png, 01.png, ...")
    validate_geometry(cam, light, power, size, len(files), where)
    images = _load_images(files, resolution)
    return Capture(images, cam, light, power, size, [f.stem for f in files], where)


def find_capture_json(folder: Path) -> Path | None:
    """The calibration JSON of a newer-format capture folder, if there is one."""
    candidates = []
    for p in sorted(folder.glob("*.json")):
        try:
            d = read_json(p, CaptureError)
        except CaptureError:
            continue
        if isinstance(d, dict) and "camera_pos" in d:
            candidates.append(p)
    if len(candidates) > 1:
        log.info("%s: several calibration files, using %s", folder, candidates[0].name)
    return candidates[0] if candidates else None


def load_capture(path: str | os.PathLike, resolution: int | None = 256) -> Capture:
    """Read a capture folder (any of the three formats) at a working resolution.

    Args:
        path: the folder, or the JSON calibration file of a JSON-format capture.
        resolution: side of the working images in pixels; ``None`` keeps the file size.

    Returns:
        :class:`Capture` with ``images`` ``[N, 3, R, R]`` in [0, 1].

    Raises:
        CaptureError: missing or unreadable files, images of unequal size, position rows that
            do not match the image count, NaN values, a light below the plane, ...
    """
    path = Path(path)
    if resolution is not None and (int(resolution) != resolution or resolution < 8):
        raise CaptureError(f"resolution must be an integer >= 8, found {resolution}")
    refuse_incomplete(path, CaptureError)
    if path.is_file():
        if path.suffix.lower() != ".json":
            raise CaptureError(f"{path}: a capture is a folder or its JSON file")
        return _load_json_capture(path, resolution)
    if not path.is_dir():
        raise CaptureError(f"{path}: capture folder not found")
    if (path / "camera_pos.txt").is_file():
        return _load_txt_capture(path, resolution)
    json_path = find_capture_json(path)
    if json_path is not None:
        return _load_json_capture(json_path, resolution)
    raise CaptureError(f"{path}: not a capture folder (expected camera_pos.txt, or a JSON "
                       f"file with camera_pos)")


def _rows_text(a: np.ndarray) -> str:
    return "".join(",".join(repr(float(v)) for v in row) + "\n" for row in np.atleast_2d(a))


def check_capture_target(out_dir: str | os.PathLike, num_views: int) -> None:
    """Refuse a folder whose existing view images would not be replaced by ``num_views``
    new ones (a stale ``12.png`` would make the written capture unreadable)."""
    out = Path(out_dir)
    if not out.is_dir():
        return
    stale = [p.name for p in out.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS
             and p.stem.isdigit() and (int(p.stem) >= num_views or p.suffix.lower() != ".png"
                                       or p.stem != f"{int(p.stem):02d}")]
    if stale:
        raise CaptureError(f"{out}: already holds view images {sorted(stale)[:5]} that a "
                           f"{num_views}-view capture would not replace; use an empty folder")


def save_capture(out_dir: str | os.PathLike, capture: Capture, bits: int = 8) -> Path:
    """Write a capture in the txt format (``NN.png`` and the four .txt files).

    Every file is written atomically; images are rounded to ``bits`` (8 or 16) per channel.

    Returns:
        the folder written.
    """
    out = Path(out_dir)
    check_capture_target(out, capture.num_views)
    out.mkdir(parents=True, exist_ok=True)
    for i, img in enumerate(capture.images):
        write_image(out / f"{i:02d}.png", img, bits=bits)
    write_text(out / "camera_pos.txt", _rows_text(capture.camera_pos))
    write_text(out / "light_pos.txt", _rows_text(capture.light_pos))
    write_text(out / "light_power.txt", _rows_text(capture.light_power))
    write_text(out / "image_size.txt", f"{capture.image_size!r}\n")
    return out


def grid_views(distance: float = 16.0, spacing: float = 3.0) -> np.ndarray:
    """The 3x3 synthetic flash grid of the newer code: raster order from the top-left.

    Returns:
        float64 ``[9, 3]`` positions (x in {-s, 0, s}, y in {s, 0, -s}, z = ``distance``).
    """
    if not (distance > 0):
        raise CaptureError(f"view distance must be > 0 cm, found {distance}")
    return np.array([[x, y, distance] for y in (spacing, 0.0, -spacing)
                     for x in (-spacing, 0.0, spacing)], np.float64)


def orbit_views(num: int = 16, distance: float = 16.0, radius: float = 4.0) -> np.ndarray:
    """Flash positions on a circle of ``radius`` cm at height ``distance``: ``[num, 3]``."""
    t = np.linspace(0.0, 2.0 * np.pi, num, endpoint=False)
    return np.stack([radius * np.cos(t), radius * np.sin(t), np.full(num, distance)], 1)
