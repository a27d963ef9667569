"""The HTML viewer (mgan_runtime.viewer) and the labelled summary (mgan_runtime.figures).

The page is checked as a file (self-contained, what it shows) and in a real browser: headless
Chromium loads it from file://, the URL hook puts the flash at a capture view, and the canvas
must match render_flash there within gamma RMSE 0.01, with no network request (DevTools
events and Chromium's net log) and no console error. Without Chromium these tests skip with
one line, unless MGAN_REQUIRE_BROWSER=1 (set by .ci/run), where they fail.
"""

import base64
import json
import os
import re
import shutil
import zlib

import cv2
import numpy as np
import pytest

from mgan_runtime.capture import Capture
from mgan_runtime.cli import main
from mgan_runtime.figures import fit_summary, linear_ticks, log_ticks, loss_plot, tag, tick_label
from mgan_runtime.mapio import maps_to_images
from mgan_runtime.maps import FULL_RANGE, PAPER_CLAMPS, clamp
from mgan_runtime.render import render_flash
from mgan_runtime.viewer import encode_maps, maps_as_textures, views_from_capture, write_viewer

from browser import Browser, find_chromium, net_log_page_requests, offsite_requests
from helpers import REPO, random_maps

SIZE = 64               # a tiny material: 64 x 64 px, one canvas pixel per map pixel
IMAGE_SIZE = 8.0        # cm
POWER = np.array([1500.0, 1400.0, 1600.0])
CAM = np.array([[0.0, 0.0, 14.0], [-2.5, 1.5, 12.0], [2.0, -2.0, 16.0], [1.0, 2.0, 13.0]])
LIGHT = CAM.copy()
LIGHT[3] = [2.5, 3.0, 12.5]                      # view 3: light beside the camera


def tiny_material(rng):
    m = random_maps(rng, 1, SIZE)[0]
    m[5] = rng.uniform(-0.6, 0.8, (SIZE, SIZE))    # glossy to rough
    # grazing normals (x^2 + y^2 >= 1, where z comes from the 1e-6 clamp) in the top rows
    k = SIZE // 4
    angle = rng.uniform(0, 2 * np.pi, (k, SIZE))
    radius = rng.uniform(1.0, 1.4, (k, SIZE))
    m[3, :k], m[4, :k] = np.clip(radius * np.cos(angle), -1, 1), np.clip(radius * np.sin(angle), -1, 1)
    return m


def reference(maps, cam, light):
    """render_flash of the maps as given (the page applies no preset clamp)."""
    return render_flash(maps, np.asarray([cam]), np.asarray([light]), POWER, IMAGE_SIZE,
                        clamps=FULL_RANGE)[0]


def gamma_rmse(a, b):
    return float(np.sqrt(np.mean((np.asarray(a, np.float64) - b) ** 2)))


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    rng = np.random.default_rng(13)
    maps = tiny_material(rng)
    renders = render_flash(maps, CAM, LIGHT, POWER, IMAGE_SIZE, clamps=FULL_RANGE)
    photos = np.clip(renders + rng.normal(0, 0.02, renders.shape), 0, 1).astype(np.float32)
    cap = Capture(photos, CAM, LIGHT, POWER, IMAGE_SIZE, source="synthetic")
    views = views_from_capture(cap, renders, fit_idx=[0, 1, 3], hold_idx=[2])
    report = {"name": "tiny", "settings": {"iters": 25, "clamps": "paper"},
              "model": {"path": "models/default/model.pt", "sha256": "ab" * 32},
              "loss": {"pixel": list(np.geomspace(0.05, 0.004, 40)), "total": []}}
    folder = tmp_path_factory.mktemp("viewer")
    path = write_viewer(folder, maps, image_size=IMAGE_SIZE, light_power=POWER, views=views,
                        title="tiny <material>", source="synthetic", report=report)
    return {"path": path, "maps": maps, "renders": renders, "photos": photos}


# -- the file ------------------------------------------------------------------------------


def test_page_is_one_self_contained_file(page):
    path = page["path"]
    assert path.name == "index.html" and sorted(p.name for p in path.parent.iterdir()) == \
        ["index.html"]
    text = path.read_text()
    urls = set(re.findall(r"(?:https?|wss?|ftp)://[^\s\"'<>)]+", text))
    assert urls <= {"http://www.w3.org/2000/svg"}, urls          # the SVG namespace only
    assert not re.search(r"""(?:src|href)=["']?(?!data:|#)[^"'\s>]""", text)
    assert not re.search(r"\b(?:fetch|XMLHttpRequest|import)\s*\(", text)
    assert "tiny &lt;material&gt;" in text                        # escaped


