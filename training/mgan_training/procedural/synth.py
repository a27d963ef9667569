"""Drawing materials: synthesize a family at a size, choose a family, sample a random material."""

from __future__ import annotations

import numpy as np

from mgan_runtime.maps import encode

from .families import BUILDERS
from .fields import normals_from_height
from .materials import FAMILIES, Material


def synthesize_material(family: str, size: int, rng: np.random.Generator) -> Material:
    """Synthesize one material of a family, keeping its height field and masks.

    Args:
        family: one of :data:`FAMILIES`.
        size: side S in pixels (>= 16).
        rng: the random generator; the result depends on it only.

    Returns:
        :class:`Material` with ``maps`` float32 ``[9, S, S]`` in [-1, 1].

    Raises:
        ValueError: unknown family or size below 16.
    """
    if family not in BUILDERS:
        raise ValueError(f"unknown procedural family {family!r}; expected one of {FAMILIES}")
    if int(size) != size or size < 16:
        raise ValueError(f"procedural size must be an integer >= 16, found {size}")
    size = int(size)
    L = BUILDERS[family](rng, size)
    f32 = np.float32
    L.albedo, L.height, L.rough = (np.asarray(a, f32) for a in (L.albedo, L.height, L.rough))
    L.spec = np.asarray(L.spec, f32)
    pitch = L.width_cm / size
    normal = normals_from_height(L.height, pitch, L.strength)             # [3, S, S]
    spec = L.spec if L.spec.ndim == 3 else np.broadcast_to(L.spec[None], (3, size, size))
    maps = encode(np.clip(L.albedo, 0.0, 1.0),
                    normal,
                    np.clip(L.rough, 0.0, 1.0)[None],
                    np.clip(spec, 0.0, 1.0))                              # [9, S, S]
    params = dict(L.params, strength=float(L.strength))
    return Material(family=family, maps=np.ascontiguousarray(maps, np.float32),
                    height=np.ascontiguousarray(L.height, np.float32),
                    width_cm=float(L.width_cm), masks=L.masks, params=params)


def synthesize(family: str, size: int, rng: np.random.Generator) -> np.ndarray:
    """Synthesize one material of a family.

    Args:
        family: one of :data:`FAMILIES`.
        size: side S in pixels (>= 16).
        rng: the random generator; the result depends on it only.

    Returns:
        float32 ``[9, S, S]`` in [-1, 1] (the maps contract of ``mgan_runtime.maps``).
    """
    return synthesize_material(family, size, rng).maps


def choose_family(rng: np.random.Generator, families=None) -> str:
    """Draw a family name uniformly from ``families`` (default :data:`FAMILIES`)."""
    fams = tuple(FAMILIES if families is None else families)
    unknown = [f for f in fams if f not in BUILDERS]
    if not fams or unknown:
        raise ValueError(f"procedural families: expected a non-empty subset of {FAMILIES}, "
                         f"found {list(fams)}")
    return fams[int(rng.integers(len(fams)))]


def sample_material(size: int, seed, family: str | None = None) -> np.ndarray:
    """The material of a seed: same seed, same bytes.

    Args:
        size: side S in pixels.
        seed: an int, a sequence of ints or a ``np.random.SeedSequence``.
        family: a family name, or ``None`` to draw one from the seed.

    Returns:
        float32 ``[9, S, S]`` in [-1, 1].
    """
    rng = np.random.default_rng(seed)
    fam = choose_family(rng) if family is None else family
    return synthesize(fam, size, rng)
