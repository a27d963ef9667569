"""The committed default model: what mgan-fit and mgan-render pick up without --model."""

import csv
import json

import numpy as np
import pytest
import torch

from mgan_runtime.cli import main
from mgan_runtime.latent import is_wrapped, load_latent
from mgan_runtime.model import Model
from mgan_training.checkpoint import generator_from_checkpoint, load_checkpoint
from mgan_training.digest import weights_digest
from mgan_training.fit.inputs import resolve_model_path
from mgan_training.networks import set_wrap

from helpers import REPO, SHARED_MATERIALS, frame_ratios, needs_shared

DEFAULT = REPO / "models" / "default"


@pytest.fixture(scope="module")
def model():
    path = resolve_model_path(None)
    ckpt = load_checkpoint(path)
    G = generator_from_checkpoint(ckpt, source=str(path)).eval().requires_grad_(False)
    return path, ckpt, G


def test_default_model_is_the_finished_checkpoint(model):
    path, ckpt, G = model
    assert path.resolve() == (DEFAULT / "model.pt").resolve()
    assert path.stat().st_size < 30 * 2**20
    # finished training stores both initial latents of the paper, with matching noise
    lat = ckpt["latents"]
    assert set(lat) >= {"mean", "low_roughness"}
    for code in lat.values():
        assert tuple(code["w_plus"].shape) == (1, G.config.num_ws, G.config.w_dim)
        assert [tuple(n.shape) for n in code["noise"]] == list(G.config.noise_shapes)
    # the low-roughness latent decodes to a glossier material than the mean latent
    rough = {k: float(G.synthesis(v["w_plus"], list(v["noise"]))[0, 5].mean()) for k, v in lat.items()}
    assert rough["low_roughness"] < rough["mean"]


def test_bundle_matches_checkpoint(model):
    _, ckpt, G = model
    bundle = Model.load(DEFAULT / "bundle")
    assert bundle.model_sha256 == weights_digest(ckpt["G_ema"])
    assert set(bundle.latent_names) >= {"mean", "low_roughness"}
    rng = np.random.default_rng(3)
    z = rng.standard_normal((2, G.config.z_dim)).astype(np.float32)
    w = bundle.mapping(z)
    with torch.no_grad():
        w_t = G.mapping(torch.from_numpy(z)).numpy()
    np.testing.assert_allclose(w, w_t, atol=1e-4)


@needs_shared(SHARED_MATERIALS / "index.csv")
def test_heldout_list_names_shared_materials(model):
    """HELDOUT.csv (what scripts/train_default.sh leaves out of the training library) names real
    materials of the shared library: 8 for the model card's embedding, the rest for the fit
    benchmark; the model was trained on that filtered library."""
    held = list(csv.DictReader(open(DEFAULT / "HELDOUT.csv", newline="")))
    assert sum("model card embedding" in r["use"] for r in held) == 8
    assert sum("fit quality" in r["use"] for r in held) >= 8
    with open(SHARED_MATERIALS / "index.csv", newline="") as f:
        index = {(r["source"], r["material"]) for r in csv.DictReader(f)}
    for r in held:
        assert (r["source"], r["material"]) in index, r
    opts = model[1]["training_options"]
    assert opts["data"] == "mix:procedural,training-data/library-train"


