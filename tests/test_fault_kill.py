"""Issue 14 fault test: SIGKILL each long command at a random moment, then look and rerun.

For mgan-fit, mgan-train and ``mgan-render --video`` on tiny inputs: the command is started,
killed with SIGKILL after a delay drawn (seeded numpy Generator) uniformly between 0 and 1.1x
the length of an uninterrupted run (so every phase is hit: start-up, work, writing, the end; a
run that ends before its kill is checked too, and another delay is drawn until the count of
kills is reached),
then the output is classified with :func:`mgan_runtime.outputs.state_of` and must be absent,
complete or marked incomplete (never a folder that looks complete and is not). A rerun (plain
when absent, ``--resume`` / ``--resume auto`` / ``--force`` otherwise) must exit 0 and leave a
complete output, with no temporary sibling behind.

The default suite kills each command 3 times; the full test (20 kills each) is marked slow:

    OMP_NUM_THREADS=1 .venv/bin/pytest -m slow tests/test_fault_kill.py -s

prints the counts per command.
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mgan_runtime import outputs as run_outputs

from helpers import REPO

PY = sys.executable
ENV = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    pytest.importorskip("torch")
    from helpers import toy_fit_inputs
    return toy_fit_inputs(tmp_path_factory.mktemp("kill"))


def _fit_cmd(inp, out):
    return [PY, "-m", "mgan_training.fit_cli", str(inp["capture"]), "--model", str(inp["ckpt"]),
            "--out", str(out), "--iters", "40", "--init", "mean", "--feature-weight", "0",
            "--save-every", "5", "--threads", "1", "-q"]


def _train_cmd(inp, out):
    return [PY, "-m", "mgan_training.train_cli", "--data", "procedural", "--config", "tiny",
            "--kimg", "0.03", "--snapshot-kimg", "0.01", "--sample-kimg", "0.01",
            "--tick-kimg", "0.01", "--outdir", str(out), "--workers", "0", "-q"]


def _render_cmd(inp, out):
    example = REPO / "examples" / "metalplates006"
    return [PY, "-m", "mgan_runtime.cli", str(example / "maps"), "--capture", str(example),
            "--views", "orbit", "--num-views", "48", "--video", "relight.mp4", "--frames", "300",
            "--out", str(out), "-q"]


def _fit_result(out):
    return out / "cap"


def _train_result(out):
    runs = sorted(out.iterdir()) if out.is_dir() else []
    return runs[-1] if runs else out / "00000-none"


COMMANDS = {
    # name: (command, result folder, rerun flags by state)
    "fit": (_fit_cmd, _fit_result, {"absent": [], "incomplete": ["--resume"],
                                    "complete": ["--resume"]}),
    "train": (_train_cmd, _train_result, {"absent": [], "incomplete": ["--resume", "auto"],
                                          "complete": ["--resume", "auto"]}),
    "render": (_render_cmd, lambda out: out, {"absent": [], "complete": ["--force"]}),
}


def _check_after_kill(name, result):
    state = run_outputs.state_of(result)
    assert state in COMMANDS[name][2], f"{name}: output {result} is {state} after a kill"
    if state == "incomplete" and name == "fit" and (result / "latent.npz").is_file():
        from mgan_runtime.errors import LatentError
        from mgan_runtime.latent import load_latent
        with pytest.raises(LatentError, match="marked incomplete"):
            load_latent(result / "latent.npz")
    return state


def kill_and_rerun(name, inp, root: Path, kills: int, seed: int) -> dict:
    cmd, result_of, rerun = COMMANDS[name]
    t = time.perf_counter()
    calib = root / f"{name}-calibration"
    r = subprocess.run(cmd(inp, calib), env=ENV, capture_output=True, text=True, timeout=300)
    duration = time.perf_counter() - t
    assert r.returncode == 0, r.stderr[-2000:]
    assert run_outputs.state_of(result_of(calib)) == "complete"
    rng = np.random.default_rng(seed)
    counts = {"kills": 0, "after_kill": {"absent": 0, "incomplete": 0, "complete": 0},
              "finished_before_kill": 0, "rerun_ok": 0, "run_seconds": round(duration, 2)}
    # runs that end before their kill are checked and drawn again: enough draws that a machine
    # faster than during the calibration run still gives ``kills`` real kills
    for i in range(8 * kills):
        if counts["kills"] == kills:
            break
        out = root / f"{name}-{i:02d}"
        delay = float(rng.uniform(0.0, duration))
        proc = subprocess.Popen(cmd(inp, out), env=ENV, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE)
        try:
            proc.wait(timeout=delay)
            killed = False
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=60)
            killed = True
        proc.stderr.close()
        state = _check_after_kill(name, result_of(out))
        if killed:
            counts["kills"] += 1
            counts["after_kill"][state] += 1
        else:
            assert proc.returncode == 0 and state == "complete", (name, proc.returncode, state)
            counts["finished_before_kill"] += 1
        r = subprocess.run(cmd(inp, out) + rerun[state], env=ENV, capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 0, f"{name} rerun after {state} (kill at {delay:.2f} s): " \
                                  f"{r.stderr[-2000:]}"
        final = result_of(out)
        assert run_outputs.state_of(final) == "complete", f"{name}: {final} is {run_outputs.state_of(final)}"
        assert not [p for p in final.parent.iterdir() if ".mgan-tmp-" in p.name
                    or ".mgan-old-" in p.name], "temporary sibling left behind"
        counts["rerun_ok"] += 1
    assert counts["kills"] == kills, counts
    return counts


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_kill_at_random_moments_short(inputs, tmp_path, name):
    counts = kill_and_rerun(name, inputs, tmp_path, kills=3, seed=14)
    assert counts["kills"] == 3 and counts["rerun_ok"] == counts["kills"] + \
        counts["finished_before_kill"]


@pytest.mark.slow
def test_kill_at_random_moments_20_each(inputs, tmp_path):
    report = {}
    for k, name in enumerate(sorted(COMMANDS)):
        report[name] = kill_and_rerun(name, inputs, tmp_path, kills=20, seed=1400 + k)
    print("\nfault test (SIGKILL at random moments; state after the kill, then rerun):")
    for name, c in report.items():
        print(f"  {name:<7} {c}")