def test_page_shows_maps_views_metrics_loss_and_settings(page):
    text = page["path"].read_text()
    for name, space in (("diffuse albedo", "gamma 2.2"), ("normal", "(n + 1) / 2"),
                        ("roughness", "GGX alpha"), ("specular albedo (F0)", "F0^(1/2.2)")):
        assert f"<strong>{name}</strong>" in text and space in text
    assert text.count('<span class="tag-held">HELD OUT</span>') == 1
    assert text.count('alt="photo ') == 4 and text.count('alt="render ') == 4
    rmse = gamma_rmse(page["photos"][2], page["renders"][2])
    assert f"RMSE {rmse:.4f}" in text
    assert "<svg" in text and "iteration" in text and ">0.01<" in text   # ticks on the axis
    assert "models/default/model.pt" in text and "iters" in text
    data = json.loads(re.search(r'id="mgan-data">(.*?)</script>', text, re.S).group(1))
    assert data["width"] == data["height"] == SIZE and data["image_size"] == IMAGE_SIZE
    assert [v["role"] for v in data["views"]] == ["fitted", "fitted", "held out", "fitted"]
    np.testing.assert_allclose([v["light"] for v in data["views"]], LIGHT)


def test_map_encoding_round_trip(page, rng):
    text = page["path"].read_text()
    b64 = re.search(r'id="mgan-maps">(.*?)</script>', text, re.S).group(1)
    raw = zlib.decompress(base64.b64decode(b64))
    n = len(raw) // 2
    u16 = np.frombuffer(raw[:n], np.uint8).astype(np.uint16) | \
        (np.frombuffer(raw[n:], np.uint8).astype(np.uint16) << 8)
    planes = u16.reshape(3, SIZE, SIZE, 3).astype(np.float64) / 65535 * 2 - 1
    decoded = np.transpose(planes, (0, 3, 1, 2)).reshape(9, SIZE, SIZE)
    np.testing.assert_allclose(decoded, page["maps"], atol=1.6e-5)
    np.testing.assert_allclose(maps_as_textures(page["maps"]), decoded, atol=1e-6)
    m = random_maps(rng, 1, 16)
    m[0, 5, 0, 0] = 3.0                                   # outside [-1, 1]: clipped
    _, info = encode_maps(m)
    assert info["compression"] == "deflate" and maps_as_textures(m)[5, 0, 0] == 1.0


def test_clamps_are_applied_once_before_embedding(tmp_path, rng):
    m = random_maps(rng, 1, 16)[0]
    m[5] = -0.9
    write_viewer(tmp_path / "a.html", m, image_size=5.0, clamps=PAPER_CLAMPS)
    write_viewer(tmp_path / "b.html", clamp(m, PAPER_CLAMPS), image_size=5.0)
    maps_a = re.search(r'id="mgan-maps">(.*?)<', (tmp_path / "a.html").read_text()).group(1)
    maps_b = re.search(r'id="mgan-maps">(.*?)<', (tmp_path / "b.html").read_text()).group(1)
    assert maps_a == maps_b


# -- the browser ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def chromium():
    exe = find_chromium()
    if exe is None:
        if os.environ.get("MGAN_REQUIRE_BROWSER") == "1":
            pytest.fail("Chromium is required here (MGAN_REQUIRE_BROWSER=1) but not found")
        pytest.skip("Chromium is not installed (apt-get install chromium; .ci/run does it)")
    return exe


def _canvas(p):
    png = p.screenshot(clip=p.rect("#live-canvas"))
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    return np.transpose(img[:, :, ::-1], (2, 0, 1)).astype(np.float64) / 255


