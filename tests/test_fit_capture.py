"""``mgan_training.fit.fit_capture``: the whole mgan-fit pipeline as a function, with no CLI.

A small random generator (32 px) and a synthetic capture of one of its latents: the function
fits it from a folder and a checkpoint path, returns the record that ``report.json`` holds
(the same numbers as ``mgan-fit`` on the same settings), stops on its callback's word and
rejects bad options in one line.
"""

import json

import numpy as np
import pytest
import torch

from mgan_runtime.errors import MganError
from mgan_runtime.latent import is_wrapped, load_latent
from mgan_runtime.render import render_flash
from mgan_runtime.seams import max_zone_score
from mgan_training.fit import (
    LATENT_ITERATIONS,
    PIXEL_ITERATIONS,
    REFINE_SEAM_CANDIDATES,
    FitOptions,
    FitReport,
    fit_capture,
    mean_latent,
)

from helpers import REPO
from helpers_fit import (
    fit_files,
    run_fit_cli,
    single_torch_thread,
    small_generator,
    synthetic_capture,
    target_latent,
)

OPTIONS = dict(views=range(6), holdout=(6, 7), iterations=40, select_iterations=6, refine=10,
               vgg="none", precision="fp32", seed=3)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    yield from single_torch_thread()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    G = small_generator()
    cap, _ = synthetic_capture(G, target_latent(G), views=9)
    return fit_files(G, cap, tmp_path_factory.mktemp("fit_capture")), G


@pytest.fixture(scope="module")
def report(files):
    paths, _ = files
    seen: list[tuple[str, int, int]] = []

    def callback(stage, it, info):
        seen.append((stage, it, info["total"]))
        return False

    rec = fit_capture(paths["capture"], paths["ckpt"], FitOptions(**OPTIONS), callback=callback)
    return rec, seen


def test_fits_a_capture_from_paths(report, files):
    rec, _ = report
    paths, G = files
    assert isinstance(rec, FitReport)
    assert rec.status == "done", rec.message
    assert rec.fitted == list(range(6)) and rec.holdout == [6, 7]
    assert rec.maps.shape == (9, 32, 32) and rec.maps.dtype == np.float32
    assert np.all(np.abs(rec.maps) <= 1)
    assert rec.renders.shape == (9, 3, 32, 32)
    assert [s["stage"] for s in rec.stages][:2] == ["latent", "refine"]
    assert rec.latent is not None and rec.latent.w_plus.shape[-1] == G.config.w_dim
    # the renders are the maps seen by the reference renderer at the capture's views
    cap = rec.capture
    again = render_flash(rec.maps, cap.camera_pos, cap.light_pos, cap.light_power,
                         cap.image_size)
    np.testing.assert_allclose(rec.renders, again, atol=2e-5)
    # the fit moved the held-out error well below that of the mean latent it started from
    with torch.no_grad():
        start = mean_latent(G)
        start_maps = G.synthesis(start.w_plus, start.noise)
        from_start = render_flash(start_maps[0].clamp(-1, 1).numpy(), cap.camera_pos,
                                  cap.light_pos, cap.light_power, cap.image_size)
    start_rmse = float(np.sqrt(np.mean((from_start[6:8] - cap.images[6:8]) ** 2)))
    assert rec.metrics["holdout"]["mean_rmse"] < 0.7 * start_rmse, (rec.metrics, start_rmse)
    assert rec.metrics["fitted"]["mean_rmse"] < rec.metrics["holdout"]["mean_rmse"] * 1.5


def test_callback_sees_every_iteration_of_every_stage(report):
    rec, seen = report
    latent = [it for stage, it, _ in seen if stage == "latent"]
    assert latent == list(range(OPTIONS["iterations"]))
    assert {total for stage, _, total in seen if stage == "latent"} == {OPTIONS["iterations"]}
    assert any(stage.startswith("refine") for stage, _, _ in seen)
    assert len(rec.history["pixel"]) == OPTIONS["iterations"]


