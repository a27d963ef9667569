"""Fitting (mgan_training.fit, .vgg, .fit_cli): losses, optimizers, strategies, start selection,
embedding, per-pixel baseline, recovery of a known latent, the mgan-fit outputs, resume, NaN
and bad input. Small random generators (32 px) keep it fast; VGG weights are random state
dicts in the two file layouts (the real files are not on this machine)."""

import json
import logging
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from mgan_runtime import maps as M
from mgan_runtime.capture import Capture, grid_views, load_capture, save_capture
from mgan_runtime.errors import MganError, ModelError
from mgan_runtime.latent import load_latent
from mgan_runtime.mapio import load_maps
from mgan_training import fit as F
from mgan_training import fit_cli
from mgan_training import vgg as V
from mgan_training.checkpoint import save_checkpoint
from mgan_training.networks import TOY_CONFIG, toy_generator
from mgan_training.render import render_flash

from helpers import REPO

EXAMPLE = REPO / "examples" / "metalplates006"
SMALL = TOY_CONFIG
SIZE = 6.848
POWER = [1500.0] * 3
small_generator = toy_generator   # a random 32-px generator whose noise matters


def target_latent(G, alpha=0.5, seed=1) -> F.LatentCode:
    """A latent between the mean and a random mapped w, with random noise."""
    g = torch.Generator().manual_seed(seed)
    mean = F.mean_latent(G)
    with torch.no_grad():
        w = G.mapping(torch.randn(1, SMALL.z_dim, generator=g))[:, None]
    return F.LatentCode(mean.w_plus + alpha * (w - mean.w_plus), G.make_noise(1, "random", generator=g))


def synthetic_capture(G, code, views=9) -> tuple[Capture, np.ndarray]:
    pos = grid_views()[:views]
    with torch.no_grad():
        maps = G.synthesis(code.w_plus, code.noise)
        imgs = render_flash(maps, pos, pos, POWER, SIZE).numpy()
    return Capture(imgs, pos, pos, POWER, SIZE), M.clamp(maps[0].numpy())


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread: on this shared 2-core machine two OpenMP threads wait on each other
    (measured 5x slower under load for these small networks)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def gen():
    return small_generator()


@pytest.fixture(scope="module")
def target(gen):
    code = target_latent(gen)
    cap, maps = synthetic_capture(gen, code)
    return code, cap, maps


@pytest.fixture(scope="module")
def files(gen, target, tmp_path_factory):
    """A checkpoint with both initial latents and a capture folder of the synthetic target."""
    root = tmp_path_factory.mktemp("fit")
    starts = F.initial_latents(gen, None, embed_iterations=20)
    latents = {k: {"w_plus": v.w_plus, "noise": v.noise} for k, v in starts.items()}
    ckpt = root / "small.pt"
    save_checkpoint(ckpt, G=gen, latents=latents)
    cap_dir = save_capture(root / "synth", target[1], bits=16)
    return {"ckpt": ckpt, "capture": cap_dir, "root": root}


def _views(cap, idx):
    return F.Views.from_capture(cap.select(idx))


def run_cli(args, capsys):
    code = fit_cli.main([str(a) for a in args] + ["--threads", "1"])   # see one_thread()
    out, err = capsys.readouterr()
    return code, out, err


def _tree(path):
    return sorted((str(p.relative_to(path)), p.stat().st_mtime_ns) for p in path.rglob("*")) \
        if path.exists() else []


# ---------------------------------------------------------------------------------------------
# VGG loading and the fallback


@pytest.mark.parametrize("layout", ["torchvision", "caffe"])
def test_vgg_loads_both_layouts(tmp_path, layout):
    state = V.random_vgg_state(layout, seed=3)
    assert set(state) == set(V.expected_shapes(layout))
    assert len(state) == 32
    if layout == "torchvision":
        state["classifier.0.weight"] = torch.zeros(4, 4)       # ignored, as in the real file
    path = tmp_path / (V.TORCHVISION_FILE if layout == "torchvision" else V.CAFFE_FILE)
    torch.save(state, path)
    used, found = V.load_vgg_state(path)
    assert found == layout and len(used) == 20
    first = "features.0.weight" if layout == "torchvision" else "conv1_1.weight"
    assert torch.equal(used["conv1_1.weight"], state[first])
    net = V.load_feature_extractor(path)
    assert net.kind == f"vgg19-{layout}" and str(path) in net.source
    feats = net(torch.rand(2, 3, 32, 32))
    assert [tuple(f.shape) for f in feats] == [(2, 64, 32, 32), (2, 64, 32, 32), (2, 256, 8, 8),
                                               (2, 512, 4, 4)]
    assert not any(p.requires_grad for p in net.parameters())


def test_vgg_input_normalization():
    x = torch.rand(1, 3, 8, 8)
    used = {k: v for k, v in V.random_vgg_state("caffe").items() if k.split(".")[0] in V.USED_CONVS}
    tv = V.VGGFeatures(used, "torchvision")
    mean = torch.tensor([0.485, 0.456, 0.406]).reshape(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).reshape(1, 3, 1, 1)   # not the authors' 0.255
    torch.testing.assert_close(tv.normalize(x), (x - mean) / std)
    caffe = V.VGGFeatures(used, "caffe")
    bgr = x[:, [2, 1, 0]]
    mean_bgr = torch.tensor([0.40760392, 0.45795686, 0.48501961]).reshape(1, 3, 1, 1)
    torch.testing.assert_close(caffe.normalize(x), (bgr - mean_bgr) * 255)


def test_vgg_wrong_layouts(tmp_path):
    def save(obj, name="w.pth"):
        torch.save(obj, tmp_path / name)
        return tmp_path / name

    with pytest.raises(ModelError, match="not a VGG-19 weights file"):
        V.load_vgg_state(save({"layer.weight": torch.zeros(2)}))
    vgg16 = {k: v for k, v in V.random_vgg_state("torchvision").items() if not k.startswith("features.16.")}
    with pytest.raises(ModelError, match="missing.*features.16"):
        V.load_vgg_state(save(vgg16))
    bad = V.random_vgg_state("caffe")
    bad["conv2_1.weight"] = torch.zeros(128, 3, 3, 3)
    with pytest.raises(ModelError, match="misshaped.*conv2_1"):
        V.load_vgg_state(save(bad))
    with pytest.raises(ModelError, match="not a VGG-19 weights file"):
        V.load_vgg_state(save(torch.zeros(3)))
    (tmp_path / "text.pth").write_text("hello")
    with pytest.raises(ModelError, match="cannot read VGG weights"):
        V.load_vgg_state(tmp_path / "text.pth")


