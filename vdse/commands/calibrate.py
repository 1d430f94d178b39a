"""`vdse calibrate`: fit the adaptive Q/R constants of Eq. 21-22 on the calibration scenarios.

* **Parameters** (log-parametrised, so every constant stays positive; the Eq. 35 bounds ``q_min``,
  ``q_max``, ``r_min``, ``r_max`` are kept as they are and still clip Q and R):

  - ``grouped`` (default, 10 parameters): one log-scale per Q row (multiplies c_q[i, :] and d_q[i]),
    one per R entry (c_r1; c_r21 and c_r22 together; c_r3), and the four offsets d_r1, d_r21, d_r22, d_r3;
  - ``full`` (26 parameters): every one of c_q (9), d_q (3), kappa (3), rho (3), c_r1, d_r1, c_r21,
    d_r21, c_r22, d_r22, c_r3, d_r3;
  - ``fixed`` (6 parameters): the fixed Q and R of the SRCKF baseline (``q_fixed``, ``r_fixed``), with the
    objective on SRCKF+SP: the best fixed-noise filter, to tell what the adaptation adds from what tuning does.

  Each log-parameter is boxed to within a factor 1e4 of its start value.
* **Objective** (ASRCKF+SP, or SRCKF+SP for ``fixed``, replayed with :func:`vdse.commands.replay.replay_log`, calibration scenarios only):
  ``J = sum over scenarios of beta_RMSE[deg] / 0.15 + vx_RMSE[m/s] / 0.05 + vy_RMSE[m/s] / 0.05``,
  i.e. each error relative to its target, so J <= 3 per scenario means every target is met.
* **Optimizer**: ``scipy.optimize.minimize`` (Nelder-Mead with an initial simplex of factor-10 steps, or
  Powell) with ``maxfev = budget``; the best point evaluated is kept (never worse than the start).
"""
from __future__ import annotations

import dataclasses
import math
import os
import sys
import tempfile

import numpy as np

from .. import evaluation as ev
from services.common.params import ConfigError, load_stage_config, read_toml

BOX = math.log(1e4)
STEP = math.log(10.0)
R_KEYS = ("c_r1", "d_r1", "c_r21", "d_r21", "c_r22", "d_r22", "c_r3", "d_r3")


def _sf_config_cls():
    from services.state_ckf.core import StateFilterConfig
    return StateFilterConfig


# ------------------------------------------------------------------------------------ parametrisation
GROUPED_NAMES = ("q_scale[0]", "q_scale[1]", "q_scale[2]", "r_scale[1]", "r_scale[2]", "r_scale[3]",
                 "d_r1", "d_r21", "d_r22", "d_r3")


def _pos(v):
    return max(float(v), 1e-15)


def objective_method(mode: str) -> str:
    """The method whose errors J measures: the SRCKF baseline for ``fixed``, else the estimator."""
    return "SRCKF+SP" if mode == "fixed" else ev.MAIN


def to_theta(cfg, mode: str) -> np.ndarray:
    """The log-parameters of ``cfg`` (grouped: relative to ``cfg`` itself, i.e. zeros for the scales)."""
    if mode == "fixed":
        return np.log([_pos(v) for v in list(cfg.q_fixed) + list(cfg.r_fixed)])
    if mode == "full":
        vals = list(cfg.c_q) + list(cfg.d_q) + list(cfg.kappa) + list(cfg.rho) + [getattr(cfg, k) for k in R_KEYS]
        return np.log([_pos(v) for v in vals])
    if mode == "grouped":
        return np.array([0.0] * 6 + [math.log(_pos(getattr(cfg, k))) for k in ("d_r1", "d_r21", "d_r22", "d_r3")])
    raise ConfigError(f"unknown parametrisation {mode!r} (grouped, full, fixed)")


