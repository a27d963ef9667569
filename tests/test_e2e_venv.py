"""End to end on a deployment machine: a fresh virtual environment with only `pip install .`
(no torch) samples, renders, morphs and refines with a small bundle exported here."""

import json
import os
import subprocess
import sys
import venv

import pytest

from helpers import REPO


@pytest.fixture(scope="module")
def runtime_venv(tmp_path_factory):
    root = tmp_path_factory.mktemp("venv")
    env_dir = root / "env"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check",
                        str(REPO)], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    return env_dir


def run(env_dir, *args, cwd):
    exe = env_dir / "bin" / args[0]
    r = subprocess.run([str(exe), *map(str, args[1:])], capture_output=True, text=True,
                       cwd=cwd, timeout=600, env={k: v for k, v in os.environ.items()
                                                  if k not in ("PYTHONPATH", "MGAN_MODEL")})
    assert r.returncode == 0, f"{args}: {r.stderr[-2000:]}"
    return r


def test_runtime_without_torch(runtime_venv, tmp_path):
    from helpers_export import make_small_bundle
    bundle, _ = make_small_bundle(tmp_path)
    env = runtime_venv
    r = subprocess.run([str(env / "bin" / "python"), "-c",
                        "import importlib.util, mgan_runtime.cli, mgan_runtime.model;"
                        "print(importlib.util.find_spec('torch') is None)"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.stdout.strip() == "True", r.stderr      # torch is not installed there at all
    run(env, "mgan-render", "sample", "--model", bundle, "--seeds", "0-1", "--out", "s", "-q",
        cwd=tmp_path)
    run(env, "mgan-render", "morph", "s/seed0000/latent.npz", "s/seed0001/latent.npz",
        "--model", bundle, "--steps", "3", "--out", "m", "-q", cwd=tmp_path)
    run(env, "mgan-render", "s/seed0001/maps", "--views", "grid3x3", "--save-capture",
        "--out", "cap", "-q", cwd=tmp_path)
    run(env, "mgan-render", "s/seed0000/latent.npz", "--model", bundle, "--capture", "cap",
        "--gltf", "--html", "r", "--out", "r", "-q", cwd=tmp_path)
    run(env, "mgan-render", "refine", "s/seed0000/latent.npz", "--model", bundle, "--capture",
        "cap", "--holdout", "8", "--iters", "10", "--out", "ref", "-q", cwd=tmp_path)
    rep = json.loads((tmp_path / "ref" / "report.json").read_text())
    assert rep["fit_rmse"]["after"] < rep["fit_rmse"]["before"]
    assert json.loads((tmp_path / "r" / "metrics.json").read_text())["mean_rmse"] > 0
    assert (tmp_path / "m" / "strip.png").is_file()
    assert "mgan-shader" in (tmp_path / "r" / "index.html").read_text()   # package data there
    assert sys.executable not in str(env)