def test_find_vgg_weights_and_fallback(tmp_path, caplog):
    with pytest.raises(ModelError, match="not found"):
        V.find_vgg_weights(tmp_path / "nope.pth")
    with pytest.raises(ModelError, match="MGAN_VGG"):
        V.find_vgg_weights(environ={"MGAN_VGG": str(tmp_path / "nope.pth")})
    assert V.find_vgg_weights(environ={"TORCH_HOME": str(tmp_path)}) is None
    hub = tmp_path / "hub" / "checkpoints"
    hub.mkdir(parents=True)
    torch.save(V.random_vgg_state("caffe"), hub / V.CAFFE_FILE)
    assert V.find_vgg_weights(environ={"TORCH_HOME": str(tmp_path)}) == hub / V.CAFFE_FILE
    env = {"TORCH_HOME": str(tmp_path / "empty")}
    with caplog.at_level(logging.WARNING, logger="mgan_training.vgg"):
        net = V.load_feature_extractor(environ=env)
    assert net.kind == "pyramid" and "weight-free" in caplog.text
    with pytest.raises(ModelError, match="no VGG-19 weights"):
        V.load_feature_extractor(environ=env, fallback=False)
    # "none" turns VGG off where a file would be found (the hub cache, MGAN_VGG), quietly
    found = {"TORCH_HOME": str(tmp_path), "MGAN_VGG": str(hub / V.CAFFE_FILE)}
    assert V.find_vgg_weights(environ=found) == hub / V.CAFFE_FILE
    assert V.find_vgg_weights("none", environ=found) is None
    assert V.find_vgg_weights(environ={**found, "MGAN_VGG": "none"}) is None
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="mgan_training.vgg"):
        assert V.load_feature_extractor("none", environ=found).kind == "pyramid"
        assert V.load_feature_extractor(environ={**found, "MGAN_VGG": "none"}).kind == "pyramid"
    assert "turned off" in caplog.text and "no VGG-19 weights found" not in caplog.text
    assert V.load_feature_extractor(environ=found).kind == "vgg19-caffe"
    (tmp_path / "none").mkdir()   # "./none" still names a path (here not a file)
    with pytest.raises(ModelError, match="not found"):
        V.find_vgg_weights("./none", environ=found)


def test_pyramid_features():
    net = V.PyramidFeatures()
    x = torch.rand(2, 3, 32, 32, requires_grad=True)
    feats = net(x)
    assert [tuple(f.shape) for f in feats] == [(2, 6, 32, 32), (2, 3, 32, 32), (2, 3, 8, 8), (2, 3, 4, 4)]
    sum(f.square().sum() for f in feats).backward()
    assert x.grad.abs().sum() > 0
    flat = net(torch.full((1, 3, 32, 32), 0.4))
    assert all(float(f.abs().max()) < 1e-6 for f in flat)   # no structure, no features


def test_feature_loss_definition():
    """L_feat = sum_l w_l^2 sum (phi_l(R) - phi_l(T))^2 / sum_l numel(phi_l(T))."""
    imgs = torch.rand(3, 3, 32, 32)
    views = F.Views(imgs, torch.zeros(3, 3), torch.zeros(3, 3), torch.ones(3), 1.0)
    net = V.PyramidFeatures()
    loss = F.FitLoss(views, net, pixel_weight=2.0, feature_weight=0.5)
    renders = torch.rand(6, 3, 32, 32)               # two starts x three views
    w = (0.1, 0.2, 0.3, 0.4)
    total, pixel, feature = loss(renders, w)
    t = net(imgs)
    for s in range(2):
        r = net(renders[3 * s:3 * s + 3])
        want = sum(wl ** 2 * (a - b).square().sum() for wl, a, b in zip(w, r, t)) / sum(x.numel() for x in t)
        torch.testing.assert_close(feature[s], want)
        torch.testing.assert_close(pixel[s], (renders[3 * s:3 * s + 3] - imgs).square().mean())
    torch.testing.assert_close(total, 2.0 * pixel + 0.5 * feature)


# ---------------------------------------------------------------------------------------------
# Optimizers, strategies, start selection


def test_sign_step_is_exactly_lr():
    g = torch.Generator().manual_seed(0)
    p0 = torch.zeros(1000)
    grad = torch.randn(1000, generator=g).sign() * torch.logspace(-2, 1.3, 1000)
    p_sign = p0.clone().requires_grad_(True)
    p_sign.grad = grad.clone()
    F.SignAdam([p_sign], lr=0.02).step()
    step = p_sign.detach() - p0
    # -lr g / (|g| + 1e-8): +-lr to within eps / |g| <= 1e-6
    torch.testing.assert_close(step, -0.02 * grad.sign(), rtol=1.5e-6, atol=0)
    # ... which is what a freshly built Adam does (the authors' code)
    p0 = torch.randn(1000, generator=g)
    p_sign = p0.clone().requires_grad_(True)
    p_sign.grad = grad.clone()
    F.SignAdam([p_sign], lr=0.02).step()
    p_adam = p0.clone().requires_grad_(True)
    p_adam.grad = grad.clone()
    torch.optim.Adam([p_adam], lr=0.02, betas=(0.9, 0.999)).step()
    torch.testing.assert_close(p_sign.detach(), p_adam.detach(), rtol=1e-6, atol=1e-7)


def test_sign_optimizer_in_a_fit_moves_every_w_entry_by_lr(gen, target):
    code, cap, _ = target
    start = F.mean_latent(gen)
    r = F.fit_latent(gen, _views(cap, range(7)), F.FitConfig(iterations=1, optimizer="sign", strategy=1),
                     None, {"mean": start})
    delta = np.abs(r.state.w_plus - start.w_plus.numpy())
    moved = delta > 0
    assert moved.mean() > 0.99
    # lr |g| / (|g| + 1e-8): lr itself except for the tiniest gradients
    assert np.all(delta[moved] <= 0.02 * (1 + 1e-5)) and np.all(delta[moved] >= 0.019)
    assert np.median(delta[moved]) == pytest.approx(0.02, rel=2e-5)   # float32 rounding of w
    assert all(np.array_equal(a, b.numpy()) for a, b in zip(r.state.noise, start.noise))


def test_phase_schedules():
    assert [F.phase_of(1, i) for i in range(3)] == ["w"] * 3
    assert [F.phase_of(2, i) for i in range(3)] == ["joint"] * 3
    seq = [F.phase_of(3, i) for i in range(45)]
    assert seq == (["w"] * 10 + ["noise"] * 10) * 2 + ["w"] * 5
    assert [F.phase_of(3, i, 2, 3) for i in range(6)] == ["w", "w", "noise", "noise", "noise", "w"]
    cfg = F.FitConfig()
    assert F.layer_weights_of(cfg, "w") == pytest.approx((1 / 14, 1 / 14, 4 / 14, 8 / 14))
    assert F.layer_weights_of(cfg, "noise") == pytest.approx((8 / 19, 8 / 19, 2 / 19, 1 / 19))
    with pytest.raises(MganError):
        F.FitConfig(strategy=4)


