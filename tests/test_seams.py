"""The seam measure and the tileable blend (mgan_runtime.seams, mgan-render tile).

The vendored CC0 materials are tileable as published (at their stored 128 px: an upsampling
that does not wrap would itself make a seam): rolled by half their size the border lies inside
and the new wrap is one of their interior lines, so they must score about 1; a crop that does
not fall on their period must score well above. The blend must bring such crops to at most
1.2 on every map and leave the inside nearly as it was.
"""

import csv
import json

import numpy as np
import pytest

from mgan_runtime import seams
from mgan_runtime.cli import main
from mgan_runtime.errors import MganError
from mgan_runtime.fileio import read_image
from mgan_runtime.mapio import load_maps
from mgan_runtime.maps import MAP_NAMES, encode

from helpers import MATERIALS, SHARED_MATERIALS, needs_shared

MAPS = ("albedo", "normal", "roughness", "specular")
# stochastic materials (no grid structure), by the kind the CC0 libraries give them
STOCHASTIC = ("stone", "rock", "ice", "glass", "metal", "onyx", "marble")


def _materials(root):
    with open(root / "index.csv", newline="") as f:
        return [(r["source"], r["material"], (r.get("kind") or "") + " " + r["material"])
                for r in csv.DictReader(f)]


VENDORED = _materials(MATERIALS)


def _scores(maps):
    s = seams.seam_scores(maps)
    return {n: s[n]["score"] for n in MAPS if s[n]["score"] is not None}


def _crop(maps, frac=0.78, at=(0.07, 0.11)):
    """A crop off the material's period: ``frac`` of the side from an off-grid corner."""
    h, w = maps.shape[1:]
    y, x = int(at[0] * h), int(at[1] * w)
    n = int(frac * min(h, w))
    return maps[:, y:y + n, x:x + n]


CORNERS = ((0.07, 0.11), (0.13, 0.05), (0.20, 0.17), (0.03, 0.19))   # as bench/seams.py


def _is_stochastic(kind):
    kind = kind.lower()
    structured = ("plate", "grid", "mesh", "pierced", "chainmail", "perforated", "hexagon",
                  "wall", "path", "brushed")
    return any(k in kind for k in STOCHASTIC) and not any(k in kind for k in structured)


def test_steps_on_known_images():
    # a periodic sinusoid: the wrap is like any interior line
    x = np.arange(64)
    wave = np.sin(2 * np.pi * 3 * x / 64)[None, None, :] * np.ones((1, 64, 1))
    s = seams.seam_score(wave)
    assert s["x"] == pytest.approx(1.0, abs=0.02) and s["y"] is None     # constant down
    # a ramp: every interior step 1/63, the wrap steps back by 1
    ramp = (x / 63.0)[None, None, :] * np.ones((1, 8, 1))
    interior, wrap = seams.line_steps(ramp, -1)
    np.testing.assert_allclose(interior, 1 / 63)
    assert wrap == pytest.approx(1.0)
    assert seams.seam_score(ramp)["score"] == pytest.approx(63.0)


def test_constant_maps_have_no_score():
    maps = encode(np.full((3, 16, 16), 0.3), np.tile([0.0, 0.0, 1.0], (16, 16, 1)).transpose(2, 0, 1),
                  np.full((1, 16, 16), 0.5), np.full((3, 16, 16), 0.04))
    s = seams.seam_scores(maps)
    assert all(s[n]["score"] is None for n in MAPS)
    assert s["max"] is None and s["tileable"] is None


def test_bad_inputs_are_clear():
    with pytest.raises(ValueError, match="at least 3x3"):
        seams.seam_score(np.zeros((1, 2, 5)))
    with pytest.raises(MganError, match="9, H, W"):
        seams.seam_scores(np.zeros((4, 8, 8), np.float32))
    with pytest.raises(MganError, match="one material"):
        seams.seam_scores(np.zeros((2, 9, 8, 8), np.float32))
    with pytest.raises(ValueError, match="at least 8x8"):
        seams.make_tileable(np.zeros((9, 6, 6), np.float32))


