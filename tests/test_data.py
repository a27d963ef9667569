"""Training datasets: procedural, map folders, Deschaintre PNGs, augmentation, torch batches."""

import math

import cv2
import numpy as np
import pytest

from mgan_runtime.errors import DataError
from mgan_runtime.mapio import load_maps
from mgan_runtime.maps import decode, encode
from mgan_runtime.render import render_flash
from mgan_training import data, procedural

from helpers import FORMATS, MATERIALS, SHARED_MATERIALS, needs_shared

CAM = np.array([[0.0, 0.0, 16.0]])
DESCHAINTRE = FORMATS / "deschaintre2018-single-5maps"


def _render(maps):
    return render_flash(maps[None], CAM, CAM, 1500.0, 10.0)[0]        # [3, H, W]


def _bumpy(size=64, seed=0, slope=2.5):
    """A glossy material with strong smooth normals (shading depends on their direction)."""
    rng = np.random.default_rng(seed)
    h = procedural.noise_fields(rng, size, 1, slope=slope, fmin=2.0)[0] * 0.15
    n = procedural.normals_from_height(h, 10.0 / size)
    a = np.full((3, size, size), 0.4, np.float32) * (1 + 0.3 * procedural.noise_fields(rng, size, 1)[0])
    r = np.full((1, size, size), 0.3, np.float32)
    return encode(a, n, r, np.full((3, size, size), 0.04, np.float32))


def _rotate_xy(maps, theta):
    out = maps.copy()
    c, s = math.cos(theta), math.sin(theta)
    out[3] = c * maps[3] - s * maps[4]
    out[4] = s * maps[3] + c * maps[4]
    return out


# --------------------------------------------------------------------------------------------
# transforms


@pytest.mark.parametrize("k", [1, 2, 3])
def test_right_angle_rotation_commutes_with_flash_render(k):
    m = _bumpy(64)
    r = data.transform_maps(m, 64, angle=k * math.pi / 2)
    # the image content is np.rot90 (counter-clockwise on screen)
    rot = np.rot90(m, k, axes=(1, 2))
    np.testing.assert_array_equal(r[[0, 1, 2, 5, 6, 7, 8]], rot[[0, 1, 2, 5, 6, 7, 8]])
    want = np.rot90(_render(m), k, axes=(1, 2))
    np.testing.assert_allclose(_render(r), want, atol=1e-5)
    # the check has power: the same maps with unrotated normals render differently
    wrong = rot.copy()
    assert np.abs(_render(wrong) - want).mean() > 0.01


def test_flip_commutes_with_flash_render():
    m = _bumpy(64, 1)
    f = data.transform_maps(m, 64, flip=True)
    np.testing.assert_allclose(_render(f), _render(m)[:, :, ::-1], atol=1e-5)
    np.testing.assert_array_equal(f[4], m[4][:, ::-1])
    np.testing.assert_array_equal(f[3], -m[3][:, ::-1])
    # flip then a quarter turn
    g = data.transform_maps(m, 64, flip=True, angle=math.pi / 2)
    np.testing.assert_allclose(_render(g), np.rot90(_render(m)[:, :, ::-1], 1, axes=(1, 2)),
                               atol=1e-5)


def test_arbitrary_rotation_approximately_commutes():
    m = _bumpy(96, 2, slope=3.0)
    theta = 0.6
    r = data.transform_maps(m, 96, angle=theta)
    img = _render(m)
    pad = np.concatenate([img, np.zeros((6, 96, 96), np.float32)])
    rotated_img = data.transform_maps(pad, 96, angle=theta)[:3]          # plain image rotation
    yy, xx = np.mgrid[:96, :96]
    inside = (yy - 47.5) ** 2 + (xx - 47.5) ** 2 < 40 ** 2
    err = np.abs(_render(r) - rotated_img)[:, inside].mean()
    wrong = np.abs(_render(_rotate_xy(r, -theta)) - rotated_img)[:, inside].mean()
    assert err < 0.004 and wrong > 5 * err, (err, wrong)


