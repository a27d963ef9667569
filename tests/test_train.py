"""mgan-train: losses and regularizers against hand computations, EMA, style mixing, training
steps, exact resume, resume after SIGKILL, two-process gloo sync, and the CLI's bad input."""

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mgan_training import checkpoint as ckpt_io
from mgan_training import train
from mgan_training.ckptfile import validate_latents
from mgan_training.networks import Generator
from mgan_training.train_cli import main as train_main

TINY_G, TINY_D, TINY_T = train.CONFIGS["tiny"]
# Every regularizer fires often, so that a few steps cover all phases.
QUICK = dataclasses.replace(TINY_T, r1_interval=2, pl_interval=2)
VENV_BIN = Path(sys.executable).parent


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # Tiny networks gain nothing from a second thread, and on a busy 2-core machine an
    # intra-op thread pool waiting for a descheduled worker makes them 10-30x slower.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _env():
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return env


def _real_batch(n=4, seed=0):
    ds = train.open_dataset("procedural", TINY_G.resolution, seed)
    return torch.from_numpy(np.stack([ds[i] for i in range(n)]))


def _states_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# ---------------------------------------------------------------------------------------------
# Loss terms


def test_logistic_losses_by_hand():
    fake = torch.tensor([[0.0], [1.0], [-2.0]])
    real = torch.tensor([[3.0], [-1.0]])
    sp = lambda x: math.log1p(math.exp(x))  # noqa: E731
    assert train.g_loss_nonsat(fake).item() == pytest.approx((sp(0) + sp(-1) + sp(2)) / 3, rel=1e-6)
    want = (sp(0) + sp(1) + sp(-2)) / 3 + (sp(-3) + sp(1)) / 2
    assert train.d_loss_logistic(real, fake).item() == pytest.approx(want, rel=1e-6)


def test_r1_penalty_of_a_quadratic_discriminator():
    # D(x) = sum(w * x^2) has the gradient 2 w x, so |grad|^2 = sum 4 w^2 x^2 per sample.
    g = torch.Generator().manual_seed(0)
    w = torch.rand(3, 4, 4, generator=g, dtype=torch.float64).requires_grad_(True)
    x = torch.randn(2, 3, 4, 4, generator=g, dtype=torch.float64)
    D = lambda t: (w * t * t).sum(dim=(1, 2, 3))[:, None]  # noqa: E731
    pen = train.r1_penalty(D, x)
    assert pen.shape == (2,)
    torch.testing.assert_close(pen, (4 * w.detach() ** 2 * x ** 2).sum(dim=(1, 2, 3)))
    # The graph is kept: d/dw sum_n sum 4 w^2 x^2 = 8 w sum_n x^2.
    (gw,) = torch.autograd.grad(pen.sum(), w)
    torch.testing.assert_close(gw, 8 * w.detach() * (x ** 2).sum(0))


def test_path_length_of_a_linear_generator():
    g = torch.Generator().manual_seed(1)
    n, num_ws, w_dim, c, h = 3, 4, 5, 2, 3
    A = torch.randn(num_ws * w_dim, c * h * h, generator=g, dtype=torch.float64)
    w_plus = torch.randn(n, num_ws, w_dim, generator=g, dtype=torch.float64).requires_grad_(True)
    images = (w_plus.flatten(1) @ A).reshape(n, c, h, h)
    y = torch.randn(n, c, h, h, generator=g, dtype=torch.float64) / h
    lengths = train.path_lengths(images, w_plus, y)
    jty = (y.flatten(1) @ A.T).reshape(n, num_ws, w_dim)  # J^T y of the linear map
    torch.testing.assert_close(lengths, jty.square().sum(2).mean(1).sqrt())
    pl_mean = torch.tensor(0.5, dtype=torch.float64)
    pen, new_mean = train.path_length_penalty(lengths, pl_mean, 0.01)
    want_mean = 0.5 + 0.01 * (lengths.detach().mean() - 0.5)
    torch.testing.assert_close(new_mean, want_mean)
    torch.testing.assert_close(pen, (lengths - want_mean) ** 2)
    # An externally reduced mean (other ranks) replaces the local one.
    _, m2 = train.path_length_penalty(lengths, pl_mean, 0.5,
                                      batch_mean=torch.tensor(2.0, dtype=torch.float64))
    assert m2.item() == pytest.approx(1.25)