@pytest.mark.parametrize("source, name, kind", VENDORED, ids=[m[1] for m in VENDORED])
def test_rolled_by_half_scores_about_one(source, name, kind):
    maps = load_maps(MATERIALS / source / name)
    h, w = maps.shape[1:]
    rolled = np.roll(maps, (h // 2, w // 2), axis=(1, 2))
    scores = _scores(rolled)
    assert scores and max(scores.values()) <= 1.2, scores


def test_off_grid_crops_of_stochastic_materials_score_high():
    """The vendored stochastic materials (the metals; no stone, ice or glass is vendored) cut
    at four off-grid corners. Measured (bench/seams.py --index tests/data/materials
    --resolution 0): Metal055A 3.86-5.49, Metal012 3.34-8.14; rusty_metal_04, whose rust
    lies in patches on plain paint, 3.57 and 3.70 at two corners but 1.48 and 1.42 at the
    other two at its vendored 128 px (2.18-5.34 at 256 px, below)."""
    found = {}
    for source, name, kind in VENDORED:
        if _is_stochastic(kind):
            maps = load_maps(MATERIALS / source / name)
            found[name] = [max(_scores(_crop(maps, at=at)).values()) for at in CORNERS]
    assert sorted(found) == ["Metal012", "Metal055A", "rusty_metal_04"], found
    assert all(v >= 2.5 for v in found["Metal055A"] + found["Metal012"]), found
    assert sum(v >= 2.5 for v in found["rusty_metal_04"]) >= 2, found


@needs_shared(SHARED_MATERIALS)
def test_shared_materials_rolled_and_cropped():
    """The 70 shared CC0 materials at 256 px. Rolled by half, every one scores at most 1.2
    but Terracotta_Tiles_006 (1.21: its strongest grout edge then lies on the wrap); crops of
    the stochastic ones (stone, rock, ice, glass, metal, onyx, marble; 19 materials, 76
    crops) scored at least 2.5 in 63 of 76 and at least 2.0 in all (bench/seams.py)."""
    rolled, crops = {}, []
    for source, name, kind in _materials(SHARED_MATERIALS):
        maps = load_maps(SHARED_MATERIALS / source / name, 256)   # area shrink: still tiles
        rolled[name] = max(_scores(np.roll(maps, (128, 128), axis=(1, 2))).values(), default=0)
        if _is_stochastic(kind):
            crops += [max(_scores(_crop(maps, at=at)).values()) for at in CORNERS]
    over = {k: v for k, v in rolled.items() if v > 1.2}
    assert set(over) <= {"Terracotta_Tiles_006"} and all(v <= 1.25 for v in over.values()), over
    assert len(crops) >= 60, len(crops)
    assert min(crops) >= 2.0, sorted(crops)[:5]
    assert sum(c >= 2.5 for c in crops) >= 0.8 * len(crops), sorted(crops)[:16]


@pytest.mark.parametrize("source, name, kind", VENDORED, ids=[m[1] for m in VENDORED])
def test_make_tileable_fixes_crops_and_keeps_the_inside(source, name, kind):
    crop = _crop(load_maps(MATERIALS / source / name))
    out = seams.make_tileable(crop)
    assert out.shape == crop.shape and out.dtype == np.float32
    assert np.all(np.abs(out) <= 1)
    assert np.all(out[3] ** 2 + out[4] ** 2 < 1)                  # the normal stays a normal
    after = _scores(out)
    assert after and max(after.values()) <= 1.2, after
    change = np.abs(out.astype(np.float64) - crop)
    m = crop.shape[-1] // 8
    inside = np.sqrt(np.mean(change[:, m:-m, m:-m] ** 2))
    assert inside <= 0.05, inside
    # the means are kept (the blend only redistributes)
    np.testing.assert_allclose(out.mean(axis=(1, 2)), crop.mean(axis=(1, 2)), atol=0.01)


def test_close_seams_takes_the_least_change():
    maps = load_maps(MATERIALS / "ambientcg" / "Metal055A")
    same, band = seams.close_seams(maps)[:2]
    assert band == 0 and same is not None
    np.testing.assert_array_equal(same, maps)                 # tiles already: untouched
    broken = maps.copy()
    broken[:, :, -3:] += 0.15 * np.linspace(0, 1, 3)           # the last columns drift away
    broken = np.clip(broken, -1, 1)
    assert max(_scores(broken).values()) > 1.2
    fixed, band, before, after = seams.close_seams(broken)[:4]
    assert before == max(_scores(broken).values()) and after == max(_scores(fixed).values())
    assert 2 <= band <= 8 and max(_scores(fixed).values()) <= 1.2
    inside = np.abs(fixed - broken)[:, band:-band, band:-band]
    assert inside.max() == 0                                   # only the band moved
    raw = broken.copy()                    # a generator's raw output: out of range inside
    raw[3:5, 100:110, 100:110] = 0.9       # normal x, y outside the unit disc
    raw[0, 50, 50] = 1.3
    closed = seams.close_seams(raw)
    assert closed.band == band
    np.testing.assert_array_equal(closed.maps[:, band:-band, band:-band],
                                  raw[:, band:-band, band:-band].astype(np.float32))
    edges = np.concatenate([closed.maps[:, :band].ravel(), closed.maps[:, -band:].ravel()])
    assert np.abs(edges).max() <= 1                            # the band is brought in range


def test_a_step_moved_beside_the_wrap_is_still_a_seam():
    """Border rows and columns pulled toward each other (what a penalty on the wrap's steps
    alone does to a crop) make the wrap smooth and put its step one line in: the seam score
    passes it, the zone score does not, and close_seams does not return it as tiling. The
    crop itself, closed by a ramp, passes both (Metal012, a crop off its period: seam 3.3,
    zone 3.3; pulled 0.0 and 1.9; the crop ramped over 2 lines 0.82 and 1.09)."""
    crop = _crop(load_maps(MATERIALS / "ambientcg" / "Metal012")).astype(np.float64)
    assert max(_scores(crop).values()) > 2.5 and seams.max_zone_score(crop) > 2.5
    pulled = crop.copy()
    for axis in (-1, -2):
        x = np.moveaxis(pulled, axis, -1)
        mean = 0.5 * (x[..., 0] + x[..., -1])
        x[..., 0], x[..., -1] = mean, mean
    assert max(_scores(pulled).values()) <= 1.2                # the wrap alone looks closed
    assert seams.max_zone_score(pulled) > 1.5                  # the lines beside it do not
    assert seams.close_seams(pulled).band >= 2
    closed = seams.close_seams(crop)
    assert closed.band >= 2 and closed.score_after <= 1.2 and closed.zone_after <= 1.2
    for band in range(2, closed.band):                       # the smallest band that does
        x = crop.copy()
        for axis in (-1, -2):
            seams.close_wrap(x, axis, band)
        assert max(_scores(x).values()) > 1.2 or seams.max_zone_score(x) > 1.2
    with pytest.raises(ValueError, match="zone_score"):
        seams.zone_score(np.zeros((3, 6, 6)))


def test_make_tileable_barely_moves_tileable_maps():
    maps = load_maps(MATERIALS / "ambientcg" / "Metal055A")
    out = seams.make_tileable(maps)
    assert np.sqrt(np.mean((out - maps) ** 2)) < 0.01


def test_gradient_blend_is_the_least_squares_solution():
    """Independent check in float64: the blend equals the dense least-squares solution of its
    difference equations (a small random image, every channel alike)."""
    rng = np.random.default_rng(0)
    h, w = 6, 7
    img = rng.uniform(-0.4, 0.4, (9, h, w))
    img[3:5] *= 0.5
    out = seams.gradient_blend(img)
    n = h * w
    rows, rhs = [], []
    idx = np.arange(n).reshape(h, w)
    x = img[0]
    for i in range(h):
        for j in range(w):
            for di, dj in ((0, 1), (1, 0)):
                a, b = idx[i, j], idx[(i + di) % h, (j + dj) % w]
                row = np.zeros(n)
                row[a], row[b] = -1, 1
                if dj and j == w - 1:
                    target = 0.5 * ((x[i, 1] - x[i, 0]) + (x[i, w - 1] - x[i, w - 2]))
                elif di and i == h - 1:
                    target = 0.5 * ((x[1, j] - x[0, j]) + (x[h - 1, j] - x[h - 2, j]))
                else:
                    target = x[(i + di) % h, (j + dj) % w] - x[i, j]
                rows.append(row)
                rhs.append(target)
    rows.append(np.ones(n) / n)
    rhs.append(x.mean())
    sol = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0].reshape(h, w)
    np.testing.assert_allclose(out[0], sol, atol=1e-10)


def test_close_wrap_leaves_the_slope_beside_it():
    rng = np.random.default_rng(1)
    img = rng.uniform(-0.5, 0.5, (2, 16, 32))
    before = img.copy()
    seams.close_wrap(img, -1, 4)
    target = 0.5 * ((img[..., 1] - img[..., 0]) + (img[..., -1] - img[..., -2]))
    left = np.abs((img[..., 0] - img[..., -1]) - target)
    was = np.abs((before[..., 0] - before[..., -1]) - 0.5 * (
        (before[..., 1] - before[..., 0]) + (before[..., -1] - before[..., -2])))
    assert np.all(left <= 0.2 * was + 1e-12)                 # at most 1/8 of it is left
    np.testing.assert_array_equal(img[..., 4:-4], before[..., 4:-4])   # only the band moves


def test_tile_command_writes_maps_preview_and_measure(tmp_path, capsys):
    src = tmp_path / "crop"
    from mgan_runtime.mapio import save_maps
    crop = _crop(load_maps(MATERIALS / "ambientcg" / "Metal055A"))
    save_maps(src, crop, bits=16)
    out = tmp_path / "tiled"
    assert main(["tile", str(src), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "seam score" in printed and "->" in printed
    report = json.loads((out / "seams.json").read_text())
    assert report["before"]["max"] >= 2.5 and report["after"]["max"] <= 1.2
    assert report["after"]["tileable"] is True and report["before"]["tileable"] is False
    assert set(MAP_NAMES) <= set(report["after"])
    assert report["change_rmse"]["inside"] < 0.05
    tiled = load_maps(out / "maps")
    assert tiled.shape == crop.shape
    assert max(_scores(tiled).values()) <= 1.2            # still tiles once written at 16 bits
    preview = read_image(out / "tiled.png")
    assert preview.shape[1] > 2 * crop.shape[1] and preview.shape[2] > 4 * crop.shape[2]
    # again without --force: refused in one line; with it: replaced
    assert main(["tile", str(src), "--out", str(out), "-q"]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["tile", str(src), "--out", str(out), "--force", "-q"]) == 0


def test_gltf_says_whether_the_maps_tile(tmp_path):
    from mgan_runtime.gltf import write_gltf
    crop = _crop(load_maps(MATERIALS / "ambientcg" / "Metal055A"))
    for maps, name, tiles in ((crop, "crop", False), (seams.make_tileable(crop), "tiled", True)):
        doc = json.loads(write_gltf(tmp_path / name, maps, 8.0).read_text())
        extras = doc["materials"][0]["extras"]
        assert extras["tileable"] is tiles and extras["seam_score"] > 0
        assert doc["samplers"][0]["wrapS"] == doc["samplers"][0]["wrapT"] == 10497   # REPEAT


def test_tile_command_bad_input(tmp_path, capsys):
    assert main(["tile", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mgan-render tile: error:")
