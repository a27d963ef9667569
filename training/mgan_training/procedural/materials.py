"""The procedural families, the Material record and the specular F0 of dielectrics and metals."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FAMILIES = (
    "tiles",
    "bricks",
    "wood",
    "stone",
    "noise",
    "scratched_metal",
    "brushed_metal",
    "fabric",
    "leather",
    "plaster",
    "paint",
)


METAL_FAMILIES = ("scratched_metal", "brushed_metal")          # metal everywhere


MIXED_FAMILIES = ("paint",)                                     # paint chipped off metal, maybe


DIELECTRIC_FAMILIES = tuple(f for f in FAMILIES if f not in METAL_FAMILIES + MIXED_FAMILIES)


# Schlick F0 (linear RGB) of polished metals, rounded from published measurements.
METAL_F0 = {
    "silver": (0.97, 0.96, 0.91),
    "aluminium": (0.91, 0.92, 0.92),
    "iron": (0.56, 0.57, 0.58),
    "steel": (0.63, 0.62, 0.60),
    "chromium": (0.55, 0.56, 0.55),
    "nickel": (0.66, 0.61, 0.53),
    "titanium": (0.54, 0.50, 0.45),
    "copper": (0.95, 0.64, 0.54),
    "gold": (1.00, 0.71, 0.29),
    "brass": (0.91, 0.78, 0.42),
    "bronze": (0.80, 0.60, 0.40),
    "zinc": (0.66, 0.68, 0.70),
}


_COMMON_METALS = ("aluminium", "steel", "iron", "chromium", "nickel", "zinc")  # drawn 2x as often


@dataclass(frozen=True)
class Material:
    """One synthesized material with the intermediate fields it was made from.

    Attributes:
        family: the family name (one of :data:`FAMILIES`).
        maps: float32 ``[9, S, S]`` in [-1, 1], the map tensor.
        height: float32 ``[S, S]`` height field in cm the normals were derived from.
        width_cm: physical width of the patch (cm); the pixel pitch is ``width_cm / S``.
        masks: named float32 ``[S, S]`` masks in [0, 1] (``"grout"``, ``"scratch"``, ...).
        params: the scalar choices made (variant, metal, direction, ...), for tests and logs.
    """

    family: str
    maps: np.ndarray
    height: np.ndarray
    width_cm: float
    masks: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)


def dielectric_f0(rng: np.random.Generator, lo: float = 0.02, hi: float = 0.06) -> float:
    """A grey dielectric F0 drawn uniformly in ``[lo, hi]``."""
    return float(rng.uniform(lo, hi))


def metal_f0(rng: np.random.Generator) -> tuple[str, np.ndarray]:
    """A measured metal (common ones drawn twice as often): its name and a varied F0 ``[3]``."""
    names = list(METAL_F0) + list(_COMMON_METALS)
    name = names[int(rng.integers(len(names)))]
    f0 = np.array(METAL_F0[name], np.float32) * rng.uniform(0.9, 1.02)
    f0 = f0 * (1.0 + 0.03 * rng.uniform(-1, 1, 3))              # small tint spread
    return name, np.clip(f0, 0.2, 1.0).astype(np.float32)