def from_theta(theta, start, mode: str):
    """The StateFilterConfig of log-parameters ``theta`` (grouped: scales applied to ``start``)."""
    th = np.asarray(theta, dtype=float)
    if mode == "fixed":
        v = [float(x) for x in np.exp(th)]
        return dataclasses.replace(start, q_fixed=tuple(v[0:3]), r_fixed=tuple(v[3:6]))
    if mode == "full":
        v = np.exp(th)
        kw = dict(c_q=tuple(v[0:9]), d_q=tuple(v[9:12]), kappa=tuple(v[12:15]), rho=tuple(v[15:18]))
        kw.update({k: float(x) for k, x in zip(R_KEYS, v[18:26])})
        return dataclasses.replace(start, **{k: (tuple(float(y) for y in x) if isinstance(x, tuple) else x)
                                             for k, x in kw.items()})
    sq, sr, dr = np.exp(th[0:3]), np.exp(th[3:6]), np.exp(th[6:10])
    cq = (np.asarray(start.c_q).reshape(3, 3) * sq[:, None]).ravel()
    return dataclasses.replace(
        start, c_q=tuple(float(x) for x in cq), d_q=tuple(float(x) for x in np.asarray(start.d_q) * sq),
        c_r1=float(start.c_r1 * sr[0]), c_r21=float(start.c_r21 * sr[1]), c_r22=float(start.c_r22 * sr[1]),
        c_r3=float(start.c_r3 * sr[2]), d_r1=float(dr[0]), d_r21=float(dr[1]), d_r22=float(dr[2]), d_r3=float(dr[3]))


# ------------------------------------------------------------------------------------------- TOML out
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")


