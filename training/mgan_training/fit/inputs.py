"""What a fit starts from: capture folders, the fitted and held-out views, the model checkpoint."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from mgan_runtime.capture import find_capture_json
from mgan_runtime.cliutil import parse_index_list
from mgan_runtime.errors import CaptureError, ModelError

from ..train.outputs import snapshot_kimg

DEFAULT_MODEL = Path("models") / "default"


REPO_ROOT = Path(__file__).resolve().parents[3]


MAX_VIEWS = 25


def is_capture(path: Path) -> bool:
    if path.is_file():
        return path.suffix.lower() == ".json"
    return path.is_dir() and ((path / "camera_pos.txt").is_file()
                              or find_capture_json(path) is not None)


def expand_captures(paths: Sequence[str]) -> list[Path]:
    """Capture folders from the command line: captures as given, parents expanded (sorted)."""
    out = []
    for raw in paths:
        p = Path(raw)
        if is_capture(p):
            out.append(p)
        elif p.is_dir():
            subs = [q for q in sorted(p.iterdir()) if q.is_dir() and is_capture(q)]
            if not subs:
                raise CaptureError(f"{p}: not a capture folder (no camera_pos.txt or calibration "
                                   f"JSON) and no capture folders inside")
            out.extend(subs)
        else:
            raise CaptureError(f"{p}: capture folder not found")
    return out


def capture_name(path: Path) -> str:
    return (path.parent if path.is_file() else path).resolve().name


def select_views(num: int, views: str | Sequence[int] | None,
                 holdout: str | Sequence[int] | None, where: str,
                 labels: tuple[str, str] = ("--views", "--holdout")) -> tuple[list, list]:
    """Fitted and held-out view indices of a capture with ``num`` images (see module docstring).

    Args:
        num: images in the capture.
        views: the fitted views, ``"0-6"`` or indices (None or empty: all not held out).
        holdout: the views only evaluated, ``"7,8"`` or indices (None or empty: none).
        where: the capture, named in errors.
        labels: the names of ``views`` and ``holdout`` in errors.

    Returns:
        ``(fitted, held out)`` lists of indices.
    """
    if num > MAX_VIEWS:
        raise CaptureError(f"{where}: {num} images; at most {MAX_VIEWS} views are supported")
    hold = _indices(holdout, labels[1]) if holdout else []
    fit = _indices(views, labels[0]) if views else [i for i in range(num) if i not in hold]
    for label, idx in zip(labels, (fit, hold)):
        bad = [i for i in idx if not 0 <= i < num]
        if bad:
            raise CaptureError(f"{where}: {label} indices {bad} out of range: the capture has "
                               f"{num} image{'s' if num != 1 else ''} (0-{num - 1})")
        if len(set(idx)) != len(idx):
            raise CaptureError(f"{where}: {label} lists a view twice")
    both = sorted(set(fit) & set(hold))
    if both:
        raise CaptureError(f"{where}: views {both} are both fitted and held out")
    if not fit:
        raise CaptureError(f"{where}: the holdout leaves no view to fit ({num} image"
                           f"{'s' if num != 1 else ''}, holdout {hold})")
    return fit, hold


def _indices(value: str | Sequence[int], label: str) -> list[int]:
    if isinstance(value, str):
        return parse_index_list(value, label)
    return [int(i) for i in value]


TRAINING_STATE = "training-state.pt"   # an unfinished run's state (scripts/train_default.sh)


def _how_to_get_a_model() -> str:
    return (f"pass --model CKPT, import the authors' weights with `mgan-import materialgan.pth "
            f"--out {DEFAULT_MODEL}/model.pt`, or train one with `mgan-train`")


def resolve_model_path(arg: str | None) -> Path:
    """The checkpoint file of ``--model`` (a file or a folder), default ``models/default/``.

    In a folder: ``model.pt``, ``checkpoint.pt`` or ``latest.pt``, else the newest
    ``network-snapshot-*.pt``, else its only ``*.pt`` / ``*.pth``. The training state of an
    unfinished run (``training-state.pt``) is never picked on its own.
    """
    if arg is None:
        candidates = [DEFAULT_MODEL, REPO_ROOT / DEFAULT_MODEL]
        found = next((c for c in candidates if c.is_dir()), None)
        if found is None:
            raise ModelError(f"no model at {DEFAULT_MODEL}/ (the default model is not there): "
                             + _how_to_get_a_model())
        path = found
    else:
        path = Path(arg)
    if path.is_file():
        return path
    if not path.is_dir():
        raise ModelError(f"{path}: model checkpoint not found")
    for name in ("model.pt", "checkpoint.pt", "latest.pt"):
        if (path / name).is_file():
            return path / name
    snaps = sorted((k, p.name, p) for p in path.glob("network-snapshot-*.pt")
                   if (k := snapshot_kimg(p)) is not None)   # by kimg, not by name
    if snaps:
        return snaps[-1][2]
    files = sorted(f for f in list(path.glob("*.pt")) + list(path.glob("*.pth")) if f.name != TRAINING_STATE)
    if len(files) == 1:
        return files[0]
    if not files:
        state = " (only the training state of an unfinished run, " + TRAINING_STATE + \
            ": pass it as --model to use it anyway)" if (path / TRAINING_STATE).is_file() else ""
        what = "the default model is not trained yet" if arg is None else "no checkpoint (*.pt)"
        raise ModelError(f"{path}: {what}{state}; " + _how_to_get_a_model())
    raise ModelError(f"{path}: several checkpoints ({', '.join(f.name for f in files[:4])}): "
                     f"pass --model FILE")
