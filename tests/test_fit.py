"""Fitting (mgan_training.fit): optimizers, strategies, start selection, recovery of a known
latent, embedding, the per-pixel baseline and the refinement, NaN, the abort flag and resume.
Small random generators (32 px) keep it fast."""

import threading
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from mgan_runtime.capture import load_capture
from mgan_runtime.errors import MganError
from mgan_runtime.mapio import load_maps
from mgan_runtime.maps import PAPER_CLAMPS
from mgan_training.fit import (
    EmbedConfig,
    FitConfig,
    LatentCode,
    PixelFitConfig,
    SignAdam,
    choose_start,
    coverage_prior,
    decode_latent,
    embed_maps,
    fit_latent,
    fit_pixels,
    highlight_coverage,
    image_loss,
    layer_weights_of,
    mean_latent,
    noise_regularization,
    phase_of,
    pixel_start,
    select_refinement,
)
from mgan_training.fit.latent_fit import check_resume
from mgan_training.vgg import PyramidFeatures

from helpers_fit import (
    EXAMPLE,
    known_target,
    nan_renders_after,
    single_torch_thread,
    small_generator,
    views_of,
)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    yield from single_torch_thread()


@pytest.fixture(scope="module")
def gen():
    return small_generator()


@pytest.fixture(scope="module")
def target(gen):
    return known_target(gen)


# ---------------------------------------------------------------------------------------------
# Optimizers, strategies, start selection


def test_sign_step_is_exactly_lr():
    g = torch.Generator().manual_seed(0)
    p0 = torch.zeros(1000)
    grad = torch.randn(1000, generator=g).sign() * torch.logspace(-2, 1.3, 1000)
    p_sign = p0.clone().requires_grad_(True)
    p_sign.grad = grad.clone()
    SignAdam([p_sign], lr=0.02).step()
    step = p_sign.detach() - p0
    # -lr g / (|g| + 1e-8): +-lr to within eps / |g| <= 1e-6
    torch.testing.assert_close(step, -0.02 * grad.sign(), rtol=1.5e-6, atol=0)
    # ... which is what a freshly built Adam does (the authors' code)
    p0 = torch.randn(1000, generator=g)
    p_sign = p0.clone().requires_grad_(True)
    p_sign.grad = grad.clone()
    SignAdam([p_sign], lr=0.02).step()
    p_adam = p0.clone().requires_grad_(True)
    p_adam.grad = grad.clone()
    torch.optim.Adam([p_adam], lr=0.02, betas=(0.9, 0.999)).step()
    torch.testing.assert_close(p_sign.detach(), p_adam.detach(), rtol=1e-6, atol=1e-7)


def test_sign_optimizer_in_a_fit_moves_every_w_entry_by_lr(gen, target):
    code, cap, _ = target
    start = mean_latent(gen)
    r = fit_latent(gen, views_of(cap, range(7)), FitConfig(iterations=1, optimizer="sign", strategy=1),
                     None, {"mean": start})
    delta = np.abs(r.state.w_plus - start.w_plus.numpy())
    moved = delta > 0
    assert moved.mean() > 0.99
    # lr |g| / (|g| + 1e-8): lr itself except for the tiniest gradients
    assert np.all(delta[moved] <= 0.02 * (1 + 1e-5)) and np.all(delta[moved] >= 0.019)
    assert np.median(delta[moved]) == pytest.approx(0.02, rel=2e-5)   # float32 rounding of w
    assert all(np.array_equal(a, b.numpy()) for a, b in zip(r.state.noise, start.noise))


def test_phase_schedules():
    assert [phase_of(1, i) for i in range(3)] == ["w"] * 3
    assert [phase_of(2, i) for i in range(3)] == ["joint"] * 3
    seq = [phase_of(3, i) for i in range(45)]
    assert seq == (["w"] * 10 + ["noise"] * 10) * 2 + ["w"] * 5
    assert [phase_of(3, i, 2, 3) for i in range(6)] == ["w", "w", "noise", "noise", "noise", "w"]
    cfg = FitConfig()
    assert layer_weights_of(cfg, "w") == pytest.approx((1 / 14, 1 / 14, 4 / 14, 8 / 14))
    assert layer_weights_of(cfg, "noise") == pytest.approx((8 / 19, 8 / 19, 2 / 19, 1 / 19))
    with pytest.raises(MganError):
        FitConfig(strategy=4)


