"""The fit's loss (mgan_training.fit.loss, .vgg): VGG-19 loading and its weight-free fallback,
the feature loss and its cheaper schedule, the highlight-coverage prior and its albedo groups,
the feature terms computed inside the VGG layers. VGG weights are random state dicts in the two
file layouts (the real files are not on this machine)."""

import logging

import numpy as np
import pytest
import torch

from mgan_runtime.capture import load_capture
from mgan_runtime.errors import MganError, ModelError
from mgan_runtime.mapio import load_maps
from mgan_training import vgg
from mgan_training.fit import (
    FitConfig,
    FitLoss,
    PixelFitConfig,
    Views,
    albedo_groups,
    coverage_prior,
    highlight_coverage,
    map_rmse,
    upsample_maps,
)
from mgan_training.fit.loss import feature_distances, squared_distance, sum_of_squares

from helpers_fit import EXAMPLE, single_torch_thread, views_of


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    yield from single_torch_thread()


# ---------------------------------------------------------------------------------------------
# VGG loading and the fallback


@pytest.mark.parametrize("layout", ["torchvision", "caffe"])
def test_vgg_loads_both_layouts(tmp_path, layout):
    state = vgg.random_vgg_state(layout, seed=3)
    assert set(state) == set(vgg.expected_shapes(layout))
    assert len(state) == 32
    if layout == "torchvision":
        state["classifier.0.weight"] = torch.zeros(4, 4)       # ignored, as in the real file
    path = tmp_path / (vgg.TORCHVISION_FILE if layout == "torchvision" else vgg.CAFFE_FILE)
    torch.save(state, path)
    used, found = vgg.load_vgg_state(path)
    assert found == layout and len(used) == 20
    first = "features.0.weight" if layout == "torchvision" else "conv1_1.weight"
    assert torch.equal(used["conv1_1.weight"], state[first])
    net = vgg.load_feature_extractor(path)
    assert net.kind == f"vgg19-{layout}" and str(path) in net.source
    feats = net(torch.rand(2, 3, 32, 32))
    assert [tuple(f.shape) for f in feats] == [(2, 64, 32, 32), (2, 64, 32, 32), (2, 256, 8, 8),
                                               (2, 512, 4, 4)]
    assert not any(p.requires_grad for p in net.parameters())


def test_vgg_input_normalization():
    x = torch.rand(1, 3, 8, 8)
    used = {k: v for k, v in vgg.random_vgg_state("caffe").items() if k.split(".")[0] in vgg.USED_CONVS}
    tv = vgg.VGGFeatures(used, "torchvision")
    mean = torch.tensor([0.485, 0.456, 0.406]).reshape(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).reshape(1, 3, 1, 1)   # not the authors' 0.255
    torch.testing.assert_close(tv.normalize(x), (x - mean) / std)
    caffe = vgg.VGGFeatures(used, "caffe")
    bgr = x[:, [2, 1, 0]]
    mean_bgr = torch.tensor([0.40760392, 0.45795686, 0.48501961]).reshape(1, 3, 1, 1)
    torch.testing.assert_close(caffe.normalize(x), (bgr - mean_bgr) * 255)


def test_vgg_wrong_layouts(tmp_path):
    def save(obj, name="w.pth"):
        torch.save(obj, tmp_path / name)
        return tmp_path / name

    with pytest.raises(ModelError, match="not a VGG-19 weights file"):
        vgg.load_vgg_state(save({"layer.weight": torch.zeros(2)}))
    vgg16 = {k: v for k, v in vgg.random_vgg_state("torchvision").items() if not k.startswith("features.16.")}
    with pytest.raises(ModelError, match="missing.*features.16"):
        vgg.load_vgg_state(save(vgg16))
    bad = vgg.random_vgg_state("caffe")
    bad["conv2_1.weight"] = torch.zeros(128, 3, 3, 3)
    with pytest.raises(ModelError, match="misshaped.*conv2_1"):
        vgg.load_vgg_state(save(bad))
    with pytest.raises(ModelError, match="not a VGG-19 weights file"):
        vgg.load_vgg_state(save(torch.zeros(3)))
    (tmp_path / "text.pth").write_text("hello")
    with pytest.raises(ModelError, match="cannot read VGG weights"):
        vgg.load_vgg_state(tmp_path / "text.pth")


