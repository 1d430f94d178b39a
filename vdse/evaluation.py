"""Evaluation of the estimator on the simulated scenarios (``vdse evaluate``, ``vdse calibrate``).

The estimator is judged as a customer's car would judge it: on every scenario of the evaluation set, on
each shipped car, at 100 Hz, 300 Hz and 1 kHz, over 10 sensor-noise seeds, and a figure counts by its worst
seed. ``--quick`` keeps one seed and one rate.

Methods (state filter + friction estimator + the friction fed back to the state filter), each run with
:class:`vdse.estimator.Estimator`:

* ``ASRCKF+SP`` - the paper's estimator (adaptive SRCKF, similarity principle), mu fed back by its
  interval (the default ``mu_feedback = "interval"``);
* ``SRCKF+SP``  - the fixed-noise baseline with the paper's Q and R;
* ``ASRCKF+SS`` - the slip-slope friction baseline;
* ``ASRCKF no-fb`` - ASRCKF+SP with the friction feedback off (``initial_mu`` always);
* ``ASRCKF true-mu`` - ASRCKF+SP fed the simulator's true mu: what perfect friction knowledge would give.

Targets (the issues' numbers; each is checked per scenario, car and rate on the worst seed):

* state (ASRCKF+SP): ``vx_rmse`` <= 0.05 m/s, ``beta_rmse`` <= 0.10 deg, ``yaw_rate_rmse`` below the gyro's
  noise (0.3 deg/s RMS); ``rate_ratio``: the 1 kHz figures at most 1.25 x the 100 Hz ones; ``bounded``: no
  method diverges (v_X RMSE <= 1 m/s and beta RMSE <= 5 deg, every method, the paper-constant SRCKF
  included); ``feedback``: with its own mu the state is at most 5 % worse than with the feedback off (beta
  and v_X RMSE, mean over the seeds);
* friction (ASRCKF+SP; definitions in :mod:`vdse.metrics`): ``mu_coverage`` >= 90 % per wheel;
  ``mu_precision`` >= 98 % of the valid samples within 5 % and ``mu_valid_max`` <= 8 %; ``mu_recall`` >= 70 % of
  the observable samples on every wheel with >= 2 % observable samples; ``mu_detection`` <= 0.3 s for a drop
  of the true mu to <= 0.35 x its value under a wheel that then carries more than half of the new mu;
  ``sp_vs_ss``: SP's recall and precision at least SS's wherever either has observable samples.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping

import numpy as np

from services.common.params import WHEELS, ConfigError

from .metrics import compute_metrics, observable_mask, state_nees


@dataclass(frozen=True)
class Method:
    """An evaluation method: state filter, friction estimator, and what the state filter is fed."""

    state_filter: str
    mu_method: str
    feedback: str = "interval"      # StateFilterConfig.mu_feedback, or "truth"


METHODS: dict[str, Method] = {
    "ASRCKF+SP": Method("asrckf", "sp"),
    "SRCKF+SP": Method("srckf", "sp"),
    "ASRCKF+SS": Method("asrckf", "ss"),
    "ASRCKF no-fb": Method("asrckf", "sp", "off"),
    "ASRCKF true-mu": Method("asrckf", "sp", "truth"),
}
MAIN = "ASRCKF+SP"

RATES = (100.0, 300.0, 1000.0)
SEEDS = tuple(range(10))

# thresholds of the issues
VX_RMSE, BETA_RMSE_DEG, YAW_RATE_RMSE = 0.05, 0.10, math.radians(0.3)
RATE_RATIO, FEEDBACK_RATIO = 1.25, 1.05
BOUNDED_VX, BOUNDED_BETA = 1.0, 5.0
MU_COVERAGE, MU_PRECISION, MU_VALID_MAX, MU_RECALL, MU_OBSERVABLE_MIN = 0.90, 0.98, 0.08, 0.70, 0.02
DETECT_S, DROP_RATIO = 0.3, 0.35


# ----------------------------------------------------------------------------------------- scenarios, cars
def select_scenarios(spec: str | None = "evaluation") -> list[str]:
    """A set name ("evaluation", "calibration", "all") or comma-separated scenario names -> names."""
    from services.sensor_sim.core import list_scenarios, load_scenario

    spec = (spec or "evaluation").strip()
    shipped = list_scenarios()
    sets = {s.set for s in shipped}
    if spec == "all":
        return [s.name for s in shipped]
    if spec in sets:
        return [s.name for s in shipped if s.set == spec]
    names = [n.strip() for n in spec.split(",") if n.strip()]
    if not names:
        raise ConfigError(f"no scenario in {spec!r}")
    for n in names:
        load_scenario(n)  # raises ConfigError for an unknown name
    return names


def shipped_cars() -> dict[str, str | None]:
    """Car name -> the estimator's vehicle file (None: the paper car's defaults), for every car the simulator
    ships."""
    from services.sensor_sim.core import list_cars

    return {c.name: str(c.estimator_vehicle_file) for c in list_cars()}


def select_cars(spec: str | None) -> dict[str, str | None]:
    """"all" or comma-separated car names -> {name: vehicle file}."""
    cars = shipped_cars()
    if spec in (None, "", "all"):
        return cars
    names = [n.strip() for n in spec.split(",") if n.strip()]
    unknown = [n for n in names if n not in cars]
    if unknown or not names:
        raise ConfigError(f"--cars {spec!r}: unknown car(s) {', '.join(unknown) or '(none)'} "
                          f"(known: {', '.join(cars)})")
    return {n: cars[n] for n in names}


def _sim_fingerprint(scenario, car) -> str:
    """Hash of the scenario definition, the car and the simulator's sources and car files, so a changed
    simulator or car re-simulates."""
    import services.sensor_sim as ss

    h = hashlib.sha256(repr(scenario).encode() + repr(car).encode())
    root = Path(ss.__file__).parent
    for p in sorted(root.glob("*.py")) + sorted((root / "cars").glob("*.toml")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def default_cache_dir() -> Path:
    base = os.environ.get("VDSE_CACHE") or os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "vdse")
    return Path(base) / "sim"


def simulate_cached(name: str, seed: int = 0, rate_hz: float = 100.0, duration: float | None = None,
                    cache_dir: str | Path | None = None, car: str | None = None) -> dict[str, np.ndarray]:
    """The simulated log of scenario ``name`` on ``car`` (None: the paper car), truncated to ``duration`` s,
    cached as .npz keyed by scenario, car, seed, rate, duration and a fingerprint of the simulator.

    Parameters
    ----------
    name : str
        A shipped scenario.
    seed : int
        The sensor-noise seed.
    rate_hz : float
        The log rate.
    duration : float, optional
        Truncate the scenario [s].
    cache_dir : path, optional
        Default :func:`default_cache_dir`.
    car : str, optional
        A car of :func:`shipped_cars`.

    Returns
    -------
    dict of str to arrays
        The log with its truth columns.
    """
    from services.sensor_sim import core as sim

    sc = sim.load_scenario(name)
    if duration is not None:
        if not duration > 0:
            raise ConfigError(f"duration must be > 0 s, got {duration}")
        sc = dataclasses.replace(sc, duration=min(float(duration), sc.duration))
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = (f"{sc.name}_{car or 'paper_car'}_seed{seed}_rate{rate_hz:g}_dur{sc.duration:g}_"
           f"{_sim_fingerprint(sc, car)}.npz")
    path = cache / key
    if path.exists():
        try:
            with np.load(path) as z:
                return {k: z[k] for k in z.files}
        except Exception:   # a corrupt cache entry: re-simulate
            pass
    log = sim.simulate(sc, rate_hz=rate_hz, seed=seed, car=car)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    np.savez(tmp, **log)
    os.replace(tmp, path)
    return log


# ------------------------------------------------------------------------------------------ running
def true_mu(log: Mapping[str, np.ndarray]) -> np.ndarray:
    """The log's true mu per sample and wheel, (n, 4)."""
    return np.stack([np.asarray(log[f"true_mu_{w}"], dtype=float) for w in WHEELS], axis=-1)


