"""Issue 14: output safety, atomic results and provenance checks in every command.

One test (or a few) per numbered case of the issue; each failed before the fix. The fault test
(SIGKILL at random moments) is in test_fault_kill.py.
"""

import json
import shutil

import numpy as np
import pytest

from mgan_runtime import outputs as run_outputs
from mgan_runtime.capture import load_capture, save_capture
from mgan_runtime.cli import main as render_main
from mgan_runtime.errors import CaptureError, LatentError, MapsError, ModelError
from mgan_runtime.latent import Latent, load_latent, save_latent
from mgan_runtime.mapio import load_maps

from helpers import REPO

EXAMPLE = REPO / "examples" / "metalplates006"
MAPS = EXAMPLE / "maps"


def snapshot(folder):
    """{relative path: bytes} of every file under a folder."""
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def one_error(err, prog):
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), err
    assert "Traceback" not in err
    return lines[0]


def no_siblings(folder):
    return not [p for p in folder.parent.iterdir()
                if p.name.startswith(f".{folder.name}.mgan-")]


@pytest.fixture
def capture_copy(tmp_path):
    dst = tmp_path / "c"
    shutil.copytree(EXAMPLE, dst)
    return dst


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    pytest.importorskip("onnx")
    from helpers_export import make_small_bundle
    d = tmp_path_factory.mktemp("bundles")
    a, ckpt = make_small_bundle(d)
    b, _ = make_small_bundle(d, seed=5, name="other")
    return a, b, ckpt


def _maps_latent(path, maps=None, clamps=None, **kw):
    """A latent that stores its maps (usable without a model)."""
    maps = load_maps(MAPS, 32)[None] if maps is None else maps
    extra = {} if clamps is None else {"clamps": np.array(clamps)}
    lat = Latent(np.zeros((1, 2, 4), np.float32), [], maps=maps, extra=extra, **kw)
    return save_latent(path, lat)


# ---------------------------------------------------------------------------------------------
# 1-5: data loss


def test_1_render_never_writes_into_a_folder_it_did_not_make(capture_copy, tmp_path, capsys):
    before = snapshot(capture_copy)
    assert render_main([str(MAPS), "--views", "grid3x3", "--distance", "10", "--out",
                        str(capture_copy), "-q"]) == 2
    assert "not an output of mgan-render" in one_error(capsys.readouterr().err, "mgan-render")
    assert snapshot(capture_copy) == before
    assert render_main([str(MAPS), "--views", "grid3x3", "--distance", "10", "--out",
                        str(capture_copy), "-q", "--force"]) == 2      # --force or not
    one_error(capsys.readouterr().err, "mgan-render")
    assert snapshot(capture_copy) == before
    # its own earlier output: refused without --force, replaced with it
    out = tmp_path / "o"
    args = [str(MAPS), "--views", "grid3x3", "--resolution", "32", "--out", str(out), "-q"]
    assert render_main(args) == 0 and run_outputs.state_of(out) == "complete"
    assert render_main(args) == 2
    assert "pass --force" in one_error(capsys.readouterr().err, "mgan-render")
    assert render_main(args + ["--force"]) == 0 and run_outputs.state_of(out) == "complete"
    # --force never deletes a file the command did not write
    (out / "notes.txt").write_text("mine")
    assert render_main(args + ["--force"]) == 2
    assert "notes.txt" in one_error(capsys.readouterr().err, "mgan-render")
    assert (out / "notes.txt").read_text() == "mine" and (out / "00.png").is_file()
    assert no_siblings(out)
    # nor an empty folder of the user's, nor a link to one
    (out / "notes.txt").unlink()
    (out / "keep").mkdir()
    assert render_main(args + ["--force"]) == 2
    assert "keep/" in one_error(capsys.readouterr().err, "mgan-render")
    (out / "keep").rmdir()
    (tmp_path / "elsewhere").mkdir()
    (out / "link").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    assert render_main(args + ["--force"]) == 2
    assert "link/" in one_error(capsys.readouterr().err, "mgan-render")
    assert (out / "link").is_symlink()


