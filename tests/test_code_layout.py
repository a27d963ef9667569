"""The code's seams, checked: sizes, imports and names that a reader can follow.

- no file over 800 lines and no function over 120 (packages, tests, benchmarks);
- no private name (``_x``) imported from another module, and no re-export marked for the linter (F401)
  outside a package ``__init__`` that defines the public API;
- full module names, not one- or two-letter aliases (``np`` is the one convention kept);
- in the packages, an import inside a function says why in a comment on its line or the line
  above (optional dependency, or start-up time measured).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from helpers import REPO

PACKAGES = ("runtime/mgan_runtime", "training/mgan_training", "export/mgan_export")
OTHERS = ("tests", "bench", "scripts")
MAX_FILE_LINES = 800
MAX_FUNCTION_LINES = 120
KEPT_ALIASES = {"np"}


def _files(folders) -> list[Path]:
    return sorted(p for f in folders for p in (REPO / f).rglob("*.py"))


def _rel(p: Path) -> str:
    return str(p.relative_to(REPO))


def _tree(p: Path) -> ast.Module:
    return ast.parse(p.read_text(encoding="utf-8"), filename=str(p))


ALL = _files(PACKAGES + OTHERS)
PACKAGE_FILES = _files(PACKAGES)


def test_the_scan_sees_the_packages():
    names = {_rel(p) for p in PACKAGE_FILES}
    assert "runtime/mgan_runtime/render.py" in names
    assert "training/mgan_training/fit/__init__.py" in names
    assert "export/mgan_export/onnx_export.py" in names


def test_no_file_over_800_lines():
    long = {_rel(p): n for p in ALL
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_FILE_LINES}
    assert not long, f"files over {MAX_FILE_LINES} lines: {long}"


def test_no_function_over_120_lines():
    long = []
    for p in ALL:
        for node in ast.walk(_tree(p)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{_rel(p)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines: {long}"


def test_no_private_name_imported_from_another_module():
    found = []
    for p in ALL:
        for node in ast.walk(_tree(p)):
            if isinstance(node, ast.ImportFrom):
                for a in node.names:
                    if a.name.startswith("_") and not a.name.startswith("__"):
                        found.append(f"{_rel(p)}:{node.lineno} {a.name} from {node.module}")
    assert not found, f"private names imported across modules: {found}"


def test_re_exports_only_in_package_init_files():
    marker = "noqa: " + "F401"  # spelled in two pieces so that this file does not match itself
    found = [_rel(p) for p in ALL
             if p.name != "__init__.py" and marker in p.read_text(encoding="utf-8")]
    assert not found, f"re-export lines outside __init__.py: {found}"


def test_no_short_module_aliases():
    found = []
    for p in ALL:
        for node in ast.walk(_tree(p)):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for a in node.names:
                    if a.asname and len(a.asname) <= 2 and a.asname not in KEPT_ALIASES:
                        found.append(f"{_rel(p)}:{node.lineno} {a.name} as {a.asname}")
    assert not found, f"short aliases hide where a name comes from: {found}"


def _comment_above(lines: list[str], i: int) -> bool:
    """Does a comment stand above line ``i``, over a run of import lines (one comment may
    explain a group of imports)?"""
    i -= 1
    while i >= 0:
        text = lines[i].strip()
        if text.startswith("#"):
            return True
        if not (text.startswith(("import ", "from ")) or text.endswith((",", "(")) or text == ")"):
            return False
        i -= 1
    return False


@pytest.mark.parametrize("path", PACKAGE_FILES, ids=_rel)
def test_imports_inside_functions_say_why(path):
    lines = path.read_text(encoding="utf-8").splitlines()
    bare = []
    for node in ast.walk(_tree(path)):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for sub in ast.walk(node):
            if isinstance(sub, (ast.Import, ast.ImportFrom)):
                here = lines[sub.lineno - 1]
                if "#" not in here and not _comment_above(lines, sub.lineno - 1):
                    bare.append(f"{sub.lineno}: {here.strip()}")
    assert not bare, (f"imports inside functions without a comment saying why (optional, or "
                      f"start-up time): {sorted(set(bare))}")
