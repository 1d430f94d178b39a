"""One spelling per option, hidden old spellings, the ignored --backend, --version, defaults in every
--help, and the README's command summary generated from the parser."""
from __future__ import annotations

import argparse
from collections import defaultdict
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest

from vdse import cli
from vdse.cli import BACKEND_NOTE, build_parser, main

README = Path(__file__).resolve().parents[1] / "README.md"


def _subparsers():
    parser, _ = build_parser(200)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return parser, sub.choices


def _visible(p):
    return [a for a in p._actions if a.help is not argparse.SUPPRESS and a.option_strings
            and not isinstance(a, argparse._HelpAction)]


def test_readme_summary_is_generated_from_the_parser():
    assert cli.readme_block(README) == cli.markdown_summary(), (
        "README.md's command summary differs from the parser: run `python -m vdse.cli --markdown-summary README.md`")


def test_summary_lists_every_visible_option():
    text = cli.markdown_summary()
    _, subs = _subparsers()
    for name, p in subs.items():
        block = text.split(f"\nvdse {name}", 1)[1].split("\n# ", 1)[0]
        for a in _visible(p):
            assert max(a.option_strings, key=len) in block, (name, a.option_strings)


def test_one_spelling_per_option_across_subcommands():
    """The same destination has the same (long) option name in every subcommand that shows it (an on/off
    pair such as --multicast-scouting / --no-multicast-scouting counts as two, by the value it stores)."""
    _, subs = _subparsers()
    spellings = defaultdict(set)
    for name, p in subs.items():
        for a in _visible(p):
            spellings[(a.dest, a.const)].add(max(a.option_strings, key=len))
    assert {d: s for d, s in spellings.items() if len(s) > 1} == {}
    assert spellings[("state_filter", None)] == {"--state-filter"}
    assert spellings[("mu_method", None)] == {"--mu-method"}


@pytest.mark.parametrize("cmd", ["replay", "run", "evaluate", "calibrate", "simulate", "fit-tire", "scenarios"])
def test_every_default_is_shown_in_help(cmd):
    _, subs = _subparsers()
    p = subs[cmd]
    text = " ".join(p.format_help().split())
    for a in _visible(p):
        if a.default is None or a.default is False or a.nargs == 0:
            continue
        assert f"(default: {a.default})" in text or "default" in (a.help or "").lower(), (cmd, a.dest, a.default)


def test_run_help_shows_the_100_hz_default():
    _, subs = _subparsers()
    assert "(default: 100.0)" in " ".join(subs["run"].format_help().split())


def test_old_spellings_are_hidden_aliases():
    _, subs = _subparsers()
    run = subs["run"].parse_args(["--out", "o", "--filter", "srckf", "--method", "ss", "--log", __file__])
    assert (run.state_filter, run.mu_method, run.log) == ("srckf", "ss", __file__)
    run = subs["run"].parse_args(["--out", "o"])
    assert (run.state_filter, run.mu_method, run.log, run.scenario) == ("asrckf", "sp", None, "serpentine")
    cal = subs["calibrate"].parse_args(["--out", "o.toml", "--method", "powell"])
    assert cal.optimizer == "powell"
    for cmd, hidden in (("run", ("--filter", "--method", "--log", "--backend")), ("replay", ("--filter", "--backend")),
                        ("calibrate", ("--method", "--backend")), ("evaluate", ("--backend",))):
        text = subs[cmd].format_help()
        for h in hidden:
            assert f"{h} " not in text and f"{h}\n" not in text and f"[{h}" not in text, (cmd, h)


def test_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"vdse {version('vdse')}"


def test_backend_is_ignored_with_one_line(tmp_path, capsys):
    """`--backend numpy` prints the note and runs the compiled kernels all the same."""
    from services.common.logformat import ESTIMATES, read_log
    from vdse.commands.replay import replay_log
    from vdse.pipeline.testing import short_log
    log = short_log(tmp_path / "log.csv", "serpentine", duration=0.2)
    assert main(["replay", "--input", str(log), "--out", str(tmp_path / "o"), "--backend", "numpy"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert err.count(f"vdse replay: {BACKEND_NOTE}") == 1 and BACKEND_NOTE == \
        "--backend is ignored: the compiled kernels always run"
    est = read_log(tmp_path / "o" / "estimates.csv", ESTIMATES)
    ref = replay_log(read_log(log), backend="numba")
    assert all(np.array_equal(est[c], ref[c]) for c in ESTIMATES)


def test_usage_error_is_one_line(capsys):
    assert main(["run", "--state-filter", "ukf", "--out", "o"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vdse run: error: argument --state-filter") and "--help" in err[0]
