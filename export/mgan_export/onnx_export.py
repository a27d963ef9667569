"""Export a generator checkpoint into a model bundle (``mgan_runtime.model`` reads it).

The bundle (see ``mgan_runtime.model`` for the manifest schema)::

    mapping.onnx     z [N, z_dim] -> w [N, w_dim]
    synthesis.onnx   w_plus [N, num_ws, w_dim], noise_00 ... [N, 1, r, r] -> maps [N, 9, R, R]
    synthesis_tileable.onnx   the same with every padding circular: maps that tile
                     (``mgan_training.networks.set_wrap``; ``mgan-render sample --tileable``)
    w_stats.npz      w_avg [w_dim], w_std [] and the named initial latents
                     ("<name>.w_plus" [N, num_ws, w_dim], "<name>.noise_00" [N, 1, r, r] ...)
    manifest.json    written last, with the sha256 of the three files above

How it is made:

* the graphs are traced with the TorchScript exporter (``dynamo=False``) at opset 17, the
  batch axis of every input and output dynamic (named ``batch``), everything else static;
* the synthesis uses the *unfused* modulated convolution (``fused_modconv=False``): the fused
  form is a grouped convolution whose ``groups`` is the batch size, which tracing bakes in;
* constants the TorchScript exporter leaves unfolded are folded (onnxruntime's offline
  optimization at the basic level: standard ops only; halves synthesis.onnx at 256 px);
* ``onnx.checker`` runs on each graph, then onnxruntime is compared with torch eager (fp32,
  the generator's default fused form, i.e. what fitting uses) on fixed seeds at batch 1 and 3
  with random noise; a max abs error above ``tolerance`` refuses the export;
* the manifest's key fields are written into each graph's ``metadata_props`` (strings; nested
  values as JSON);
* everything is written into a temporary folder beside ``out_dir``, loaded back with
  :meth:`mgan_runtime.model.Model.load` as a final check, then renamed into place. On any
  error nothing is left behind.

The bundle has the one plain unfused graph: folding the styles of a fixed latent into
constant weights ("baked" synthesis) and a polyphase rewrite of the up-sampling convolutions do
not make onnxruntime faster on a CPU, where the convolutions dominate (``bench/runtime.py``).
"""

from __future__ import annotations

import copy
import io
import json
import logging
import os
import re
import subprocess
import tempfile
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

import mgan_runtime
import mgan_training
from mgan_runtime.errors import CheckpointError, ModelError
from mgan_runtime.latent import noise_name
from mgan_runtime.maps import CHANNEL_LAYOUT, GAMMA, PAPER_CLAMPS, Clamps
from mgan_runtime.model import (
    BUNDLE_FORMAT,
    BUNDLE_VERSION,
    MANIFEST,
    Model,
    graph_digest,
    manifest_digest,
    sha256_file,
)
from mgan_runtime.outputs import check_target, owner, staged_output
from mgan_training.checkpoint import generator_from_checkpoint, load_checkpoint
from mgan_training.ckptfile import validate_latents
from mgan_training.digest import weights_digest
from mgan_training.networks import Generator, GeneratorConfig, set_wrap

from ._version import __version__

log = logging.getLogger(__name__)

MAPPING_FILE = "mapping.onnx"
SYNTHESIS_FILE = "synthesis.onnx"
SYNTHESIS_TILEABLE_FILE = "synthesis_tileable.onnx"
W_STATS_FILE = "w_stats.npz"
BATCH_AXIS = "batch"
PARITY_BATCHES = (1, 3)
W_STD_SAMPLES = 4096
MIN_OPSET, MAX_OPSET = 13, 20  # TorchScript exporter (dynamo=False): opsets up to 20
_LATENT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]*$")


