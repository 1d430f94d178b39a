"""What every bench records beside its figures: the machine, its CPU, its load, the software and the code.

A bench prints its figures and writes them as JSON (``bench/results/<name>.json`` by default) with
:func:`write_result`; ``python bench/render_results.py`` renders the docs' results blocks from those files. A figure in a doc always names the bench that made it.
"""
from __future__ import annotations

import functools
import json
import os
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"


def cpu_model() -> str:
    """The CPU model from /proc/cpuinfo ("?" where there is none)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "?"


@functools.cache
def git_commit() -> str:
    """The commit of the code this process runs: the checked-out commit at the first call in the process,
    with "+dirty" when services/ or vdse/ had uncommitted changes then. A bench or an analysis asks at its
    start (:func:`machine_line`), so a long run that writes its JSON after a later commit still names the
    code it ran."""
    try:
        head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no", "--",
                                "vdse", "services"], capture_output=True, text=True).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "?"


def machine() -> dict[str, Any]:
    """The machine, the software and the code of this run.

    Returns
    -------
    dict
        ``cpu``, ``logical_cpus``, ``load_average`` (1, 5, 15 min at the call), ``python``, versions of numpy,
        numba, scipy and eclipse-zenoh where importable, ``commit``, ``time`` (UTC, ISO 8601).
    """
    info: dict[str, Any] = {"cpu": cpu_model(), "logical_cpus": os.cpu_count(),
                            "python": f"{platform.python_implementation()} {platform.python_version()}",
                            "commit": git_commit(), "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    try:
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        info["load_average"] = None
    for mod, name in (("numpy", "numpy"), ("numba", "numba"), ("scipy", "scipy"), ("zenoh", "eclipse-zenoh")):
        try:
            from importlib.metadata import version
            info[name] = version(name)
        except Exception:  # noqa: BLE001 - not installed
            info[name] = None
    return info


def machine_line(info: dict[str, Any] | None = None) -> str:
    """A one-line account of :func:`machine` for a bench's header."""
    m = info or machine()
    return (f"{m['cpu']} ({m['logical_cpus']} cpus, load {m['load_average']}), {m['python']}, numpy {m['numpy']}, "
            f"numba {m['numba']}, zenoh {m['eclipse-zenoh']}, code {m['commit']}")


def public_command(command: str) -> str:
    """``command`` with every absolute path shortened to its last part (``/home/me/runs/x`` -> ``x``): the JSON
    is committed, and a machine's own paths do not belong in the repository."""
    import shlex
    try:
        words = shlex.split(command)
    except ValueError:
        return command
    return " ".join(shlex.quote(Path(w).name if os.path.isabs(w) else w) for w in words)


def write_result(name: str, figures: dict[str, Any], command: str, path: str | Path | None = None) -> Path:
    """Write a bench's figures as JSON with the machine they were measured on.

    Parameters
    ----------
    name : str
        The bench (its file name without .py).
    figures : dict
        Name -> value (and, where a row of the README's performance table comes from it, the keys the
        renderer reads: see bench/render_results.py).
    command : str
        The command that made them.
    path : path, optional
        Default ``bench/results/<name>.json``.

    Returns
    -------
    Path
    """
    p = Path(path) if path is not None else RESULTS / f"{name}.json"
    command = public_command(command)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps({"bench": name, "command": command, "machine": machine(), "figures": figures},
                            indent=1) + "\n")
    return p


def write_analysis(script: str | Path, figures: dict[str, Any], argv: list[str] | None,
                   path: str | Path | None = None) -> Path:
    """Write an analysis script's figures (:func:`write_result`) to ``analysis/results/<name>.json`` and say so.

    Parameters
    ----------
    script : path
        The script's ``__file__`` (its name is the result's, its folder holds ``results/``).
    figures : dict
        Name -> value.
    argv : list of str, optional
        The script's arguments (None: ``sys.argv[1:]``), written with the command.
    path : path, optional
        Write here instead.

    Returns
    -------
    Path
    """
    import sys

    script = Path(script).resolve()
    args = argv if argv is not None else sys.argv[1:]
    command = f"python {script.parent.name}/{script.name} " + " ".join(args)
    out = write_result(script.stem, figures, command.strip(), path or script.parent / "results" / f"{script.stem}.json")
    print(f"written {out}")
    return out
