"""Capture folders: the three formats, the real yellow_box capture, bad folders."""

import json
import shutil

import numpy as np
import pytest

from mgan_runtime.capture import Capture, grid_views, load_capture, save_capture
from mgan_runtime.errors import CaptureError
from mgan_runtime.fileio import write_image

from helpers import YELLOW_BOX, needs_shared, yellow_box_geometry


@needs_shared(YELLOW_BOX)
def test_yellow_box_json_capture():
    cap = load_capture(YELLOW_BOX, 256)
    cam, light, power, size = yellow_box_geometry()
    assert cap.images.shape == (9, 3, 256, 256) and cap.images.dtype == np.float32
    assert 0 <= cap.images.min() and cap.images.max() <= 1 and cap.images.mean() > 0.1
    np.testing.assert_allclose(cap.camera_pos, cam, atol=1e-4)
    np.testing.assert_allclose(cap.light_pos, light, atol=1e-4)
    np.testing.assert_allclose(cap.light_power, power)
    assert cap.image_size == pytest.approx(size)
    assert cap.names == [f"{i:02d}" for i in range(9)]
    # the JSON file itself, at another resolution
    cap2 = load_capture(YELLOW_BOX / "optim_latent_256.json", 64)
    assert cap2.images.shape == (9, 3, 64, 64)
    np.testing.assert_allclose(cap2.camera_pos, cam)
    # area downsampling: the mean colour is kept
    np.testing.assert_allclose(cap2.images.mean((2, 3)), cap.images.mean((2, 3)), atol=2e-3)


def test_txt_round_trip_and_selection(tmp_path, rng):
    imgs = rng.uniform(0, 1, (3, 3, 16, 16)).astype(np.float32)
    cam = np.array([[0, 0, 16], [1, 2, 17], [-1, 0.5, 15]], float)
    cap = Capture(imgs, cam, cam + 0.1, [1000, 1100, 1200], 7.5)
    save_capture(tmp_path / "c", cap, bits=16)
    got = load_capture(tmp_path / "c", None)
    np.testing.assert_allclose(got.images, imgs, atol=1 / 65535)
    np.testing.assert_array_equal(got.camera_pos, cam)     # repr() keeps every digit
    np.testing.assert_array_equal(got.light_pos, cam + 0.1)
    np.testing.assert_array_equal(got.light_power, [1000, 1100, 1200])
    assert got.image_size == 7.5
    sub = got.select([2, 0])
    assert sub.names == ["02", "00"] and sub.num_views == 2
    np.testing.assert_array_equal(sub.camera_pos, cam[[2, 0]])
    with pytest.raises(CaptureError, match=r"\[5\] out of range 0-2"):
        got.select([0, 5])


def test_older_json_format(tmp_path, rng):
    ref = tmp_path / "images" / "reference" / "64"
    ref.mkdir(parents=True)
    for i in range(2):
        write_image(ref / f"{i:02d}.png", rng.uniform(0, 1, (3, 64, 64)))
    (tmp_path / "parameters.json").write_text(json.dumps({
        "image_size": 6.848, "camera_pos": [[0, 0, 16], [3, 3, 16]],
        "light_pos": [[0, 0, 16], [3, 3, 16]], "light_pow": [1500, 1500, 1500]}))
    cap = load_capture(tmp_path, 32)
    assert cap.images.shape == (2, 3, 32, 32) and cap.image_size == 6.848


def make_txt_capture(folder, rng, n=3, size=16):
    for i in range(n):
        write_image(folder / f"{i:02d}.png", rng.uniform(0, 1, (3, size, size)))
    rows = "".join(f"{i},0,16\n" for i in range(n))
    (folder / "camera_pos.txt").write_text(rows)
    (folder / "light_pos.txt").write_text(rows)
    (folder / "light_power.txt").write_text("1500,1500,1500\n")
    (folder / "image_size.txt").write_text("6.848\n")