def test_lazy_adam_and_ema_schedules():
    lr, betas = train.lazy_adam_params(0.002, (0.0, 0.99), 16)
    assert lr == pytest.approx(0.002 * 16 / 17)
    assert betas == pytest.approx((0.0, 0.99 ** (16 / 17)))
    assert train.ema_beta(32, 10.0, 10**9) == pytest.approx(0.5 ** (32 / 10000))
    assert train.ema_beta(4, 10.0, 100, ema_rampup=0.05) == pytest.approx(0.5 ** (4 / 5))
    assert train.ema_beta(4, 10.0, 0, ema_rampup=0.05) == 0.0  # the first step copies G


def test_ema_update():
    torch.manual_seed(0)
    G, G_ema = Generator(TINY_G), Generator(TINY_G)
    G.w_avg.fill_(0.25)
    before = {k: v.clone() for k, v in G_ema.state_dict().items()}
    train.ema_update(G_ema, G, 0.9)
    for name, p in G.named_parameters():
        torch.testing.assert_close(dict(G_ema.named_parameters())[name].detach(),
                                   0.9 * before[name] + 0.1 * p.detach())
    assert torch.equal(G_ema.w_avg, G.w_avg)


def test_style_mix_takes_rows_from_two_latents():
    num_ws = TINY_G.num_ws
    a = torch.zeros(2, num_ws, 3)
    b = torch.ones(2, num_ws, 3)
    out = train.style_mix(a, b, torch.tensor([2, num_ws]))
    assert torch.equal(out[0, :2], a[0, :2]) and torch.equal(out[0, 2:], b[0, 2:])
    assert torch.equal(out[1], a[1])  # cutoff num_ws: no mixing
    g = torch.Generator().manual_seed(0)
    assert torch.all(train.mixing_cutoffs(64, num_ws, 0.0, g) == num_ws)
    cut = train.mixing_cutoffs(256, num_ws, 1.0, g)
    assert cut.min() >= 1 and cut.max() <= num_ws - 1 and len(set(cut.tolist())) == num_ws - 1
    # In the trainer the rows from the cutoff on are the mapping of the second latent.
    tr = train.Trainer(TINY_G, TINY_D, TINY_T)
    draw = tr._draw(0, 8)
    draw["cutoff"] = torch.tensor([1, 3, num_ws, 2, 5, num_ws, 4, 1])
    with torch.no_grad():
        _, w_plus, w = tr.run_G(draw)
        w2 = tr.G.mapping(draw["z2"])
    for i, c in enumerate(draw["cutoff"].tolist()):
        assert torch.equal(w_plus[i, :c], w[i].expand(c, -1))
        assert torch.equal(w_plus[i, c:], w2[i].expand(num_ws - c, -1))


# ---------------------------------------------------------------------------------------------
# Training steps and resume


def test_training_steps_change_parameters_and_stay_finite():
    tr = train.Trainer(TINY_G, TINY_D, QUICK)
    g0 = {k: v.clone() for k, v in tr.G.state_dict().items()}
    d0 = {k: v.clone() for k, v in tr.D.state_dict().items()}
    real = _real_batch(QUICK.batch)
    seen = set()
    for _ in range(3):
        stats = tr.step(real)
        seen |= set(stats)
        assert all(math.isfinite(v) for v in stats.values()), stats
    assert {"loss/G", "loss/D", "loss/r1_penalty", "loss/pl_penalty", "pl_mean"} <= seen
    assert tr.cur_nimg == 3 * QUICK.batch and tr.batch_idx == 3
    assert tr.pl_mean.item() > 0
    for model, ref in ((tr.G, g0), (tr.D, d0)):
        changed = [k for k, v in model.state_dict().items() if not torch.equal(v, ref[k])]
        assert len(changed) > 0.8 * len(ref)
        assert all(torch.isfinite(v).all() for v in model.state_dict().values())
    assert tr.G.w_avg.abs().sum() > 0
    assert not _states_equal(tr.G_ema.state_dict(), g0)


def test_resume_is_exact(tmp_path):
    ds = train.open_dataset("procedural", TINY_G.resolution, QUICK.seed)

    def run(trainer, steps):
        it = train.batch_iterator(ds, QUICK.batch, trainer.dist, trainer.batch_idx)
        for _ in range(steps):
            trainer.step(next(it))

    a = train.Trainer(TINY_G, TINY_D, QUICK)
    run(a, 5)
    b = train.Trainer(TINY_G, TINY_D, QUICK)
    run(b, 3)
    path = ckpt_io.write_checkpoint(tmp_path / "mid.pt", b.checkpoint({"train_config": QUICK.to_dict()}))
    c = train.Trainer(TINY_G, TINY_D, QUICK)
    c.load_checkpoint(ckpt_io.load_checkpoint(path), str(path))
    assert (c.cur_nimg, c.batch_idx) == (3 * QUICK.batch, 3)
    run(c, 2)
    for name in ("G", "G_ema", "D"):
        assert _states_equal(getattr(a, name).state_dict(), getattr(c, name).state_dict()), name
    assert torch.equal(a.pl_mean, c.pl_mean)
    sa, sc = a.G_opt.state_dict()["state"], c.G_opt.state_dict()["state"]
    assert all(torch.equal(sa[k]["exp_avg_sq"], sc[k]["exp_avg_sq"]) for k in sa)


