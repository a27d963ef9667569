"""Authors' weights import, our checkpoint format, load_generator and the mgan-import CLI.

The authors' files cannot be downloaded: the tests build a state dict with the exact keys and
shapes of reference section 1.6 (random values) and check our import against an independent
float64 re-statement of the authors' forward pass written here from reference section 1.2.
"""

import math

import pytest
import torch
from torch import serialization
from torch.nn import functional

from mgan_runtime.errors import CheckpointError
from mgan_training import load_generator
from mgan_training.checkpoint import (
    generator_from_checkpoint,
    load_checkpoint,
    save_checkpoint,
    write_checkpoint,
)
from mgan_training.cli import import_main
from mgan_training.discriminator import Discriminator
from mgan_training.legacy import (
    convert_official_state_dict,
    import_official,
    load_official_noise,
    official_checkpoint,
    official_key_table,
)
from mgan_training.networks import (
    DiscriminatorConfig,
    Generator,
    GeneratorConfig,
    count_parameters,
)

RES = [4, 8, 8, 16, 16, 32, 32, 64, 64, 128, 128, 256, 256]  # output res of layer L
CIN = [512] * 9 + [512, 256, 256, 128]
COUT = [512] * 9 + [256, 256, 128, 128]
RGB_CIN = [512] * 5 + [256, 128]
SMALL = GeneratorConfig(resolution=16, z_dim=16, w_dim=16, mapping_layers=2, fmaps_base=128, fmaps_max=8)


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _fir4():
    f = torch.tensor([1.0, 3.0, 3.0, 1.0])
    return (torch.outer(f, f) / 16.0)[None, None]  # [1, 1, 4, 4], sum 4


def fake_official_state_dict(seed=0):
    """The 132-entry state dict of reference 1.6 (TF conv layout), random but sensible values."""
    g = _gen(seed)

    def rnd(*shape, scale=1.0):
        return torch.randn(shape, generator=g) * scale

    sd = {}
    for i in range(8):
        sd[f"mapping.dense{i}.fc.weight"] = rnd(512, 512, scale=100.0)  # raw, x0.01/sqrt(512) at run time
        sd[f"mapping.dense{i}.bias"] = rnd(512, scale=10.0)
    sd["truncation.w_avg"] = rnd(512)
    sd["truncation.truncation"] = torch.ones(1, 14, 1)
    sd["synthesis.early_layer.const"] = rnd(1, 512, 4, 4)
    sd["synthesis.upsample.kernel"] = _fir4()
    for L in range(13):
        p = f"synthesis.layer{L}"
        sd[f"{p}.weight"] = rnd(3, 3, CIN[L], COUT[L])
        sd[f"{p}.bias"] = rnd(COUT[L], scale=0.1)
        sd[f"{p}.noise_strength"] = rnd(scale=0.1).reshape([])
        sd[f"{p}.noise"] = rnd(1, 1, RES[L], RES[L])
        sd[f"{p}.style.fc.weight"] = rnd(CIN[L], 512)
        sd[f"{p}.style.bias"] = rnd(CIN[L], scale=0.1)
        if L % 2 == 1:
            sd[f"{p}.filter.kernel"] = _fir4()
    for k in range(7):
        p = f"synthesis.output{k}"
        sd[f"{p}.weight"] = rnd(1, 1, RGB_CIN[k], 9)
        sd[f"{p}.bias"] = rnd(9, scale=0.1)
        sd[f"{p}.style.fc.weight"] = rnd(RGB_CIN[k], 512)
        sd[f"{p}.style.bias"] = rnd(RGB_CIN[k], scale=0.1)
    return sd


_BUFFERS = ("truncation.", ".kernel", ".noise")


def _trainable(sd):
    return sum(v.numel() for k, v in sd.items()
               if not any(k.startswith(b) or k.endswith(b) for b in _BUFFERS))


