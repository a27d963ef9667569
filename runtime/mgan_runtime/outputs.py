"""Output folders that never lose a user's files: ownership, atomic results, incomplete marks.

Every command that writes a folder (``mgan-render`` and its sub-commands, ``mgan-capture``,
``mgan-fit``, ``mgan-export``, ``mgan-train``) goes through this module:

* **New or owned.** A command writes only into a folder that is missing, empty, or holds its
  own earlier output, recognised by the owner file ``.mgan-output.json`` (the command's name
  and, once complete, the list of files it wrote). A capture, a raw photo folder, a bundle or a
  fit that the command did not make is refused, ``--force`` or not. ``--force`` replaces the
  command's own earlier output, and only when every file in it is one the owner file lists
  (files added by hand are never deleted: the command refuses and names them). A folder still
  marked ``.incomplete`` holds only what the interrupted run was writing, and is replaced whole.
* **Atomic.** Short commands build the whole result in a temporary sibling
  (``.<name>.mgan-tmp-<pid>-<hex>``) and rename it into place when complete
  (:func:`staged_output`): after a crash ``OUT`` is absent or complete; the stale sibling is
  removed by the next run. Long commands that resume (``mgan-fit``, ``mgan-train``) write in
  place, with a ``.incomplete`` file written first and removed last (:func:`incomplete_output`);
  readers of folders (captures, maps, latents) refuse a folder that still holds it
  (:func:`refuse_incomplete`).
* **Inputs are not outputs.** ``OUT`` may not be, or contain, an input of the command.

The owner file is JSON: ``{"format": "mgan-output", "format_version": 1, "command": ...,
"complete": bool, "files": [relative paths] | null, "pid": ..., "created": ...}``.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import secrets
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path

from .errors import MganError
from .fileio import write_json

OWNER_FILE = ".mgan-output.json"
INCOMPLETE_FILE = ".incomplete"
OWNER_FORMAT = "mgan-output"
TMP_TAG = ".mgan-tmp-"
OLD_TAG = ".mgan-old-"
_MARKERS = (OWNER_FILE, INCOMPLETE_FILE)
ANCESTORS_CHECKED = 3     # readers look for .incomplete in a folder and this many parents

# a recogniser of outputs made before owner files existed: folder -> the files it wrote
# (relative paths), or None when the folder is not such an output
Legacy = Callable[[Path], "list[str] | None"]


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


def _read_marker(path: Path) -> dict | None:
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if isinstance(d, dict) and d.get("format") == OWNER_FORMAT and isinstance(
            d.get("command"), str):
        return d
    return None


def _write_marker(path: Path, record: dict) -> None:
    write_json(path, record)


def owner(folder: str | os.PathLike) -> dict | None:
    """The owner record of an output folder (its owner file, else its ``.incomplete`` file),
    or ``None`` when the folder holds neither."""
    folder = Path(folder)
    return _read_marker(folder / OWNER_FILE) or _read_marker(folder / INCOMPLETE_FILE)


def is_incomplete(folder: str | os.PathLike) -> bool:
    return (Path(folder) / INCOMPLETE_FILE).is_file()


def files_under(folder: str | os.PathLike) -> list[str]:
    """Relative POSIX paths of the files under ``folder`` (the markers left out), sorted; empty
    folders and links to folders are listed too, with a trailing ``/``, so that ``--force``
    never deletes one it did not make without saying so."""
    folder = Path(folder)
    out = []
    for root, dirs, files in os.walk(folder):
        for f in files:
            rel = (Path(root) / f).relative_to(folder).as_posix()
            if rel not in _MARKERS:
                out.append(rel)
        for d in dirs:
            p = Path(root) / d
            if p.is_symlink() or not any(p.iterdir()):
                out.append(p.relative_to(folder).as_posix() + "/")
    return sorted(out)


def is_within(path: str | os.PathLike, folder: str | os.PathLike) -> bool:
    """``path`` is ``folder`` or lies inside it (both resolved first)."""
    a, b = Path(path).resolve(), Path(folder).resolve()
    return a == b or b in a.parents


def check_target(out: str | os.PathLike, command: str, *, force: bool = False,
                 resume: bool = False, inputs: Iterable = (), what: str = "--out",
                 error: type = MganError, legacy: Legacy | None = None) -> str:
    """Decide whether ``command`` may write the folder ``out``; nothing is written.

    Args:
        out: the output folder.
        command: the command's name as recorded in the owner file (``"mgan-render"``,
            ``"mgan-render sample"``, ``"mgan-fit"``, ...).
        force: replace an earlier output of ``command``.
        resume: continue an earlier output of ``command`` in place.
        inputs: paths the command reads; ``out`` may be neither one of them nor hold one.
        what: the option that names ``out``, for messages.
        error: the :class:`MganError` subclass raised.
        legacy: recogniser of this command's outputs written before owner files existed.

    Returns:
        ``"new"`` (missing or empty), ``"replace"`` (``force``) or ``"resume"``.

    Raises:
        ``error``: ``out`` is a file, an input, someone else's folder, an earlier output
        without ``force`` / ``resume``, or an earlier output holding files it did not write.
    """
    out = Path(out)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise error(f"{what} {out}: exists and is not a folder")
    here = out.resolve()
    for p in inputs:
        if p is None:
            continue
        p = Path(p)
        src = p.resolve()
        if is_within(src, here):
            which = "is" if src == here else "holds"
            raise error(f"{what} {out} {which} the input {p}: its files would be overwritten; "
                        f"choose another {what}")
    if not out.exists() or not any(out.iterdir()):
        return "new"
    rec = owner(out)
    files = None
    if rec is None and legacy is not None:
        files = legacy(out)
        if files is not None:
            rec = {"command": command, "complete": True, "files": files}
    if rec is None:
        raise error(f"{what} {out}: not empty and not an output of {command}; nothing in it is "
                    f"replaced, --force or not: choose another {what} (a missing or empty "
                    f"folder)")
    if rec["command"] != command:
        raise error(f"{what} {out}: holds the output of {rec['command']}, not of {command}; "
                    f"choose another {what}")
    incomplete = is_incomplete(out)
    if resume:
        return "resume"
    if not force:
        state = "an unfinished" if incomplete else "an earlier"
        raise error(f"{what} {out}: holds {state} output of {command}: pass --force to replace "
                    f"it or choose another {what}")
    _check_no_foreign(out, rec, incomplete, command, what, error)
    return "replace"


def _check_no_foreign(out: Path, rec: dict, incomplete: bool, command: str, what: str,
                      error: type) -> None:
    listed = rec.get("files")
    if incomplete or not isinstance(listed, list):
        return          # an interrupted run: every file in it was being written by the command
    foreign = sorted(set(files_under(out)) - set(listed))
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5
                                          else "")
        raise error(f"{what} {out}: holds files that {command} did not write ({shown}); "
                    f"they are not deleted: move them away or choose another {what}")


def refuse_incomplete(path: str | os.PathLike, error: type = MganError) -> None:
    """Raise ``error`` when ``path`` (a folder) or one of its closest parents is marked
    incomplete: the output of an interrupted command, not to be used as a result."""
    path = Path(path)
    start = path if path.is_dir() else path.parent
    for folder in [start, *list(start.parents)[:ANCESTORS_CHECKED]]:
        marker = folder / INCOMPLETE_FILE
        if marker.is_file():
            rec = _read_marker(marker) or {}
            who = rec.get("command", "the command that wrote it")
            raise error(f"{path}: {folder} is marked incomplete ({who} was interrupted "
                        f"before it finished; resume or rerun it)")


def _make_sibling(out: Path, tag: str) -> Path:
    # not mkdtemp: its 0700 mode would survive the rename; os.mkdir honours the umask
    for _ in range(100):
        p = out.parent / f".{out.name}{tag}{os.getpid()}-{secrets.token_hex(4)}"
        try:
            os.mkdir(p)
            return p
        except FileExistsError:
            continue
    raise MganError(f"{out.parent}: cannot create a temporary folder")


def _pid_alive(pid) -> bool:
    try:
        os.kill(int(pid), 0)
    except (OSError, ValueError, TypeError):
        return False
    return True


def remove_stale_siblings(out: str | os.PathLike) -> list[Path]:
    """Remove the temporary siblings of ``out`` (``.<name>.mgan-tmp-<pid>-<hex>`` and
    ``.<name>.mgan-old-...``) left by killed runs: those whose process is gone. Returns the
    folders removed."""
    out = Path(out)
    gone = []
    if not out.parent.is_dir():
        return gone
    for tag in (TMP_TAG, OLD_TAG):
        prefix = f".{out.name}{tag}"
        for p in out.parent.glob(f"{prefix}*"):
            pid = p.name[len(prefix):].split("-")[0]
            if not p.is_dir() or p.is_symlink() or not pid.isdigit():
                continue
            if int(pid) != os.getpid() and _pid_alive(pid):
                continue      # another run, still going
            shutil.rmtree(p, ignore_errors=True)
            gone.append(p)
    return gone


def _record(command: str, complete: bool, files=None, **extra) -> dict:
    return {"format": OWNER_FORMAT, "format_version": 1, "command": command,
            "complete": complete, "files": files, "pid": os.getpid(), "created": _now(),
            **extra}


def _replace_folder(tmp: Path, out: Path) -> None:
    """Rename ``tmp`` to ``out``; an existing ``out`` is moved aside first and removed after."""
    old = None
    if out.exists():
        old = _make_sibling(out, OLD_TAG)
        os.rmdir(old)
        os.replace(out, old)
    try:
        os.replace(tmp, out)
    except BaseException:
        if old is not None:
            os.replace(old, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def staged_output(out: str | os.PathLike, command: str, mode: str = "new", *,
                  owner_file: bool = True, **info):
    """Build an output folder in a temporary sibling; rename it to ``out`` on success.

    Args:
        out: the final folder (checked with :func:`check_target` first).
        command: the owner recorded in ``.mgan-output.json``.
        mode: what :func:`check_target` returned; ``"replace"`` swaps the old folder out.
        owner_file: keep the owner file in the result (``False`` for outputs that identify
            themselves, as bundles do by their manifest: it is removed before the rename).
        **info: extra JSON-able entries of the owner file.

    Yields:
        the temporary folder to write into. On any error (or a kill) ``out`` is untouched and
        the temporary folder is removed (by the next run after a kill).
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_siblings(out)
    tmp = _make_sibling(out, TMP_TAG)
    try:
        _write_marker(tmp / OWNER_FILE, _record(command, False, **info))
        yield tmp
        if owner_file:
            _write_marker(tmp / OWNER_FILE, _record(command, True, files_under(tmp), **info))
        else:
            (tmp / OWNER_FILE).unlink()
        if out.exists() and mode != "replace" and any(out.iterdir()):
            raise MganError(f"{out}: was created by someone else while {command} ran; "
                            f"the result is not moved there")
        if out.exists() and mode == "replace":
            rec = owner(out)
            if rec is not None:
                _check_no_foreign(out, rec, is_incomplete(out), command, str(out), MganError)
        _replace_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def begin_incomplete(out: str | os.PathLike, command: str, mode: str = "new", **info) -> Path:
    """Start an output written in place: ``.incomplete`` first, then the owner file.

    ``mode="replace"`` first removes the earlier output (checked by :func:`check_target` to
    hold only files the command wrote); ``"resume"`` keeps what is there.
    """
    out = Path(out)
    if mode == "replace" and out.exists():
        rec = owner(out)
        if rec is not None:
            _check_no_foreign(out, rec, is_incomplete(out), command, str(out), MganError)
        for p in list(out.iterdir()):
            if p.name == OWNER_FILE:
                continue
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    _write_marker(out / INCOMPLETE_FILE, _record(command, False, **info))
    _write_marker(out / OWNER_FILE, _record(command, False, **info))
    return out


