"""Model bundles: a generator exported to ONNX, loaded with onnxruntime (no torch).

A bundle is a folder (written by ``mgan-export``)::

    manifest.json    the authority: nothing is guessed from shapes (schema below)
    mapping.onnx     z [N, z_dim] -> w [N, w_dim]
    synthesis.onnx   w_plus [N, num_ws, w_dim], noise_00 ... [N, 1, r, r] -> maps [N, 9, R, R]
    synthesis_tileable.onnx   optional: the same with every padding circular (maps that tile)
    w_stats.npz      w_avg [w_dim]; named initial latents: "<name>.w_plus" [1, num_ws, w_dim]
                     and "<name>.noise_00" ... [1, 1, r, r] (e.g. mean, low_roughness)

``manifest.json`` keys: ``format`` ("mgan-bundle"), ``format_version``, ``name``,
``model_sha256`` (digest of the generator weights, shared with latent.npz), ``resolution``,
``img_channels``, ``z_dim``, ``w_dim``, ``num_ws``, ``noise`` (list of ``{"name", "shape"}``
with the batch axis as -1), ``channel_layout``, ``clamps``, ``graphs`` (``{"mapping": {"file",
"inputs", "outputs"}, "synthesis": {...}}`` and optionally ``"synthesis_tileable"``, shapes
with -1 for dynamic axes), ``w_stats``
(``{"file", "latents"}``), ``files`` (``{file: sha256}``), ``opset``, ``producer``
(versions), ``parity`` (``{"max_abs_error", "tolerance", "batches"}``), ``created``.

Provenance: ``manifest_sha256`` is the digest of the manifest itself (:func:`manifest_digest`:
canonical JSON without that key), so an edited manifest is refused. Each graph entry carries
``sha256``, the digest of the graph without its metadata (:func:`graph_digest`), recomputed at
load; the exporter writes the same digest and ``model_sha256`` into each graph's
``metadata_props``, so that a graph altered and re-hashed in ``files`` is refused, and so is a
graph taken from another bundle. File names are plain names inside the bundle folder.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import MapsError, ModelError
from .fileio import read_json, sha256_file
from .latent import Latent, check_compatible, is_wrapped, noise_name
from .maps import CHANNEL_LAYOUT, NUM_CHANNELS, Clamps, clamp

log = logging.getLogger(__name__)

BUNDLE_FORMAT = "mgan-bundle"
BUNDLE_VERSION = 1
MANIFEST = "manifest.json"
REQUIRED_KEYS = ("format", "format_version", "name", "model_sha256", "resolution",
                 "img_channels", "z_dim", "w_dim", "num_ws", "noise", "clamps", "graphs",
                 "w_stats", "files", "manifest_sha256")
ONNX_METADATA_FIELD = 14        # ModelProto.metadata_props: left out of graph_digest
GRAPHS = ("mapping", "synthesis")
OPTIONAL_GRAPHS = ("synthesis_tileable",)   # the synthesis with circular padding


def graph_keys(man: dict) -> list[str]:
    """The graphs of a manifest: mapping, synthesis, and the optional ones it lists."""
    graphs = man.get("graphs")
    extra = [k for k in OPTIONAL_GRAPHS if isinstance(graphs, dict) and k in graphs]
    return [*GRAPHS, *extra]


def manifest_digest(man: dict) -> str:
    """SHA-256 of a manifest as canonical JSON (sorted keys, no spaces), without its own
    ``manifest_sha256`` entry."""
    body = {k: v for k, v in man.items() if k != "manifest_sha256"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    value, shift = 0, 0
    while True:
        if pos >= len(data) or shift > 63:
            raise ValueError("truncated varint")
        b = data[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, pos
        shift += 7


def graph_digest(path: str | os.PathLike) -> str:
    """SHA-256 of an ONNX file's top-level protobuf fields except ``metadata_props``: the graph,
    its weights and opsets, unchanged when only the metadata is rewritten.

    Raises:
        ModelError: not a protobuf message (truncated or another kind of file).
    """
    data = Path(path).read_bytes()
    h = hashlib.sha256()
    pos = 0
    try:
        while pos < len(data):
            start = pos
            key, pos = _varint(data, pos)
            field, wire = key >> 3, key & 7
            if wire == 0:
                _, pos = _varint(data, pos)
            elif wire == 1:
                pos += 8
            elif wire == 2:
                n, pos = _varint(data, pos)
                pos += n
            elif wire == 5:
                pos += 4
            else:
                raise ValueError(f"wire type {wire}")
            if pos > len(data):
                raise ValueError("truncated field")
            if field != ONNX_METADATA_FIELD:
                h.update(data[start:pos])
    except ValueError as e:
        raise ModelError(f"{path}: not an ONNX graph ({e})") from None
    return h.hexdigest()


def _plain_name(name) -> bool:
    """A file name that stays inside the bundle folder (no folders, no '..')."""
    return (isinstance(name, str) and name not in ("", ".", "..") and "/" not in name
            and "\\" not in name and "\0" not in name and not os.path.isabs(name)
            and ":" not in name)


def read_manifest(bundle: str | os.PathLike) -> dict:
    """Read and validate ``manifest.json`` of a bundle (not the graphs)."""
    bundle = Path(bundle)
    path = bundle / MANIFEST
    if not bundle.is_dir():
        raise ModelError(f"{bundle}: model bundle folder not found")
    if not path.is_file():
        raise ModelError(f"{bundle}: not a model bundle (no {MANIFEST})")
    man = read_json(path, ModelError)
    if not isinstance(man, dict) or man.get("format") != BUNDLE_FORMAT:
        raise ModelError(f"{path}: not an mgan model bundle (format "
                         f"{man.get('format') if isinstance(man, dict) else None!r})")
    version = man.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise ModelError(f"{path}: format_version must be an integer, found {version!r}")
    if version > BUNDLE_VERSION:
        raise ModelError(f"{path}: bundle format version {version} is newer than this toolkit "
                         f"reads ({BUNDLE_VERSION}); upgrade the toolkit")
    missing = [k for k in REQUIRED_KEYS if k not in man]
    if missing == ["manifest_sha256"]:
        raise ModelError(f"{path}: has no manifest_sha256 (written by an older mgan-export, or "
                         f"edited): export the bundle again")
    if missing:
        raise ModelError(f"{path}: manifest lacks {missing}")
    got = manifest_digest(man)
    if man["manifest_sha256"] != got:
        raise ModelError(f"{path}: manifest.json was edited after export (digest {got[:12]}..., "
                         f"manifest_sha256 says {str(man['manifest_sha256'])[:12]}...)")
    _check_manifest_values(path, man)
    return man


def _check_manifest_values(path: Path, man: dict) -> None:
    """Types and cross-references of the manifest (everything later code relies on)."""
    def fail(what):
        raise ModelError(f"{path}: {what}")

    for key in ("resolution", "img_channels", "z_dim", "w_dim", "num_ws"):
        if not isinstance(man[key], int) or man[key] < 1:
            fail(f"{key} must be a positive integer, found {man[key]!r}")
    if man["img_channels"] != NUM_CHANNELS:
        fail(f"img_channels is {man['img_channels']}, this toolkit's maps have "
             f"{NUM_CHANNELS}")
    layout = man.get("channel_layout")
    if layout is not None and layout != CHANNEL_LAYOUT:
        fail(f"channel_layout {layout} differs from this toolkit's {CHANNEL_LAYOUT}")
    noise = man["noise"]
    if not isinstance(noise, list) or not all(
            isinstance(n, dict) and isinstance(n.get("name"), str)
            and isinstance(n.get("shape"), list) and len(n["shape"]) == 4 for n in noise):
        fail("noise must be a list of {name, shape [N, 1, r, r]}")
    if [n["name"] for n in noise] != [noise_name(i) for i in range(len(noise))]:
        fail(f"noise inputs must be named noise_00 ... in order, found "
             f"{[n['name'] for n in noise]}")
    try:
        Clamps.from_dict(man["clamps"])
    except MapsError as e:
        fail(f"{e} (clamps must map albedo/normal/roughness/specular to [lo, hi] with "
             f"-1 <= lo < hi <= 1)")
    graphs = man["graphs"]
    keys = graph_keys(man)
    for key in keys:
        g = graphs.get(key) if isinstance(graphs, dict) else None
        if not (isinstance(g, dict) and isinstance(g.get("file"), str)
                and isinstance(g.get("inputs"), dict) and isinstance(g.get("outputs"), dict)):
            fail(f"graphs.{key} must give file, inputs and outputs")
    ws = man["w_stats"]
    if not (isinstance(ws, dict) and isinstance(ws.get("file"), str)):
        fail("w_stats must give its file")
    files = man["files"]
    needed = [*(graphs[k]["file"] for k in keys), ws["file"]]
    if not isinstance(files, dict) or any(f not in files for f in needed):
        fail(f"files must list the sha256 of {needed}")
    bad = [f for f in [*needed, *files] if not _plain_name(f)]
    if bad:
        fail(f"file names must be plain names inside the bundle, found {bad[0]!r}")
    for key in keys:
        if not (isinstance(graphs[key].get("sha256"), str) and len(graphs[key]["sha256"]) == 64):
            fail(f"graphs.{key} must give the sha256 of the graph (graph_digest)")
    # the graphs' declared shapes follow from the sizes (resolution included)
    n_ws, w_dim, res = man["num_ws"], man["w_dim"], man["resolution"]
    want = {
        ("mapping", "inputs"): {"z": [-1, man["z_dim"]]},
        ("mapping", "outputs"): {"w": [-1, w_dim]},
        ("synthesis", "inputs"): {"w_plus": [-1, n_ws, w_dim],
                                  **{n["name"]: n["shape"] for n in noise}},
        ("synthesis", "outputs"): {"maps": [-1, man["img_channels"], res, res]},
    }
    for key in keys[len(GRAPHS):]:                 # the tileable synthesis: the same shapes
        want[(key, "inputs")] = want[("synthesis", "inputs")]
        want[(key, "outputs")] = want[("synthesis", "outputs")]
    for (key, side), shapes in want.items():
        if graphs[key][side] != shapes:
            fail(f"graphs.{key}.{side} {graphs[key][side]} do not follow from the manifest's "
                 f"sizes (resolution {res}, num_ws {n_ws}, w_dim {w_dim}, noise): expected "
                 f"{shapes}")
    for n in noise:
        r = n["shape"][-1]
        if n["shape"][:2] != [-1, 1] or n["shape"][2] != r or not 1 <= r <= res:
            fail(f"{n['name']}: shape must be [-1, 1, r, r] with r <= resolution {res}, found "
                 f"{n['shape']}")


def verify_files(bundle: Path, man: dict) -> None:
    """Every file listed in the manifest exists and has its recorded sha256."""
    for name, digest in man["files"].items():
        p = bundle / name
        if not p.is_file():
            raise ModelError(f"{bundle}: {name} is missing")
        got = sha256_file(p)
        if got != digest:
            raise ModelError(f"{bundle}: {name} was altered (sha256 {got[:12]}..., manifest "
                             f"says {digest[:12]}...)")
    for key in graph_keys(man):
        g = man["graphs"][key]
        got = graph_digest(bundle / g["file"])
        if got != g["sha256"]:
            raise ModelError(f"{bundle}: {g['file']} is not the graph the manifest describes "
                             f"(graph digest {got[:12]}..., manifest says {g['sha256'][:12]}...)")


def _check_graph_metadata(path: Path, sess, man: dict, key: str) -> None:
    """The exporter's ``metadata_props`` tie a graph to its bundle: its own digest and the
    weights digest (``model_sha256``) must be the manifest's."""
    meta = sess.get_modelmeta().custom_metadata_map
    for field, want in (("graph_sha256", man["graphs"][key]["sha256"]),
                        ("model_sha256", man["model_sha256"])):
        if field in meta and meta[field] != want:
            raise ModelError(f"{path}: its metadata says {field} {meta[field][:12]}..., the "
                             f"manifest {want[:12]}...: a graph of another bundle or model")