@pytest.mark.parametrize("strategy", [1, 2, 3])
def test_strategies_update_what_they_say(gen, target, strategy):
    _, cap, _ = target
    start = mean_latent(gen)
    snaps = []
    fit_latent(gen, views_of(cap, range(7)),
                 FitConfig(iterations=24, strategy=strategy, latent_steps=4, noise_steps=3),
                 None, {"mean": start}, callback=lambda it, info: snaps.append(info["snapshot"]()))
    prev_w, prev_n = start.w_plus.numpy(), [n.numpy() for n in start.noise]
    for it, s in enumerate(snaps):
        w_changed = not np.array_equal(s.w_plus, prev_w)
        n_changed = any(not np.array_equal(a, b) for a, b in zip(s.noise, prev_n))
        phase = phase_of(strategy, it, 4, 3)
        assert s.history[0]["phase"][it] == phase
        assert w_changed == (phase in ("w", "joint")), it
        assert n_changed == (phase in ("noise", "joint")), it
        prev_w, prev_n = s.w_plus, s.noise


def test_choose_start_uses_a_smoothed_loss():
    hist = {"spiky": [5.0, 5.0, 5.0, 5.0, 1.0], "steady": [2.0] * 5}
    assert choose_start(hist, window=1)[0] == "spiky"       # the authors' last-value rule
    chosen, scores = choose_start(hist, window=5)
    assert chosen == "steady" and scores["spiky"] == pytest.approx(4.2)


def test_two_starts_batched_pick_the_better_and_equal_row_by_row(gen, target):
    code, cap, _ = target
    views = views_of(cap, range(7))
    near = LatentCode(code.w_plus + 0.05, [n * 0.9 for n in code.noise], "near")
    starts = {"mean": mean_latent(gen), "near": near}
    cfg = FitConfig(iterations=14, select_iterations=10, select_window=5, batch_starts=True)
    a = fit_latent(gen, views, cfg, None, starts)
    b = fit_latent(gen, views, FitConfig(iterations=14, select_iterations=10, select_window=5,
                                             batch_starts=False), None, starts)
    assert a.start == b.start == "near"
    assert a.selection["chosen"] == "near" and a.selection["batched"] and not b.selection["batched"]
    s = a.selection["smoothed_pixel_mse"]
    assert s["near"] < s["mean"]
    # the same computation up to float summation order (a batch of 2 vs two of 1), which
    # Adam's normalization amplifies over the iterations
    np.testing.assert_allclose(a.history["pixel"][:3], b.history["pixel"][:3], rtol=1e-4)
    assert len(a.history["pixel"]) == 14     # the warm-up counts and is kept


def test_recovery_of_a_known_latent(gen, target):
    code, cap, _ = target
    fit_v, hold_v = views_of(cap, range(7)), views_of(cap, [7, 8])
    start = mean_latent(gen)
    hold_before = image_loss(decode_latent(gen, start), hold_v) ** 0.5
    r = fit_latent(gen, fit_v, FitConfig(iterations=120, lr=0.05), PyramidFeatures(),
                     {"mean": start})
    assert r.status == "done" and r.iterations == 120
    first, best = r.history["pixel"][0], r.best_loss
    assert best < 0.15 * first, (first, best)
    hold_after = image_loss(r.maps, hold_v) ** 0.5
    assert hold_after < 0.4 * hold_before and hold_after < 0.1, (hold_before, hold_after)
    assert r.best_loss == min(r.history["pixel"])


def test_embedding_error_decreases_w_wplus_wplusn(gen):
    gt = load_maps(EXAMPLE / "maps", 32)
    res = embed_maps(gen, gt, EmbedConfig(iterations=25))
    assert [r.space for r in res] == ["w", "w+", "w+n"]
    rmse = [r.map_rmse["mean"] for r in res]
    assert rmse[0] >= rmse[1] >= rmse[2] and rmse[2] < rmse[0], rmse
    assert set(res[0].map_rmse) == {"albedo", "normal", "roughness", "specular", "mean"}
    w = res[0].latent.w_plus
    assert torch.allclose(w, w[:, :1].expand_as(w))       # W: one w in every row


def test_per_pixel_baseline_improves_the_fit():
    cap = load_capture(EXAMPLE, 32)
    views = views_of(cap, range(7))
    start = pixel_start(32, "random", seed=0)
    before = image_loss(start, views)
    r = fit_pixels(views, PixelFitConfig(iterations=60, lr=0.02), PyramidFeatures())
    assert r.best_loss < 0.5 * before
    lo, hi = PAPER_CLAMPS.bounds()
    assert np.all(r.maps >= lo[:, None, None] - 1e-6) and np.all(r.maps <= hi[:, None, None] + 1e-6)
    # post-refinement (pixel loss only) from slightly wrong maps
    gt = load_maps(EXAMPLE / "maps", 32)
    off = np.clip(gt + 0.15, -1, 1)
    rr = fit_pixels(views, PixelFitConfig(iterations=20, feature_weight=0.0), None, off)
    assert rr.best_loss < 0.7 * image_loss(off, views)