def authors_synthesis(sd, w_plus, noise):
    """Reference 1.2 on the authors' state dict, float32 as the authors ran it, sample by sample.

    (float64 gives the same verdict, max error 1.1e-6 of the output range, but takes 9 s.)
    """

    def lrelu(x):
        return functional.leaky_relu(x, 0.2) * math.sqrt(2.0)

    def fir(x, kernel, pad):
        c = x.shape[1]
        return functional.conv2d(functional.pad(x, pad), kernel.expand(c, 1, 4, 4), groups=c)

    def modconv(x, p, w, up=False, demod=True, nz=None, act=True):
        s = w @ sd[f"{p}.style.fc.weight"].t() / math.sqrt(512) + sd[f"{p}.style.bias"] + 1  # [I]
        W = sd[f"{p}.weight"]  # [k, k, I, O]
        k, _, cin, _ = W.shape
        W = W / math.sqrt(cin * k * k) * s[None, None, :, None]
        if demod:
            W = W / torch.sqrt(W.square().sum(dim=(0, 1, 2), keepdim=True) + 1e-8)
        if up:
            y = functional.conv_transpose2d(x, W.flip(0, 1).permute(2, 3, 0, 1), stride=2)
            y = fir(y, sd[f"{p}.filter.kernel"], (1, 1, 1, 1))
        else:
            y = functional.conv2d(x, W.permute(3, 2, 0, 1), padding=k // 2)
        if nz is not None:
            y = y + nz * sd[f"{p}.noise_strength"]
        y = y + sd[f"{p}.bias"][None, :, None, None]
        return lrelu(y) if act else y

    def skip_up(img):
        n, c, h, w = img.shape
        z = torch.zeros(n, c, 2 * h, 2 * w)
        z[:, :, ::2, ::2] = img
        return fir(z, sd["synthesis.upsample.kernel"], (2, 1, 2, 1))

    outs = []
    for b in range(w_plus.shape[0]):
        wb = w_plus[b]
        x = sd["synthesis.early_layer.const"]
        img = None
        for L in range(13):
            x = modconv(x, f"synthesis.layer{L}", wb[L], up=L % 2 == 1, nz=noise[L])
            if L % 2 == 0:
                y = modconv(x, f"synthesis.output{L // 2}", wb[L + 1], demod=False, act=False)
                img = y if img is None else y + skip_up(img)
        outs.append(img)
    return torch.cat(outs)


def authors_mapping(sd, z):
    x = z.double()
    x = x / torch.sqrt(x.square().mean(dim=1, keepdim=True) + 1e-8)
    for i in range(8):
        W, b = sd[f"mapping.dense{i}.fc.weight"].double(), sd[f"mapping.dense{i}.bias"].double()
        x = functional.leaky_relu(x @ W.t() / math.sqrt(512) * 0.01 + b * 0.01, 0.2) * math.sqrt(2.0)
    return x


@pytest.fixture(scope="module")
def official():
    return fake_official_state_dict(0)


@pytest.fixture(scope="module")
def official_files(official, tmp_path_factory):
    d = tmp_path_factory.mktemp("authors")
    g = _gen(1)
    torch.save(official, d / "materialgan.pth")
    avg = torch.randn(1, 14, 512, generator=g)
    const = torch.randn(1, 14, 512, generator=g)
    noise = [torch.randn(1, 1, r, r, generator=g).requires_grad_() for r in RES]  # as th.save(noises)
    torch.save(avg, d / "latent_avg_W+_256.pt")
    torch.save(const, d / "latent_const_W+_256.pt")
    torch.save(noise, d / "latent_const_N_256.pt")
    return {"dir": d, "pth": d / "materialgan.pth", "avg": d / "latent_avg_W+_256.pt",
            "const": d / "latent_const_W+_256.pt", "noise": d / "latent_const_N_256.pt",
            "avg_t": avg, "const_t": const, "noise_t": [t.detach() for t in noise]}


# --------------------------------------------------------------------------------------------
# key table


def test_fake_dict_is_reference_1_6(official):
    assert len(official) == 132
    assert _trainable(official) == 30_052_044


def test_key_table_covers_both_sides(official):
    table = official_key_table()
    assert len(table) == 132
    assert {e.src: e.shape for e in table} == {k: tuple(v.shape) for k, v in official.items()}
    ours = Generator().state_dict()
    assert {e.dst for e in table if e.dst is not None} == set(ours)


def test_import_reproduces_authors_network(official):
    G = Generator()
    G.load_state_dict(convert_official_state_dict(official, "fake.pth"))
    assert count_parameters(G) == 30_052_044
    assert torch.equal(G.w_avg, official["truncation.w_avg"])
    z = torch.randn(2, 512, generator=_gen(2))
    with torch.no_grad():
        w = G.mapping(z)
    ref_w = authors_mapping(official, z)
    assert ((w.double() - ref_w).abs().max() / ref_w.abs().max()).item() < 1e-5
    w_plus = torch.randn(1, 14, 512, generator=_gen(3))
    noise = [torch.randn(1, 1, r, r, generator=_gen(4 + i)) for i, r in enumerate(RES)]
    with torch.no_grad():
        ours = G.synthesis(w_plus, noise)
        ref = authors_synthesis(official, w_plus, noise)
    assert ours.shape == ref.shape == (1, 9, 256, 256)
    err = ((ours - ref).abs().max() / ref.abs().max()).item()
    assert err < 2e-5, f"relative error {err:.2e} is beyond float32 round-off"


def _expect_import_error(sd, match):
    with pytest.raises(CheckpointError, match=match) as info:
        convert_official_state_dict(sd, "bad.pth")
    assert "bad.pth" in str(info.value) and "\n" not in str(info.value)


def test_import_rejects_missing_extra_misshaped(official):
    sd = dict(official)
    del sd["synthesis.layer3.style.bias"]
    _expect_import_error(sd, r"1 missing \(synthesis.layer3.style.bias\)")
    sd = dict(official, **{"synthesis.layer13.weight": torch.zeros(3)})
    _expect_import_error(sd, r"1 unexpected \(synthesis.layer13.weight\)")
    sd = dict(official)
    sd["synthesis.layer2.weight"] = official["synthesis.layer2.weight"].permute(3, 2, 0, 1)
    sd["synthesis.layer0.weight"] = official["synthesis.layer0.weight"][..., :256]
    _expect_import_error(sd, r"2 misshaped \(synthesis.layer0.weight \(expected \[3, 3, 512, 512\], "
                             r"found \[3, 3, 512, 256\]\)")
    sd = dict(official, **{"synthesis.layer5.noise_strength": torch.tensor(1)})
    _expect_import_error(sd, "float tensor")
    sd = dict(official, **{"mapping.dense2.bias": torch.full((512,), float("nan"))})
    _expect_import_error(sd, "NaN")
    sd = dict(official, **{"synthesis.layer1.filter.kernel": torch.full((1, 1, 4, 4), 0.25)})
    _expect_import_error(sd, "FIR")
    sd = dict(official)
    del sd["truncation.truncation"]  # optional, as in the authors' loader
    assert len(convert_official_state_dict(sd, "ok.pth")) == 111  # 132 - 7 FIR - 13 noise - 1


def test_load_generator_on_authors_file(official, official_files):
    G = load_generator(official_files["pth"])
    assert not G.training and not any(p.requires_grad for p in G.parameters())
    ref = convert_official_state_dict(official)
    state = G.state_dict()
    assert all(torch.equal(state[k], v) for k, v in ref.items())
    ckpt = load_checkpoint(official_files["pth"])
    assert ckpt["G_config"] == GeneratorConfig() and ckpt["D"] is None
    assert torch.equal(ckpt["latents"]["mean"]["w_plus"][0, 5], official["truncation.w_avg"])


# --------------------------------------------------------------------------------------------
# our checkpoints (small models)


def _small_models(seed=5):
    torch.manual_seed(seed)  # module init uses the default RNG; keep the test deterministic
    G, G_ema = Generator(SMALL), Generator(SMALL)
    D = Discriminator(DiscriminatorConfig(resolution=16, fmaps_base=128, fmaps_max=8))
    return G, G_ema, D


def _small_latents(seed=6):
    g = _gen(seed)
    return {"mean": {"w_plus": torch.randn(1, SMALL.num_ws, SMALL.w_dim, generator=g),
                     "noise": [torch.randn(s, generator=g) for s in SMALL.noise_shapes]}}


def test_checkpoint_roundtrip(tmp_path):
    G, G_ema, D = _small_models()
    with torch.no_grad():
        G_ema.w_avg.fill_(0.5)
    opt = torch.optim.Adam(G.parameters(), lr=1e-3)
    G(torch.randn(2, SMALL.z_dim), G.make_noise(2)).square().mean().backward()
    opt.step()
    path = tmp_path / "net.pt"
    save_checkpoint(path, G=G, G_ema=G_ema, D=D, G_opt=opt, kimg=12.5,
                    training_options={"batch": 4, "lr": [0.002, 0.002]}, latents=_small_latents())
    assert [p.name for p in tmp_path.iterdir()] == ["net.pt"]  # no temporary left
    raw = torch.load(path, weights_only=True)  # plain types only
    assert raw["format"] == "mgan-checkpoint" and raw["format_version"] == 1
    assert raw["G_config"] == SMALL.to_dict() and raw["kimg"] == 12.5
    loaded = load_generator(path)
    ema = G_ema.state_dict()
    assert all(torch.equal(v, ema[k]) for k, v in loaded.state_dict().items())
    g_only = generator_from_checkpoint(load_checkpoint(path), which="G")
    assert torch.equal(g_only.synthesis.const, G.synthesis.const)
    ckpt = load_checkpoint(path)
    assert ckpt["D_config"] == D.config and ckpt["G_opt"]["state"]
    assert torch.equal(ckpt["latents"]["mean"]["w_plus"], _small_latents()["mean"]["w_plus"])


def test_save_rejects_non_plain_options(tmp_path):
    G, _, _ = _small_models()
    with pytest.raises(CheckpointError, match="not a plain type"):
        save_checkpoint(tmp_path / "x.pt", G=G, training_options={"args": object()})
    with pytest.raises(CheckpointError, match="w_plus must be"):
        save_checkpoint(tmp_path / "x.pt", G=G, latents={"m": {"w_plus": torch.zeros(1, 3),
                                                               "noise": []}})
    assert not list(tmp_path.iterdir())


def test_bad_files_raise_checkpoint_error(tmp_path):
    G, _, _ = _small_models()
    good = tmp_path / "good.pt"
    save_checkpoint(good, G=G)
    data = good.read_bytes()
    cases = {
        "truncated.pt": data[: len(data) // 2],
        "garbage.pt": b"not a torch file at all",
        "empty.pt": b"",
    }
    for name, blob in cases.items():
        (tmp_path / name).write_bytes(blob)
    torch.save({"format": "stylegan2-pkl", "G": {}}, tmp_path / "unknown.pt")
    torch.save({"weight": torch.zeros(2)}, tmp_path / "other.pt")
    ckpt = torch.load(good, weights_only=True)
    torch.save(dict(ckpt, format_version=2), tmp_path / "v2.pt")
    torch.save(dict(ckpt, G_config=dict(ckpt["G_config"], resolution=32)), tmp_path / "arch.pt")
    torch.save(dict(ckpt, G_config=dict(ckpt["G_config"], channels=3)), tmp_path / "cfg.pt")
    expected = {
        "truncated.pt": "cannot read", "garbage.pt": "cannot read", "empty.pt": "cannot read",
        "unknown.pt": "unknown checkpoint format", "other.pt": "not a MaterialGAN checkpoint",
        "v2.pt": "format_version 2", "arch.pt": "another architecture", "cfg.pt": "unknown field",
        "missing.pt": "no such",
    }
    for name, match in expected.items():
        with pytest.raises(CheckpointError, match=match) as info:
            load_generator(tmp_path / name)
        assert name in str(info.value) and "\n" not in str(info.value), name


def test_cuda_saved_files_load_on_cpu(tmp_path, monkeypatch):
    G, _, _ = _small_models()
    real_tag = serialization.location_tag
    monkeypatch.setattr(serialization, "location_tag", lambda storage: "cuda:0")  # tag storages as CUDA
    save_checkpoint(tmp_path / "cuda.pt", G=G)
    torch.save([torch.ones(1, 1, r, r) for r in RES], tmp_path / "noise_cuda.pt")
    monkeypatch.setattr(serialization, "location_tag", real_tag)
    if not torch.cuda.is_available():  # the authors' loader (no map_location) fails here
        with pytest.raises(RuntimeError, match="CUDA"):
            torch.load(tmp_path / "cuda.pt", weights_only=True)
    loaded = load_generator(tmp_path / "cuda.pt")
    assert torch.equal(loaded.synthesis.const, G.synthesis.const)
    assert [t.shape[-1] for t in load_official_noise(tmp_path / "noise_cuda.pt")] == RES


# --------------------------------------------------------------------------------------------
# mgan-import


def test_cli_import(official, official_files, tmp_path, capsys):
    f = official_files
    out = tmp_path / "materialgan-256.pt"
    rc = import_main([str(f["pth"]), "--latent-avg", str(f["avg"]), "--latent-const", str(f["const"]),
                      "--noise-const", str(f["noise"]), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert "30,052,044 parameters" in capsys.readouterr().out
    assert out.stat().st_size < 1.1 * f["pth"].stat().st_size  # G and G_ema share storage
    ckpt = load_checkpoint(out)
    lat = ckpt["latents"]
    assert set(lat) == {"mean", "low_roughness"}
    assert torch.equal(lat["mean"]["w_plus"], f["avg_t"])
    assert all(not t.any() for t in lat["mean"]["noise"])
    assert torch.equal(lat["low_roughness"]["w_plus"], f["const_t"])
    assert all(torch.equal(a, b) for a, b in zip(lat["low_roughness"]["noise"], f["noise_t"]))
    assert ckpt["training_options"]["files"]["generator"]["name"] == "materialgan.pth"
    ref = convert_official_state_dict(official)
    assert all(torch.equal(ckpt["G_ema"][k], v) for k, v in ref.items())


def _run_cli_error(argv, capsys):
    rc = import_main(argv)
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mgan-import: error: "), err
    return lines[0]


def test_cli_errors_write_nothing(official_files, tmp_path, capsys):
    f = official_files
    out = tmp_path / "out.pt"
    bad_latent = tmp_path / "bad_latent.pt"
    torch.save(torch.zeros(1, 18, 512), bad_latent)
    truncated = tmp_path / "truncated.pth"
    truncated.write_bytes(f["noise"].read_bytes()[:100])
    msg = _run_cli_error([str(tmp_path / "nope.pth"), "--out", str(out)], capsys)
    assert "no such" in msg
    _run_cli_error([str(truncated), "--out", str(out)], capsys)
    msg = _run_cli_error([str(f["pth"]), "--latent-avg", str(bad_latent), "--out", str(out)], capsys)
    assert "bad_latent.pt" in msg and "[1, 14, 512]" in msg
    _run_cli_error([str(f["pth"]), "--latent-const", str(f["const"]), "--out", str(out)], capsys)
    _run_cli_error([str(f["pth"])], capsys)  # --out missing
    _run_cli_error([str(f["pth"]), "--out", str(out), "--bogus"], capsys)
    _run_cli_error([str(f["avg"]), "--out", str(out)], capsys)  # a tensor, not a state dict
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad_latent.pt", "truncated.pth"]
    out.write_bytes(b"keep")
    msg = _run_cli_error([str(f["pth"]), "--out", str(out)], capsys)
    assert "--force" in msg and out.read_bytes() == b"keep"


def test_official_checkpoint_is_writable(official, tmp_path):
    ckpt = official_checkpoint(official, "fake.pth")
    assert ckpt["G"] is ckpt["G_ema"] and set(ckpt["latents"]) == {"mean"}
    with pytest.raises(CheckpointError, match="both"):
        import_official("x.pth", latent_const="c.pt")
    with pytest.raises(CheckpointError):
        write_checkpoint(tmp_path / "x.pt", {"format": "other"})
