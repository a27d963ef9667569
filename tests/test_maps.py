"""The map tensor contract: decode/encode, clamps, conversions, normal conventions."""

import numpy as np
import pytest

from mgan_runtime import maps as M
from mgan_runtime.errors import MapsError

from helpers import random_maps


def test_decode_matches_the_contract():
    t = np.zeros((9, 2, 2), np.float32)
    t[0:3] = 0.2
    t[3], t[4] = 0.1, -0.2
    t[5] = -0.5                      # below the paper clamp -0.3
    t[6:9] = -0.8
    d = M.decode(t, M.PAPER_CLAMPS)
    np.testing.assert_allclose(d.albedo, 0.6 ** 2.2, rtol=1e-6)
    np.testing.assert_allclose(d.specular, 0.1 ** 2.2, rtol=1e-5)
    np.testing.assert_allclose(d.roughness, 0.35 ** 2.2, rtol=1e-6)   # clamped to -0.3
    np.testing.assert_allclose(d.alpha, 0.35 ** 4.4, rtol=1e-5)
    # by default maps decode as they are (no preset clamp)
    np.testing.assert_allclose(M.decode(t).roughness, 0.25 ** 2.2, rtol=1e-6)
    n = np.array([0.1, -0.2, np.sqrt(1 - 0.05)])
    np.testing.assert_allclose(d.normal[:, 0, 0], n, rtol=1e-6)
    d_new = M.decode(t, M.NEW_CODE_CLAMPS)
    np.testing.assert_allclose(d_new.roughness, 0.25 ** 2.2, rtol=1e-6)


def test_normal_xy_outside_unit_disc_is_renormalized():
    t = np.zeros((9, 1, 1), np.float32)
    t[3], t[4] = 0.9, 0.9
    n = M.decode(t).normal[:, 0, 0]
    assert abs(np.linalg.norm(n) - 1) < 1e-6 and n[2] > 0


def test_grazing_normal_z_is_exact_in_float32():
    """z of a clamped normal is sqrt(1e-6) / |(x, y, sqrt(1e-6))| as in float64 (float32's
    1 - 1e-6 would make it 0.7 % too large)."""
    xy = np.array([0.9, 0.6], np.float64).reshape(1, 2, 1, 1)
    exact = M.normal_from_xy(xy)[0, :, 0, 0]
    r2 = 0.9 ** 2 + 0.6 ** 2
    assert exact[2] == pytest.approx(1e-3 / np.sqrt(r2 + 1e-6), rel=1e-9)
    got = M.normal_from_xy(xy.astype(np.float32))[0, :, 0, 0]
    np.testing.assert_allclose(got, exact, rtol=2e-6)
    for xy2, z2 in [(0.25, 0.75), (1.0, 1e-6), (1.5, 1e-6)]:
        assert M.normal_z2(np.float32(xy2)) == pytest.approx(z2, rel=1e-4)


def test_encode_inverts_decode(rng):
    maps = random_maps(rng, 2, 16)
    d = M.decode(maps, M.FULL_RANGE)
    back = M.encode(d.albedo, d.normal, d.roughness, d.specular)
    np.testing.assert_allclose(back, maps, atol=2e-5)
    back_xy = M.encode(d.albedo, d.normal[:, :2], d.roughness, d.specular)
    np.testing.assert_allclose(back_xy, maps, atol=2e-5)


def test_metallic_roughness_round_trip(rng):
    base = rng.uniform(0, 1, (3, 8, 8)).astype(np.float32)
    metal = (rng.uniform(0, 1, (1, 8, 8)) > 0.5).astype(np.float32)
    rough = rng.uniform(0.2, 1, (1, 8, 8)).astype(np.float32)
    normal = np.zeros((3, 8, 8), np.float32)
    normal[2] = 1
    t = M.from_metallic_roughness(base, metal, rough, normal)
    d = M.decode(t, M.FULL_RANGE)
    lin = M.srgb_to_linear(base)
    np.testing.assert_allclose(d.albedo, lin * (1 - metal), atol=1e-5)
    np.testing.assert_allclose(d.specular, 0.04 * (1 - metal) + lin * metal, atol=1e-5)
    np.testing.assert_allclose(d.roughness, rough, atol=1e-5)
    mr = M.to_metallic_roughness(t, M.FULL_RANGE)
    dielectric = metal[0] == 0
    np.testing.assert_allclose(mr["metallic"][0][dielectric], 0, atol=1e-6)
    np.testing.assert_allclose(mr["base_color"][:, dielectric], base[:, dielectric], atol=1e-4)
    bright_metal = (metal[0] == 1) & (lin.max(0) > 0.3)
    assert np.all(mr["metallic"][0][bright_metal] > 0.9)


def test_normal_conventions():
    rgb = np.zeros((3, 1, 1), np.float32)
    rgb[:, 0, 0] = (0.5, 0.75, 0.9)            # tilted towards +y in OpenGL
    gl = M.normal_from_rgb(rgb, "opengl")
    dx = M.normal_from_rgb(rgb, "directx")
    assert gl[1, 0, 0] > 0 and dx[1, 0, 0] < 0
    np.testing.assert_allclose(M.normal_to_rgb(gl), M.normal_to_rgb(dx, "directx"), atol=1e-6)
    t = M.encode(np.zeros((3, 1, 1)), gl, np.ones((1, 1, 1)), np.zeros((3, 1, 1)))
    np.testing.assert_allclose(M.flip_normal_y(t)[4], -t[4])
    with pytest.raises(MapsError, match="convention"):
        M.normal_from_rgb(rgb, "vulkan")


def test_check_maps_rejects_bad_tensors():
    with pytest.raises(MapsError, match=r"found shape \[3, 4, 4\]"):
        M.check_maps(np.zeros((3, 4, 4)))
    with pytest.raises(MapsError, match="dtype"):
        M.check_maps(np.zeros((9, 4, 4), np.uint8))
    with pytest.raises(MapsError, match="NaN"):
        M.check_maps(np.full((9, 2, 2), np.inf, np.float32))


def test_clamps_serialize():
    c = M.Clamps(roughness=(-0.5, 0.5))
    assert M.Clamps.from_dict(c.to_dict()) == c
    lo, hi = c.bounds()
    assert lo[5] == -0.5 and hi[5] == 0.5 and lo[0] == -1
