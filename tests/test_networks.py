"""Generator / discriminator: sizes, hand-computed single layers (reference section 1.2),
fused == unfused modulation, channels_last, truncation, w_avg, noise and shape checks."""

import copy
import math

import numpy as np
import pytest
import torch
from torch.nn.functional import conv_transpose2d

from mgan_runtime.errors import ModelError
from mgan_training.discriminator import Discriminator, minibatch_std
from mgan_training.layers import (
    ModulatedConv,
    TransposedConvStride2,
    fir_kernel_2d,
    fir_upsample_2x,
)
from mgan_training.networks import (
    DiscriminatorConfig,
    Generator,
    GeneratorConfig,
    count_parameters,
    make_noise,
    precompute_weights,
    toy_generator,
)

SMALL = GeneratorConfig(resolution=32, z_dim=32, w_dim=24, mapping_layers=3, fmaps_base=512, fmaps_max=16)
SQRT2 = math.sqrt(2.0)


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _lrelu_np(x):
    return np.where(x >= 0, x, 0.2 * x) * SQRT2


def _fir_np():
    f = np.array([1.0, 3.0, 3.0, 1.0])
    return 4.0 * np.outer(f, f) / 64.0  # gain 4, entries 0.0625 / 0.1875 / 0.5625


def _correlate_np(xp, k):
    # xp [N, C, H+kh-1, W+kw-1] valid correlation with k [kh, kw] per channel
    kh, kw = k.shape
    h, w = xp.shape[2] - kh + 1, xp.shape[3] - kw + 1
    out = np.zeros(xp.shape[:2] + (h, w))
    for u in range(kh):
        for v in range(kw):
            out += xp[:, :, u:u + h, v:v + w] * k[u, v]
    return out


def _randomize_(module, seed):
    g = _gen(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * (0.3 if p.ndim <= 1 else 1.0))


def _style_np(layer, w):
    a = layer.affine.weight.detach().double().numpy()  # [I, w_dim]
    b = layer.affine.bias.detach().double().numpy()
    return w @ a.T / math.sqrt(a.shape[1]) + b + 1.0  # [N, I]


def _tf_weight(layer):
    # our [O, I, k, k] is the authors' [k, k, I, O] permuted; the test reads the TF layout
    return layer.weight.detach().double().permute(2, 3, 1, 0).numpy()


# --------------------------------------------------------------------------------------------


def test_default_config_matches_reference():
    c = GeneratorConfig()
    assert (c.resolution, c.img_channels, c.z_dim, c.w_dim, c.mapping_layers) == (256, 9, 512, 512, 8)
    assert c.num_ws == 14 and c.num_layers == 13 and c.num_torgb == 7
    assert [s[2] for s in c.noise_shapes] == [4, 8, 8, 16, 16, 32, 32, 64, 64, 128, 128, 256, 256]
    assert all(s[:2] == (1, 1) for s in c.noise_shapes)
    assert [c.channels(r) for r in (4, 8, 16, 32, 64, 128, 256)] == [512] * 5 + [256, 128]
    assert GeneratorConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ModelError, match="unknown field"):
        GeneratorConfig.from_dict({**c.to_dict(), "bogus": 1})
    with pytest.raises(ModelError, match="power of two"):
        GeneratorConfig(resolution=48)


def test_full_size_parameter_count():
    G = Generator()
    assert count_parameters(G) == 30_052_044
    assert set(G.state_dict()) - {n for n, _ in G.named_parameters()} == {"w_avg"}
    sd = G.state_dict()
    assert sd["synthesis.layers.11.weight"].shape == (128, 256, 3, 3)
    assert sd["synthesis.torgbs.6.weight"].shape == (9, 128, 1, 1)
    assert sd["synthesis.const"].shape == (1, 512, 4, 4)