@dataclass(frozen=True)
class ExportOptions:
    """Settings of :func:`export_bundle` (its keyword arguments, as one record)."""

    opset: int = 17                         # ONNX opset, pinned
    tolerance: float = 1e-4                 # max abs error ORT vs torch that is accepted
    seed: int = 0                           # seed of the parity inputs and of w_std's samples
    parity_batches: tuple[int, ...] = PARITY_BATCHES  # batch sizes compared
    clamps: Clamps = PAPER_CLAMPS           # value ranges recorded for the runtime
    force: bool = False                     # replace an existing bundle at out_dir

    def __post_init__(self):
        if not isinstance(self.opset, int) or not MIN_OPSET <= self.opset <= MAX_OPSET:
            raise ModelError(f"opset must be an int in [{MIN_OPSET}, {MAX_OPSET}] (the range of "
                             f"the TorchScript exporter used here), found {self.opset!r}")
        if not (isinstance(self.tolerance, (int, float)) and self.tolerance > 0):
            raise ModelError(f"tolerance must be a positive number, found {self.tolerance!r}")
        if not self.parity_batches or any(int(b) < 1 for b in self.parity_batches):
            raise ModelError(f"parity batches must be sizes >= 1, found {self.parity_batches!r}")


# ---------------------------------------------------------------------------------------------
# Graph wrappers: plain positional tensors in, one tensor out.


class _Mapping(nn.Module):
    def __init__(self, G: Generator):
        super().__init__()
        self.mapping = G.mapping

    def forward(self, z: torch.Tensor) -> torch.Tensor:  # [N, z_dim] -> [N, w_dim]
        return self.mapping(z)


class _Synthesis(nn.Module):
    def __init__(self, G: Generator):
        super().__init__()
        self.synthesis = G.synthesis

    def forward(self, w_plus: torch.Tensor, *noise: torch.Tensor) -> torch.Tensor:
        return self.synthesis(w_plus, list(noise), fused_modconv=False)  # [N, C, R, R]


# ---------------------------------------------------------------------------------------------
# Helpers


def _resolve_generator(source) -> tuple[Generator, dict, dict | None]:
    """(generator in eval mode, checkpoint latents, source_checkpoint record or None)."""
    if isinstance(source, Generator):
        G = copy.deepcopy(source)  # the caller's module keeps its device and mode
        latents, record = {}, None
    else:
        path = Path(source)
        log.info("reading checkpoint %s", path)
        ckpt = load_checkpoint(path)
        G = generator_from_checkpoint(ckpt, which="G_ema", source=str(path))
        latents = dict(ckpt.get("latents") or {})
        record = {"file": path.name, "sha256": sha256_file(path),
                  "kimg": float(ckpt.get("kimg", 0.0) or 0.0)}
    G = G.to("cpu").eval().requires_grad_(False)
    if next(G.parameters()).dtype != torch.float32:
        G = G.float()
    return G, latents, record


def _np_latents(latents: Mapping, config: GeneratorConfig) -> dict[str, dict]:
    """Validate named latents (torch or numpy values) into ``{name: {"w_plus", "noise"}}``
    of float32 numpy arrays."""
    as_torch = {}
    for name, lat in latents.items():
        if not isinstance(name, str) or not _LATENT_NAME.match(name):
            raise ModelError(f"latent name {name!r}: expected letters, digits, '_' or '-' "
                             "(starting with a letter or digit)")
        if not isinstance(lat, Mapping) or set(lat) != {"w_plus", "noise"}:
            raise ModelError(f"latent {name!r} must be a dict with keys 'w_plus' and 'noise'")
        as_torch[name] = {"w_plus": torch.as_tensor(np.asarray(lat["w_plus"], np.float32)),
                          "noise": [torch.as_tensor(np.asarray(n, np.float32))
                                    for n in lat["noise"]]}
    try:
        checked = validate_latents(as_torch, config, "latents")
    except CheckpointError as e:
        raise ModelError(str(e)) from None
    return {k: {"w_plus": v["w_plus"].numpy(), "noise": [n.numpy() for n in v["noise"]]}
            for k, v in checked.items()}


def _git_commit() -> str | None:
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "-C", str(here), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def _producer(opset: int) -> dict:
    return {"mgan_export": __version__, "mgan_training": getattr(mgan_training, "__version__", ""),
            "mgan_runtime": getattr(mgan_runtime, "__version__", ""), "git": _git_commit(),
            "torch": torch.__version__, "onnx": onnx.__version__,
            "onnxruntime": ort.__version__, "opset": opset, "dynamo": False,
            "constant_folding": "onnxruntime offline, basic level"}


