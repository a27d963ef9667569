"""Training data: datasets of SVBRDF maps, the Deschaintre-2018 augmentation, torch batches.

Every dataset yields one material as float32 ``[9, R, R]`` in [-1, 1] (the maps contract of
``mgan_runtime.maps``) and is a pure function of its seed and the item index: item ``i`` draws
from ``np.random.default_rng([seed, i])``, so workers, resumed runs and ranks agree, and no
global random state is used.

* :class:`ProceduralDataset`: materials of :mod:`mgan_training.procedural`.
* :class:`MapFolderDataset`: a folder of materials readable by
  :func:`mgan_runtime.mapio.load_maps` (the shared CC0 library with its ``index.csv``, our map
  folders, official strips, Deschaintre PNGs, ``.npy`` / ``.npz``), loaded once into memory at
  a working size (2x the training resolution by default) and augmented.
* :class:`DeschaintreDataset`: a folder of Deschaintre-2018 5-tile PNGs
  ``[render | normal | diffuse | roughness | specular]``, read lazily (the real set has
  ~200k files), augmented as in that paper.
* :class:`MixedDataset`: several sources drawn with weights.

The augmentation (:func:`augment`) crops a square at a random scale, rotation and mirror and
optionally blends in a second material (global alpha or a smooth random mask). Rotating or
mirroring a material moves its normals too: the normal x, y channels are rotated (mirrored)
with the image, so the re-rendered material is the rotated rendering.

For torch, :class:`BatchDataset` turns a dataset into a map-style dataset of whole batches
``[B, 9, R, R]``, where batch ``k`` of rank ``r`` holds items ``(k * world + r) * B + b``:
ranks see disjoint data, and the result does not depend on the number of loader workers.
:func:`make_loader` wraps it in a ``torch.utils.data.DataLoader``.
"""

from __future__ import annotations

import csv
import logging
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader

from mgan_runtime.errors import DataError, MganError
from mgan_runtime.fileio import IMAGE_EXTENSIONS
from mgan_runtime.mapio import load_maps
from mgan_runtime.maps import NORMAL, check_maps, normal_from_xy

from . import procedural

log = logging.getLogger(__name__)

MAP_SUFFIXES = IMAGE_EXTENSIONS
ARRAY_SUFFIXES = (".npy", ".npz")


