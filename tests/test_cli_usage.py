"""Usage errors and --help of every tool: one parser class, one error format.

A usage error (bad flag, missing argument, bad value) is one line ``PROG: error: MESSAGE`` on
stderr and exit status 2, PROG being the tool, or the tool and the sub-command for a named
sub-command (``mgan-render sample``); nothing is written. ``--help`` of a sub-command lists
its own options only.
"""

import re

import pytest

from mgan_export.cli import main as export_main
from mgan_runtime.capture_cli import build_parser as capture_parser
from mgan_runtime.capture_cli import main as capture_main
from mgan_runtime.cli import build_parser as render_parser
from mgan_runtime.cli import main as render_main
from mgan_training.cli import import_main
from mgan_training.fit_cli import main as fit_main
from mgan_training.train_cli import main as train_main

TOOLS = {"mgan-render": render_main, "mgan-capture": capture_main, "mgan-fit": fit_main,
         "mgan-train": train_main, "mgan-import": import_main, "mgan-export": export_main}

# (tool, argv, PROG of the error line, a part of its message)
CASES = [
    ("mgan-render", [], "mgan-render", "the following arguments are required: source"),
    ("mgan-render", ["m", "--out", "o", "--bogus"], "mgan-render",
     "unrecognized arguments: --bogus"),
    ("mgan-render", ["m", "--out", "o", "--views", "nope"], "mgan-render",
     "argument --views: invalid choice: 'nope'"),
    ("mgan-render", ["render", "m", "--out", "o", "--resolution", "x"], "mgan-render",
     "argument --resolution: invalid int value: 'x'"),
    ("mgan-render", ["sample", "--seeds", "0"], "mgan-render sample",
     "the following arguments are required: --out"),
    ("mgan-render", ["sample", "--out", "o", "--truncation", "x"], "mgan-render sample",
     "argument --truncation: invalid float value: 'x'"),
    ("mgan-render", ["sample", "--out", "o", "--capture", "c"], "mgan-render sample",
     "unrecognized arguments: --capture c"),
    ("mgan-render", ["morph", "a.npz", "--out", "o"], "mgan-render morph",
     "the following arguments are required: b"),
    ("mgan-render", ["vary", "l.npz", "--out", "o", "--keep", "x"], "mgan-render vary",
     "argument --keep: invalid choice: 'x'"),
    ("mgan-render", ["refine", "l.npz", "--out", "o"], "mgan-render refine",
     "the following arguments are required: --capture"),
    ("mgan-capture", ["raw", "--depth", "0", "--out", "o"], "mgan-capture",
     "the following arguments are required: --size"),
    ("mgan-capture", ["raw", "--size", "x", "--depth", "0", "--out", "o"], "mgan-capture",
     "argument --size: invalid float value: 'x'"),
    ("mgan-capture", ["capture", "raw", "--size", "10", "--depth", "0", "--out", "o",
                      "--paper", "a4"], "mgan-capture", "unrecognized arguments: --paper a4"),
    ("mgan-capture", ["frame", "--out", "f.png"], "mgan-capture frame",
     "the following arguments are required: --size"),
    ("mgan-capture", ["frame", "--size", "10", "--out", "f.png", "--paper", "b5"],
     "mgan-capture frame", "argument --paper: invalid choice: 'b5'"),
    ("mgan-capture", ["frame", "--size", "10", "--out", "f.png", "--depth", "0"],
     "mgan-capture frame", "unrecognized arguments: --depth 0"),
    ("mgan-fit", ["cap"], "mgan-fit", "the following arguments are required: --out"),
    ("mgan-fit", ["cap", "--out", "o", "--iters", "x"], "mgan-fit",
     "argument --iters: invalid int value: 'x'"),
    ("mgan-fit", ["cap", "--out", "o", "--bogus"], "mgan-fit", "unrecognized arguments: --bogus"),
    ("mgan-train", ["--batch", "0"], "mgan-train",
     "argument --batch: expected an integer >= 1, found 0"),
    ("mgan-train", ["--config", "nope"], "mgan-train", "argument --config: invalid choice"),
    ("mgan-train", ["--bogus"], "mgan-train", "unrecognized arguments: --bogus"),
    ("mgan-import", [], "mgan-import",
     "the following arguments are required: MATERIALGAN_PTH, --out"),
    ("mgan-import", ["g.pth", "--out", "o.pt", "--bogus"], "mgan-import",
     "unrecognized arguments: --bogus"),
    ("mgan-export", ["c.pt"], "mgan-export", "the following arguments are required: --out"),
    ("mgan-export", ["c.pt", "--out", "b", "--opset", "x"], "mgan-export",
     "argument --opset: invalid int value: 'x'"),
    ("mgan-export", ["c.pt", "--out", "b", "--clamps", "x"], "mgan-export",
     "argument --clamps: invalid choice: 'x'"),
]


