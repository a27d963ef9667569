"""mgan-render with a model bundle: LATENT.npz, sample, morph, vary, refine (no torch used
by the commands; the bundle is exported once by the fixture)."""

import json

import numpy as np
import pytest

from mgan_runtime.capture import grid_views
from mgan_runtime.cli import main
from mgan_runtime.errors import ModelError
from mgan_runtime.fileio import read_image
from mgan_runtime.latent import Latent, is_wrapped, load_latent, save_latent
from mgan_runtime.model import Model


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    from helpers_export import make_small_bundle
    d = tmp_path_factory.mktemp("bundle")
    path, _ = make_small_bundle(d)
    other, _ = make_small_bundle(d, seed=5, name="other")
    return path, other


@pytest.fixture(scope="module")
def samples(bundle, tmp_path_factory):
    out = tmp_path_factory.mktemp("samples")
    assert main(["sample", "--model", str(bundle[0]), "--seeds", "0-2", "--truncation", "0.7",
                 "--out", str(out), "-q"]) == 0
    return out


def test_sample_writes_latents_maps_and_a_sheet(bundle, samples):
    model = Model.load(bundle[0])
    seams = json.loads((samples / "metrics.json").read_text())["seams"]
    assert sorted(seams) == ["seed0000", "seed0001", "seed0002"]
    for s in range(3):
        own = json.loads((samples / f"seed{s:04d}" / "metrics.json").read_text())["seams"]
        assert own == seams[f"seed{s:04d}"] and own["max"] is not None
        assert set(own) >= {"albedo", "normal", "roughness", "specular", "render", "tileable"}
        lat = load_latent(samples / f"seed{s:04d}" / "latent.npz")
        assert lat.seed == s and lat.model_sha256 == model.model_sha256
        assert lat.w_plus.shape == (1, model.num_ws, model.w_dim)
        np.testing.assert_allclose(model.decode_latent(lat), lat.maps, atol=1e-6)
        assert (samples / f"seed{s:04d}" / "maps" / "albedo.png").is_file()
    a = load_latent(samples / "seed0000" / "latent.npz")
    b = load_latent(samples / "seed0001" / "latent.npz")
    assert not np.allclose(a.maps, b.maps)
    sheet = read_image(samples / "sheet.png")
    assert sheet.shape[1:] == (3 * 32 + 2 * 4, 5 * 32 + 4 * 4)    # 3 seeds x 5 tiles
    # same seed, same material
    again = samples.parent / "again"
    assert main(["sample", "--model", str(bundle[0]), "--seeds", "1", "--truncation", "0.7",
                 "--out", str(again), "-q"]) == 0
    np.testing.assert_array_equal(load_latent(again / "seed0001" / "latent.npz").maps, b.maps)


def test_render_latent_at_novel_views_with_video_and_gltf(bundle, samples, tmp_path):
    lat = load_latent(samples / "seed0000" / "latent.npz")
    pos = grid_views(16, 3)
    geo = Latent(lat.w_plus, lat.noise, model=lat.model, model_sha256=lat.model_sha256,
                 camera_pos=pos, light_pos=pos, light_power=np.full(3, 1500.0),
                 image_size=6.848)
    save_latent(tmp_path / "fitted.npz", geo)
    out = tmp_path / "r"
    assert main([str(tmp_path / "fitted.npz"), "--model", str(bundle[0]), "--views", "orbit",
                 "--num-views", "5", "--video", "relight.mp4", "--frames", "8", "--gltf",
                 "--out", str(out), "-q"]) == 0
    assert sorted(p.name for p in out.glob("0*.png")) == [f"{i:02d}.png" for i in range(9)]
    assert len(list((out / "novel").glob("*.png"))) == 5
    assert (out / "maps" / "tex.png").is_file() and (out / "maps16" / "albedo.png").is_file()
    assert (out / "gltf" / "material.gltf").is_file()
    video = out / "relight.mp4"
    assert video.is_file() or (out / "relight_frames").is_dir()
    # a latent with its geometry re-renders without --capture; with photos it reports metrics
    cap_out = tmp_path / "c"
    assert main([str(tmp_path / "fitted.npz"), "--model", str(bundle[0]), "--capture",
                 str(out.parent / "r"), "--out", str(cap_out), "-q"]) != 0  # not a capture
    assert not cap_out.exists()