@pytest.mark.parametrize("strategy", [1, 2, 3])
def test_strategies_update_what_they_say(gen, target, strategy):
    _, cap, _ = target
    start = F.mean_latent(gen)
    snaps = []
    F.fit_latent(gen, _views(cap, range(7)),
                 F.FitConfig(iterations=24, strategy=strategy, latent_steps=4, noise_steps=3),
                 None, {"mean": start}, callback=lambda it, info: snaps.append(info["snapshot"]()))
    prev_w, prev_n = start.w_plus.numpy(), [n.numpy() for n in start.noise]
    for it, s in enumerate(snaps):
        w_changed = not np.array_equal(s.w_plus, prev_w)
        n_changed = any(not np.array_equal(a, b) for a, b in zip(s.noise, prev_n))
        phase = F.phase_of(strategy, it, 4, 3)
        assert s.history[0]["phase"][it] == phase
        assert w_changed == (phase in ("w", "joint")), it
        assert n_changed == (phase in ("noise", "joint")), it
        prev_w, prev_n = s.w_plus, s.noise


def test_choose_start_uses_a_smoothed_loss():
    hist = {"spiky": [5.0, 5.0, 5.0, 5.0, 1.0], "steady": [2.0] * 5}
    assert F.choose_start(hist, window=1)[0] == "spiky"       # the authors' last-value rule
    chosen, scores = F.choose_start(hist, window=5)
    assert chosen == "steady" and scores["spiky"] == pytest.approx(4.2)


def test_two_starts_batched_pick_the_better_and_equal_row_by_row(gen, target):
    code, cap, _ = target
    views = _views(cap, range(7))
    near = F.LatentCode(code.w_plus + 0.05, [n * 0.9 for n in code.noise], "near")
    starts = {"mean": F.mean_latent(gen), "near": near}
    cfg = F.FitConfig(iterations=14, select_iterations=10, select_window=5, batch_starts=True)
    a = F.fit_latent(gen, views, cfg, None, starts)
    b = F.fit_latent(gen, views, F.FitConfig(iterations=14, select_iterations=10, select_window=5,
                                             batch_starts=False), None, starts)
    assert a.start == b.start == "near"
    assert a.selection["chosen"] == "near" and a.selection["batched"] and not b.selection["batched"]
    s = a.selection["smoothed_pixel_mse"]
    assert s["near"] < s["mean"]
    # the same computation up to float summation order (a batch of 2 vs two of 1), which
    # Adam's normalization amplifies over the iterations
    np.testing.assert_allclose(a.history["pixel"][:3], b.history["pixel"][:3], rtol=1e-4)
    assert len(a.history["pixel"]) == 14     # the warm-up counts and is kept


# ---------------------------------------------------------------------------------------------
# Recovery, embedding, per-pixel


def test_recovery_of_a_known_latent(gen, target):
    code, cap, _ = target
    fit_v, hold_v = _views(cap, range(7)), _views(cap, [7, 8])
    start = F.mean_latent(gen)
    hold_before = F.image_loss(F.decode_latent(gen, start), hold_v) ** 0.5
    r = F.fit_latent(gen, fit_v, F.FitConfig(iterations=120, lr=0.05), V.PyramidFeatures(),
                     {"mean": start})
    assert r.status == "done" and r.iterations == 120
    first, best = r.history["pixel"][0], r.best_loss
    assert best < 0.15 * first, (first, best)
    hold_after = F.image_loss(r.maps, hold_v) ** 0.5
    assert hold_after < 0.4 * hold_before and hold_after < 0.1, (hold_before, hold_after)
    assert r.best_loss == min(r.history["pixel"])


def test_embedding_error_decreases_w_wplus_wplusn(gen):
    gt = load_maps(EXAMPLE / "maps", 32)
    res = F.embed_maps(gen, gt, F.EmbedConfig(iterations=25))
    assert [r.space for r in res] == ["w", "w+", "w+n"]
    rmse = [r.map_rmse["mean"] for r in res]
    assert rmse[0] >= rmse[1] >= rmse[2] and rmse[2] < rmse[0], rmse
    assert set(res[0].map_rmse) == {"albedo", "normal", "roughness", "specular", "mean"}
    w = res[0].latent.w_plus
    assert torch.allclose(w, w[:, :1].expand_as(w))       # W: one w in every row


def test_map_rmse_and_upsample():
    gt = load_maps(EXAMPLE / "maps", 32)
    assert F.map_rmse(gt, gt)["mean"] == 0
    up = F.upsample_maps(gt, 64)
    assert up.shape == (9, 64, 64) and up.min() >= -1 and up.max() <= 1
    assert F.map_rmse(up, gt)["mean"] < 0.05            # resized back for the comparison


def test_per_pixel_baseline_improves_the_fit():
    cap = load_capture(EXAMPLE, 32)
    views = _views(cap, range(7))
    start = F.pixel_start(32, "random", seed=0)
    before = F.image_loss(start, views)
    r = F.fit_pixels(views, F.PixelFitConfig(iterations=60, lr=0.02), V.PyramidFeatures())
    assert r.best_loss < 0.5 * before
    lo, hi = M.PAPER_CLAMPS.bounds()
    assert np.all(r.maps >= lo[:, None, None] - 1e-6) and np.all(r.maps <= hi[:, None, None] + 1e-6)
    # post-refinement (pixel loss only) from slightly wrong maps
    gt = load_maps(EXAMPLE / "maps", 32)
    off = np.clip(gt + 0.15, -1, 1)
    rr = F.fit_pixels(views, F.PixelFitConfig(iterations=20, feature_weight=0.0), None, off)
    assert rr.best_loss < 0.7 * F.image_loss(off, views)


def test_feature_views_schedule_averages_to_the_exact_loss():
    """--feature-views K: K views' features per iteration, in turn; over a cycle of V
    iterations every view counts K times, so the mean is the exact feature loss."""
    cap = load_capture(EXAMPLE, 32)
    views = _views(cap, range(7))
    g = torch.Generator().manual_seed(3)
    renders = torch.rand((14, 3, 32, 32), generator=g)          # two starts x 7 views
    lw = (0.25, 0.25, 0.25, 0.25)
    exact = F.FitLoss(views, V.PyramidFeatures(), feature_weight=0.5)
    cheap = F.FitLoss(views, V.PyramidFeatures(), feature_weight=0.5, feature_views=3)
    assert cheap.feature_subset(0) == [0, 1, 2] and cheap.feature_subset(2) == [6, 0, 1]
    t0, p0, f0 = exact(renders, lw)
    parts = [cheap(renders, lw, i) for i in range(7)]
    for _, p, _ in parts:
        assert torch.allclose(p, p0)                               # the pixel loss: every view
    f_mean = torch.stack([f for _, _, f in parts]).mean(0)
    assert torch.allclose(f_mean, f0, rtol=1e-5), (f_mean, f0)
    assert not torch.allclose(parts[0][2], parts[1][2])           # the subsets differ
    # K >= V or 0: the exact loss
    assert F.FitLoss(views, V.PyramidFeatures(), feature_views=7).feature_subset(5) is None
    with pytest.raises(MganError):
        F.FitConfig(feature_views=-1)