def test_live_view_matches_render_flash_in_chromium(page, chromium, tmp_path):
    path, maps = page["path"], page["maps"]
    net_log = tmp_path / "net-log.json"
    with Browser(chromium, net_log=net_log) as b:
        p = b.open(path.as_uri() + "#view=1&zoom=1&compare=0")
        info = p.evaluate("mgan.ready", await_promise=True)
        assert info["webgl2"] is True and info["width"] == SIZE, info
        assert p.evaluate("document.documentElement.dataset.mganReady") == "webgl2"
        got = {}
        shot = _canvas(p)                           # the URL hook: capture view 1
        assert shot.shape == (3, SIZE, SIZE)
        got["view 1"] = gamma_rmse(shot, reference(maps, CAM[1], LIGHT[1]))
        p.evaluate("mgan.setView(3)")               # the JS hook; light beside the camera
        got["view 3"] = gamma_rmse(_canvas(p), reference(maps, CAM[3], LIGHT[3]))
        p.evaluate("location.hash = 'cam=1.5,-2,9&zoom=1'")
        p.evaluate("new Promise(r => setTimeout(r, 50))", await_promise=True)
        assert p.evaluate("mgan.state().light") == [1.5, -2, 9]
        got["cam=1.5,-2,9"] = gamma_rmse(_canvas(p), reference(maps, [1.5, -2, 9],
                                                               [1.5, -2, 9]))
        p.evaluate("mgan.setView('02')")            # by name; the photo half-way over it
        p.evaluate("mgan.set({compare: 0.5})")
        assert p.evaluate("!document.getElementById('live-photo').hidden")
        assert p.evaluate("document.querySelector('[data-view=\"2\"]').classList"
                          ".contains('active')")
        # a click (pointer events) at 3/4 of the width, 1/4 of the height: flash at (2, 2) cm
        box = p.evaluate("(() => { const r = document.getElementById('live-canvas')"
                         ".getBoundingClientRect(); return [r.left, r.top, r.width]; })()")
        x, y = box[0] + 0.75 * box[2], box[1] + 0.25 * box[2]
        for kind in ("mousePressed", "mouseReleased"):
            p.send("Input.dispatchMouseEvent", {"type": kind, "x": x, "y": y, "button": "left",
                                                "clickCount": 1})
        flash = p.evaluate("mgan.state().light")
        np.testing.assert_allclose(flash, [2.0, 2.0, CAM[2][2]], atol=1e-6)
        assert p.evaluate("document.getElementById('live-photo').hidden")  # not a capture view
        p.evaluate("(() => { const e = document.getElementById('ctl-exposure'); e.value = '1';"
                   " e.dispatchEvent(new Event('input')); })()")
        assert p.evaluate("mgan.state().ev") == 1
        got["dragged, +1 EV"] = gamma_rmse(_canvas(p), render_flash(
            maps, np.asarray([flash]), np.asarray([flash]), 2 * POWER, IMAGE_SIZE,
            clamps=FULL_RANGE)[0])
        requests, errors = p.requests, p.console_errors
    for where, err in got.items():
        assert err <= 0.01, f"{where}: gamma RMSE {err:.5f} between the canvas and render_flash"
        # measured: 0.001, the 8-bit rounding of the screenshot; a formula slip shows above
        assert err <= 0.003, f"{where}: gamma RMSE {err:.5f} (expected about 0.001)"
    assert offsite_requests(requests, path.parent) == [], requests
    assert net_log_page_requests(net_log) == []
    assert errors == []


def test_tiled_view_matches_render_flash_of_the_repeated_maps(page, chromium):
    """tile=3: the canvas is the material repeated 3x3 (centred) under the same flash, equal
    to render_flash of the 3x3 tiled maps over 3 times the width; the photo is hidden."""
    maps = page["maps"]
    tiled = np.tile(maps, (1, 3, 3))
    with Browser(chromium) as b:
        p = b.open(page["path"].as_uri() + "#view=1&zoom=1&tile=3")
        assert p.evaluate("mgan.ready", await_promise=True)["webgl2"] is True
        assert p.evaluate("mgan.state().tile") == 3
        assert p.evaluate("document.getElementById('ctl-tile').checked")
        assert p.evaluate("document.getElementById('live-photo').hidden")
        shot = _canvas(p)
        assert shot.shape == (3, 3 * SIZE, 3 * SIZE)
        ref = render_flash(tiled, CAM[1:2], LIGHT[1:2], POWER, 3 * IMAGE_SIZE,
                           clamps=FULL_RANGE)[0]
        err = {"view 1": gamma_rmse(shot, ref)}
        # the centre repeat is the untiled render at the same flash
        centre = shot[:, SIZE:2 * SIZE, SIZE:2 * SIZE]
        err["centre"] = gamma_rmse(centre, reference(maps, CAM[1], LIGHT[1]))
        # a click at 5/6 of the width and 1/6 of the height: the flash over the top-right
        # repeat's centre, (S, S) cm
        box = p.evaluate("(() => { const r = document.getElementById('live-canvas')"
                         ".getBoundingClientRect(); return [r.left, r.top, r.width]; })()")
        x, y = box[0] + box[2] * 5 / 6, box[1] + box[2] / 6
        for kind in ("mousePressed", "mouseReleased"):
            p.send("Input.dispatchMouseEvent", {"type": kind, "x": x, "y": y, "button": "left",
                                                "clickCount": 1})
        flash = p.evaluate("mgan.state().light")
        np.testing.assert_allclose(flash[:2], [IMAGE_SIZE, IMAGE_SIZE], atol=0.2)
        err["clicked"] = gamma_rmse(_canvas(p), render_flash(
            tiled, np.asarray([flash]), np.asarray([flash]), POWER, 3 * IMAGE_SIZE,
            clamps=FULL_RANGE)[0])
        # the switch turns it off again: the maps' own size
        p.evaluate("(() => { const e = document.getElementById('ctl-tile'); e.checked = false;"
                   " e.dispatchEvent(new Event('change')); })()")
        assert p.evaluate("mgan.state().tile") == 1
        assert _canvas(p).shape == (3, SIZE, SIZE)
        p.evaluate("mgan.set({tile: 2})")                     # not 1 or 3: ignored, warned
        assert p.evaluate("mgan.state().tile") == 1
        errors = p.console_errors
    for where, e in err.items():
        assert e <= 0.003, f"{where}: gamma RMSE {e:.5f} between the tiled canvas and render_flash"
    assert errors == []


