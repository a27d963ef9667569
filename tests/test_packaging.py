"""Packaging: every subpackage is listed in setup.cfg; the runtime never imports torch."""

import configparser
import subprocess
import sys

from helpers import REPO

FOLDERS = {"runtime": "mgan_runtime", "training": "mgan_training", "export": "mgan_export"}


def test_every_subpackage_is_listed_in_setup_cfg():
    cfg = configparser.ConfigParser()
    cfg.read(REPO / "setup.cfg")
    listed = set(cfg["options"]["packages"].split())
    mapping = dict(line.split(" = ") for line in
                   cfg["options"]["package_dir"].strip().splitlines())
    assert mapping == {v: k for k, v in FOLDERS.items()}
    found = set()
    for folder, name in FOLDERS.items():
        for init in (REPO / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO / folder)
            found.add(".".join((name,) + rel.parts))
    assert found == listed, f"unlisted: {found - listed}, stale: {listed - found}"


def runtime_modules():
    mods = []
    for py in sorted((REPO / "runtime").rglob("*.py")):
        rel = py.relative_to(REPO / "runtime").with_suffix("")
        parts = [p for p in rel.parts if p != "__init__"]
        mods.append(".".join(["mgan_runtime"] + parts))
    return mods


def test_runtime_never_imports_torch():
    mods = runtime_modules()
    assert "mgan_runtime.render" in mods and "mgan_runtime.cli" in mods
    code = ("import importlib, sys\n"
            f"for m in {mods!r}:\n"
            "    importlib.import_module(m)\n"
            "bad = sorted(k for k in sys.modules if k == 'torch' or k.startswith(('torch.', "
            "'mgan_training', 'mgan_export')))\n"
            "print(','.join(bad))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd="/", check=True)
    assert out.stdout.strip() == "", f"the runtime imported: {out.stdout.strip()}"


def test_no_import_of_folder_names():
    """`import runtime` works only from the repo root by accident; it must never be written."""
    import re
    pat = re.compile(r"^\s*(from|import)\s+(runtime|training|export)\b", re.M)
    offenders = [str(p.relative_to(REPO)) for folder in (*FOLDERS, "tests", "bench")
                 for p in (REPO / folder).rglob("*.py") if pat.search(p.read_text())]
    assert not offenders
