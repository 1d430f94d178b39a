"""Start the stages as separate processes (subprocess: never fork after zenoh.open) and stop them cleanly."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

#: stage -> python module
MODULES = {"sensor_sim": "services.sensor_sim", "tire_force_rls": "services.tire_force_rls",
           "state_ckf": "services.state_ckf", "mu_sp": "services.mu_sp"}

ESTIMATOR_STAGES = ("tire_force_rls", "state_ckf", "mu_sp")


def proc_cpu(pid: int) -> float:
    """utime + stime [s] of ``pid``, from ``/proc/<pid>/stat``; NaN where it cannot be read (the process is
    gone, or no ``/proc``: macOS, Windows).

    Parameters
    ----------
    pid : int

    Returns
    -------
    float
    """
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            f = fh.read().rsplit(b")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log_path: Path | None = None
    argv: list[str] = field(default_factory=list)

    def alive(self) -> bool:
        return self.popen.poll() is None

    def cpu_seconds(self) -> float | None:
        """CPU time [s] the process has used so far (:func:`proc_cpu`); None where there is no ``/proc``
        (macOS, Windows) or the process is gone."""
        c = proc_cpu(self.popen.pid)
        return None if math.isnan(c) else c

    def tail(self, n: int = 20) -> str:
        if self.log_path and self.log_path.exists():
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        return ""


def start(name: str, args: list[str], log_dir: Path | None = None, module: str | None = None,
          env: dict | None = None, own_group: bool = False) -> Proc:
    """Start stage ``name`` as ``python -m services.<name> ARGS``, output to ``log_dir/<name>.log``.

    Parameters
    ----------
    name : str
        The stage (a key of :data:`MODULES` unless ``module`` is given).
    args : list of str
        Its command-line arguments.
    log_dir : Path or None
        Folder of ``<name>.log`` (stdout and stderr); None: inherit this process's.
    module : str or None
        The module to run (default: the stage's).
    env : dict or None
        The environment (default: this process's).
    own_group : bool
        Start it in a process group of its own, so that a Ctrl-C on the terminal reaches only the parent,
        which then stops it (`vdse run` does, to write its results first).

    Returns
    -------
    Proc
        The running process.
    """
    argv = [sys.executable, "-m", module or MODULES[name], *args]
    penv = dict(os.environ if env is None else env)
    penv.setdefault("PYTHONUNBUFFERED", "1")
    for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        penv.setdefault(v, "1")   # tiny matrices: threaded BLAS only spins (see services/state_ckf/__init__)
    if log_dir is not None:
        log_dir.mkdir(parents=True, exist_ok=True)
        path = log_dir / f"{name}.log"
        fh = open(path, "ab")
        try:
            p = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=penv,
                                 process_group=0 if own_group else None)
        finally:
            fh.close()
    else:
        path = None
        p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, env=penv, process_group=0 if own_group else None)
    return Proc(name, p, path, argv)


def stop(proc: Proc, timeout: float = 2.0) -> int:
    """SIGINT, then SIGTERM, then SIGKILL, each after ``timeout`` s; returns the exit code."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        if proc.popen.poll() is not None:
            return proc.popen.returncode
        try:
            proc.popen.send_signal(sig)
        except ProcessLookupError:
            break
        try:
            return proc.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            pass
    if proc.popen.poll() is None:
        print(f"vdse: {proc.name} (pid {proc.popen.pid}) did not stop: SIGKILL", file=sys.stderr)
        proc.popen.kill()
    return proc.popen.wait(timeout)


def stop_all(procs: list[Proc], timeout: float = 2.0) -> dict[str, int]:
    """Stop all: signal every process at once, then escalate for those still running."""
    codes: dict[str, int] = {}
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        running = [p for p in procs if p.popen.poll() is None]
        if not running:
            break
        if sig == signal.SIGKILL:
            for p in running:
                print(f"vdse: {p.name} (pid {p.popen.pid}) did not stop: SIGKILL", file=sys.stderr)
        for p in running:
            try:
                p.popen.send_signal(sig)
            except ProcessLookupError:
                pass
        end = time.monotonic() + timeout
        for p in running:
            try:
                p.popen.wait(max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
    for p in procs:
        codes[p.name] = p.popen.wait(timeout)
    return codes


def wait_tokens(session, key: str, names, timeout: float, check=None) -> None:
    """Wait until the liveliness tokens under ``key`` (e.g. ``vdse/ego/alive/*``) include every one of ``names``.

    Parameters
    ----------
    session : zenoh.Session
    key : str
        Key expression of the tokens; a token's last chunk is its name.
    names : iterable of str
    timeout : float
        Seconds; then TimeoutError naming the missing ones.
    check : callable, optional
        Called before each query (e.g. to raise when a process died).
    """
    end = time.monotonic() + timeout
    seen: set[str] = set()
    while time.monotonic() < end:
        if check is not None:
            check()
        seen = set()
        for r in session.liveliness().get(key, timeout=0.5):
            if r.ok is not None:
                seen.add(str(r.ok.key_expr).rsplit("/", 1)[-1])
        if set(names) <= seen:
            return
        time.sleep(0.1)
    raise TimeoutError(f"not alive after {timeout} s: {sorted(set(names) - seen)}")


def runs_dir() -> Path:
    """Where each live ``vdse run`` registers its stages' endpoints, so that ``vdse status`` finds them:
    ``$VDSE_RUNS_DIR``, else ``$XDG_RUNTIME_DIR/vdse/runs``, else ``~/.cache/vdse/runs``."""
    if os.environ.get("VDSE_RUNS_DIR"):
        return Path(os.environ["VDSE_RUNS_DIR"])
    base = os.environ.get("XDG_RUNTIME_DIR") or str(Path.home() / ".cache")
    return Path(base) / "vdse" / "runs"


def register_run(out: Path, rows: list[dict]) -> Path | None:
    """Write this process's entry in :func:`runs_dir` (its output folder and the endpoints ``rows``).

    Returns
    -------
    Path or None
        The entry (remove it with :func:`unregister_run`); None when the folder cannot be written (then
        ``vdse status`` needs ``--run DIR`` or ``--connect``).
    """
    import json
    d = runs_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
        p = d / f"{os.getpid()}.json"
        tmp = p.with_name(f".{p.name}.tmp")
        tmp.write_text(json.dumps({"pid": os.getpid(), "out": str(out), "endpoints": rows}))
        os.replace(tmp, p)
        return p
    except OSError:
        return None


def unregister_run() -> None:
    """Remove this process's entry of :func:`runs_dir` (if any)."""
    try:
        (runs_dir() / f"{os.getpid()}.json").unlink()
    except OSError:
        pass


def live_runs() -> list[dict]:
    """The entries of :func:`runs_dir` whose ``vdse run`` process is alive (stale ones are removed)."""
    import json
    out = []
    d = runs_dir()
    for p in sorted(d.glob("*.json")) if d.is_dir() else []:
        try:
            entry = json.loads(p.read_text())
            os.kill(int(entry["pid"]), 0)
        except ProcessLookupError:
            p.unlink(missing_ok=True)
            continue
        except (OSError, ValueError, KeyError, TypeError):
            continue
        out.append(entry)
    return out
