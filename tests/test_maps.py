"""The map tensor contract: decode/encode, clamps, conversions, normal conventions."""

import numpy as np
import pytest

from mgan_runtime.errors import MapsError
from mgan_runtime.mapio import maps_to_images
from mgan_runtime.maps import (
    FULL_RANGE,
    GAMMA,
    NEW_CODE_CLAMPS,
    PAPER_CLAMPS,
    Clamps,
    check_maps,
    decode,
    encode,
    flip_normal_y,
    from_metallic_roughness,
    normal_from_rgb,
    normal_from_xy,
    normal_parts,
    normal_to_rgb,
    normal_z2,
    srgb_to_linear,
    to_linear,
    to_metallic_roughness,
)
from mgan_runtime.render import render_flash

from helpers import random_maps


def test_decode_matches_the_contract():
    t = np.zeros((9, 2, 2), np.float32)
    t[0:3] = 0.2
    t[3], t[4] = 0.1, -0.2
    t[5] = -0.5                      # below the paper clamp -0.3
    t[6:9] = -0.8
    d = decode(t, PAPER_CLAMPS)
    np.testing.assert_allclose(d.albedo, 0.6 ** 2.2, rtol=1e-6)
    np.testing.assert_allclose(d.specular, 0.1 ** 2.2, rtol=1e-5)
    np.testing.assert_allclose(d.roughness, 0.35 ** 2.2, rtol=1e-6)   # clamped to -0.3
    np.testing.assert_allclose(d.alpha, 0.35 ** 4.4, rtol=1e-5)
    # by default maps decode as they are (no preset clamp)
    np.testing.assert_allclose(decode(t).roughness, 0.25 ** 2.2, rtol=1e-6)
    n = np.array([0.1, -0.2, np.sqrt(1 - 0.05)])
    np.testing.assert_allclose(d.normal[:, 0, 0], n, rtol=1e-6)
    d_new = decode(t, NEW_CODE_CLAMPS)
    np.testing.assert_allclose(d_new.roughness, 0.25 ** 2.2, rtol=1e-6)


def test_normal_xy_outside_unit_disc_is_renormalized():
    t = np.zeros((9, 1, 1), np.float32)
    t[3], t[4] = 0.9, 0.9
    n = decode(t).normal[:, 0, 0]
    assert abs(np.linalg.norm(n) - 1) < 1e-6 and n[2] > 0


def test_grazing_normal_z_is_exact_in_float32():
    """z of a clamped normal is sqrt(1e-6) / |(x, y, sqrt(1e-6))| as in float64 (float32's
    1 - 1e-6 would make it 0.7 % too large)."""
    xy = np.array([0.9, 0.6], np.float64).reshape(1, 2, 1, 1)
    exact = normal_from_xy(xy)[0, :, 0, 0]
    r2 = 0.9 ** 2 + 0.6 ** 2
    assert exact[2] == pytest.approx(1e-3 / np.sqrt(r2 + 1e-6), rel=1e-9)
    got = normal_from_xy(xy.astype(np.float32))[0, :, 0, 0]
    np.testing.assert_allclose(got, exact, rtol=2e-6)
    for xy2, z2 in [(0.25, 0.75), (1.0, 1e-6), (1.5, 1e-6)]:
        assert normal_z2(np.float32(xy2)) == pytest.approx(z2, rel=1e-4)


def test_encode_inverts_decode(rng):
    maps = random_maps(rng, 2, 16)
    d = decode(maps, FULL_RANGE)
    back = encode(d.albedo, d.normal, d.roughness, d.specular)
    np.testing.assert_allclose(back, maps, atol=2e-5)
    back_xy = encode(d.albedo, d.normal[:, :2], d.roughness, d.specular)
    np.testing.assert_allclose(back_xy, maps, atol=2e-5)


def test_metallic_roughness_round_trip(rng):
    base = rng.uniform(0, 1, (3, 8, 8)).astype(np.float32)
    metal = (rng.uniform(0, 1, (1, 8, 8)) > 0.5).astype(np.float32)
    rough = rng.uniform(0.2, 1, (1, 8, 8)).astype(np.float32)
    normal = np.zeros((3, 8, 8), np.float32)
    normal[2] = 1
    t = from_metallic_roughness(base, metal, rough, normal)
    d = decode(t, FULL_RANGE)
    lin = srgb_to_linear(base)
    np.testing.assert_allclose(d.albedo, lin * (1 - metal), atol=1e-5)
    np.testing.assert_allclose(d.specular, 0.04 * (1 - metal) + lin * metal, atol=1e-5)
    np.testing.assert_allclose(d.roughness, rough, atol=1e-5)
    mr = to_metallic_roughness(t, FULL_RANGE)
    dielectric = metal[0] == 0
    np.testing.assert_allclose(mr["metallic"][0][dielectric], 0, atol=1e-6)
    np.testing.assert_allclose(mr["base_color"][:, dielectric], base[:, dielectric], atol=1e-4)
    bright_metal = (metal[0] == 1) & (lin.max(0) > 0.3)
    assert np.all(mr["metallic"][0][bright_metal] > 0.9)


