"""Map files: writing our map folder and reading every common SVBRDF map layout.

Our folder (written by :func:`save_maps`, described by its ``maps.json``):

================== ============================================================================
file               content and colour space
================== ============================================================================
``albedo.png``     diffuse albedo, gamma 2.2 encoded: pixel = albedo_linear ** (1/2.2) = (t+1)/2
``normal.png``     tangent-space normal (n + 1) / 2 of the unit 3-vector, OpenGL (+Y up)
``roughness.png``  grey, gamma 2.2 encoded: pixel = rho ** (1/2.2) = (t+1)/2 (GGX alpha = rho^2)
``specular.png``   specular albedo (Schlick F0), gamma 2.2 encoded: pixel = (t+1)/2
``tex.png``        the official strip [albedo | normal | roughness | specular], 8-bit
``*.exr``          (``exr=True``) float32 linear values: albedo, F0, rho; normal as xyz in [-1, 1]
================== ============================================================================

PNGs are 8-bit by default (rounded, not truncated as in the official code), 16-bit with
``bits=16``. "Gamma 2.2" is the plain power curve of the official code, not piecewise sRGB.

:func:`load_maps` reads, returning float32 ``[9, H, W]`` in [-1, 1]:

* our folder (above) and the newer official folder (``dif.png``, ``nom.png``, ``rgh.png``,
  ``spe.png``);
* the official strip ``tex.png`` (4 tiles, or 3 tiles without specular: F0 = 0.04);
* the newer official 2x2 grid ``[[normal, diffuse], [specular, roughness]]`` (a square image);
* a Deschaintre-2018 5-tile PNG ``[render | normal | diffuse | roughness | specular]``;
* a folder of metallic-roughness PBR maps with the usual names (basecolor / albedo / color /
  diff, normal / NormalGL / NormalDX / nor_gl, roughness / rough, metallic / metalness / metal,
  specular, or Poly Haven's packed ``arm``), such as the shared ambientCG / Poly Haven /
  3dtextures library, whose ``index.csv`` gives each material's normal convention;
* a float ``.npy`` / ``.npz`` of the tensor (``[9, H, W]`` or ``[1, 9, H, W]``).
"""

from __future__ import annotations

import csv
import logging
import os
import re
from pathlib import Path

import numpy as np

from .errors import MapsError
from .fileio import IMAGE_EXTENSIONS, read_image, resize, write_image, write_json
from .maps import (
    ALBEDO,
    DIELECTRIC_F0,
    FULL_RANGE,
    GAMMA,
    MAP_NAMES,
    NORMAL,
    ROUGHNESS,
    SPECULAR,
    Clamps,
    check_maps,
    clamp,
    decode,
    encode,
    from_linear,
    from_metallic_roughness,
    normal_from_rgb,
    normal_from_xy,
    normal_to_rgb,
    srgb_to_linear,
)
from .outputs import refuse_incomplete

log = logging.getLogger(__name__)

MAP_FILES = MAP_NAMES      # albedo.png, normal.png, roughness.png, specular.png
FORMAT_NAME = "mgan-maps"


# --------------------------------------------------------------------------------------------
# Writing


def maps_to_images(maps: np.ndarray, clamps: Clamps | None = FULL_RANGE) -> dict:
    """The four display images of a material, each float32 ``[3, H, W]`` in [0, 1].

    albedo, roughness and specular are (t + 1) / 2 (gamma 2.2 encoded); normal is
    (n + 1) / 2 of the decoded unit normal.
    """
    t = check_maps(maps)
    if t.ndim == 4:
        if t.shape[0] != 1:
            raise MapsError(f"expected one material, found {t.shape[0]}")
        t = t[0]
    if clamps is not None:
        t = clamp(t, clamps)
    enc = np.clip((t + 1.0) * 0.5, 0.0, 1.0)
    normal = normal_from_xy(t[NORMAL])
    return {
        "albedo": enc[ALBEDO],
        "normal": normal_to_rgb(normal),
        "roughness": np.repeat(enc[ROUGHNESS], 3, axis=0),
        "specular": enc[SPECULAR],
    }


def tex_strip(maps: np.ndarray, clamps: Clamps | None = FULL_RANGE) -> np.ndarray:
    """The official strip [albedo | normal | roughness | specular]: float32 ``[3, H, 4W]``."""
    imgs = maps_to_images(maps, clamps)
    return np.concatenate([imgs[k] for k in MAP_FILES], axis=2)