def test_select_refinement_by_a_held_back_view():
    """The candidate whose maps render the held-back fitted view best is chosen; the views'
    subset keeps names and geometry."""
    cap = load_capture(EXAMPLE, 32)
    views = _views(cap, range(7))
    sub = views.subset([1, 3])
    assert sub.names == ["01", "03"] and torch.equal(sub.camera_pos, views.camera_pos[[1, 3]])
    gt = load_maps(EXAMPLE / "maps", 32)
    off = np.clip(gt + 0.15, -1, 1)
    few = F.PixelFitConfig(iterations=30, lr=0.02, feature_weight=0.0)
    none = F.PixelFitConfig(iterations=1, lr=1e-6, feature_weight=0.0)   # almost no change
    chosen, info = F.select_refinement(views, off, {"none": none, "fit": few})
    assert info["holdback"] == "06" and set(info["rmse"]) == {"none", "fit"}
    assert chosen == min(info["rmse"], key=info["rmse"].get) == info["chosen"]
    with pytest.raises(MganError, match="at least 3"):
        F.select_refinement(views.subset([0, 1]), off, {"fit": few})


def test_highlight_coverage_and_its_prior():
    """Coverage is 1 where a view's half vector is the normal and falls off with its angle; the
    coverage prior is 0 for uniform specular maps and pulls only where coverage is below 1."""
    pos = np.array([[0.0, 0.0, 20.0], [2.0, 0.0, 20.0]], np.float32)   # two collocated flashes
    views = F.Views(torch.zeros(2, 3, 64, 64), torch.as_tensor(pos), torch.as_tensor(pos),
                    torch.full((3,), 100.0), 6.0, ["a", "b"])
    c = F.highlight_coverage(views, sigma=0.05)[0, 0]
    assert c.shape == (64, 64) and float(c.max()) <= 1
    # the mirror points: below each flash (x = 0 cm and x = 2 cm: columns 32 and 53)
    assert float(c[32, 31:33].max()) > 0.95 and float(c[32, 52:54].max()) > 0.95
    assert float(c[0, 0]) < 0.2 and float(c[32, 0]) < float(c[32, 20])
    assert float(F.highlight_coverage(views, sigma=0.2)[0, 0, 0, 0]) > float(c[0, 0])
    cov = c[None, None]
    maps = torch.zeros(1, 9, 64, 64)
    assert float(F.coverage_prior(maps, cov)) == 0                    # uniform: nothing to pull
    maps[:, 5] = torch.linspace(-1, 1, 64)                            # roughness ramp
    maps.requires_grad_(True)
    F.coverage_prior(maps, cov).sum().backward()
    g = maps.grad[0, 5].abs()
    assert float(g[32, 31:33].max()) < 0.1 * float(g[:, :8].max())   # covered: little pull
    assert float(maps.grad[0, :5].abs().max()) == 0                   # albedo, normal: none


def test_resume_state_saved_before_a_new_config_field():
    """A fit state saved before FitConfig had a field (feature_views) resumes with its default,
    and is refused when the new run sets it otherwise."""
    from types import SimpleNamespace

    from mgan_training.fit.latent_fit import _check_resume
    old = F.FitConfig().to_dict()
    del old["feature_views"]
    state = SimpleNamespace(config=old, stage="fit")
    _check_resume(state, F.FitConfig())
    with pytest.raises(MganError, match="feature_views"):
        _check_resume(state, F.FitConfig(feature_views=3))


def test_refinement_controls_prior_smooth_and_validation():
    """The refinement controls of PixelFitConfig do what they say, on the example at 32 px."""
    cap = load_capture(EXAMPLE, 32)
    views, val = _views(cap, range(6)), _views(cap, [0])
    gt = load_maps(EXAMPLE / "maps", 32)
    off = np.clip(gt + 0.15, -1, 1)
    base = dict(iterations=40, lr=0.02, feature_weight=0.0)
    plain = F.fit_pixels(views, F.PixelFitConfig(**base), None, off)
    # a strong pull toward the start keeps the maps near it
    held = F.fit_pixels(views, F.PixelFitConfig(**base, prior_weight=100.0), None, off)
    moved = [float(np.abs(r.maps - off).mean()) for r in (plain, held)]
    assert moved[1] < 0.3 * moved[0], moved
    # a residual 8x coarser: the change is a bilinear upsampling of a 4x4 grid, so smooth
    smooth = F.fit_pixels(views, F.PixelFitConfig(**base, residual_scale=8), None, off)
    d = smooth.maps - off
    inner = (np.abs(off) < 0.99) & (np.abs(smooth.maps) < 0.99)   # no clamp in the way
    rough = [float(np.abs(np.diff(x, axis=2))[inner[:, :, 1:] & inner[:, :, :-1]].mean())
             for x in (d, plain.maps - off)]
    assert rough[0] < 0.3 * rough[1], rough
    assert smooth.best_loss < F.image_loss(off, views)
    # validation on one of the fitted views: the refinement helps it and is kept
    good = F.fit_pixels(views, F.PixelFitConfig(**base), None, off, validation=val)
    v = good.validation
    assert v["views"] == val.names and v["best_iteration"] > 0
    assert v["best_mse"] < v["start_mse"] and v["history"][0][0] == 0
    assert abs(F.image_loss(good.maps, val) - v["best_mse"]) < 1e-6
    # validation photos of another material: every step hurts, so the start comes back as is
    other = _views(cap, [6])
    other.images = torch.flip(other.images, dims=[-1, -2])
    bad = F.fit_pixels(views, F.PixelFitConfig(**base, validation_every=5, patience=10), None, off,
                       validation=other)
    assert bad.validation["best_iteration"] == 0
    assert np.array_equal(bad.maps, np.maximum(np.minimum(
        off, M.PAPER_CLAMPS.bounds()[1][:, None, None]), M.PAPER_CLAMPS.bounds()[0][:, None, None]))
    assert bad.iterations <= 11 and "stopped early" in bad.message   # patience 10
    with pytest.raises(MganError, match="validation photos"):
        F.fit_pixels(views, F.PixelFitConfig(**base), None, off,
                     validation=_views(load_capture(EXAMPLE, 16), [6]))
    for bad_kw in ({"prior_weight": -1.0}, {"residual_scale": 0}, {"patience": -1}):
        with pytest.raises(MganError):
            F.PixelFitConfig(**bad_kw)


def _nan_renders_after(monkeypatch, calls: int) -> None:
    """Make the latent fit's ``render_views`` return NaN from its call ``calls + 1`` on."""
    from mgan_training.fit import latent_fit
    real, count = F.render_views, [0]

    def flaky(maps, views, clamps):
        count[0] += 1
        out = real(maps, views, clamps)
        return out * float("nan") if count[0] > calls else out

    monkeypatch.setattr(latent_fit, "render_views", flaky)


