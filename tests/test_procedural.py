"""Procedural SVBRDF synthesizer: contract, determinism and physical plausibility."""

import subprocess
import sys

import numpy as np
import pytest

from mgan_runtime.maps import decode
from mgan_training import procedural

from helpers import REPO

SIZE = 128
SEEDS = (0, 1, 2)
REQUIRED = ("tiles", "bricks", "wood", "stone", "noise", "scratched_metal", "brushed_metal",
            "fabric", "leather", "plaster", "paint")


def _material(family, seed, size=SIZE):
    return procedural.synthesize_material(family, size, np.random.default_rng([seed, 7]))


def _lum(rgb):
    return 0.2126 * rgb[0] + 0.7152 * rgb[1] + 0.0722 * rgb[2]


def test_families_listed():
    assert set(REQUIRED) <= set(procedural.FAMILIES)
    assert set(procedural.METAL_FAMILIES) | set(procedural.MIXED_FAMILIES) \
        | set(procedural.DIELECTRIC_FAMILIES) == set(procedural.FAMILIES)


@pytest.mark.parametrize("family", procedural.FAMILIES)
def test_contract_range_and_normals(family):
    for seed in SEEDS:
        mat = _material(family, seed)
        m = mat.maps
        assert m.shape == (9, SIZE, SIZE) and m.dtype == np.float32
        assert np.isfinite(m).all()
        assert m.min() >= -1.0 and m.max() <= 1.0
        # the encoded x, y are those of a unit normal with z > 0
        xy2 = m[3] ** 2 + m[4] ** 2
        assert xy2.max() < 1.0
        d = decode(m, clamps=None)
        assert d.normal[2].min() > 0.05
        np.testing.assert_allclose(np.linalg.norm(d.normal, axis=0), 1.0, atol=1e-5)
        # normals are derived from the height field that is returned with them
        n = procedural.normals_from_height(mat.height, mat.width_cm / SIZE, mat.params["strength"])
        np.testing.assert_allclose(m[3:5], n[:2], atol=1e-5)
        # not degenerate: some structure in every channel group
        assert m[0:3].std() > 1e-3 and m[5].std() > 1e-4


@pytest.mark.parametrize("family", procedural.FAMILIES)
def test_deterministic_and_seed_dependent(family):
    a = procedural.sample_material(64, 11, family)
    b = procedural.sample_material(64, 11, family)
    c = procedural.sample_material(64, 12, family)
    assert a.tobytes() == b.tobytes()
    assert not np.array_equal(a, c)


def test_no_global_rng_use():
    # the legacy global RNG on purpose: the test checks that nothing draws from it
    np.random.seed(0)  # noqa: NPY002
    state = np.random.get_state()[1].copy()  # noqa: NPY002
    a = procedural.sample_material(48, 5)
    np.random.seed(99)  # noqa: NPY002
    b = procedural.sample_material(48, 5)
    np.random.seed(0)  # noqa: NPY002
    assert np.array_equal(a, b)
    assert np.array_equal(np.random.get_state()[1], state)  # noqa: NPY002


def test_family_drawn_from_seed():
    fams = {procedural.choose_family(np.random.default_rng(s)) for s in range(200)}
    assert fams == set(procedural.FAMILIES)
    m = procedural.sample_material(32, 3)
    rng = np.random.default_rng(3)
    assert np.array_equal(m, procedural.synthesize(procedural.choose_family(rng), 32, rng))


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown procedural family"):
        procedural.synthesize("velvet", 64, np.random.default_rng(0))
    with pytest.raises(ValueError, match=">= 16"):
        procedural.synthesize("tiles", 8, np.random.default_rng(0))
    with pytest.raises(ValueError):
        procedural.choose_family(np.random.default_rng(0), ["tiles", "nope"])


@pytest.mark.parametrize("family", procedural.METAL_FAMILIES)
def test_metals_high_coloured_f0_low_diffuse(family):
    for seed in SEEDS:
        mat = _material(family, seed)
        d = decode(mat.maps, clamps=None)
        clean = mat.masks.get("tarnish", np.zeros((SIZE, SIZE))) < 0.05
        f0 = d.specular[:, clean]
        assert f0.mean() > 0.35, mat.params
        assert d.albedo[:, clean].max() < 0.05
        assert (f0.mean(axis=1) > 10 * d.albedo[:, clean].mean(axis=1)).all()


def test_metal_f0_is_coloured_for_gold_like_metals():
    # over many seeds some metals are clearly coloured (gold, copper, brass)
    tints = []
    for seed in range(12):
        d = decode(_material("brushed_metal", seed, 32).maps, clamps=None)
        f = d.specular.mean(axis=(1, 2))
        tints.append(f[0] - f[2])
    assert max(tints) > 0.3 and min(tints) < 0.1


@pytest.mark.parametrize("family", procedural.DIELECTRIC_FAMILIES)
def test_dielectrics_grey_low_f0(family):
    for seed in SEEDS:
        d = decode(_material(family, seed).maps, clamps=None)
        assert d.specular.max() < 0.1 and d.specular.min() > 0.015
        assert np.abs(d.specular[0] - d.specular[2]).max() < 1e-4     # grey
        assert d.albedo.max() <= 1.0


def test_paint_metal_only_where_chipped():
    for seed in range(6):
        mat = _material("paint", seed)
        d = decode(mat.maps, clamps=None)
        paint = mat.masks["chip"] < 0.01
        assert paint.mean() > 0.3
        assert d.specular[:, paint].max() < 0.1
        metal = mat.masks["metal"] > 0.99
        if metal.any():
            assert d.specular[:, metal].mean() > 0.3