def test_morph_and_vary(bundle, samples, tmp_path):
    a, b = samples / "seed0000" / "latent.npz", samples / "seed0001" / "latent.npz"
    out = tmp_path / "m"
    assert main(["morph", str(a), str(b), "--model", str(bundle[0]), "--steps", "5", "--out",
                 str(out), "-q"]) == 0
    assert len(list((out / "frames").glob("*.png"))) == 5
    info = json.loads((out / "morph.json").read_text())
    assert info["space"] == "z (slerp)"
    strip = read_image(out / "strip.png")
    assert strip.shape[1:] == (2 * 32 + 4, 5 * 32 + 4 * 4)
    # the ends of the morph are the two materials
    m0 = read_image(out / "frames" / "000.png")
    m4 = read_image(out / "frames" / "004.png")
    assert not np.allclose(m0, m4)
    v = tmp_path / "v"
    assert main(["vary", str(a), "--model", str(bundle[0]), "--seeds", "3,4", "--keep", "coarse",
                 "--out", str(v), "-q"]) == 0
    base = load_latent(a)
    var = load_latent(v / "seed0003" / "latent.npz")
    split = base.w_plus.shape[1] // 2
    np.testing.assert_array_equal(var.w_plus[:, :split], base.w_plus[:, :split])
    assert not np.allclose(var.w_plus[:, split:], base.w_plus[:, split:])
    n = tmp_path / "n"
    assert main(["vary", str(a), "--model", str(bundle[0]), "--seeds", "3", "--mode", "noise",
                 "--out", str(n), "-q"]) == 0
    var = load_latent(n / "seed0003" / "latent.npz")
    np.testing.assert_array_equal(var.w_plus, base.w_plus)
    assert not np.allclose(var.noise[-1], base.noise[-1])