def test_bad_url_parameters_are_ignored_not_fatal(page, chromium):
    with Browser(chromium) as b:
        p = b.open(page["path"].as_uri() + "#view=99&exposure=abc&mode=sepia&zoom=1")
        info = p.evaluate("mgan.ready", await_promise=True)
        assert info["webgl2"] is True, info                  # the live view still runs
        state = p.evaluate("mgan.state()")
        assert state["ev"] == 0 and state["mode"] == "full" and state["view"] == 0
        p.evaluate("mgan.set({ev: '1'})")
        assert p.evaluate("mgan.state().ev") == 1
        p.evaluate("location.hash = 'view=77'")
        p.evaluate("new Promise(r => setTimeout(r, 50))", await_promise=True)
        assert p.evaluate("mgan.state().view") == 0
        errors = p.console_errors
    assert errors == []


def test_without_webgl2_a_message_and_the_static_part(page, chromium):
    with Browser(chromium, extra_flags=["--disable-webgl", "--disable-3d-apis"]) as b:
        p = b.open(page["path"].as_uri())
        info = p.evaluate("mgan.ready", await_promise=True)
        assert info == {"webgl2": False, "reason": "no WebGL2 context"}
        msg = p.evaluate("(() => { const m = document.getElementById('live-message');"
                         " return m.hidden ? null : m.textContent; })()")
        assert msg and "WebGL2" in msg
        assert p.evaluate("document.getElementById('live-controls').hidden")
        images = p.evaluate("Array.from(document.images).filter(i => i.id !== 'live-photo')"
                            ".map(i => i.complete && i.naturalWidth)")
        assert len(images) == 4 + 8 and all(w == SIZE for w in images)   # maps, photos, renders
        assert p.evaluate("document.querySelectorAll('#loss svg polyline').length") == 1
        errors = p.console_errors
    assert errors == []


# -- summary.png ----------------------------------------------------------------------------


def test_ticks():
    assert linear_ticks(0, 2000, 4) == [0, 500, 1000, 1500, 2000]
    assert log_ticks(1e-4, 0.2) == [1e-4, 1e-3, 1e-2, 0.1]
    assert len(log_ticks(0.011, 0.013)) >= 2 and all(0.011 <= t <= 0.013
                                                      for t in log_ticks(0.011, 0.013))
    assert [tick_label(v) for v in (0, 0.02, 1e-5, 250, 2000)] == ["0", "0.02", "1e-5", "250",
                                                                    "2k"]