def _trace_to_onnx(module: nn.Module, args: tuple, input_names: list[str],
                   output_name: str, opset: int, dynamic: bool):
    dynamic_axes = ({n: {0: BATCH_AXIS} for n in [*input_names, output_name]}
                    if dynamic else None)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        # shape checks of the eager code become constants in the trace: expected and harmless
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", FutureWarning)
        warnings.simplefilter("ignore", UserWarning)
        torch.onnx.export(module, args, buf, dynamo=False, opset_version=opset,
                          input_names=input_names, output_names=[output_name],
                          dynamic_axes=dynamic_axes, do_constant_folding=True,
                          export_params=True)
    model = onnx.load_from_string(buf.getvalue())
    _check(model)
    model = _fold_constants(model)
    _check(model)
    return model


def _check(model) -> None:
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as e:
        raise ModelError(f"onnx.checker rejects the exported graph: {str(e).splitlines()[0]}") \
            from None


def _fold_constants(model):
    """Fold what the TorchScript exporter leaves unfolded (weight² before ReduceSum, the
    flip of the up-sampling weights), which would otherwise store those weights twice.

    Done by onnxruntime's offline optimization at the *basic* level (constant folding and
    redundant-node elimination only, standard ONNX ops, no hardware-specific layout); the
    result is kept only if all its nodes are standard ONNX ops. Parity is measured afterwards
    on the folded graph, so this cannot change what the bundle computes unnoticed.
    """
    with tempfile.TemporaryDirectory(prefix="mgan-export-") as d:
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
        so.optimized_model_filepath = os.path.join(d, "folded.onnx")
        so.log_severity_level = 3
        ort.InferenceSession(model.SerializeToString(), sess_options=so,
                             providers=["CPUExecutionProvider"])
        folded = onnx.load(so.optimized_model_filepath)
    domains = {n.domain for n in folded.graph.node} - {"", "ai.onnx"}
    if domains:
        log.warning("constant folding introduced non-standard ops (%s); keeping the unfolded "
                    "graph", sorted(domains))
        return model
    # onnxruntime lists every domain it knows; keep the model's own opset imports
    del folded.opset_import[:]
    folded.opset_import.extend(model.opset_import)
    folded.ir_version = model.ir_version
    folded.producer_name, folded.producer_version = model.producer_name, model.producer_version
    log.debug("constant folding: %.1f MB -> %.1f MB", model.ByteSize() / 2**20,
              folded.ByteSize() / 2**20)
    return folded


def _graph_io(model) -> tuple[dict, dict]:
    def shape(v):
        return [d.dim_value if d.HasField("dim_value") else -1
                for d in v.type.tensor_type.shape.dim]
    return ({v.name: shape(v) for v in model.graph.input},
            {v.name: shape(v) for v in model.graph.output})


def _set_static_output_shape(model, name: str, shape: Sequence[int]) -> None:
    """Write the output's full shape (batch symbolic) when tracing left dims unknown."""
    for v in model.graph.output:
        if v.name != name:
            continue
        dims = v.type.tensor_type.shape.dim
        if len(dims) != len(shape):
            del dims[:]
            for _ in shape:
                dims.add()
        for d, s in zip(dims, shape):
            if s == -1:
                d.dim_param = BATCH_AXIS
            else:
                d.dim_value = int(s)


def _ort_session(model, threads: int = 0):
    so = ort.SessionOptions()
    so.log_severity_level = 3
    if threads:
        so.intra_op_num_threads = threads
    return ort.InferenceSession(model.SerializeToString(), sess_options=so,
                                providers=["CPUExecutionProvider"])