def test_refine_against_a_synthetic_capture(bundle, samples, tmp_path):
    """A capture rendered from sample 1; refine starts from sample 0's maps."""
    target = samples / "seed0001"
    cap_dir = tmp_path / "cap"
    assert main([str(target / "maps"), "--views", "grid3x3", "--out", str(cap_dir),
                 "--save-capture", "-q"]) == 0
    out = tmp_path / "ref"
    assert main(["refine", str(samples / "seed0000" / "latent.npz"), "--model",
                 str(bundle[0]), "--capture", str(cap_dir), "--holdout", "7,8", "--iters", "30",
                 "--out", str(out), "-q"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["fit_views"] == list(range(7)) and rep["holdout_views"] == [7, 8]
    assert rep["fit_rmse"]["after"] < 0.7 * rep["fit_rmse"]["before"]
    assert rep["holdout_rmse"]["after"] < rep["holdout_rmse"]["before"]
    lat = load_latent(out / "latent.npz")
    assert lat.maps is not None and lat.has_geometry()
    # refine without a model uses the stored maps
    out2 = tmp_path / "ref2"
    assert main(["refine", str(out / "latent.npz"), "--capture", str(cap_dir), "--iters", "3",
                 "--out", str(out2), "-q"]) == 0


@pytest.mark.parametrize("cmd,message", [
    (lambda s, b: ["sample", "--seeds", "0", "--model", str(b[0] / "nope")],
     "model bundle folder not found"),
    (lambda s, b: ["vary", str(s / "seed0000" / "latent.npz"), "--model", str(b[1]),
                   "--seeds", "0"], "fitted with model small-32"),
    (lambda s, b: ["morph", str(s / "seed0000" / "latent.npz"), str(s / "sample.json"),
                   "--model", str(b[0])], "not a readable .npz"),
    (lambda s, b: ["sample", "--model", str(b[0]), "--seeds", "x"], "--seeds"),
    (lambda s, b: ["refine", str(s / "seed0000" / "latent.npz"), "--capture", "nowhere",
                   "--model", str(b[0])], "capture folder not found"),
])
def test_bad_input(bundle, samples, tmp_path, capsys, cmd, message):
    out = tmp_path / "out"
    assert main(cmd(samples, bundle) + ["--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()


def test_a_refined_latent_renders_its_refined_maps(bundle, samples, tmp_path):
    lat = load_latent(samples / "seed0000" / "latent.npz")
    refined = Latent(lat.w_plus, lat.noise, model=lat.model, model_sha256=lat.model_sha256,
                     maps=np.zeros_like(lat.maps), extra={"refined": np.array(True)})
    save_latent(tmp_path / "refined.npz", refined)
    out = tmp_path / "o"
    assert main([str(tmp_path / "refined.npz"), "--model", str(bundle[0]), "--views", "grid3x3",
                 "--out", str(out), "-q"]) == 0
    from mgan_runtime.mapio import load_maps
    np.testing.assert_allclose(load_maps(out / "maps16"), 0, atol=1e-4)


def test_manifest_with_bad_graphs_is_one_error(bundle, tmp_path):
    import shutil

    from mgan_runtime.errors import ModelError
    b = tmp_path / "b"
    shutil.copytree(bundle[0], b)
    man = json.loads((b / "manifest.json").read_text())
    man["graphs"] = {}
    from mgan_runtime.model import manifest_digest
    man["manifest_sha256"] = manifest_digest(man)      # edited with care: the values are wrong
    (b / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ModelError, match="graphs.mapping must give"):
        Model.load(b)


def test_latent_decodes_with_the_clamps_it_was_fitted_with(bundle, samples, tmp_path):
    """A latent fitted with --clamps new records them: decoding it through a bundle with the
    paper's clamps keeps roughness down to -0.5 (clamped once, as fitted)."""
    from mgan_runtime.cli_common import latent_maps
    from mgan_runtime.latent import clamps_extra
    from mgan_runtime.maps import Clamps, clamp
    model = Model.load(bundle[0])
    lat = load_latent(samples / "seed0000" / "latent.npz")
    raw = model.synthesis(lat.w_plus, lat.noise)
    own = Clamps(roughness=(0.0, 0.2))          # not the bundle's [-0.3, 1]
    fitted = Latent(lat.w_plus, lat.noise, model=lat.model, model_sha256=lat.model_sha256,
                    extra=clamps_extra(own))
    got = latent_maps(fitted, model, "fitted")
    np.testing.assert_allclose(got, clamp(raw, own), atol=1e-6)
    assert not np.allclose(got, clamp(raw, model.clamps))
    plain = Latent(lat.w_plus, lat.noise, model=lat.model, model_sha256=lat.model_sha256)
    np.testing.assert_allclose(latent_maps(plain, model, "plain"), clamp(raw, model.clamps),
                               atol=1e-6)


def test_sample_tileable_marks_its_latents_and_needs_the_graph(bundle, tmp_path, capsys,
                                                              monkeypatch):
    out = tmp_path / "tiled"
    assert main(["sample", "--model", str(bundle[0]), "--seeds", "0-1", "--tileable",
                 "--out", str(out), "-q"]) == 0
    model = Model.load(bundle[0])
    assert json.loads((out / "sample.json").read_text())["tileable"] is True
    lat = load_latent(out / "seed0001" / "latent.npz")
    assert is_wrapped(lat)
    # the maps are the circular synthesis', but for a wrap closed by mgan_runtime.seams.
    # close_seams where it stepped more than the inside: then only its band of lines on each
    # side changed, and the latent and metrics.json say so
    closed = json.loads((out / "metrics.json").read_text()).get("seam_closed", {})
    band = int(lat.extra.get("seam_band", 0))
    assert band == closed.get("seed0001", {}).get("band", 0)
    assert bool(lat.extra.get("refined", False)) == (band > 0)
    inside = (slice(None), slice(None), slice(band, -band or None), slice(band, -band or None))
    np.testing.assert_allclose(model.decode_latent(lat)[inside], lat.maps[inside], atol=1e-6)
    plain = model.decode_latent(Latent(lat.w_plus, lat.noise, model=lat.model,
                                       model_sha256=lat.model_sha256))
    assert np.abs(plain - lat.maps).max() > 1e-3          # the zero-padded graph differs
    # vary keeps the padding of its latent
    assert main(["vary", str(out / "seed0001" / "latent.npz"), "--model", str(bundle[0]),
                 "--seeds", "3", "--out", str(tmp_path / "vary"), "-q"]) == 0
    assert is_wrapped(load_latent(tmp_path / "vary" / "seed0003" / "latent.npz"))
    # a bundle without the tileable graph: one line naming it
    monkeypatch.setattr(Model, "has_tileable", property(lambda self: False))
    capsys.readouterr()
    assert main(["sample", "--model", str(bundle[0]), "--tileable", "--out",
                 str(tmp_path / "no"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "synthesis_tileable.onnx" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(ModelError, match="circular padding"):
        model.decode_latent(lat)
