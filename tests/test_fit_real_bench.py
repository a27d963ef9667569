"""The real-capture benchmark (bench/fit_real.py): it finds every real capture of ../shared, reads
the authors' maps and the recovered geometry so that they explain the photos, sums up by
geometric means, and does not redo a finished (capture, method)."""

import importlib.util
import json
import math

import numpy as np
import pytest

from mgan_runtime.mapio import load_maps

from helpers import REPO, SHARED, needs_shared

REAL38 = SHARED / "captures" / "real38"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("fit_real", REPO / "bench" / "fit_real.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@needs_shared(REAL38)
def test_finds_the_29_captures_with_authors_maps_and_the_two_others(bench):
    found = bench.find_captures()
    with_maps = [n for n, p in found.items() if (p / bench.AUTHORS_MAPS).is_file()]
    assert len(with_maps) == 29 and {"yellow_box", "bath_tile"} <= set(found)
    assert set(bench.QUICK) <= set(found)


@needs_shared(REAL38)
@pytest.mark.parametrize("name", ["cards-red", "wood-knotty", "wall-plaster-white"])
def test_the_authors_maps_explain_the_photos_at_the_recovered_views(bench, name, tmp_path):
    cap = REAL38 / name
    maps = load_maps(cap / bench.AUTHORS_MAPS, 256)
    photos = bench._capture(cap)
    got = bench._evaluate(maps, photos)
    # the same maps with their structure taken away (flat at the mean) or turned a quarter
    flat = np.broadcast_to(maps.mean(axis=(1, 2), keepdims=True), maps.shape).copy()
    turned = np.rot90(maps, 1, axes=(1, 2)).copy()
    assert got["all_rmse"] < 0.8 * bench._evaluate(flat, photos)["all_rmse"]
    assert got["all_rmse"] < 0.8 * bench._evaluate(turned, photos)["all_rmse"]
    assert 0 < got["heldout_rmse"] < 0.08 and 0 < got["heldout_ssim"] <= 1


def test_ratios_and_geometric_means(bench):
    rows = [{"capture": "a", "gan": {"heldout_rmse": 0.08}, "none": {"heldout_rmse": 0.16},
             "authors": {"heldout_rmse": 0.04, "all_rmse": 0.04},
             "embed": {"all_rmse": 0.06, "with_authors_map": {"normal": 0.045}}},
            {"capture": "b", "gan": {"heldout_rmse": 0.05}, "none": {"heldout_rmse": 0.05},
             "authors": {"heldout_rmse": 0.05, "all_rmse": 0.05},
             "embed": {"all_rmse": 0.05, "with_authors_map": {"normal": 0.05}}},
            {"capture": "c", "gan": {"heldout_rmse": 0.1}, "none": {"heldout_rmse": 0.4},
             "authors": {"skipped": "no maps"}, "embed": {"skipped": "no maps"}}]
    s = bench.summarize(rows)
    assert rows[0]["gan_over_authors"] == pytest.approx(2.0)
    assert s["geomean_gan_over_authors"] == pytest.approx(math.sqrt(2.0))
    assert s["geomean_gan_over_none"] == pytest.approx(math.sqrt(0.5))   # with authors' maps
    assert s["geomean_gan_over_none_all"] == pytest.approx((0.5 * 1 * 0.25) ** (1 / 3))
    assert s["geomean_embed_over_authors_all_views"] == pytest.approx(math.sqrt(1.5))
    assert s["geomean_embed_with_authors_map_over_authors"]["normal"] == pytest.approx(
        math.sqrt(1.125))
    assert s["geomean_embed_with_authors_map_over_authors"]["albedo"] is None
    assert s["with_authors_maps"] == 2 and s["complete"]["authors"] == 2
    md = bench.table(rows, s)
    assert md.count("\n") == 2 + 3 + 1 and "**1.41**" in md


@needs_shared(REAL38)
def test_a_finished_capture_is_not_run_again(bench, tmp_path):
    class Args:
        out, redo, iters, embed_iters, model = str(tmp_path / "fits"), False, 1, 1, None
        results = str(tmp_path / "results")
    cap = REAL38 / "cards-red"
    first = bench.run_one(cap, "authors", Args, [])
    done = bench.result_path(tmp_path / "results", cap, "authors", first["key"])
    assert done.parent == tmp_path / "results" / "cards-red" and done.name.startswith("authors-")
    stamp = done.stat().st_mtime_ns
    assert bench.run_one(cap, "authors", Args, []) == first and done.stat().st_mtime_ns == stamp
    Args.redo = True
    again = bench.run_one(cap, "authors", Args, [])
    assert again["heldout_rmse"] == first["heldout_rmse"] and done.stat().st_mtime_ns != stamp
    assert json.loads(done.read_text())["heldout_rmse"] == first["heldout_rmse"]
    # --stored runs nothing: what is not there is reported as not measured
    Args.redo, Args.results = False, str(tmp_path / "empty")
    Args.stored = True
    assert bench.run_one(cap, "authors", Args, []) == {"skipped": "not measured yet"}
    assert not (tmp_path / "empty").exists()
    Args.stored, Args.results = False, str(tmp_path / "results")
    # a capture without the authors' maps has no authors' row
    assert "skipped" in bench.run_one(SHARED / "captures" / "yellow_box", "authors", Args, [])


def test_the_result_key_is_the_same_on_every_machine_and_changes_with_the_model(bench, tmp_path):
    class Args:
        iters, embed_iters, model = 2000, 300, None
    cap = bench.SHARED_CAPTURES / "real38" / "cards-red"
    cmd = bench.fit_cmd(cap, "gan", tmp_path / "elsewhere", Args, ["--tileable"])
    key = bench.result_key(cap, cmd, "ab12")
    assert key == (f"v{bench.RESULTS_VERSION} -m mgan_training.fit_cli captures/real38/cards-red "
                   "--views 0-6 --holdout 7,8 --iters 2000 --threads 1 -q --force --tileable "
                   "model-file-sha256=ab12")
    other = bench.fit_cmd(cap, "gan", tmp_path / "another", Args, ["--tileable"])
    assert bench.result_key(cap, other, "ab12") == key           # the output folder is not in it
    assert bench.result_key(cap, other, "cd34") != key           # the model is
    # a model given as an extra flag is the one hashed, and its path is not in the key
    assert bench._model_of(cmd + ["--model", "/somewhere/m.pt"]) == "/somewhere/m.pt"
    Args.model = "/first/m.pt"
    with_model = bench.fit_cmd(cap, "gan", tmp_path / "x", Args, ["--model", "/second/m.pt"])
    assert bench._model_of(with_model) == "/second/m.pt"
    assert "somewhere" not in bench.result_key(cap, cmd + ["--model", "/somewhere/m.pt"], "ab12")
    emb = bench.fit_cmd(cap, "embed", tmp_path / "e", Args, [])
    assert "--embed captures/real38/cards-red/authors_maps_1024.jpg" in bench.result_key(cap, emb, "x")
    assert bench.result_key(cap, None, "x") == "authors captures/real38/cards-red"
    none = bench.fit_cmd(cap, "none", tmp_path / "n", Args, [])
    assert "model-file-sha256" not in bench.result_key(cap, none, None)
    # without --iters, each method's mgan-fit default, named in the command all the same
    Args.iters = None
    assert "--iters 300 " in " ".join(bench.fit_cmd(cap, "gan", tmp_path / "g", Args, []))
    assert "--iters 2000 --prior none" in " ".join(bench.fit_cmd(cap, "none", tmp_path / "n", Args, []))
    # one file per key: a variant never replaces the default pipeline's figures
    paths = {bench.result_path(tmp_path, cap, "gan", k) for k in (key, key + " --tileable")}
    assert len(paths) == 2


def test_the_model_digest_is_that_of_the_resolved_file(bench, tmp_path):
    import hashlib
    f = tmp_path / "m.pt"
    f.write_bytes(b"weights")
    assert bench.model_sha256(str(f)) == hashlib.sha256(b"weights").hexdigest()
    assert bench.model_sha256(str(tmp_path)) == bench.model_sha256(str(f))   # a folder: its .pt


def test_the_trace_renders_the_current_latent_every_few_iterations(tmp_path):
    """bench/fit_trace.py on a synthetic capture: one row every ``--every`` iterations after the
    two starts' warm-up, with the fitted, validation and held-out RMSE, and the lowest of each."""
    spec = importlib.util.spec_from_file_location("fit_trace", REPO / "bench" / "fit_trace.py")
    trace = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(trace)
    from helpers_fit import fit_files, known_target, small_generator
    G = small_generator()
    _, cap, _ = known_target(G)
    files = fit_files(G, cap, tmp_path)

    class Args:
        views, validation, holdout, iters, every, model = "0-5", "6", "7,8", 16, 4, str(files["ckpt"])
    res = trace.trace_capture(files["capture"], G, Args, trace.parse_extra(["select_iterations=6"]))
    its = [r["iteration"] for r in res["trace"]]
    assert its == [8, 12, 16]                          # the warm-up (6 iterations) has two rows
    assert res["views"] == [0, 1, 2, 3, 4, 5] and res["validation"] == [6]
    assert all(set(r) == {"iteration", "fitted", "holdout", "validation"} for r in res["trace"])
    assert res["trace"][-1]["fitted"] < res["trace"][0]["fitted"] * 1.5
    assert res["lowest_holdout_at"]["holdout"] == min(r["holdout"] for r in res["trace"])
    assert res["lowest_validation_at"]["validation"] == min(r["validation"] for r in res["trace"])
    assert trace.parse_extra(["noise_reg=1e-4", "strategy=1", "init=mean"]) == \
        {"noise_reg": 1e-4, "strategy": 1, "init": "mean"}
    for bad in (["iterations=5"], ["noise_reg"]):                  # set by the script; no value
        with pytest.raises(SystemExit):
            trace.parse_extra(bad)


def test_model_selection_reads_the_fitted_views_only(tmp_path):
    """bench/select_models.py keeps per capture the model whose fit renders its fitted views
    best, whatever the held-out views say, and reads the results fit_real stored."""
    import sys
    sys.path.insert(0, str(REPO / "bench"))
    try:
        spec = importlib.util.spec_from_file_location("select_models",
                                                      REPO / "bench" / "select_models.py")
        sel = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(sel)
    finally:
        sys.path.remove(str(REPO / "bench"))
    res = {"a": {"fitted_rmse": 0.05, "heldout_rmse": 0.09},
           "b": {"fitted_rmse": 0.04, "heldout_rmse": 0.12}}      # b fits better, holds out worse
    assert sel.choose(res) == "b"
    rows = [{"capture": "x", "chosen": "b", "heldout": {"a": 0.09, "b": 0.12},
             "fitted": {"a": 0.05, "b": 0.04}, "cpu_s": {"a": 100.0, "b": 130.0}, "authors": 0.06},
            {"capture": "y", "chosen": "a", "heldout": {"a": 0.08, "b": 0.10},
             "fitted": {"a": 0.03, "b": 0.04}, "cpu_s": {"a": 90.0, "b": 120.0}, "authors": None}]
    s = sel.summarize(rows, ["a", "b"])
    assert math.isclose(s["geomean_over_first"]["chosen"], math.sqrt(0.12 / 0.09))
    assert math.isclose(s["geomean_over_authors"]["chosen"], 0.12 / 0.06)
    assert s["chosen_worse_than_first_by_5pct"] == ["x"] and s["max_cpu_s_all_models"] == 230.0
    assert "**1.155**" in sel.table(rows, ["a", "b"], s)
    # a stored fit_real result is found under the key of its model
    cap = tmp_path / "captures" / "c1"
    cap.mkdir(parents=True)
    args = type("A", (), {"out": tmp_path / "out", "results": tmp_path / "res", "iters": None})()
    assert sel.stored(cap, "default", args, []) is None
    fr = sel.fit_real
    ns = type("N", (), {"iters": None, "model": None})()
    cmd = fr.fit_cmd(cap, "gan", tmp_path / "out" / "c1" / "gan" / "run", ns, [])
    key = fr.result_key(cap, cmd, fr.model_sha256(fr._model_of(cmd)))
    path = fr.result_path(args.results, cap, "gan", key)
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"key": key, "heldout_rmse": 0.07, "fitted_rmse": 0.04}))
    assert sel.stored(cap, "default", args, [])["heldout_rmse"] == 0.07
    assert sel.stored(cap, "default", args, ["--tileable"]) is None     # another key
