"""The saved fit state (``fit_state.npz``): the file that lets an interrupted fit continue."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np

from mgan_runtime.errors import MganError
from mgan_runtime.fileio import atomic_write_bytes
from mgan_runtime.latent import noise_name

from .config import FitState

STATE_FILE = "fit_state.npz"


def load_state(path: Path) -> FitState:
    """The :class:`FitState` saved in ``path`` (:func:`save_state`)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        meta = json.loads(str(data["meta"]))
        k = len(meta["noise_shapes"])
        return FitState(
            iteration=int(meta["iteration"]), stage=meta["stage"], rows=list(meta["rows"]),
            w_plus=data["w_plus"], noise=[data[noise_name(i)] for i in range(k)],
            optimizer={key[4:]: v for key, v in data.items() if key.startswith("opt.")},
            best_w_plus=data["best_w_plus"],
            best_noise=[data["best_" + noise_name(i)] for i in range(k)],
            best_loss=[math.inf if x is None else float(x) for x in meta["best_loss"]],
            best_iteration=meta["best_iteration"],
            history=meta["history"], selection=meta["selection"], config=meta["config"])
    except MganError:
        raise
    except Exception as e:
        raise MganError(f"{path}: cannot read the saved fit state ({type(e).__name__}: {e}); "
                        f"start over with --force") from None


def state_provenance(path: Path) -> dict | None:
    """The ``provenance`` record of a saved fit state (None in states of older versions)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["meta"])).get("provenance")
    except Exception:
        return None


def save_state(path: Path, state: FitState, provenance: dict | None = None) -> None:
    """Write ``state`` (and what the fit was made with, ``provenance``) to ``path``, atomically."""
    meta = {"iteration": state.iteration, "stage": state.stage, "rows": state.rows,
            "provenance": provenance,
            "best_loss": [x if math.isfinite(x) else None for x in state.best_loss],
            "best_iteration": state.best_iteration, "history": state.history,
            "selection": state.selection, "config": state.config,
            "noise_shapes": [list(n.shape) for n in state.noise]}
    arrays = {"meta": np.array(json.dumps(meta)), "w_plus": state.w_plus,
              "best_w_plus": state.best_w_plus}
    for i, (n, b) in enumerate(zip(state.noise, state.best_noise)):
        arrays[noise_name(i)] = n
        arrays["best_" + noise_name(i)] = b
    for k, v in state.optimizer.items():
        arrays[f"opt.{k}"] = v
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())