def test_initial_latents_embed_a_low_roughness_material():
    torch.manual_seed(3)
    G = Generator(TINY_G).eval()
    lat = train.compute_initial_latents(G, steps=60)
    assert set(lat) == {"mean", "low_roughness"}
    validate_latents(lat, TINY_G, "test")  # the checkpoint's structure
    mean = lat["mean"]
    assert torch.equal(mean["w_plus"], G.w_avg.reshape(1, 1, -1).expand(1, TINY_G.num_ws, -1))
    assert all(not n.any() for n in mean["noise"])
    target = torch.from_numpy(train.low_roughness_maps(TINY_G.resolution))[None]
    with torch.no_grad():
        err = {k: (G.synthesis(v["w_plus"], v["noise"]) - target).square().mean().item()
               for k, v in lat.items()}
    assert err["low_roughness"] < 0.5 * err["mean"]


def test_train_loop_writes_the_run_folder(tmp_path):
    cfg = dataclasses.replace(TINY_T, kimg=0.04, tick_kimg=0.02, snapshot_kimg=0.02, sample_kimg=0.02,
                              latent_steps=10)
    tr = train.Trainer(TINY_G, TINY_D, cfg)
    ds = train.open_dataset("procedural", TINY_G.resolution, cfg.seed)
    ticks = []
    res = tr.train(ds, tmp_path, training_options={"train_config": cfg.to_dict()},
                   progress_fn=lambda cur, tot, st: ticks.append(st) if st else None)
    assert res.cur_nimg == 40 and not res.aborted and len(ticks) == 2
    rows = [json.loads(x) for x in (tmp_path / "stats.jsonl").read_text().splitlines()]
    assert [r["cur_nimg"] for r in rows] == [20, 40]
    for key in ("kimg", "time", "sec_per_kimg", "loss/G", "loss/D", "lr_g", "imgs_per_s", "mem_cpu_peak_gb"):
        assert key in rows[0]
    assert (tmp_path / "reals.png").is_file() and (tmp_path / "samples-000000.png").is_file()
    ck = ckpt_io.load_checkpoint(tmp_path / "latest.pt")
    assert set(ck["latents"]) == {"mean", "low_roughness"}
    assert ck["training_state"]["cur_nimg"] == 40 and ck["kimg"] == pytest.approx(0.04)
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*tmp"))
    G = ckpt_io.load_generator(tmp_path / "latest.pt")
    assert _states_equal(G.state_dict(), tr.G_ema.state_dict())


def test_abort_writes_a_resumable_snapshot(tmp_path):
    cfg = dataclasses.replace(TINY_T, kimg=1.0, latent_steps=0)
    tr = train.Trainer(TINY_G, TINY_D, cfg)
    ds = train.open_dataset("procedural", TINY_G.resolution, cfg.seed)
    res = tr.train(ds, tmp_path, abort_fn=lambda: tr.batch_idx >= 3)
    assert res.aborted and res.steps == 3
    ck = ckpt_io.load_checkpoint(tmp_path / "latest.pt")
    assert ck["training_state"]["batch_idx"] == 3 and set(ck["latents"]) == {"mean"}


# ---------------------------------------------------------------------------------------------
# CLI, processes


def _cli(args, cwd=None, **kw):
    return subprocess.run([str(VENV_BIN / "mgan-train")] + args, cwd=cwd, env=_env(),
                          capture_output=True, text=True, timeout=240, **kw)