def parity_inputs(config: GeneratorConfig, batch: int, seed: int) -> dict[str, np.ndarray]:
    """Fixed inputs of the parity check.

    Args:
        config: the generator's sizes.
        batch: N.
        seed: seed of the draws (the same seed and batch give the same arrays).

    Returns:
        ``{"z": [N, z_dim], "z_rows": [N * num_ws, z_dim], "noise_00": [N, 1, r, r], ...}``
        float32; ``z_rows`` are mapped to W+ with one independent w per row (style mixing on
        every row, so each row of W+ matters).
    """
    rng = np.random.default_rng([seed, batch])
    out = {"z": rng.standard_normal((batch, config.z_dim)).astype(np.float32),
           "z_rows": rng.standard_normal((batch * config.num_ws, config.z_dim)).astype(np.float32)}
    for i, s in enumerate(config.noise_shapes):
        out[noise_name(i)] = rng.standard_normal((batch,) + s[1:]).astype(np.float32)
    return out


def _measure_parity(G: Generator, mapping_sess, synthesis_sess, batches, seed: int) -> dict:
    cfg = G.config
    res = {"mapping": {}, "synthesis": {}, "max_abs_value": 0.0}
    names = [noise_name(i) for i in range(cfg.num_layers)]
    for b in batches:
        x = parity_inputs(cfg, b, seed)
        with torch.no_grad():
            w_ref = G.mapping(torch.from_numpy(x["z"])).numpy()
            w_plus = G.mapping(torch.from_numpy(x["z_rows"])).reshape(b, cfg.num_ws, cfg.w_dim)
            noise = [torch.from_numpy(x[n]) for n in names]
            maps_ref = G.synthesis(w_plus, noise).numpy()  # [N, C, R, R], torch default (fused)
        w_ort = mapping_sess.run(None, {"z": x["z"]})[0]
        feeds = {"w_plus": w_plus.numpy(), **{n: x[n] for n in names}}
        maps_ort = synthesis_sess.run(None, feeds)[0]
        if w_ort.shape != w_ref.shape or maps_ort.shape != maps_ref.shape:
            raise ModelError(f"parity at batch {b}: onnxruntime gives shapes {w_ort.shape}, "
                             f"{maps_ort.shape}; torch {w_ref.shape}, {maps_ref.shape}")
        res["mapping"][str(b)] = float(np.max(np.abs(w_ort - w_ref)))
        res["synthesis"][str(b)] = float(np.max(np.abs(maps_ort - maps_ref)))
        res["max_abs_value"] = max(res["max_abs_value"], float(np.max(np.abs(maps_ref))))
        log.info("parity at batch %d: mapping %.2e, synthesis %.2e (max abs value %.3g)", b,
                 res["mapping"][str(b)], res["synthesis"][str(b)], float(np.max(np.abs(maps_ref))))
    return res


def _w_stats(G: Generator, latents: dict, seed: int) -> tuple[dict[str, np.ndarray], list[str]]:
    cfg = G.config
    w_avg = G.w_avg.detach().to(torch.float32).numpy().copy()  # [w_dim]
    gen = torch.Generator().manual_seed(int(seed))
    with torch.no_grad():
        w = G.mapping(torch.randn(W_STD_SAMPLES, cfg.z_dim, generator=gen))  # [S, w_dim]
    w_std = np.float32(np.sqrt(np.mean(np.sum((w.numpy() - w_avg) ** 2, axis=1))))
    arrays = {"w_avg": w_avg, "w_std": np.asarray(w_std, np.float32)}
    latents = dict(latents)
    if "mean" not in latents:
        latents["mean"] = {
            "w_plus": np.repeat(w_avg[None, None, :], cfg.num_ws, axis=1).astype(np.float32),
            "noise": [np.zeros(s, np.float32) for s in cfg.noise_shapes]}
    for name in sorted(latents):
        arrays[f"{name}.w_plus"] = np.asarray(latents[name]["w_plus"], np.float32)
        for i, nz in enumerate(latents[name]["noise"]):
            arrays[f"{name}.{noise_name(i)}"] = np.asarray(nz, np.float32)
    return arrays, sorted(latents)


def _metadata(manifest: dict, graph: str) -> dict[str, str]:
    keys = ("format", "format_version", "name", "model_sha256", "resolution", "img_channels",
            "z_dim", "w_dim", "num_ws", "noise", "channel_layout", "clamps", "opset",
            "producer", "parity", "created")
    meta = {k: manifest[k] if isinstance(manifest[k], str) else json.dumps(manifest[k])
            for k in keys if k in manifest}
    meta["graph"] = graph
    return meta