@pytest.mark.parametrize("tool,argv,prog,message", CASES,
                         ids=[f"{c[0]} {' '.join(c[1])}" for c in CASES])
def test_usage_error_is_one_line_exit_2(tool, argv, prog, message, tmp_path, monkeypatch,
                                        capsys):
    monkeypatch.chdir(tmp_path)
    assert TOOLS[tool](argv) == 2
    out, err = capsys.readouterr()
    lines = err.splitlines()
    assert len(lines) == 1 and out == "", err
    assert re.fullmatch(rf"{re.escape(prog)}: error: \S.*", lines[0]), lines[0]
    assert message in lines[0], lines[0]
    assert list(tmp_path.iterdir()) == []               # nothing written


def _options(text: str) -> set[str]:
    """The long options named in a help text."""
    return set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", text))


def _own(parser) -> set[str]:
    """The long options of a parser."""
    return {s for a in parser._actions for s in a.option_strings if s.startswith("--")}


SUB_COMMANDS = [(render_parser, render_main, name) for name in
                ("render", "sample", "morph", "vary", "refine", "tile")] + \
               [(capture_parser, capture_main, name) for name in ("capture", "frame")]


@pytest.mark.parametrize("build,main,name", SUB_COMMANDS,
                         ids=[f"{b.__module__} {n}" for b, _, n in SUB_COMMANDS])
def test_sub_command_help_lists_its_own_options_only(build, main, name, capsys):
    commands = build().commands.choices
    own = commands[name]
    assert main([name, "--help"]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: {own.prog} ")
    mine = _own(own)
    assert _options(text) <= mine, _options(text) - mine
    others = set().union(*(_own(p) for n, p in commands.items() if n != name)) - mine
    assert others and not others & _options(text)


def test_sample_help_is_samples(capsys):
    assert render_main(["sample", "--help"]) == 0
    assert _options(capsys.readouterr().out) == {
        "--help", "--seeds", "--truncation", "--noise", "--tileable", "--out", "--force", "--model",
        "--image-size", "--quiet", "--verbose"}


@pytest.mark.parametrize("main,prog,names", [
    (render_main, "mgan-render", ("render", "sample", "morph", "vary", "refine", "tile")),
    (capture_main, "mgan-capture", ("capture", "frame")),
])
def test_tool_help_lists_the_commands_and_the_default_usage(main, prog, names, capsys):
    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: {prog} [-h] {{{','.join(names)}}} ...")
    for name in names:
        assert re.search(rf"^\s+{name}\s+\S", text, re.M), name
    default = names[0]
    assert f"the default command, {default}, runs when the first argument" in text
    assert f"\nusage: {prog} [-h] --" in text or f"\nusage: {prog} [-h] [--" in text


def test_default_command_and_explicit_form_parse_alike():
    parser = render_parser()
    a = parser.parse_args(["maps", "--views", "grid3x3", "--out", "o"])
    b = render_parser().parse_args(["render", "maps", "--views", "grid3x3", "--out", "o"])
    assert vars(a) == vars(b) and a.command == "render"
    assert render_parser().parse_args(["./sample", "--out", "o"]).source == "./sample"
    assert render_parser().parse_args(["render", "sample", "--out", "o"]).source == "sample"
    assert render_parser().parse_args(["sample", "--out", "o"]).command == "sample"
    cap = capture_parser().parse_args(["./frame", "--size", "10", "--depth", "0", "--out", "o"])
    assert cap.command == "capture" and cap.raw_dir == "./frame"