def vehicle_toml(state_filter, base: dict | None = None, comment: str = "") -> str:
    """A vehicle file: the sections of ``base`` (a parsed vehicle TOML) with [state_filter] replaced."""
    lines = [f"# {ln}" for ln in comment.splitlines()] if comment else []
    for sec, table in (base or {}).items():
        if sec == "state_filter" or not isinstance(table, dict):
            continue
        lines.append(f"[{sec}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
        lines.append("")
    lines.append("[state_filter]")
    for f in dataclasses.fields(state_filter):
        lines.append(f"{f.name} = {_toml_value(getattr(state_filter, f.name))}")
    lines.append("")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ objective
def objective_terms(metrics: dict) -> float:
    s = metrics["state"]
    return s["beta_rmse_deg"] / ev.BETA_RMSE_DEG + s["vx_rmse"] / ev.VX_RMSE + s["vy_rmse"] / 0.05


def _replay_metrics(job):
    log, toml_text, method = job
    from ..metrics import compute_metrics
    fd, path = tempfile.mkstemp(suffix=".toml", prefix="vdse_cal_")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(toml_text)
        est = ev.run_method(log, method, path)
    finally:
        os.unlink(path)
    return compute_metrics(est, log)


class Objective:
    """J(config) over a fixed set of logs; counts evaluations and keeps the best point."""

    def __init__(self, logs: dict, base: dict | None, jobs: int = 1, replay_method: str = ev.MAIN):
        self.logs, self.base, self.jobs, self.replay_method = logs, base, jobs, replay_method
        self.nfev, self.best, self.best_cfg, self.history = 0, math.inf, None, []
        self._pool = None
        if jobs > 1 and len(logs) > 1:
            from concurrent.futures import ProcessPoolExecutor
            self._pool = ProcessPoolExecutor(max_workers=jobs)

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()

    def metrics(self, cfg) -> dict:
        text = vehicle_toml(cfg, self.base)
        jobs = [(log, text, self.replay_method) for log in self.logs.values()]
        outs = list(self._pool.map(_replay_metrics, jobs)) if self._pool else [_replay_metrics(j) for j in jobs]
        return dict(zip(self.logs, outs))

    def __call__(self, cfg) -> float:
        try:
            ms = self.metrics(cfg)
            j = float(sum(objective_terms(m) for m in ms.values()))
        except (FloatingPointError, np.linalg.LinAlgError, ValueError):
            j = math.inf
        if not math.isfinite(j):
            j = 1e6
        self.nfev += 1
        self.history.append(j)
        if j < self.best:
            self.best, self.best_cfg = j, cfg
        return j


def calibrate(start, logs: dict, budget: int, mode: str = "grouped", method: str = "nelder-mead",
              base: dict | None = None, jobs: int = 1, log_fn=None):
    """Minimise J from ``start``; returns (best config, J(start), J(best), number of evaluations)."""
    from scipy.optimize import minimize

    if budget < 1:
        raise ConfigError(f"--budget must be >= 1, got {budget}")
    obj = Objective(logs, base, jobs, objective_method(mode))
    try:
        theta0 = to_theta(start, mode)
        j0 = obj(start)
        if log_fn:
            log_fn(f"start: J = {j0:.4f}")
        lo, hi = theta0 - BOX, theta0 + BOX

        def f(theta):
            if obj.nfev >= budget:
                return obj.best  # budget spent: make the optimizer stop moving
            j = obj(from_theta(np.clip(theta, lo, hi), start, mode))
            if log_fn:
                log_fn(f"eval {obj.nfev}/{budget}: J = {j:.4f} (best {obj.best:.4f})")
            return j

        if budget > 1:
            n = len(theta0)
            if method == "nelder-mead":
                simplex = np.vstack([theta0] + [theta0 + STEP * np.eye(n)[i] for i in range(n)])
                minimize(f, theta0, method="Nelder-Mead", bounds=list(zip(lo, hi)),
                         options={"maxfev": budget - 1, "initial_simplex": simplex, "xatol": 1e-3, "fatol": 1e-4})
            elif method == "powell":
                minimize(f, theta0, method="Powell", bounds=list(zip(lo, hi)),
                         options={"maxfev": budget - 1, "xtol": 1e-2, "ftol": 1e-4})
            else:
                raise ConfigError(f"unknown method {method!r} (nelder-mead, powell)")
    finally:
        obj.close()
    return obj.best_cfg, j0, obj.best, obj.nfev


# ---------------------------------------------------------------------------------------------- CLI
def add_arguments(p):
    import argparse
    from services.common import cliargs
    toml = cliargs.input_file(True, "vehicle TOML file")
    p.add_argument("--out", required=True, type=cliargs.output_file, metavar="FILE.toml",
                   help="vehicle TOML with the fitted [state_filter]")
    p.add_argument("--budget", type=cliargs.integer(1), default=40, metavar="N", help="objective evaluations (maxfev)")
    p.add_argument("--seed", type=cliargs.seed, default=0, metavar="N", help="sensor-noise seed of the simulated logs")
    p.add_argument("--vehicle", type=toml, metavar="FILE",
                   help="base vehicle TOML, its sections are copied to --out (default: the paper's car)")
    p.add_argument("--start", type=toml, metavar="FILE", help="vehicle TOML whose [state_filter] is the start point "
                                                               "(default: --vehicle's, else the defaults)")
    p.add_argument("--scenarios", default="calibration", metavar="SET|NAME,...",
                   help="calibration scenarios: a set or comma-separated names")
    p.add_argument("--eval-scenarios", default="evaluation", metavar="SET|NAME,...|none",
                   help="scenarios for the before/after comparison")
    p.add_argument("--duration", type=cliargs.number(0.0, lo_open=True, unit="s"), metavar="S",
                   help="truncate every scenario to its first S seconds (default: full length)")
    p.add_argument("--params", choices=("grouped", "full", "fixed"), default="grouped",
                   help="parametrisation (fixed: the SRCKF baseline's fixed Q and R)")
    p.add_argument("--optimizer", choices=("nelder-mead", "powell"), default="nelder-mead",
                   help="scipy.optimize.minimize method")
    p.add_argument("--method", dest="optimizer", choices=("nelder-mead", "powell"), default=argparse.SUPPRESS,
                   help=argparse.SUPPRESS)      # the old spelling of --optimizer
    p.add_argument("--cache-dir", type=cliargs.output_dir, metavar="DIR",
                   help=f"simulated-log cache (default: {ev.default_cache_dir()})")
    p.add_argument("--jobs", type=cliargs.jobs, default=1, metavar="N", help="parallel replays over scenarios")


def _logs(names, seed, duration, cache_dir):
    return {n: ev.simulate_cached(n, seed, 100.0, duration, cache_dir) for n in names}


def _state_line(name, m):
    s = m["state"]
    return (f"{name:<20} vx {s['vx_rmse']:.4f} m/s  vy {s['vy_rmse']:.4f} m/s  r {s['yaw_rate_rmse']:.5f} rad/s  "
            f"beta {s['beta_rmse_deg']:.4f} deg  J {objective_terms(m):.3f}")


def run(args) -> int:
    from services.common import cliargs
    from .common import check_vehicle_file
    cls = _sf_config_cls()
    # every check before the first simulation: the TOML files, the scenarios, then the output paths
    check_vehicle_file(args.vehicle)
    base = read_toml(args.vehicle) if args.vehicle else None
    start = load_stage_config(cls, "state_filter", args.start or args.vehicle)
    cal_names = ev.select_scenarios(args.scenarios)
    eval_names = ([] if not args.eval_scenarios or args.eval_scenarios == "none"
                  else ev.select_scenarios(args.eval_scenarios))
    out = cliargs.probe_file(args.out)
    cliargs.probe_dir(args.cache_dir if args.cache_dir is not None else ev.default_cache_dir(), "--cache-dir")
    non_cal = [n for n in cal_names if n in ev.select_scenarios("evaluation")]
    if non_cal:
        print(f"warning: calibrating on evaluation scenario(s) {', '.join(non_cal)}", file=sys.stderr)
    logs = _logs(cal_names, args.seed, args.duration, args.cache_dir)
    print(f"calibrating {args.params} parameters on {', '.join(logs)} "
          f"({sum(len(l['t']) for l in logs.values())} samples), budget {args.budget}, {args.optimizer}")
    print("objective J = sum over scenarios of beta_RMSE/0.15 deg + vx_RMSE/0.05 m/s + vy_RMSE/0.05 m/s "
          f"({objective_method(args.params)})")
    best, j0, j1, nfev = calibrate(start, logs, args.budget, args.params, args.optimizer, base, args.jobs,
                                   log_fn=lambda s: print(s, file=sys.stderr))
    print(f"calibration set: J {j0:.4f} -> {j1:.4f} ({100 * (j1 - j0) / j0:+.1f} %) in {nfev} evaluations")
    comment = (f"Written by `vdse calibrate` (budget {args.budget}, seed {args.seed}, {args.params}, {args.optimizer}"
               + (f", truncated to {args.duration:g} s" if args.duration else "") +
               f") on {', '.join(logs)}: J {j0:.4f} -> {j1:.4f}.")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(vehicle_toml(best, base, comment))
    load_stage_config(cls, "state_filter", out)  # round-trip check
    if eval_names:
        elogs = _logs(eval_names, args.seed, args.duration, args.cache_dir)
        obj = Objective(elogs, base, args.jobs, objective_method(args.params))
        try:
            before, after = obj.metrics(start), obj.metrics(best)
        finally:
            obj.close()
        print("evaluation scenarios, before (start):")
        for n, m in before.items():
            print("  " + _state_line(n, m))
        print("evaluation scenarios, after (calibrated):")
        for n, m in after.items():
            print("  " + _state_line(n, m))
        jb = sum(objective_terms(m) for m in before.values())
        ja = sum(objective_terms(m) for m in after.values())
        print(f"evaluation set: J {jb:.4f} -> {ja:.4f} ({100 * (ja - jb) / jb:+.1f} %)")
    print(f"wrote {out}")
    return 0