def finish_incomplete(out: str | os.PathLike, command: str, **info) -> None:
    """Complete an in-place output: the owner file lists the files, ``.incomplete`` goes last."""
    out = Path(out)
    _write_marker(out / OWNER_FILE, _record(command, True, files_under(out), **info))
    with contextlib.suppress(FileNotFoundError):
        (out / INCOMPLETE_FILE).unlink()


def state_of(out: str | os.PathLike) -> str:
    """``"absent"`` (missing or empty), ``"incomplete"``, ``"complete"`` (owner file complete
    and every listed file present) or ``"other"`` (anything else: a broken output)."""
    out = Path(out)
    if not out.is_dir() or not any(out.iterdir()):
        return "absent"
    if is_incomplete(out):
        return "incomplete"
    rec = _read_marker(out / OWNER_FILE)
    if rec and rec.get("complete") and isinstance(rec.get("files"), list) and all(
            (out / f).is_file() for f in rec["files"]):
        return "complete"
    return "other"


def check_new_file(path: str | os.PathLike, what: str, error: type = MganError) -> Path:
    """An explicit output file outside an output folder: its folder must exist and the file
    must not (it is never replaced)."""
    path = Path(path)
    if path.exists() or path.is_symlink():
        raise error(f"{what} {path}: exists; it is not replaced: remove it or choose another "
                    f"name")
    if not path.parent.is_dir():
        raise error(f"{what} {path}: folder {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK):
        raise error(f"{what} {path}: folder {path.parent} is not writable")
    return path
