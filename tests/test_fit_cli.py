"""mgan-fit (mgan_training.fit_cli): its outputs, the refinement's defaults, resume, NaN,
Ctrl-C, bad input in one line, one-image captures, parent folders and ranks, --embed and
--init-maps, and the fit benchmarks' smoke runs. Small random generators (32 px)."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from mgan_runtime.capture import Capture, grid_views, save_capture
from mgan_runtime.fileio import write_image
from mgan_runtime.latent import load_latent
from mgan_runtime.mapio import load_maps
from mgan_runtime.maps import normal_from_xy
from mgan_runtime.outputs import begin_incomplete, state_of
from mgan_training.digest import weights_digest
from mgan_training.fit import (
    REFINE_COVERAGE_SIGMA,
    REFINE_COVERAGE_WEIGHT,
    REFINE_ITERATIONS,
    REFINE_PRIOR_WEIGHT,
    decode_latent,
    inputs,
    latent_from_numpy,
)
from mgan_training.fit.state import STATE_FILE

from helpers import REPO
from helpers_fit import (
    POWER,
    SIZE,
    SMALL,
    fit_files,
    known_target,
    nan_renders_after,
    run_fit_cli,
    single_torch_thread,
    small_generator,
    synthetic_capture,
    target_latent,
    tree_of,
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


@pytest.fixture(scope="module")
def files(gen, target, tmp_path_factory):
    """A checkpoint with both initial latents and a capture folder of the synthetic target."""
    return fit_files(gen, target[1], tmp_path_factory.mktemp("fit"))


# ---------------------------------------------------------------------------------------------
# mgan-fit


def test_cli_outputs(gen, files, tmp_path, capsys):
    out = tmp_path / "out"
    code, stdout, err = run_fit_cli([files["capture"], "--model", files["ckpt"], "--out", out,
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
    decoded = decode_latent(gen, latent_from_numpy(lat.w_plus, lat.noise))
    np.testing.assert_allclose(lat.maps[0], decoded, atol=1e-5)
    saved = load_maps(d / "maps_latent")          # 16-bit PNGs of the latent's decode
    keep = [0, 1, 2, 5, 6, 7, 8]
    np.testing.assert_allclose(saved[keep], decoded[keep], atol=1e-4)
    unit_xy = normal_from_xy(decoded[3:5])[:2]     # the files hold the normalized normal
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
    assert ref["coverage_sigma"] == REFINE_COVERAGE_SIGMA and "chosen" in ref["selection"]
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
        code, _, err = run_fit_cli(base + ["--out", tmp_path / name] + extra, capsys)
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
            rep_default_seam = rep["stages"][1]["seam_weight"]
            weights = (rep["stages"][1]["prior_weight"], rep["stages"][1]["coverage_weight"])
            assert weights == ((0.0, 0.0) if sel["chosen"] == "plain" else
                               (REFINE_PRIOR_WEIGHT, REFINE_COVERAGE_WEIGHT))
    assert stages["default"] == [("latent", 4), ("refine", REFINE_ITERATIONS)]
    assert stages["off"] == [("latent", 4)] and stages["pixels"] == [("per-pixel", 4)]
    assert stages["fixed"] == stages["default"]
    assert rep_default_seam == 0.0                             # no seam term without --tileable
    for bad in (["--refine-sigma", "0"], ["--refine-prior", "-1"], ["--refine-coverage", "nan"],
                ["--refine-seam", "-1"], ["--noise-reg", "-1"], ["--refine-prior-maps", "1,0,1"],
                ["--refine-prior-maps", "1,-1,1,1"], ["--refine-prior-maps", "a,b,c,d"]):
        code, _, err = run_fit_cli(base + ["--out", tmp_path / "bad"] + bad, capsys)
        assert code == 2 and bad[0] in err and len(err.strip().splitlines()) == 1, err


def test_cli_resume_continues(files, tmp_path, capsys):
    out = tmp_path / "out"
    base = [files["capture"], "--model", files["ckpt"], "--out", out, "--holdout", "7,8",
            "--select-iters", 6, "--save-every", 5, "--init", "mean"]
    assert run_fit_cli(base + ["--iters", 10], capsys)[0] == 0
    first = json.loads((out / "synth" / "report.json").read_text())
    code, _, err = run_fit_cli(base + ["--iters", 10], capsys)        # results exist: refused
    assert code == 2 and "--resume" in err and len(err.strip().splitlines()) == 1
    code, stdout, err = run_fit_cli(base + ["--iters", 18, "--resume"], capsys)
    assert code == 0, err
    rep = json.loads((out / "synth" / "report.json").read_text())
    assert rep["resumed_from"] == 10 and rep["iterations"] == 18
    assert rep["loss"]["pixel"][:10] == first["loss"]["pixel"]
    assert len(rep["loss"]["pixel"]) == 18
    assert load_latent(out / "synth" / "latent.npz").extra["fit_iterations"] == 18
    code, stdout, _ = run_fit_cli(base + ["--iters", 18, "--resume"], capsys)
    assert code == 0 and "already fitted" in stdout
    # killed after report.json but before its last file (the viewer): the folder is marked
    # incomplete and a resume must finish it, not skip it as already fitted
    (out / "synth" / "index.html").unlink()
    begin_incomplete(out / "synth", "mgan-fit", "resume")
    assert state_of(out / "synth") == "incomplete"
    code, stdout, err = run_fit_cli(base + ["--iters", 18, "--resume"], capsys)
    assert code == 0 and "already fitted" not in stdout, err
    assert state_of(out / "synth") == "complete" and (out / "synth" / "index.html").is_file()


def test_cli_nan_stops_with_one_line_and_keeps_the_best(files, tmp_path, capsys, monkeypatch):
    nan_renders_after(monkeypatch, 8)
    out = tmp_path / "out"
    code, _, err = run_fit_cli([files["capture"], "--model", files["ckpt"], "--out", out, "--iters", 40,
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
    before = tree_of(cap)
    code, stdout, err = run_fit_cli([cap, "--out", out] + extra, capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("mgan-fit: error:"), err
    assert "Traceback" not in err and not out.exists()
    assert tree_of(cap) == before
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
    code, _, err = run_fit_cli([d, "--model", files["ckpt"], "--out", tmp_path / "out", "--iters", 4,
                            "--init", "mean"], capsys)
    assert code == 0, err
    rep = json.loads((tmp_path / "out" / "single" / "report.json").read_text())
    assert rep["views"]["holdout"] == [] and "holdout" not in rep["metrics"]


def test_cli_parent_folder_prior_none_and_ranks(files, target, tmp_path, capsys, monkeypatch):
    parent = tmp_path / "captures"
    for name in ("a", "b"):
        save_capture(parent / name, target[1])
    code, stdout, err = run_fit_cli([parent, "--out", tmp_path / "px", "--prior", "none", "--iters", 5,
                                 "--holdout", "8", "--resolution", "32"], capsys)
    assert code == 0, err
    for name in ("a", "b"):
        rep = json.loads((tmp_path / "px" / name / "report.json").read_text())
        assert rep["prior"] == "none" and rep["model"] is None and len(rep["loss"]["pixel"]) == 5
        assert not (tmp_path / "px" / name / "latent.npz").exists()
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    code, _, err = run_fit_cli([parent, "--out", tmp_path / "rk", "--model", files["ckpt"], "--iters", 3,
                            "--init", "mean"], capsys)
    assert code == 0, err
    assert not (tmp_path / "rk" / "a").exists() and (tmp_path / "rk" / "b" / "latent.npz").is_file()


def test_cli_embed_and_init_maps(files, target, tmp_path, capsys):
    _, _, maps = target
    np.save(tmp_path / "gt.npy", maps)
    code, stdout, err = run_fit_cli(["--embed", tmp_path / "gt.npy", "--model", files["ckpt"],
                                 "--out", tmp_path / "emb", "--embed-iters", 15], capsys)
    assert code == 0, err
    rep = json.loads((tmp_path / "emb" / "gt" / "embed.json").read_text())
    assert list(rep["map_rmse"]) == ["w", "w+", "w+n"]
    r = [rep["map_rmse"][s]["mean"] for s in ("w", "w+", "w+n")]
    assert r[0] >= r[1] >= r[2] and "w+n" in stdout
    code, _, err = run_fit_cli([files["capture"], "--model", files["ckpt"], "--out", tmp_path / "init",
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
    state = out / "synth" / STATE_FILE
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
    code, _, err = run_fit_cli([files["capture"], "--model", files["ckpt"], "--out", tmp_path / "o",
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

