"""The 9-channel SVBRDF map tensor: layout, encoding, decoding and conversions.

A material is a float32 tensor ``maps`` of shape ``[N, 9, H, W]`` (or ``[9, H, W]``) with values
in [-1, 1], the generator's output space:

====== ===================== ==========================================================
ch     meaning               decoding (t = value)
====== ===================== ==========================================================
0-2    diffuse albedo RGB    linear = ((t + 1) / 2) ** 2.2
3-4    normal x, y           n = normalize(x, y, sqrt(1 - clamp(x^2 + y^2, 0, 1 - 1e-6)))
5      roughness             rho = ((t + 1) / 2) ** 2.2, GGX alpha = rho ** 2
6-8    specular albedo RGB   Schlick F0, linear = ((t + 1) / 2) ** 2.2
====== ===================== ==========================================================

+x is right (increasing column), +y is up (row 0 is +y, the OpenGL normal-map convention), +z
points out of the plane towards the camera. The generator has no output activation, so values
are clamped with :class:`Clamps` before decoding.

Everything here works on numpy arrays; the torch twin in ``mgan_training.render`` imports the
constants (slices, gamma, clamps) from this module so that both sides share one definition.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import MapsError

NUM_CHANNELS = 9
ALBEDO = slice(0, 3)
NORMAL = slice(3, 5)
ROUGHNESS = slice(5, 6)
SPECULAR = slice(6, 9)
CHANNEL_LAYOUT = {
    "albedo": [0, 1, 2],
    "normal_xy": [3, 4],
    "roughness": [5],
    "specular": [6, 7, 8],
}
MAP_NAMES = ("albedo", "normal", "roughness", "specular")  # the four maps, in file/sheet order
GAMMA = 2.2                  # the official code's plain power curve (not piecewise sRGB)
NORMAL_XY2_MAX = 1.0 - 1e-6  # clamp of x^2 + y^2 before sqrt, as the official decoder
NORMAL_Z2_MIN = 1e-6         # the same clamp seen from z: z^2 = max(1 - x^2 - y^2, 1e-6)
DIELECTRIC_F0 = 0.04         # specular albedo of a dielectric in metallic-roughness workflows


@dataclass(frozen=True)
class Clamps:
    """Value ranges (in the [-1, 1] encoded space) applied after the generator.

    The defaults are those of the paper-era code; the newer public code used
    ``roughness=(-0.5, 0.5)`` (see :data:`NEW_CODE_CLAMPS`).
    """

    albedo: tuple[float, float] = (-1.0, 1.0)     # diffuse albedo, channels 0-2
    normal: tuple[float, float] = (-1.0, 1.0)     # normal x, y, channels 3-4
    roughness: tuple[float, float] = (-0.3, 1.0)  # roughness, channel 5: rho in [0.0993, 1]
    specular: tuple[float, float] = (-1.0, 1.0)   # specular albedo, channels 6-8

    def __post_init__(self):
        for name in MAP_NAMES:
            v = getattr(self, name)
            try:
                lo, hi = (float(x) for x in v)
            except (TypeError, ValueError):
                raise MapsError(f"clamps {name}: expected [lo, hi], found {v!r}") from None
            if not (-1.0 <= lo < hi <= 1.0):
                raise MapsError(f"clamps {name}: need -1 <= lo < hi <= 1, found [{lo}, {hi}]")

    def to_dict(self) -> dict:
        return {k: list(v) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: dict) -> Clamps:
        """Clamps from ``{"albedo": [lo, hi], ...}`` (all four ranges).

        Raises:
            MapsError: another key set, ranges that are not two numbers with
                ``-1 <= lo < hi <= 1``.
        """
        keys = MAP_NAMES
        if not isinstance(d, dict) or sorted(d) != sorted(keys):
            raise MapsError(f"clamps: expected the ranges {list(keys)}, found "
                            f"{sorted(d) if isinstance(d, dict) else d!r}")
        vals = {}
        for k in keys:
            v = d[k]
            if not (isinstance(v, (list, tuple)) and len(v) == 2 and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
                raise MapsError(f"clamps {k}: expected [lo, hi], found {v!r}")
            vals[k] = (float(v[0]), float(v[1]))
        return cls(**vals)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-channel lower and upper bounds, each float32 ``[9]``."""
        lo = np.empty(NUM_CHANNELS, np.float32)
        hi = np.empty(NUM_CHANNELS, np.float32)
        for sl, (a, b) in ((ALBEDO, self.albedo), (NORMAL, self.normal),
                           (ROUGHNESS, self.roughness), (SPECULAR, self.specular)):
            lo[sl], hi[sl] = a, b
        return lo, hi


