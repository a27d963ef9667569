"""The generator with circular padding (``mgan_training.networks.set_wrap``): maps that tile.

Independent checks: each wrapped layer on one period equals the zero-padded layer on the
3x3 repeat of it, cut back to the centre; the whole wrapped generator is exactly equivariant
to shifts of its constant input and noise; its samples tile by the seam measure; and a fit
with ``tileable=True`` records the padding in latent.npz, which a zero-padded bundle refuses.
"""

import copy
import dataclasses

import numpy as np
import pytest
import torch

from mgan_runtime.latent import Latent, is_wrapped
from mgan_runtime.maps import FULL_RANGE
from mgan_runtime.seams import seam_scores
from mgan_training.checkpoint import generator_from_checkpoint, load_checkpoint
from mgan_training.fit import load_fit_model
from mgan_training.layers import ModulatedConv, fir_depthwise, fir_upsample_2x, wrap_fold
from mgan_training.networks import precompute_weights, set_wrap, toy_generator

from helpers_fit import single_torch_thread


@pytest.fixture(autouse=True)
def one_thread():
    yield from single_torch_thread()


def _centre(y, h):
    """The centre period of a 3x3 repeat's result (side ``3h``)."""
    return y[..., h:2 * h, h:2 * h]


def test_skip_upsampling_of_a_period_is_the_centre_of_the_repeat():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 9, 8, 8, generator=g, dtype=torch.float64)
    k = fir_depthwise((1, 3, 3, 1), 4.0, 9).double()
    repeat = fir_upsample_2x(x.repeat(1, 1, 3, 3), k)            # zero padding, far from x
    torch.testing.assert_close(fir_upsample_2x(x, k, wrap=True), _centre(repeat, 16))


@pytest.mark.parametrize("up", [False, True])
@pytest.mark.parametrize("fused", [True, False])
def test_modulated_conv_of_a_period_is_the_centre_of_the_repeat(up, fused):
    torch.manual_seed(1)
    conv = ModulatedConv(6, 5, 8, 3, up=up).double()
    x = torch.randn(2, 6, 8, 8, dtype=torch.float64)
    w = torch.randn(2, 8, dtype=torch.float64)
    wrapped = copy.deepcopy(conv)
    wrapped.wrap = True
    side = 16 if up else 8
    noise = torch.randn(2, 1, side, side, dtype=torch.float64)
    with torch.no_grad():
        repeat = conv(x.repeat(1, 1, 3, 3), w, noise.repeat(1, 1, 3, 3), fused_modconv=fused)
        got = wrapped(x, w, noise, fused_modconv=fused)
    torch.testing.assert_close(got, _centre(repeat, side))


def test_wrap_fold_adds_the_overhang_where_it_wraps():
    full = torch.arange(1.0, 7.0).reshape(1, 1, 1, 6).repeat(1, 1, 6, 1)    # columns 1..6
    out = wrap_fold(full, 4, offset=1)
    # kept: columns 2..5; column 1 (before) wraps onto the last, 6 (after) onto the first;
    # rows alike: output row 1 is row 2 alone, row 0 has row 6 added, row 3 row 1
    assert out.shape == (1, 1, 4, 4)
    assert out[0, 0, 1].tolist() == [2 + 6, 3, 4, 5 + 1]
    assert out[0, 0, 0].tolist() == out[0, 0, 3].tolist() == [2 * (2 + 6), 6, 8, 2 * (5 + 1)]


def _latent(G, seed=1):
    g = torch.Generator().manual_seed(seed)
    w = G.mapping(torch.randn(1, G.config.z_dim, generator=g))[:, None]
    return w.expand(-1, G.config.num_ws, -1), G.make_noise(1, "random", generator=g)