def run_method(log: Mapping[str, np.ndarray], method: str, vehicle_file=None,
               checks: dict | None = None, state_filter_overrides: Mapping | None = None) -> dict[str, np.ndarray]:
    """The estimate columns of ``method`` (a key of :data:`METHODS`) replayed on ``log`` (``checks``: filled
    with the state filter's self-checks of the vehicle file; ``state_filter_overrides``: further
    ``StateFilterConfig`` fields, as :class:`~vdse.estimator.Estimator` takes them)."""
    from .estimator import Estimator

    m = METHODS[method]
    fb = None if m.feedback in ("interval", "truth") else m.feedback
    est = Estimator(state_filter=m.state_filter, mu_method=m.mu_method, vehicle_file=vehicle_file, mu_feedback=fb,
                    state_filter_overrides=state_filter_overrides)
    cols = est.replay(log, given_mu=true_mu(log) if m.feedback == "truth" else None)
    if checks is not None:
        checks.update(est.self_checks())
    return cols


@dataclass(frozen=True)
class Case:
    """One simulated log: scenario, car, rate and sensor-noise seed."""

    scenario: str
    car: str
    rate: float
    seed: int


@dataclass
class Results:
    """What an evaluation gives: per case and method the metrics; for the figures, the logs and estimates of
    the first seed at the first rate."""

    metrics: dict[Case, dict[str, dict]] = field(default_factory=dict)
    logs: dict[tuple[str, str], dict[str, np.ndarray]] = field(default_factory=dict)
    estimates: dict[tuple[str, str], dict[str, dict[str, np.ndarray]]] = field(default_factory=dict)
    nees_runs: dict[tuple[str, str, float], list[np.ndarray]] = field(default_factory=dict)

    def groups(self) -> list[tuple[str, str, float]]:
        """The (scenario, car, rate) combinations, in order."""
        return list(dict.fromkeys((c.scenario, c.car, c.rate) for c in self.metrics))

    def runs(self, scenario: str, car: str, rate: float, method: str) -> list[dict]:
        """The metrics of every seed of one combination and method."""
        return [m[method] for c, m in self.metrics.items()
                if (c.scenario, c.car, c.rate) == (scenario, car, rate) and method in m]


def _run_case(job):
    case, methods, vehicle_file, duration, cache_dir, keep = job
    log = simulate_cached(case.scenario, case.seed, case.rate, duration, cache_dir, case.car)
    from services.common.params import load_vehicle

    obs = observable_mask(log, load_vehicle(vehicle_file))
    metrics, kept, eps = {}, {}, None
    for m in methods:
        checks = {}
        est = run_method(log, m, vehicle_file, checks)
        metrics[m] = compute_metrics(est, log, observable=obs)
        metrics[m]["self_checks"] = checks
        if m == MAIN:
            eps = state_nees(est, log)
        if keep:
            kept[m] = est
    return case, metrics, (log if keep else None), kept, eps


