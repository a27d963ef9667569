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
    # each package lives in a folder of its own name under its root: import path = file path
    assert mapping == {name: f"{root}/{name}" for root, name in FOLDERS.items()}
    found = set()
    for root, name in FOLDERS.items():
        assert not (REPO / root / "__init__.py").exists(), f"{root}/ is a root, not a package"
        for init in (REPO / root / name).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO / root)
            found.add(".".join(rel.parts))
    assert found == listed, f"unlisted: {found - listed}, stale: {listed - found}"


def runtime_modules():
    mods = []
    for py in sorted((REPO / "runtime" / "mgan_runtime").rglob("*.py")):
        rel = py.relative_to(REPO / "runtime").with_suffix("")
        mods.append(".".join(p for p in rel.parts if p != "__init__"))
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