def test_the_wrapped_generator_is_shift_equivariant_on_every_path():
    G = toy_generator(0).eval()
    W = set_wrap(copy.deepcopy(G))
    w, noise = _latent(G)
    R = G.config.resolution
    shifted = copy.deepcopy(W)
    shifted.synthesis.const.data = torch.roll(W.synthesis.const.data, (1, 1), (2, 3))
    rolled = [torch.roll(n, (n.shape[-1] // 4, n.shape[-1] // 4), (2, 3)) for n in noise]
    frozen = precompute_weights(copy.deepcopy(W))
    with torch.no_grad():
        out = W.synthesis(w, noise)
        torch.testing.assert_close(shifted.synthesis(w, rolled),
                                   torch.roll(out, (R // 4, R // 4), (2, 3)), atol=1e-5, rtol=0)
        torch.testing.assert_close(W.synthesis(w, noise, fused_modconv=False), out,
                                   atol=1e-5, rtol=0)
        torch.testing.assert_close(frozen.synthesis(w, noise, fused_modconv=False), out,
                                   atol=1e-5, rtol=0)
        # the zero-padded generator is not: its border is where the shift shows
        plain = G.synthesis(w, noise)
        moved = copy.deepcopy(G)
        moved.synthesis.const.data = shifted.synthesis.const.data
        assert (moved.synthesis(w, rolled) - torch.roll(plain, (R // 4, R // 4), (2, 3))
                ).abs().max() > 1e-2


def test_the_default_models_wrapped_samples_tile():
    """The default model was trained with circular padding: its samples tile, and the same
    weights with zero padding do not. Measured: 1.03, 1.01, 1.18 for seeds 0-2, against
    1.97, 2.04, 3.28 zero-padded."""
    G, _, _ = load_fit_model(None)
    assert G.config.padding == "circular"
    W = set_wrap(copy.deepcopy(G))
    Z = set_wrap(copy.deepcopy(G), False)
    for seed in range(3):
        w, noise = _latent(G, seed)
        with torch.no_grad():
            maps = W.synthesis(w, noise)[0].clamp(-1, 1).numpy()
            torch.testing.assert_close(G.synthesis(w, noise), W.synthesis(w, noise))
            plain = Z.synthesis(w, noise)[0].clamp(-1, 1).numpy()
        assert seam_scores(maps, render=False)["max"] <= 1.2, seed
        assert seam_scores(plain, render=False)["max"] > 1.2, seed


def test_the_switch_goes_back():
    G = toy_generator(0).eval()
    W = set_wrap(copy.deepcopy(G))
    set_wrap(W, False)
    w, noise = _latent(G)
    with torch.no_grad():
        torch.testing.assert_close(W.synthesis(w, noise), G.synthesis(w, noise))
    assert "wrap" not in repr(W.synthesis.layers[0])


def test_a_wrapped_latent_decodes_through_the_tileable_graph_only(tmp_path, monkeypatch):
    from mgan_runtime.cli_common import latent_maps
    from mgan_runtime.errors import ModelError
    from mgan_runtime.latent import WRAP_KEY
    from mgan_runtime.model import Model

    from helpers_export import make_small_bundle
    path, ckpt = make_small_bundle(tmp_path)
    model = Model.load(path)
    assert model.has_tileable
    lat = model.initial_latent("mean")
    W = set_wrap(generator_from_checkpoint(load_checkpoint(ckpt)).eval())
    with torch.no_grad():
        maps = W.synthesis(torch.from_numpy(lat.w_plus),
                           [torch.from_numpy(n) for n in lat.noise]).clamp(-1, 1).numpy()
    wrapped = Latent(lat.w_plus, lat.noise, model=lat.model, model_sha256=lat.model_sha256,
                     maps=maps, extra={WRAP_KEY: np.asarray(True)})
    assert is_wrapped(wrapped) and not is_wrapped(lat)
    np.testing.assert_allclose(model.decode_latent(wrapped, FULL_RANGE), maps, atol=1e-4)
    assert np.abs(model.decode_latent(lat, FULL_RANGE) - maps).max() > 1e-3   # zero-padded
    # a bundle without the tileable graph refuses the decode and falls back to stored maps
    monkeypatch.setattr(Model, "has_tileable", property(lambda self: False))
    with pytest.raises(ModelError, match="circular padding"):
        model.decode_latent(wrapped)
    np.testing.assert_array_equal(latent_maps(wrapped, model, "l.npz"), maps)


def test_a_model_trained_with_circular_padding_builds_wrapped_and_older_configs_read_as_zeros(
        tmp_path):
    from mgan_runtime.errors import ModelError
    from mgan_training.checkpoint import save_checkpoint
    from mgan_training.networks import Generator, GeneratorConfig

    G = toy_generator(0)
    cfg = dataclasses.replace(G.config, padding="circular")
    Gc = Generator(cfg).eval()
    Gc.load_state_dict(G.state_dict())          # the padding changes no weight
    g = torch.Generator().manual_seed(3)
    ws = torch.randn(1, cfg.num_ws, cfg.w_dim, generator=g)
    noise = G.make_noise(1, "random", generator=g)
    with torch.no_grad():
        a = Gc.synthesis(ws, noise)
        b = set_wrap(copy.deepcopy(G)).synthesis(ws, noise)
        c = G.synthesis(ws, noise)
    assert torch.equal(a, b) and not torch.allclose(a, c, atol=1e-3)
    # a checkpoint keeps its padding; one written before the field existed reads as zeros
    path = tmp_path / "c.pt"
    save_checkpoint(path, G=Gc)
    assert generator_from_checkpoint(load_checkpoint(path)).config.padding == "circular"
    old = {k: v for k, v in G.config.to_dict().items() if k != "padding"}
    assert GeneratorConfig.from_dict(old).padding == "zeros"
    with pytest.raises(ModelError, match="padding"):
        GeneratorConfig(padding="reflect")