def _set_metadata(model, meta: Mapping[str, str]) -> None:
    del model.metadata_props[:]
    for k, v in meta.items():
        p = model.metadata_props.add()
        p.key, p.value = k, v


def _save_onnx(model, path: Path) -> None:
    onnx.save_model(model, str(path))


PROG = "mgan-export"


def bundle_files(folder: Path) -> list[str] | None:
    """The files mgan-export wrote in a bundle folder (the manifest and those it lists), or
    None when the folder is not a bundle. Bundles carry no owner file: the manifest is one."""
    try:
        man = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not (isinstance(man, dict) and man.get("format") == BUNDLE_FORMAT
            and isinstance(man.get("files"), dict)):
        return None
    return [MANIFEST, *[str(f) for f in man["files"]]]


def _prepare_out(out_dir: Path, force: bool, inputs=()) -> str:
    if out_dir.exists() or out_dir.is_symlink():
        if not force:
            raise ModelError(f"{out_dir}: already exists (replacing it needs "
                             "force=True)")
        if not out_dir.is_dir() or (any(out_dir.iterdir()) and bundle_files(out_dir) is None
                                    and owner(out_dir) is None):
            raise ModelError(f"{out_dir}: exists and is not a model bundle; not replacing it")
    if not out_dir.parent.is_dir():
        raise ModelError(f"{out_dir.parent}: output folder's parent does not exist")
    # a bundle with files mgan-export did not write is refused, naming them
    return check_target(out_dir, PROG, force=force, inputs=inputs, error=ModelError,
                        legacy=bundle_files)


def _declared_graphs(cfg: GeneratorConfig) -> tuple[list[dict], dict]:
    """The noise inputs ``[{"name", "shape"}]`` and the manifest's ``graphs`` record (file,
    inputs and outputs of each graph, batch -1)."""
    noise_decl = [{"name": noise_name(i), "shape": [-1, 1, r, r]}
                  for i, r in enumerate(cfg.layer_resolutions)]
    graphs = {
        "mapping": {"file": MAPPING_FILE, "inputs": {"z": [-1, cfg.z_dim]},
                    "outputs": {"w": [-1, cfg.w_dim]}},
        "synthesis": {"file": SYNTHESIS_FILE,
                      "inputs": {"w_plus": [-1, cfg.num_ws, cfg.w_dim],
                                 **{d["name"]: d["shape"] for d in noise_decl}},
                      "outputs": {"maps": [-1, cfg.img_channels, cfg.resolution,
                                           cfg.resolution]}},
    }
    graphs["synthesis_tileable"] = {**graphs["synthesis"], "file": SYNTHESIS_TILEABLE_FILE}
    return noise_decl, graphs


def _trace_graphs(G: Generator, W: Generator, graphs: Mapping, opset: int) -> dict:
    """Trace the mapping, the (unfused) synthesis and the synthesis with circular padding
    (of ``W``, :func:`_wrapped`) to ONNX and check their inputs and outputs against ``graphs``
    (:func:`_declared_graphs`); returns ``{key: model}``."""
    cfg = G.config
    noise_names = [noise_name(i) for i in range(cfg.num_layers)]
    log.info("tracing mapping (z %d -> w %d)", cfg.z_dim, cfg.w_dim)
    trace_b = 2  # not 1, so that no size-1 broadcast is baked into the trace
    mapping = _trace_to_onnx(_Mapping(G), (torch.zeros(trace_b, cfg.z_dim),), ["z"], "w",
                             opset, dynamic=True)
    log.info("tracing synthesis (%d px, %d noise inputs, unfused modulated conv)",
             cfg.resolution, cfg.num_layers)
    syn_args = (torch.zeros(trace_b, cfg.num_ws, cfg.w_dim),
                *[torch.zeros((trace_b,) + s[1:]) for s in cfg.noise_shapes])
    models = {"mapping": mapping}
    for key, gen in (("synthesis", G), ("synthesis_tileable", W)):
        models[key] = _trace_to_onnx(_Synthesis(gen), syn_args, ["w_plus", *noise_names],
                                     "maps", opset, dynamic=True)
        _set_static_output_shape(models[key], "maps", graphs[key]["outputs"]["maps"])
    _set_static_output_shape(mapping, "w", graphs["mapping"]["outputs"]["w"])
    for key, model in models.items():
        ins, outs = _graph_io(model)
        g = graphs[key]
        if ins != g["inputs"] or outs != g["outputs"]:
            raise ModelError(f"exported {key} graph has inputs {ins} and outputs {outs}; "
                             f"expected {g['inputs']} and {g['outputs']}")
    return models


