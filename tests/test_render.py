"""The numpy and torch flash renderers: golden values, closed form, parity, gradients."""

import numpy as np
import pytest
import scipy.optimize
import torch

from mgan_runtime.errors import CaptureError, MapsError
from mgan_runtime.maps import GAMMA, NEW_CODE_CLAMPS, PAPER_CLAMPS
from mgan_runtime.render import OUT_MIN, flash_geometry, render_flash, render_flash_vjp
from mgan_training import render as torch_render

from helpers import random_maps, yellow_box_geometry

# reference section 2.8: golden pixels of the official renderer (CPU, float32)
GOLDEN = {
    (0, 0, 16): {(0, 0): (0.765711, 0.639813, 0.390302), (128, 128): (0.785165, 0.654399, 0.392995),
                 (64, 192): (0.776979, 0.647573, 0.388886), (255, 255): (0.717364, 0.597808, 0.358703)},
    (3, 3, 16): {(0, 0): (0.723791, 0.603181, 0.361991), (128, 128): (0.742838, 0.619044, 0.371471),
                 (64, 192): (0.775244, 0.646077, 0.387798), (255, 255): (0.680980, 0.567486, 0.340503)},
    (-3, 0, 16): {(0, 0): (0.792400, 0.666509, 0.422308), (128, 128): (0.759806, 0.633190, 0.379982),
                  (64, 192): (0.733493, 0.611256, 0.366796), (255, 255): (0.663635, 0.553032, 0.331829)},
}


def constant_maps(albedo, normal, rough, spec, size=256):
    t = np.zeros((9, size, size), np.float32)
    t[0:3] = np.array(albedo, np.float32)[:, None, None]
    t[3:5] = np.array(normal, np.float32)[:, None, None]
    t[5] = rough
    t[6:9] = np.array(spec, np.float32)[:, None, None]
    return t


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_golden_pixels(backend):
    t = constant_maps((0.2, 0.0, -0.4), (0.1, -0.2), -0.2, (-0.8,) * 3)
    for cam, pixels in GOLDEN.items():
        if backend == "numpy":
            img = render_flash(t, [cam], [cam], 1500, 6.848)
        else:
            img = torch_render.render_flash(torch.from_numpy(t), [cam], [cam], 1500, 6.848).numpy()
        for (i, j), rgb in pixels.items():
            np.testing.assert_allclose(img[0, :, i, j], rgb, atol=1e-5, err_msg=f"{cam} {(i, j)}")


def closed_form_pixel():
    """Flat normal, camera = light exactly above the pixel: n = l = v = h, G = 1."""
    t_alb = np.array([0.2, 0.0, -0.4])
    albedo = ((t_alb + 1) / 2) ** 2.2
    f0 = ((-0.5 + 1) / 2) ** 2.2
    rho = ((0.6 + 1) / 2) ** 2.2
    a = rho * rho
    D = a * a / (np.pi * (a * a) ** 2 + 1e-6)       # nh = 1: (a^2 - 1) + 1 = a^2
    F = f0 + (1 - f0) * 2 ** (-5.55473 - 6.98316)
    k = a / 2 + 1e-6
    G = (1 / (1 - k + k)) ** 2
    f = albedo / np.pi * (1 - f0) + D * F * G / (4 + 1e-6)
    return np.clip(1500 * f / 16 ** 2, 1e-6, 1) ** (1 / 2.2)


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_closed_form_pixel(backend):
    expected = closed_form_pixel()
    np.testing.assert_allclose(expected, (0.8696236, 0.7586308, 0.5639239), atol=1e-6)
    t = constant_maps((0.2, 0.0, -0.4), (0.0, 0.0), 0.6, (-0.5,) * 3)
    cam = [(0.013375, -0.013375, 16)]
    if backend == "numpy":
        img = render_flash(t, cam, cam, 1500, 6.848)
    else:
        img = torch_render.render_flash(torch.from_numpy(t), cam, cam, 1500, 6.848).numpy()
    np.testing.assert_allclose(img[0, :, 128, 128], expected, atol=1e-5)