def evaluate(scenarios: Iterable[str], methods: Iterable[str] = tuple(METHODS), seeds: Iterable[int] = SEEDS,
             rates: Iterable[float] = RATES, cars: Mapping[str, str | None] | None = None,
             duration: float | None = None, vehicle_file=None, cache_dir=None, jobs: int = 1,
             log_fn: Callable[[str], None] | None = None) -> Results:
    """Simulate (cached) every case and run every method on it.

    Parameters
    ----------
    scenarios : iterable of str
    methods : iterable of str
        Keys of :data:`METHODS`.
    seeds, rates : iterables
        Sensor-noise seeds and log rates [Hz].
    cars : mapping of car name to its vehicle file, optional
        Default: every shipped car (:func:`shipped_cars`). ``vehicle_file`` overrides the car's file for the
        estimator (e.g. a calibrated paper car).
    duration : float, optional
        Truncate every scenario [s].
    vehicle_file : path, optional
    cache_dir : path, optional
    jobs : int
        Worker processes.
    log_fn : callable, optional
        Progress lines.

    Returns
    -------
    Results
    """
    methods = list(methods)
    for m in methods:
        if m not in METHODS:
            raise ConfigError(f"unknown method {m!r} (known: {', '.join(METHODS)})")
    cars = dict(cars) if cars is not None else shipped_cars()
    seeds, rates = list(seeds), list(rates)
    work = []
    for name in scenarios:
        for car, car_file in cars.items():
            for rate in rates:
                for seed in seeds:
                    keep = seed == seeds[0] and rate == rates[0]
                    work.append((Case(name, car, float(rate), int(seed)), methods,
                                 vehicle_file if vehicle_file is not None else car_file, duration, cache_dir, keep))
    res = Results()
    if jobs > 1 and len(work) > 1:
        from concurrent.futures import ProcessPoolExecutor
        with ProcessPoolExecutor(max_workers=jobs) as ex:
            outs = ex.map(_run_case, work)
            for out in outs:
                _collect(res, out, log_fn)
    else:
        for w in work:
            _collect(res, _run_case(w), log_fn)
    return res


def _collect(res: Results, out, log_fn) -> None:
    case, metrics, log, kept, eps = out
    res.metrics[case] = metrics
    if eps is not None:
        res.nees_runs.setdefault((case.scenario, case.car, case.rate), []).append(eps)
    if log is not None:
        res.logs[(case.scenario, case.car)] = log
        res.estimates[(case.scenario, case.car)] = kept
    if log_fn and MAIN in metrics:
        s = metrics[MAIN]["state"]
        log_fn(f"{case.scenario} {case.car} {case.rate:g} Hz seed {case.seed}: beta {s['beta_rmse_deg']:.3f} deg, "
               f"vx {s['vx_rmse']:.4f} m/s")


# ------------------------------------------------------------------------------------------ statistics
def _worst(values, worst_is_max=True):
    vals = [v for v in values if v is not None and np.isfinite(v)]
    if not vals:
        return None
    return max(vals) if worst_is_max else min(vals)


def _mean(values):
    vals = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(vals)) if vals else None


def state_stat(runs: list[dict], key: str, how: str = "worst"):
    """A state figure over seeds: "worst" or "mean"."""
    vals = [r["state"][key] for r in runs]
    return _worst(vals) if how == "worst" else _mean(vals)


def mu_stat(runs: list[dict], wheel: str, key: str, how: str = "worst", worst_is_max: bool = True):
    """A friction figure of one wheel over seeds (None where no seed has it)."""
    vals = [r["mu"].get(wheel, {}).get(key) for r in runs]
    return _worst(vals, worst_is_max) if how == "worst" else _mean(vals)


def pooled_precision(run: dict) -> tuple[float | None, int]:
    """Precision (valid within 5 %) pooled over the wheels of one run, weighted by their valid samples."""
    num = den = 0.0
    for d in run["mu"].values():
        if d.get("precision") is None:
            continue
        n = d["valid_share"] * d["samples"]
        num += d["precision"] * n
        den += n
    return (num / den if den else None), int(den)


def detection_delays(run: dict) -> list[tuple[str, dict]]:
    """The drops of a run that the detection target counts: (wheel, event)."""
    out = []
    for w, d in run["mu"].items():
        for e in d.get("detection", []):
            if e["to"] <= DROP_RATIO * e["from"] and e["excited"]:
                out.append((w, e))
    return out


# ------------------------------------------------------------------------------------------ targets
@dataclass
class Target:
    key: str
    where: str
    description: str
    value: float | None
    threshold: float
    sense: str            # "<=" or ">="
    unit: str = ""
    detail: str = ""

    @property
    def passed(self) -> bool | None:
        if self.value is None:
            return None
        return self.value <= self.threshold if self.sense == "<=" else self.value >= self.threshold