def save_maps(out_dir: str | os.PathLike, maps: np.ndarray, *, bits: int = 8,
              exr: bool = False, clamps: Clamps | None = FULL_RANGE) -> Path:
    """Write a material as our map folder (see the module docstring for each file's encoding).

    Args:
        out_dir: folder to write (created).
        maps: ``[9, H, W]`` or ``[1, 9, H, W]`` in [-1, 1].
        bits: 8 or 16 bits per channel for the four map PNGs (``tex.png`` is always 8-bit).
        exr: also write ``albedo.exr``, ``normal.exr``, ``roughness.exr``, ``specular.exr``
            with float32 linear values.
        clamps: ranges applied before writing (the generator output is unbounded).

    Returns:
        the folder.
    """
    if bits not in (8, 16):
        raise MapsError(f"save_maps: bits must be 8 or 16, found {bits}")
    out = Path(out_dir)
    imgs = maps_to_images(maps, clamps)
    for name in MAP_FILES:
        img = imgs[name][:1] if name == "roughness" else imgs[name]
        write_image(out / f"{name}.png", img, bits=bits)
    write_image(out / "tex.png", tex_strip(maps, clamps), bits=8)
    files = {
        "albedo.png": "diffuse albedo, gamma 2.2 encoded ((t+1)/2 = albedo_linear^(1/2.2))",
        "normal.png": "tangent-space unit normal as (n+1)/2, OpenGL convention (+Y up)",
        "roughness.png": "roughness, grey, gamma 2.2 encoded ((t+1)/2 = rho^(1/2.2)); "
                         "GGX alpha = rho^2",
        "specular.png": "specular albedo (Schlick F0), gamma 2.2 encoded ((t+1)/2)",
        "tex.png": "official strip [albedo | normal | roughness | specular], 8-bit",
    }
    if exr:
        t = check_maps(maps).reshape(9, *np.shape(maps)[-2:])
        d = decode(t, clamps)
        write_image(out / "albedo.exr", d.albedo)
        write_image(out / "normal.exr", d.normal)
        write_image(out / "roughness.exr", d.roughness)
        write_image(out / "specular.exr", d.specular)
        files.update({
            "albedo.exr": "diffuse albedo, linear float32",
            "normal.exr": "unit normal xyz in [-1, 1], float32, +Y up",
            "roughness.exr": "roughness rho, linear float32 (GGX alpha = rho^2)",
            "specular.exr": "specular albedo F0, linear float32",
        })
    write_json(out / "maps.json", {
        "format": FORMAT_NAME, "format_version": 1, "bits": bits,
        "resolution": list(np.shape(maps)[-2:]), "gamma": GAMMA,
        "clamps": clamps.to_dict() if clamps is not None else None, "files": files,
    })
    return out


# --------------------------------------------------------------------------------------------
# Reading


def _gray(img: np.ndarray) -> np.ndarray:
    return img.mean(axis=0, keepdims=True) if img.shape[0] == 3 else img[:1]


def _from_encoded_tiles(albedo, normal_rgb, rough, spec, convention="opengl") -> np.ndarray:
    """Tiles stored as (t+1)/2 (official encoding) -> map tensor."""
    n = normal_from_rgb(normal_rgb, convention)
    t = np.concatenate([
        albedo * 2.0 - 1.0,
        n[0:2],
        _gray(rough) * 2.0 - 1.0,
        spec * 2.0 - 1.0,
    ], axis=0)
    return np.clip(t, -1.0, 1.0).astype(np.float32)


def _split_tiles(img: np.ndarray, count: int, where: str) -> list[np.ndarray]:
    c, h, w = img.shape
    if w % count:
        raise MapsError(f"{where}: width {w} is not {count} tiles of equal size")
    s = w // count
    return [img[:, :, i * s:(i + 1) * s] for i in range(count)]