def test_select_refinement_by_a_held_back_view():
    """The candidate whose maps render the held-back fitted view best is chosen; the views'
    subset keeps names and geometry."""
    cap = load_capture(EXAMPLE, 32)
    views = views_of(cap, range(7))
    sub = views.subset([1, 3])
    assert sub.names == ["01", "03"] and torch.equal(sub.camera_pos, views.camera_pos[[1, 3]])
    gt = load_maps(EXAMPLE / "maps", 32)
    off = np.clip(gt + 0.15, -1, 1)
    few = PixelFitConfig(iterations=30, lr=0.02, feature_weight=0.0)
    none = PixelFitConfig(iterations=1, lr=1e-6, feature_weight=0.0)   # almost no change
    chosen, info = select_refinement(views, off, {"none": none, "fit": few})
    assert info["holdback"] == "06" and set(info["rmse"]) == {"none", "fit"}
    assert chosen == min(info["rmse"], key=info["rmse"].get) == info["chosen"]
    with pytest.raises(MganError, match="at least 3"):
        select_refinement(views.subset([0, 1]), off, {"fit": few})


def test_refinement_controls_prior_smooth_and_validation():
    """The refinement controls of PixelFitConfig do what they say, on the example at 32 px."""
    cap = load_capture(EXAMPLE, 32)
    views, val = views_of(cap, range(6)), views_of(cap, [0])
    gt = load_maps(EXAMPLE / "maps", 32)
    off = np.clip(gt + 0.15, -1, 1)
    base = dict(iterations=40, lr=0.02, feature_weight=0.0)
    plain = fit_pixels(views, PixelFitConfig(**base), None, off)
    # a strong pull toward the start keeps the maps near it
    held = fit_pixels(views, PixelFitConfig(**base, prior_weight=100.0), None, off)
    moved = [float(np.abs(r.maps - off).mean()) for r in (plain, held)]
    assert moved[1] < 0.3 * moved[0], moved
    # a residual 8x coarser: the change is a bilinear upsampling of a 4x4 grid, so smooth
    smooth = fit_pixels(views, PixelFitConfig(**base, residual_scale=8), None, off)
    d = smooth.maps - off
    inner = (np.abs(off) < 0.99) & (np.abs(smooth.maps) < 0.99)   # no clamp in the way
    rough = [float(np.abs(np.diff(x, axis=2))[inner[:, :, 1:] & inner[:, :, :-1]].mean())
             for x in (d, plain.maps - off)]
    assert rough[0] < 0.3 * rough[1], rough
    assert smooth.best_loss < image_loss(off, views)
    # validation on one of the fitted views: the refinement helps it and is kept
    good = fit_pixels(views, PixelFitConfig(**base), None, off, validation=val)
    v = good.validation
    assert v["views"] == val.names and v["best_iteration"] > 0
    assert v["best_mse"] < v["start_mse"] and v["history"][0][0] == 0
    assert abs(image_loss(good.maps, val) - v["best_mse"]) < 1e-6
    # validation photos of another material: every step hurts, so the start comes back as is
    other = views_of(cap, [6])
    other.images = torch.flip(other.images, dims=[-1, -2])
    bad = fit_pixels(views, PixelFitConfig(**base, validation_every=5, patience=10), None, off,
                       validation=other)
    assert bad.validation["best_iteration"] == 0
    assert np.array_equal(bad.maps, np.maximum(np.minimum(
        off, PAPER_CLAMPS.bounds()[1][:, None, None]), PAPER_CLAMPS.bounds()[0][:, None, None]))
    assert bad.iterations <= 11 and "stopped early" in bad.message   # patience 10
    with pytest.raises(MganError, match="validation photos"):
        fit_pixels(views, PixelFitConfig(**base), None, off,
                     validation=views_of(load_capture(EXAMPLE, 16), [6]))
    for bad_kw in ({"prior_weight": -1.0}, {"residual_scale": 0}, {"patience": -1},
                   {"seam_weight": -1.0}, {"seam_weight": float("nan")}):
        with pytest.raises(MganError):
            PixelFitConfig(**bad_kw)