def check_targets(res: Results) -> list[Target]:
    """Every target of the module docstring, per (scenario, car, rate) on the worst seed."""
    out: list[Target] = []
    groups = res.groups()
    for scenario, car, rate in groups:
        where = f"{scenario} / {car} / {rate:g} Hz"
        main = res.runs(scenario, car, rate, MAIN)
        if not main:
            continue
        n = len(main)
        out.append(Target("vx_rmse", where, "vx RMSE, worst seed", state_stat(main, "vx_rmse"), VX_RMSE, "<=", "m/s",
                          f"{n} seeds"))
        out.append(Target("beta_rmse", where, "beta RMSE, worst seed", state_stat(main, "beta_rmse_deg"),
                          BETA_RMSE_DEG, "<=", "deg"))
        out.append(Target("yaw_rate_rmse", where, "yaw rate RMSE, worst seed", state_stat(main, "yaw_rate_rmse"),
                          YAW_RATE_RMSE, "<=", "rad/s", "below the gyro's 0.3 deg/s"))
        for m in METHODS:
            runs = res.runs(scenario, car, rate, m)
            if not runs:
                continue
            vx, beta = state_stat(runs, "vx_rmse"), state_stat(runs, "beta_rmse_deg")
            bad = max(vx / BOUNDED_VX, beta / BOUNDED_BETA) if vx is not None and beta is not None else None
            out.append(Target("bounded", where, f"{m}: max(vx RMSE / 1 m/s, beta RMSE / 5 deg)", bad, 1.0, "<=", "",
                              f"vx {vx:.3f} m/s, beta {beta:.3f} deg"))
        off = res.runs(scenario, car, rate, "ASRCKF no-fb")
        if off:
            for key, label in (("beta_rmse_deg", "beta"), ("vx_rmse", "vx")):
                a, b = state_stat(main, key, "mean"), state_stat(off, key, "mean")
                truth = res.runs(scenario, car, rate, "ASRCKF true-mu")
                tv = state_stat(truth, key, "mean") if truth else None
                out.append(Target("feedback", where, f"{label} RMSE with own mu / feedback off (seed mean)",
                                  a / b if b else None, FEEDBACK_RATIO, "<=", "",
                                  f"own {a:.4f}, off {b:.4f}" + (f", true mu {tv:.4f}" if tv is not None else "")))
        for w in WHEELS:
            if not any(w in r["mu"] and r["mu"][w].get("interval_coverage") is not None for r in main):
                continue
            cov = mu_stat(main, w, "interval_coverage", worst_is_max=False)
            out.append(Target("mu_coverage", where, f"{w}: interval coverage, worst seed", cov, MU_COVERAGE, ">="))
            obs = mu_stat(main, w, "observable", "mean")
            if obs is not None and obs >= MU_OBSERVABLE_MIN:
                rec = mu_stat(main, w, "recall", worst_is_max=False)
                out.append(Target("mu_recall", where, f"{w}: recall of observable samples, worst seed", rec,
                                  MU_RECALL, ">=", "", f"observable {100 * obs:.1f} %"))
        precs = [pooled_precision(r) for r in main]
        vals = [p for p, k in precs if p is not None]
        nvalid = sum(k for _, k in precs)
        out.append(Target("mu_precision", where, "valid samples within 5 %, worst seed",
                          min(vals) if vals else None, MU_PRECISION, ">=", "", f"{nvalid} valid samples"))
        vmax = _worst([mu_stat(main, w, "valid_max_err") for w in WHEELS])
        out.append(Target("mu_valid_max", where, "largest error of a valid sample", vmax, MU_VALID_MAX, "<="))
        delays = [(w, e) for r in main for w, e in detection_delays(r)]
        if delays:
            worst = max((math.inf if e["delay"] is None else e["delay"]) for _, e in delays)
            w, e = max(delays, key=lambda d: math.inf if d[1]["delay"] is None else d[1]["delay"])
            out.append(Target("mu_detection", where, "drop detected, worst", worst, DETECT_S, "<=", "s",
                              f"{len(delays)} drops; worst {w} at {e['t']:.2f} s {e['from']:g} -> {e['to']:g}"))
        ss = res.runs(scenario, car, rate, "ASRCKF+SS")
        if ss:
            def pooled(runs, key):
                vals = [mu_stat(runs, w, key, "mean") for w in WHEELS]
                vals = [v for v in vals if v is not None]
                return float(np.mean(vals)) if vals else None
            has_obs = any((mu_stat(main, w, "observable", "mean") or 0.0) > 0.0 for w in WHEELS)
            if has_obs:
                sp_r, ss_r = pooled(main, "recall"), pooled(ss, "recall")
                sp_p = _mean([pooled_precision(r)[0] for r in main])
                ss_p = _mean([pooled_precision(r)[0] for r in ss])
                worse = []
                if (ss_r or 0.0) > (sp_r or 0.0):
                    worse.append("recall")
                if ss_p is not None and (sp_p is None or ss_p > sp_p):
                    worse.append("precision")
                out.append(Target("sp_vs_ss", where, "SP at least SS in recall and precision (0 = yes)",
                                  float(len(worse)), 0.0, "<=", "",
                                  f"recall SP {_pct(sp_r)} SS {_pct(ss_r)}; precision SP {_pct(sp_p)} SS {_pct(ss_p)}"
                                  + (f"; SS better in {', '.join(worse)}" if worse else "")))
    # the rate ratio: per scenario and car, 1 kHz against 100 Hz
    for scenario, car in dict.fromkeys((s, c) for s, c, _ in groups):
        lo, hi = res.runs(scenario, car, 100.0, MAIN), res.runs(scenario, car, 1000.0, MAIN)
        if not lo or not hi:
            continue
        for key, label in (("vx_rmse", "vx"), ("beta_rmse_deg", "beta"), ("yaw_rate_rmse", "yaw rate")):
            a, b = state_stat(hi, key), state_stat(lo, key)
            out.append(Target("rate_ratio", f"{scenario} / {car}", f"{label} RMSE 1 kHz / 100 Hz, worst seeds",
                              a / b if b else None, RATE_RATIO, "<=", "", f"1 kHz {a:.4f}, 100 Hz {b:.4f}"))
    return out


# ------------------------------------------------------------------------------------------- report
def group_consistency(res: Results) -> list[dict]:
    """Per (scenario, car, rate) of ASRCKF+SP: the NEES averaged over the seeds (:func:`vdse.consistency.anees_of_runs`,
    over the samples where every seed has one) and the NIS of the seeds (mean and worst ratio to its dof, the
    mean share of samples inside their bounds)."""
    from .consistency import anees_of_runs

    out = []
    for scenario, car, rate in res.groups():
        d = {"scenario": scenario, "car": car, "rate": rate}
        runs = res.nees_runs.get((scenario, car, rate), [])
        if runs:
            n = min(len(r) for r in runs)
            eps = np.stack([np.asarray(r[:n]) for r in runs])
            ok = np.all(np.isfinite(eps), axis=0)
            if ok.any():
                a = anees_of_runs(list(eps[:, ok]), 3)
                d["nees"] = {"mean": a["mean"], "mean_bounds": a["mean_bounds"], "bounds": a["bounds"],
                             "inside": a["inside"], "runs": a["runs"], "verdict": a["verdict"]}
        nis = [r["consistency"]["nis"] for r in res.runs(scenario, car, rate, MAIN)
               if r.get("consistency", {}).get("nis", {}).get("mean_per_dof") is not None]
        if nis:
            d["nis"] = {"mean_per_dof": float(np.mean([x["mean_per_dof"] for x in nis])),
                        "worst_per_dof": float(max(x["mean_per_dof"] for x in nis)),
                        "inside": float(np.mean([x["inside"] for x in nis])),
                        "verdicts": sorted({x["verdict"] for x in nis})}
        out.append(d)
    return out


