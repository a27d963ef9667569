"""What the mgan-render commands share: sources (maps or latents), the model, --force, videos."""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

import numpy as np

from . import video
from .errors import MganError, ModelError
from .latent import Latent, is_wrapped, latent_clamps
from .model import Model
from .outputs import check_new_file

log = logging.getLogger(__name__)


def is_latent_file(path: Path) -> bool:
    """An .npz that holds ``format``: a latent (an unreadable .npz is reported by the reader
    that gets it, naming the file)."""
    if path.suffix.lower() != ".npz" or not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            return "format" in z.files and str(z["format"]) == "mgan-latent"
    except Exception:
        return False


def video_target(out: Path, value: str, what: str = "--video") -> tuple[Path | None, Path | None]:
    """Where a video goes, checked before anything is written: ``(path inside OUT relative to
    it, None)`` for a relative name, which must stay inside OUT, or ``(None, absolute path)``
    for an explicit absolute one outside OUT (its folder must exist; it must not)."""
    p = Path(value)
    if p.suffix.lower() not in video.VIDEO_EXTENSIONS:
        raise MganError(f"{what} {value}: expected a file name ending in "
                        f"{', '.join(video.VIDEO_EXTENSIONS)}")
    if p.is_absolute():
        here = out.resolve()
        target = Path(os.path.abspath(p))
        if here in target.parents:
            return target.relative_to(here), None
        return None, check_new_file(target, what)
    rel = Path(os.path.normpath(p))
    if rel.parts[:1] == ("..",) or rel == Path("."):
        raise MganError(f"{what} {value}: a relative name must stay inside OUT ({out}); give "
                        f"an absolute path to write the video elsewhere")
    return rel, None


def add_force(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true",
                   help="replace OUT when it holds an earlier output of this same command "
                   "(only then; files it did not write are never deleted)")


def load_model(path: str | None, required: bool = True):
    """The model bundle of ``--model`` (or ``MGAN_MODEL``); ``None`` when absent and allowed."""
    path = path or os.environ.get("MGAN_MODEL")
    if not path:
        if required:
            raise ModelError("this needs a model bundle: give --model BUNDLE (made by "
                             "mgan-export) or set MGAN_MODEL")
        return None
    return Model.load(path)


def latent_maps(lat: Latent, model, where: str) -> np.ndarray:
    """Maps ``[N, 9, R, R]`` of a latent: its stored maps when they are authoritative (a
    refined latent: the maps are no longer what W+ decodes to), else decoded by the model,
    else the stored maps."""
    if lat.maps is not None and is_wrapped(lat) and not (model and model.has_tileable):
        log.info("%s: made with circular padding, using its stored maps", where)
        return lat.maps.astype(np.float32)
    if model is not None:
        model.check_latent(lat, where)
    if lat.maps is not None and bool(lat.extra.get("refined", False)):
        log.info("%s: refined latent, using its stored maps", where)
        return lat.maps.astype(np.float32)
    if model is not None:                 # clamped once, as the latent was fitted
        return model.decode_latent(lat, latent_clamps(lat, model))
    if lat.maps is not None:
        log.info("%s: no --model given, using the maps stored in the latent", where)
        return lat.maps.astype(np.float32)
    raise ModelError(f"{where}: has no stored maps; give --model BUNDLE to decode it")


def single_material(lat: Latent, where: str) -> None:
    if lat.batch != 1:
        raise MganError(f"{where}: holds {lat.batch} materials; this command takes one")


def write_video_file(path: Path, frames) -> Path:
    """Write a video (see :func:`mgan_runtime.video.write_video`), saying so when it had to
    write PNG frames instead."""
    got = video.write_video(path, frames)
    if got != path:
        log.warning("wrote PNG frames to %s instead of %s", got, path.name)
    return got