def test_tileable_samples_of_the_default_bundle_tile(tmp_path):
    """mgan-render sample --tileable through the bundle's synthesis_tileable.onnx: every map
    of every sample at most 1.2 at its wrap, and the graph is the wrapped torch generator's.
    The wrap lies on the grid of every up-sampling layer, as the middle line (127 to 128)
    does, and there the generator steps a little more than between other lines. Where a wrap
    steps more than the limit, or its two lines on each side do, sample ramps the step and
    changes nothing else; metrics.json says so. Measured for seeds 0-63: seeds 15 and 22 closed
    over 2 lines (tile score 1.22 and 1.29 before, 1.15 after, RMSE change 0.004-0.007); seed 5
    steps 1.45 at the wrap and 1.47 beside it (albedo and normal), which no band up to 16
    lines brings under the limit: the 16-line ramp takes its wrap under 1.2 and the lines
    beside it to 1.38 (RMSE change 0.026), and the gradient-domain blend does no better."""
    out = tmp_path / "tiled"
    assert main(["sample", "--model", str(DEFAULT / "bundle"), "--seeds", "0-63", "--tileable",
                 "--out", str(out), "-q"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    worst = {k: round(s["max"], 3) for k, s in metrics["seams"].items()}
    assert len(worst) == 64 and max(worst.values()) <= 1.2, worst
    closed = metrics["seam_closed"]
    assert {"seed0015", "seed0022"} <= set(closed) and len(closed) <= 4, closed
    bundle = Model.load(DEFAULT / "bundle")
    wide = []
    for name, c in closed.items():
        lat = load_latent(out / name / "latent.npz")
        b = int(lat.extra["seam_band"])
        assert b == c["band"] and c["score_before"] > 1.2 and c["score_after"] < c["score_before"], c
        raw = bundle.decode_latent(lat)
        np.testing.assert_array_equal(raw[..., b:-b, b:-b], lat.maps[..., b:-b, b:-b])
        if b == 2:
            assert c["score_after"] <= 1.2 and 0 < c["rmse_change"] < 0.01, c
        else:                              # the one that no band brings under the limit
            wide.append(name)
            assert c["score_after"] <= 1.4 and c["rmse_change"] < 0.03, c
    assert wide in ([], ["seed0005"]), wide
    bundle = Model.load(DEFAULT / "bundle")
    G = set_wrap(generator_from_checkpoint(load_checkpoint(DEFAULT / "model.pt")).eval())
    lat = load_latent(out / "seed0003" / "latent.npz")
    assert is_wrapped(lat)
    with torch.no_grad():
        ref = G.synthesis(torch.from_numpy(lat.w_plus), [torch.from_numpy(n) for n in lat.noise])
    np.testing.assert_allclose(bundle.synthesis(lat.w_plus, lat.noise, tileable=True),
                               ref.numpy(), atol=1e-4)
    np.testing.assert_allclose(bundle.decode_latent(lat), lat.maps, atol=1e-6)


def test_samples_of_the_default_bundle_have_no_frame(tmp_path):
    """A map set is as good at its edges as inside: plain samples (not --tileable) of the
    default bundle have no lighter or darker rim. The line means of the border rows and columns
    lie within the spread of the inside lines' on every channel of nearly every sample, and
    within 2.5 times it on all (measured for seeds 0-7: 0.69-1.38 but seed 5, 2.06 on its
    specular albedo, the line along its edges that --tileable cannot ramp away either; the
    zero-padded model: 4.8-11.1 on some channel of every sample)."""
    out = tmp_path / "samples"
    assert main(["sample", "--model", str(DEFAULT / "bundle"), "--seeds", "0-7",
                 "--out", str(out), "-q"]) == 0
    worst = {}
    for k in range(8):
        maps = load_latent(out / f"seed{k:04d}" / "latent.npz").maps
        worst[k] = float(frame_ratios(maps).max())
    assert all(v <= 2.5 for v in worst.values()), worst
    assert sum(v > 1.5 for v in worst.values()) <= 1, worst


def test_a_fit_through_the_default_model_has_no_frame(model):
    """The latent's maps of a short fit of the bundled example have no rim either (measured:
    at most 0.7 on every channel; the zero-padded model before: 4.7-17). The refined maps are
    not asked: the example's own normal map tilts along its first and last columns (the
    plates' bevel, -0.17 and +0.16 in x), which the refinement recovers."""
    from mgan_training.fit import FitOptions, fit_capture
    _, _, G = model
    rec = fit_capture(REPO / "examples" / "metalplates006", G,
                      FitOptions(views=range(7), holdout=(7, 8), iterations=5, init="mean",
                                 refine=0, vgg="none", precision="fp32"))
    ratios = frame_ratios(rec.latent_maps)
    assert ratios.max() <= 2.0, np.round(ratios, 2)