def test_the_record_is_what_mgan_fit_writes(report, files, tmp_path, capsys):
    rec, _ = report
    paths, _ = files
    out = tmp_path / "out"
    code, _, err = run_fit_cli([paths["capture"], "--model", paths["ckpt"], "--out", out,
                                "--views", "0-5", "--holdout", "6,7", "--iters", "40",
                                "--select-iters", "6", "--refine", "10", "--vgg", "none",
                                "--precision", "fp32", "--seed", "3", "--quiet"], capsys)
    assert code == 0, err
    written = json.loads((out / "synth" / "report.json").read_text())
    assert written["metrics"] == json.loads(json.dumps(rec.metrics))
    assert written["best"] == json.loads(json.dumps(rec.best))
    assert written["loss"]["pixel"] == pytest.approx(rec.history["pixel"], rel=0, abs=0)
    assert [s["stage"] for s in written["stages"]] == [s["stage"] for s in rec.stages]
    assert written["seams"] == json.loads(json.dumps(rec.seams))
    assert set(rec.seams) >= {"albedo", "normal", "roughness", "specular", "render", "max"}
    assert written["seams_latent"]["max"] is not None            # refined: the latent's too


def test_tileable_adds_a_tile_stage_and_tiles(files):
    paths, G = files
    rec = fit_capture(paths["capture"], G, FitOptions(**{**OPTIONS, "tileable": True}))
    assert rec.status == "done"
    assert rec.stages[-1]["stage"] == "tile" and rec.stages[-1]["change_rmse"] >= 0
    refine = next(s for s in rec.stages if s["stage"] == "refine")
    tile = rec.stages[-1]
    assert [s["stage"] for s in rec.stages].count("refine") == 1   # the chosen one's stages
    tried = tile["seam_weights"]                      # each candidate refined and closed
    assert set(tried) == {f"{w:g}" for w in REFINE_SEAM_CANDIDATES}
    assert refine["seam_weight"] == tile["seam_weight_chosen"]
    tiling = {w: t for w, t in tried.items() if t["seam_and_zone_max"] <= 1.2}
    best = min(tiling, key=lambda w: tiling[w]["fitted_mse"]) if tiling else \
        min(tried, key=lambda w: tried[w]["seam_and_zone_max"])  # none tiles: the closest
    assert f"{tile['seam_weight_chosen']:g}" == best, tried
    assert "mgan_runtime.seams" in tile["method"]
    assert rec.seams["max"] <= 1.2, rec.seams
    assert rec.stages[-1]["zone_max_after"] == max_zone_score(rec.maps)   # as reported
    # the held-out error is measured on the tileable maps
    again = render_flash(rec.maps, rec.capture.camera_pos, rec.capture.light_pos,
                         rec.capture.light_power, rec.capture.image_size)
    np.testing.assert_allclose(rec.renders, again, atol=2e-5)


def test_a_stop_in_the_second_refinement_keeps_the_first_tileable_result(files):
    """--tileable refines once per seam weight, each reported with info["seam_weight"]; a
    stop during the second keeps the first, tiled, with status "stopped"."""
    paths, G = files
    seen = []

    def callback(stage, it, info):
        seen.append((stage, info.get("seam_weight")))
        return info.get("seam_weight") == REFINE_SEAM_CANDIDATES[1] and it == 2

    rec = fit_capture(paths["capture"], G, FitOptions(**{**OPTIONS, "tileable": True}),
                      callback=callback)
    assert rec.status == "stopped"
    weights = [w for s, w in dict.fromkeys(seen) if s == "refine"]
    assert weights == list(REFINE_SEAM_CANDIDATES)
    tile = rec.stages[-1]
    assert tile["stage"] == "tile" and set(tile["seam_weights"]) == {"0"}
    assert tile["seam_weight_chosen"] == 0.0 and tile["seam_weights"]["0"]["seconds"] > 0