def consistency_table(res: Results) -> str:
    """The NEES and NIS of :func:`group_consistency` as a markdown table."""
    rows = []
    for d in group_consistency(res):
        ne, ni = d.get("nees"), d.get("nis")
        rows.append(f"| {d['scenario']} | {d['car']} | {d['rate']:g} | "
                    + (f"{ne['mean']:.2f} [{ne['mean_bounds'][0]:.2f}, {ne['mean_bounds'][1]:.2f}] | "
                       f"{_pct(ne['inside'])} | {ne['verdict']} | " if ne else "- | - | - | ")
                    + (f"{ni['mean_per_dof']:.2f} (worst {ni['worst_per_dof']:.2f}) | {_pct(ni['inside'])} |"
                       if ni else "- | - |"))
    if not rows:
        return "No run carried the filter's covariance."
    return ("NEES of [v_X, v_Y, r] with the filter's covariance, averaged over the seeds (consistent: 3 within "
            "the chi-square 95 % bounds of the mean; 'inside': share of samples whose seed-average lies in its "
            "own bounds); NIS of the innovations per degree of freedom (consistent: 1).\n\n"
            "| scenario | car | rate [Hz] | ANEES [bounds] | inside | verdict | NIS / dof | inside |\n"
            "|---|---|---:|---|---:|---|---|---:|\n" + "\n".join(rows))


def _pct(v, nd: int = 1) -> str:
    return "n/a" if v is None else f"{100 * v:.{nd}f} %"


def _f(v, nd=4):
    if v is None:
        return "n/a"
    if isinstance(v, float) and not np.isfinite(v):
        return "inf"
    return f"{v:.{nd}f}"


PCT_KEYS = ("mu_coverage", "mu_recall", "mu_precision", "mu_valid_max")


def targets_table(targets: list[Target]) -> str:
    lines = ["| target | where | value | threshold | result | detail |", "|---|---|---|---|---|---|"]
    for t in targets:
        pct = t.key in PCT_KEYS
        res = {True: "pass", False: "**MISS**", None: "n/a"}[t.passed]
        thr = f"{t.sense} {100 * t.threshold:g} %" if pct else f"{t.sense} {t.threshold:g} {t.unit}".strip()
        val = _pct(t.value) if pct else (_f(t.value) + (f" {t.unit}" if t.unit and t.value is not None else ""))
        lines.append(f"| {t.description} | {t.where} | {val} | {thr} | {res} | {t.detail} |")
    return "\n".join(lines)


def target_summary(targets: list[Target]) -> str:
    """Per target key: pass / miss / n/a counts."""
    keys = list(dict.fromkeys(t.key for t in targets))
    lines = ["| target | pass | miss | n/a |", "|---|---|---|---|"]
    for k in keys:
        ts = [t for t in targets if t.key == k]
        lines.append(f"| {k} | {sum(t.passed is True for t in ts)} | {sum(t.passed is False for t in ts)} | "
                     f"{sum(t.passed is None for t in ts)} |")
    return "\n".join(lines)


def state_table(res: Results) -> str:
    lines = ["| scenario | car | rate | method | vx RMSE [m/s] mean / worst | beta RMSE [deg] mean / worst | "
             "yaw rate RMSE [rad/s] worst | vx p95 / max abs [m/s] | beta p95 / max abs [deg] |",
             "|---|---|---|---|---|---|---|---|---|"]
    for scenario, car, rate in res.groups():
        for m in METHODS:
            runs = res.runs(scenario, car, rate, m)
            if not runs:
                continue
            e = runs[0]["errors"]
            lines.append(f"| {scenario} | {car} | {rate:g} | {m} | {_f(state_stat(runs, 'vx_rmse', 'mean'))} / "
                         f"{_f(state_stat(runs, 'vx_rmse'))} | {_f(state_stat(runs, 'beta_rmse_deg', 'mean'))} / "
                         f"{_f(state_stat(runs, 'beta_rmse_deg'))} | {_f(state_stat(runs, 'yaw_rate_rmse'), 5)} | "
                         f"{_f(e['vx']['p95'])} / {_f(e['vx']['max'])} | {_f(e['beta']['p95'])} / {_f(e['beta']['max'])} |")
    return "\n".join(lines)