PAPER_CLAMPS = Clamps()
NEW_CODE_CLAMPS = Clamps(roughness=(-0.5, 0.5))
FULL_RANGE = Clamps(roughness=(-1.0, 1.0))
# the named presets of the command-line tools' --clamps
CLAMP_PRESETS = {"paper": PAPER_CLAMPS, "new": NEW_CODE_CLAMPS, "full": FULL_RANGE}


@dataclass(frozen=True)
class DecodedMaps:
    """Physical quantities of a material, each ``[N, C, H, W]`` float32 (or without N)."""

    albedo: np.ndarray     # [N, 3, H, W] linear diffuse albedo in [0, 1]
    normal: np.ndarray     # [N, 3, H, W] unit normal, z >= 0
    roughness: np.ndarray  # [N, 1, H, W] linear roughness rho in [0, 1]
    alpha: np.ndarray      # [N, 1, H, W] GGX alpha = rho^2
    specular: np.ndarray   # [N, 3, H, W] linear Schlick F0 in [0, 1]


def check_maps(maps: np.ndarray, name: str = "maps") -> np.ndarray:
    """Validate a map tensor and return it as float32.

    Args:
        maps: ``[N, 9, H, W]`` or ``[9, H, W]``.
        name: what to call the tensor in the error message (a file name, say).

    Raises:
        MapsError: wrong rank, channel count, or non-finite values.
    """
    maps = np.asarray(maps)
    if maps.ndim not in (3, 4) or maps.shape[-3] != NUM_CHANNELS:
        raise MapsError(f"{name}: expected a map tensor [N, 9, H, W] or [9, H, W], "
                        f"found shape {list(maps.shape)}")
    if not np.issubdtype(maps.dtype, np.floating):
        raise MapsError(f"{name}: expected float values in [-1, 1], found dtype {maps.dtype}")
    if not np.all(np.isfinite(maps)):
        raise MapsError(f"{name}: contains NaN or infinite values")
    # float64 is kept (gradient checks); everything else becomes float32
    return maps if maps.dtype == np.float64 else maps.astype(np.float32, copy=False)


def clamp(maps: np.ndarray, clamps: Clamps = PAPER_CLAMPS) -> np.ndarray:
    """Clamp each channel group to its range. Shape is kept (``[..., 9, H, W]``)."""
    lo, hi = clamps.bounds()
    shape = (NUM_CHANNELS, 1, 1)
    return np.clip(maps, lo.reshape(shape).astype(maps.dtype), hi.reshape(shape).astype(maps.dtype))


def to_linear(t: np.ndarray) -> np.ndarray:
    """Encoded value in [-1, 1] -> linear quantity ((t + 1) / 2) ** 2.2 (no clamping)."""
    return np.power(np.clip((t + 1.0) * 0.5, 0.0, None), t.dtype.type(GAMMA))


def from_linear(v: np.ndarray) -> np.ndarray:
    """Linear quantity in [0, 1] -> encoded value 2 * v ** (1 / 2.2) - 1."""
    return (2.0 * np.power(np.clip(v, 0.0, None), 1.0 / GAMMA) - 1.0).astype(np.float32)


def normal_z2(r2: np.ndarray) -> np.ndarray:
    """z^2 of the decoded normal before it is normalized, from ``r2 = x^2 + y^2``.

    This is the official ``1 - clamp(r2, 0, 1 - 1e-6)``, computed as ``max(1 - r2, 1e-6)``:
    the same value, but exact in float32 for grazing normals (r2 >= 1), where float32's
    ``1 - 1e-6`` (0.99999899) would make z 0.7 % too large and n.l, close to 0 there, wrong.
    The renderers decode through this function.
    """
    return np.maximum(1 - r2, NORMAL_Z2_MIN)


def normal_from_xy(xy: np.ndarray) -> np.ndarray:
    """Unit normal ``[..., 3, H, W]`` from the encoded x, y channels ``[..., 2, H, W]``:
    ``normalize(x, y, sqrt(normal_z2(x^2 + y^2)))``."""
    x = xy[..., 0:1, :, :]
    y = xy[..., 1:2, :, :]
    z = np.sqrt(normal_z2(x * x + y * y))
    n = np.concatenate([x, y, z], axis=-3)
    return n / np.linalg.norm(n, axis=-3, keepdims=True)


