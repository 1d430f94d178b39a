"""`vdse run` talks: it checks before it starts a stage, prints and stores its stages' endpoints, shows
progress on a terminal only, ends with a short table, and on Ctrl-C keeps what it has."""
from __future__ import annotations

import json
import os
import pty
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from services.common.logformat import ESTIMATES, read_log
from vdse.cli import main
from vdse.pipeline import supervisor
from vdse.pipeline.testing import max_abs_diff, replay_columns, short_log

STAGES = ("tire_force_rls", "state_ckf", "mu_sp")


@pytest.fixture(scope="module")
def log1s(tmp_path_factory):
    return short_log(tmp_path_factory.mktemp("logs") / "serp1s.csv", "serpentine", duration=1.0)


@pytest.mark.parametrize("argv,needle", [
    (["--scenario", "nosuch"], "nosuch: no such scenario"),
    (["--log", "nope.csv"], "nope.csv: no such file"),
    (["--input", "nope.csv"], "nope.csv: no such file"),
    (["--rate", "0"], "argument --rate: must be >= 1 Hz"),
    (["--rate", "nan"], "argument --rate: must be finite"),
    (["--max-samples", "-3"], "argument --max-samples: must be >= 1, got -3"),
    (["--max-samples", "0"], "argument --max-samples: must be >= 1, got 0"),
    (["--timeout", "0"], "argument --timeout: must be > 0"),
    (["--vehicle-id", "car/7"], "argument --vehicle-id"),
    (["--seed", "-1"], "argument --seed: must be >= 0"),
], ids=["scenario", "log", "input", "rate0", "rate-nan", "max-samples-neg", "max-samples-0", "timeout",
        "vehicle-id", "seed"])
def test_run_checks_before_it_starts_a_stage(argv, needle, tmp_path, capsys, monkeypatch):
    def no_start(*a, **k):
        raise AssertionError("a stage was started before the inputs were checked")
    monkeypatch.setattr(supervisor, "start", no_start)
    monkeypatch.chdir(tmp_path)
    t0 = time.monotonic()
    rc = main(["run", "--out", str(tmp_path / "run"), *argv])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run").exists()                # no partial output folder
    assert time.monotonic() - t0 < 30                      # at once (a functional bound, not a speed test)


def test_run_rejects_a_log_that_the_schema_refuses_with_its_row(tmp_path, capsys, monkeypatch, log1s):
    """A cell the sensors schema refuses (here a wheel speed of 1e6 rad/s) is named by row before any stage."""
    lines = log1s.read_text().splitlines()
    header = lines[0].split(",")
    row = lines[3].split(",")
    row[header.index("omega_fl")] = "1e6"
    lines[3] = ",".join(row)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    monkeypatch.setattr(supervisor, "start", lambda *a, **k: pytest.fail("a stage was started"))
    rc = main(["run", "--input", str(bad), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 2 and "row 4" in err and "omega_fl" in err, err
    assert not (tmp_path / "run").exists()


def _read_all(fd, sink):
    while True:
        try:
            data = os.read(fd, 4096)
        except OSError:
            return
        if not data:
            return
        sink.append(data)


@pytest.mark.parametrize("terminal", [False, True], ids=["pipe", "terminal"])
def test_run_prints_endpoints_progress_only_on_a_terminal_and_a_summary(terminal, log1s, tmp_path):
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "vdse", "run", "--input", str(log1s), "--out", str(out)]
    if terminal:
        master, slave = pty.openpty()
        p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=slave, text=True)
        os.close(slave)
        chunks: list[bytes] = []
        reader = threading.Thread(target=_read_all, args=(master, chunks), daemon=True)
        reader.start()
        stdout, _ = p.communicate(timeout=300)
        reader.join(10)
        os.close(master)
        stderr = b"".join(chunks).decode(errors="replace")
    else:
        r = subprocess.run(argv, capture_output=True, text=True, timeout=300)
        p, stdout, stderr = r, r.stdout, r.stderr
    assert p.returncode == 0, stderr
    n = len(read_log(log1s)["t"])
    # endpoints: printed and stored, one entry per process, each with its pid and a loopback endpoint
    eps = json.loads((out / "endpoints.json").read_text())
    assert [e["stage"] for e in eps] == ["recorder", *STAGES, "sensor_sim"]
    pids = json.loads((out / "pids.json").read_text())
    for e in eps:
        assert isinstance(e["pid"], int) and len(e["endpoints"]) == 1
        assert e["endpoints"][0].startswith("tcp/127.0.0.1:")
        assert e["endpoints"][0] in stderr and str(e["pid"]) in stderr
        if e["stage"] != "recorder":
            assert pids[e["stage"]] == e["pid"]
    # progress: a bar (samples, rate, lost) on the terminal, nothing on the pipe
    if terminal:
        assert f"{n}/{n}" in stderr and "sample/s" in stderr and "lost=0" in stderr, stderr
    else:
        assert "sample/s" not in stderr and "\r" not in stderr and "%|" not in stderr, stderr
    # the summary: short and readable, the JSON only in the folder
    assert "{" not in stdout and len(stdout.splitlines()) <= 25, stdout
    assert stdout.splitlines()[0].startswith(f"{log1s}: {n} of {n} samples estimated, 0 lost, lockstep")
    metrics = json.loads((out / "metrics.json").read_text())
    assert f"{metrics['state']['beta_rmse_deg']:.4g}" in stdout
    for s in STAGES:
        assert any(ln.startswith(s + " ") and ln.split()[1] == str(n) for ln in stdout.splitlines()), stdout
    # every output accounted for: published = processed + republished (re-sent inputs answered again)
    assert "republished" in stdout
    for ln in stdout.splitlines():
        if ln.split() and ln.split()[0] in STAGES:
            processed, published, republished = (int(x) for x in ln.split()[1:4])
            assert published == processed + republished, ln


