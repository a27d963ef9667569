"""latent.npz: a material as a point in a generator's latent space (W+ and noise).

The file is ``np.savez_compressed`` output, read with ``allow_pickle=False``:

=================== =========================================================================
key                 content
=================== =========================================================================
``format``          ``"mgan-latent"``
``format_version``  1
``model``           name of the model (bundle or checkpoint) it belongs to
``model_sha256``    digest of the generator weights (``mgan_training.digest`` computes it,
                    the bundle manifest repeats it): a latent only means something for them
``w_plus``          float32 ``[N, num_ws, w_dim]``
``noise_00`` ...    float32 ``[N, 1, r, r]``, named exactly like the ONNX synthesis inputs
``maps``            optional float32 ``[N, 9, H, W]``: the maps it decodes to (after clamps)
``loss``            optional float: the final fitting loss
``seed``            optional int
``camera_pos``,     optional capture geometry it was fitted to: ``[V, 3]``, ``[V, 3]``, ``[3]``,
``light_pos``,      scalar (cm)
``light_power``,
``image_size``
=================== =========================================================================
"""

from __future__ import annotations

import io
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import LatentError, MapsError
from .fileio import atomic_write_bytes
from .maps import FULL_RANGE, Clamps
from .outputs import refuse_incomplete

FORMAT = "mgan-latent"
FORMAT_VERSION = 1
NOISE_KEY = re.compile(r"^noise_(\d{2})$")


def noise_name(i: int) -> str:
    """Name of the i-th noise input (``noise_00`` ...), shared with the ONNX graph."""
    return f"noise_{i:02d}"


@dataclass
class Latent:
    """A latent code with its noise, and what it was fitted to."""

    w_plus: np.ndarray                       # [N, num_ws, w_dim] float32
    noise: list[np.ndarray]                  # K arrays [N, 1, r, r] float32, layer order
    model: str = ""                          # model name
    model_sha256: str = ""                   # digest of the generator weights
    maps: np.ndarray | None = None           # [N, 9, H, W], optional
    loss: float | None = None
    seed: int | None = None
    camera_pos: np.ndarray | None = None     # [V, 3] cm
    light_pos: np.ndarray | None = None      # [V, 3] cm
    light_power: np.ndarray | None = None    # [3]
    image_size: float | None = None          # cm
    extra: dict = field(default_factory=dict)  # other arrays, kept on save

    def __post_init__(self):
        self.w_plus = np.asarray(self.w_plus, np.float32)
        self.noise = [np.asarray(n, np.float32) for n in self.noise]
        validate(self)

    @property
    def batch(self) -> int:
        return int(self.w_plus.shape[0])

    def noise_dict(self) -> dict[str, np.ndarray]:
        return {noise_name(i): n for i, n in enumerate(self.noise)}

    def has_geometry(self) -> bool:
        return self.camera_pos is not None and self.image_size is not None


def validate(lat: Latent, where: str = "latent") -> None:
    """Check shapes and values; raise :class:`LatentError` saying what is wrong."""
    w = lat.w_plus
    if w.ndim != 3:
        raise LatentError(f"{where}: w_plus must be [N, num_ws, w_dim], found {list(w.shape)}")
    if not np.all(np.isfinite(w)):
        raise LatentError(f"{where}: w_plus contains NaN or infinite values")
    for i, n in enumerate(lat.noise):
        if n.ndim != 4 or n.shape[0] != w.shape[0] or n.shape[1] != 1 or n.shape[2] != n.shape[3]:
            raise LatentError(f"{where}: {noise_name(i)} must be [{w.shape[0]}, 1, r, r], "
                              f"found {list(n.shape)}")
        if not np.all(np.isfinite(n)):
            raise LatentError(f"{where}: {noise_name(i)} contains NaN or infinite values")
    for key, shape in (("camera_pos", (-1, 3)), ("light_pos", (-1, 3)), ("light_power", (3,))):
        v = getattr(lat, key)
        if v is not None:
            v = np.asarray(v)
            if v.ndim != len(shape) or v.shape[-1] != shape[-1] or not np.all(np.isfinite(v)):
                raise LatentError(f"{where}: {key} must be finite {list(shape)}, found "
                                  f"{list(v.shape)}")
    if (lat.camera_pos is not None and lat.light_pos is not None
            and np.shape(lat.camera_pos) != np.shape(lat.light_pos)):
        raise LatentError(f"{where}: camera_pos and light_pos have different shapes")
    if lat.maps is not None:
        m = np.asarray(lat.maps)
        if m.ndim != 4 or m.shape[1] != 9 or m.shape[0] != w.shape[0]:
            raise LatentError(f"{where}: maps must be [{w.shape[0]}, 9, H, W], "
                              f"found {list(m.shape)}")
        if not np.all(np.isfinite(m)):
            raise LatentError(f"{where}: maps contain NaN or infinite values")