def test_summary_is_labelled(rng):
    maps = random_maps(rng, 1, 32)[0]
    r = render_flash(maps, CAM, LIGHT, POWER, IMAGE_SIZE)
    img = fit_summary(maps_to_images(maps), r, r, [False, False, True, False],
                      [0.1, 0.05, None, 0.02], names=["a", "b", "c", "d"])
    assert img.dtype == np.float32 and img.shape[0] == 3
    assert img.shape[2] > 5 * 32 and img.shape[1] > 3 * 32     # label column, caption lines
    plain = fit_summary(maps_to_images(maps), r, r, [False] * 4, [0.1, 0.05, None, 0.02],
                        names=["a", "b", "c", "d"])
    assert plain.shape == img.shape
    assert not np.array_equal(img, plain)                      # the held-out tag is drawn
    tagged = tag(r[2], "held out")
    assert np.abs(tagged - r[2]).max() > 0.3                   # text box and frame
    inside = np.abs(tagged - r[2])[:, 16:-4, 4:-4]           # below the tag, inside the frame
    assert inside.max() <= 0.5 / 255 + 1e-6                   # only the 8-bit rounding
    curve = loss_plot([1.0, 0.5, 0.1], (128, 128))
    assert curve.shape == (3, 128, 128) and curve.min() < 0.5


# -- mgan-render --html ----------------------------------------------------------------------


def test_mgan_render_html(tmp_path, capsys):
    example = REPO / "examples" / "metalplates006"
    assert main([str(example / "maps"), "--capture", str(example), "--resolution", "64",
                 "--html", str(tmp_path / "page"), "-q"]) == 0
    text = (tmp_path / "page" / "index.html").read_text()
    assert text.count('alt="photo ') == 9 and "RMSE 0.0" in text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["page"]     # only the page
    assert main([str(example / "maps"), "--views", "grid3x3", "--resolution", "32",
                 "--out", str(tmp_path / "o"), "--html", str(tmp_path / "o"), "-q"]) == 0
    assert (tmp_path / "o" / "index.html").is_file() and (tmp_path / "o" / "04.png").is_file()
    # the page inside OUT is part of that output: staged with it, replaced with it on --force
    assert (tmp_path / "o" / ".mgan-output.json").is_file()
    assert main([str(example / "maps"), "--views", "grid3x3", "--resolution", "32",
                 "--out", str(tmp_path / "o"), "--html", str(tmp_path / "o"), "-q"]) == 2
    assert main([str(example / "maps"), "--views", "grid3x3", "--resolution", "32",
                 "--out", str(tmp_path / "o"), "--html", str(tmp_path / "o"), "--force",
                 "-q"]) == 0
    assert (tmp_path / "o" / "index.html").is_file()
    assert main([str(example / "maps"), "--resolution", "32", "--html",
                 str(tmp_path / "m.html")]) == 0                      # no views: maps only
    assert "viewer with 0 views" in capsys.readouterr().out
    assert main([str(example / "maps")]) == 2
    assert "--html OUT" in capsys.readouterr().err
    assert main([str(example / "maps"), "--html", str(tmp_path / "x"), "--gltf"]) == 2
    assert "--gltf needs --out" in capsys.readouterr().err


def test_html_follows_the_output_rule(tmp_path, capsys):
    """--html never replaces a file or folder it did not write, nor writes into an input, and
    a bad --html path is refused before anything (--out included) is written."""
    example = REPO / "examples" / "metalplates006"
    base = [str(example / "maps"), "--resolution", "32", "-q"]
    site = tmp_path / "site"
    site.mkdir()
    (site / "index.html").write_text("my own page")
    assert main(base + ["--html", str(site)]) == 2
    assert main(base + ["--html", str(site), "--force"]) == 2        # --force or not
    assert (site / "index.html").read_text() == "my own page"
    mine = tmp_path / "mine.html"
    mine.write_text("my notes")
    assert main(base + ["--html", str(mine)]) == 2
    assert main(base + ["--html", str(mine), "--force"]) == 2
    assert mine.read_text() == "my notes"
    page = tmp_path / "page.html"
    assert main(base + ["--html", str(page)]) == 0
    assert main(base + ["--html", str(page)]) == 2                   # its own page: --force
    assert "--force" in capsys.readouterr().err
    assert main(base + ["--html", str(page), "--force"]) == 0
    capture = tmp_path / "cap"
    shutil.copytree(example, capture)
    before = sorted(p.name for p in capture.iterdir())
    assert main(base + ["--capture", str(capture), "--html", str(capture)]) == 2
    assert sorted(p.name for p in capture.iterdir()) == before
    out = tmp_path / "o"
    assert main(base + ["--views", "grid3x3", "--out", str(out), "--html",
                        str(tmp_path / "no" / "such" / "x.html")]) == 2
    assert "--html" in capsys.readouterr().err and not out.exists()
