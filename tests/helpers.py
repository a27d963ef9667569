"""Test helpers shared by several test files (importable: tests/ is on pytest's pythonpath)."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from mgan_runtime.capture import Capture, grid_views, save_capture

REPO = Path(__file__).resolve().parents[1]
# vendored with the tests: a few CC0 materials of the shared library, downscaled to 128 px
# (tests/data/README.md says where they come from)
MATERIALS = REPO / "tests" / "data" / "materials"
# beside the repository on the project's machines and in CI, absent from a plain clone
SHARED = REPO.parent / "shared" / "data"
YELLOW_BOX = SHARED / "captures" / "yellow_box"
SHARED_MATERIALS = SHARED / "materials"
FORMATS = SHARED / "formats"


def require_shared(*paths):
    """Skip the calling test with one line naming the first missing path of ``../shared``.

    Under ``MGAN_REQUIRE_SHARED=1`` (set by ``.ci/run``, which has ``../shared``) a missing
    path fails the test instead, so that CI never skips a test that is meant to run there.
    """
    for p in map(Path, paths):
        if not p.exists():
            message = f"needs {os.path.relpath(p, REPO)} (the shared data beside the repository)"
            if os.environ.get("MGAN_REQUIRE_SHARED") == "1":
                pytest.fail(message + ", required here (MGAN_REQUIRE_SHARED=1)", pytrace=False)
            pytest.skip(message)


def needs_shared(*paths):
    """Marker: the test runs only where every path exists (see :func:`require_shared`)."""
    return pytest.mark.needs_shared(*paths)


def random_maps(rng, n=1, size=32, dtype=np.float32):
    """Smooth-ish random maps in the valid range (roughness in the paper clamp)."""
    m = rng.uniform(-0.9, 0.9, (n, 9, size, size))
    m[:, 5] = rng.uniform(-0.25, 0.95, (n, size, size))
    m[:, 3:5] *= 0.6
    return m.astype(dtype)


def yellow_box_geometry():
    require_shared(YELLOW_BOX / "optim_latent_256.json")
    d = json.loads((YELLOW_BOX / "optim_latent_256.json").read_text())
    return (np.array(d["camera_pos"]), np.array(d["light_pos"]),
            np.array(d["light_pow"], float), float(d["im_size"]))


def toy_fit_inputs(root: Path) -> dict:
    """A toy checkpoint (``ckpt``) and a 9-view 32 px synthetic capture of its mean material
    (``capture``, 16-bit, the 3x3 grid) under ``root``: tiny inputs for mgan-fit runs."""
    # torch (about 1.7 s to import) only for the tests that fit: every test file imports this
    # module, the torch-free ones included
    import torch

    from mgan_training.checkpoint import save_checkpoint
    from mgan_training.networks import toy_generator
    from mgan_training.render import render_flash
    G = toy_generator()
    ckpt = save_checkpoint(root / "toy.pt", G=G)
    pos = grid_views()
    with torch.no_grad():
        maps = G.synthesis(G.w_avg.reshape(1, 1, -1).expand(1, G.config.num_ws, -1),
                           G.make_noise(1, "zero"))
        imgs = render_flash(maps, pos, pos, [1500.0] * 3, 6.848).numpy()
    cap = save_capture(root / "cap", Capture(imgs, pos, pos, [1500.0] * 3, 6.848), bits=16)
    return {"ckpt": ckpt, "capture": cap, "root": root}


def frame_ratios(maps) -> np.ndarray:
    """Per channel of ``maps [C, R, R]`` (or ``[1, C, R, R]``): how far the border lines' means
    (first and last row and column) lie from the median of the inside lines' means (at least
    1/8 of the side from the edges), over the 99th percentile of the inside lines' own distances
    from it (at least 0.01). About 1 or less for a crop of a material; a zero-padded
    generator's rim, a lighter or darker frame, scores about 5-17."""
    m = np.asarray(maps, np.float64)
    m = m.reshape(-1, *m.shape[-2:])
    k = m.shape[-1] // 8
    out = []
    for c in m:
        rows, cols = c.mean(axis=1), c.mean(axis=0)
        inside = np.concatenate([rows[k:-k], cols[k:-k]])
        med = np.median(inside)
        spread = max(float(np.percentile(np.abs(inside - med), 99)), 0.01)
        edge = max(abs(rows[0] - med), abs(rows[-1] - med), abs(cols[0] - med), abs(cols[-1] - med))
        out.append(edge / spread)
    return np.asarray(out)