def test_normal_conventions():
    rgb = np.zeros((3, 1, 1), np.float32)
    rgb[:, 0, 0] = (0.5, 0.75, 0.9)            # tilted towards +y in OpenGL
    gl = normal_from_rgb(rgb, "opengl")
    dx = normal_from_rgb(rgb, "directx")
    assert gl[1, 0, 0] > 0 and dx[1, 0, 0] < 0
    np.testing.assert_allclose(normal_to_rgb(gl), normal_to_rgb(dx, "directx"), atol=1e-6)
    t = encode(np.zeros((3, 1, 1)), gl, np.ones((1, 1, 1)), np.zeros((3, 1, 1)))
    np.testing.assert_allclose(flip_normal_y(t)[4], -t[4])
    with pytest.raises(MapsError, match="convention"):
        normal_from_rgb(rgb, "vulkan")


def test_check_maps_rejects_bad_tensors():
    with pytest.raises(MapsError, match=r"found shape \[3, 4, 4\]"):
        check_maps(np.zeros((3, 4, 4)))
    with pytest.raises(MapsError, match="dtype"):
        check_maps(np.zeros((9, 4, 4), np.uint8))
    with pytest.raises(MapsError, match="NaN"):
        check_maps(np.full((9, 2, 2), np.inf, np.float32))


def test_clamps_serialize():
    c = Clamps(roughness=(-0.5, 0.5))
    assert Clamps.from_dict(c.to_dict()) == c
    lo, hi = c.bounds()
    assert lo[5] == -0.5 and hi[5] == 0.5 and lo[0] == -1


def _normal_xy(rng, size=16):
    """Encoded normal x, y in [-1, 1]^2: about a fifth of the pixels are grazing (x^2+y^2 >= 1)."""
    return rng.uniform(-1, 1, (2, size, size))


def test_shared_normal_decoder_parts_and_torch_twin(rng):
    xy = _normal_xy(rng)
    n = normal_from_xy(xy)
    nx, ny, nz, z, inv_len = normal_parts(xy[0:1], xy[1:2])
    np.testing.assert_allclose(np.concatenate([nx, ny, nz]), n, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(n, axis=0), 1, atol=1e-12)
    np.testing.assert_allclose(z ** 2, normal_z2(xy[0:1] ** 2 + xy[1:2] ** 2), rtol=1e-12)
    np.testing.assert_allclose(n[:2] / n[2:], xy / z, rtol=1e-10)    # direction (x, y, z)
    torch = pytest.importorskip("torch")
    from mgan_training.render import normal_from_xy as torch_normal
    np.testing.assert_allclose(torch_normal(torch.from_numpy(xy)).numpy(), n, atol=1e-12)


def test_map_images_show_the_shared_normal(rng):
    maps = random_maps(rng, size=16)[0]
    maps[3:5] = _normal_xy(rng).astype(np.float32)
    img = maps_to_images(maps)["normal"]
    np.testing.assert_allclose(img, (normal_from_xy(maps[3:5]) + 1) / 2, atol=1e-6)


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_renderers_shade_with_the_shared_normal(rng, backend):
    """Two materials that differ only in their (dielectric-free, F0 = 0) albedo: the difference
    of their linear renders is (a0 - a1) / pi * max(n.l, 0) / d^2 with n from
    ``normal_from_xy``, whatever the specular lobe adds to both."""
    size, width = 16, 4.0
    xy = _normal_xy(rng, size)
    albedo = (0.2, 0.7)                                        # linear
    maps = np.zeros((2, 9, size, size))
    maps[:, 3:5] = xy
    maps[:, 5] = 0.5
    maps[:, 6:9] = -1.0                                        # F0 = 0
    for k, a in enumerate(albedo):
        maps[k, 0:3] = 2 * a ** (1 / GAMMA) - 1
    cam = np.array([[1.0, -2.0, 12.0]])
    if backend == "numpy":
        L = [render_flash(maps[k:k + 1], cam, cam, 1.0, width, linear=True)[0, 0]
             for k in range(2)]
    else:
        torch = pytest.importorskip("torch")
        from mgan_training.render import render_flash as torch_render_flash
        L = [torch_render_flash(torch.from_numpy(maps[k:k + 1]), cam, cam, 1.0, width,
                                linear=True)[0, 0].numpy() for k in range(2)]
    j = (np.arange(size) + 0.5) / size - 0.5
    p = np.stack([np.broadcast_to(j[None, :] * width, (size, size)),
                  np.broadcast_to(-j[:, None] * width, (size, size)), np.zeros((size, size))])
    to_light = cam[0][:, None, None] - p
    d2 = (to_light ** 2).sum(0)
    n_l = np.maximum((normal_from_xy(xy) * to_light).sum(0) / np.sqrt(d2), 0)
    a = [to_linear(maps[k, 0]) for k in range(2)]
    np.testing.assert_allclose(L[0] - L[1], (a[0] - a[1]) / np.pi * n_l / d2, rtol=1e-9,
                               atol=1e-15)
    assert (n_l == 0).any() and (n_l > 0).mean() > 0.5
