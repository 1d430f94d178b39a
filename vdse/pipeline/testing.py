"""Helpers for tests and demos of the distributed pipeline (short logs, replay reference)."""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from services.common.logformat import ESTIMATES, MEASURED, TRUTH, write_csv


def short_log(path: str | Path, scenario: str = "serpentine", duration: float = 3.0, rate_hz: float = 100.0,
              seed: int = 0) -> Path:
    """Simulate the first ``duration`` s of a shipped scenario and write it as a log CSV."""
    from services.sensor_sim import core as sim
    scn = sim.load_scenario(scenario)
    if hasattr(scn, "duration"):
        scn = dataclasses.replace(scn, duration=float(duration))
    log = sim.simulate(scn, rate_hz=rate_hz, seed=seed)
    order = list(MEASURED) + [c for c in TRUTH if c in log]
    write_csv(path, log, order)
    return Path(path)


def replay_columns(log: dict, state_filter: str = "asrckf", mu_method: str = "sp") -> dict[str, np.ndarray]:
    from vdse.commands.replay import replay_log
    return replay_log(log, None, state_filter, mu_method)


def max_abs_diff(a: dict, b: dict, columns=ESTIMATES) -> dict[str, float]:
    return {c: float(np.max(np.abs(np.asarray(a[c]) - np.asarray(b[c])))) for c in columns}


class Mesh:
    """Free loopback ports for named processes; each listens on its own and connects to all others."""

    def __init__(self, names):
        from services.common.zconfig import free_ports
        self.port = dict(zip(names, free_ports(len(names))))

    def args(self, name) -> list[str]:
        from services.common.zconfig import loopback_args
        return loopback_args(self.port[name], [p for n, p in self.port.items() if n != name])

    def config(self, name):
        from services.common.zconfig import loopback_config
        return loopback_config(self.port[name], [p for n, p in self.port.items() if n != name])


def wait_alive(session, vehicle_id: str, stages, timeout: float = 30.0) -> bool:
    """True once every one of ``stages`` has its liveliness token for ``vehicle_id``, False after ``timeout`` s."""
    from vdse.pipeline.measure import wait_tokens
    try:
        wait_tokens(session, f"vdse/{vehicle_id}/alive/*", stages, timeout)
    except RuntimeError:
        return False
    return True


class ConstantMuCore:
    """A stand-in friction core (for `--core vdse.pipeline.testing:constant_mu_core`): mu = 0.5, valid."""

    def initial_state(self, from_outputs=None):
        return None

    def step(self, state, inputs):
        from services.common.params import WHEELS
        out = {"t": float(inputs["t"])}
        for w in WHEELS:
            out[f"mu_{w}"] = 0.5
            out[f"mu_valid_{w}"] = 1.0
        return state, out


def constant_mu_core(vehicle_cfg, args):
    return ConstantMuCore()


def wait_until(pred, timeout: float, procs=(), poll: float = 0.02) -> bool:
    """Poll ``pred`` until it is true or ``timeout`` s pass; fail at once if one of ``procs`` died."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        for p in procs:
            assert p.alive(), f"{p.name} died:\n{p.tail()}"
        time.sleep(poll)
    return False


def compiled_and_uncompiled(code: str, folder: str | Path, timeout: float = 900.0) -> dict:
    """Run ``python -c code OUT.npz`` once compiled and once with ``NUMBA_DISABLE_JIT=1``, from the repository
    root (so ``code`` may import ``tests``); the script saves its arrays to OUT.npz.

    Parameters
    ----------
    code : str
        The script; ``sys.argv[1]`` is the file it must write (``numpy.savez``).
    folder : path
        Where the two files go.
    timeout : float
        Seconds per run.

    Returns
    -------
    dict
        ``{"compiled": NpzFile, "plain": NpzFile}``; AssertionError with the script's stderr when a run fails.
    """
    import os
    import subprocess
    import sys
    out = {}
    for mode in ("compiled", "plain"):
        env = dict(os.environ)
        env.pop("NUMBA_DISABLE_JIT", None)
        if mode == "plain":
            env["NUMBA_DISABLE_JIT"] = "1"
        f = Path(folder) / f"{mode}.npz"
        r = subprocess.run([sys.executable, "-c", code, str(f)], env=env, capture_output=True, text=True,
                           timeout=timeout, cwd=Path(__file__).resolve().parents[2])
        assert r.returncode == 0, r.stderr[-2000:]
        out[mode] = np.load(f)
    return out


def seconds_until_unlisted(session, vehicle_id: str, stage: str, since: float, limit: float = 10.0) -> float | None:
    """Seconds from ``since`` (``time.monotonic()``) until ``stage`` is missing from what ``vdse status``
    collects for ``vehicle_id`` (the start of the first query that misses it), or None after ``limit`` s."""
    import time

    from vdse.pipeline.status import collect
    while time.monotonic() - since < limit:
        t_q = time.monotonic()
        if stage not in collect(session, vehicle_id, 0.3).get(vehicle_id, {}):
            return t_q - since
        time.sleep(0.02)
    return None


def wait_listening(port: int, timeout: float = 60.0, host: str = "127.0.0.1") -> bool:
    """True once something accepts TCP connections on ``host:port`` (e.g. a router that has started), False
    after ``timeout`` s: a Zenoh client with no connect retry fails at once if it comes first."""
    import socket
    import time
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.05)
    return False
