"""Both renderers against an independent float64 transcription of reference section 2.

The transcription below is written from the reference's formulas (section 2.5 pseudo-code and
2.2-2.4), not from the production renderers: plain vectors, ``n.h`` (not ``|n x h|``), one view
at a time, float64 throughout. It covers what the golden pixels of section 2.8 cannot: strong
specular lobes at the lowest roughness of both clamp presets.
"""

import numpy as np
import pytest

from mgan_runtime.capture import load_capture
from mgan_runtime.maps import NEW_CODE_CLAMPS, PAPER_CLAMPS, clamp
from mgan_runtime.render import render_flash, render_flash_vjp

from helpers import YELLOW_BOX, require_shared

EPS = 1e-6


def reference_render(t, camera_pos, light_pos, power, size, linear=False):
    """Section 2.5 in float64 for already clamped maps ``t`` [9, H, W]: [N, 3, H, W] gamma
    (or the linear radiance before the output clamp)."""
    t = np.asarray(t, np.float64)
    _, h, w = t.shape
    albedo = ((t[0:3] + 1) / 2) ** 2.2
    f0 = ((t[6:9] + 1) / 2) ** 2.2
    rho = ((t[5] + 1) / 2) ** 2.2
    nxy2 = np.clip(t[3] ** 2 + t[4] ** 2, 0.0, 1.0 - 1e-6)
    n = np.stack([t[3], t[4], np.sqrt(1.0 - nxy2)])
    n = n / np.linalg.norm(n, axis=0)
    col = (np.arange(w) + 0.5) / w - 0.5
    row = (np.arange(h) + 0.5) / h - 0.5
    p = np.stack([np.broadcast_to(col[None, :] * size, (h, w)),
                  np.broadcast_to(-row[:, None] * size, (h, w)), np.zeros((h, w))])
    a = rho ** 2
    k = a / 2 + EPS
    out = []
    for cam, light in zip(np.asarray(camera_pos, np.float64), np.asarray(light_pos, np.float64)):
        v = cam[:, None, None] - p
        v = v / np.linalg.norm(v, axis=0)
        to_light = light[:, None, None] - p
        d2 = np.sum(to_light ** 2, axis=0)
        lv = to_light / np.sqrt(d2)
        hv = lv + v
        hv = hv / np.linalg.norm(hv, axis=0)
        nv = np.maximum(np.sum(n * v, axis=0), 0)
        nl = np.maximum(np.sum(n * lv, axis=0), 0)
        nh = np.maximum(np.sum(n * hv, axis=0), 0)
        vh = np.maximum(np.sum(v * hv, axis=0), 0)
        D = a ** 2 / (np.pi * (nh ** 2 * (a ** 2 - 1) + 1) ** 2 + EPS)
        F = f0 + (1 - f0) * 2.0 ** ((-5.55473 * vh - 6.98316) * vh)
        G = nv / (nv * (1 - k) + k) * nl / (nl * (1 - k) + k)
        f = albedo / np.pi * (1 - f0) + D * F * G / (4 * nv * nl + EPS)
        radiance = np.asarray(power, np.float64).reshape(3, 1, 1) * f * nl / d2
        out.append(radiance if linear else np.clip(radiance, 1e-6, 1) ** (1 / 2.2))
    return np.stack(out)


def constant_maps(values, size=256):
    return np.broadcast_to(np.asarray(values, np.float32)[:, None, None], (9, size, size)).copy()


# A glossy constant material seen from a real capture's first view (reported in issue 10):
# roughness -0.5 is the lowest value of the newer code's clamp preset.
GLOSSY = (-0.505, -0.716, -0.947, 0.1665, -0.2147, -0.5, -0.264, 0.636, 0.322)
GLOSSY_VIEW = (1.0125, 0.2928, 16.7058)


def test_glossy_constant_material_matches_reference():
    t = constant_maps(GLOSSY)
    cam = np.array([GLOSSY_VIEW])
    ref = reference_render(t, cam, cam, [1500] * 3, 6.848)
    assert ref[0, 2, 16, 46] == pytest.approx(0.26652, abs=2e-5)
    got = render_flash(t, cam, cam, 1500, 6.848)            # default: no preset clamp
    assert got[0, 2, 16, 46] == pytest.approx(ref[0, 2, 16, 46], abs=1e-5)
    assert np.abs(got - ref).max() < 5e-5
    # the paper preset raises roughness to -0.3: a different (duller) material, on request only
    dull = render_flash(t, cam, cam, 1500, 6.848, clamps=PAPER_CLAMPS)
    assert np.abs(dull - ref).max() > 0.1


def strong_lobe_closed_form(t_rough, t_spec, albedo_t=(0.2, 0.0, -0.4), dist=16.0):
    """Linear radiance of a flat normal with camera = light straight above a pixel centre:
    n = v = l = h, so D = a^2 / (pi a^4 + eps), G = 1, F = F0 + (1 - F0) 2^(A + B)."""
    rho = ((t_rough + 1) / 2) ** 2.2
    a = rho ** 2
    k = a / 2 + EPS
    D = a ** 2 / (np.pi * a ** 4 + EPS)
    G = (1 / (1 - k + k)) ** 2
    f0 = ((t_spec + 1) / 2) ** 2.2
    F = f0 + (1 - f0) * 2.0 ** (-5.55473 - 6.98316)
    albedo = ((np.asarray(albedo_t) + 1) / 2) ** 2.2
    f = albedo / np.pi * (1 - f0) + D * F * G / (4 + EPS)
    return 1500 * f / dist ** 2


