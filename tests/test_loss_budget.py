"""The quickstart's loss choice: the prediction formula, the decision, and a measured run."""

import numpy as np
import pytest
import torch

from mgan_training import loss_budget, vgg

from helpers import toy_fit_inputs


def test_predict_follows_the_formula():
    times = {"t_free": 0.2, "t_vgg1": 0.7, "t_refine": 0.05}
    got = loss_budget.predict(times, num_views=7, iterations=500, select_iterations=80,
                              refine=300, overhead=10.0)
    steps = 580   # the warm-up evaluates both starts
    assert got["none"] == pytest.approx(10 + steps * 0.2 + 300 * 0.05)
    assert got["1"] == pytest.approx(got["none"] + steps * 0.5)
    assert got["2"] == pytest.approx(got["none"] + steps * 1.0)
    assert got["exact"] == pytest.approx(got["none"] + steps * 3.5)
    # a warm-up longer than the fit is cut at the fit's length; VGG never predicted cheaper
    short = loss_budget.predict({"t_free": 1.0, "t_vgg1": 0.9, "t_refine": 0.0}, 7, 10, 80, 0,
                                overhead=0.0)
    assert short == {"exact": 20.0, "2": 20.0, "1": 20.0, "none": 20.0}


@pytest.mark.parametrize("budget, views", [(1000, 0), (500, 2), (250, 1), (100, None)])
def test_decide_takes_the_richest_choice_within_budget(budget, views):
    predicted = {"exact": 900.0, "2": 400.0, "1": 200.0, "none": 90.0}
    k, reason = loss_budget.decide(predicted, budget, has_vgg=True)
    assert k == views
    assert f"{budget} s budget" in reason
    if views is None:
        assert "weight-free" in reason and "200 s with one view" in reason


def test_decide_without_vgg_file():
    k, reason = loss_budget.decide({"exact": 1.0, "2": 1.0, "1": 1.0, "none": 1.0}, 1e9, False)
    assert k is None and "no VGG-19 file" in reason


def test_choose_feature_loss_measures_a_real_fit(tmp_path):
    toy = toy_fit_inputs(tmp_path)
    vgg_file = tmp_path / vgg.TORCHVISION_FILE
    torch.save(vgg.random_vgg_state("torchvision", seed=1), vgg_file)
    kwargs = {"iterations": 20, "select_iterations": 5, "refine": 5, "vgg": str(vgg_file)}
    roomy = loss_budget.choose_feature_loss(toy["capture"], toy["ckpt"], range(7),
                                            budget=1e6, **kwargs)
    assert roomy.feature_views == 0 and "every view" in roomy.reason
    assert roomy.vgg == str(vgg_file) and roomy.precision in ("fp32", "bf16")
    for t in (roomy.t_free, roomy.t_refine):
        assert np.isfinite(t) and t > 0
    assert roomy.t_view >= 0
    p = roomy.predicted
    assert p["exact"] >= p["2"] >= p["1"] >= p["none"] > loss_budget.OVERHEAD_SECONDS
    tight = loss_budget.choose_feature_loss(toy["capture"], toy["ckpt"], range(7),
                                            budget=1.0, **kwargs)
    assert tight.feature_views is None and "over the" in tight.reason
    off = loss_budget.choose_feature_loss(toy["capture"], toy["ckpt"], range(7), budget=1e6,
                                          **{**kwargs, "vgg": "none"})
    assert off.feature_views is None and off.vgg == ""


def test_cli_prints_the_choice(tmp_path, capsys):
    toy = toy_fit_inputs(tmp_path)
    code = loss_budget.main([str(toy["capture"]), "--model", str(toy["ckpt"]), "--views", "0-6",
                             "--iters", "10", "--select-iters", "5", "--refine", "3",
                             "--threads", "1"])
    out, err = capsys.readouterr()
    assert code == 0
    assert out.strip() in ("none", "vgg 0", "vgg 1", "vgg 2")
    assert err.strip()
    assert loss_budget.main([str(toy["capture"])]) == 2          # --views is required
    assert "error: " in capsys.readouterr().err