def _wrapped(G: Generator) -> Generator:
    """A copy of ``G`` with every padding circular (its maps tile)."""
    return set_wrap(copy.deepcopy(G))


def _checked_parity(G: Generator, W: Generator, models: Mapping, opts: ExportOptions) -> dict:
    """The manifest's ``parity`` record of onnxruntime against torch eager (the tileable
    synthesis against ``W``, the wrapped generator); raises :class:`ModelError` when the error is
    above ``opts.tolerance`` (or not finite)."""
    mapping = _ort_session(models["mapping"])
    par = _measure_parity(G, mapping, _ort_session(models["synthesis"]),
                          opts.parity_batches, opts.seed)
    tiled = _measure_parity(W, mapping, _ort_session(models["synthesis_tileable"]),
                            opts.parity_batches, opts.seed)
    par["synthesis_tileable"] = tiled["synthesis"]
    max_err = max([*par["mapping"].values(), *par["synthesis"].values(),
                   *tiled["synthesis"].values()])
    if not np.isfinite(max_err) or max_err > opts.tolerance:
        raise ModelError(f"parity check failed: onnxruntime differs from torch by {max_err:.3g} "
                         f"(tolerance {opts.tolerance:g}; mapping {par['mapping']}, synthesis "
                         f"{par['synthesis']}, tileable {tiled['synthesis']}); nothing written")
    return {"max_abs_error": max_err, "tolerance": opts.tolerance,
            "batches": list(opts.parity_batches), "seed": opts.seed,
            "mapping": par["mapping"], "synthesis": par["synthesis"],
            "synthesis_tileable": par["synthesis_tileable"],
            "max_abs_value": max(par["max_abs_value"], tiled["max_abs_value"]),
            "reference": "torch eager fp32 (fused modulated conv), CPUExecutionProvider"}


def _write_bundle(folder: Path, manifest: dict, models: Mapping, w_arrays: Mapping) -> None:
    """Write the graphs (with their metadata and digests), ``w_stats.npz`` and, last, the
    manifest (completed with the files' sha256 and its own digest) into ``folder``."""
    graphs = manifest["graphs"]
    for key, model in models.items():
        path = folder / graphs[key]["file"]
        meta = _metadata(manifest, key)
        _set_metadata(model, meta)
        _save_onnx(model, path)
        # the digest leaves the metadata out: it can be written into the metadata itself
        graphs[key]["sha256"] = meta["graph_sha256"] = graph_digest(path)
        _set_metadata(model, meta)
        _save_onnx(model, path)
    buf = io.BytesIO()
    np.savez(buf, **w_arrays)
    (folder / W_STATS_FILE).write_bytes(buf.getvalue())
    manifest["files"] = {f: sha256_file(folder / f)
                         for f in [*(g["file"] for g in graphs.values()), W_STATS_FILE]}
    manifest["manifest_sha256"] = manifest_digest(manifest)
    (folder / MANIFEST).write_text(json.dumps(manifest, indent=2, allow_nan=False) + "\n",
                                   encoding="utf-8")


# ---------------------------------------------------------------------------------------------
# Public API