def test_2_save_capture_never_replaces_a_capture(capture_copy, capsys):
    before = snapshot(capture_copy)
    assert render_main([str(MAPS), "--views", "grid3x3", "--save-capture", "--out",
                        str(capture_copy), "-q"]) == 2
    one_error(capsys.readouterr().err, "mgan-render")
    assert render_main([str(MAPS), "--views", "grid3x3", "--save-capture", "--force", "--out",
                        str(capture_copy), "-q"]) == 2
    assert snapshot(capture_copy) == before


def test_3_refine_never_overwrites_the_capture_or_a_fit(capture_copy, tmp_path, capsys):
    lat = _maps_latent(tmp_path / "lat.npz")
    before = snapshot(capture_copy)
    assert render_main(["refine", str(lat), "--capture", str(capture_copy), "--out",
                        str(capture_copy), "--iters", "1", "-q"]) == 2
    assert "--capture" in one_error(capsys.readouterr().err, "mgan-render refine")
    assert snapshot(capture_copy) == before
    # a fit's folder (mgan-fit's output) is not refine's to replace
    fit = tmp_path / "fit" / "c"
    run_outputs.begin_incomplete(fit, "mgan-fit")
    _maps_latent(fit / "latent.npz")
    run_outputs.finish_incomplete(fit, "mgan-fit")
    fit_before = snapshot(fit)
    for extra in ([], ["--force"]):
        assert render_main(["refine", str(fit / "latent.npz"), "--capture", str(capture_copy),
                            "--out", str(fit), "--iters", "1", "-q"] + extra) == 2
        one_error(capsys.readouterr().err, "mgan-render refine")
    assert snapshot(fit) == fit_before


def test_4_capture_never_writes_into_the_raw_photos(tmp_path, capsys):
    from mgan_runtime.capture_cli import main as capture_main
    raw = tmp_path / "raw"
    raw.mkdir()
    for p in sorted(EXAMPLE.glob("0*.png"))[:3]:
        shutil.copy(p, raw / p.name)
    before = snapshot(raw)
    for flag in ("--overwrite", "--force"):
        assert capture_main([str(raw), "--size", "10", "--depth", "0.1", "--out", str(raw),
                             flag]) == 2
        assert "is the input" in one_error(capsys.readouterr().err, "mgan-capture")
    assert snapshot(raw) == before
    other = tmp_path / "photos_and_more"
    shutil.copytree(raw, other)
    assert capture_main([str(raw), "--size", "10", "--depth", "0.1", "--out", str(other),
                         "--overwrite"]) == 2
    assert "not an output of mgan-capture" in capsys.readouterr().err


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """A toy checkpoint and a 32 px synthetic capture for mgan-fit."""
    pytest.importorskip("torch")
    from mgan_training.checkpoint import save_checkpoint
    from mgan_training.networks import toy_generator

    from helpers import toy_fit_inputs
    inputs = toy_fit_inputs(tmp_path_factory.mktemp("toy"))
    inputs["other"] = save_checkpoint(inputs["root"] / "other.pt", G=toy_generator(seed=7))
    return inputs


def fit(args, capsys):
    from mgan_training import fit_cli
    code = fit_cli.main([str(a) for a in args] + ["--threads", "1", "-q"])
    return code, capsys.readouterr().err


FAST_FIT = ["--iters", 3, "--init", "mean", "--feature-weight", 0, "--save-every", 1]


def test_5_fit_never_writes_into_a_capture(toy, tmp_path, capsys):
    parent = tmp_path / "parent"
    shutil.copytree(EXAMPLE, parent / "metalplates006")
    before = snapshot(parent)
    for extra in ([], ["--force"], ["--resume"]):
        code, err = fit([parent, "--out", parent, "--model", toy["ckpt"]] + FAST_FIT + extra,
                        capsys)
        assert code == 2, err
        assert "capture" in one_error(err, "mgan-fit")
    assert snapshot(parent) == before
    # --force replaces mgan-fit's own results only, never files it did not write
    out = tmp_path / "out"
    code, err = fit([toy["capture"], "--out", out, "--model", toy["ckpt"]] + FAST_FIT, capsys)
    assert code == 0, err
    assert run_outputs.state_of(out / "cap") == "complete"
    (out / "cap" / "notes.txt").write_text("mine")
    code, err = fit([toy["capture"], "--out", out, "--model", toy["ckpt"], "--force"] + FAST_FIT,
                    capsys)
    assert code == 2 and "notes.txt" in one_error(err, "mgan-fit")
    assert (out / "cap" / "notes.txt").read_text() == "mine"