def test_identity_and_zoom():
    m = procedural.sample_material(64, 0, "wood")
    np.testing.assert_array_equal(data.transform_maps(m, 64), m)
    const = np.zeros((9, 64, 64), np.float32) + np.linspace(-0.5, 0.5, 9)[:, None, None]
    const[3:5] = 0.2
    z = data.transform_maps(const, 16, zoom=3.0, angle=0.3)
    assert z.shape == (9, 16, 16)
    np.testing.assert_allclose(z[[0, 1, 2, 5, 6, 7, 8]],
                               const[[0, 1, 2, 5, 6, 7, 8], :16, :16], atol=1e-5)
    xy = _rotate_xy(const[:, :1, :1], 0.3)[3:5, 0, 0]
    np.testing.assert_allclose(z[3:5].reshape(2, -1).mean(1), xy, atol=1e-5)


def test_random_crops_stay_inside_the_source():
    rng = np.random.default_rng(0)
    cfg = data.AugmentConfig(scale=(0.3, 1.0))
    for _ in range(200):
        p = data._random_transform_params(rng, 200, 160, 64, cfg)
        c, s = math.cos(p["angle"]), math.sin(p["angle"])
        half = 0.5 * 64 * p["zoom"]
        for u, v in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
            x = p["centre"][0] + half * (c * u + s * v)
            y = p["centre"][1] + half * (-s * u + c * v)
            assert -0.5 - 1e-6 <= x <= 160 - 0.5 + 1e-6 and -0.5 - 1e-6 <= y <= 200 - 0.5 + 1e-6
        assert p["zoom"] * 64 <= 160 + 1e-6                  # crop side <= source side


def test_random_transform_range_and_determinism():
    m = procedural.sample_material(96, 3, "tiles")
    a = data.random_transform(m, 48, np.random.default_rng(5))
    b = data.random_transform(m, 48, np.random.default_rng(5))
    assert a.shape == (9, 48, 48) and a.dtype == np.float32
    assert np.array_equal(a, b)
    assert a.min() >= -1 and a.max() <= 1
    assert (a[3] ** 2 + a[4] ** 2).max() <= 1.0


def test_blend_in_range_and_endpoints():
    rng = np.random.default_rng(1)
    a = procedural.sample_material(64, 1, "bricks")
    b = procedural.sample_material(64, 2, "brushed_metal")
    for mask in (0.0, 1.0, 0.3, data.random_blend_mask(64, rng, data.AugmentConfig(blend_mask_prob=1))):
        out = data.blend_maps(a, b, mask)
        assert out.dtype == np.float32 and out.min() >= -1 and out.max() <= 1
        lo = np.minimum(a, b)[[0, 1, 2, 5, 6, 7, 8]] - 1e-6
        hi = np.maximum(a, b)[[0, 1, 2, 5, 6, 7, 8]] + 1e-6
        v = out[[0, 1, 2, 5, 6, 7, 8]]
        assert ((v >= lo) & (v <= hi)).all()
        assert (out[3] ** 2 + out[4] ** 2).max() < 1.0
    np.testing.assert_allclose(data.blend_maps(a, b, 0.0), a, atol=1e-5)
    np.testing.assert_allclose(data.blend_maps(a, b, 1.0), b, atol=1e-5)
    mask = data.random_blend_mask(64, np.random.default_rng(3), data.AugmentConfig(blend_mask_prob=1))
    assert mask.shape == (64, 64) and mask.min() >= 0 and mask.max() <= 1
    assert 0.02 < mask.mean() < 0.98
    with pytest.raises(DataError):
        data.blend_maps(a, b[:, :32, :32], 0.5)


# --------------------------------------------------------------------------------------------
# datasets