def _load_image_maps(path: Path) -> np.ndarray:
    img = read_image(path, MapsError)
    _, h, w = img.shape
    where = str(path)
    if w == 4 * h:                           # official strip
        a, n, r, s = _split_tiles(img, 4, where)
        return _from_encoded_tiles(a, n, r, s)
    if w == 3 * h:                           # official strip without specular
        a, n, r = _split_tiles(img, 3, where)
        spec = np.full_like(a, DIELECTRIC_F0 ** (1 / GAMMA))
        return _from_encoded_tiles(a, n, r, spec)
    if w == 5 * h:                           # Deschaintre 2018: render | n | d | r | s
        _, n, d, r, s = _split_tiles(img, 5, where)
        # roughness tile: linear rho (their renderer squares it); diffuse/specular gamma 2.2
        rho = _gray(r)
        return np.concatenate([d * 2 - 1, normal_from_rgb(n)[0:2],
                               from_linear(rho), s * 2 - 1]).clip(-1, 1).astype(np.float32)
    if w == h and h % 2 == 0 and _looks_like_normal_map(img[:, :h // 2, :h // 2]):
        s = h // 2                           # newer official 2x2 grid
        nom, dif = img[:, :s, :s], img[:, :s, s:]
        spe, rgh = img[:, s:, :s], img[:, s:, s:]
        return _from_encoded_tiles(dif, nom, rgh, spe)
    raise MapsError(f"{where}: cannot tell the map layout from a {w}x{h} image (expected a "
                    f"strip of 4 (or 3) square tiles, a 2x2 grid with the normal map top-left, "
                    f"or a Deschaintre 5-tile image)")


def _looks_like_normal_map(tile: np.ndarray) -> bool:
    """A tangent-space normal map is bluish: mean z well above 0, mean x and y near 0."""
    n = tile.reshape(3, -1).mean(axis=1) * 2.0 - 1.0
    return bool(n[2] > 0.5 and abs(n[0]) < 0.3 and abs(n[1]) < 0.3)


def _load_array_maps(path: Path) -> np.ndarray:
    try:
        data = np.load(path, allow_pickle=False)
        if isinstance(data, np.lib.npyio.NpzFile):
            with data:
                keys = list(data.keys())
                key = "maps" if "maps" in keys else (keys[0] if len(keys) == 1 else None)
                if key is None:
                    raise MapsError(f"{path}: expected an array named 'maps', found {keys}")
                arr = data[key]
        else:
            arr = data
    except MapsError:
        raise
    except Exception as e:  # truncated or zero-byte files: BadZipFile, EOFError, ValueError...
        raise MapsError(f"{path}: not a readable numpy file ({type(e).__name__}: "
                        f"{e or 'truncated or empty'})") from None
    if arr.ndim == 4 and arr.shape[0] == 1:
        arr = arr[0]
    arr = check_maps(arr, str(path))
    if arr.ndim != 3:
        raise MapsError(f"{path}: expected one material [9, H, W], found {list(arr.shape)}")
    if arr.min() < -1.001 or arr.max() > 1.001:
        log.warning("%s: values outside [-1, 1] (%.3f..%.3f) are clamped", path, arr.min(),
                    arr.max())
    return np.clip(arr, -1.0, 1.0).astype(np.float32)


# role -> regular expression over lower-cased file stems split into tokens
_ROLE_PATTERNS = {
    "color": r"(basecolou?r|albedo|colou?r|diff|diffuse|col)",
    "normal": r"(normal|normalgl|normaldx|nor|nrm|norm|normalmap)",
    "rough": r"(roughness|rough|rgh|roughnessmap)",
    "metal": r"(metallic|metalness|metal|metallicmap)",
    "spec": r"(specular|spec)",
    "arm": r"(arm)",
}


def _tokens(stem: str) -> list[str]:
    return [t for t in re.split(r"[^a-z0-9]+", re.sub(r"([a-z])([A-Z])", r"\1_\2", stem).lower())
            if t]


_NOISE_TOKENS = re.compile(r"^(\d+k|\d+|png|jpe?g|webp|exr|tiff?|gl|dx|opengl|directx)$")


def _find_role(files: list[Path], role: str) -> Path | None:
    """The file whose last meaningful name token names ``role`` (material names may contain
    role words, as in ``Metal_Pierced_001b_4K_basecolor``, so only the last token counts)."""
    pat = re.compile(_ROLE_PATTERNS[role] + r"$")
    hits = []
    for f in files:
        toks = [t for t in _tokens(f.stem) if not _NOISE_TOKENS.match(t)]
        if toks and pat.match(toks[-1]):
            hits.append(f)
    hits.sort(key=lambda p: (p.suffix.lower() not in (".png", ".exr"), p.name))
    return hits[0] if hits else None


def _normal_convention(folder: Path, normal_file: Path, default: str) -> str:
    toks = _tokens(normal_file.stem)
    if "dx" in toks or "normaldx" in toks or "directx" in toks:
        return "directx"
    if "gl" in toks or "normalgl" in toks or "opengl" in toks:
        return "opengl"
    # the shared material library: index.csv two levels up lists each material's convention
    for index in (folder.parent / "index.csv", folder.parent.parent / "index.csv"):
        if index.is_file():
            with open(index, newline="", encoding="utf-8") as f:
                for row in csv.DictReader(f):
                    if row.get("material") == folder.name:
                        conv = (row.get("normal_convention") or "").lower()
                        if conv in ("opengl", "directx"):
                            return conv
    return default


def _load_pbr_folder(folder: Path, normal_convention: str) -> np.ndarray:
    files = [p for p in sorted(folder.iterdir())
             if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS]
    color = _find_role(files, "color")
    normal = _find_role(files, "normal")
    rough = _find_role(files, "rough")
    metal = _find_role(files, "metal")
    spec = _find_role(files, "spec")
    arm = _find_role(files, "arm")
    missing = [name for name, f in (("base colour", color), ("normal", normal)) if f is None]
    if rough is None and arm is None:
        missing.append("roughness")
    if missing:
        raise MapsError(f"{folder}: not a map folder: no {', '.join(missing)} map found among "
                        f"{[f.name for f in files] or 'no image files'}")
    base = read_image(color, MapsError)
    size = base.shape[1:]

    def same_size(img, f):
        if img.shape[1:] != size:
            log.info("%s: %dx%d resized to the base colour's %dx%d", f.name, img.shape[2],
                     img.shape[1], size[1], size[0])
            img = resize(img, size)
        return img

    n_img = same_size(read_image(normal, MapsError), normal)
    normal_vec = normal_from_rgb(n_img, _normal_convention(folder, normal, normal_convention))
    arm_img = same_size(read_image(arm, MapsError), arm) if arm is not None else None
    if rough is not None:
        r = _gray(same_size(read_image(rough, MapsError, channels=None), rough))
    else:
        r = arm_img[1:2]
    if metal is not None:
        m = _gray(same_size(read_image(metal, MapsError, channels=None), metal))
    elif arm_img is not None:
        m = arm_img[2:3]
    else:
        m = None
    if spec is not None and metal is None:
        # specular workflow: base colour is the diffuse albedo, specular is F0 (sRGB-encoded)
        s = same_size(read_image(spec, MapsError), spec)
        return encode(srgb_to_linear(base), normal_vec, r, srgb_to_linear(s))
    return from_metallic_roughness(base, m, r, normal_vec)


def load_maps(path: str | os.PathLike, resolution: int | None = None, *,
              normal_convention: str = "opengl") -> np.ndarray:
    """Read a material in any supported layout (see the module docstring).

    Args:
        path: a folder of maps, an image file with tiles, or a ``.npy`` / ``.npz``.
        resolution: resize (area when shrinking, Lanczos otherwise) to a square of this side;
            non-square maps are centre-cropped to a square first. ``None`` keeps the size.
        normal_convention: convention of normal maps whose name and index do not say.

    Returns:
        float32 ``[9, H, W]`` in [-1, 1].

    Raises:
        MapsError: missing or unreadable file, unknown layout, wrong tile count.
    """
    path = Path(path)
    refuse_incomplete(path, MapsError)
    if path.is_dir():
        if all((path / f"{n}.png").is_file() for n in MAP_FILES):
            a, n, r, s = (read_image(path / f"{k}.png", MapsError) for k in MAP_FILES)
            t = _from_encoded_tiles(a, n, r, s)
        elif all((path / f"{n}.png").is_file() for n in ("dif", "nom", "rgh", "spe")):
            a, n, r, s = (read_image(path / f"{k}.png", MapsError)
                          for k in ("dif", "nom", "rgh", "spe"))
            t = _from_encoded_tiles(a, n, r, s)
        elif (path / "tex.png").is_file() and not any(
                (path / f"{n}.png").is_file() for n in MAP_FILES):
            t = _load_image_maps(path / "tex.png")
        else:
            t = _load_pbr_folder(path, normal_convention)
    elif path.is_file():
        suffix = path.suffix.lower()
        if suffix in (".npy", ".npz"):
            t = _load_array_maps(path)
        elif suffix in IMAGE_EXTENSIONS:
            t = _load_image_maps(path)
        else:
            raise MapsError(f"{path}: unknown map file type {suffix!r} (expected an image, "
                            f".npy or .npz, or a folder)")
    else:
        raise MapsError(f"{path}: no such file or folder")
    check_maps(t, str(path))     # NaN from an EXR file: named here, not later as "maps"
    if t.shape[1] != t.shape[2]:
        s = min(t.shape[1:])
        y0, x0 = (t.shape[1] - s) // 2, (t.shape[2] - s) // 2
        log.info("%s: non-square %dx%d maps centre-cropped to %d", path, t.shape[2],
                 t.shape[1], s)
        t = t[:, y0:y0 + s, x0:x0 + s]
    if resolution is not None and t.shape[1] != resolution:
        t = np.clip(resize(t, (resolution, resolution)), -1.0, 1.0)
    return np.ascontiguousarray(t, dtype=np.float32)