def test_5_export_force_never_deletes_unrelated_files(bundles, tmp_path, capsys):
    from mgan_export import cli as export_cli
    out = tmp_path / "b"
    shutil.copytree(bundles[0], out)
    (out / "notes.txt").write_text("mine")
    before = snapshot(out)
    assert export_cli.main([str(bundles[2]), "--out", str(out), "--force", "-q"]) == 2
    assert "notes.txt" in one_error(capsys.readouterr().err, "mgan-export")
    assert snapshot(out) == before and no_siblings(out)
    # the checkpoint's own folder is not a bundle to write into
    assert export_cli.main([str(bundles[2]), "--out", str(bundles[2].parent), "--force",
                            "-q"]) == 2
    capsys.readouterr()


# ---------------------------------------------------------------------------------------------
# 6-10: partial or wrong results reported as complete


def test_6_video_path_is_checked_before_anything_is_written(capture_copy, tmp_path, capsys):
    out = tmp_path / "o"
    assert render_main([str(MAPS), "--capture", str(capture_copy), "--video",
                        "/proc/nope/v.mp4", "--out", str(out), "-q"]) == 2
    assert "--video" in one_error(capsys.readouterr().err, "mgan-render")
    assert not out.exists() and no_siblings(out)
    assert render_main([str(MAPS), "--views", "grid3x3", "--video", "v.txt", "--out", str(out),
                        "-q"]) == 2
    assert "--video" in capsys.readouterr().err and not out.exists()


def test_6_an_error_while_writing_leaves_no_output(tmp_path, capsys, monkeypatch):
    from mgan_runtime import cli
    calls = []
    real = cli.write_image

    def failing(path, img, bits=8):
        calls.append(path)
        if len(calls) == 4:
            raise OSError(28, "No space left on device", str(path))
        return real(path, img, bits=bits)

    monkeypatch.setattr(cli, "write_image", failing)
    out = tmp_path / "o"
    assert render_main([str(MAPS), "--views", "grid3x3", "--resolution", "32", "--out",
                        str(out), "-q"]) == 2
    assert "No space left" in one_error(capsys.readouterr().err, "mgan-render")
    assert not out.exists() and no_siblings(out) and len(calls) == 4


def test_6_a_killed_render_leaves_a_temporary_sibling_that_the_next_run_removes(tmp_path):
    out = tmp_path / "o"
    stale = tmp_path / ".o.mgan-tmp-999999999-abcd"        # a pid that cannot be running
    stale.mkdir()
    (stale / "00.png").write_bytes(b"half")
    assert run_outputs.state_of(out) == "absent"
    assert render_main([str(MAPS), "--views", "grid3x3", "--resolution", "32", "--out",
                        str(out), "-q"]) == 0
    assert not stale.exists() and run_outputs.state_of(out) == "complete"


def test_7_resume_refuses_another_model_or_views(toy, tmp_path, capsys):
    out = tmp_path / "out"
    base = [toy["capture"], "--out", out] + FAST_FIT
    code, err = fit(base + ["--model", toy["ckpt"], "--holdout", "8"], capsys)
    assert code == 0, err
    state = snapshot(out / "cap")
    code, err = fit(base + ["--model", toy["other"], "--holdout", "8", "--resume",
                            "--iters", 6], capsys)
    assert code == 2 and "model weights" in one_error(err, "mgan-fit")
    code, err = fit(base + ["--model", toy["ckpt"], "--holdout", "7,8", "--resume",
                            "--iters", 6], capsys)
    line = one_error(err, "mgan-fit")
    assert code == 2 and "--views" in line and "--holdout" in line
    code, err = fit(base + ["--model", toy["ckpt"], "--holdout", "8", "--resume", "--iters", 6,
                            "--pixel-weight", 2], capsys)
    assert code == 2 and "--pixel-weight" in one_error(err, "mgan-fit")
    assert snapshot(out / "cap") == state
    code, err = fit(base + ["--model", toy["ckpt"], "--holdout", "8", "--resume", "--iters", 6],
                    capsys)
    assert code == 0, err
    assert load_latent(out / "cap" / "latent.npz").extra["fit_iterations"] == 6