def check_compatible(lat: Latent, *, num_ws: int, w_dim: int, noise_shapes: list,
                     model_sha256: str | None = None, model: str = "the model",
                     where: str = "latent") -> None:
    """Raise :class:`LatentError` unless ``lat`` fits a generator of these sizes and weights.

    Args:
        noise_shapes: the model's ``[1, r, r]`` (or ``[N, 1, r, r]``) noise shapes in order.
        model_sha256: the model's weights digest; compared when both sides have one.
    """
    if lat.w_plus.shape[1:] != (num_ws, w_dim):
        raise LatentError(f"{where}: w_plus is {list(lat.w_plus.shape[1:])} per item but "
                          f"{model} takes [{num_ws}, {w_dim}]: fitted with another model?")
    want = [tuple(s)[-3:] for s in noise_shapes]
    got = [n.shape[1:] for n in lat.noise]
    if got != want:
        raise LatentError(f"{where}: noise shapes {[list(g) for g in got]} do not match "
                          f"{model}'s {[list(s) for s in want]}")
    if model_sha256 and lat.model_sha256 and model_sha256 != lat.model_sha256:
        raise LatentError(f"{where}: fitted with model {lat.model or '?'} "
                          f"(weights {lat.model_sha256[:12]}), not with {model} "
                          f"(weights {model_sha256[:12]})")


def save_latent(path: str | os.PathLike, lat: Latent) -> Path:
    """Write ``lat`` as a compressed latent.npz, atomically."""
    validate(lat)
    arrays = {
        "format": np.array(FORMAT), "format_version": np.array(FORMAT_VERSION),
        "model": np.array(lat.model), "model_sha256": np.array(lat.model_sha256),
        "w_plus": lat.w_plus, **lat.noise_dict(),
    }
    if lat.maps is not None:
        arrays["maps"] = np.asarray(lat.maps, np.float32)
    if lat.loss is not None:
        arrays["loss"] = np.array(float(lat.loss))
    if lat.seed is not None:
        arrays["seed"] = np.array(int(lat.seed))
    for key in ("camera_pos", "light_pos", "light_power"):
        v = getattr(lat, key)
        if v is not None:
            arrays[key] = np.asarray(v, np.float64)
    if lat.image_size is not None:
        arrays["image_size"] = np.array(float(lat.image_size))
    for k, v in lat.extra.items():
        if k in arrays:
            raise LatentError(f"save_latent: extra key {k!r} collides with a standard key")
        arrays[k] = np.asarray(v)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


def stored_clamps(extra: dict, where: str = "latent"):
    """The :class:`~mgan_runtime.maps.Clamps` recorded in a latent's ``clamps`` entry (JSON).

    Raises:
        LatentError: not JSON, or ranges that are not ``-1 <= lo < hi <= 1``.
    """
    try:
        d = json.loads(str(extra["clamps"]))
    except ValueError as e:
        raise LatentError(f"{where}: clamps is not valid JSON ({e})") from None
    try:
        return Clamps.from_dict(d)
    except MapsError as e:
        raise LatentError(f"{where}: clamps: {e}") from None