def test_find_vgg_weights_and_fallback(tmp_path, caplog):
    with pytest.raises(ModelError, match="not found"):
        vgg.find_vgg_weights(tmp_path / "nope.pth")
    with pytest.raises(ModelError, match="MGAN_VGG"):
        vgg.find_vgg_weights(environ={"MGAN_VGG": str(tmp_path / "nope.pth")})
    assert vgg.find_vgg_weights(environ={"TORCH_HOME": str(tmp_path)}) is None
    hub = tmp_path / "hub" / "checkpoints"
    hub.mkdir(parents=True)
    torch.save(vgg.random_vgg_state("caffe"), hub / vgg.CAFFE_FILE)
    assert vgg.find_vgg_weights(environ={"TORCH_HOME": str(tmp_path)}) == hub / vgg.CAFFE_FILE
    env = {"TORCH_HOME": str(tmp_path / "empty")}
    with caplog.at_level(logging.WARNING, logger="mgan_training.vgg"):
        net = vgg.load_feature_extractor(environ=env)
    assert net.kind == "pyramid" and "weight-free" in caplog.text
    with pytest.raises(ModelError, match="no VGG-19 weights"):
        vgg.load_feature_extractor(environ=env, fallback=False)
    # "none" turns VGG off where a file would be found (the hub cache, MGAN_VGG), quietly
    found = {"TORCH_HOME": str(tmp_path), "MGAN_VGG": str(hub / vgg.CAFFE_FILE)}
    assert vgg.find_vgg_weights(environ=found) == hub / vgg.CAFFE_FILE
    assert vgg.find_vgg_weights("none", environ=found) is None
    assert vgg.find_vgg_weights(environ={**found, "MGAN_VGG": "none"}) is None
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="mgan_training.vgg"):
        assert vgg.load_feature_extractor("none", environ=found).kind == "pyramid"
        assert vgg.load_feature_extractor(environ={**found, "MGAN_VGG": "none"}).kind == "pyramid"
    assert "turned off" in caplog.text and "no VGG-19 weights found" not in caplog.text
    assert vgg.load_feature_extractor(environ=found).kind == "vgg19-caffe"
    (tmp_path / "none").mkdir()   # "./none" still names a path (here not a file)
    with pytest.raises(ModelError, match="not found"):
        vgg.find_vgg_weights("./none", environ=found)


def test_pyramid_features():
    net = vgg.PyramidFeatures()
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
    views = Views(imgs, torch.zeros(3, 3), torch.zeros(3, 3), torch.ones(3), 1.0)
    net = vgg.PyramidFeatures()
    loss = FitLoss(views, net, pixel_weight=2.0, feature_weight=0.5)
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


def test_feature_views_schedule_averages_to_the_exact_loss():
    """--feature-views K: K views' features per iteration, in turn; over a cycle of V
    iterations every view counts K times, so the mean is the exact feature loss."""
    cap = load_capture(EXAMPLE, 32)
    views = views_of(cap, range(7))
    g = torch.Generator().manual_seed(3)
    renders = torch.rand((14, 3, 32, 32), generator=g)          # two starts x 7 views
    lw = (0.25, 0.25, 0.25, 0.25)
    exact = FitLoss(views, vgg.PyramidFeatures(), feature_weight=0.5)
    cheap = FitLoss(views, vgg.PyramidFeatures(), feature_weight=0.5, feature_views=3)
    assert cheap.feature_subset(0) == [0, 1, 2] and cheap.feature_subset(2) == [6, 0, 1]
    t0, p0, f0 = exact(renders, lw)
    parts = [cheap(renders, lw, i) for i in range(7)]
    for _, p, _ in parts:
        assert torch.allclose(p, p0)                               # the pixel loss: every view
    f_mean = torch.stack([f for _, _, f in parts]).mean(0)
    assert torch.allclose(f_mean, f0, rtol=1e-5), (f_mean, f0)
    assert not torch.allclose(parts[0][2], parts[1][2])           # the subsets differ
    # K >= V or 0: the exact loss
    assert FitLoss(views, vgg.PyramidFeatures(), feature_views=7).feature_subset(5) is None
    with pytest.raises(MganError):
        FitConfig(feature_views=-1)


def test_map_rmse_and_upsample():
    gt = load_maps(EXAMPLE / "maps", 32)
    assert map_rmse(gt, gt)["mean"] == 0
    up = upsample_maps(gt, 64)
    assert up.shape == (9, 64, 64) and up.min() >= -1 and up.max() <= 1
    assert map_rmse(up, gt)["mean"] < 0.05            # resized back for the comparison