def choose_providers(providers=None) -> list[str]:
    """Execution providers: the argument, else ``MGAN_PROVIDERS`` (comma-separated), else
    what this onnxruntime build offers (CUDA before CPU)."""
    # onnxruntime takes 0.03-0.1 s to import (python -X importtime, 2-core EPYC): loaded where
    # a session is made, not by what only reads a manifest (mgan-export, mgan-render SOURCE)
    import onnxruntime as ort
    available = ort.get_available_providers()
    if providers is None:
        env = os.environ.get("MGAN_PROVIDERS", "").strip()
        providers = [p.strip() for p in env.split(",") if p.strip()] if env else None
    if providers is None:
        order = ["CUDAExecutionProvider", "CPUExecutionProvider"]
        providers = [p for p in order if p in available] or available
    unknown = [p for p in providers if p not in available]
    if unknown:
        raise ModelError(f"execution providers {unknown} are not available in this onnxruntime "
                         f"(available: {available})")
    return list(providers)


SMALL_GRAPH_BYTES = 16 * 2**20      # synthesis graphs up to this size get the small-model options


@dataclass(frozen=True)
class SessionOptions:
    """onnxruntime settings of a loaded model."""

    threads: int = 0                 # intra-op threads; 0 = onnxruntime's default (all cores)
    graph_optimization: str = "all"  # disable | basic | extended | all
    spinning: bool = True            # idle intra-op threads spin-wait (onnxruntime's default)

    @classmethod
    def for_model(cls, synthesis_bytes: int) -> SessionOptions:
        """For a small graph (up to :data:`SMALL_GRAPH_BYTES`, such as the default bundle) one
        thread and basic optimization; for larger ones onnxruntime's thread count and full
        optimization; never spin-waiting. The choice comes from ``bench/runtime.py --cli``
        (numbers in docs/benchmarks.md, "Other measured choices")."""
        if synthesis_bytes <= SMALL_GRAPH_BYTES:
            return cls(threads=1, graph_optimization="basic", spinning=False)
        return cls(threads=0, graph_optimization="all", spinning=False)