def test_procedural_dataset_deterministic():
    ds = data.ProceduralDataset(48, seed=3)
    a, b = ds[7], data.ProceduralDataset(48, seed=3)[7]
    assert a.shape == (9, 48, 48) and a.dtype == np.float32
    assert np.array_equal(a, b)
    assert not np.array_equal(a, ds[8])
    assert not np.array_equal(a, data.ProceduralDataset(48, seed=4)[7])
    only = data.ProceduralDataset(32, seed=0, families=["fabric", "wood"])
    assert {only.family(i) for i in range(30)} == {"fabric", "wood"}
    with pytest.raises(ValueError):
        data.ProceduralDataset(32, families=["lava"])
    with pytest.raises(IndexError):
        ds[-1]


def _write_npy_materials(folder, sizes, seed=0):
    folder.mkdir(parents=True, exist_ok=True)
    for i, s in enumerate(sizes):
        np.save(folder / f"m{i}.npy", procedural.sample_material(s, seed + i))


def test_map_folder_dataset_npy(tmp_path):
    _write_npy_materials(tmp_path / "lib", [64, 64, 64])
    (tmp_path / "lib" / "notes.txt").write_text("not a material")
    cfg = data.AugmentConfig(blend_prob=1.0, blend_mask_prob=0.5)
    ds = data.MapFolderDataset(tmp_path / "lib", 32, seed=1, work_size=48, augment=cfg)
    assert ds.num_materials == 3 and len(ds) == 3 and ds.names == ["m0", "m1", "m2"]
    assert ds.material(0).shape == (9, 48, 48)
    items = [ds[i] for i in range(6)]
    for x in items:
        assert x.shape == (9, 32, 32) and x.dtype == np.float32
        assert np.isfinite(x).all() and x.min() >= -1 and x.max() <= 1
    assert np.array_equal(items[4], ds[4])
    assert not np.array_equal(items[0], items[3])            # same material, new crop
    x = ds.sample(np.random.default_rng(0))
    assert x.shape == (9, 32, 32)


def test_map_folder_native_sizes(tmp_path):
    _write_npy_materials(tmp_path / "same", [40, 40])
    ds = data.MapFolderDataset(tmp_path / "same", 32, work_size=0, augment=data.NO_AUGMENT)
    np.testing.assert_allclose(ds.material(1), np.load(tmp_path / "same" / "m1.npy"),
                               atol=1e-3)                    # float16 cache
    _write_npy_materials(tmp_path / "mixed", [40, 48])
    with pytest.raises(DataError, match="mismatched material sizes"):
        data.MapFolderDataset(tmp_path / "mixed", 32, work_size=0)
    with pytest.raises(DataError, match="smaller than the training resolution"):
        data.MapFolderDataset(tmp_path / "same", 64, work_size=0)


def test_empty_or_unreadable_folder_raises(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataError, match="no material found"):
        data.MapFolderDataset(empty, 32)
    with pytest.raises(DataError, match="no such folder"):
        data.MapFolderDataset(tmp_path / "missing", 32)
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "broken.png").write_bytes(b"not a png")
    (junk / "odd.png").write_bytes(cv2.imencode(".png", np.zeros((10, 17, 3), np.uint8))[1])
    with pytest.raises(DataError, match="no readable material among 2"):
        data.MapFolderDataset(junk, 32)
    with pytest.raises(DataError, match="no Deschaintre 5-tile PNG"):
        data.DeschaintreDataset(junk, 32)
    with pytest.raises(DataError):
        data.DeschaintreDataset(empty, 32)


def test_deschaintre_mismatched_tiles(tmp_path):
    for i, t in enumerate((16, 24)):
        img = np.full((t, 5 * t, 3), 128, np.uint8)
        cv2.imwrite(str(tmp_path / f"{i}.png"), img)
    with pytest.raises(DataError, match="mismatched tile sizes"):
        data.DeschaintreDataset(tmp_path, 16)


def test_shared_library_handful():
    names = ["Bricks075B", "Metal055A", "Fabric_001", "blue_metal_plate"]
    ds = data.MapFolderDataset(MATERIALS, 64, seed=0, names=names, work_size=128,
                            augment=data.AugmentConfig(blend_prob=0.5))
    assert sorted(ds.names) == sorted(names)
    for i in range(8):
        x = ds[i]
        assert x.shape == (9, 64, 64) and np.isfinite(x).all()
        assert x.min() >= -1 and x.max() <= 1
    metal = ds.material(ds.names.index("Metal055A"))
    f0 = decode(metal, clamps=None).specular.mean()
    assert f0 > 0.3                                          # metallic-roughness converted