def item_rng(seed: int, index: int) -> np.random.Generator:
    """The random generator of item ``index`` of a dataset seeded with ``seed``."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFFFFFFFFFF, int(index)])


# --------------------------------------------------------------------------------------------
# Geometric transforms and blends of map tensors


@dataclass(frozen=True)
class AugmentConfig:
    """Random crop, rotation, mirror and blend of a material (Deschaintre et al. 2018)."""

    scale: tuple[float, float] = (0.35, 1.0)   # crop side / source side, drawn log-uniformly
    rotate: bool = True                        # rotate by a random angle
    right_angles: bool = False                 # only rotations by 0/90/180/270 degrees
    flip: bool = True                          # mirror left-right with probability 1/2
    blend_prob: float = 0.0                    # probability of blending in a second material
    blend_alpha: tuple[float, float] = (0.2, 0.8)  # alpha range of a global blend
    blend_mask_prob: float = 0.5               # share of blends that use a smooth random mask
    blend_edge: float = 0.04                   # soft edge of a mask, fraction of the side

    def __post_init__(self):
        lo, hi = self.scale
        if not 0 < lo <= hi <= 1:
            raise ValueError(f"AugmentConfig.scale: expected 0 < lo <= hi <= 1, found {self.scale}")
        if not 0 <= self.blend_prob <= 1 or not 0 <= self.blend_mask_prob <= 1:
            raise ValueError("AugmentConfig: probabilities must lie in [0, 1]")


NO_AUGMENT = AugmentConfig(scale=(1.0, 1.0), rotate=False, flip=False)


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def transform_maps(maps: np.ndarray, out_size: int, *, angle: float = 0.0, flip: bool = False,
                   zoom: float = 1.0, centre: tuple[float, float] | None = None) -> np.ndarray:
    """Resample a material through a similarity transform, normals included.

    The output shows the source rotated counter-clockwise by ``angle`` (in the maps frame:
    +x right, +y up), mirrored left-right first if ``flip``, scaled by ``1 / zoom`` (``zoom``
    source pixels per output pixel) around ``centre``. The normal x, y channels are rotated
    and mirrored with the image, so shading is preserved: rendering the output under a
    centred flash equals rotating the rendering.

    Args:
        maps: float32 ``[9, H, W]`` in [-1, 1].
        out_size: side R of the output.
        angle: rotation in radians, counter-clockwise on screen.
        flip: mirror left-right (x -> -x) before rotating.
        zoom: source pixels per output pixel (> 1 shrinks, with area prefiltering).
        centre: source position (column, row) in pixels (pixel centres at integers) that
            lands at the output centre; default the source centre.

    Returns:
        float32 ``[9, R, R]`` in [-1, 1]. Samples outside the source are reflected.
    """
    maps = check_maps(maps)
    if maps.ndim != 3:
        raise ValueError(f"transform_maps: expected one material [9, H, W], found "
                         f"{list(maps.shape)}")
    src = np.ascontiguousarray(np.transpose(maps, (1, 2, 0)))    # [H, W, 9]
    out = _warp_hwc(src, out_size, angle, flip, zoom, centre)
    return np.ascontiguousarray(np.transpose(out, (2, 0, 1)))


def _warp_hwc(src: np.ndarray, out_size: int, angle: float, flip: bool, zoom: float,
              centre) -> np.ndarray:
    """:func:`transform_maps` on ``[H, W, 9]`` (float16 or float32) -> float32 ``[R, R, 9]``."""
    h, w = src.shape[:2]
    cx, cy = ((w - 1) / 2.0, (h - 1) / 2.0) if centre is None else map(float, centre)
    F = np.diag([-1.0, 1.0]) if flip else np.eye(2)
    A = _rot(angle) @ F                                        # world: n_out = A n_src
    D = np.diag([1.0, -1.0])                                   # world y up <-> pixel row down
    L = zoom * (D @ A.T @ D)                                   # output pixel -> source pixel
    # only the source region the output covers is converted and (if shrinking) prefiltered
    half = 0.5 * out_size * max(abs(L[0, 0]) + abs(L[0, 1]), abs(L[1, 0]) + abs(L[1, 1])) + 2.0
    x0, x1 = max(int(math.floor(cx - half)), 0), min(int(math.ceil(cx + half)) + 1, w)
    y0, y1 = max(int(math.floor(cy - half)), 0), min(int(math.ceil(cy + half)) + 1, h)
    if x1 - x0 < 1 or y1 - y0 < 1:
        raise ValueError(f"transform_maps: centre ({cx:.1f}, {cy:.1f}) lies outside the "
                         f"{w}x{h} source")
    region = src[y0:y1, x0:x1].astype(np.float32)
    cx, cy = cx - x0, cy - y0
    if zoom > 1.25:                                            # anti-alias by area resize
        rh, rw = region.shape[:2]
        nh, nw = max(int(round(rh / zoom)), 1), max(int(round(rw / zoom)), 1)
        sx, sy = nw / rw, nh / rh
        # OpenCV's area resize takes at most 4 channels: resize in groups of 3
        region = np.concatenate(
            [cv2.resize(np.ascontiguousarray(region[:, :, c:c + 3]), (nw, nh),
                        interpolation=cv2.INTER_AREA).reshape(nh, nw, -1)
             for c in range(0, region.shape[2], 3)], axis=2)
        # pixel centres map as (p + 0.5) * s - 0.5
        cx, cy = (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5
        L = np.diag([sx, sy]) @ L
    o = (out_size - 1) / 2.0
    t = np.array([cx, cy]) - L @ np.array([o, o])
    Mx = np.hstack([L, t[:, None]]).astype(np.float64)
    out = cv2.warpAffine(region, Mx, (out_size, out_size),
                         flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_REFLECT_101)
    if out.ndim == 2:
        out = out[:, :, None]
    # rotate / mirror the normal vectors with the surface
    nx = out[:, :, 3].copy()
    ny = out[:, :, 4]
    out[:, :, 3] = A[0, 0] * nx + A[0, 1] * ny
    out[:, :, 4] = A[1, 0] * nx + A[1, 1] * ny
    return np.clip(out, -1.0, 1.0, out=out)


def _random_transform_params(rng: np.random.Generator, src_h: int, src_w: int, out_size: int,
                             cfg: AugmentConfig):
    if cfg.right_angles:
        angle = 0.5 * math.pi * int(rng.integers(4)) if cfg.rotate else 0.0
    else:
        angle = float(rng.uniform(0.0, 2.0 * math.pi)) if cfg.rotate else 0.0
    flip = bool(cfg.flip and rng.random() < 0.5)
    lo, hi = cfg.scale
    s = float(math.exp(rng.uniform(math.log(lo), math.log(hi)))) if hi > lo else float(lo)
    side = min(src_h, src_w)
    spread = abs(math.cos(angle)) + abs(math.sin(angle))      # bounding-box growth of a turn
    s = min(s, 1.0 / spread)
    crop = s * side                                            # crop side in source pixels
    half = 0.5 * crop * spread
    cx = float(rng.uniform(half - 0.5, src_w - half - 0.5)) if src_w - 2 * half > 0 \
        else (src_w - 1) / 2.0
    cy = float(rng.uniform(half - 0.5, src_h - half - 0.5)) if src_h - 2 * half > 0 \
        else (src_h - 1) / 2.0
    return dict(angle=angle, flip=flip, zoom=crop / out_size, centre=(cx, cy))


def random_transform(maps: np.ndarray, out_size: int, rng: np.random.Generator,
                     cfg: AugmentConfig = AugmentConfig()) -> np.ndarray:
    """A random crop of a material at a random scale, rotation and mirror.

    Args:
        maps: float32 ``[9, H, W]`` in [-1, 1].
        out_size: side R of the crop.
        rng: the random generator.
        cfg: the ranges.

    Returns:
        float32 ``[9, R, R]`` in [-1, 1]; the rotated crop lies inside the source.
    """
    maps = check_maps(maps)
    p = _random_transform_params(rng, maps.shape[1], maps.shape[2], out_size, cfg)
    return transform_maps(maps, out_size, **p)


def _random_transform_hwc(src_hwc, out_size, rng, cfg):
    p = _random_transform_params(rng, src_hwc.shape[0], src_hwc.shape[1], out_size, cfg)
    return _warp_hwc(src_hwc, out_size, **p)


def blend_maps(a: np.ndarray, b: np.ndarray, mask) -> np.ndarray:
    """Blend two materials: ``(1 - mask) a + mask b``; normals are blended as unit vectors.

    Args:
        a, b: float32 ``[9, H, W]`` in [-1, 1] (or ``[N, 9, H, W]``).
        mask: a scalar alpha or ``[H, W]`` weights of ``b`` in [0, 1].

    Returns:
        float32 like ``a``, in [-1, 1] (a convex combination; normals renormalized, z > 0).
    """
    a, b = check_maps(a), check_maps(b)
    if a.shape != b.shape:
        raise DataError(f"blend: the materials have different shapes {list(a.shape)} and "
                        f"{list(b.shape)}")
    m = np.clip(np.asarray(mask, np.float32), 0.0, 1.0)
    out = a + (b - a) * m
    na = normal_from_xy(a[..., NORMAL, :, :])
    nb = normal_from_xy(b[..., NORMAL, :, :])
    n = na + (nb - na) * m
    n /= np.maximum(np.linalg.norm(n, axis=-3, keepdims=True), 1e-6)
    out[..., NORMAL, :, :] = n[..., 0:2, :, :]
    return np.clip(out, -1.0, 1.0).astype(np.float32)


def random_blend_mask(size: int, rng: np.random.Generator, cfg: AugmentConfig = AugmentConfig()
                      ) -> np.ndarray | float:
    """A random blend weight: a global alpha, or a smooth random mask ``[S, S]`` in [0, 1]."""
    if rng.random() >= cfg.blend_mask_prob:
        return float(rng.uniform(*cfg.blend_alpha))
    field = procedural.noise_fields(rng, size, 1, slope=2.0, fmin=1.0)[0]
    threshold = float(rng.uniform(-0.8, 0.8))                  # covers ~20%..80%
    # soft edge: the field has unit std and a gradient of ~2 pi f; scale the edge to pixels
    g = np.abs(np.gradient(field)).mean() * size + 1e-6        # field units per side
    edge = max(cfg.blend_edge * g, 1e-3)
    return (0.5 + 0.5 * np.tanh((field - threshold) / edge)).astype(np.float32)


def augment(maps: np.ndarray, out_size: int, rng: np.random.Generator,
            cfg: AugmentConfig = AugmentConfig(), partner: np.ndarray | None = None
            ) -> np.ndarray:
    """Random crop / rotation / mirror, then (with ``cfg.blend_prob``) a blend with ``partner``.

    Args:
        maps: float32 ``[9, H, W]`` in [-1, 1].
        out_size: side R of the result.
        rng: the random generator.
        cfg: the augmentation ranges.
        partner: a second material ``[9, H', W']`` to blend in (cropped independently).

    Returns:
        float32 ``[9, R, R]`` in [-1, 1].
    """
    out = random_transform(maps, out_size, rng, cfg)
    if partner is not None and rng.random() < cfg.blend_prob:
        other = random_transform(partner, out_size, rng, cfg)
        out = blend_maps(out, other, random_blend_mask(out_size, rng, cfg))
    return out


# --------------------------------------------------------------------------------------------
# Datasets


class _Source:
    """Common interface: ``resolution``, ``sample(rng)``, ``dataset[i]``, ``len(dataset)``."""

    resolution: int
    seed: int
    length: int

    def sample(self, rng: np.random.Generator) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def __getitem__(self, index: int) -> np.ndarray:
        index = int(index)
        if index < 0:
            raise IndexError(f"dataset index must be >= 0, found {index}")
        return self.item(index, item_rng(self.seed, index))

    def item(self, index: int, rng: np.random.Generator) -> np.ndarray:
        return self.sample(rng)

    def __len__(self) -> int:
        return self.length


def _check_resolution(resolution) -> int:
    if int(resolution) != resolution or resolution < 8:
        raise ValueError(f"resolution must be an integer >= 8, found {resolution}")
    return int(resolution)


class ProceduralDataset(_Source):
    """Procedural materials; item ``i`` is a pure function of ``(seed, i)``.

    Args:
        resolution: side R of the maps.
        seed: the dataset seed.
        families: subset of :data:`mgan_training.procedural.FAMILIES` (default all), drawn
            uniformly.
        length: the nominal length (the dataset is indexable by any index >= 0).
    """

    def __init__(self, resolution: int, seed: int = 0, families: Sequence[str] | None = None,
                 length: int = 2**31 - 1):
        self.resolution = _check_resolution(resolution)
        self.seed = int(seed)
        self.families = tuple(procedural.FAMILIES if families is None else families)
        procedural.choose_family(np.random.default_rng(0), self.families)   # validates
        self.length = int(length)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """One material ``[9, R, R]`` drawn from ``rng``."""
        fam = procedural.choose_family(rng, self.families)
        return procedural.synthesize(fam, self.resolution, rng)

    def family(self, index: int) -> str:
        """The family of item ``index``."""
        return procedural.choose_family(item_rng(self.seed, index), self.families)


_NORMAL_TOKENS = ("normal", "normalgl", "normaldx", "normalmap", "nor", "nrm", "nom", "norm")


def _has_normal_file(files: list[Path]) -> bool:
    """Whether one of the images is named like a normal map (a map folder, not tile images)."""
    for f in files:
        spaced = "".join(c if c.isalnum() else " " for c in f.stem).replace("Normal", " Normal")
        if any(t in _NORMAL_TOKENS for t in spaced.lower().split()):
            return True
    return False


def find_materials(root: str | os.PathLike) -> list[Path]:
    """Candidate materials under ``root`` (folders and files for ``load_maps``), sorted.

    * a library with ``index.csv`` (columns ``source``, ``material``): its listed folders;
    * otherwise, recursively: a folder holding a normal map (by name) and other images is one
      material (a PBR or our map folder); every other image (a strip, grid or Deschaintre
      tile image) and every ``.npy`` / ``.npz`` is one material.
    """
    root = Path(root)
    if not root.exists():
        raise DataError(f"{root}: no such folder")
    if root.is_file():
        return [root]
    index = root / "index.csv"
    if index.is_file():
        with open(index, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        if rows and "material" in rows[0]:
            out = []
            for row in rows:
                p = root / (row.get("source") or "") / row["material"]
                if p.is_dir():
                    out.append(p)
                else:
                    log.warning("%s: listed material %s not found", index, p)
            return out
    found: list[Path] = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        d = Path(dirpath)
        files = sorted(d / n for n in filenames if not n.startswith("."))
        images = [f for f in files if f.suffix.lower() in MAP_SUFFIXES]
        arrays = [f for f in files if f.suffix.lower() in ARRAY_SUFFIXES]
        found.extend(arrays)
        if len(images) > 1 and _has_normal_file(images):
            found.append(d)
        else:
            found.extend(images)
    return found


def _describe_failures(failures: list[tuple[Path, str]], limit: int = 3) -> str:
    shown = "; ".join(f"{p.name}: {msg}" for p, msg in failures[:limit])
    more = f" (and {len(failures) - limit} more)" if len(failures) > limit else ""
    return shown + more


class MapFolderDataset(_Source):
    """A folder of real materials, held in memory, served as augmented crops.

    Materials are found by :func:`find_materials` and read once by
    :func:`mgan_runtime.mapio.load_maps` at ``work_size`` (square; non-square maps are
    centre-cropped). Item ``i`` is an augmented crop of material ``i % len(materials)``
    (optionally blended with another material), drawn from ``item_rng(seed, i)``.

    Args:
        root: the folder (or the shared library with ``index.csv``).
        resolution: side R of the crops.
        seed: the dataset seed.
        work_size: side the materials are loaded at (default 2R); ``0`` keeps their own
            size, which must then be the same for all and at least R.
        augment: crop / rotation / blend ranges.
        names: keep only materials whose folder or file name (stem) is listed.
        max_materials: keep at most this many (in sorted order), for quick runs.
        cache_dtype: in-memory storage (float16 halves the memory; error < 5e-4).
        loader: ``load_maps``-like callable ``(path, resolution) -> [9, H, W]`` (tests).
        length: the nominal length (default: one item per material).

    Raises:
        DataError: no readable material, mismatched sizes, or materials smaller than R.
    """

    def __init__(self, root: str | os.PathLike, resolution: int, seed: int = 0, *,
                 work_size: int | None = None, augment: AugmentConfig = AugmentConfig(),
                 names: Sequence[str] | None = None, max_materials: int | None = None,
                 cache_dtype=np.float16, loader: Callable | None = None,
                 length: int | None = None):
        self.root = Path(root)
        self.resolution = _check_resolution(resolution)
        self.seed = int(seed)
        self.augment = augment
        self.work_size = 2 * self.resolution if work_size is None else int(work_size)
        load = loader or load_maps
        candidates = find_materials(self.root)
        if names is not None:
            wanted = set(names)
            candidates = [c for c in candidates if c.name in wanted or c.stem in wanted]
        if max_materials is not None:
            candidates = candidates[:int(max_materials)]
        if not candidates:
            raise DataError(f"{self.root}: no material found (expected map folders, tiled "
                            f"map images or .npy/.npz files"
                            f"{', matching the requested names' if names else ''})")
        self.names: list[str] = []
        self.paths: list[Path] = []
        self._maps: list[np.ndarray] = []                      # each [H, W, 9] cache_dtype
        failures: list[tuple[Path, str]] = []
        for path in candidates:
            try:
                t = load(path, self.work_size or None)
                t = check_maps(t, str(path))
                if t.ndim == 4 and t.shape[0] == 1:
                    t = t[0]
                if t.ndim != 3:
                    raise DataError(f"{path}: expected one material [9, H, W], found "
                                    f"{list(t.shape)}")
            except MganError as e:
                failures.append((path, str(e)))
                log.warning("skipping %s: %s", path, e)
                continue
            self.names.append(path.stem if path.is_file() else path.name)
            self.paths.append(path)
            self._maps.append(np.ascontiguousarray(np.transpose(t, (1, 2, 0)), cache_dtype))
        if not self._maps:
            raise DataError(f"{self.root}: no readable material among {len(candidates)} "
                            f"candidates: {_describe_failures(failures)}")
        sizes = sorted({m.shape[:2] for m in self._maps})
        if len(sizes) > 1:
            raise DataError(f"{self.root}: mismatched material sizes {sizes} (pass a work_size "
                            f"to resize them all)")
        if min(sizes[0]) < self.resolution:
            raise DataError(f"{self.root}: materials are {sizes[0][1]}x{sizes[0][0]}, smaller "
                            f"than the training resolution {self.resolution}")
        self.failures = failures
        self.length = len(self._maps) if length is None else int(length)
        log.info("%s: %d materials at %dx%d (%d skipped)", self.root, len(self._maps),
                 sizes[0][1], sizes[0][0], len(failures))

    @property
    def num_materials(self) -> int:
        return len(self._maps)

    def material(self, k: int) -> np.ndarray:
        """Material ``k`` as loaded, float32 ``[9, W, W]``."""
        return np.ascontiguousarray(np.transpose(self._maps[k], (2, 0, 1)), np.float32)

    def _crop(self, k: int, rng: np.random.Generator) -> np.ndarray:
        out = _random_transform_hwc(self._maps[k], self.resolution, rng, self.augment)
        return np.ascontiguousarray(np.transpose(out, (2, 0, 1)))

    def _augmented(self, k: int, rng: np.random.Generator) -> np.ndarray:
        out = self._crop(k, rng)
        n = len(self._maps)
        if n > 1 and rng.random() < self.augment.blend_prob:
            j = int(rng.integers(n - 1))
            other = self._crop(j + (j >= k), rng)
            out = blend_maps(out, other, random_blend_mask(self.resolution, rng, self.augment))
        return out

    def item(self, index: int, rng: np.random.Generator) -> np.ndarray:
        return self._augmented(index % len(self._maps), rng)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """An augmented crop of a random material, ``[9, R, R]``."""
        return self._augmented(int(rng.integers(len(self._maps))), rng)


def _png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG header, or None if the file is not a PNG."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


class DeschaintreDataset(_Source):
    """The Deschaintre-2018 SVBRDF dataset layout: a folder of 5-tile PNGs, read lazily.

    Each PNG is ``[render | normal | diffuse | roughness | specular]`` (square tiles, read by
    :func:`mgan_runtime.mapio.load_maps`). Item ``i`` is file ``i % N`` augmented as in the
    paper: a random crop at random scale, rotation and mirror, and with ``augment.blend_prob``
    a blend with another random file.

    Args:
        folder: the folder of PNGs (searched recursively).
        resolution: side R of the crops.
        seed: the dataset seed.
        augment: the augmentation (default: crops of 50-100% of the tile side, any
            rotation, mirrors, and blends with probability 0.5, as the paper mixed materials).
        preload: read every file once at construction (small folders).
        loader: ``load_maps``-like callable (tests).
        length: the nominal length (default: one item per file).

    Raises:
        DataError: no 5-tile PNG in the folder, or files with different tile sizes.
    """

    def __init__(self, folder: str | os.PathLike, resolution: int, seed: int = 0, *,
                 augment: AugmentConfig = AugmentConfig(scale=(0.5, 1.0), blend_prob=0.5),
                 preload: bool = False, loader: Callable | None = None,
                 length: int | None = None):
        self.folder = Path(folder)
        self.resolution = _check_resolution(resolution)
        self.seed = int(seed)
        self.augment = augment
        self._load = loader or load_maps
        if not self.folder.is_dir():
            raise DataError(f"{self.folder}: no such folder")
        files, sizes, skipped = [], {}, []
        for dirpath, dirnames, filenames in os.walk(self.folder):
            dirnames.sort()
            for n in sorted(filenames):
                if not n.lower().endswith(".png") or n.startswith("."):
                    continue
                p = Path(dirpath) / n
                wh = _png_size(p)
                if wh is None or wh[0] != 5 * wh[1]:
                    skipped.append(p)
                    continue
                files.append(p)
                sizes.setdefault(wh[1], p)
        if not files:
            raise DataError(f"{self.folder}: no Deschaintre 5-tile PNG (width = 5 x height) "
                            f"found ({len(skipped)} other PNGs)")
        if len(sizes) > 1:
            desc = ", ".join(f"{s} px ({p.name})" for s, p in sorted(sizes.items()))
            raise DataError(f"{self.folder}: mismatched tile sizes: {desc}")
        self.tile_size = next(iter(sizes))
        if skipped:
            log.info("%s: %d PNGs that are not 5-tile images skipped", self.folder, len(skipped))
        self.files = files
        self.length = len(files) if length is None else int(length)
        self._cache = [self._read(p) for p in files] if preload else None

    def _read(self, path: Path) -> np.ndarray:
        try:
            t = check_maps(self._load(path, None), str(path))
        except MganError as e:
            raise DataError(f"{path}: cannot read as a Deschaintre material: {e}") from None
        if t.shape[1:] != (self.tile_size, self.tile_size):
            raise DataError(f"{path}: tiles are {t.shape[2]}x{t.shape[1]}, expected "
                            f"{self.tile_size}x{self.tile_size}")
        return t

    def material(self, k: int) -> np.ndarray:
        """File ``k`` as read, float32 ``[9, T, T]``."""
        return self._cache[k] if self._cache is not None else self._read(self.files[k])

    def _augmented(self, k: int, rng: np.random.Generator) -> np.ndarray:
        n = len(self.files)
        partner = None
        if n > 1 and self.augment.blend_prob > 0:
            j = int(rng.integers(n - 1))
            partner = self.material(j + (j >= k))
        return augment(self.material(k), self.resolution, rng, self.augment, partner)

    def item(self, index: int, rng: np.random.Generator) -> np.ndarray:
        return self._augmented(index % len(self.files), rng)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        return self._augmented(int(rng.integers(len(self.files))), rng)


class MixedDataset(_Source):
    """Several sources drawn with weights; item ``i`` is a pure function of ``(seed, i)``.

    Args:
        sources: datasets with the same ``resolution`` and a ``sample(rng)`` method.
        weights: non-negative weights (default equal).
        seed: the dataset seed.
        length: the nominal length.
    """

    def __init__(self, sources: Sequence[_Source], weights: Sequence[float] | None = None,
                 seed: int = 0, length: int = 2**31 - 1):
        if not sources:
            raise DataError("MixedDataset: no sources given")
        res = sorted({s.resolution for s in sources})
        if len(res) > 1:
            raise DataError(f"MixedDataset: the sources have mismatched resolutions {res}")
        w = np.ones(len(sources)) if weights is None else np.asarray(weights, np.float64)
        if w.shape != (len(sources),) or np.any(w < 0) or not np.isfinite(w).all() \
                or w.sum() <= 0:
            raise ValueError(f"MixedDataset: expected {len(sources)} non-negative weights with "
                             f"a positive sum, found {weights}")
        self.sources = list(sources)
        self.weights = w / w.sum()
        self.resolution = res[0]
        self.seed = int(seed)
        self.length = int(length)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        k = int(rng.choice(len(self.sources), p=self.weights))
        return self.sources[k].sample(rng)


# --------------------------------------------------------------------------------------------
# torch side


class BatchDataset:
    """Whole batches of a dataset for ``DataLoader(batch_size=None)``, rank-aware.

    Batch ``k`` of rank ``r`` (of ``world_size``) is items
    ``(k * world_size + r) * batch_size + b``, ``b < batch_size``: ranks get disjoint items,
    and a batch does not depend on the number of workers or on the order they run in.
    Indexing returns a float32 torch tensor ``[B, 9, R, R]``; :meth:`numpy_batch` the array.

    Args:
        dataset: any dataset above (``dataset[i]`` -> ``[9, R, R]``).
        batch_size: B per rank.
        rank: this process's rank.
        world_size: number of ranks.
        num_batches: nominal length (default: as many as the dataset holds, at least 1).
    """

    def __init__(self, dataset, batch_size: int, rank: int = 0, world_size: int = 1,
                 num_batches: int | None = None):
        if batch_size < 1 or world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"BatchDataset: expected batch_size >= 1 and 0 <= rank < "
                             f"world_size, found {batch_size}, {rank}, {world_size}")
        self.dataset = dataset
        self.batch_size = int(batch_size)
        self.rank = int(rank)
        self.world_size = int(world_size)
        per = self.batch_size * self.world_size
        self.num_batches = max(len(dataset) // per, 1) if num_batches is None \
            else int(num_batches)

    def indices(self, k: int) -> list[int]:
        first = (int(k) * self.world_size + self.rank) * self.batch_size
        return list(range(first, first + self.batch_size))

    def numpy_batch(self, k: int) -> np.ndarray:
        """Batch ``k`` as float32 ``[B, 9, R, R]``."""
        return np.stack([self.dataset[i] for i in self.indices(k)]).astype(np.float32)

    def __getitem__(self, k: int):
        return torch.from_numpy(self.numpy_batch(k))

    def __len__(self) -> int:
        return self.num_batches


def make_loader(dataset, batch_size: int, *, rank: int = 0, world_size: int = 1,
                start_batch: int = 0, num_batches: int | None = None, num_workers: int = 0,
                pin_memory: bool = False):
    """A ``torch.utils.data.DataLoader`` of batches ``[B, 9, R, R]`` (float32 tensors).

    Args:
        dataset: a dataset of this module.
        batch_size: B per rank.
        rank, world_size: the distributed position (``torch.distributed`` rank and size).
        start_batch: first batch (to resume a run where it stopped).
        num_batches: how many batches to yield (default: to the end of the dataset).
        num_workers: loader worker processes (the data does not depend on it).
        pin_memory: pin batches for faster host-to-GPU copies.

    Returns:
        A DataLoader over batches ``start_batch, start_batch + 1, ...`` in order.
    """
    batches = BatchDataset(dataset, batch_size, rank, world_size)
    stop = batches.num_batches if num_batches is None else start_batch + int(num_batches)
    batches.num_batches = max(batches.num_batches, stop)
    return DataLoader(batches, batch_size=None, sampler=range(int(start_batch), stop),
                          num_workers=num_workers, pin_memory=pin_memory,
                          persistent_workers=num_workers > 0)