def test_mapping_matches_hand_computation():
    G = Generator(SMALL)
    _randomize_(G.mapping, 1)
    z = torch.randn(4, SMALL.z_dim, generator=_gen(2)) * 3.0
    h = z.double().numpy()
    h = h / np.sqrt(np.mean(h ** 2, axis=1, keepdims=True) + 1e-8)
    for i in range(SMALL.mapping_layers):
        W = getattr(G.mapping, f"fc{i}").weight.detach().double().numpy()  # [out, in]
        b = getattr(G.mapping, f"fc{i}").bias.detach().double().numpy()
        h = _lrelu_np((h @ W.T) * (1 / math.sqrt(W.shape[1])) * 0.01 + b * 0.01)
    np.testing.assert_allclose(G.mapping(z).detach().numpy(), h, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("fused", [True, False])
def test_modulated_conv_matches_hand_computation(fused):
    n, cin, cout, wd, r = 2, 5, 7, 6, 6
    layer = ModulatedConv(cin, cout, wd, 3)
    _randomize_(layer, 3)
    x = torch.randn(n, cin, r, r, generator=_gen(4))
    w = torch.randn(n, wd, generator=_gen(5))
    noise = torch.randn(n, 1, r, r, generator=_gen(6))
    s = _style_np(layer, w.double().numpy())  # [N, I]
    Wtf = _tf_weight(layer) / math.sqrt(cin * 9)  # [3, 3, I, O]
    xp = np.pad(x.double().numpy(), ((0, 0), (0, 0), (1, 1), (1, 1)))
    out = np.zeros((n, cout, r, r))
    for b in range(n):
        Wb = Wtf * s[b][None, None, :, None]
        Wb = Wb / np.sqrt((Wb ** 2).sum(axis=(0, 1, 2), keepdims=True) + 1e-8)
        for ky in range(3):
            for kx in range(3):
                out[b] += np.einsum("ihw,io->ohw", xp[b, :, ky:ky + r, kx:kx + r], Wb[ky, kx])
    out = out + noise.double().numpy() * layer.noise_strength.item()
    out = _lrelu_np(out + layer.bias.detach().double().numpy()[None, :, None, None])
    got = layer(x, w, noise, fused_modconv=fused).detach().numpy()
    np.testing.assert_allclose(got, out, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("fused", [True, False])
def test_upsampling_conv_matches_hand_computation(fused):
    n, cin, cout, wd, r = 2, 4, 3, 5, 5
    layer = ModulatedConv(cin, cout, wd, 3, up=True)
    _randomize_(layer, 7)
    x = torch.randn(n, cin, r, r, generator=_gen(8))
    w = torch.randn(n, wd, generator=_gen(9))
    noise = torch.randn(1, 1, 2 * r, 2 * r, generator=_gen(10))
    s = _style_np(layer, w.double().numpy())
    Wtf = _tf_weight(layer) / math.sqrt(cin * 9)
    xn = x.double().numpy()
    full = np.zeros((n, cout, 2 * r + 1, 2 * r + 1))
    for b in range(n):
        Wb = Wtf * s[b][None, None, :, None]
        Wb = Wb / np.sqrt((Wb ** 2).sum(axis=(0, 1, 2), keepdims=True) + 1e-8)
        Wb = Wb[::-1, ::-1]  # spatially flipped, then a stride-2 transposed conv (scatter-add)
        for ky in range(3):
            for kx in range(3):
                full[b, :, ky:ky + 2 * r:2, kx:kx + 2 * r:2] += np.einsum("ipq,io->opq", xn[b], Wb[ky, kx])
    out = _correlate_np(np.pad(full, ((0, 0), (0, 0), (1, 1), (1, 1))), _fir_np())  # [N, O, 2r, 2r]
    assert out.shape == (n, cout, 2 * r, 2 * r)
    out = out + noise.double().numpy() * layer.noise_strength.item()
    out = _lrelu_np(out + layer.bias.detach().double().numpy()[None, :, None, None])
    got = layer(x, w, noise, fused_modconv=fused).detach().numpy()
    np.testing.assert_allclose(got, out, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("fused", [True, False])
def test_torgb_matches_hand_computation(fused):
    n, cin, wd, r = 3, 6, 5, 4
    layer = ModulatedConv(cin, 9, wd, 1, demodulate=False, add_noise=False, activation="linear")
    assert not hasattr(layer, "noise_strength")
    _randomize_(layer, 11)
    x = torch.randn(n, cin, r, r, generator=_gen(12))
    w = torch.randn(n, wd, generator=_gen(13))
    s = _style_np(layer, w.double().numpy())
    Wtf = _tf_weight(layer)[0, 0] / math.sqrt(cin)  # [I, 9]
    out = np.einsum("nihw,io,ni->nohw", x.double().numpy(), Wtf, s)
    out = out + layer.bias.detach().double().numpy()[None, :, None, None]
    got = layer(x, w, None, fused_modconv=fused).detach().numpy()
    np.testing.assert_allclose(got, out, rtol=1e-5, atol=1e-5)


def test_skip_upsample_matches_zero_insertion_and_fir():
    x = torch.randn(2, 9, 5, 5, generator=_gen(14))
    k = fir_kernel_2d((1, 3, 3, 1), gain=4.0)
    np.testing.assert_allclose(np.unique(k.numpy()), [0.0625, 0.1875, 0.5625], rtol=1e-7)
    xn = x.double().numpy()
    z = np.zeros((2, 9, 10, 10))
    z[:, :, ::2, ::2] = xn  # zero insertion x2 (the zero after each sample)
    ref = _correlate_np(np.pad(z, ((0, 0), (0, 0), (2, 1), (2, 1))), _fir_np())
    np.testing.assert_allclose(fir_upsample_2x(x, k).numpy(), ref, rtol=1e-6, atol=1e-6)


def test_synthesis_shapes_and_style_rows():
    G = Generator(SMALL)
    _randomize_(G, 15)
    n = 2
    w_plus = torch.randn(n, SMALL.num_ws, SMALL.w_dim, generator=_gen(16))
    noise = G.make_noise(n, "random", generator=_gen(17))
    out = G.synthesis(w_plus, noise)
    assert out.shape == (n, 9, 32, 32) and out.dtype == torch.float32
    # the last W+ row drives only the last ToRGB (reference 1.2): changing it changes the output
    # by a 1x1 modulated conv of the same features
    w2 = w_plus.clone()
    w2[:, -1] += 1.0
    assert not torch.allclose(G.synthesis(w2, noise), out)
    # noise entries may be None (no noise) and broadcast from batch 1
    zero = G.synthesis(w_plus, G.make_noise(n, "zero"))
    torch.testing.assert_close(G.synthesis(w_plus, [None] * SMALL.num_layers), zero)
    torch.testing.assert_close(G.synthesis(w_plus, G.make_noise(1, "zero")), zero)


def test_fused_equals_unfused_forward_and_backward():
    G = Generator(SMALL)
    _randomize_(G, 18)
    w_plus = torch.randn(3, SMALL.num_ws, SMALL.w_dim, generator=_gen(19), requires_grad=True)
    noise = G.make_noise(3, "random", generator=_gen(20))
    a = G.synthesis(w_plus, noise, fused_modconv=True)
    (ga,) = torch.autograd.grad(a.square().sum(), w_plus)
    b = G.synthesis(w_plus, noise, fused_modconv=False)
    (gb,) = torch.autograd.grad(b.square().sum(), w_plus)
    scale = a.abs().max().item()
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5 * scale)
    torch.testing.assert_close(ga, gb, rtol=1e-4, atol=1e-4 * ga.abs().max().item())


def test_channels_last_model_gives_same_output():
    G = Generator(SMALL)
    _randomize_(G, 21)
    w_plus = torch.randn(2, SMALL.num_ws, SMALL.w_dim, generator=_gen(22))
    noise = G.make_noise(2, "random", generator=_gen(23))
    ref = G.synthesis(w_plus, noise).detach()
    G = G.to(memory_format=torch.channels_last)
    noise = [nz.to(memory_format=torch.channels_last) for nz in noise]
    for fused in (True, False):
        out = G.synthesis(w_plus, noise, fused_modconv=fused).detach()
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)


def test_generator_call_truncation_and_w_avg():
    G = Generator(SMALL)
    _randomize_(G, 24)
    z = torch.randn(2, SMALL.z_dim, generator=_gen(25))
    noise = G.make_noise(2, "random", generator=_gen(26))
    w = G.mapping(z)
    torch.testing.assert_close(G(z, noise), G.synthesis(G.truncate(w), noise))
    assert torch.equal(G.truncate(w), w[:, None].expand(-1, SMALL.num_ws, -1))
    avg = G.w_avg.clone()
    assert torch.allclose(G.truncate(w, 0.0), avg.expand(2, SMALL.num_ws, -1))
    t = G.truncate(w, 0.5, truncation_cutoff=3)
    torch.testing.assert_close(t[:, :3], (avg + 0.5 * (w - avg))[:, None].expand(-1, 3, -1))
    assert torch.equal(t[:, 3:], w[:, None].expand(-1, SMALL.num_ws - 3, -1))
    G.update_w_avg(w, beta=0.9)
    torch.testing.assert_close(G.w_avg, 0.9 * avg + 0.1 * w.detach().mean(0))
    assert "w_avg" in G.state_dict()


def test_make_noise_is_seeded_and_shaped():
    a = make_noise(SMALL, 2, "random", generator=_gen(27))
    b = make_noise(SMALL, 2, "random", generator=_gen(27))
    assert len(a) == SMALL.num_layers
    assert [tuple(t.shape) for t in a] == [(2,) + s[1:] for s in SMALL.noise_shapes]
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert all(not t.any() for t in make_noise(SMALL, 1, "zero"))
    with pytest.raises(ModelError):
        make_noise(SMALL, 1, "avg")


def test_bad_inputs_raise_model_error():
    G = Generator(SMALL)
    noise = G.make_noise(1)
    with pytest.raises(ModelError, match="w_plus"):
        G.synthesis(torch.zeros(1, SMALL.num_ws - 1, SMALL.w_dim), noise)
    with pytest.raises(ModelError, match="list of"):
        G.synthesis(torch.zeros(1, SMALL.num_ws, SMALL.w_dim), noise[:-1])
    with pytest.raises(ModelError, match=r"noise\[2\]"):
        bad = list(noise)
        bad[2] = torch.zeros(1, 1, 4, 4)
        G.synthesis(torch.zeros(1, SMALL.num_ws, SMALL.w_dim), bad)
    with pytest.raises(ModelError, match="z must be"):
        G.mapping(torch.zeros(1, SMALL.z_dim + 1))


def test_discriminator_shapes_grad_and_mbstd():
    cfg = DiscriminatorConfig(resolution=32, fmaps_base=512, fmaps_max=16)
    D = Discriminator(cfg)
    x = torch.randn(4, 9, 32, 32, generator=_gen(28), requires_grad=True)
    out = D(x)
    assert out.shape == (4, 1)
    (g,) = torch.autograd.grad(out.sum(), x)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    assert D(x[:2]).shape == (2, 1)
    with pytest.raises(ModelError, match="divisible"):
        D(x[:3].repeat(2, 1, 1, 1))  # batch 6 with groups of 4
    with pytest.raises(ModelError, match="maps must be"):
        D(torch.zeros(2, 3, 32, 32))
    # minibatch std by hand: std over groups of 4 (population), averaged over C, H, W
    y = torch.randn(8, 6, 4, 4, generator=_gen(29))
    yn = y.double().numpy().reshape(4, 2, 6, 4, 4)
    ref = np.sqrt(yn.var(axis=0) + 1e-8).mean(axis=(1, 2, 3))  # [2]
    got = minibatch_std(y, 4, 1)
    assert got.shape == (8, 7, 4, 4)
    np.testing.assert_allclose(got[:, 6, 0, 0].numpy(), np.tile(ref, 4), rtol=1e-5)
    assert DiscriminatorConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("channels_last", [True, False])
def test_precomputed_weights_give_the_same_maps_and_gradients(dtype, channels_last):
    """precompute_weights (a fit's frozen copy) changes the speed, not the result. Its one-sample
    path (the style and demodulation as one per-channel pass each, the gain folded, bf16 up
    layers through the stride-2 convolution's input gradient) gives the maps and the gradients
    to W+ and to every noise map of the float64 module: within 1e-5 in fp32, and in bf16 no
    further from float64 than the path that recomputes its weight terms at every call."""
    G = toy_generator(0).requires_grad_(False)
    R = copy.deepcopy(G).double()
    G = G.to(dtype)
    if channels_last:
        G = G.to(memory_format=torch.channels_last)
    P = precompute_weights(copy.deepcopy(G))
    assert any(m._precomputed is not None for m in P.modules() if hasattr(m, "_precomputed"))
    # a channels_last copy runs its layers of at most 16 channels (the 32² ones here) NCHW
    formats = {(m.in_channels, m.out_channels, m.kernel_size): m._memory_format
               for m in P.modules() if hasattr(m, "_precomputed")}
    for (cin, cout, _), f in formats.items():
        assert f == (torch.channels_last if channels_last and max(cin, cout) > 16
                     else torch.contiguous_format), (cin, cout, f)
    if channels_last:
        assert {torch.channels_last, torch.contiguous_format} <= set(formats.values())
    seen = []   # each layer's output is in its format (a 1x1 weight's strides could decide it)
    for m in P.modules():
        if hasattr(m, "_precomputed"):
            m.register_forward_hook(lambda mod, args, y: seen.append(
                (y.is_contiguous(memory_format=mod._memory_format)
                 and (mod._memory_format == torch.contiguous_format or not y.is_contiguous()),
                 mod.extra_repr())))
    assert all(float(m.noise_strength) != 0 for m in P.modules() if hasattr(m, "noise_strength"))
    g = torch.Generator().manual_seed(3)
    w = torch.randn(1, G.config.num_ws, G.config.w_dim, generator=g)
    noise = [torch.randn(s, generator=g) for s in G.config.noise_shapes]
    out = []
    for M, dt in ((R, torch.float64), (G, dtype), (P, dtype)):
        x = w.to(dt).clone().requires_grad_(True)
        nz = [n.to(dt).clone().requires_grad_(True) for n in noise]
        m = M.synthesis(x, nz, fused_modconv=False)
        m.double().square().mean().backward()
        out.append([m.detach().double(), x.grad.double()] + [n.grad.double() for n in nz])
    assert seen and all(ok for ok, _ in seen), [r for ok, r in seen if not ok]

    def rel(a, b):
        return float((a - b).norm() / b.norm())
    for k, ref in enumerate(out[0]):
        plain, frozen = rel(out[1][k], ref), rel(out[2][k], ref)
        if dtype == torch.float32:
            assert frozen < 1e-5, (k, frozen)
        else:
            assert frozen <= 1.25 * plain + 2e-3, (k, frozen, plain)


@pytest.mark.parametrize("demodulate,activation,up,noise", [
    (True, "lrelu", False, True), (True, "lrelu", True, True), (False, "lrelu", False, True),
    (False, "lrelu", True, False), (False, "linear", False, False), (True, "linear", True, True)])
def test_one_sample_path_of_every_layer_kind(demodulate, activation, up, noise):
    """ModulatedConv's one-sample path of a precomputed copy is taken, and equals the general
    form in float64 (values and the gradients to the input, the latent and the noise) for every
    combination of demodulation, activation, up-sampling and noise; a batch-1 input with
    several latents takes the general form."""
    torch.manual_seed(0)
    m = ModulatedConv(6, 5, 16, 3, up=up, demodulate=demodulate, activation=activation,
                      add_noise=noise).double().requires_grad_(False)
    if noise:
        m.noise_strength.fill_(0.7)
    m.bias.normal_()
    p = precompute_weights(copy.deepcopy(m))
    r = 10 if up else 5
    out = []
    for mod in (m, p):
        x = torch.randn(1, 6, 5, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        w = torch.randn(1, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
        nz = torch.randn(1, 1, r, r, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
        x.requires_grad_(True)
        w.requires_grad_(True)
        nz.requires_grad_(True)
        calls = []
        orig = mod._frozen_single
        mod._frozen_single = lambda *a, _o=orig, _c=calls: _c.append(1) or _o(*a)
        y = mod(x, w, nz if noise else None, fused_modconv=False)
        assert len(calls) == (1 if mod is p else 0)
        g = torch.autograd.grad(y.square().sum(), [x, w] + ([nz] if noise else []))
        out.append([y.detach()] + list(g))
    for a, b in zip(*out):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)
    y3 = p(torch.randn(1, 6, 5, 5, dtype=torch.float64), torch.randn(3, 16, dtype=torch.float64),
           None, fused_modconv=False)
    assert y3.shape[0] == 3


@pytest.mark.parametrize("channels_last", [True, False])
def test_transposed_conv_as_the_convolution_input_gradient(channels_last):
    """The bf16 fit path's up-sampling convolution: ``conv_transpose2d(x, W, stride=2)`` as the
    stride-2 convolution's input gradient, with that convolution as its backward: the same
    values as ``conv_transpose2d`` and a backward that passes gradcheck (float64)."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 4, 5, 5, generator=g, dtype=torch.float64)
    w = torch.randn(4, 3, 3, 3, generator=g, dtype=torch.float64)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    x.requires_grad_(True)
    y = TransposedConvStride2.apply(x, w)
    assert y.shape == (1, 3, 11, 11)
    torch.testing.assert_close(y, conv_transpose2d(x, w, stride=2))
    assert torch.autograd.gradcheck(lambda a: TransposedConvStride2.apply(a, w), (x,))
    xb = x.detach().bfloat16().requires_grad_(True)
    yb = TransposedConvStride2.apply(xb, w.bfloat16())
    torch.testing.assert_close(yb.double(), conv_transpose2d(xb.double(), w.bfloat16().double(),
                                                               stride=2), rtol=2e-2, atol=2e-2)