def test_nan_stops_and_keeps_the_best(gen, target, monkeypatch):
    _, cap, _ = target
    _nan_renders_after(monkeypatch, 6)
    r = F.fit_latent(gen, _views(cap, range(7)), F.FitConfig(iterations=50), None,
                     {"mean": F.mean_latent(gen)})
    assert r.status == "nan" and r.iterations == 6
    assert "iteration 6" in r.message and "kept the best latent" in r.message
    assert np.isfinite(r.maps).all() and len(r.history["pixel"]) == 6
    assert r.best_loss == min(r.history["pixel"])


def test_abort_flag_and_resume_state(gen, target):
    import threading
    _, cap, _ = target
    views = _views(cap, range(7))
    flag = threading.Event()

    def cb(it, info):
        if it == 4:
            flag.set()

    cfg = F.FitConfig(iterations=14, latent_steps=3, noise_steps=3)
    start = {"mean": F.mean_latent(gen)}
    r = F.fit_latent(gen, views, cfg, None, start, callback=cb, abort=flag)
    assert r.status == "stopped" and r.iterations == 5
    cont = F.fit_latent(gen, views, cfg, None, resume=r.state)   # Adam moments restored
    full = F.fit_latent(gen, views, cfg, None, start)
    assert cont.iterations == 14 and len(cont.history["pixel"]) == 14
    np.testing.assert_allclose(cont.history["pixel"], full.history["pixel"], rtol=1e-5)
    with pytest.raises(MganError, match="lr"):
        F.fit_latent(gen, views, F.FitConfig(iterations=14, latent_steps=3, noise_steps=3, lr=0.1),
                     None, resume=r.state)


# ---------------------------------------------------------------------------------------------
# mgan-fit


def test_cli_outputs(gen, files, tmp_path, capsys):
    from mgan_training.digest import weights_digest

    out = tmp_path / "out"
    code, stdout, err = run_cli([files["capture"], "--model", files["ckpt"], "--out", out,
                                 "--iters", 25, "--views", "0-6", "--holdout", "7,8",
                                 "--select-iters", 10, "--save-every", 10, "--refine", 3], capsys)
    assert code == 0, err
    d = out / "synth"
    assert "held-out RMSE" in stdout
    for f in ("latent.npz", "fit_state.npz", "report.json", "summary.png", "maps/albedo.png",
              "maps/tex.png", "maps/16bit/normal.png", "maps_latent/albedo.png",
              "renders/00.png", "renders/08_vs_photo.png", "index.html"):
        assert (d / f).is_file(), f
    page = (d / "index.html").read_text()                # the viewer: views, metrics, report
    assert page.count('<span class="tag-held">HELD OUT</span>') == 2
    assert page.count('alt="photo ') == 9 and "fit configuration" in page
    lat = load_latent(d / "latent.npz")
    assert lat.model_sha256 == weights_digest(gen.state_dict())
    assert lat.w_plus.shape == (1, SMALL.num_ws, SMALL.w_dim) and len(lat.noise) == SMALL.num_layers
    assert lat.camera_pos.shape == (7, 3) and lat.image_size == pytest.approx(SIZE)
    decoded = F.decode_latent(gen, F.latent_from_numpy(lat.w_plus, lat.noise))
    np.testing.assert_allclose(lat.maps[0], decoded, atol=1e-5)
    saved = load_maps(d / "maps_latent")          # 16-bit PNGs of the latent's decode
    keep = [0, 1, 2, 5, 6, 7, 8]
    np.testing.assert_allclose(saved[keep], decoded[keep], atol=1e-4)
    unit_xy = M.normal_from_xy(decoded[3:5])[:2]     # the files hold the normalized normal
    np.testing.assert_allclose(saved[3:5], unit_xy, atol=2e-3)
    rep = json.loads((d / "report.json").read_text())
    assert rep["status"] == "done" and rep["prior"] == "gan" and rep["iterations"] == 25
    assert len(rep["loss"]["total"]) == len(rep["loss"]["pixel"]) == 25
    assert rep["views"] == {"fitted": [f"{i:02d}" for i in range(7)], "holdout": ["07", "08"]}
    for role, n in (("fitted", 7), ("holdout", 2)):
        m = rep["metrics"][role]
        assert len(m["views"]) == n and {"rmse", "ssim", "view"} <= set(m["views"][0])
        assert 0 <= m["mean_rmse"] < 1
    assert rep["features"]["kind"] == "pyramid" and rep["model"]["sha256"] == lat.model_sha256
    assert rep["seconds_per_iteration"] > 0 and rep["wall_seconds"] > 0
    assert "keeps freed memory" in rep["allocator"] or "system allocator" in rep["allocator"]
    assert rep["start"]["chosen"] in ("mean", "low_roughness")
    assert [s["stage"] for s in rep["stages"]] == ["latent", "refine"]
    ref = rep["stages"][1]                       # the refinement's own terms, with their weights
    assert ref["coverage_sigma"] == F.REFINE_COVERAGE_SIGMA and "chosen" in ref["selection"]
    assert "metrics_latent" in rep


def test_cli_refine_defaults_and_bad_values(files, tmp_path, capsys):
    """Without --refine a latent fit is refined (REFINE_ITERATIONS) and a per-pixel fit is not;
    --refine 0 turns it off; bad weights are refused in one line."""
    base = [files["capture"], "--model", files["ckpt"], "--holdout", "7,8", "--iters", 4,
            "--init", "mean"]
    runs = {"default": [], "off": ["--refine", "0"], "plain": ["--refine-prior", "0",
                                                               "--refine-coverage", "0"],
            "fixed": ["--no-refine-select"], "pixels": ["--prior", "none"]}
    stages = {}
    for name, extra in runs.items():
        code, _, err = run_cli(base + ["--out", tmp_path / name] + extra, capsys)
        assert code == 0, err
        rep = json.loads((tmp_path / name / "synth" / "report.json").read_text())
        stages[name] = [(s["stage"], s["iterations"]) for s in rep["stages"]]
        if name == "plain":
            assert rep["stages"][1]["prior_weight"] == rep["stages"][1]["coverage_weight"] == 0
            assert "selection" not in rep["stages"][1]         # nothing to choose between
        if name == "default":                                   # chosen by the held-back view
            sel = rep["stages"][1]["selection"]
            assert sel["holdback"] == "06" and set(sel["rmse"]) == {"regularized", "plain"}
            assert sel["chosen"] == min(sel["rmse"], key=sel["rmse"].get)
            weights = (rep["stages"][1]["prior_weight"], rep["stages"][1]["coverage_weight"])
            assert weights == ((0.0, 0.0) if sel["chosen"] == "plain" else
                               (F.REFINE_PRIOR_WEIGHT, F.REFINE_COVERAGE_WEIGHT))
    assert stages["default"] == [("latent", 4), ("refine", F.REFINE_ITERATIONS)]
    assert stages["off"] == [("latent", 4)] and stages["pixels"] == [("per-pixel", 4)]
    assert stages["fixed"] == stages["default"]
    for bad in (["--refine-sigma", "0"], ["--refine-prior", "-1"], ["--refine-coverage", "nan"]):
        code, _, err = run_cli(base + ["--out", tmp_path / "bad"] + bad, capsys)
        assert code == 2 and bad[0] in err and len(err.strip().splitlines()) == 1, err