def test_resume_after_sigkill_reaches_the_same_kimg(tmp_path):
    out = tmp_path / "runs"
    args = ["--data", "procedural", "--config", "tiny", "--kimg", "0.16", "--snapshot-kimg", "0.04",
            "--outdir", str(out), "--workers", "0", "-q"]
    proc = subprocess.Popen([str(VENV_BIN / "mgan-train")] + args, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    run = out / "00000-tiny-procedural"
    deadline = time.time() + 180
    while not (run / "latest.pt").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    mid = ckpt_io.load_checkpoint(run / "latest.pt")["training_state"]["cur_nimg"]
    assert 0 < mid < 160
    r = _cli(args + ["--resume", "auto"])
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["00000-tiny-procedural"]
    ck = ckpt_io.load_checkpoint(run / "latest.pt")
    assert ck["training_state"]["cur_nimg"] == 160
    assert set(ck["latents"]) == {"mean", "low_roughness"}
    nimg = [json.loads(x)["cur_nimg"] for x in (run / "stats.jsonl").read_text().splitlines()]
    assert nimg == sorted(set(nimg)) and nimg[-1] == 160
    opts = json.loads((run / "training_options.json").read_text())
    assert opts["resume"].endswith("latest.pt") and opts["resume_kimg"] == mid / 1000


DIST_WORKER = textwrap.dedent("""
    import dataclasses, sys, torch
    from pathlib import Path
    from mgan_training import train
    out = Path(sys.argv[1])
    info, dev = train.init_distributed("cpu")
    G, D, cfg = train.CONFIGS["tiny"]
    cfg = dataclasses.replace(cfg, batch=4, r1_interval=2, pl_interval=2)
    tr = train.Trainer(G, D, cfg, device=dev, dist_info=info)
    it = train.batch_iterator(train.open_dataset("procedural", G.resolution, cfg.seed), cfg.batch, info)
    first = next(it)
    tr.step(first)
    for _ in range(4):
        tr.step(next(it))
    train.check_consistency({"G": tr.G, "D": tr.D, "G_ema": tr.G_ema}, info, dev)
    torch.save({"G": tr.G.state_dict(), "D": tr.D.state_dict(), "G_ema": tr.G_ema.state_dict(),
                "pl_mean": tr.pl_mean, "first": first, "world": info.world_size},
               out / f"rank{info.rank}.pt")
""")


def test_two_gloo_processes_stay_in_sync(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(DIST_WORKER)
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                        "--nproc_per_node", "2", str(script), str(tmp_path)],
                       env=_env(), capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    a, b = (torch.load(tmp_path / f"rank{i}.pt", weights_only=True) for i in (0, 1))
    assert a["world"] == b["world"] == 2
    assert not torch.equal(a["first"], b["first"])  # each rank trains on its own data
    for name in ("G", "D", "G_ema"):
        assert _states_equal(a[name], b[name]), name
    assert torch.equal(a["pl_mean"], b["pl_mean"]) and a["pl_mean"] > 0


def test_cli_trains_and_dry_run_writes_nothing(tmp_path, capsys):
    out = tmp_path / "runs"
    assert train_main(["--data", "procedural", "--config", "tiny", "--outdir", str(out), "--dry-run"]) == 0
    assert json.loads(capsys.readouterr().out)["config"] == "tiny" and not out.exists()
    args = ["--data", "procedural", "--config", "tiny", "--kimg", "0.02", "--outdir", str(out),
            "--workers", "0", "-q"]
    assert train_main(args) == 0
    run = out / "00000-tiny-procedural"
    names = {p.name for p in run.iterdir()}
    assert {"training_options.json", "stats.jsonl", "latest.pt", "reals.png"} <= names
    assert train_main(args) == 0  # a second fresh run gets the next number
    assert (out / "00001-tiny-procedural" / "latest.pt").is_file()


def test_cli_fine_tunes_a_checkpoint_with_circular_padding_in_a_new_run_only(tmp_path, capsys):
    out = tmp_path / "runs"
    base = ["--data", "procedural", "--kimg", "0.02", "--outdir", str(out), "--workers", "0", "-q"]
    assert train_main(base + ["--config", "tiny"]) == 0
    first = out / "00000-tiny-procedural" / "latest.pt"
    ck = ckpt_io.load_checkpoint(first)
    assert ck["G_config"].padding == "zeros"
    # continuing that run with another padding is refused, nothing written
    before = _listing(out)
    _expect_error(capsys, base + ["--kimg", "0.04", "--resume", str(first), "--padding", "circular"],
                  "circular", "outside the run folder")
    assert _listing(out) == before
    # a copy outside the run folder starts a new run from its weights, with circular padding
    start = tmp_path / "start.pt"
    start.write_bytes(first.read_bytes())
    assert train_main(base + ["--kimg", "0.04", "--resume", str(start), "--padding", "circular",
                              "--config", "tiny"]) == 0
    tuned = ckpt_io.load_checkpoint(out / "00001-tiny-procedural" / "latest.pt")
    assert tuned["G_config"] == dataclasses.replace(ck["G_config"], padding="circular")
    assert tuned["kimg"] > ck["kimg"]
    G = ckpt_io.generator_from_checkpoint(tuned)
    assert G.synthesis.wrap and all(m.wrap for m in G.modules() if hasattr(m, "wrap"))
    # and --resume auto goes on with the run's own padding
    assert train_main(base + ["--kimg", "0.06", "--resume", "auto"]) == 0
    again = ckpt_io.load_checkpoint(out / "00001-tiny-procedural" / "latest.pt")
    assert again["G_config"].padding == "circular" and again["kimg"] > tuned["kimg"]
    # a fresh run takes --padding too
    assert train_main(base + ["--config", "tiny", "--padding", "circular", "--dry-run"]) == 0
    assert json.loads(capsys.readouterr().out)["G_config"]["padding"] == "circular"


def test_a_snapshot_without_initial_latents_is_finished_into_a_model(tmp_path, capsys):
    from mgan_training.finish_cli import main as finish_main
    tr = train.Trainer(TINY_G, TINY_D, TINY_T)
    snap = tmp_path / "snap.pt"
    ckpt_io.write_checkpoint(snap, tr.checkpoint({"config": "tiny", "data": "procedural",
                                                  "train_config": TINY_T.to_dict()}))
    assert "low_roughness" not in (ckpt_io.load_checkpoint(snap).get("latents") or {})
    out = tmp_path / "model.pt"
    assert finish_main([str(snap), "--out", str(out), "--steps", "5", "-q"]) == 0
    ck, before = ckpt_io.load_checkpoint(out), ckpt_io.load_checkpoint(snap)
    assert sorted(ck["latents"]) == ["low_roughness", "mean"]
    validate_latents(ck["latents"], ck["G_config"], str(out))
    assert all(torch.equal(ck["G_ema"][k], before["G_ema"][k]) for k in before["G_ema"])
    assert ck["G_opt"] is not None and ck["kimg"] == before["kimg"]   # still resumes
    # the same latents again (seeded); an existing --out is kept without --force
    again = tmp_path / "again.pt"
    assert finish_main([str(snap), "--out", str(again), "--steps", "5", "-q"]) == 0
    assert torch.equal(ckpt_io.load_checkpoint(again)["latents"]["low_roughness"]["w_plus"],
                       ck["latents"]["low_roughness"]["w_plus"])
    assert finish_main([str(snap), "--out", str(out), "--steps", "5"]) == 2
    assert "exists" in capsys.readouterr().err
    assert finish_main([str(tmp_path / "missing.pt"), "--out", str(tmp_path / "x.pt")]) == 2
    assert capsys.readouterr().err.strip().startswith("python -m mgan_training.finish_cli: error:")
    assert not (tmp_path / "x.pt").exists()
    # --samples: the run's sample sheet of the model, the sheet that training writes
    sheet = tmp_path / "samples.png"
    assert finish_main([str(snap), "--out", str(out), "--steps", "5", "--force", "--samples",
                        str(sheet), "-q"]) == 0
    from mgan_runtime.fileio import read_image
    from mgan_training.train.outputs import map_sheet
    np.testing.assert_allclose(read_image(sheet), map_sheet(tr.samples()), atol=0.6 / 255)
    for bad in (tmp_path / "s.txt", tmp_path / "missing" / "s.png", sheet):   # before writing
        other = tmp_path / "other.pt"
        assert finish_main([str(snap), "--out", str(other), "--samples", str(bad), "-q"]) == 2
        assert "--samples" in capsys.readouterr().err and not other.exists()


def _listing(root: Path) -> dict:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*"))} if root.exists() else {}


def _expect_error(capsys, args, *words):
    code = train_main(args)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    lines = err.splitlines()  # warnings may precede it (materials skipped), but one error line
    assert lines[-1].startswith("mgan-train: error: "), err
    assert sum("error" in x for x in lines) == 1 and "Traceback" not in err, err
    err = lines[-1]
    for w in words:
        assert w in err, err
    return err


def test_cli_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "runs"
    # a finished tiny run whose files must survive every bad call below
    run = out / "00000-tiny-procedural"
    run.mkdir(parents=True)
    tr = train.Trainer(TINY_G, TINY_D, TINY_T)
    ckpt_io.write_checkpoint(run / "latest.pt", tr.checkpoint({"config": "tiny", "data": "procedural",
                                                               "train_config": TINY_T.to_dict()}))
    (run / "training_options.json").write_text("{}")
    before = _listing(out)

    empty = tmp_path / "empty"
    empty.mkdir()
    base = ["--config", "tiny", "--outdir", str(out), "--kimg", "0.01", "--workers", "0"]
    _expect_error(capsys, ["--data", str(empty)] + base, str(empty))
    _expect_error(capsys, ["--data", str(tmp_path / "missing")] + base, "missing")
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "a.png").write_bytes(b"not a png")
    (junk / "b.npy").write_bytes(b"neither")
    _expect_error(capsys, ["--data", str(junk)] + base, "no readable material")
    # Deschaintre PNGs of two tile sizes
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for name, t in (("a.png", 32), ("b.png", 64)):
        cv2.imwrite(str(mixed / name), np.full((t, 5 * t, 3), 128, np.uint8))
    _expect_error(capsys, ["--data", f"deschaintre:{mixed}"] + base, "mismatched")
    # a checkpoint of another architecture than --config
    _expect_error(capsys, ["--data", "procedural", "--config", "small", "--outdir", str(out),
                           "--resume", str(run / "latest.pt")], "another architecture")
    # a truncated checkpoint
    data = (run / "latest.pt").read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(data[: len(data) // 2])
    _expect_error(capsys, ["--data", "procedural", "--outdir", str(out), "--resume", str(cut)], "cut.pt")
    # tensors that do not fit the checkpoint's own config
    ck = torch.load(run / "latest.pt", weights_only=True)
    ck["G"] = dict(ck["G"])
    ck["G"]["synthesis.const"] = torch.zeros(1, 3, 4, 4)
    bad = tmp_path / "bad.pt"
    torch.save(ck, bad)
    _expect_error(capsys, ["--data", "procedural", "--outdir", str(out), "--resume", str(bad)], "bad.pt")
    # impossible options
    _expect_error(capsys, ["--data", "procedural"] + base + ["--batch", "6"], "minibatch-std")
    _expect_error(capsys, ["--data", "procedural", "--config", "nope"], "--config")
    _expect_error(capsys, ["--data", "procedural", "--kimg", "-1"], "--kimg")
    assert _listing(out) == before  # nothing created, changed or removed


@pytest.mark.slow
def test_killed_and_resumed_cli_run_equals_an_uninterrupted_one(tmp_path):
    args = ["--data", "procedural", "--config", "tiny", "--kimg", "0.16", "--snapshot-kimg", "0.04",
            "--workers", "1", "-q"]
    r = _cli(args + ["--outdir", str(tmp_path / "a")])
    assert r.returncode == 0, r.stderr
    out = tmp_path / "b"
    proc = subprocess.Popen([str(VENV_BIN / "mgan-train")] + args + ["--outdir", str(out)], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    run = out / "00000-tiny-procedural"
    while not (run / "latest.pt").exists() and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    r = _cli(args + ["--outdir", str(out), "--resume", str(run / "latest.pt")])
    assert r.returncode == 0, r.stderr
    a = ckpt_io.load_checkpoint(tmp_path / "a" / "00000-tiny-procedural" / "latest.pt")
    b = ckpt_io.load_checkpoint(run / "latest.pt")
    for name in ("G", "G_ema", "D"):
        assert _states_equal(a[name], b[name]), name
    assert torch.equal(a["latents"]["low_roughness"]["w_plus"], b["latents"]["low_roughness"]["w_plus"])


@pytest.mark.slow
def test_torchrun_cli_two_processes(tmp_path):
    out = tmp_path / "runs"
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                        "--nproc_per_node", "2", "-m", "mgan_training.train_cli",
                        "--data", "procedural", "--config", "tiny",
                        "--kimg", "0.04", "--workers", "0", "-q", "--outdir", str(out)],
                       env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    runs = list(out.iterdir())
    assert len(runs) == 1  # only rank 0 writes
    ck = ckpt_io.load_checkpoint(runs[0] / "latest.pt")
    assert ck["training_state"]["world_size"] == 2 and ck["training_state"]["cur_nimg"] == 40
    assert json.loads((runs[0] / "training_options.json").read_text())["batch_per_process"] == 2


# ---------------------------------------------------------------------------------------------
# Growing a trained checkpoint into a wider config (widen_cli)


def _wide(cfg):
    return dataclasses.replace(cfg, fmaps_base=2 * cfg.fmaps_base)   # tiny: 16 -> 32 at 32²


def test_a_checkpoint_grown_wider_computes_the_same_maps_and_scores_and_trains_on(tmp_path):
    from mgan_training.widen_cli import widen
    tr = train.Trainer(TINY_G, TINY_D, QUICK)
    real = _real_batch()
    for _ in range(3):
        tr.step(real)                      # Adam moments that the growing must carry
    src = tmp_path / "narrow.pt"
    ckpt_io.write_checkpoint(src, tr.checkpoint({"config": "tiny", "data": "procedural",
                                                 "train_config": QUICK.to_dict()}))
    ck = ckpt_io.load_checkpoint(src)
    wide, diff = widen(ck, _wide(TINY_G), _wide(TINY_D), seed=1)
    assert diff < 1e-5
    out = tmp_path / "wide.pt"
    ckpt_io.write_checkpoint(out, wide)
    w = ckpt_io.load_checkpoint(out)
    grown = [k for k in w["G"] if w["G"][k].shape != ck["G"][k].shape]
    assert grown and w["G_config"].fmaps_base == 2 * TINY_G.fmaps_base
    # independently of widen's own check: the same maps for the same latents and noise, and
    # the same discriminator scores, from the written file
    g_old = ckpt_io.generator_from_checkpoint(ck, "G").eval()
    g_new = ckpt_io.generator_from_checkpoint(w, "G").eval()
    gen = torch.Generator().manual_seed(5)
    z = torch.randn(3, TINY_G.z_dim, generator=gen)
    noise = g_old.make_noise(3, "random", generator=gen)
    with torch.no_grad():
        a, b = g_old(z, noise), g_new(z, noise)
    torch.testing.assert_close(b, a, atol=1e-5, rtol=0)
    tw = train.Trainer(w["G_config"], w["D_config"], QUICK)
    tw.load_checkpoint(w)
    with torch.no_grad():
        torch.testing.assert_close(tw.D(a), tr.D(a), atol=1e-5, rtol=0)
    assert tw.cur_nimg == tr.cur_nimg
    # a weight whose inputs grew: its old part rescaled by sqrt(new / old fan-in), the old
    # outputs reading nothing of the new inputs; its Adam moments alike (the gradient of a
    # weight stored c times larger is c times smaller), the new second moments their mean
    key = next(k for k in grown if w["G"][k].ndim == 4 and w["G"][k].shape[1] > ck["G"][k].shape[1])
    o_old, i_old = ck["G"][key].shape[:2]
    c = math.sqrt(w["G"][key].shape[1] / i_old)
    torch.testing.assert_close(w["G"][key][:o_old, :i_old], ck["G"][key] * c)
    names = [n for n, _ in tw.G.named_parameters()]
    k = names.index(key)
    new_st, old_st = w["G_opt"]["state"][k], ck["G_opt"]["state"][k]
    region = (slice(0, o_old), slice(0, i_old))
    torch.testing.assert_close(new_st["exp_avg"][region], old_st["exp_avg"] / c)
    assert torch.count_nonzero(new_st["exp_avg"]) == torch.count_nonzero(old_st["exp_avg"])
    torch.testing.assert_close(new_st["exp_avg_sq"][region], old_st["exp_avg_sq"] / c ** 2)
    v_new = new_st["exp_avg_sq"][o_old:]
    torch.testing.assert_close(v_new, torch.full_like(v_new, float((old_st["exp_avg_sq"] / c ** 2).mean())))
    # training goes on, and the zero weights from the new channels start to move
    assert torch.count_nonzero(w["G"][key][:o_old, i_old:]) == 0
    stats = tw.step(real)
    assert all(math.isfinite(v) for v in stats.values() if isinstance(v, float))
    assert torch.count_nonzero(tw.G.state_dict()[key][:o_old, i_old:]) > 0


def test_growing_refuses_a_narrower_or_another_network_and_writes_nothing(tmp_path, capsys):
    from mgan_training.widen_cli import main as widen_main
    from mgan_training.widen_cli import widen
    tr = train.Trainer(_wide(TINY_G), _wide(TINY_D), QUICK)
    src = tmp_path / "wide.pt"
    ckpt_io.write_checkpoint(src, tr.checkpoint({"config": "custom", "train_config": QUICK.to_dict()}))
    ck = ckpt_io.load_checkpoint(src)
    with pytest.raises(Exception, match="cannot grow"):
        widen(ck, TINY_G, TINY_D)
    with pytest.raises(Exception, match="cannot grow|differ"):
        widen(ck, dataclasses.replace(_wide(TINY_G), w_dim=16), _wide(TINY_D))
    with pytest.raises(Exception, match="more than their widths"):
        widen(ck, dataclasses.replace(_wide(TINY_G), z_dim=2 * TINY_G.z_dim), _wide(TINY_D))
    # the 4x4 channels: the generator's constant grows exactly; the discriminator's
    # minibatch-std feature cannot, so that is refused
    g4, d4 = (dataclasses.replace(_wide(x), fmaps_max=2 * x.fmaps_max) for x in (TINY_G, TINY_D))
    assert g4.channels(4) > _wide(TINY_G).channels(4)
    with pytest.raises(Exception, match="4x4"):
        widen(ck, g4, d4)
    grown, diff = widen(ck, g4, _wide(TINY_D))
    assert diff < 1e-5 and grown["G"]["synthesis.const"].shape[1] == g4.channels(4)
    # the CLI: a preset of another resolution; one error line, nothing written
    assert widen_main([str(src), "--config", "small-hires", "--out", str(tmp_path / "x.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m mgan_training.widen_cli: error:") and "\n" not in err
    assert not (tmp_path / "x.pt").exists()


# ---------------------------------------------------------------------------------------------
# The mean of several snapshots' G_ema (average_cli)


def test_the_mean_of_snapshots_averages_g_ema_and_resumes_as_the_newest(tmp_path, capsys):
    from mgan_training.average_cli import main as average_main
    tr = train.Trainer(TINY_G, TINY_D, QUICK)
    real = _real_batch()
    paths = []
    for k in range(3):
        tr.step(real)
        paths.append(tmp_path / f"snap{k}.pt")
        ckpt_io.write_checkpoint(paths[-1], tr.checkpoint({"config": "tiny",
                                                           "train_config": QUICK.to_dict()}))
    cks = [ckpt_io.load_checkpoint(p) for p in paths]
    out = tmp_path / "mean.pt"
    # given newest first: the order does not matter
    assert average_main([str(paths[2]), str(paths[0]), str(paths[1]), "--out", str(out), "-q"]) == 0
    m = ckpt_io.load_checkpoint(out)
    key = next(k for k, v in cks[0]["G_ema"].items() if v.ndim == 4)
    expect = sum(ck["G_ema"][key].double() for ck in cks) / 3
    torch.testing.assert_close(m["G_ema"][key].double(), expect, atol=1e-7, rtol=0)
    assert not torch.equal(m["G_ema"][key], cks[2]["G_ema"][key])
    for name in ("G", "D"):                               # the newest snapshot's, exactly
        for k, v in cks[2][name].items():
            assert torch.equal(m[name][k], v), (name, k)
    assert m["kimg"] == cks[2]["kimg"] and m["latents"] == {}
    assert [a["file"] for a in m["training_options"]["averaged_G_ema"]] == \
        ["snap0.pt", "snap1.pt", "snap2.pt"]
    tw = train.Trainer(m["G_config"], m["D_config"], QUICK)
    tw.load_checkpoint(m)                                 # resumes from the newest snapshot
    assert tw.cur_nimg == tr.cur_nimg
    stats = tw.step(real)
    assert all(math.isfinite(v) for v in stats.values() if isinstance(v, float))
    # one snapshot, the same one twice, another architecture: one error line, nothing written
    wide = tmp_path / "wide.pt"
    ckpt_io.write_checkpoint(wide, train.Trainer(_wide(TINY_G), _wide(TINY_D), QUICK).checkpoint({}))
    for bad in ([paths[0]], [paths[0], paths[0]], [paths[0], wide]):
        bad_out = tmp_path / "bad.pt"
        assert average_main([*map(str, bad), "--out", str(bad_out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("python -m mgan_training.average_cli: error:") and "\n" not in err
        assert not bad_out.exists()
    assert average_main([str(paths[0]), str(paths[1]), "--out", str(out)]) == 2   # no --force


def test_flush_denormals_makes_subnormal_floats_zero_in_the_process():
    # a subprocess: the switch is process-wide and would stay on in this test process
    code = ("import json, torch; from mgan_training.device import flush_denormals; "
            "x = torch.tensor([1e-40, 1e-30]); before = (x * 1.0).tolist(); "
            "ok = flush_denormals(); print(json.dumps([ok, before, (x * 1.0).tolist()]))")
    ok, before, after = json.loads(subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    if not ok:
        pytest.skip("this CPU cannot flush subnormal floats (torch.set_flush_denormal)")
    assert before[0] > 0 and after[0] == 0.0       # the subnormal 1e-40 is gone
    assert after[1] == before[1] > 0               # a normal float stays