@pytest.mark.slow
@needs_shared(SHARED_MATERIALS)
def test_shared_library_all():
    ds = data.MapFolderDataset(SHARED_MATERIALS, 128, seed=0)
    assert ds.num_materials == 70, ds.failures
    for i in range(70):
        x = ds[i]
        assert x.shape == (9, 128, 128) and x.min() >= -1 and x.max() <= 1


@needs_shared(DESCHAINTRE)
def test_deschaintre_dataset():
    ds = data.DeschaintreDataset(DESCHAINTRE, 256, seed=0, augment=data.NO_AUGMENT)
    assert len(ds) == 15 and ds.tile_size == 256
    np.testing.assert_allclose(ds[2], load_maps(ds.files[2]), atol=1e-6)
    aug = data.DeschaintreDataset(DESCHAINTRE, 128, seed=2, preload=False)
    x, y = aug[0], aug[0]
    assert x.shape == (9, 128, 128) and np.array_equal(x, y)
    assert x.min() >= -1 and x.max() <= 1


def test_mixed_dataset():
    a = data.ProceduralDataset(32, seed=1, families=["fabric"])
    b = data.ProceduralDataset(32, seed=2, families=["brushed_metal"])
    mix = data.MixedDataset([a, b], weights=[1, 0], seed=5)
    for i in range(4):
        f0 = decode(mix[i], clamps=None).specular.mean()
        assert f0 < 0.1
    mix = data.MixedDataset([a, b], weights=[1, 3], seed=5)
    f0s = [decode(mix[i], clamps=None).specular.mean() for i in range(40)]
    metals = sum(f > 0.2 for f in f0s)
    assert 20 < metals < 40
    assert np.array_equal(mix[3], data.MixedDataset([a, b], weights=[1, 3], seed=5)[3])
    with pytest.raises(DataError, match="mismatched resolutions"):
        data.MixedDataset([a, data.ProceduralDataset(64)])
    with pytest.raises(ValueError):
        data.MixedDataset([a, b], weights=[1, -1])


# --------------------------------------------------------------------------------------------
# torch side


def test_batches_per_rank():
    torch = pytest.importorskip("torch")
    ds = data.ProceduralDataset(32, seed=0)
    r0 = data.BatchDataset(ds, 3, rank=0, world_size=2)
    r1 = data.BatchDataset(ds, 3, rank=1, world_size=2)
    b = r0[1]
    assert isinstance(b, torch.Tensor) and b.dtype == torch.float32
    assert tuple(b.shape) == (3, 9, 32, 32)
    seen = set()
    for k in range(3):
        i0, i1 = set(r0.indices(k)), set(r1.indices(k))
        assert not (i0 & i1) and not (seen & (i0 | i1))
        seen |= i0 | i1
    assert not torch.equal(r0[0], r1[0])
    assert torch.equal(r0[0], data.BatchDataset(ds, 3, rank=0, world_size=2)[0])
    np.testing.assert_array_equal(r1.numpy_batch(0)[2], ds[r1.indices(0)[2]])


def test_loader_resume_and_workers():
    pytest.importorskip("torch")
    ds = data.ProceduralDataset(16, seed=4, families=["noise", "plaster"])
    full = [b.clone() for b in data.make_loader(ds, 2, num_batches=4)]
    assert len(full) == 4 and tuple(full[0].shape) == (2, 9, 16, 16)
    resumed = list(data.make_loader(ds, 2, start_batch=2, num_batches=2))
    assert all((a == b).all() for a, b in zip(full[2:], resumed))
    workers = list(data.make_loader(ds, 2, num_batches=4, num_workers=2))
    assert all((a == b).all() for a, b in zip(full, workers))