def normal_parts(x: np.ndarray, y: np.ndarray):
    """:func:`normal_from_xy` with what the renderer's backward pass reuses (the same normal
    to float rounding: it scales by ``1 / |(x, y, z)|`` instead of dividing by the norm).

    Args:
        x, y: the encoded normal channels, ``[..., 1, H, W]`` each.

    Returns:
        ``(nx, ny, nz, z, inv_len)``: the unit normal's components, the unnormalized
        ``z = sqrt(normal_z2(x^2 + y^2))`` and ``1 / |(x, y, z)|``.
    """
    r2 = x * x + y * y
    z2 = normal_z2(r2)
    z = np.sqrt(z2)
    inv_len = 1 / np.sqrt(r2 + z2)
    return x * inv_len, y * inv_len, z * inv_len, z, inv_len


def decode(maps: np.ndarray, clamps: Clamps | None = FULL_RANGE) -> DecodedMaps:
    """Decode a map tensor to physical quantities.

    Args:
        maps: ``[N, 9, H, W]`` or ``[9, H, W]`` in [-1, 1].
        clamps: ranges applied first; ``None`` skips clamping (values must then be >= -1).

    Returns:
        :class:`DecodedMaps` with the same leading dimensions as ``maps`` (float32, or
        float64 for float64 input).
    """
    maps = check_maps(maps)
    t = clamp(maps, clamps) if clamps is not None else maps
    rough = to_linear(t[..., ROUGHNESS, :, :])
    return DecodedMaps(
        albedo=to_linear(t[..., ALBEDO, :, :]),
        normal=normal_from_xy(t[..., NORMAL, :, :]),
        roughness=rough,
        alpha=rough * rough,
        specular=to_linear(t[..., SPECULAR, :, :]),
    )


def encode(albedo: np.ndarray, normal: np.ndarray, roughness: np.ndarray,
           specular: np.ndarray) -> np.ndarray:
    """Encode physical quantities into the map tensor (inverse of :func:`decode`).

    Args:
        albedo: ``[..., 3, H, W]`` linear diffuse albedo in [0, 1].
        normal: ``[..., 3, H, W]`` normal (normalized here; z < 0 is flipped to the front)
            or ``[..., 2, H, W]`` x, y of a unit normal.
        roughness: ``[..., 1, H, W]`` linear roughness rho in [0, 1] (alpha = rho^2).
        specular: ``[..., 3, H, W]`` linear Schlick F0 in [0, 1].

    Returns:
        float32 ``[..., 9, H, W]`` in [-1, 1].
    """
    normal = np.asarray(normal, np.float32)
    if normal.shape[-3] == 3:
        n = normal.copy()
        n[..., 2:3, :, :] = np.abs(n[..., 2:3, :, :])
        n = n / np.maximum(np.linalg.norm(n, axis=-3, keepdims=True), 1e-12)
        xy = n[..., 0:2, :, :]
    elif normal.shape[-3] == 2:
        xy = normal
    else:
        raise MapsError(f"normal: expected 2 or 3 channels, found {normal.shape[-3]}")
    parts = [from_linear(np.clip(albedo, 0, 1)), np.clip(xy, -1, 1).astype(np.float32),
             from_linear(np.clip(roughness, 0, 1)), from_linear(np.clip(specular, 0, 1))]
    shapes = {p.shape[:-3] + p.shape[-2:] for p in parts}
    if len(shapes) != 1:
        raise MapsError(f"encode: the maps have different sizes: "
                        f"{[list(p.shape) for p in parts]}")
    return np.concatenate(parts, axis=-3).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Colour curves and normal-map conventions


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """Piecewise sRGB decoding (IEC 61966-2-1) of values in [0, 1]."""
    v = np.clip(v, 0.0, 1.0)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(v: np.ndarray) -> np.ndarray:
    """Piecewise sRGB encoding of linear values in [0, 1]."""
    v = np.clip(v, 0.0, 1.0)
    return np.where(v <= 0.0031308, v * 12.92,
                    1.055 * np.power(v, 1 / 2.4) - 0.055).astype(np.float32)


def normal_from_rgb(rgb: np.ndarray, convention: str = "opengl") -> np.ndarray:
    """Tangent-space normal-map pixels ``[..., 3, H, W]`` in [0, 1] -> unit normals (+y up).

    Args:
        rgb: the normal map as stored, (n + 1) / 2.
        convention: ``"opengl"`` (+Y up, ours) or ``"directx"`` (+Y down: green is flipped).
    """
    n = 2.0 * np.asarray(rgb, np.float32) - 1.0
    convention = convention.lower()
    if convention in ("directx", "dx"):
        n[..., 1:2, :, :] *= -1.0
    elif convention not in ("opengl", "gl"):
        raise MapsError(f"normal convention: expected 'opengl' or 'directx', found {convention!r}")
    n[..., 2:3, :, :] = np.maximum(n[..., 2:3, :, :], 1e-3)
    return (n / np.linalg.norm(n, axis=-3, keepdims=True)).astype(np.float32)