def mu_table(res: Results) -> str:
    lines = ["| scenario | car | rate | method | wheel | coverage (worst) | width | observable | recall (worst) | "
             "valid | precision (worst) | valid max err | paper: p95 / max err of valid |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for scenario, car, rate in res.groups():
        for m in ("ASRCKF+SP", "ASRCKF+SS"):
            runs = res.runs(scenario, car, rate, m)
            if not runs:
                continue
            for w in WHEELS:
                if w not in runs[0]["mu"]:
                    continue
                lines.append(
                    f"| {scenario} | {car} | {rate:g} | {m} | {w} | "
                    f"{_pct(mu_stat(runs, w, 'interval_coverage', worst_is_max=False))} | "
                    f"{_pct(mu_stat(runs, w, 'width', 'mean'), 0)} | {_pct(mu_stat(runs, w, 'observable', 'mean'))} | "
                    f"{_pct(mu_stat(runs, w, 'recall', worst_is_max=False))} | "
                    f"{_pct(mu_stat(runs, w, 'valid_share', 'mean'))} | "
                    f"{_pct(mu_stat(runs, w, 'precision', worst_is_max=False))} | "
                    f"{_pct(mu_stat(runs, w, 'valid_max_err'))} | "
                    f"{_pct(mu_stat(runs, w, 'p95_rel_err'))} / {_pct(mu_stat(runs, w, 'max_rel_err'))} |")
    return "\n".join(lines)


#: target key -> (why it is missed, what would reach it), printed in the report for each missed key.
MISS_NOTES: dict[str, tuple[str, str]] = {
    "vx_rmse": ("v_X is observed through the wheels only where their slip is explained by the force they carry;"
                " under ABS or TCS on every wheel through the accelerometer integrated (the kinematic reference),"
                " whose bias is learned only at a stop (to its noise over the stop: ~0.01 m/s^2 in 0.7 s) or"
                " while a wheel rolls freely, so its error grows with the time all four slip"
                " (analysis/accel_bias_floor.py: with the offset known every such group meets the bar).",
                "An accelerometer calibrated at the end of line or its bias kept from earlier stops, an"
                " independent v_X reference (GNSS, optical), or a momentary torque release on one in-wheel"
                " motor during a long slip of all four."),
    "beta_rmse": ("The filter's lateral tire model (the paper's combined slip, the estimator's tire) is not the "
                  "plant's; near the limit and on a car with a fitted tire the difference shows in v_Y.",
                  "A tire model closer to the car's (a better fit), the road's mu where only lateral force shows"
                  " it (on wet_limit_cornering the true mu fed back gives 0.03 deg: the SP stage reads F_X only),"
                  " or a measurement of v_Y (GNSS, optical)."),
    "yaw_rate_rmse": ("The gyro's per-run offset: the filter estimates it, exactly at a stop, but while the car "
                      "moves only through a_Y / v_X and the steering model, which carry offsets of their own "
                      "(analysis/yaw_rate_floor.py replays every log with the offset known).",
                      "A gyro calibrated at standstill or at the end of line, or the offset learnt at the stops of "
                      "a previous drive, kept."),
    "rate_ratio": ("The per-second tuning makes the information rate the same at every rate; what is left is the "
                   "models' own discretisation (Euler sub-steps, the differentiator of the RLS).",
                   "A continuous-time (exact) discretisation of the process model."),
    "bounded": ("A method drifted beyond 1 m/s v_X RMSE or 5 deg of sideslip.",
                "The sensor-noise floor on R and the per-second Q keep the baseline bounded; see the run's log."),
    "feedback": ("What is left of the gyro's offset leans v_Y (v_Y' = a_Y - r v_X), and the more so the softer "
                 "the tires the filter believes: a low mu fed back, the true one as much as the own "
                 "(analysis/yaw_rate_floor.py: with the offset known the feedback hurts only on ice). On ice under "
                 "TCS the slip puts every tire at its combined-slip limit: the plant's tire has no lateral "
                 "stiffness left, the filter's with the road's mu little, and without feedback (mu_0 = 1) it "
                 "believes a tire 10x stiffer, which holds v_Y at a straight pull-away's 0 by luck "
                 "(analysis/lateral_stiffness.py); the true mu hurts as much. On abs_curve_low_mu_patch's v_X "
                 "(a few mm/s) the true mu costs the same as the own: the lateral model, not the friction.",
                 "A calibrated gyro (as for yaw_rate_rmse); the feedback by the interval (the default) already "
                 "keeps mu_0 while the data allow it."),
    "mu_coverage": ("The interval's width is set by the stated errors of the tire model, the combined slip, the "
                    "loads, the torque report's gain and the slip; each is one draw per run, so a 90 % interval "
                    "misses on about one run in ten (worst of 10 seeds: an exact interval passes all ten with "
                    "probability 0.35), and where the car's tire or the torque report differ from the model by "
                    "more (a 2.4-sigma gain error on one wheel), the truth falls out of it: "
                    "analysis/interval_calibration.py replays the ABS-on-ice runs with the torque gains 0 (every "
                    "other draw the same) and no wheel-run is then below 90 %.",
                    "A better tire fit (a larger model_std for a poorly fitted tire) and a calibrated torque "
                    "report."),
    "mu_recall": ("A valid sample needs a +-5 % interval; the errors of the tire model, the loads and the torque "
                  "report (model_std, load_std, force_std: 2 %, 2 %, 1.5 %) do not average over samples and alone "
                  "take 5.27 % of it, so no sample is valid with them. "
                  "analysis/mu_observability.py bounds the recall of any similarity-relation estimator with exact "
                  "inputs for a given model accuracy (docs/evaluation.md, 'Friction: what can be known').",
                  "A tire model, loads and torque report known to 1 % (a tire fitted on the car's own data, load "
                  "sensing, a per-wheel torque calibration) and "
                  "the lateral force in the relation (the SP stage reads F_X only)."),
    "mu_precision": ("Valid samples off by more than 5 %: the interval was narrower than the real error.",
                     "Larger stated errors."),
    "mu_valid_max": ("As for the precision.", "As for the precision."),
    "mu_detection": ("The wheel carries more than half of the new mu, but on the rising part of its curve, where "
                     "the old road's and the new road's curves nearly coincide (the paper car leaving the 0.3 patch "
                     "of tcs_ice_pull_away for ice: 77 % of the ice's 0.1 at 0.3 % slip). Fed the plant's truth "
                     "(analysis/mu_observability.py, 'drop seen'), the stage sees that drop within 0.3 s only with "
                     "the tire model and loads known to 0.5 %, the ground speed to 2 mm/s and the forces to 0.5 % "
                     "(0.10 s); with the shipped 2 % model and load errors it is never seen. The held-out sedan's "
                     "front wheels on mu_step_braking (0.46 s) are another case: its ABS dips each to 17 % slip for "
                     "60 ms on the new road and then holds it in the linear region, and in the dip the RLS force "
                     "lags and rings, so the force gate keeps it out; fed the truth with 5 % errors the stage sees "
                     "it in 0.03 s (docs/evaluation.md, 'The held-out car').",
                     "Those accuracies (a tire fitted on the car, load sensing, a ground-speed sensor, a per-wheel "
                     "torque calibration), or excitation: a wheel braked or driven harder for a moment; for the "
                     "sedan, a force estimate that follows a 60 ms dip."),
    "sp_vs_ss": ("SS's premise (slope proportional to mu) gives narrower intervals in the linear region; when "
                 "they are valid there, they are not right.", "-"),
}


def misses_section(targets: list[Target]) -> str:
    """Why each missed target is missed and what would reach it (MISS_NOTES), one entry per target key."""
    seen: dict[str, int] = {}
    for t in targets:
        if t.passed is False:
            seen[t.key] = seen.get(t.key, 0) + 1
    if not seen:
        return "Every target with data is met."
    lines = []
    for key, n in seen.items():
        why, reach = MISS_NOTES.get(key, ("(no analysis recorded)", "(no analysis recorded)"))
        lines.append(f"- **{key}** ({n} missed): {why} *What would reach it:* {reach}")
    return "\n".join(lines)


def render_report(res: Results, targets: list[Target], figures: list[str] | None, figures_note: str = "",
                  header: str = "", notes: str = "") -> str:
    n_pass = sum(1 for t in targets if t.passed)
    n_miss = sum(1 for t in targets if t.passed is False)
    parts = ["# vdse evaluation report", ""]
    if header:
        parts += [header, ""]
    parts += [f"Targets: {n_pass} pass, {n_miss} miss, {len(targets) - n_pass - n_miss} n/a "
              "(definitions: vdse/evaluation.py, vdse/metrics.py, docs/evaluation.md).", "",
              "## Targets by kind", "", target_summary(targets), ""]
    parts += ["## What the misses mean", "", misses_section(targets), ""]
    if notes:
        parts += [notes, ""]
    parts += ["## Missed targets", "", targets_table([t for t in targets if t.passed is False]) or "None.", "",
              "## State errors", "", state_table(res), "",
              "## Consistency of the covariance", "", consistency_table(res), "",
              "## Friction per wheel", "",
              "Over the samples more than 0.5 s after a change of the true mu and at >= 3 m/s (vdse/metrics.py).",
              "", mu_table(res), "", "## Every target", "", targets_table(targets), "", "## Figures", ""]
    if figures:
        parts += [f"![{Path(f).stem}]({Path(f).name})" for f in figures]
    else:
        parts.append(figures_note or "Figures were skipped.")
    parts.append("")
    return "\n".join(parts)


def summary_lines(res: Results, targets: list[Target]) -> list[str]:
    """A short plain-text summary (printed by ``vdse evaluate``)."""
    lines = [f"{'scenario':<22} {'car':<6} {'rate':>5} {'method':<15} {'vx worst':>8} {'beta worst':>10} "
             f"{'cover min':>9} {'recall min':>10}"]
    for scenario, car, rate in res.groups():
        for m in METHODS:
            runs = res.runs(scenario, car, rate, m)
            if not runs:
                continue
            cov = _worst([mu_stat(runs, w, "interval_coverage", worst_is_max=False) for w in WHEELS], False)
            rec = _worst([mu_stat(runs, w, "recall", worst_is_max=False) for w in WHEELS], False)
            lines.append(f"{scenario:<22} {car:<6} {rate:5g} {m:<15} {_f(state_stat(runs, 'vx_rmse')):>8} "
                         f"{_f(state_stat(runs, 'beta_rmse_deg')):>10} {_pct(cov, 0):>9} {_pct(rec, 0):>10}")
    n_pass = sum(1 for t in targets if t.passed)
    n_miss = sum(1 for t in targets if t.passed is False)
    lines.append(f"targets: {n_pass} pass, {n_miss} miss, {len(targets) - n_pass - n_miss} n/a")
    for t in targets:
        if t.passed is False:
            v = _pct(t.value) if t.key in PCT_KEYS else _f(t.value)
            lines.append(f"  MISS {t.key} {t.where}: {t.description} {v} vs {t.sense} {t.threshold:g} {t.detail}")
    return lines


def metrics_json(res: Results) -> dict:
    """metrics.json: per scenario, car, rate, seed and method."""
    out: dict = {}
    for c, m in res.metrics.items():
        out.setdefault(c.scenario, {}).setdefault(c.car, {}).setdefault(f"{c.rate:g}", {})[str(c.seed)] = m
    return out


# ------------------------------------------------------------------------------------------ figures
def targets_json(res: Results, targets: list[Target], header: str = "") -> dict:
    """What the README's status tables are rendered from (bench/render_results.py): every target with its
    value and verdict, and per scenario, car and method the worst-seed state errors and friction coverage.

    Parameters
    ----------
    res : Results
    targets : list of Target
    header : str
        What was run (scenarios, cars, rates, seeds).

    Returns
    -------
    dict
        ``header``, ``targets`` (key, where, description, value, threshold, sense, unit, detail, passed) and
        ``groups`` (scenario, car, rate, method, vx, beta, yaw_rate, coverage_min, seeds).
    """
    groups = []
    for scenario, car, rate in res.groups():
        for m in METHODS:
            runs = res.runs(scenario, car, rate, m)
            if not runs:
                continue
            covs = [mu_stat(runs, w, "interval_coverage", worst_is_max=False) for w in WHEELS]
            covs = [c for c in covs if c is not None]
            groups.append({"scenario": scenario, "car": car, "rate": rate, "method": m, "seeds": len(runs),
                           "vx": state_stat(runs, "vx_rmse"), "beta": state_stat(runs, "beta_rmse_deg"),
                           "yaw_rate": state_stat(runs, "yaw_rate_rmse"),
                           "coverage_min": min(covs) if covs else None})
    return {"header": header,
            "targets": [dict(dataclasses.asdict(t), passed=t.passed) for t in targets],
            "groups": groups, "consistency": group_consistency(res)}


def matplotlib_available() -> bool:
    try:
        import matplotlib  # noqa: F401
        return True
    except Exception:
        return False


def _shade_low_speed(ax, t, vx, limit=1.0):
    """Shade where the true speed is below the metrics' limit (those samples are not counted)."""
    slow = np.abs(vx) < limit
    if slow.any():
        ax.fill_between(t, 0, 1, where=slow, transform=ax.get_xaxis_transform(), color="0.85", lw=0,
                        label="not counted (v < 1 m/s)")


def make_figures(res: Results, outdir: str | Path) -> list[str]:
    """Per scenario and car (first seed, first rate): the states with +-2 sigma bands against the truth
    (drawn last, on top) with the uncounted low-speed stretches shaded and the axes scaled to the counted
    samples; per wheel the friction interval as a band around the estimate with the truth, the observable
    samples marked; and one summary figure of coverage, recall and precision per wheel and method."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    colors = {"ASRCKF+SP": "tab:red", "SRCKF+SP": "tab:blue", "ASRCKF+SS": "tab:green"}
    paths = []
    for (scenario, car), log in res.logs.items():
        ests = res.estimates[(scenario, car)]
        t = log["t"]
        counted = np.abs(log["true_vx"]) >= 1.0
        stem = f"{scenario}_{car}"
        # ---- states ----
        fig, axs = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
        rows = [("vx", "true_vx", "vx_std", 1.0, "v_x [m/s]"), ("beta", "true_beta", None, np.degrees(1.0), "beta [deg]"),
                ("yaw_rate", "true_yaw_rate", "yaw_rate_std", np.degrees(1.0), "yaw rate [deg/s]")]
        for ax, (c, tc, sd, k, lab) in zip(axs, rows):
            _shade_low_speed(ax, t, log["true_vx"])
            for m in ("SRCKF+SP", "ASRCKF+SP"):
                if m in ests:
                    e = ests[m]
                    ax.plot(e["t"], k * e[c], color=colors[m], lw=0.9, alpha=0.8, label=m)
                    if sd is not None and m == MAIN:
                        ax.fill_between(e["t"], k * (e[c] - 2 * e[sd]), k * (e[c] + 2 * e[sd]), color=colors[m],
                                        alpha=0.2, lw=0, label="ASRCKF +-2 sigma")
            ax.plot(t, k * log[tc], color="k", lw=1.2, label="truth", zorder=5)
            y = k * log[tc][counted]
            if y.size:
                pad = 0.15 * max(np.ptp(y), 1e-3)
                ax.set_ylim(y.min() - pad, y.max() + pad)
            ax.set_ylabel(lab)
            ax.grid(alpha=0.3)
        axs[0].legend(loc="best", fontsize=7)
        axs[0].set_title(f"{scenario} ({car}): vehicle states")
        axs[-1].set_xlabel("t [s]")
        fig.tight_layout()
        p = outdir / f"{stem}_states.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(str(p))
        # ---- friction per wheel ----
        fig, axs = plt.subplots(2, 2, figsize=(14, 7), sharex=True, sharey=True)
        from services.common.params import load_vehicle
        obs = observable_mask(log, load_vehicle(shipped_cars().get(car)))
        for ax, w in zip(axs.ravel(), WHEELS):
            for m in ("ASRCKF+SS", "ASRCKF+SP"):
                if m not in ests:
                    continue
                e = ests[m]
                ax.fill_between(e["t"], e[f"mu_lo_{w}"], e[f"mu_hi_{w}"], color=colors[m], alpha=0.2, lw=0,
                                label=f"{m.split('+')[1]} 90 % interval")
                ax.plot(e["t"], e[f"mu_{w}"], color=colors[m], lw=0.8)
                v = np.where(e[f"mu_valid_{w}"] > 0.5, e[f"mu_{w}"], np.nan)
                ax.plot(e["t"], v, color=colors[m], lw=2.0, label=f"{m.split('+')[1]} valid")
            ax.plot(t, log[f"true_mu_{w}"], color="k", lw=1.2, label="truth", zorder=5)
            o = obs[w]
            ax.plot(t[o], np.full(o.sum(), 0.02), "|", color="tab:purple", ms=4, label="observable")
            ax.set_title(w)
            ax.set_ylim(0.0, 1.35)
            ax.grid(alpha=0.3)
        axs[0][0].legend(fontsize=7, loc="upper right")
        for ax in axs[-1]:
            ax.set_xlabel("t [s]")
        fig.suptitle(f"{scenario} ({car}): peak friction per wheel")
        fig.tight_layout()
        p = outdir / f"{stem}_mu.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        paths.append(str(p))
        # ---- summary: coverage, recall, precision per wheel and method ----
        rate = min(r for s, c, r in res.groups() if (s, c) == (scenario, car))
        fig, axs = plt.subplots(1, 3, figsize=(12, 3.2), sharey=True)
        x = np.arange(len(WHEELS))
        for j, (key, label) in enumerate((("interval_coverage", "coverage"), ("recall", "recall"),
                                          ("precision", "precision"))):
            for k, m in enumerate(("ASRCKF+SP", "ASRCKF+SS")):
                runs = res.runs(scenario, car, rate, m)
                if not runs:
                    continue
                vals = [mu_stat(runs, w, key, worst_is_max=False) for w in WHEELS]
                axs[j].bar(x + 0.35 * k, [np.nan if v is None else 100 * v for v in vals], 0.35, color=colors[m],
                           label=m)
            axs[j].set_xticks(x + 0.17, WHEELS)
            axs[j].set_title(f"{label} (worst seed) [%]")
            axs[j].set_ylim(0, 105)
            axs[j].grid(alpha=0.3, axis="y")
        axs[0].legend(fontsize=7)
        fig.suptitle(f"{scenario} ({car}), {rate:g} Hz")
        fig.tight_layout()
        p = outdir / f"{stem}_mu_summary.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        paths.append(str(p))
    return paths