def test_the_prior_per_map_frees_only_the_maps_it_is_told():
    """prior_map_weights (albedo, normal, roughness, specular): with the normal's factor 0 a
    strong prior holds albedo, roughness and specular at the start and lets the normal move as
    the plain refinement moves it; the term itself by hand; bad factors are refused."""
    from mgan_training.fit.pixels import map_prior
    cap = load_capture(EXAMPLE, 32)
    views = views_of(cap, range(6))
    off = np.clip(load_maps(EXAMPLE / "maps", 32) + 0.15, -1, 1)
    base = dict(iterations=40, lr=0.02, feature_weight=0.0)
    plain = fit_pixels(views, PixelFitConfig(**base), None, off)
    free_n = fit_pixels(views, PixelFitConfig(**base, prior_weight=100.0,
                                              prior_map_weights=(1, 0, 1, 1)), None, off)
    held = fit_pixels(views, PixelFitConfig(**base, prior_weight=100.0), None, off)
    normal, rest = slice(3, 5), np.r_[0:3, 5:9]
    moved = {name: (float(np.abs(r.maps[normal] - off[normal]).mean()),
                    float(np.abs(r.maps[rest] - off[rest]).mean()))
             for name, r in (("plain", plain), ("free_n", free_n), ("held", held))}
    assert moved["free_n"][0] > 0.5 * moved["plain"][0] > 0, moved
    assert moved["free_n"][0] > 3 * moved["held"][0], moved
    assert moved["free_n"][1] < 0.3 * moved["plain"][1], moved
    x0 = torch.zeros(1, 9, 4, 4)
    x = torch.ones(1, 9, 4, 4)
    assert float(map_prior(x, x0, (1, 0, 3, 0.5))) == pytest.approx((3 * 1 + 2 * 0 + 1 * 3 + 3 * 0.5) / 9)
    assert float(map_prior(2 * x, x0)) == pytest.approx(4.0)
    for bad in ((1, 1, 1), (1, -1, 1, 1), (1, float("nan"), 1, 1), (1, 1, 1, "a")):
        with pytest.raises(MganError, match="prior_map_weights"):
            PixelFitConfig(prior_map_weights=bad)


def test_the_seam_term_of_the_refinement_closes_the_wrap():
    """wrap_steps by hand; and from maps with a step across the wrap, the refinement with
    seam_weight closes it far more than the same refinement without, the rest barely moved."""
    from mgan_training.fit.pixels import wrap_steps
    x = torch.zeros(1, 2, 4, 5)
    x[..., :, 0] = 1.0                     # first column 1, last 0: 4 rows x 2 maps of step 1
    x[..., 0, :] += 0.5                    # first row 0.5 more than the last
    want = ((x[..., :, 0] - x[..., :, -1]) ** 2).sum() + ((x[..., 0, :] - x[..., -1, :]) ** 2).sum()
    assert float(wrap_steps(x)) == pytest.approx(float(want) / x.numel())
    assert float(wrap_steps(torch.ones(1, 9, 8, 8))) == 0.0
    cap = load_capture(EXAMPLE, 48)
    views = views_of(cap, range(6))
    start = load_maps(EXAMPLE / "maps", 48)
    start[:, :, :3] = np.clip(start[:, :, :3] + 0.3, -1, 1)    # the first columns off
    base = dict(iterations=30, lr=0.01, feature_weight=0.0, prior_weight=1.0)
    plain = fit_pixels(views, PixelFitConfig(**base), None, start)
    sealed = fit_pixels(views, PixelFitConfig(**base, seam_weight=1000.0), None, start)
    steps = [float(wrap_steps(torch.from_numpy(r.maps)[None])) for r in (plain, sealed)]
    assert steps[1] < 0.3 * steps[0], steps
    inside = [r.maps[:, 4:-4, 4:-4] for r in (plain, sealed)]
    assert np.abs(inside[1] - inside[0]).mean() < 0.01     # away from the wrap: the same fit


def test_resume_state_saved_before_a_new_config_field():
    """A fit state saved before FitConfig had a field (feature_views) resumes with its default,
    and is refused when the new run sets it otherwise."""
    old = FitConfig().to_dict()
    del old["feature_views"]
    state = SimpleNamespace(config=old, stage="fit")
    check_resume(state, FitConfig())
    with pytest.raises(MganError, match="feature_views"):
        check_resume(state, FitConfig(feature_views=3))