class Model:
    """A generator bundle with onnxruntime sessions for ``mapping`` and ``synthesis``."""

    def __init__(self, bundle: Path, manifest: dict, sessions: dict, w_stats: dict,
                 providers: list[str]):
        self.bundle = bundle
        self.manifest = manifest
        self._sessions = sessions
        self._w_stats = w_stats
        self.providers = providers

    # -- loading ------------------------------------------------------------------------------

    @classmethod
    def load(cls, bundle: str | os.PathLike, providers=None,
             options: SessionOptions | None = None) -> Model:
        """Load and validate a bundle: one onnxruntime session per graph.

        Args:
            bundle: the bundle folder.
            providers: onnxruntime execution providers (see :func:`choose_providers`).
            options: threads, graph optimization level, spinning (default:
                :meth:`SessionOptions.for_model` of the synthesis graph's size).

        Raises:
            ModelError: missing or altered file, newer format, graph inputs that disagree with
                the manifest, unavailable provider.
        """
        import onnxruntime as ort  # start-up time: see choose_providers
        bundle = Path(bundle)
        man = read_manifest(bundle)
        verify_files(bundle, man)
        providers = choose_providers(providers)
        if options is None:
            syn = bundle / man["graphs"]["synthesis"]["file"]
            options = SessionOptions.for_model(syn.stat().st_size)
        so = ort.SessionOptions()
        if options.threads:
            so.intra_op_num_threads = int(options.threads)
        if not options.spinning:
            so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        levels = {"disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
                  "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
                  "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
                  "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}
        if options.graph_optimization not in levels:
            raise ModelError(f"graph optimization must be one of {sorted(levels)}, found "
                             f"{options.graph_optimization!r}")
        so.graph_optimization_level = levels[options.graph_optimization]
        so.log_severity_level = 3
        sessions = {}
        for key in graph_keys(man):
            g = man["graphs"][key]
            path = bundle / g["file"]
            try:
                sess = ort.InferenceSession(str(path), sess_options=so, providers=providers)
            except Exception as e:  # onnxruntime raises its own exception types
                raise ModelError(f"{path}: onnxruntime cannot load it ({e})") from None
            _check_graph_io(path, sess, g)
            _check_graph_metadata(path, sess, man, key)
            sessions[key] = sess
        w_path = bundle / man["w_stats"]["file"]
        try:
            with np.load(w_path, allow_pickle=False) as z:
                w_stats = {k: z[k] for k in z.files}
        except Exception as e:
            raise ModelError(f"{w_path}: unreadable ({e})") from None
        if "w_avg" not in w_stats or w_stats["w_avg"].shape != (man["w_dim"],):
            raise ModelError(f"{w_path}: expected w_avg of shape [{man['w_dim']}]")
        got = sessions["synthesis"].get_providers()
        log.info("model %s: providers %s", man["name"], got)
        return cls(bundle, man, sessions, w_stats, got)

    # -- properties ---------------------------------------------------------------------------

    @property
    def name(self) -> str:
        return self.manifest["name"]

    @property
    def model_sha256(self) -> str:
        return self.manifest["model_sha256"]

    @property
    def resolution(self) -> int:
        return int(self.manifest["resolution"])

    @property
    def z_dim(self) -> int:
        return int(self.manifest["z_dim"])

    @property
    def w_dim(self) -> int:
        return int(self.manifest["w_dim"])

    @property
    def num_ws(self) -> int:
        return int(self.manifest["num_ws"])

    @property
    def noise_names(self) -> list[str]:
        return [n["name"] for n in self.manifest["noise"]]

    @property
    def noise_shapes(self) -> list[tuple[int, int, int]]:
        """Per-item noise shapes ``(1, r, r)`` in layer order."""
        return [tuple(int(s) for s in n["shape"][1:]) for n in self.manifest["noise"]]

    @property
    def clamps(self) -> Clamps:
        return Clamps.from_dict(self.manifest["clamps"])

    @property
    def w_avg(self) -> np.ndarray:
        return self._w_stats["w_avg"].astype(np.float32)

    @property
    def latent_names(self) -> list[str]:
        return list(self.manifest["w_stats"].get("latents", []))

    @property
    def has_tileable(self) -> bool:
        """Does the bundle have the synthesis with circular padding (maps that tile)?"""
        return "synthesis_tileable" in self._sessions

    # -- inference ----------------------------------------------------------------------------

    def mapping(self, z: np.ndarray) -> np.ndarray:
        """z ``[N, z_dim]`` -> w ``[N, w_dim]`` (float32)."""
        z = np.ascontiguousarray(z, np.float32)
        if z.ndim != 2 or z.shape[1] != self.z_dim:
            raise ModelError(f"mapping: z must be [N, {self.z_dim}], found {list(z.shape)}")
        return self._sessions["mapping"].run(None, {"z": z})[0]

    def synthesis(self, w_plus: np.ndarray, noise, tileable: bool = False) -> np.ndarray:
        """W+ ``[N, num_ws, w_dim]`` and noise (list in layer order, or dict by name) -> maps
        ``[N, 9, R, R]`` (raw generator output, not clamped); ``tileable``: through the
        synthesis with circular padding, whose maps tile."""
        if tileable and not self.has_tileable:
            raise ModelError(f"model {self.name}: the bundle has no tileable synthesis graph "
                             f"(synthesis_tileable.onnx); export it again with mgan-export")
        w_plus = np.ascontiguousarray(w_plus, np.float32)
        if w_plus.ndim != 3 or w_plus.shape[1:] != (self.num_ws, self.w_dim):
            raise ModelError(f"synthesis: w_plus must be [N, {self.num_ws}, {self.w_dim}], "
                             f"found {list(w_plus.shape)}")
        if isinstance(noise, dict):
            noise = [noise[k] for k in self.noise_names]
        if len(noise) != len(self.noise_names):
            raise ModelError(f"synthesis: {len(self.noise_names)} noise inputs expected, "
                             f"found {len(noise)}")
        feeds = {"w_plus": w_plus}
        n = w_plus.shape[0]
        for name, shape, arr in zip(self.noise_names, self.noise_shapes, noise):
            arr = np.asarray(arr, np.float32)
            if arr.shape[1:] != shape:
                raise ModelError(f"synthesis: {name} must be [N, {', '.join(map(str, shape))}]"
                                 f", found {list(arr.shape)}")
            feeds[name] = np.ascontiguousarray(np.broadcast_to(arr, (n,) + shape))
        return self._sessions["synthesis_tileable" if tileable else "synthesis"].run(None,
                                                                                   feeds)[0]

    def decode_latent(self, lat: Latent, clamps: Clamps | None = None) -> np.ndarray:
        """Maps ``[N, 9, R, R]`` of a latent, clamped once: with ``clamps`` (those the latent
        was fitted with, say), else the model's."""
        self.check_latent(lat)
        return clamp(self.synthesis(lat.w_plus, lat.noise, tileable=is_wrapped(lat)),
                     self.clamps if clamps is None else clamps)

    def check_latent(self, lat: Latent, where: str = "latent") -> None:
        check_compatible(lat, num_ws=self.num_ws, w_dim=self.w_dim,
                         noise_shapes=self.noise_shapes, model_sha256=self.model_sha256,
                         model=f"model {self.name}", where=where)
        if is_wrapped(lat) and not self.has_tileable:
            raise ModelError(f"{where}: made through the generator with circular padding "
                             f"(--tileable), and model {self.name}'s bundle has no such graph "
                             f"(its synthesis pads with zeros and would decode other maps): use "
                             f"the maps stored in the latent (leave out --model), or export the "
                             f"bundle again")

    def zero_noise(self, n: int = 1) -> list[np.ndarray]:
        return [np.zeros((n,) + s, np.float32) for s in self.noise_shapes]

    def random_noise(self, rng: np.random.Generator, n: int = 1) -> list[np.ndarray]:
        return [rng.standard_normal((n,) + s).astype(np.float32) for s in self.noise_shapes]

    def initial_latent(self, name: str) -> Latent:
        """A named initial latent of the bundle (``mean``, ``low_roughness``, ...)."""
        key = f"{name}.w_plus"
        if key not in self._w_stats:
            raise ModelError(f"model {self.name}: no initial latent {name!r} "
                             f"(has {self.latent_names})")
        noise = [self._w_stats.get(f"{name}.{noise_name(i)}", np.zeros((1,) + s, np.float32))
                 for i, s in enumerate(self.noise_shapes)]
        return Latent(self._w_stats[key], noise, model=self.name,
                      model_sha256=self.model_sha256)

    def w_plus_from_z(self, z: np.ndarray, truncation: float = 1.0) -> np.ndarray:
        """Map z ``[N, z_dim]`` to W+ ``[N, num_ws, w_dim]`` with truncation towards w_avg."""
        w = self.mapping(z)
        w = self.w_avg + truncation * (w - self.w_avg)
        return np.repeat(w[:, None, :], self.num_ws, axis=1).astype(np.float32)


def _check_graph_io(path: Path, sess, graph: dict) -> None:
    """The graph's inputs and outputs have the names and shapes the manifest says."""
    for kind, declared, actual in (("input", graph["inputs"], sess.get_inputs()),
                                   ("output", graph["outputs"], sess.get_outputs())):
        got = {a.name: a.shape for a in actual}
        if set(got) != set(declared):
            raise ModelError(f"{path}: {kind}s {sorted(got)} differ from the manifest's "
                             f"{sorted(declared)}")
        for name, shape in declared.items():
            g = got[name]
            if len(g) != len(shape) or any(isinstance(a, int) and b != -1 and a != b
                                           for a, b in zip(g, shape)):
                raise ModelError(f"{path}: {kind} {name} has shape {g}, manifest says {shape}")
