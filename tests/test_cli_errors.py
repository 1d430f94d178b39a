"""Careless inputs to every subcommand: exit 2, one line on stderr naming the path or key, no traceback,
and no work done first (nothing simulated, no output folder, no stage started)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from vdse.cli import main


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    (d / "folder").mkdir()
    (d / "folder.toml").mkdir()                 # a folder whose name looks like a scenario file
    (d / "afile").write_text("x\n")
    (d / "binary.csv").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe")
    (d / "binary.toml").write_bytes(b"\xff\xfe[vehicle]\n")
    (d / "bad_syntax.toml").write_text("[vehicle\nmass = 1\n")
    (d / "bad_rls.toml").write_text("[rls]\nforgetting = 5.0\n")
    from vdse.pipeline.testing import short_log
    short_log(d / "log.csv", "serpentine", duration=0.05)          # a good log: 6 samples
    (d / "tire.csv").write_text("fz,slip,alpha,fx,fy\n2000,0.1,0,1500,0\n")   # parses (too few to fit)
    return d


def unwritable(tmp: Path) -> Path:
    """A folder path that cannot be created: a read-only folder's child (non-root), or one in sysfs (root,
    whom no permission bit stops)."""
    if os.geteuid() != 0:
        ro = tmp / "readonly"
        ro.mkdir(exist_ok=True)
        ro.chmod(0o500)
        return ro / "sub"
    p = Path("/sys/vdse-cli-test")
    try:
        p.mkdir()
    except OSError:
        return p
    p.rmdir()
    pytest.skip("no unwritable location found (running as root and /sys is writable)")


def run_main(argv, capsys):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _cases(f: Path, tmp: Path, ro: Path):
    """(id, argv, what stderr must name); every output path lives under ``tmp`` and does not exist yet;
    ``ro`` is a folder that cannot be created."""
    new = tmp / "new"
    return [
        # --- simulate
        ("simulate-out-folder", ["simulate", "--scenario", "serpentine", "--out", f / "folder"], "is an existing folder"),
        ("simulate-out-under-file", ["simulate", "--scenario", "serpentine", "--out", f / "afile" / "x.csv"], "is a file"),
        ("simulate-out-unwritable", ["simulate", "--scenario", "serpentine", "--out", ro / "x.csv"], "cannot write"),
        ("simulate-scenario-folder", ["simulate", "--scenario", f / "folder.toml", "--out", new / "x.csv"], "is a folder"),
        ("simulate-scenario-binary", ["simulate", "--scenario", f / "binary.toml", "--out", new / "x.csv"], "not a text file"),
        ("simulate-scenario-unknown", ["simulate", "--scenario", "nosuch", "--out", new / "x.csv"], "nosuch"),
        ("simulate-vehicle-folder", ["simulate", "--scenario", "serpentine", "--vehicle", f / "folder", "--out",
                                     new / "x.csv"], "is a folder"),
        ("simulate-vehicle-syntax", ["simulate", "--scenario", "serpentine", "--vehicle", f / "bad_syntax.toml",
                                     "--out", new / "x.csv"], "not valid TOML"),
        ("simulate-seed-negative", ["simulate", "--scenario", "serpentine", "--seed", "-1", "--out", new / "x.csv"], "--seed"),
        ("simulate-rate-zero", ["simulate", "--scenario", "serpentine", "--rate", "0", "--out", new / "x.csv"], "--rate"),
        # --- replay
        ("replay-input-folder", ["replay", "--input", f / "folder", "--out", new], "is a folder"),
        ("replay-input-binary", ["replay", "--input", f / "binary.csv", "--out", new], "not a text file"),
        ("replay-input-missing", ["replay", "--input", f / "nope.csv", "--out", new], "no such file"),
        ("replay-out-file", ["replay", "--input", f / "log.csv", "--out", f / "afile"], "is an existing file"),
        ("replay-out-unwritable", ["replay", "--input", f / "log.csv", "--out", ro], "cannot write"),
        ("replay-vehicle-folder", ["replay", "--input", f / "log.csv", "--vehicle", f / "folder", "--out", new],
         "is a folder"),
        # --- run (see also tests/test_cli_run.py)
        ("run-out-file", ["run", "--out", f / "afile"], "is an existing file"),
        ("run-out-unwritable", ["run", "--out", ro], "cannot write"),
        ("run-scenario-folder", ["run", "--scenario", f / "folder.toml", "--out", new], "is a folder"),
        ("run-input-binary", ["run", "--input", f / "binary.csv", "--out", new], "not a text file"),
        ("run-vehicle-binary", ["run", "--vehicle", f / "binary.toml", "--out", new], "not a text file"),
        # --- evaluate
        ("evaluate-out-file", ["evaluate", "--out", f / "afile", "--quick"], "is an existing file"),
        ("evaluate-out-unwritable", ["evaluate", "--out", ro, "--quick", "--cache-dir", tmp / "cache"], "cannot write"),
        ("evaluate-vehicle-folder", ["evaluate", "--out", new, "--vehicle", f / "folder"], "is a folder"),
        ("evaluate-vehicle-syntax", ["evaluate", "--out", new, "--vehicle", f / "bad_syntax.toml",
                                     "--cache-dir", tmp / "cache"], "not valid TOML"),
        ("evaluate-vehicle-stage-key", ["evaluate", "--out", new, "--vehicle", f / "bad_rls.toml",
                                        "--cache-dir", tmp / "cache"], "rls.forgetting"),
        ("evaluate-cache-file", ["evaluate", "--out", new, "--cache-dir", f / "afile"], "is an existing file"),
        ("evaluate-cache-unwritable", ["evaluate", "--out", new, "--cache-dir", ro], "cannot write"),
        ("evaluate-scenario-unknown", ["evaluate", "--out", new, "--scenarios", "nosuch", "--cache-dir", tmp / "cache"],
         "nosuch"),
        ("evaluate-method-unknown", ["evaluate", "--out", new, "--methods", "UKF", "--cache-dir", tmp / "cache"], "UKF"),
        # --- calibrate
        ("calibrate-out-folder", ["calibrate", "--out", f / "folder"], "is an existing folder"),
        ("calibrate-out-unwritable", ["calibrate", "--out", ro / "c.toml", "--cache-dir", tmp / "cache"], "cannot write"),
        ("calibrate-vehicle-syntax", ["calibrate", "--out", new / "c.toml", "--vehicle", f / "bad_syntax.toml",
                                      "--cache-dir", tmp / "cache"], "not valid TOML"),
        ("calibrate-vehicle-stage-key", ["calibrate", "--out", new / "c.toml", "--vehicle", f / "bad_rls.toml",
                                         "--cache-dir", tmp / "cache"], "rls.forgetting"),
        ("calibrate-start-binary", ["calibrate", "--out", new / "c.toml", "--start", f / "binary.toml"], "not a text file"),
        ("calibrate-eval-unknown", ["calibrate", "--out", new / "c.toml", "--eval-scenarios", "nosuch",
                                    "--cache-dir", tmp / "cache"], "nosuch"),
        ("calibrate-budget-zero", ["calibrate", "--out", new / "c.toml", "--budget", "0"], "--budget"),
        # --- fit-tire
        ("fit-tire-input-folder", ["fit-tire", "--input", f / "folder", "--out", new / "t.toml"], "is a folder"),
        ("fit-tire-input-binary", ["fit-tire", "--input", f / "binary.csv", "--out", new / "t.toml"], "not a text file"),
        ("fit-tire-out-folder", ["fit-tire", "--input", f / "tire.csv", "--out", f / "folder"], "is an existing folder"),
        ("fit-tire-out-unwritable", ["fit-tire", "--input", f / "tire.csv", "--out", ro / "t.toml"], "cannot write"),
        ("fit-tire-vehicle-folder", ["fit-tire", "--input", f / "tire.csv", "--vehicle", f / "folder", "--out",
                                     new / "t.toml"], "is a folder"),
    ]


CASE_IDS = [c[0] for c in _cases(Path("f"), Path("t"), Path("ro"))]


@pytest.mark.parametrize("case", CASE_IDS)
def test_careless_input_is_one_line_exit_2(case, files, tmp_path, capsys):
    ro = unwritable(tmp_path) if "unwritable" in case else tmp_path / "unused"
    _, argv, needle = next(c for c in _cases(files, tmp_path, ro) if c[0] == case)
    rc, out, err = run_main(argv, capsys)
    assert rc == 2, (rc, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert needle in lines[0] and lines[0].startswith(f"vdse {argv[0]}: error: "), lines[0]
    assert "Traceback" not in err
    # nothing was made: no output folder/file, no simulation cache
    assert not (tmp_path / "new").exists()
    assert not (tmp_path / "cache").exists()


def test_write_probe_leaves_nothing_behind(tmp_path):
    """A successful probe leaves neither a probe file nor the folders it had to create."""
    from services.common import cliargs
    (tmp_path / "old").mkdir()
    assert cliargs.probe_dir(tmp_path / "old") == tmp_path / "old"
    assert list((tmp_path / "old").iterdir()) == []
    assert cliargs.probe_dir(tmp_path / "a" / "b") == tmp_path / "a" / "b"
    assert cliargs.probe_file(tmp_path / "c" / "x.toml") == tmp_path / "c" / "x.toml"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old"]


def test_error_message_names_the_path(files, tmp_path, capsys):
    rc, _, err = run_main(["replay", "--input", files / "binary.csv", "--out", tmp_path / "o"], capsys)
    assert rc == 2 and str(files / "binary.csv") in err and "offset" in err


@pytest.mark.parametrize("argv", [
    ["replay", "--input", "{f}/binary.csv", "--out", "{t}/o"],
    ["simulate", "--scenario", "serpentine", "--out", "{f}/folder"],
    ["evaluate", "--out", "{t}/o", "--vehicle", "{f}/bad_syntax.toml", "--cache-dir", "{t}/cache"],
    ["calibrate", "--out", "{f}/folder"],
], ids=["replay-binary", "simulate-out-folder", "evaluate-bad-toml", "calibrate-out-folder"])
def test_real_process_prints_no_traceback(argv, files, tmp_path):
    args = [a.format(f=files, t=tmp_path) for a in argv]
    r = subprocess.run([sys.executable, "-m", "vdse", *args], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "cache").exists()


def test_os_error_during_the_work_is_one_line(tmp_path, capsys, monkeypatch):
    """An OSError the checks could not foresee (the disk fills up while writing) is still one line."""
    log = tmp_path / "log.csv"
    from vdse.pipeline.testing import short_log
    short_log(log, "serpentine", duration=0.05)
    import vdse.commands.replay as replay

    def full(path, *a, **k):
        raise OSError(28, "No space left on device", str(path))
    monkeypatch.setattr(replay, "write_csv", full)
    rc, _, err = run_main(["replay", "--input", log, "--out", tmp_path / "o"], capsys)
    assert rc == 2 and err.strip() == f"vdse replay: error: {tmp_path / 'o' / 'estimates.csv'}: no space left on device"


def test_row_numbers_count_the_header_as_row_1(tmp_path):
    """One convention for rows in messages: row N is the file's N-th line (header = row 1)."""
    from services.common.logformat import LogError, MEASURED, read_log
    from services.common.params import ConfigError
    from vdse.tire_fit import read_samples
    p = tmp_path / "log.csv"
    p.write_text(",".join(MEASURED) + "\n" + ",".join("0" for _ in MEASURED) + "\n"
                 + ",".join("x" if c == "ax" else "0.1" for c in MEASURED) + "\n")
    with pytest.raises(LogError, match=r"column 'ax', row 3: not a number"):
        read_log(p)
    q = tmp_path / "tire.csv"
    q.write_text("# comment\nfz,slip,alpha,fx,fy\n\n2000,0.1,0,1500,0\n2000,0.2,0,oops,0\n")
    with pytest.raises(ConfigError, match=r"column 'fx', row 5: not a number: 'oops'"):
        read_samples(q)