@pytest.mark.parametrize("collocated", [True, False])
def test_numpy_equals_torch_at_capture_geometry(rng, collocated):
    cam, light, power, size = yellow_box_geometry()
    if not collocated:
        light = light + rng.normal(0, 1.5, light.shape)
    maps = random_maps(rng, 1, 128)
    a = render_flash(maps, cam, light, power, size)
    b = torch_render.render_flash(torch.from_numpy(maps), cam, light, power, size).numpy()
    assert a.shape == (9, 3, 128, 128)
    np.testing.assert_allclose(a, b, atol=1e-5)
    # one material per view, linear output
    maps9 = random_maps(rng, 9, 32)
    a = render_flash(maps9, cam, light, power, size, linear=True)
    b = torch_render.render_flash(torch.from_numpy(maps9), cam, light, power, size,
                                  linear=True).numpy()
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_broadcast_equals_per_view(rng):
    cam, light, power, size = yellow_box_geometry()
    maps = random_maps(rng, 1, 32)
    a = render_flash(maps, cam, light, power, size)
    b = render_flash(np.repeat(maps, 9, 0), cam, light, power, size)
    np.testing.assert_array_equal(a, b)
    assert render_flash(maps[0], cam[:1], light[:1], power, size).shape == (1, 3, 32, 32)


def test_torch_gradcheck_float64(rng):
    cam, light, power, size = yellow_box_geometry()
    light = light + rng.normal(0, 1.0, light.shape)
    maps = torch.from_numpy(random_maps(rng, 1, 6, np.float64)).requires_grad_(True)
    lp = torch.tensor(light[:3], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda m, l: torch_render.render_flash(m, cam[:3], l, power, size, linear=True), (maps, lp))
    assert torch.autograd.gradcheck(
        lambda m: torch_render.render_flash(m, cam[:3], cam[:3], power, size * 3), (maps,))


@pytest.mark.parametrize("collocated,linear", [(True, False), (False, False), (False, True)])
def test_numpy_vjp_matches_finite_differences(rng, collocated, linear):
    cam, light, power, size = yellow_box_geometry()
    cam, light = cam[:3], light[:3]
    if not collocated:
        light = light + rng.normal(0, 1.5, light.shape)
    shape = (1, 9, 5, 5)
    x0 = random_maps(rng, 1, 5, np.float64).ravel()
    w = rng.normal(size=(3, 3, 5, 5))
    size = size * 4     # a wide plane: more varied directions over 5 x 5 pixels

    def fun(x):
        return float(np.sum(w * render_flash(x.reshape(shape), cam, light, power, size,
                                             linear=linear)))

    def grad(x):
        return render_flash_vjp(x.reshape(shape), cam, light, power, size, w,
                                linear=linear)[1].ravel()

    err = scipy.optimize.check_grad(fun, grad, x0, epsilon=1e-7)
    assert err < 1e-5 * max(1.0, np.linalg.norm(grad(x0)))


def test_numpy_vjp_equals_torch_autograd(rng):
    cam, light, power, size = yellow_box_geometry()
    light = light + rng.normal(0, 1.0, light.shape)
    maps = random_maps(rng, 1, 24, np.float64)
    maps[0, 5, :3] = -0.6          # below the roughness clamp: zero gradient there
    maps[0, 3:5, :2] = 0.9         # x^2 + y^2 > 1: the normal's z is clamped
    g = rng.normal(size=(9, 3, 24, 24))
    img, grad = render_flash_vjp(maps, cam, light, power, size, g, clamps=PAPER_CLAMPS)
    img_t, grad_t = torch_render.render_flash_vjp(torch.from_numpy(maps), cam, light, power,
                                                  size, torch.from_numpy(g), clamps=PAPER_CLAMPS)
    np.testing.assert_allclose(img, img_t.numpy(), atol=1e-10)
    np.testing.assert_allclose(grad, grad_t.numpy(), rtol=1e-7, atol=1e-9)
    assert np.all(grad[0, 5, :3] == 0)