@pytest.mark.parametrize("damage,message", [
    (lambda d: (d / "camera_pos.txt").write_text("0,0,16\n1,0,16\n"), "2 rows but there are 3"),
    (lambda d: (d / "image_size.txt").unlink(), "image_size.txt: file not found"),
    (lambda d: (d / "light_pos.txt").write_text("0,0,16\n1,0,-2\n2,0,16\n"),
     r"rows \[1\] are not above the material plane"),
    (lambda d: (d / "camera_pos.txt").write_text("0,0,16\n1,nan,16\n2,0,16\n"), "NaN"),
    (lambda d: (d / "01.png").write_bytes(b"garbage"), "01.png: not a readable image"),
    (lambda d: write_image(d / "02.png", np.zeros((3, 8, 8))), "02.png: size 8x8 differs"),
    (lambda d: (d / "camera_pos.txt").write_text("0,0\n1,0\n2,0\n"), "line 1 has 2 values"),
])
def test_bad_txt_captures(tmp_path, rng, damage, message):
    make_txt_capture(tmp_path, rng)
    damage(tmp_path)
    with pytest.raises(CaptureError, match=message):
        load_capture(tmp_path, 16)


@needs_shared(YELLOW_BOX)
def test_bad_json_captures(tmp_path):
    shutil.copytree(YELLOW_BOX, tmp_path / "yb", ignore=shutil.ignore_patterns("0[2-8].png"))
    with pytest.raises(CaptureError, match="image 02.png not found"):
        load_capture(tmp_path / "yb" / "optim.json", 16)
    bad = tmp_path / "nan.json"
    bad.write_text('{"im_size": NaN, "camera_pos": [[0,0,16]], "target_dir": "."}')
    with pytest.raises(CaptureError, match="nan.json: not valid JSON.*NaN"):
        load_capture(bad, 16)
    with pytest.raises(CaptureError, match="capture folder not found"):
        load_capture(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CaptureError, match="not a capture folder"):
        load_capture(tmp_path / "empty")


def test_grid_views():
    g = grid_views(16, 3)
    assert g.shape == (9, 3)
    np.testing.assert_array_equal(g[0], [-3, 3, 16])     # top-left first (raster order)
    np.testing.assert_array_equal(g[4], [0, 0, 16])
    np.testing.assert_array_equal(g[8], [3, -3, 16])


def test_views_are_in_numeric_order(tmp_path, rng):
    imgs = rng.uniform(0, 1, (11, 3, 8, 8)).astype(np.float32)
    cam = np.stack([np.arange(11.0), np.zeros(11), np.full(11, 16.0)], 1)
    save_capture(tmp_path / "c", Capture(imgs, cam, cam, 1500, 5.0))
    got = load_capture(tmp_path / "c", None)
    assert got.names == [f"{i:02d}" for i in range(11)]
    np.testing.assert_allclose(got.images[10], imgs[10], atol=1 / 255)
    write_image(tmp_path / "c" / "3.png", imgs[0])       # 3.png beside 03.png
    with pytest.raises(CaptureError, match="same view number"):
        load_capture(tmp_path / "c", None)


@needs_shared(YELLOW_BOX)
@pytest.mark.parametrize("patch,message", [
    ({"idx": 5}, "idx must be a list"),
    ({"idx": [0, 12]}, "idx 12 has no camera_pos row"),
    ({"target_dir": 3}, "target_dir must be a folder name"),
])
def test_bad_json_fields(tmp_path, patch, message):
    d = json.loads((YELLOW_BOX / "optim.json").read_text())
    d.update(patch)
    d["target_dir"] = d["target_dir"] if "target_dir" not in patch else patch["target_dir"]
    if isinstance(d["target_dir"], str):
        d["target_dir"] = str(YELLOW_BOX / d["target_dir"])
    p = tmp_path / "c.json"
    p.write_text(json.dumps(d))
    with pytest.raises(CaptureError, match=message):
        load_capture(p, 16)
