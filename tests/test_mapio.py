"""Map files: our folder round trip, every layout load_maps reads, bad files."""

import json
import shutil

import cv2
import numpy as np
import pytest

from mgan_runtime.errors import MapsError
from mgan_runtime.fileio import read_image, write_image
from mgan_runtime.mapio import load_maps, save_maps, tex_strip
from mgan_runtime.maps import FULL_RANGE, decode, flip_normal_y
from mgan_runtime.render import render_flash

from helpers import FORMATS, MATERIALS, needs_shared, random_maps


def test_save_load_round_trip_8_and_16_bit(tmp_path, rng):
    maps = random_maps(rng, 1, 32)[0]
    for bits, tol in ((8, 1.0 / 255 + 1e-6), (16, 1.0 / 65535 * 4 + 1e-6)):
        out = save_maps(tmp_path / f"m{bits}", maps, bits=bits)
        got = load_maps(out)
        assert got.dtype == np.float32 and got.shape == (9, 32, 32)
        np.testing.assert_allclose(got[[0, 1, 2, 5, 6, 7, 8]], maps[[0, 1, 2, 5, 6, 7, 8]],
                                   atol=2 * tol)
        # normals go through (n+1)/2 of the unit vector: compare the decoded normals
        np.testing.assert_allclose(decode(got).normal, decode(maps).normal, atol=8 * tol)
        meta = json.loads((out / "maps.json").read_text())
        assert meta["format"] == "mgan-maps" and meta["bits"] == bits
        assert set(meta["files"]) >= {"albedo.png", "normal.png", "roughness.png",
                                      "specular.png", "tex.png"}
    assert read_image(tmp_path / "m16" / "albedo.png").dtype == np.float32
    raw = cv2.imread(str(tmp_path / "m16" / "albedo.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    grey = cv2.imread(str(tmp_path / "m8" / "roughness.png"), cv2.IMREAD_UNCHANGED)
    assert grey.ndim == 2


def test_exr_output_is_linear(tmp_path, rng):
    maps = random_maps(rng, 1, 16)[0]
    out = save_maps(tmp_path / "m", maps, exr=True)
    d = decode(maps, FULL_RANGE)
    np.testing.assert_allclose(read_image(out / "albedo.exr"), d.albedo, atol=1e-6)
    np.testing.assert_allclose(read_image(out / "normal.exr"), d.normal, atol=1e-6)
    np.testing.assert_allclose(read_image(out / "roughness.exr", channels=1), d.roughness,
                               atol=1e-6)


def test_official_strip_and_grid(tmp_path, rng):
    maps = random_maps(rng, 1, 16)[0]
    strip = tex_strip(maps)
    assert strip.shape == (3, 16, 64)
    write_image(tmp_path / "tex.png", strip)
    a = load_maps(tmp_path / "tex.png")
    # the 2x2 grid [[normal, diffuse], [specular, roughness]] of the newer code
    alb, nom, rgh, spe = (strip[:, :, i * 16:(i + 1) * 16] for i in range(4))
    grid = np.concatenate([np.concatenate([nom, alb], 2), np.concatenate([spe, rgh], 2)], 1)
    write_image(tmp_path / "grid.png", grid)
    b = load_maps(tmp_path / "grid.png")
    np.testing.assert_allclose(a, b, atol=1e-6)
    np.testing.assert_allclose(a[0:3], maps[0:3], atol=1 / 255 + 1e-6)
    # a folder holding only tex.png, and a 3-tile strip (no specular: F0 = 0.04)
    (tmp_path / "only").mkdir()
    write_image(tmp_path / "only" / "tex.png", strip)
    np.testing.assert_allclose(load_maps(tmp_path / "only"), a)
    write_image(tmp_path / "tex3.png", strip[:, :, :48])
    c = load_maps(tmp_path / "tex3.png")
    np.testing.assert_allclose(decode(c).specular, 0.04, atol=2e-3)


def test_numpy_files(tmp_path, rng):
    maps = random_maps(rng, 1, 8)
    np.save(tmp_path / "m.npy", maps)
    np.savez(tmp_path / "m.npz", maps=maps[0])
    np.testing.assert_array_equal(load_maps(tmp_path / "m.npy"), maps[0])
    np.testing.assert_array_equal(load_maps(tmp_path / "m.npz"), maps[0])
    np.save(tmp_path / "bad.npy", maps[:, :7])
    with pytest.raises(MapsError, match="bad.npy"):
        load_maps(tmp_path / "bad.npy")
    np.savez(tmp_path / "two.npz", a=maps, b=maps)
    with pytest.raises(MapsError, match="'maps'"):
        load_maps(tmp_path / "two.npz")


@needs_shared(FORMATS / "deschaintre2018-single-5maps")
def test_deschaintre_tiles_match_their_own_render():
    """Tile 0 of a Deschaintre-2018 image is a flash render of the other four: our decoding
    (OpenGL normals, linear roughness) explains it better than the alternatives."""
    files = sorted((FORMATS / "deschaintre2018-single-5maps").glob("0000*.png"))[:3]
    assert files
    for f in files:
        photo = read_image(f)[:, :, :256]
        t = load_maps(f)
        assert t.shape == (9, 256, 256)

        def err(m, photo=photo):
            return min(np.sqrt(np.mean((render_flash(m, [(0, 0, 2.414)], [(0, 0, 2.414)], p,
                                                     2.0, clamps=FULL_RANGE)[0] - photo) ** 2))
                       for p in (4, 8, 16))

        flipped = flip_normal_y(t)
        gamma_rough = t.copy()
        gamma_rough[5] = read_image(f)[:, :, 768:1024].mean(0) * 2 - 1
        assert err(t) < err(flipped) and err(t) < err(gamma_rough), f.name


@pytest.mark.parametrize("folder,metallic", [
    ("ambientcg/MetalPlates006", True),       # metalness map
    ("ambientcg/Grass001", False),            # DirectX normals (index.csv)
    ("polyhaven/rusty_metal_04", False),      # packed ARM map: roughness G, metalness B ~ 0
    ("3dtextures/Leather_005", False),
])
def test_pbr_library_folders(folder, metallic):
    t = load_maps(MATERIALS / folder, 64)
    assert t.shape == (9, 64, 64) and np.all(np.abs(t) <= 1)
    d = decode(t, FULL_RANGE)
    assert np.all(d.normal[2] > 0)
    if metallic:
        # metallic pixels: no diffuse, F0 = base colour (not the dielectric 0.04)
        metal = d.albedo.max(0) < 1e-3
        assert metal.mean() > 0.2
        assert np.abs(d.specular[:, metal] - 0.04).max() > 0.02
    else:
        np.testing.assert_allclose(d.specular, 0.04, atol=2e-3)


def test_directx_normals_from_the_index_are_flipped(tmp_path):
    """Grass001's 'Normal.jpg' is DirectX per index.csv: the same file read as a bare folder
    (no index, OpenGL by default) has the opposite y."""
    src = MATERIALS / "ambientcg" / "Grass001"
    dst = tmp_path / "Grass001"
    shutil.copytree(src, dst)
    a = load_maps(src, 32)
    b = load_maps(dst, 32)
    np.testing.assert_allclose(a[4], -b[4], atol=0.02)
    c = load_maps(dst, 32, normal_convention="directx")
    np.testing.assert_allclose(a, c, atol=1e-6)


def test_bad_map_inputs(tmp_path):
    with pytest.raises(MapsError, match="no such file"):
        load_maps(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(MapsError, match="not a map folder"):
        load_maps(tmp_path / "empty")
    write_image(tmp_path / "wide.png", np.zeros((3, 10, 70)))
    with pytest.raises(MapsError, match="70x10"):
        load_maps(tmp_path / "wide.png")
    (tmp_path / "junk.png").write_bytes(b"not a png")
    with pytest.raises(MapsError, match="junk.png: not a readable image"):
        load_maps(tmp_path / "junk.png")
    (tmp_path / "maps.txt").write_text("1 2 3")
    with pytest.raises(MapsError, match="unknown map file type"):
        load_maps(tmp_path / "maps.txt")