def test_clamps_are_applied(rng):
    cam = [(0, 0, 16)]
    maps = constant_maps((0.2, 0.0, -0.4), (0.1, -0.2), -0.9, (-0.8,) * 3, 8)
    clamped = maps.copy()
    clamped[5] = -0.3
    np.testing.assert_array_equal(render_flash(maps, cam, cam, 1500, 6.848,
                                               clamps=PAPER_CLAMPS),
                                  render_flash(clamped, cam, cam, 1500, 6.848))
    other = render_flash(maps, cam, cam, 1500, 6.848, clamps=NEW_CODE_CLAMPS)
    assert not np.allclose(other, render_flash(clamped, cam, cam, 1500, 6.848))
    # the default draws the maps as they are: no preset clamp
    np.testing.assert_array_equal(render_flash(maps, cam, cam, 1500, 6.848),
                                  render_flash(maps, cam, cam, 1500, 6.848, clamps=None))


def test_bad_inputs(rng):
    maps = random_maps(rng, 2, 8)
    cam = np.array([[0, 0, 16.0]] * 3)
    with pytest.raises(MapsError, match="2 materials for 3 views"):
        render_flash(maps, cam, cam, 1500, 6.8)
    with pytest.raises(MapsError, match=r"\[N, 9, H, W\]"):
        render_flash(maps[:, :7], cam, cam, 1500, 6.8)
    with pytest.raises(CaptureError, match="image size"):
        render_flash(maps[:1], cam, cam, 1500, -1.0)
    with pytest.raises(CaptureError, match="light positions"):
        render_flash(maps[:1], cam, cam[:2], 1500, 6.8)
    bad = maps[:1].copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(MapsError, match="NaN"):
        render_flash(bad, cam, cam, 1500, 6.8)


def test_precomputed_geometry_gives_the_same_image(rng):
    cam, light, power, size = yellow_box_geometry()
    maps = random_maps(rng, 1, 16)
    geo = flash_geometry(cam, light, size, 16, 16)
    np.testing.assert_array_equal(render_flash(maps, cam, light, power, size, geometry=geo),
                                  render_flash(maps, cam, light, power, size))
    g = rng.normal(size=(9, 3, 16, 16)).astype(np.float32)
    np.testing.assert_array_equal(
        render_flash_vjp(maps, cam, light, power, size, g, geometry=geo)[1],
        render_flash_vjp(maps, cam, light, power, size, g)[1])
    with pytest.raises(MapsError, match="geometry is for 9 views"):
        render_flash(maps[..., :8, :8], cam, light, power, size, geometry=geo)
    tgeo = torch_render.flash_geometry(cam, light, size, 16, 16)
    a = torch_render.render_flash(torch.from_numpy(maps), None, None, power, size, geometry=tgeo)
    b = torch_render.render_flash(torch.from_numpy(maps), cam, light, power, size)
    torch.testing.assert_close(a, b)


def test_torch_gamma_encoding_and_its_one_pass_gradient():
    """``gamma_encode`` is ``clamp(L, OUT_MIN, 1) ** (1 / 2.2)``, and its backward equals
    autograd's through clamp and pow: zero where the clamp clips (below OUT_MIN, above 1),
    passing at the bounds themselves as clamp's does; a second derivative raises rather than
    being wrong."""
    x = torch.tensor([-1.0, 0.0, OUT_MIN / 2, OUT_MIN, 1e-3, 0.2, 0.7, 1.0, 1.0 + 1e-9, 3.0],
                     dtype=torch.float64)
    a = x.clone().requires_grad_(True)
    b = x.clone().requires_grad_(True)
    ya = torch_render.gamma_encode(a)
    yb = b.clamp(OUT_MIN, 1.0) ** (1 / GAMMA)
    torch.testing.assert_close(ya, yb, rtol=0, atol=0)
    g = torch.linspace(0.5, 2.0, len(x), dtype=torch.float64)
    ya.backward(g)
    yb.backward(g)
    torch.testing.assert_close(a.grad, b.grad, rtol=1e-12, atol=0)
    assert a.grad[0] == 0 and a.grad[-1] == 0 and a.grad[3] > 0 and a.grad[7] > 0
    c = torch.full((3,), 0.3, dtype=torch.float64, requires_grad=True)
    (gc,) = torch.autograd.grad(torch_render.gamma_encode(c).sum(), c, create_graph=True)
    with pytest.raises(RuntimeError):
        gc.sum().backward()
