"""latent.npz contract: round trip, validation, compatibility with a model."""

import numpy as np
import pytest

from mgan_runtime.errors import LatentError
from mgan_runtime.latent import Latent, check_compatible, load_latent, noise_name, save_latent

SHAPES = [(1, 4, 4), (1, 8, 8), (1, 8, 8)]


def make(rng, n=1, **kw):
    return Latent(rng.normal(size=(n, 4, 16)).astype(np.float32),
                  [rng.normal(size=(n,) + s).astype(np.float32) for s in SHAPES], **kw)


def test_round_trip(tmp_path, rng):
    lat = make(rng, 2, model="tiny", model_sha256="ab" * 32, loss=0.25, seed=7,
               maps=np.zeros((2, 9, 8, 8), np.float32), camera_pos=np.ones((9, 3)),
               light_pos=np.ones((9, 3)), light_power=np.full(3, 1500.0), image_size=6.8,
               extra={"iterations": np.array(100)})
    p = save_latent(tmp_path / "latent.npz", lat)
    got = load_latent(p)
    np.testing.assert_array_equal(got.w_plus, lat.w_plus)
    for a, b in zip(got.noise, lat.noise):
        np.testing.assert_array_equal(a, b)
    assert (got.model, got.model_sha256, got.loss, got.seed, got.image_size) == \
        ("tiny", "ab" * 32, 0.25, 7, 6.8)
    assert got.has_geometry() and int(got.extra["iterations"]) == 100
    with np.load(p, allow_pickle=False) as z:
        assert {noise_name(i) for i in range(3)} <= set(z.files)
        assert str(z["format"]) == "mgan-latent" and int(z["format_version"]) == 1


def test_compatibility(rng):
    lat = make(rng, model="a", model_sha256="1" * 64)
    check_compatible(lat, num_ws=4, w_dim=16, noise_shapes=SHAPES, model_sha256="1" * 64)
    with pytest.raises(LatentError, match="another model"):
        check_compatible(lat, num_ws=14, w_dim=512, noise_shapes=SHAPES)
    with pytest.raises(LatentError, match="noise shapes"):
        check_compatible(lat, num_ws=4, w_dim=16, noise_shapes=SHAPES[:2])
    with pytest.raises(LatentError, match="fitted with model a"):
        check_compatible(lat, num_ws=4, w_dim=16, noise_shapes=SHAPES, model_sha256="2" * 64,
                         model="b")


def test_bad_latents(tmp_path, rng):
    with pytest.raises(LatentError, match="w_plus must be"):
        Latent(np.zeros((4, 16)), [])
    with pytest.raises(LatentError, match="noise_01 must be"):
        Latent(np.zeros((1, 4, 16)), [np.zeros((1, 1, 4, 4)), np.zeros((2, 1, 8, 8))])
    with pytest.raises(LatentError, match="NaN"):
        Latent(np.full((1, 4, 16), np.nan), [])
    np.savez(tmp_path / "other.npz", w=np.zeros(3))
    with pytest.raises(LatentError, match="not a latent file"):
        load_latent(tmp_path / "other.npz")
    lat = make(rng)
    save_latent(tmp_path / "l.npz", lat)
    with np.load(tmp_path / "l.npz") as z:
        d = dict(z)
    d["format_version"] = np.array(99)
    np.savez(tmp_path / "new.npz", **d)
    with pytest.raises(LatentError, match="version 99 is newer"):
        load_latent(tmp_path / "new.npz")
    del d["noise_01"]
    d["format_version"] = np.array(1)
    np.savez(tmp_path / "gap.npz", **d)
    with pytest.raises(LatentError, match="without gaps"):
        load_latent(tmp_path / "gap.npz")
    (tmp_path / "trunc.npz").write_bytes((tmp_path / "l.npz").read_bytes()[:100])
    with pytest.raises(LatentError, match="not a readable .npz"):
        load_latent(tmp_path / "trunc.npz")


def test_wrongly_typed_values(tmp_path, rng):
    lat = make(rng)
    save_latent(tmp_path / "l.npz", lat)
    with np.load(tmp_path / "l.npz") as z:
        d = dict(z)
    for key, value, message in (("w_plus", np.array(["a"]), "w_plus must be float"),
                                ("loss", np.zeros(3), "loss has the wrong type"),
                                ("format_version", np.array("one"), "format_version must be")):
        bad = {**d, key: value}
        np.savez(tmp_path / "bad.npz", **bad)
        with pytest.raises(LatentError, match=message):
            load_latent(tmp_path / "bad.npz")
    with pytest.raises(LatentError, match="camera_pos must be"):
        make(rng, camera_pos=np.zeros(2))