@pytest.mark.parametrize("family", ["tiles", "bricks"])
def test_grout_rougher_and_recessed(family):
    for seed in SEEDS:
        mat = _material(family, seed, 192)
        d = decode(mat.maps, clamps=None)
        g = mat.masks["grout"]
        grout, face = g > 0.8, g < 0.05
        assert grout.mean() > 0.01 and face.mean() > 0.5
        assert d.roughness[0][grout].mean() > d.roughness[0][face].mean() + 0.04
        assert mat.height[grout].mean() < mat.height[face].mean() - 0.05
        # the grout lines tilt the normals at the edges: more tilt near grout than mid-face
        tilt = 1.0 - d.normal[2]
        edge = (g > 0.05) & (g < 0.8)
        if edge.sum() > 20:
            assert tilt[edge].mean() > tilt[face].mean()


@pytest.mark.parametrize("family,mask,check", [
    ("scratched_metal", "scratch", "rougher"),
    ("leather", "valley", "rougher"),
    ("leather", "valley", "darker"),
    ("wood", "latewood", "darker"),
    ("plaster", "pits", "darker"),
])
def test_structure_correlates_with_reflectance(family, mask, check):
    for seed in SEEDS:
        mat = _material(family, seed, 192)
        w = mat.masks[mask]
        hi, lo = w > 0.6, w < 0.05
        if hi.sum() < 20:
            continue
        d = decode(mat.maps, clamps=None)
        if check == "rougher":
            assert d.roughness[0][hi].mean() > d.roughness[0][lo].mean() + 0.03
        else:
            lum = _lum(d.albedo)
            assert lum[hi].mean() < lum[lo].mean()


def test_scratches_are_grooves():
    mat = _material("scratched_metal", 0, 192)
    s = mat.masks["scratch"]
    assert mat.height[s > 0.5].mean() < mat.height[s < 0.01].mean()


def _anisotropy(maps):
    """Eigenvalue ratio and dominant gradient direction (image coords) of the height field
    implied by the normals: grad h = (-nx / nz, ny / nz) in (column, row)."""
    d = decode(maps, clamps=None)
    gx = -d.normal[0] / d.normal[2]
    gy = d.normal[1] / d.normal[2]
    J = np.array([[np.mean(gx * gx), np.mean(gx * gy)], [np.mean(gx * gy), np.mean(gy * gy)]])
    w, v = np.linalg.eigh(J)
    return w[1] / max(w[0], 1e-20), v[:, 1]


def test_brushed_metal_anisotropic_across_the_brushing():
    for seed in SEEDS:
        mat = _material("brushed_metal", seed, 192)
        ratio, v = _anisotropy(mat.maps)
        assert ratio > 8, ratio
        a = mat.params["direction"]
        along = np.array([np.cos(a), np.sin(a)])
        # the height changes across the brushing direction, not along it
        assert abs(float(along @ v)) < 0.2
        # the roughness streaks too
        r = mat.maps[5]
        gr, gc = np.gradient(r)
        g_along = np.mean((gc * along[0] + gr * along[1]) ** 2)
        g_across = np.mean((-gc * along[1] + gr * along[0]) ** 2)
        assert g_across > 5 * g_along


def test_isotropic_families_are_not_streaked():
    for family in ("noise", "plaster", "leather"):
        ratio, _ = _anisotropy(_material(family, 0, 128).maps)
        assert ratio < 3, (family, ratio)


def test_normals_from_height_conventions():
    S, pitch = 32, 0.1
    x = (np.arange(S) * pitch)[None, :].repeat(S, 0)        # rises to the right (+x)
    n = procedural.normals_from_height(0.5 * x, pitch)
    np.testing.assert_allclose(n[:, 8:-8, 8:-8].mean(axis=(1, 2)),
                               np.array([-0.5, 0, 1]) / np.sqrt(1.25), atol=1e-5)
    rows = x.T                                               # rises downwards (towards -y)
    n = procedural.normals_from_height(0.5 * rows, pitch)
    np.testing.assert_allclose(n[:, 8:-8, 8:-8].mean(axis=(1, 2)),
                               np.array([0, 0.5, 1]) / np.sqrt(1.25), atol=1e-5)
    # strength scales the slope
    n2 = procedural.normals_from_height(0.5 * x, pitch, strength=2.0)
    np.testing.assert_allclose(n2[0, 16, 16], -1 / np.sqrt(2), atol=1e-5)


def test_noise_fields_normalized_and_streaked():
    rng = np.random.default_rng(0)
    f = procedural.noise_fields(rng, 64, 3, slope=1.5)
    assert f.shape == (3, 64, 64) and f.dtype == np.float32
    np.testing.assert_allclose(f.mean(axis=(1, 2)), 0, atol=1e-5)
    np.testing.assert_allclose(f.std(axis=(1, 2)), 1, atol=1e-4)
    s = procedural.noise_fields(rng, 64, 1, slope=0.7, fmin=4, streak_angle=0.0, streak_sigma=1.0)[0]
    gr, gc = np.gradient(s)
    assert np.mean(gr ** 2) > 10 * np.mean(gc ** 2)          # streaks along columns


def test_module_does_not_import_torch():
    # the package alone, not mgan_training's init
    path = REPO / "training" / "mgan_training" / "procedural"
    code = (
        "import importlib.util, sys\n"
        f"spec = importlib.util.spec_from_file_location('proc', r'{path / '__init__.py'}', "
        f"submodule_search_locations=[r'{path}'])\n"
        "m = importlib.util.module_from_spec(spec); sys.modules['proc'] = m\n"
        "spec.loader.exec_module(m)\n"
        "m.sample_material(32, 0)\n"
        "assert 'torch' not in sys.modules, 'torch imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