def test_nan_stops_and_keeps_the_best(gen, target, monkeypatch):
    _, cap, _ = target
    nan_renders_after(monkeypatch, 6)
    r = fit_latent(gen, views_of(cap, range(7)), FitConfig(iterations=50), None,
                     {"mean": mean_latent(gen)})
    assert r.status == "nan" and r.iterations == 6
    assert "iteration 6" in r.message and "kept the best latent" in r.message
    assert np.isfinite(r.maps).all() and len(r.history["pixel"]) == 6
    assert r.best_loss == min(r.history["pixel"])


def test_abort_flag_and_resume_state(gen, target):
    _, cap, _ = target
    views = views_of(cap, range(7))
    flag = threading.Event()

    def cb(it, info):
        if it == 4:
            flag.set()

    cfg = FitConfig(iterations=14, latent_steps=3, noise_steps=3)
    start = {"mean": mean_latent(gen)}
    r = fit_latent(gen, views, cfg, None, start, callback=cb, abort=flag)
    assert r.status == "stopped" and r.iterations == 5
    cont = fit_latent(gen, views, cfg, None, resume=r.state)   # Adam moments restored
    full = fit_latent(gen, views, cfg, None, start)
    assert cont.iterations == 14 and len(cont.history["pixel"]) == 14
    np.testing.assert_allclose(cont.history["pixel"], full.history["pixel"], rtol=1e-5)
    with pytest.raises(MganError, match="lr"):
        fit_latent(gen, views, FitConfig(iterations=14, latent_steps=3, noise_steps=3, lr=0.1),
                     None, resume=r.state)


def test_noise_regularization_tells_structured_noise_from_white_noise():
    """loss.noise_regularization: white noise of every shape scores near 0 (about 1/pixels per
    term), the same amplitude drawn as smooth blobs many times more; its gradient reaches every
    map, and it is per row."""
    g = torch.Generator().manual_seed(0)
    sizes = (4, 8, 16, 32, 64, 128, 256)
    white = [torch.randn(2, 1, s, s, generator=g) for s in sizes]
    blobs = [torch.nn.functional.interpolate(torch.randn(2, 1, max(s // 8, 1), max(s // 8, 1),
                                                         generator=g), size=(s, s),
                                             mode="bilinear", align_corners=False)
             for s in sizes]
    blobs = [b / b.std() for b in blobs]                       # the same amplitude as white
    w, b = noise_regularization(white), noise_regularization(blobs)
    assert w.shape == b.shape == (2,)
    assert (w < 0.25).all() and (b > 20 * w).all(), (w, b)
    x = [n.clone().requires_grad_(True) for n in blobs]
    noise_regularization(x).sum().backward()
    assert all(float(n.grad.abs().sum()) > 0 for n in x)
    one = noise_regularization([n[1:] for n in blobs])
    torch.testing.assert_close(one, b[1:])


def test_latent_fit_noise_regularization(gen, target):
    """FitConfig.noise_weight adds loss.noise_regularization of the noise inputs to the latent
    objective: a strong one leaves the fitted noise less structured; bad weights are refused."""
    _, cap, _ = target
    views = views_of(cap, range(3))
    base = dict(iterations=24, strategy=2, init="mean")
    runs = [fit_latent(gen, views, FitConfig(**base, noise_weight=w), None) for w in (0.0, 1e3)]
    reg = [float(noise_regularization(r.latent.noise)) for r in runs]
    assert reg[0] > 0 and reg[1] < 0.5 * reg[0], reg
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(MganError, match="noise_weight"):
            FitConfig(noise_weight=bad)


def test_latent_fit_coverage_prior(gen, target):
    """FitConfig.coverage_weight adds loss.coverage_prior to the latent objective: a strong one
    leaves the generator's roughness and specular albedo more uniform where no fitted view had
    a highlight; bad weights and sigmas are refused."""
    _, cap, _ = target
    views = views_of(cap, range(3))
    cov = highlight_coverage(views, 0.1)
    base = dict(iterations=30, strategy=1, init="mean")
    runs = [fit_latent(gen, views, FitConfig(**base, coverage_weight=w), None)
            for w in (0.0, 100.0)]
    prior = [float(coverage_prior(torch.as_tensor(r.maps)[None], cov)) for r in runs]
    assert prior[1] < 0.5 * prior[0], prior
    for bad in (dict(coverage_weight=-1.0), dict(coverage_weight=float("nan")),
                dict(coverage_sigma=0.0)):
        with pytest.raises(MganError, match="coverage"):
            FitConfig(**bad)