def normal_to_rgb(normal: np.ndarray, convention: str = "opengl") -> np.ndarray:
    """Unit normals ``[..., 3, H, W]`` (+y up) -> normal-map pixels (n + 1) / 2 in [0, 1]."""
    n = np.array(normal, np.float32)
    if convention.lower() in ("directx", "dx"):
        n[..., 1:2, :, :] *= -1.0
    return np.clip((n + 1.0) * 0.5, 0.0, 1.0)


def flip_normal_y(maps: np.ndarray) -> np.ndarray:
    """Convert between OpenGL and DirectX normal conventions (negates channel 4)."""
    out = np.array(maps, np.float32)
    out[..., 4, :, :] *= -1.0
    return out


# --------------------------------------------------------------------------------------------
# Metallic-roughness workflow


def from_metallic_roughness(base_color: np.ndarray, metallic: np.ndarray | None,
                            roughness: np.ndarray, normal: np.ndarray,
                            base_color_srgb: bool = True) -> np.ndarray:
    """Convert metallic-roughness maps (glTF / game-engine PBR) to the map tensor.

    diffuse = base * (1 - metallic); F0 = 0.04 * (1 - metallic) + base * metallic; rho = r.

    Args:
        base_color: ``[..., 3, H, W]`` base colour in [0, 1], sRGB-encoded if
            ``base_color_srgb`` (the usual texture convention), else linear.
        metallic: ``[..., 1, H, W]`` metalness in [0, 1], linear; ``None`` for a dielectric.
        roughness: ``[..., 1, H, W]`` perceptual roughness r in [0, 1] (GGX alpha = r^2).
        normal: ``[..., 3, H, W]`` unit normal (+y up) or ``[..., 2, H, W]`` its x, y.

    Returns:
        float32 ``[..., 9, H, W]`` in [-1, 1].
    """
    base = srgb_to_linear(base_color) if base_color_srgb else np.clip(base_color, 0, 1)
    m = np.zeros_like(roughness) if metallic is None else np.clip(metallic, 0, 1)
    albedo = base * (1.0 - m)
    f0 = DIELECTRIC_F0 * (1.0 - m) + base * m
    return encode(albedo, normal, roughness, f0)


def to_metallic_roughness(maps: np.ndarray, clamps: Clamps | None = FULL_RANGE,
                          base_color_srgb: bool = True) -> dict[str, np.ndarray]:
    """Approximate metallic-roughness maps of a material (the inverse of the conversion above).

    Metalness is solved per pixel from the perceived brightness of diffuse and specular, as
    the glTF specular-glossiness to metallic-roughness converter does; exact for materials
    that were made by :func:`from_metallic_roughness`, a least-surprise estimate otherwise.

    Returns:
        dict with ``base_color`` ``[..., 3, H, W]`` (sRGB-encoded if ``base_color_srgb``),
        ``metallic`` ``[..., 1, H, W]``, ``roughness`` ``[..., 1, H, W]`` (perceptual r) and
        ``normal`` ``[..., 3, H, W]``.
    """
    d = decode(maps, clamps)
    diff, spec = d.albedo, d.specular

    def brightness(c):
        w = np.array([0.299, 0.587, 0.114], np.float32).reshape(3, 1, 1)
        return np.sqrt(np.sum(w * c * c, axis=-3, keepdims=True))

    pd, ps = brightness(diff), brightness(spec)
    one_minus_spec = 1.0 - np.max(spec, axis=-3, keepdims=True)
    a = DIELECTRIC_F0
    b = pd * one_minus_spec / (1.0 - a) + ps - 2.0 * a
    c = a - ps
    disc = np.maximum(b * b - 4.0 * a * c, 0.0)
    metal = np.clip((-b + np.sqrt(disc)) / (2.0 * a), 0.0, 1.0)
    # at (or below) the dielectric F0 the pixel is a dielectric, however dark its diffuse
    metal = np.where(ps < a + 1e-3, 0.0, metal).astype(np.float32)
    from_diff = diff * one_minus_spec / (1.0 - a) / np.maximum(1.0 - metal, 1e-4)
    from_spec = (spec - a * (1.0 - metal)) / np.maximum(metal, 1e-4)
    mix = metal * metal
    base = np.clip(from_diff * (1.0 - mix) + from_spec * mix, 0.0, 1.0)
    # Exact inverse for pure dielectrics (the common case): base = diffuse.
    base = np.where(metal <= 0.0, diff, base)
    return {
        "base_color": linear_to_srgb(base) if base_color_srgb else base.astype(np.float32),
        "metallic": metal,
        "roughness": d.roughness,
        "normal": d.normal,
    }