def _edited(bundle, tmp_path, fn, redigest=True, name="e"):
    from mgan_runtime.model import manifest_digest
    b = tmp_path / name
    shutil.copytree(bundle, b)
    man = json.loads((b / "manifest.json").read_text())
    fn(b, man)
    if redigest:
        man["manifest_sha256"] = manifest_digest(man)
    (b / "manifest.json").write_text(json.dumps(man, indent=2))
    return b


def test_8_bundle_edits_are_refused(bundles, tmp_path):
    from mgan_runtime.model import Model, graph_digest, sha256_file
    good = bundles[0]

    def clamps(b, man):
        man["clamps"]["roughness"] = [1, -1]

    def resolution(b, man):
        man["resolution"] = 64

    def escape(b, man):
        man["w_stats"]["file"] = "../w_stats.npz"
        man["files"]["../w_stats.npz"] = man["files"].pop("w_stats.npz")

    cases = [
        (clamps, False, "manifest.json was edited"),
        (clamps, True, "lo < hi"),
        (resolution, True, "do not follow from the manifest's sizes"),
        (escape, True, "plain names inside the bundle"),
    ]
    for k, (fn, redigest, match) in enumerate(cases):
        with pytest.raises(ModelError, match=match):
            Model.load(_edited(good, tmp_path, fn, redigest, f"e{k}"))

    # an altered graph, re-hashed in "files" (and the manifest digest): the graph digest
    def altered(b, man):
        p = b / "synthesis.onnx"
        data = bytearray(p.read_bytes())
        data[len(data) // 2] ^= 0x01
        p.write_bytes(bytes(data))
        man["files"]["synthesis.onnx"] = sha256_file(p)
    with pytest.raises(ModelError, match="not the graph the manifest describes"):
        Model.load(_edited(good, tmp_path, altered, name="alt"))

    # a graph of another bundle, every digest re-hashed: its metadata names other weights
    def swapped(b, man):
        p = b / "synthesis.onnx"
        shutil.copy(bundles[1] / "synthesis.onnx", p)
        man["files"]["synthesis.onnx"] = sha256_file(p)
        man["graphs"]["synthesis"]["sha256"] = graph_digest(p)
    with pytest.raises(ModelError, match="another bundle or model"):
        Model.load(_edited(good, tmp_path, swapped, name="swap"))
    Model.load(good)


def test_8_bundles_without_digests_are_refused(bundles, tmp_path):
    from mgan_runtime.model import Model
    b = _edited(bundles[0], tmp_path, lambda b, m: m.pop("manifest_sha256"), redigest=False)
    with pytest.raises(ModelError, match="export the bundle again"):
        Model.load(b)


def test_8_the_default_bundle_carries_its_digests():
    from mgan_runtime.model import Model, manifest_digest
    bundle = REPO / "models" / "default" / "bundle"
    man = json.loads((bundle / "manifest.json").read_text())
    assert man["manifest_sha256"] == manifest_digest(man)
    Model.load(bundle)


@pytest.mark.parametrize("weights,message", [
    (["--pixel-weight", "nan"], "--pixel-weight must be a finite number"),
    (["--feature-weight", "inf"], "--feature-weight must be a finite number"),
    (["--pixel-weight", "-1"], "--pixel-weight must be a finite number"),
    (["--pixel-weight", "0", "--feature-weight", "0"], "nothing to optimize"),
])
def test_9_loss_weights_are_validated_before_anything_is_written(toy, tmp_path, capsys, weights,
                                                                  message):
    out = tmp_path / "out"
    code, err = fit([toy["capture"], "--out", out, "--model", toy["ckpt"], "--iters", 2]
                    + weights, capsys)
    assert code == 2 and message in one_error(err, "mgan-fit")
    assert not out.exists()


def test_9_fit_config_refuses_nan_and_zero_weights():
    pytest.importorskip("torch")
    from mgan_runtime.errors import MganError
    from mgan_training.fit import FitConfig, PixelFitConfig
    for kw in ({"pixel_weight": float("nan")}, {"pixel_weight": 0.0, "feature_weight": 0.0}):
        with pytest.raises(MganError):
            FitConfig(**kw)
        with pytest.raises(MganError):
            PixelFitConfig(**kw)


def test_10_fractional_snapshot_kimg_gives_one_file_per_snapshot(tmp_path):
    pytest.importorskip("torch")
    import dataclasses

    from mgan_training import train as training_loop
    from mgan_training.fit.inputs import resolve_model_path
    G, D, cfg = training_loop.CONFIGS["tiny"]
    cfg = dataclasses.replace(cfg, kimg=0.012, tick_kimg=0.004, snapshot_kimg=0.004,
                              sample_kimg=0.004, latent_steps=0)
    dataset = training_loop.open_dataset("procedural", G.resolution, cfg.seed)
    training_loop.Trainer(G, D, cfg).train(dataset, tmp_path)
    snaps = sorted(p.name for p in tmp_path.glob("network-snapshot-*.pt"))
    assert snaps == ["network-snapshot-000000.004.pt", "network-snapshot-000000.008.pt",
                     "network-snapshot-000000.012.pt"]
    assert training_loop.kimg_tag(2000) == "000002" and training_loop.kimg_tag(2040) == "000002.040"
    (tmp_path / "latest.pt").unlink()
    # the newest by kimg, not by name ("000001" sorts after "000000.900" and before "000001.5")
    shutil.copy(tmp_path / snaps[0], tmp_path / "network-snapshot-000001.pt")
    shutil.copy(tmp_path / snaps[0], tmp_path / "network-snapshot-000001.500.pt")
    assert resolve_model_path(str(tmp_path)).name == "network-snapshot-000001.500.pt"


# ---------------------------------------------------------------------------------------------
# 11-12: tracebacks and unclear lines


@pytest.mark.parametrize("kind", ["truncated", "empty"])
def test_11_broken_npz_source_is_one_line_naming_the_file(tmp_path, capsys, kind):
    good = _maps_latent(tmp_path / "good.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(good.read_bytes()[:len(good.read_bytes()) // 2] if kind == "truncated"
                    else b"")
    assert render_main([str(bad), "--views", "grid3x3", "--out", str(tmp_path / "o"),
                        "-q"]) == 2
    assert str(bad) in one_error(capsys.readouterr().err, "mgan-render")
    with pytest.raises(MapsError, match="bad.npz: not a readable numpy file"):
        load_maps(bad)


def test_11_broken_npz_init_maps_is_one_line(toy, tmp_path, capsys):
    bad = tmp_path / "init.npz"
    bad.write_bytes(b"PK\x03\x04 truncated")
    out = tmp_path / "out"
    code, err = fit([toy["capture"], "--out", out, "--model", toy["ckpt"], "--init-maps", bad]
                    + FAST_FIT, capsys)
    assert code == 2 and str(bad) in one_error(err, "mgan-fit")
    assert not out.exists()


def test_11_bad_clamps_json_in_a_latent_is_one_line(tmp_path, capsys):
    for k, text in enumerate(["{not json", json.dumps({"albedo": [1, -1], "normal": [-1, 1],
                                                       "roughness": [-1, 1],
                                                       "specular": [-1, 1]})]):
        lat = _maps_latent(tmp_path / f"lat{k}.npz", clamps=text)
        with pytest.raises(LatentError, match=f"lat{k}.npz: clamps"):
            load_latent(lat)
        assert render_main([str(lat), "--views", "grid3x3", "--out", str(tmp_path / "o"),
                            "-q"]) == 2
        assert f"lat{k}.npz" in one_error(capsys.readouterr().err, "mgan-render")


def test_12_corrupt_png_gives_only_the_tools_line(tmp_path, capfd):
    maps = tmp_path / "maps"
    shutil.copytree(MAPS, maps)
    data = bytearray((maps / "albedo.png").read_bytes())
    data[len(data) // 2] ^= 0xFF                      # a CRC error inside the image data
    (maps / "albedo.png").write_bytes(bytes(data))
    assert render_main([str(maps), "--views", "grid3x3", "--out", str(tmp_path / "o"),
                        "-q"]) == 2
    err = capfd.readouterr().err                     # file descriptor 2: libpng writes there
    assert "libpng" not in err and "albedo.png" in one_error(err, "mgan-render")
    (maps / "albedo.png").write_bytes(bytes(data[:100]))
    assert render_main([str(maps), "--views", "grid3x3", "--out", str(tmp_path / "o"),
                        "-q"]) == 2
    assert "corrupt PNG" in one_error(capfd.readouterr().err, "mgan-render")


def test_12_nan_maps_name_the_file(tmp_path, capsys):
    m = load_maps(MAPS, 32)
    m[0, 3, 3] = np.nan
    np.save(tmp_path / "nan.npy", m)
    assert render_main([str(tmp_path / "nan.npy"), "--views", "grid3x3", "--out",
                        str(tmp_path / "o"), "-q"]) == 2
    assert "nan.npy" in one_error(capsys.readouterr().err, "mgan-render")
    with pytest.raises(LatentError, match="maps contain NaN"):
        Latent(np.zeros((1, 2, 4), np.float32), [], maps=m[None])


def test_12_missing_init_maps_leaves_nothing(toy, tmp_path, capsys):
    out = tmp_path / "out"
    code, err = fit([toy["capture"], "--out", out, "--model", toy["ckpt"], "--init-maps",
                     tmp_path / "missing"] + FAST_FIT, capsys)
    assert code == 2 and "missing" in one_error(err, "mgan-fit")
    assert not out.exists()


def test_12_relative_video_stays_inside_out(tmp_path, capsys):
    work = tmp_path / "work"
    out = work / "o"
    assert render_main([str(MAPS), "--views", "grid3x3", "--resolution", "32", "--video",
                        "../x.mp4", "--frames", "4", "--out", str(out), "-q"]) == 2
    assert "inside OUT" in one_error(capsys.readouterr().err, "mgan-render")
    assert not work.exists() and not (tmp_path / "x.mp4").exists()
    # an explicit absolute path elsewhere is allowed: a new file in an existing folder
    elsewhere = tmp_path / "v.mp4"
    assert render_main([str(MAPS), "--views", "grid3x3", "--resolution", "32", "--video",
                        str(elsewhere), "--frames", "4", "--out", str(out), "-q"]) == 0
    assert elsewhere.is_file() and run_outputs.state_of(out) == "complete"
    assert render_main([str(MAPS), "--views", "grid3x3", "--resolution", "32", "--video",
                        str(elsewhere), "--frames", "4", "--out", str(tmp_path / "o2"),
                        "-q"]) == 2                  # never replaced
    assert "exists" in one_error(capsys.readouterr().err, "mgan-render")


def test_12_video_frames_are_streamed(tmp_path, monkeypatch):
    from mgan_runtime import cli, video
    sizes, kinds = [], []
    real_render, real_write = cli.render_flash, video.write_video
    monkeypatch.setattr(cli, "render_flash",
                        lambda maps, pos, *a, **k: sizes.append(len(pos)) or
                        real_render(maps, pos, *a, **k))
    monkeypatch.setattr(video, "write_video",
                        lambda path, frames, *a, **k: kinds.append(callable(frames)) or
                        real_write(path, frames, *a, **k))
    assert render_main([str(MAPS), "--views", "grid3x3", "--resolution", "16", "--video",
                        "v.mp4", "--frames", "40", "--out", str(tmp_path / "o"), "-q"]) == 0
    assert kinds == [True] and max(sizes[1:]) <= 12 and sum(sizes[1:]) == 40


@pytest.mark.parametrize("sub", ["sample", "vary"])
def test_12_sample_and_vary_write_each_material_before_the_next(bundles, tmp_path, sub,
                                                                  monkeypatch):
    from mgan_runtime.model import Model
    out = tmp_path / "o"
    seen = []
    real = Model.synthesis

    def counting(self, w_plus, noise, **kw):
        staged = list(tmp_path.glob(".o.mgan-tmp-*/seed*/latent.npz"))
        seen.append(len(staged))
        return real(self, w_plus, noise, **kw)

    args = ["--model", str(bundles[0]), "--seeds", "0-5", "--out", str(out), "-q"]
    if sub == "vary":
        assert render_main(["sample", "--model", str(bundles[0]), "--seeds", "9", "--out",
                            str(tmp_path / "s"), "-q"]) == 0
        args = [str(tmp_path / "s" / "seed0009" / "latent.npz")] + args
    monkeypatch.setattr(Model, "synthesis", counting)
    assert render_main([sub] + args) == 0
    per_seed = seen[-6:]
    assert per_seed == [0, 1, 2, 3, 4, 5]             # written as they come, not held
    assert run_outputs.state_of(out) == "complete" and len(list(out.glob("seed*"))) == 6


# ---------------------------------------------------------------------------------------------
# the shared rule: readers refuse incomplete folders; outputs.check_target


def test_readers_refuse_folders_marked_incomplete(tmp_path):
    cap = save_capture(tmp_path / "cap", load_capture(EXAMPLE, 32))
    shutil.copytree(MAPS, cap / "maps")
    lat = _maps_latent(cap / "latent.npz")
    load_capture(cap, 32), load_maps(cap / "maps"), load_latent(lat)
    (cap / run_outputs.INCOMPLETE_FILE).write_text(json.dumps({"format": run_outputs.OWNER_FORMAT,
                                                     "command": "mgan-fit"}))
    with pytest.raises(CaptureError, match="marked incomplete"):
        load_capture(cap, 32)
    with pytest.raises(MapsError, match="mgan-fit was interrupted"):
        load_maps(cap / "maps")
    with pytest.raises(LatentError, match="marked incomplete"):
        load_latent(lat)


def test_check_target_rules(tmp_path):
    from mgan_runtime.errors import MganError
    out = tmp_path / "o"
    assert run_outputs.check_target(out, "cmd") == "new"
    out.mkdir()
    assert run_outputs.check_target(out, "cmd") == "new"               # empty
    with run_outputs.staged_output(out, "cmd", "new") as tmp:
        (tmp / "a.txt").write_text("a")
    assert run_outputs.owner(out)["files"] == ["a.txt"]
    with pytest.raises(MganError, match="pass --force"):
        run_outputs.check_target(out, "cmd")
    with pytest.raises(MganError, match="holds the output of cmd, not of other"):
        run_outputs.check_target(out, "other", force=True)
    assert run_outputs.check_target(out, "cmd", force=True) == "replace"
    assert run_outputs.check_target(out, "cmd", resume=True) == "resume"
    with pytest.raises(MganError, match="is the input"):
        run_outputs.check_target(out, "cmd", force=True, inputs=[out])
    with pytest.raises(MganError, match="holds the input"):
        run_outputs.check_target(tmp_path, "cmd", inputs=[out / "a.txt"])
    (tmp_path / "f").write_text("x")
    with pytest.raises(MganError, match="not a folder"):
        run_outputs.check_target(tmp_path / "f", "cmd", force=True)
    # in place: .incomplete first, removed last
    run = tmp_path / "run"
    run_outputs.begin_incomplete(run, "cmd")
    assert run_outputs.state_of(run) == "incomplete" and run_outputs.owner(run)["command"] == "cmd"
    (run / "x.bin").write_bytes(b"1")
    run_outputs.finish_incomplete(run, "cmd")
    assert run_outputs.state_of(run) == "complete" and run_outputs.owner(run)["files"] == ["x.bin"]


def test_5_import_force_replaces_only_a_checkpoint(tmp_path, capsys):
    pytest.importorskip("torch")
    from mgan_training.cli import import_main
    out = tmp_path / "photo.png"
    out.write_bytes(b"not a checkpoint")
    assert import_main([str(tmp_path / "nope.pth"), "--out", str(out), "--force"]) == 2
    assert "not a checkpoint" in one_error(capsys.readouterr().err, "mgan-import")
    assert out.read_bytes() == b"not a checkpoint"


def test_5_force_on_an_old_fit_folder_keeps_the_users_files(tmp_path):
    """A fit folder from before owner files (fit_state.npz, no .mgan-output.json): --force
    replaces mgan-fit's files only; a file of the user's is reported, not deleted."""
    from mgan_training.fit_cli import legacy_fit_files
    old = tmp_path / "fit"
    (old / "maps").mkdir(parents=True)
    (old / "fit_state.npz").write_bytes(b"x")
    (old / "maps" / "albedo.png").write_bytes(b"x")
    assert legacy_fit_files(old) == ["fit_state.npz", "maps/albedo.png"]
    assert run_outputs.check_target(old, "mgan-fit", force=True, legacy=legacy_fit_files) == "replace"
    (old / "my_notes.txt").write_text("mine")
    with pytest.raises(Exception, match="my_notes.txt"):
        run_outputs.check_target(old, "mgan-fit", force=True, legacy=legacy_fit_files)
    assert (old / "my_notes.txt").read_text() == "mine"