def export_bundle(
    ckpt_path_or_generator,
    out_dir: str | os.PathLike,
    *,
    name: str | None = None,
    opset: int = 17,
    tolerance: float = 1e-4,
    seed: int = 0,
    latents: Mapping[str, Mapping[str, Any]] | None = None,
    clamps: Clamps = PAPER_CLAMPS,
    force: bool = False,
) -> dict:
    """Export a generator into a model bundle folder.

    Args:
        ckpt_path_or_generator: a checkpoint path (ours or the authors' ``materialgan.pth``;
            its G_ema weights and its named ``latents`` are exported) or a
            :class:`~mgan_training.networks.Generator`.
        out_dir: the bundle folder to create; its parent must exist.
        name: bundle name (default: the folder name of ``out_dir``).
        opset: ONNX opset (17).
        tolerance: max abs error of onnxruntime vs torch eager accepted (mapping and maps).
        seed: seed of the parity inputs and of the w_std samples.
        latents: extra named initial latents ``{name: {"w_plus": [N, num_ws, w_dim],
            "noise": [num_layers x [N, 1, r, r]]}}`` (torch or numpy), added to (and
            overriding) the checkpoint's; "mean" (w_avg on every row, zero noise) is added
            when absent.
        clamps: value ranges the runtime applies to the maps (recorded in the manifest).
        force: replace an existing bundle at ``out_dir``.

    Returns:
        The manifest (as written to ``manifest.json``).

    Raises:
        CheckpointError: missing, truncated or other-architecture checkpoint.
        ModelError: ``out_dir`` exists (without ``force``), bad latents or options, a graph
            ``onnx.checker`` rejects, or parity worse than ``tolerance``. Nothing is written.
    """
    opts = ExportOptions(opset=opset, tolerance=float(tolerance), seed=int(seed),
                         clamps=clamps, force=force)
    out_dir = Path(out_dir)
    source = ckpt_path_or_generator if isinstance(ckpt_path_or_generator, (str, os.PathLike)) \
        else None
    mode = _prepare_out(out_dir, opts.force, [source])
    t0 = time.perf_counter()
    G, ckpt_latents, source_record = _resolve_generator(ckpt_path_or_generator)
    cfg = G.config
    name = name or out_dir.name
    if not name or not name.strip():
        raise ModelError("bundle name is empty")
    named = _np_latents({**ckpt_latents, **dict(latents or {})}, cfg)

    noise_decl, graphs = _declared_graphs(cfg)
    W = _wrapped(G)     # one copy with circular padding, traced and checked
    models = _trace_graphs(G, W, graphs, opts.opset)
    log.info("graphs traced in %.1f s; comparing onnxruntime with torch", time.perf_counter() - t0)
    parity = _checked_parity(G, W, models, opts)

    w_arrays, latent_names = _w_stats(G, named, opts.seed)
    manifest = {
        "format": BUNDLE_FORMAT,
        "format_version": BUNDLE_VERSION,
        "name": name,
        "model_sha256": weights_digest(G.state_dict()),
        "resolution": cfg.resolution,
        "img_channels": cfg.img_channels,
        "z_dim": cfg.z_dim,
        "w_dim": cfg.w_dim,
        "num_ws": cfg.num_ws,
        "noise": noise_decl,
        "channel_layout": {k: list(v) for k, v in CHANNEL_LAYOUT.items()},
        "maps": {"range": [-1.0, 1.0], "gamma": GAMMA, "clamped": False},
        "clamps": opts.clamps.to_dict(),
        "generator_config": cfg.to_dict(),
        "graphs": graphs,
        "w_stats": {"file": W_STATS_FILE, "latents": latent_names,
                    "w_std_samples": W_STD_SAMPLES},
        "opset": opts.opset,
        "producer": _producer(opts.opset),
        "source_checkpoint": source_record,
        "parity": parity,
        "created": datetime.now(timezone.utc).replace(microsecond=0).isoformat(),
    }

    with staged_output(out_dir, PROG, mode, owner_file=False) as tmp:
        _write_bundle(tmp, manifest, models, w_arrays)
        Model.load(tmp, providers=["CPUExecutionProvider"])  # the runtime accepts what we wrote
    log.info("wrote bundle %s (%s, parity %.2e) in %.1f s", out_dir, name,
             parity["max_abs_error"], time.perf_counter() - t0)
    return manifest