# Golden pixels with a strong specular lobe (specular 0.6, roughness at the lower end of both
# clamp presets): gamma-encoded RGB of the section 2 image model, from the float64
# transcription above (which the closed form checks at the peak). Camera = light =
# (0.013375, -0.013375, 16) cm lies exactly above the centre of pixel (128, 128); the pixels
# lie on the flank of the highlight, where a wrong D, G or epsilon shows at once.
LOBE_VIEW = (0.013375, -0.013375, 16.0)
STRONG_LOBE_PIXELS = {
    -0.5: {
        (128, 149): (1.000000, 0.969805, 0.918129),
        (128, 160): (0.661665, 0.600570, 0.502342),
        (143, 143): (0.993974, 0.957669, 0.905158),
        (128, 166): (0.596225, 0.526001, 0.406035),
        (100, 150): (0.617076, 0.550028, 0.438087),
    },
    -0.3: {
        (128, 173): (1.000000, 0.996496, 0.946914),
        (128, 190): (0.709959, 0.654987, 0.569328),
        (160, 160): (1.000000, 0.988179, 0.938071),
        (128, 207): (0.597109, 0.528517, 0.412213),
        (40, 60): (0.530360, 0.451559, 0.304179),
    },
}


@pytest.mark.parametrize("backend", ["numpy", "torch"])
@pytest.mark.parametrize("t_rough", [-0.5, -0.3])
def test_strong_specular_golden_pixels(backend, t_rough):
    t = constant_maps((0.2, 0.0, -0.4, 0.0, 0.0, t_rough, 0.6, 0.6, 0.6))
    cam = np.array([LOBE_VIEW])
    # the peak saturates in gamma space: check it in linear radiance against the closed form
    peak = reference_render(t, cam, cam, [1500] * 3, 6.848, linear=True)[0, :, 128, 128]
    np.testing.assert_allclose(peak, strong_lobe_closed_form(t_rough, 0.6), rtol=1e-6)
    ref = reference_render(t, cam, cam, [1500] * 3, 6.848)[0]
    golden = STRONG_LOBE_PIXELS[t_rough]
    for (i, j), rgb in golden.items():
        np.testing.assert_allclose(ref[:, i, j], rgb, atol=2e-6)
    if backend == "numpy":
        got = render_flash(t, cam, cam, 1500, 6.848)[0]
        got_peak = render_flash(t, cam, cam, 1500, 6.848, linear=True)[0, :, 128, 128]
    else:
        torch = pytest.importorskip("torch")
        from mgan_training.render import render_flash as torch_render_flash
        got = torch_render_flash(torch.from_numpy(t), cam, cam, 1500, 6.848)[0].numpy()
        got_peak = torch_render_flash(torch.from_numpy(t), cam, cam, 1500, 6.848,
                                      linear=True)[0, :, 128, 128].numpy()
    for (i, j), rgb in golden.items():
        np.testing.assert_allclose(got[:, i, j], rgb, atol=1e-5, err_msg=f"pixel {(i, j)}")
    np.testing.assert_allclose(got_peak, peak, rtol=1e-4)


def yellow_box_views():
    require_shared(YELLOW_BOX)
    cap = load_capture(YELLOW_BOX, 32)
    return cap.camera_pos, cap.image_size


@pytest.mark.parametrize("preset", ["paper", "new"])
@pytest.mark.parametrize("collocated", [True, False], ids=["collocated", "separate"])
@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_random_maps_match_reference_at_real_views(preset, collocated, backend):
    cam, size = yellow_box_views()
    clamps = {"paper": PAPER_CLAMPS, "new": NEW_CODE_CLAMPS}[preset]
    rng = np.random.default_rng(7 if collocated else 8)
    raw = rng.uniform(-1, 1, (9, 256, 256)).astype(np.float32)
    t = clamp(raw, clamps)
    # a phone flash a few cm from the lens, for the separate-light case
    light = cam if collocated else cam + np.array([2.5, -1.5, 0.4])
    ref = reference_render(t, cam, light, [1500] * 3, size)
    if backend == "numpy":
        got = render_flash(raw, cam, light, 1500, size, clamps=clamps)
    else:
        torch = pytest.importorskip("torch")
        from mgan_training.render import render_flash as torch_render_flash
        got = torch_render_flash(torch.from_numpy(raw), cam, light, 1500, size,
                                 clamps=clamps).numpy()
    err = np.abs(got.astype(np.float64) - ref)
    assert err.max() <= 5e-4, f"max {err.max():.3g}"
    assert err.mean() <= 2e-6, f"mean {err.mean():.3g}"


def test_vjp_at_glossy_material_matches_reference_finite_differences():
    """The VJP of the numpy renderer at roughness near -0.5, against central differences of
    the float64 reference (not of the renderer itself)."""
    rng = np.random.default_rng(3)
    t = rng.uniform(-1, 1, (9, 12, 12))
    t[5] = rng.uniform(-0.5, -0.4, (12, 12))
    t[3:5] *= 0.3
    cam = np.array([[0.4, -0.3, 8.0], [-1.0, 0.5, 9.0]])
    light = cam + np.array([0.7, 0.2, 0.0])
    size = 1.5
    gout = rng.normal(size=(2, 3, 12, 12))
    _, grad = render_flash_vjp(t, cam, light, 1500, size, gout, clamps=None)

    def loss(x):
        return float(np.sum(reference_render(x, cam, light, [1500] * 3, size) * gout))

    for c, i, j in [(5, 3, 4), (5, 7, 7), (6, 2, 9), (3, 5, 5), (4, 8, 1), (0, 6, 2)]:
        e = np.zeros_like(t)
        h = 1e-6
        e[c, i, j] = h
        fd = (loss(t + e) - loss(t - e)) / (2 * h)
        assert grad[c, i, j] == pytest.approx(fd, rel=1e-5, abs=1e-7), (c, i, j)
