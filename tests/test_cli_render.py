"""mgan-render SOURCE: re-rendering a capture, synthetic grids, bad input (exit 2)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from mgan_runtime.capture import load_capture
from mgan_runtime.cli import main
from mgan_runtime.fileio import read_image, write_image
from mgan_runtime.mapio import load_maps
from mgan_runtime.maps import FULL_RANGE, clamp

from helpers import MATERIALS, REPO, YELLOW_BOX, needs_shared

EXAMPLE = REPO / "examples" / "metalplates006"


def test_rerender_the_bundled_example(tmp_path, capsys):
    out = tmp_path / "out"
    assert main([str(EXAMPLE / "maps"), "--capture", str(EXAMPLE), "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert len(m["views"]) == 9
    # the example's photos are 8-bit renders of these 16-bit maps: only quantization remains
    assert m["mean_rmse"] < 0.003 and m["mean_ssim"] > 0.99
    assert sorted(p.name for p in out.glob("0*.png")) == [f"{i:02d}.png" for i in range(9)]
    comp = read_image(out / "compare.png")
    assert comp.shape[1] == 2 * 256 + 4            # photos above renders
    assert "mean: RMSE" in capsys.readouterr().out


def test_synthetic_grid_capture_round_trip(tmp_path):
    out = tmp_path / "syn"
    src = MATERIALS / "ambientcg/Metal012"
    assert main([str(src), "--resolution", "64", "--views", "grid3x3", "--image-size",
                 "6.848", "--distance", "16", "--out", str(out), "--save-capture", "-q"]) == 0
    cap = load_capture(out, 64)
    assert cap.num_views == 9 and cap.image_size == 6.848
    np.testing.assert_allclose(cap.camera_pos[0], [-3, 3, 16])
    gt = load_maps(out / "maps")
    # the ground truth is what was rendered: a set of maps is drawn as it is (no preset clamp)
    np.testing.assert_allclose(gt, clamp(load_maps(src, 64), FULL_RANGE),
                               atol=1 / 65535 * 4)
    assert gt[5].min() < -0.3                     # glossy parts of the metal are kept
    assert json.loads((out / "maps" / "maps.json").read_text())["clamps"]["roughness"] == \
        [-1.0, 1.0]
    # a second capture into the same folder with other views is refused, nothing written
    before = sorted(p.name for p in out.iterdir())
    write_image(out / "12.png", np.zeros((3, 8, 8)))
    assert main([str(src), "--resolution", "64", "--views", "grid3x3", "--out", str(out),
                 "--save-capture", "-q"]) == 2
    (out / "12.png").unlink()
    assert sorted(p.name for p in out.iterdir()) == before
    again = tmp_path / "again"
    assert main([str(out / "maps"), "--capture", str(out), "--out", str(again), "-q"]) == 0
    assert json.loads((again / "metrics.json").read_text())["mean_rmse"] < 0.003


@needs_shared(YELLOW_BOX)
def test_real_capture_metrics_are_reported(tmp_path):
    """A grey flat material against yellow_box: a large, finite error per view."""
    maps = np.zeros((9, 32, 32), np.float32)
    maps[5] = 0.3
    maps[6:9] = -0.6
    np.save(tmp_path / "flat.npy", maps)
    out = tmp_path / "o"
    assert main([str(tmp_path / "flat.npy"), "--capture", str(YELLOW_BOX), "--out", str(out),
                 "-q"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert 0.05 < m["mean_rmse"] < 0.6 and -1 <= m["mean_ssim"] <= 1


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "mgan_runtime.cli", *map(str, args)],
                          capture_output=True, text=True, cwd=REPO)


@pytest.mark.parametrize("args,message", [
    (["missing_dir", "--views", "grid3x3"], "missing_dir: no such file or folder"),
    ([EXAMPLE / "maps"], "give --capture DIR"),
    ([EXAMPLE / "maps", "--capture", "nowhere"], "nowhere: capture folder not found"),
    ([EXAMPLE / "maps", "--views", "grid3x3", "--distance", "-3"], "distance must be > 0"),
    ([EXAMPLE / "00.png", "--views", "grid3x3"], "cannot tell the map layout"),
])
def test_bad_input_is_one_line_exit_2_nothing_written(tmp_path, args, message):
    out = tmp_path / "out"
    r = run_cli(*args, "--out", out)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mgan-render: error:"), r.stderr
    assert message in lines[0]
    assert not out.exists()


def test_out_must_not_be_the_capture(tmp_path):
    import shutil
    cap = tmp_path / "cap"
    shutil.copytree(EXAMPLE, cap)
    r = run_cli(EXAMPLE / "maps", "--capture", cap, "--out", cap)
    assert r.returncode == 2 and "must not be the --capture folder" in r.stderr


def test_mismatched_capture_is_rejected(tmp_path):
    import shutil
    cap = tmp_path / "cap"
    shutil.copytree(EXAMPLE, cap)
    (cap / "camera_pos.txt").write_text("0,0,16\n")
    r = run_cli(EXAMPLE / "maps", "--capture", cap, "--out", tmp_path / "out")
    assert r.returncode == 2 and "1 rows but there are 9 images" in r.stderr
    assert not (tmp_path / "out").exists()


def test_a_source_named_like_a_sub_command(tmp_path, monkeypatch, capsys):
    """'sample' is the sub-command; 'render sample' (and './sample') is a maps folder of that
    name, as --help says."""
    import shutil
    monkeypatch.chdir(tmp_path)
    shutil.copytree(EXAMPLE / "maps", "sample")
    args = ["--views", "grid3x3", "--resolution", "32", "-q"]
    assert main(["render", "sample", *args, "--out", "a"]) == 0
    assert main(["./sample", *args, "--out", "b"]) == 0
    assert sorted(p.name for p in (tmp_path / "a").glob("0*.png")) == \
        sorted(p.name for p in (tmp_path / "b").glob("0*.png")) != []
    assert main(["sample", "--help"]) == 0        # the sample sub-command's own help
    assert "mgan-render sample" in capsys.readouterr().out
    assert main(["--help"]) == 0
    assert "mgan-render render sample" in " ".join(capsys.readouterr().out.split())