def _signal_state(pid: int) -> str:
    """The blocked, ignored and caught signal masks of process ``pid`` (/proc), for a failure's message."""
    try:
        lines = open(f"/proc/{pid}/status").read().splitlines()
    except OSError as e:
        return str(e)
    return "; ".join(ln for ln in lines if ln.startswith(("SigBlk", "SigIgn", "SigCgt")))


def test_ctrl_c_writes_what_it_has(tmp_path):
    """SIGINT mid-run: exit 130, a message, and the samples estimated so far in estimates.csv (each equal
    to the replay of the same samples) with metrics.json and run.json marked interrupted."""
    log = short_log(tmp_path / "long.csv", "serpentine", duration=60.0)
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "vdse", "run", "--input", str(log), "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 120
        while time.monotonic() < end:
            pids = json.loads((out / "pids.json").read_text()) if (out / "pids.json").exists() else {}
            if "sensor_sim" in pids:
                break
            time.sleep(0.1)
        assert "sensor_sim" in pids, "the run did not start"
        time.sleep(3.0)
        sig_state = _signal_state(p.pid)
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, (sig_state, stderr)
    assert "interrupted: wrote the" in stderr and "partial results" in stderr, stderr
    run = json.loads((out / "run.json").read_text())
    total = len(read_log(log)["t"])
    assert run["interrupted"] is True and 0 < run["estimated"] < total
    est = read_log(out / "estimates.csv", ESTIMATES)
    assert len(est["t"]) == run["estimated"]
    assert (out / "metrics.json").exists()
    full = read_log(log)
    ref = replay_columns({c: v[: run["estimated"]] for c, v in full.items()})
    assert max(max_abs_diff(est, ref).values()) <= 1e-9
    assert f"of {total} samples" in stdout
    for name, pid in pids.items():          # and every stage was stopped
        try:
            os.kill(pid, 0)
            alive = open(f"/proc/{pid}/stat").read().split()[2] != "Z"
        except (ProcessLookupError, FileNotFoundError):
            alive = False
        assert not alive, f"{name} (pid {pid}) still running"
    assert np.all(np.diff(est["t"]) > 0)


class _FakeProc:
    """A stage process whose CPU time the test sets (None: not readable, as without /proc)."""

    def __init__(self, name, cpu=0.0):
        self.name, self.cpu = name, cpu

    def cpu_seconds(self):
        return self.cpu


def test_the_start_waits_while_the_stages_work_and_gives_up_once_they_stop_working():
    """A cold compile cache on a slow machine takes longer than any fixed wait; a hung stage must still be
    noticed: the start counts as stalled only after START_STALL_S without START_WORK_S of CPU in all."""
    from vdse.pipeline.run import START_STALL_S, START_WORK_S, StartWatch
    now = [0.0]
    procs = [_FakeProc("tire_force_rls"), _FakeProc("state_ckf")]
    watch = StartWatch(procs, clock=lambda: now[0])
    for _ in range(100):                      # 100 s of compiling: one CPU second per second in state_ckf
        now[0] += 1.0
        procs[1].cpu += 1.0
        assert not watch.stalled()
    procs[1].cpu += 0.9 * START_WORK_S       # then (hung) less than START_WORK_S over the stall window
    now[0] += START_STALL_S - 0.5
    assert not watch.stalled()
    now[0] += 1.0
    assert watch.stalled()
    blind = StartWatch([_FakeProc("mu_sp", cpu=None)], clock=lambda: now[0])
    now[0] += 10 * START_STALL_S
    assert not blind.stalled()                 # not readable: only the overall limit applies


def test_a_stage_process_reports_the_cpu_time_it_uses(tmp_path):
    if not os.path.exists("/proc/self/stat"):
        pytest.skip("no /proc here: the start then waits START_BLIND_S")
    busy = subprocess.Popen([sys.executable, "-c", "import time\nt = time.process_time()\n"
                             "while time.process_time() - t < 0.6: pass\ntime.sleep(30)"])
    try:
        proc = supervisor.Proc("busy", busy)
        deadline = time.monotonic() + 30.0
        while (proc.cpu_seconds() or 0.0) < 0.5 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert 0.5 <= proc.cpu_seconds() < 5.0
    finally:
        busy.kill()
        busy.wait()
    assert supervisor.Proc("gone", busy).cpu_seconds() is None