STANDARD_KEYS = {"format", "format_version", "model", "model_sha256", "w_plus", "maps", "loss",
                 "seed", "camera_pos", "light_pos", "light_power", "image_size"}


def load_latent(path: str | os.PathLike) -> Latent:
    """Read and validate a latent.npz.

    Raises:
        LatentError: not a latent file, a newer format version, bad shapes or values.
    """
    path = Path(path)
    if not path.is_file():
        raise LatentError(f"{path}: file not found")
    refuse_incomplete(path, LatentError)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile/format errors come in several types
        raise LatentError(f"{path}: not a readable .npz file ({type(e).__name__}: {e})") \
            from None
    if str(data.get("format", "")) != FORMAT:
        raise LatentError(f"{path}: not a latent file (format {str(data.get('format'))!r}, "
                          f"expected {FORMAT!r})")
    v = data.get("format_version")
    if v is None or v.shape != () or not np.issubdtype(v.dtype, np.integer):
        raise LatentError(f"{path}: format_version must be an integer, found "
                          f"{None if v is None else v.tolist()!r}")
    version = int(v)
    if version > FORMAT_VERSION:
        raise LatentError(f"{path}: latent format version {version} is newer than this "
                          f"toolkit reads ({FORMAT_VERSION}); upgrade the toolkit")
    if "w_plus" not in data:
        raise LatentError(f"{path}: missing w_plus")
    idx = sorted(int(m.group(1)) for k in data if (m := NOISE_KEY.match(k)))
    if idx != list(range(len(idx))):
        raise LatentError(f"{path}: noise inputs must be noise_00 ... without gaps, found "
                          f"{[noise_name(i) for i in idx]}")
    noise = [data[noise_name(i)] for i in idx]
    extra = {k: v for k, v in data.items() if k not in STANDARD_KEYS and not NOISE_KEY.match(k)}
    if "clamps" in extra:
        stored_clamps(extra, str(path))      # a clamps record that cannot be used is refused

    def opt(key, conv):
        if key not in data:
            return None
        try:
            return conv(data[key])
        except (TypeError, ValueError):
            raise LatentError(f"{path}: {key} has the wrong type or shape "
                              f"({data[key].dtype}, {list(data[key].shape)})") from None

    for key in ("w_plus",) + tuple(noise_name(i) for i in idx) + (("maps",) if "maps" in data
                                                                  else ()):
        if not np.issubdtype(data[key].dtype, np.floating):
            raise LatentError(f"{path}: {key} must be float, found {data[key].dtype}")
    try:
        return Latent(
            w_plus=data["w_plus"], noise=noise, model=str(data.get("model", "")),
            model_sha256=str(data.get("model_sha256", "")), maps=opt("maps", np.asarray),
            loss=opt("loss", float), seed=opt("seed", int), camera_pos=opt("camera_pos", np.asarray),
            light_pos=opt("light_pos", np.asarray), light_power=opt("light_power", np.asarray),
            image_size=opt("image_size", float), extra=extra)
    except LatentError as e:
        raise LatentError(f"{path}: {e}".replace(": latent:", ":")) from None


WRAP_KEY = "circular_padding"   # extra: decoded through the generator with circular padding


def is_wrapped(lat: Latent) -> bool:
    """Was the latent fitted through the generator with circular padding (``mgan-fit
    --tileable``)? Then a bundle's zero-padded synthesis decodes it to other maps."""
    return bool(lat.extra.get(WRAP_KEY, False))


def latent_clamps(lat: Latent, model) -> Clamps:
    """The clamps of a latent's maps: those recorded in the latent (the fit's), else the
    model's, else none beyond the valid range (stored maps were clamped when they were made)."""
    if "clamps" in lat.extra:
        return stored_clamps(lat.extra)
    if model is not None:
        return model.clamps
    return FULL_RANGE


def clamps_extra(clamps: Clamps) -> dict:
    """The ``extra`` entry that records clamps in a latent.npz."""
    return {"clamps": np.array(json.dumps(clamps.to_dict()))}