def test_every_refinement_has_the_seam_term_when_asked(files):
    paths, G = files
    opts = {**OPTIONS, "iterations": 6, "refine": 3, "out_res": 64, "out_res_iters": 2}
    rec = fit_capture(paths["capture"], G, FitOptions(**opts, tileable=True, refine_seam=2.0))
    weights = {s["stage"]: s.get("seam_weight") for s in rec.stages if "seam_weight" in s}
    assert set(weights) == {"refine", "refine-64"} and set(weights.values()) == {2.0}
    auto = fit_capture(paths["capture"], G, FitOptions(**opts, tileable=True))
    chosen = {s.get("seam_weight") for s in auto.stages if "seam_weight" in s}
    assert len(chosen) == 1 and chosen <= set(REFINE_SEAM_CANDIDATES)   # one weight throughout
    assert chosen == {auto.stages[-1]["seam_weight_chosen"]}
    plain = fit_capture(paths["capture"], G, FitOptions(**opts))
    assert {s.get("seam_weight") for s in plain.stages if "seam_weight" in s} == {0.0}
    with pytest.raises(MganError, match="refine_seam"):
        FitOptions(refine_seam=-1.0)
    for bad in ((1, 1, 1), (1, float("inf"), 1, 1), (1, -2, 1, 1)):
        with pytest.raises(MganError, match="refine_prior_maps"):
            FitOptions(refine_prior_maps=bad)
    assert FitOptions(refine_prior_maps=[1, 0, 1, 1]).refine_prior_maps == (1.0, 0.0, 1.0, 1.0)


def test_the_default_iterations_depend_on_the_prior():
    """300 latent iterations (real photos' held-out views are rendered best after a few
    hundred; the paper's 2000 on request), 2000 per pixel; an explicit count wins."""
    assert LATENT_ITERATIONS == 300 and PIXEL_ITERATIONS == 2000
    assert FitOptions().fit_iterations == FitOptions().fit_config("fp32").iterations == 300
    assert FitOptions(prior="none").pixel_config("fp32").iterations == 2000
    assert FitOptions(iterations=2000).fit_config("fp32").iterations == 2000
    with pytest.raises(MganError, match="iterations"):
        FitOptions(iterations=0)


def test_callback_can_stop_the_run(files):
    paths, G = files

    def stop_at_5(stage, it, info):
        return stage == "latent" and it == 5

    rec = fit_capture(paths["capture"], G, FitOptions(**OPTIONS), callback=stop_at_5)
    assert rec.status == "stopped"
    assert len(rec.history["pixel"]) == 6
    assert rec.maps.shape == (9, 32, 32) and np.all(np.isfinite(rec.maps))


@pytest.mark.parametrize("bad, words", [
    (dict(iterations=0), "iterations must be an integer >= 1"),
    (dict(prior="vae"), "prior must be one of"),
    (dict(precision="fp16"), "precision must be auto, fp32 or bf16"),
    (dict(lr=-1.0), "lr must be > 0"),
])
def test_bad_options_are_one_line_errors(bad, words):
    with pytest.raises(MganError, match=words):
        FitOptions(**bad)


def test_views_out_of_range_are_a_clear_error(files):
    paths, G = files
    with pytest.raises(MganError, match="view"):
        fit_capture(paths["capture"], G, FitOptions(views=(0, 1, 12), iterations=2, vgg="none"))


def test_no_model_means_the_default_model():
    """As mgan-fit without --model: the bundled default model, here for two iterations."""
    rec = fit_capture(REPO / "examples" / "metalplates006", None,
                      FitOptions(views=range(7), holdout=(7, 8), iterations=2,
                                 select_iterations=1, refine=0, vgg="none", precision="fp32"))
    assert rec.status == "done" and rec.maps.shape == (9, 256, 256)
    assert rec.metrics["holdout"]["mean_rmse"] > 0


def test_mgan_fit_tileable_records_the_padding(files, tmp_path, capsys):
    paths, _ = files
    out = tmp_path / "tiled"
    args = [paths["capture"], "--model", paths["ckpt"], "--out", out, "--views", "0-5",
            "--holdout", "6,7", "--iters", "6", "--select-iters", "2", "--refine", "4",
            "--vgg", "none", "--tileable", "--refine-seam", "2", "--quiet",
            "--refine-prior-maps", "100,0,100,100"]
    code, _, err = run_fit_cli(args, capsys)
    assert code == 0, err
    report = json.loads((out / "synth" / "report.json").read_text())
    assert report["stages"][-1]["stage"] == "tile" and report["seams"]["max"] <= 1.2
    assert report["stages"][1]["seam_weight"] == 2.0             # --refine-seam reaches it
    assert report["stages"][1]["prior_map_weights"] == [100, 0, 100, 100]   # and the factors
    assert is_wrapped(load_latent(out / "synth" / "latent.npz"))
    # a resume without --tileable is refused, naming it
    code, _, err = run_fit_cli([a for a in args if a != "--tileable"] + ["--resume"], capsys)
    assert code == 2 and "--tileable" in err, err
