"""Test helpers shared by several test files (importable: tests/ is on pytest's pythonpath)."""

from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
YELLOW_BOX = SHARED / "captures" / "yellow_box"
MATERIALS = SHARED / "materials"
FORMATS = SHARED / "formats"


def random_maps(rng, n=1, size=32, dtype=np.float32):
    """Smooth-ish random maps in the valid range (roughness in the paper clamp)."""
    m = rng.uniform(-0.9, 0.9, (n, 9, size, size))
    m[:, 5] = rng.uniform(-0.25, 0.95, (n, size, size))
    m[:, 3:5] *= 0.6
    return m.astype(dtype)


def yellow_box_geometry():
    import json
    d = json.loads((YELLOW_BOX / "optim_latent_256.json").read_text())
    return (np.array(d["camera_pos"]), np.array(d["light_pos"]),
            np.array(d["light_pow"], float), float(d["im_size"]))