def test_cli_resume_continues(files, tmp_path, capsys):
    out = tmp_path / "out"
    base = [files["capture"], "--model", files["ckpt"], "--out", out, "--holdout", "7,8",
            "--select-iters", 6, "--save-every", 5, "--init", "mean"]
    assert run_cli(base + ["--iters", 10], capsys)[0] == 0
    first = json.loads((out / "synth" / "report.json").read_text())
    code, _, err = run_cli(base + ["--iters", 10], capsys)        # results exist: refused
    assert code == 2 and "--resume" in err and len(err.strip().splitlines()) == 1
    code, stdout, err = run_cli(base + ["--iters", 18, "--resume"], capsys)
    assert code == 0, err
    rep = json.loads((out / "synth" / "report.json").read_text())
    assert rep["resumed_from"] == 10 and rep["iterations"] == 18
    assert rep["loss"]["pixel"][:10] == first["loss"]["pixel"]
    assert len(rep["loss"]["pixel"]) == 18
    assert load_latent(out / "synth" / "latent.npz").extra["fit_iterations"] == 18
    code, stdout, _ = run_cli(base + ["--iters", 18, "--resume"], capsys)
    assert code == 0 and "already fitted" in stdout
    # killed after report.json but before its last file (the viewer): the folder is marked
    # incomplete and a resume must finish it, not skip it as already fitted
    from mgan_runtime.outputs import begin_incomplete, state_of
    (out / "synth" / "index.html").unlink()
    begin_incomplete(out / "synth", "mgan-fit", "resume")
    assert state_of(out / "synth") == "incomplete"
    code, stdout, err = run_cli(base + ["--iters", 18, "--resume"], capsys)
    assert code == 0 and "already fitted" not in stdout, err
    assert state_of(out / "synth") == "complete" and (out / "synth" / "index.html").is_file()


def test_cli_nan_stops_with_one_line_and_keeps_the_best(files, tmp_path, capsys, monkeypatch):
    _nan_renders_after(monkeypatch, 8)
    out = tmp_path / "out"
    code, _, err = run_cli([files["capture"], "--model", files["ckpt"], "--out", out, "--iters", 40,
                            "--init", "mean", "--holdout", "8"], capsys)
    assert code == 2
    lines = [x for x in err.strip().splitlines() if "no VGG-19 weights" not in x]  # the notice
    assert len(lines) == 1 and lines[0].startswith("mgan-fit: error:"), err
    assert "nan" in lines[0] and "kept the best latent" in lines[0]
    lat = load_latent(out / "synth" / "latent.npz")
    assert np.isfinite(lat.w_plus).all()
    rep = json.loads((out / "synth" / "report.json").read_text())
    assert rep["status"] == "nan" and len(rep["loss"]["pixel"]) == 8


def _bad_capture(root, kind):
    pos = grid_views()
    imgs = np.full((9, 3, 16, 16), 0.5, np.float32)
    if kind == "one":
        return save_capture(root / "one", Capture(imgs[:1], pos[:1], pos[:1], POWER, SIZE))
    d = save_capture(root / kind, Capture(imgs, pos, pos, POWER, SIZE))
    if kind == "sizes":
        from mgan_runtime.fileio import write_image
        write_image(d / "03.png", np.full((3, 24, 24), 0.5, np.float32))
    elif kind == "rows":
        (d / "camera_pos.txt").write_text("0,0,10\n" * 5)
    return d


@pytest.mark.parametrize("case", ["sizes", "rows", "holdout_range", "one_image_holdout", "overlap",
                                  "model_kind", "model_text", "vgg_layout", "no_default_model",
                                  "default_model_untrained",
                                  "iters", "resolution"])
