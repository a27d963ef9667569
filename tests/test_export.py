"""mgan-export: a small generator -> bundle -> mgan_runtime.model, parity and bad bundles."""

import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from mgan_export import cli  # noqa: E402
from mgan_export.onnx_export import export_bundle  # noqa: E402
from mgan_runtime.errors import LatentError, ModelError  # noqa: E402
from mgan_runtime.latent import Latent, load_latent, noise_name, save_latent  # noqa: E402
from mgan_runtime.maps import CHANNEL_LAYOUT, PAPER_CLAMPS, Clamps  # noqa: E402
from mgan_runtime.model import Model, graph_digest, manifest_digest, sha256_file  # noqa: E402
from mgan_training.checkpoint import load_checkpoint, load_generator  # noqa: E402
from mgan_training.digest import weights_digest  # noqa: E402

from helpers_export import make_small_bundle, make_small_checkpoint, small_generator  # noqa: E402


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    bundle, ckpt = make_small_bundle(root)
    return bundle, ckpt


@pytest.fixture(scope="module")
def model(exported):
    return Model.load(exported[0], providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module")
def G(exported):
    return load_generator(exported[1])


@pytest.fixture
def bundle_copy(exported, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(exported[0], dst)
    return dst


def edit_manifest(bundle, fn, redigest=True):
    """Edit a bundle's manifest; ``redigest`` re-hashes it as a careful editor would."""
    p = bundle / "manifest.json"
    man = json.loads(p.read_text())
    fn(man)
    if redigest:
        man["manifest_sha256"] = manifest_digest(man)
    p.write_text(json.dumps(man))


# -- round trip ---------------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [1, 3])
def test_onnx_equals_torch(model, G, batch):
    cfg = G.config
    tol = model.manifest["parity"]["tolerance"]
    rng = np.random.default_rng(100 + batch)
    z = rng.standard_normal((batch, cfg.z_dim)).astype(np.float32)
    with torch.no_grad():
        w_ref = G.mapping(torch.from_numpy(z)).numpy()
    np.testing.assert_allclose(model.mapping(z), w_ref, rtol=0, atol=tol)
    w_plus = (w_ref[:, None, :] + 0.5 * rng.standard_normal((batch, cfg.num_ws, cfg.w_dim))
              ).astype(np.float32)
    noise = model.random_noise(rng, batch)
    with torch.no_grad():
        ref = G.synthesis(torch.from_numpy(w_plus), [torch.from_numpy(n) for n in noise]).numpy()
    got = model.synthesis(w_plus, noise)
    assert got.shape == (batch, 9, cfg.resolution, cfg.resolution)
    np.testing.assert_allclose(got, ref, rtol=0, atol=tol)
    # noise is a live input: other noise gives other maps
    assert np.abs(model.synthesis(w_plus, model.zero_noise(batch)) - got).max() > 1e-3


def test_manifest(exported, model, G):
    bundle, ckpt = exported
    man = model.manifest
    cfg = G.config
    assert (man["format"], man["format_version"], man["name"]) == ("mgan-bundle", 1, "small-32")
    assert man["model_sha256"] == weights_digest(load_checkpoint(ckpt)["G_ema"])
    assert man["model_sha256"] == weights_digest(G.state_dict())
    assert (man["resolution"], man["z_dim"], man["w_dim"], man["num_ws"], man["img_channels"]) \
        == (32, 32, 32, cfg.num_ws, 9)
    assert [n["name"] for n in man["noise"]] == [noise_name(i) for i in range(cfg.num_layers)]
    assert [n["shape"] for n in man["noise"]] == [[-1, 1, r, r] for r in cfg.layer_resolutions]
    assert man["channel_layout"] == CHANNEL_LAYOUT
    assert Clamps.from_dict(man["clamps"]) == PAPER_CLAMPS
    syn = man["graphs"]["synthesis"]
    assert list(syn["inputs"]) == ["w_plus"] + model.noise_names
    assert syn["outputs"] == {"maps": [-1, 9, 32, 32]}
    assert man["graphs"]["mapping"] == {"file": "mapping.onnx", "inputs": {"z": [-1, 32]},
                                        "outputs": {"w": [-1, 32]},
                                        "sha256": graph_digest(bundle / "mapping.onnx")}
    assert man["manifest_sha256"] == manifest_digest(man)
    assert man["opset"] == 17 and man["producer"]["dynamo"] is False
    assert man["producer"]["torch"] == torch.__version__
    assert man["source_checkpoint"]["sha256"] == sha256_file(ckpt)
    par = man["parity"]
    assert par["batches"] == [1, 3] and par["tolerance"] == 1e-4
    assert 0 <= par["max_abs_error"] <= 1e-4
    assert set(man["files"]) == {"mapping.onnx", "synthesis.onnx", "synthesis_tileable.onnx", "w_stats.npz"}
    for f, digest in man["files"].items():
        assert sha256_file(bundle / f) == digest
    assert sorted(p.name for p in bundle.iterdir()) == \
        ["manifest.json", "mapping.onnx", "synthesis.onnx", "synthesis_tileable.onnx", "w_stats.npz"]
    assert not [p for p in bundle.parent.iterdir() if p.name.startswith(".")]  # no temp left


def test_metadata_props(exported, model):
    bundle = exported[0]
    for graph in ("mapping", "synthesis"):
        meta = model._sessions[graph].get_modelmeta().custom_metadata_map
        assert meta["format"] == "mgan-bundle" and meta["format_version"] == "1"
        assert meta["name"] == "small-32" and meta["graph"] == graph
        assert meta["model_sha256"] == model.model_sha256
        assert json.loads(meta["clamps"]) == model.manifest["clamps"]
        assert json.loads(meta["producer"])["opset"] == 17
        m = onnx.load(str(bundle / f"{graph}.onnx"))
        assert m.opset_import[0].version == 17
        assert {p.key for p in m.metadata_props} >= {"format", "name", "model_sha256", "noise"}


def test_initial_latents(exported, model, G):
    assert model.latent_names == ["low_roughness", "mean"]
    ck = load_checkpoint(exported[1])["latents"]["low_roughness"]
    lat = model.initial_latent("low_roughness")
    np.testing.assert_array_equal(lat.w_plus, ck["w_plus"].numpy())
    for a, b in zip(lat.noise, ck["noise"]):
        np.testing.assert_array_equal(a, b.numpy())
    mean = model.initial_latent("mean")
    np.testing.assert_array_equal(mean.w_plus, np.broadcast_to(G.w_avg.numpy(), mean.w_plus.shape))
    assert all(not n.any() for n in mean.noise)
    np.testing.assert_array_equal(model.w_avg, G.w_avg.numpy())
    maps = model.decode_latent(lat)  # clamped
    assert maps.shape == (1, 9, 32, 32) and maps[:, 5].min() >= -0.3
    with pytest.raises(ModelError, match="no initial latent 'shiny'"):
        model.initial_latent("shiny")


def test_latent_file_round_trip_and_other_models(model, tmp_path):
    lat = model.initial_latent("low_roughness")
    save_latent(tmp_path / "a.npz", lat)
    back = load_latent(tmp_path / "a.npz")
    model.check_latent(back)
    assert back.model_sha256 == model.model_sha256
    other = Latent(back.w_plus, back.noise, model="other", model_sha256="0" * 64)
    with pytest.raises(LatentError, match="fitted with model other"):
        model.decode_latent(other)
    wider = Latent(np.zeros((1, model.num_ws, 16), np.float32), back.noise)
    with pytest.raises(LatentError, match="another model"):
        model.check_latent(wider)
    fewer = Latent(back.w_plus, back.noise[:-1])
    with pytest.raises(LatentError, match="noise shapes"):
        model.check_latent(fewer)


def test_weights_digest():
    a, b = small_generator(0), small_generator(0)
    assert weights_digest(a.state_dict()) == weights_digest(b.state_dict())
    assert weights_digest(a.state_dict()) == weights_digest(
        {k: v.numpy() for k, v in a.state_dict().items()})
    with torch.no_grad():
        b.synthesis.layers[0].bias[0] += 1e-3
    assert weights_digest(a.state_dict()) != weights_digest(b.state_dict())
    assert weights_digest(a.state_dict()) != weights_digest(small_generator(1).state_dict())


# -- bad bundles ---------------------------------------------------------------------------------


def test_newer_format_version(bundle_copy):
    edit_manifest(bundle_copy, lambda m: m.update(format_version=2))
    with pytest.raises(ModelError, match="format version 2 is newer"):
        Model.load(bundle_copy)


def test_missing_file(bundle_copy):
    (bundle_copy / "w_stats.npz").unlink()
    with pytest.raises(ModelError, match="w_stats.npz is missing"):
        Model.load(bundle_copy)


def test_altered_file(bundle_copy):
    p = bundle_copy / "synthesis.onnx"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x01
    p.write_bytes(bytes(data))
    with pytest.raises(ModelError, match="synthesis.onnx was altered"):
        Model.load(bundle_copy)


def test_graph_inputs_differ_from_manifest(bundle_copy):
    p = bundle_copy / "synthesis.onnx"
    m = onnx.load(str(p))
    for node in m.graph.node:
        node.input[:] = ["noise_x" if i == "noise_00" else i for i in node.input]
    next(i for i in m.graph.input if i.name == "noise_00").name = "noise_x"
    onnx.save(m, str(p))
    def rehash(man):
        man["files"].update({"synthesis.onnx": sha256_file(p)})
        man["graphs"]["synthesis"]["sha256"] = graph_digest(p)
    edit_manifest(bundle_copy, rehash)
    with pytest.raises(ModelError, match="differ from the manifest"):
        Model.load(bundle_copy)


def test_graph_shape_differs_from_manifest(bundle_copy):
    def wider(man):
        man["graphs"]["synthesis"]["inputs"]["w_plus"][2] += 1
    edit_manifest(bundle_copy, wider)
    with pytest.raises(ModelError, match="do not follow from the manifest's sizes"):
        Model.load(bundle_copy)


def test_bad_providers(exported, monkeypatch):
    monkeypatch.setenv("MGAN_PROVIDERS", "NoSuchExecutionProvider")
    with pytest.raises(ModelError, match="NoSuchExecutionProvider.*not available"):
        Model.load(exported[0])


# -- refusals: nothing written -------------------------------------------------------------------


def test_parity_failure_writes_nothing(exported, tmp_path):
    out = tmp_path / "b"
    with pytest.raises(ModelError, match="parity check failed"):
        export_bundle(exported[1], out, tolerance=1e-12)
    assert list(tmp_path.iterdir()) == []


def test_bad_options_and_latents(exported, tmp_path):
    with pytest.raises(ModelError, match="opset"):
        export_bundle(exported[1], tmp_path / "b", opset=99)
    with pytest.raises(ModelError, match="w_plus must be"):
        export_bundle(exported[1], tmp_path / "b",
                      latents={"bad": {"w_plus": np.zeros((1, 3, 32)), "noise": []}})
    with pytest.raises(ModelError, match="latent name"):
        export_bundle(exported[1], tmp_path / "b", latents={"a.b": {"w_plus": 0, "noise": []}})
    assert list(tmp_path.iterdir()) == []


def one_line(err):
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mgan-export: error: "), err
    return lines[0]


def test_cli_truncated_and_missing_checkpoint(exported, tmp_path, capsys):
    bad = tmp_path / "trunc.pt"
    data = exported[1].read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    assert cli.main([str(bad), "--out", str(tmp_path / "b"), "-q"]) == 2
    assert "cannot read checkpoint" in one_line(capsys.readouterr().err)
    assert cli.main([str(tmp_path / "nope.pt"), "--out", str(tmp_path / "b"), "-q"]) == 2
    assert "no such checkpoint" in one_line(capsys.readouterr().err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trunc.pt"]


def test_cli_other_architecture(exported, tmp_path, capsys):
    ck = torch.load(exported[1], weights_only=True)
    ck["G_config"]["fmaps_max"] = 16  # the weights no longer fit the config
    torch.save(ck, tmp_path / "other.pt")
    assert cli.main([str(tmp_path / "other.pt"), "--out", str(tmp_path / "b"), "-q"]) == 2
    assert "another architecture" in one_line(capsys.readouterr().err)
    assert not (tmp_path / "b").exists()


def test_cli_force(exported, tmp_path, capsys):
    ckpt = make_small_checkpoint(tmp_path / "s1.pt", seed=1)
    out = tmp_path / "bundle"
    shutil.copytree(exported[0], out)
    before = (out / "manifest.json").read_bytes()
    assert cli.main([str(ckpt), "--out", str(out), "-q"]) == 2
    assert "already exists" in one_line(capsys.readouterr().err)
    assert (out / "manifest.json").read_bytes() == before
    assert cli.main([str(ckpt), "--out", str(out), "--force", "--name", "s1", "-q"]) == 0
    m = Model.load(out)
    assert m.name == "s1" and m.model_sha256 == weights_digest(load_checkpoint(ckpt)["G_ema"])
    assert m.model_sha256 != json.loads(before)["model_sha256"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bundle", "s1.pt"]
    # --force never replaces a folder that is not a bundle
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    assert cli.main([str(ckpt), "--out", str(other), "--force", "-q"]) == 2
    assert "not a model bundle" in one_line(capsys.readouterr().err)
    assert (other / "keep.txt").read_text() == "mine"