def test_highlight_coverage_and_its_prior():
    """Coverage is 1 where a view's half vector is the normal and falls off with its angle; the
    coverage prior is 0 for uniform specular maps and pulls only where coverage is below 1."""
    pos = np.array([[0.0, 0.0, 20.0], [2.0, 0.0, 20.0]], np.float32)   # two collocated flashes
    views = Views(torch.zeros(2, 3, 64, 64), torch.as_tensor(pos), torch.as_tensor(pos),
                    torch.full((3,), 100.0), 6.0, ["a", "b"])
    c = highlight_coverage(views, sigma=0.05)[0, 0]
    assert c.shape == (64, 64) and float(c.max()) <= 1
    # the mirror points: below each flash (x = 0 cm and x = 2 cm: columns 32 and 53)
    assert float(c[32, 31:33].max()) > 0.95 and float(c[32, 52:54].max()) > 0.95
    assert float(c[0, 0]) < 0.2 and float(c[32, 0]) < float(c[32, 20])
    assert float(highlight_coverage(views, sigma=0.2)[0, 0, 0, 0]) > float(c[0, 0])
    cov = c[None, None]
    maps = torch.zeros(1, 9, 64, 64)
    assert float(coverage_prior(maps, cov)) == 0                    # uniform: nothing to pull
    maps[:, 5] = torch.linspace(-1, 1, 64)                            # roughness ramp
    maps.requires_grad_(True)
    coverage_prior(maps, cov).sum().backward()
    g = maps.grad[0, 5].abs()
    assert float(g[32, 31:33].max()) < 0.1 * float(g[:, :8].max())   # covered: little pull
    assert float(maps.grad[0, :5].abs().max()) == 0                   # albedo, normal: none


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
    g = albedo_groups(maps, 2, seed=0)
    assert g.shape == (1, 2, r, r) and torch.equal(g.sum(1), torch.ones(1, r, r))
    left, right = g[0, :, 0, 0].argmax(), g[0, :, 0, -1].argmax()
    assert left != right and bool((g[0, left, :, : r // 2] == 1).all())
    cov = torch.zeros(1, 1, r, r)
    cov[..., :2, :] = 1.0                                             # only the top rows were seen
    # the seen maps agree with each group's own value: the grouped prior is small (only the
    # pseudo-count's shrinkage toward the mean of all is left), the global one is not
    grouped, whole = float(coverage_prior(maps, cov, g)), float(coverage_prior(maps, cov))
    assert grouped < 0.3 * whole, (grouped, whole)
    # a group whose pixels no highlight saw: shrunk to the mean of all (no division by zero)
    cov_left = torch.zeros(1, 1, r, r)
    cov_left[..., : r // 2] = 1.0
    v = coverage_prior(maps, cov_left, g)
    assert torch.isfinite(v).all() and float(v) > 0
    with pytest.raises(MganError):
        PixelFitConfig(coverage_groups=-1)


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
    for f in (lambda x: torch.relu(conv(x)), lambda x: vgg.conv_relu(conv, x)):
        x = x0.clone().requires_grad_(True)
        y = f(x)
        y.backward(gy)
        out.append((y.detach().float(), x.grad.float()))
    tol = 1e-6 if dtype == torch.float32 else 1e-2
    assert torch.allclose(out[0][0], out[1][0], atol=tol) and torch.allclose(out[0][1], out[1][1], atol=tol)
    assert (out[1][0] >= 0).all() and (out[1][0] == 0).any()
    conv.requires_grad_(True)
    y = vgg.conv_relu(conv, x0)
    y.sum().backward()
    assert conv.weight.grad is not None                       # trained: the autograd path


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("starts", [1, 2])
def test_feature_terms_inside_the_vgg_layers_match_the_separate_calls(dtype, starts):
    """loss.feature_distances with VGG-19 (each feature term computed inside its layer, its
    gradient added in the layer's backward: _ConvReLUDistance) gives the sums and the image
    gradient of the separate calls (features, then squared_distance): one or two starts, a
    layer of weight 0 left out, float32 within 1e-5 and bf16 within bf16 rounding."""
    used = {k: v for k, v in vgg.random_vgg_state("caffe", seed=1).items()
            if k.split(".")[0] in vgg.USED_CONVS}
    net = vgg.VGGFeatures(used, "torchvision").to(dtype).to(memory_format=torch.channels_last)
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
            assert len(fused_layers) == (3 if vgg.conv_relu_fusable(net.conv1_1, x) else 0)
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