def test_cli_bad_input_one_line_exit_2(files, tmp_path, capsys, monkeypatch, case):
    out = tmp_path / "out"
    cap = files["capture"]
    extra = ["--model", files["ckpt"]]
    if case in ("sizes", "rows"):
        cap = _bad_capture(tmp_path, case)
    elif case == "holdout_range":
        extra += ["--holdout", "7,9"]
    elif case == "one_image_holdout":
        cap = _bad_capture(tmp_path, "one")
        extra += ["--holdout", "0"]
    elif case == "overlap":
        extra += ["--views", "0-6", "--holdout", "6,7"]
    elif case == "model_kind":
        torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
        extra = ["--model", tmp_path / "other.pt"]
    elif case == "model_text":
        (tmp_path / "notes.pt").write_text("not a model")
        extra = ["--model", tmp_path / "notes.pt"]
    elif case == "vgg_layout":
        torch.save({"conv.weight": torch.zeros(2)}, tmp_path / "vgg.pth")
        extra += ["--vgg", tmp_path / "vgg.pth"]
    elif case == "no_default_model":
        monkeypatch.chdir(tmp_path)
        from mgan_training.fit import inputs
        monkeypatch.setattr(inputs, "REPO_ROOT", tmp_path)
        extra = []
    elif case == "default_model_untrained":
        (tmp_path / "models" / "default").mkdir(parents=True)
        (tmp_path / "models" / "default" / "training-state.pt").write_bytes(b"x")
        monkeypatch.chdir(tmp_path)
        extra = []
    elif case == "iters":
        extra += ["--iters", "0"]
    elif case == "resolution":
        extra += ["--resolution", "64"]
    before = _tree(cap)
    code, stdout, err = run_cli([cap, "--out", out] + extra, capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("mgan-fit: error:"), err
    assert "Traceback" not in err and not out.exists()
    assert _tree(cap) == before
    if case in ("no_default_model", "default_model_untrained"):
        assert "mgan-import" in err and "mgan-train" in err
    if case == "default_model_untrained":
        assert "not trained yet" in err and "training-state.pt" in err
    if case == "vgg_layout":
        assert "not a VGG-19" in err


def test_cli_one_image_capture_fits(files, tmp_path, capsys):
    G = small_generator()
    cap, _ = synthetic_capture(G, target_latent(G), views=1)
    d = save_capture(tmp_path / "single", cap)
    code, _, err = run_cli([d, "--model", files["ckpt"], "--out", tmp_path / "out", "--iters", 4,
                            "--init", "mean"], capsys)
    assert code == 0, err
    rep = json.loads((tmp_path / "out" / "single" / "report.json").read_text())
    assert rep["views"]["holdout"] == [] and "holdout" not in rep["metrics"]


def test_cli_parent_folder_prior_none_and_ranks(files, target, tmp_path, capsys, monkeypatch):
    parent = tmp_path / "captures"
    for name in ("a", "b"):
        save_capture(parent / name, target[1])
    code, stdout, err = run_cli([parent, "--out", tmp_path / "px", "--prior", "none", "--iters", 5,
                                 "--holdout", "8", "--resolution", "32"], capsys)
    assert code == 0, err
    for name in ("a", "b"):
        rep = json.loads((tmp_path / "px" / name / "report.json").read_text())
        assert rep["prior"] == "none" and rep["model"] is None and len(rep["loss"]["pixel"]) == 5
        assert not (tmp_path / "px" / name / "latent.npz").exists()
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    code, _, err = run_cli([parent, "--out", tmp_path / "rk", "--model", files["ckpt"], "--iters", 3,
                            "--init", "mean"], capsys)
    assert code == 0, err
    assert not (tmp_path / "rk" / "a").exists() and (tmp_path / "rk" / "b" / "latent.npz").is_file()


def test_cli_embed_and_init_maps(files, target, tmp_path, capsys):
    _, _, maps = target
    np.save(tmp_path / "gt.npy", maps)
    code, stdout, err = run_cli(["--embed", tmp_path / "gt.npy", "--model", files["ckpt"],
                                 "--out", tmp_path / "emb", "--embed-iters", 15], capsys)
    assert code == 0, err
    rep = json.loads((tmp_path / "emb" / "gt" / "embed.json").read_text())
    assert list(rep["map_rmse"]) == ["w", "w+", "w+n"]
    r = [rep["map_rmse"][s]["mean"] for s in ("w", "w+", "w+n")]
    assert r[0] >= r[1] >= r[2] and "w+n" in stdout
    code, _, err = run_cli([files["capture"], "--model", files["ckpt"], "--out", tmp_path / "init",
                            "--init-maps", tmp_path / "gt.npy", "--embed-iters", 10, "--iters", 5],
                           capsys)
    assert code == 0, err
    rep = json.loads((tmp_path / "init" / "synth" / "report.json").read_text())
    assert rep["start"]["chosen"] == "init_maps" and set(rep["init_maps"]["spaces"]) == {"w", "w+", "w+n"}


def test_cli_ctrl_c_saves_and_resume_continues(files, tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "mgan_training.fit_cli", str(files["capture"]), "--model",
           str(files["ckpt"]), "--out", str(out), "--iters", "100000", "--save-every", "5",
           "--init", "mean", "--holdout", "8", "--threads", "1"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    state = out / "synth" / fit_cli.STATE_FILE
    t0 = time.time()
    while not state.exists() and time.time() - t0 < 60 and proc.poll() is None:
        time.sleep(0.2)
    assert state.exists(), proc.communicate()[1] if proc.poll() is not None else "no state saved"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "--resume" in err and "Traceback" not in err
    rep = json.loads((out / "synth" / "report.json").read_text())
    assert rep["status"] == "stopped"
    done = rep["iterations"]
    assert done >= 5 and load_latent(out / "synth" / "latent.npz").extra["fit_iterations"] == done
    res = subprocess.run(cmd[:cmd.index("--iters") + 1] + [str(done + 4)] + cmd[cmd.index("--iters") + 2:]
                         + ["--resume"], capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 0, res.stderr
    rep = json.loads((out / "synth" / "report.json").read_text())
    assert rep["resumed_from"] == done and rep["iterations"] == done + 4


@pytest.mark.slow
def test_cli_out_res(files, tmp_path, capsys):
    code, _, err = run_cli([files["capture"], "--model", files["ckpt"], "--out", tmp_path / "o",
                            "--iters", 4, "--init", "mean", "--refine", 2, "--out-res", "512",
                            "--out-res-iters", 2],
                           capsys)
    assert code == 0, err
    rep = json.loads((tmp_path / "o" / "synth" / "report.json").read_text())
    assert [s["resolution"] for s in rep["stages"]] == [32, 32, 64, 128, 256, 512]
    assert [s["stage"] for s in rep["stages"]][:2] == ["latent", "refine"]
    assert load_maps(tmp_path / "o" / "synth" / "maps").shape == (9, 512, 512)


@pytest.mark.slow
def test_bench_fit_quality_smoke(files, tmp_path):
    """bench/fit_quality.py end to end on the small random model (numbers meaningless)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("fq", REPO / "bench" / "fit_quality.py")
    fq = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fq)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    res = subprocess.run([sys.executable, str(REPO / "bench" / "fit_quality.py"), "--model",
                          str(files["ckpt"]), "--iters", "2", "--procedural", "11", "--library",
                          "ambientcg/Metal012,polyhaven/denim_fabric", "--threads", "1"],
                         capture_output=True, text=True,
                         timeout=300, env=env)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert len(out["materials"]) == 13
    assert len(fq.heldout_library()) >= 12   # the default benchmark: 11 procedural + 12 library
    assert {"heldout_rmse", "map_rmse"} <= set(out["materials"][0]["gan"])
    assert set(out["mean"]) == {"gan", "none"} and "met" in out["target"]
    assert set(out["real_capture"]) >= {"gan", "none"}
    # the cheaper schedule against the exact loss, without the baseline
    res = subprocess.run([sys.executable, str(REPO / "bench" / "fit_quality.py"), "--model",
                          str(files["ckpt"]), "--iters", "3", "--procedural", "1", "--library", "",
                          "--feature-views", "2", "--no-baseline", "--skip-real", "--threads", "1"],
                         capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert set(out["mean"]) == {"gan", "gan-fv2"} and out["ratio_gan_over_none"] == {}
    fv = out["feature_views_over_exact"]["gan-fv2"]
    assert fv["within_3_percent"] == (fv["heldout_rmse"] <= 1.03)
    assert fv["heldout_rmse"] == pytest.approx(out["mean"]["gan-fv2"]["heldout_rmse"]
                                               / out["mean"]["gan"]["heldout_rmse"])


@pytest.mark.slow
def test_bench_fit_speed_smoke():
    env = dict(os.environ, OMP_NUM_THREADS="1")
    res = subprocess.run([sys.executable, str(REPO / "bench" / "fit_speed.py"), "--resolution", "32",
                          "--iters", "1", "--warmup", "1", "--configs", "fp32,bf16-cl-x2,fp32-cl-fv2",
                          "--threads", "1"], capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert [r["config"] for r in out["results"]] == ["fp32", "bf16-cl-x2", "fp32-cl-fv2"]
    assert all(r["seconds_per_iteration"] > 0 for r in out["results"])


def test_latent_fit_coverage_prior(gen, target):
    """FitConfig.coverage_weight adds loss.coverage_prior to the latent objective: a strong one
    leaves the generator's roughness and specular albedo more uniform where no fitted view had
    a highlight; bad weights and sigmas are refused."""
    _, cap, _ = target
    views = _views(cap, range(3))
    cov = F.highlight_coverage(views, 0.1)
    base = dict(iterations=30, strategy=1, init="mean")
    runs = [F.fit_latent(gen, views, F.FitConfig(**base, coverage_weight=w), None)
            for w in (0.0, 100.0)]
    prior = [float(F.coverage_prior(torch.as_tensor(r.maps)[None], cov)) for r in runs]
    assert prior[1] < 0.5 * prior[0], prior
    for bad in (dict(coverage_weight=-1.0), dict(coverage_weight=float("nan")),
                dict(coverage_sigma=0.0)):
        with pytest.raises(MganError, match="coverage"):
            F.FitConfig(**bad)


def test_albedo_groups_and_the_grouped_coverage_prior():
    """Pixels of two albedos fall into two groups; with the groups, an unseen pixel is drawn
    toward the specular maps of the seen pixels of its own albedo, not the mean of all; a group
    that no highlight saw is drawn toward the mean of all."""
    r = 16
    maps = torch.zeros(1, 9, r, r)
    maps[:, 0:3, :, : r // 2] = -0.8                                  # dark tiles on the left
    maps[:, 0:3, :, r // 2:] = 0.6                                    # light tiles on the right
    maps[:, 5, :, : r // 2] = -0.5                                    # left: glossy
    maps[:, 5, :, r // 2:] = 0.5                                      # right: rough
    g = F.albedo_groups(maps, 2, seed=0)
    assert g.shape == (1, 2, r, r) and torch.equal(g.sum(1), torch.ones(1, r, r))
    left, right = g[0, :, 0, 0].argmax(), g[0, :, 0, -1].argmax()
    assert left != right and bool((g[0, left, :, : r // 2] == 1).all())
    cov = torch.zeros(1, 1, r, r)
    cov[..., :2, :] = 1.0                                             # only the top rows were seen
    # the seen maps agree with each group's own value: the grouped prior is small (only the
    # pseudo-count's shrinkage toward the mean of all is left), the global one is not
    grouped, whole = float(F.coverage_prior(maps, cov, g)), float(F.coverage_prior(maps, cov))
    assert grouped < 0.3 * whole, (grouped, whole)
    # a group whose pixels no highlight saw: shrunk to the mean of all (no division by zero)
    cov_left = torch.zeros(1, 1, r, r)
    cov_left[..., : r // 2] = 1.0
    v = F.coverage_prior(maps, cov_left, g)
    assert torch.isfinite(v).all() and float(v) > 0
    with pytest.raises(MganError):
        F.PixelFitConfig(coverage_groups=-1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_fused_conv_relu_matches_the_two_calls(dtype):
    """vgg.conv_relu (oneDNN's fused convolution + ReLU on this CPU) gives relu(conv(x)) and its
    input gradient; a convolution that trains takes the plain path."""
    g = torch.Generator().manual_seed(0)
    conv = torch.nn.Conv2d(8, 16, 3, padding=1).to(dtype).to(memory_format=torch.channels_last)
    conv.requires_grad_(False)
    x0 = torch.randn(2, 8, 12, 12, generator=g).to(dtype).contiguous(memory_format=torch.channels_last)
    gy = torch.randn(2, 16, 12, 12, generator=g).to(dtype)
    out = []
    for f in (lambda x: torch.relu(conv(x)), lambda x: V.conv_relu(conv, x)):
        x = x0.clone().requires_grad_(True)
        y = f(x)
        y.backward(gy)
        out.append((y.detach().float(), x.grad.float()))
    tol = 1e-6 if dtype == torch.float32 else 1e-2
    assert torch.allclose(out[0][0], out[1][0], atol=tol) and torch.allclose(out[0][1], out[1][1], atol=tol)
    assert (out[1][0] >= 0).all() and (out[1][0] == 0).any()
    conv.requires_grad_(True)
    y = V.conv_relu(conv, x0)
    y.sum().backward()
    assert conv.weight.grad is not None                       # trained: the autograd path


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("starts", [1, 2])
def test_feature_terms_inside_the_vgg_layers_match_the_separate_calls(dtype, starts):
    """loss.feature_distances with VGG-19 (each feature term computed inside its layer, its
    gradient added in the layer's backward: _ConvReLUDistance) gives the sums and the image
    gradient of the separate calls (features, then squared_distance): one or two starts, a
    layer of weight 0 left out, float32 within 1e-5 and bf16 within bf16 rounding."""
    from mgan_training.fit.loss import feature_distances, squared_distance
    used = {k: v for k, v in V.random_vgg_state("caffe", seed=1).items()
            if k.split(".")[0] in V.USED_CONVS}
    net = V.VGGFeatures(used, "torchvision").to(dtype).to(memory_format=torch.channels_last)
    g = torch.Generator().manual_seed(0)
    views = 3
    x0 = torch.rand(starts * views, 3, 32, 32, generator=g).to(dtype).contiguous(
        memory_format=torch.channels_last)
    with torch.no_grad():
        targets = net(torch.rand(views, 3, 32, 32, generator=g).to(dtype).contiguous(
            memory_format=torch.channels_last))
    weights = (0.3, 0.0, 1.1, 2.3)        # not powers of two: the one-pass add rounds in bf16
    out = []
    for fused in (False, True):
        x = x0.clone().requires_grad_(True)
        if fused:
            d = feature_distances(net, x, targets, weights)
            assert d[1] is None
            fused_layers = [t for t in d if t is not None and "ConvReLUDistance" in type(t.grad_fn).__name__]
            assert len(fused_layers) == (3 if V.conv_relu_fusable(net.conv1_1, x) else 0)
        else:
            d = [squared_distance(f, t) if w else None for f, t, w in zip(net(x), targets, weights)]
        loss = sum(w * w * t for w, t in zip(weights, d) if t is not None)
        assert loss.shape == (starts,)
        (loss * torch.tensor([1.0, 1.7])[:starts]).sum().backward()
        out.append((loss.detach().double(), x.grad.double()))
    tol = 1e-5 if dtype == torch.float32 else 2e-2
    for a, b in zip(*out):
        assert float((a - b).norm() / b.norm()) < tol


def test_sum_of_squares_is_close_to_float64():
    """loss.sum_of_squares: bf16 and float32, channels_last and NCHW, a size that is not a
    multiple of the chunk, within 1e-4 of the float64 sum (the float32 reduction it replaced
    was 2e-3 off on the largest VGG features)."""
    from mgan_training.fit.loss import sum_of_squares
    g = torch.Generator().manual_seed(0)
    for shape in ((3, 64, 40, 40), (2, 5, 7, 9)):
        x = torch.randn(*shape, generator=g)
        for dt in (torch.float32, torch.bfloat16):
            for cl in (False, True):
                y = x.to(dt)
                if cl:
                    y = y.contiguous(memory_format=torch.channels_last)
                exact = float(y.double().square().sum())
                got = float(sum_of_squares(y))
                assert abs(got - exact) <= 1e-4 * exact, (shape, dt, cl, got, exact)
