"""Evaluation of the estimator on the simulated scenarios (``vdse evaluate``, ``vdse calibrate``).

Pure functions: scenario selection, cached simulation, the methods compared, the issue's targets,
the Markdown report and the figures. The metrics themselves are :mod:`vdse.metrics`.

Methods (state filter + friction estimator, each run with :func:`vdse.commands.replay.replay_log`):

* ``ASRCKF+SP`` - the paper's estimator (adaptive SRCKF, similarity principle);
* ``SRCKF+SP``  - baseline with fixed Q and R (for the state targets);
* ``ASRCKF+SS`` - baseline with the slip-slope friction estimator (for the mu targets).

Targets (checked on ``ASRCKF+SP`` unless stated):

* ``mu_p95`` / ``mu_max``: per wheel p95 relative error <= 3 %, max <= 5 % on every scenario (the worst
  wheel with counted samples is reported; wheels without any are named, and missed by the coverage);
* ``mu_coverage``: per wheel coverage >= 60 % on clothoid_split_mu and serpentine (worst wheel);
* ``mu_mean``: on serpentine, the mean mu estimate over all wheels' counted samples within 2 % of 0.85;
* ``beta_rmse``: sideslip RMSE <= 0.15 deg on every scenario;
* ``beta_ratio``: ASRCKF's beta RMSE <= 0.7 x SRCKF's (both with SP) on every scenario;
* ``vx_rmse``: vx RMSE <= 0.05 m/s on every scenario;
* ``sp_vs_ss``: SP better than SS on every scenario: the pooled (all wheels) p95 relative mu error over
  counted samples of ASRCKF+SP is below ASRCKF+SS's (a method with no counted sample loses; both none: n/a).

"Counted" samples are those of :mod:`vdse.metrics`: flagged valid and more than 0.5 s after the last
change of the true mu under the wheel.
"""
from __future__ import annotations

import dataclasses
import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Mapping

import numpy as np

from .metrics import SETTLE_S, compute_metrics, settled_mask
from services.common.params import WHEELS, ConfigError

#: method label -> (state filter, mu method)
METHODS: dict[str, tuple[str, str]] = {
    "ASRCKF+SP": ("asrckf", "sp"),
    "SRCKF+SP": ("srckf", "sp"),
    "ASRCKF+SS": ("asrckf", "ss"),
}
MAIN = "ASRCKF+SP"
MU_SCENARIOS = ("clothoid_split_mu", "serpentine")
SERPENTINE_MU = 0.85

# thresholds of the issue
MU_P95, MU_MAX, MU_COVERAGE, MU_MEAN_TOL = 0.03, 0.05, 0.60, 0.02
BETA_RMSE_DEG, BETA_RATIO, VX_RMSE = 0.15, 0.7, 0.05


# ----------------------------------------------------------------------------------------- scenarios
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


def _sim_fingerprint(scenario) -> str:
    """Hash of the scenario definition and the simulator sources, so a changed simulator re-simulates."""
    import services.sensor_sim as ss

    h = hashlib.sha256(repr(scenario).encode())
    for p in sorted(Path(ss.__file__).parent.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def default_cache_dir() -> Path:
    base = os.environ.get("VDSE_CACHE") or os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "vdse")
    return Path(base) / "sim"


def simulate_cached(name: str, seed: int = 0, rate_hz: float = 100.0, duration: float | None = None,
                    cache_dir: str | Path | None = None) -> dict[str, np.ndarray]:
    """The simulated log of scenario ``name`` (truncated to ``duration`` s), cached as .npz keyed by
    scenario, seed, rate, duration and a fingerprint of the scenario and simulator."""
    from services.sensor_sim.core import load_scenario, simulate

    sc = load_scenario(name)
    if duration is not None:
        if not duration > 0:
            raise ConfigError(f"duration must be > 0 s, got {duration}")
        sc = dataclasses.replace(sc, duration=min(float(duration), sc.duration))
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = f"{sc.name}_seed{seed}_rate{rate_hz:g}_dur{sc.duration:g}_{_sim_fingerprint(sc)}.npz"
    path = cache / key
    if path.exists():
        try:
            with np.load(path) as z:
                return {k: z[k] for k in z.files}
        except Exception:   # a corrupt cache entry: re-simulate
            pass
    log = simulate(sc, rate_hz=rate_hz, seed=seed)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    np.savez(tmp, **log)
    os.replace(tmp, path)
    return log


# ------------------------------------------------------------------------------------------ running
def run_method(log: Mapping[str, np.ndarray], method: str, vehicle_file=None) -> dict[str, np.ndarray]:
    """The estimate columns of ``method`` (a key of :data:`METHODS`) replayed on ``log``."""
    from .estimator import Estimator

    sf, mu = METHODS[method]
    return Estimator(state_filter=sf, mu_method=mu, vehicle_file=vehicle_file).replay(log)


@dataclass
class ScenarioResult:
    name: str
    log: dict[str, np.ndarray]
    estimates: dict[str, dict[str, np.ndarray]]     # method -> estimate columns
    metrics: dict[str, dict]                          # method -> compute_metrics(...)


def _run_one(job):
    name, method, log, vehicle_file = job
    return name, method, run_method(log, method, vehicle_file)


def evaluate(scenarios: Iterable[str], methods: Iterable[str] = tuple(METHODS), seed: int = 0,
             duration: float | None = None, vehicle_file=None, cache_dir=None, rate_hz: float = 100.0,
             jobs: int = 1, log_fn: Callable[[str], None] | None = None) -> list[ScenarioResult]:
    """Simulate (cached) each scenario and run each method on it."""
    methods = list(methods)
    for m in methods:
        if m not in METHODS:
            raise ConfigError(f"unknown method {m!r} (known: {', '.join(METHODS)})")
    logs = {}
    for name in scenarios:
        logs[name] = simulate_cached(name, seed, rate_hz, duration, cache_dir)
        if log_fn:
            log_fn(f"{name}: {len(logs[name]['t'])} samples")
    work = [(n, m, logs[n], vehicle_file) for n in logs for m in methods]
    if jobs > 1 and len(work) > 1:
        from concurrent.futures import ProcessPoolExecutor
        with ProcessPoolExecutor(max_workers=jobs) as ex:
            outs = list(ex.map(_run_one, work))
    else:
        outs = [_run_one(w) for w in work]
    results = {n: ScenarioResult(n, logs[n], {}, {}) for n in logs}
    for name, method, est in outs:
        results[name].estimates[method] = est
        results[name].metrics[method] = compute_metrics(est, logs[name])
        if log_fn:
            s = results[name].metrics[method]["state"]
            log_fn(f"{name} {method}: beta {s['beta_rmse_deg']:.3f} deg, vx {s['vx_rmse']:.4f} m/s")
    return list(results.values())


# ------------------------------------------------------------------------------------------ targets
def mu_counted(est: Mapping, log: Mapping, settle: float = SETTLE_S):
    """Per wheel (estimate, truth) of the counted samples (as in :mod:`vdse.metrics`)."""
    n = min(len(est["t"]), len(log["t"]))
    t = np.asarray(log["t"])[:n]
    out = {}
    for w in WHEELS:
        if f"true_mu_{w}" not in log:
            continue
        tm = np.asarray(log[f"true_mu_{w}"])[:n]
        mask = (np.asarray(est[f"mu_valid_{w}"])[:n] > 0.5) & settled_mask(t, tm, settle)
        out[w] = (np.asarray(est[f"mu_{w}"])[:n][mask], tm[mask])
    return out


def pooled_mu_p95(est, log) -> float | None:
    rel = [np.abs(e - g) / g for e, g in mu_counted(est, log).values() if e.size]
    if not rel:
        return None
    return float(np.percentile(np.concatenate(rel), 95))


@dataclass
class Target:
    key: str
    scenario: str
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

    @property
    def margin(self) -> float | None:
        """Positive = better than the threshold by that much (same unit as value)."""
        if self.value is None:
            return None
        return self.threshold - self.value if self.sense == "<=" else self.value - self.threshold


def _worst(metrics, key, worst_is_max=True):
    """(detail, value) of the worst wheel among those where the statistic exists; the detail also names
    the wheels without it (no counted sample), so a wheel with data that misses is never hidden behind
    one without (``None`` only when no wheel has the statistic)."""
    vals = [(w, m[key]) for w, m in metrics["mu"].items() if m[key] is not None]
    none = [w for w, m in metrics["mu"].items() if m[key] is None]
    tail = f"; no counted sample: {', '.join(none)}" if none else ""
    if not vals:
        return ("no counted sample" if none else "no wheel"), None
    w, v = (max if worst_is_max else min)(vals, key=lambda x: x[1])
    return f"wheel {w}{tail}", v


def check_targets(results: list[ScenarioResult]) -> list[Target]:
    out: list[Target] = []
    for r in results:
        m = r.metrics.get(MAIN)
        if m is None:
            continue
        if m["mu"]:
            d, v = _worst(m, "p95_rel_err")
            out.append(Target("mu_p95", r.name, "mu p95 rel. err (worst wheel)", v, MU_P95, "<=", "", d))
            d, v = _worst(m, "max_rel_err")
            out.append(Target("mu_max", r.name, "mu max rel. err (worst wheel)", v, MU_MAX, "<=", "", d))
        if r.name in MU_SCENARIOS:
            d, v = _worst(m, "coverage", worst_is_max=False)
            out.append(Target("mu_coverage", r.name, "mu coverage (worst wheel)", v, MU_COVERAGE, ">=", "", d))
        if r.name == "serpentine":
            pairs = mu_counted(r.estimates[MAIN], r.log)
            est = np.concatenate([e for e, _ in pairs.values()]) if pairs else np.array([])
            dev = float(abs(est.mean() / SERPENTINE_MU - 1.0)) if est.size else None
            det = f"mean {est.mean():.4f}" if est.size else "no counted sample"
            out.append(Target("mu_mean", r.name, "|mean mu / 0.85 - 1|", dev, MU_MEAN_TOL, "<=", "", det))
        s = m["state"]
        out.append(Target("beta_rmse", r.name, "beta RMSE", s["beta_rmse_deg"], BETA_RMSE_DEG, "<=", "deg"))
        if "SRCKF+SP" in r.metrics:
            ref = r.metrics["SRCKF+SP"]["state"]["beta_rmse_deg"]
            ratio = s["beta_rmse_deg"] / ref if ref > 0 else None
            out.append(Target("beta_ratio", r.name, "beta RMSE ASRCKF / SRCKF", ratio, BETA_RATIO, "<=", "",
                              f"SRCKF {ref:.4f} deg"))
        out.append(Target("vx_rmse", r.name, "vx RMSE", s["vx_rmse"], VX_RMSE, "<=", "m/s"))
        if "ASRCKF+SS" in r.metrics:
            sp = pooled_mu_p95(r.estimates[MAIN], r.log)
            ss = pooled_mu_p95(r.estimates["ASRCKF+SS"], r.log)
            if sp is None and ss is None:
                v, det = None, "no counted mu sample for either method"
            elif ss is None:
                v, det = 0.0, f"SP p95 {sp:.4f}, SS no counted sample"
            elif sp is None:
                v, det = float("inf"), f"SP no counted sample, SS p95 {ss:.4f}"
            else:
                v, det = sp / ss if ss > 0 else (0.0 if sp == 0 else float("inf")), f"SP p95 {sp:.4f}, SS p95 {ss:.4f}"
            out.append(Target("sp_vs_ss", r.name, "pooled mu p95: SP / SS (< 1: SP better)", v, 1.0, "<=", "", det))
    # strict "<" for SP vs SS
    for t in out:
        if t.key == "sp_vs_ss" and t.value is not None and t.value == 1.0:
            t.threshold = 1.0 - 1e-12
    return out


# ------------------------------------------------------------------------------------------- report
def _f(v, nd=4, pct=False):
    if v is None:
        return "n/a"
    if isinstance(v, float) and not np.isfinite(v):
        return "inf"
    return f"{100 * v:.2f} %" if pct else f"{v:.{nd}f}"


def state_table(results: list[ScenarioResult]) -> str:
    methods = [m for m in METHODS if any(m in r.metrics for r in results)]
    lines = ["| scenario | method | vx RMSE [m/s] | vy RMSE [m/s] | yaw rate RMSE [rad/s] | beta RMSE [deg] |",
             "|---|---|---|---|---|---|"]
    for r in results:
        for m in methods:
            if m in r.metrics:
                s = r.metrics[m]["state"]
                lines.append(f"| {r.name} | {m} | {s['vx_rmse']:.4f} | {s['vy_rmse']:.4f} | "
                             f"{s['yaw_rate_rmse']:.5f} | {s['beta_rmse_deg']:.4f} |")
    return "\n".join(lines)


def mu_table(results: list[ScenarioResult]) -> str:
    lines = ["| scenario | method | wheel | mean rel err | p95 rel err | max rel err | coverage | counted |",
             "|---|---|---|---|---|---|---|---|"]
    for r in results:
        for m in METHODS:
            if m not in r.metrics or m == "SRCKF+SP":
                continue
            for w, s in r.metrics[m]["mu"].items():
                lines.append(f"| {r.name} | {m} | {w} | {_f(s['mean_rel_err'], pct=True)} | "
                             f"{_f(s['p95_rel_err'], pct=True)} | {_f(s['max_rel_err'], pct=True)} | "
                             f"{_f(s['coverage'], pct=True)} | {s['counted']} |")
    return "\n".join(lines)


def fx_table(results: list[ScenarioResult]) -> str:
    lines = ["| scenario | " + " | ".join(f"Fx RMSE {w} [N]" for w in WHEELS) + " |",
             "|---|" + "---|" * len(WHEELS)]
    for r in results:
        m = r.metrics.get(MAIN) or next(iter(r.metrics.values()))
        lines.append(f"| {r.name} | " + " | ".join(f"{m['fx'][w]['rmse']:.1f}" if w in m["fx"] else "n/a"
                                                  for w in WHEELS) + " |")
    return "\n".join(lines)


def targets_table(targets: list[Target]) -> str:
    lines = ["| target | scenario | value | threshold | result | margin | detail |", "|---|---|---|---|---|---|---|"]
    for t in targets:
        pct = t.key in ("mu_p95", "mu_max", "mu_coverage", "mu_mean")
        res = {True: "pass", False: "**MISS**", None: "n/a"}[t.passed]
        if t.margin is None:
            margin = "n/a"
        elif not np.isfinite(t.margin):
            margin = "-inf"
        elif pct:
            margin = f"{100 * t.margin:+.2f} pp"
        else:
            margin = f"{t.margin:+.4f} {t.unit}".strip()
        thr = f"{t.sense} {100 * t.threshold:.0f} %" if pct else f"{t.sense} {t.threshold:g} {t.unit}".strip()
        val = _f(t.value, pct=pct) + (f" {t.unit}" if t.unit and t.value is not None else "")
        lines.append(f"| {t.description} | {t.scenario} | {val} | {thr} | {res} | {margin} | {t.detail} |")
    return "\n".join(lines)


#: target key -> (why it is missed, what would reach it): the analysis behind the misses of the shipped
#: estimator on the shipped scenarios (docs/evaluation.md); printed in the report for each missed key.
MISS_NOTES: dict[str, tuple[str, str]] = {
    "mu_coverage": (
        "mu_max is observable only where a tire leaves its linear region: there the similarity curves of "
        "every mu coincide, so SP is flagged invalid (and holds its last good value). The serpentine "
        "(a_y ~4 m/s^2 on mu 0.85, no longitudinal force) and most of the clothoid never get there; the "
        "Fx-based SP also ignores lateral-only excitation (cos eta >= 0.5 rule). Even fed the plant's exact "
        "truth (bench/mu_oracle.py: no noise, no RLS, no filter) the raw SP estimate is within 3 % on at "
        "most 21 % of the clothoid's samples and 5 % of the serpentine's: a rule that flags only right "
        "estimates cannot reach 60 %.",
        "Not the paper's method on these scenarios. Scenarios with more friction use; or a friction "
        "estimator whose information does not come from the force-slip curve (e.g. a road-surface sensor)."),
    "mu_p95": (
        "Where SP is valid outside force transients the errors are 1-3 %; the tail came from samples "
        "read at a brake onset, where the state filter's v_X lags the RLS forces by ~0.14 m/s and fakes "
        "~1 % of slip on every wheel (the filter's P_vx does not know the lag). mu_sp's transient rule "
        "(rule 9, friction.transient_rate) now rejects those; where the p95 is still missed, the "
        "remaining samples are of that kind.",
        "An honest P_vx in hard braking (process noise that grows with the RLS lag), or an "
        "independent v_X reference (GNSS, optical) during braking."),
    "mu_max": (
        "As for the p95: a few samples of fake slip around a force transient.",
        "As for the p95."),
    "mu_mean": (
        "No counted sample (see coverage): the mean of the held value is not an estimate.",
        "As for the coverage."),
    "beta_ratio": (
        "The adaptive Q/R of Eq. 21-22 add little once both filters share a good model and tuned noise: a "
        "fixed-noise SRCKF whose Q and R are fitted on the calibration set (vdse calibrate --params fixed) "
        "is within ~15 % of the ASRCKF on every evaluation scenario (docs/evaluation.md). The ratio is met "
        "only against the paper's fixed Q = R = diag(1e-4, 1e-4, 1e-6), which trusts a_Y 8x beyond its noise (sigma 0.01 m/s^2, the sensor's is 0.08).",
        "A baseline with the paper's constants (the default); beyond that, driving states where a fixed Q/R "
        "cannot serve both (e.g. sensors whose noise changes with the manoeuvre)."),
    "sp_vs_ss": (
        "A method without any counted sample loses. On clothoid_split_mu, SP fed the plant's exact truth "
        "(bench/mu_oracle.py) reads only the front right over 25.5-27.7 s, a locked wheel (slip -0.96 on mu "
        "0.30). tire_force_rls takes a locked wheel's force from the IMU (m a_X minus the rolling wheels), and "
        "the accelerometer's noise (0.08 m/s^2) and per-run offset (0.05 m/s^2) make that force 14 % noisy "
        "and 9 % biased (seed 0); the noise also trips rule 9 (force transient). The slip-slope method, which "
        "reads the linear region, has samples (pooled p95 error over 100 %).",
        "An a_X offset estimate (e.g. from the wheel speeds while all wheels roll) and a longer average of "
        "locked-wheel readings; or scenarios with friction use on rolling wheels."),
    "beta_rmse": (
        "The lateral tire model of the filter (the paper's combined slip) differs from the plant's "
        "(MF-Tyre cosine weighting).",
        "A combined-slip model in Eq. 47 closer to the plant's, or fitting the tire (vdse fit-tire)."),
    "vx_rmse": (
        "v_X is observed only through the wheel speeds, which are gated off when a wheel uses more than "
        "half of its friction; then v_X runs open loop on the RLS forces, which lag a brake onset "
        "(split_accel_brake: +0.14 m/s at 3.1 s, 0.17-0.21 m/s RMS over 3.0-4.0 s). Before mu_sp's transient rule "
        "a wrong low mu on the rear right (0.21-0.28 on 0.85), fed back into the filter (Q of Eq. 21, that "
        "wheel's modelled F_y), happened to pull v_X back sooner (0.040 m/s RMSE); with the right mu and "
        "the old constants it was 0.068, after recalibrating (budget 300) 0.030.",
        "An independent v_X reference, a slip-aware z_4 model that stays usable near the friction limit, "
        "or a process model for v_X driven by the measured a_X (no RLS lag)."),
}


#: target key -> what to know about a MET target (printed in the report for each key that passed)
PASS_NOTES: dict[str, str] = {
    "beta_ratio": (
        "Met against the paper's fixed-noise SRCKF (Q = R = diag(1e-4, 1e-4, 1e-6), the same model as the "
        "ASRCKF, relaxed tire included). Those constants trust a_Y 8x beyond its noise (sigma 0.01 m/s^2, the sensor's is 0.08), which the relaxed "
        "tire (whose force lags the slip angle) turns into a slow, noisy v_Y and, on split_accel_brake, a "
        "divergence. It is the tuning that wins, not the adaptation: a fixed-noise SRCKF with Q and R fitted "
        "on the calibration set (`vdse calibrate --params fixed --out F.toml`, then `vdse evaluate --vehicle "
        "F.toml`) is within ~15 % of the ASRCKF in beta (docs/evaluation.md)."),
}


def pass_notes_section(targets: list[Target]) -> str:
    """What to know about met targets (PASS_NOTES), one entry per key that passed somewhere."""
    keys = dict.fromkeys(t.key for t in targets if t.passed is True and t.key in PASS_NOTES)
    return "\n".join(f"- **{k}**: {PASS_NOTES[k]}" for k in keys) or "None."


def misses_section(targets: list[Target]) -> str:
    """Why each missed target is missed and what would reach it (MISS_NOTES), one entry per target key."""
    seen: dict[str, list[str]] = {}
    for t in targets:
        if t.passed is False:
            seen.setdefault(t.key, []).append(t.scenario)
    if not seen:
        return "Every target with data is met."
    lines = []
    for key, scenarios in seen.items():
        why, reach = MISS_NOTES.get(key, ("(no analysis recorded)", "(no analysis recorded)"))
        lines += [f"- **{key}** ({', '.join(scenarios)}): {why} *What would reach it:* {reach}"]
    return "\n".join(lines)


def render_report(results: list[ScenarioResult], targets: list[Target], figures: list[str] | None,
                  figures_note: str = "", header: str = "") -> str:
    n_pass = sum(1 for t in targets if t.passed)
    n_miss = sum(1 for t in targets if t.passed is False)
    parts = ["# vdse evaluation report", ""]
    if header:
        parts += [header, ""]
    parts += [f"Targets: {n_pass} pass, {n_miss} miss, {len(targets) - n_pass - n_miss} n/a "
              f"(definitions: docs/evaluation.md, vdse/evaluation.py). Margin: positive = better than the "
              f"threshold (pp = percentage points).", "",
              "## Targets", "", targets_table(targets), "",
              "## Missed targets: why, and what would reach them", "", misses_section(targets), "",
              "## Met targets: what to know", "", pass_notes_section(targets), "",
              "## State RMSE (methods side by side)", "", state_table(results), "",
              "## Friction coefficient per wheel", "",
              "Relative error |mu_est - mu_true| / mu_true over counted samples (valid, > 0.5 s after a change "
              "of the true mu); coverage = fraction of all samples flagged valid.", "", mu_table(results), "",
              "## RLS longitudinal force", "", fx_table(results), "", "## Figures", ""]
    if figures:
        parts += [f"![{Path(f).stem}]({Path(f).name})" for f in figures]
    else:
        parts.append(figures_note or "Figures were skipped.")
    parts.append("")
    return "\n".join(parts)


# ------------------------------------------------------------------------------------------ figures
def matplotlib_available() -> bool:
    try:
        import matplotlib  # noqa: F401
        return True
    except Exception:
        return False


def make_figures(results: list[ScenarioResult], outdir: str | Path) -> list[str]:
    """Per scenario: vehicle states against truth (Figs. 6, 13) and per-wheel slip ratio, slip angle,
    forces and mu against truth (Figs. 7, 8, 11, 12, 14, 15). Returns the PNG paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    styles = {"ASRCKF+SP": dict(color="tab:red", lw=1.0), "SRCKF+SP": dict(color="tab:blue", lw=0.8, ls="--"),
              "ASRCKF+SS": dict(color="tab:green", lw=0.8, ls=":")}
    paths = []
    for r in results:
        g, t = r.log, r.log["t"]
        # ---- states ----
        fig, axs = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
        rows = [("vx", "true_vx", 1.0, "v_x [m/s]"), ("beta", "true_beta", np.degrees(1.0), "beta [deg]"),
                ("yaw_rate", "true_yaw_rate", np.degrees(1.0), "yaw rate [deg/s]")]
        for ax, (c, tc, k, lab) in zip(axs, rows):
            ax.plot(t, k * g[tc], color="k", lw=1.4, label="truth")
            for m in ("ASRCKF+SP", "SRCKF+SP"):
                if m in r.estimates:
                    e = r.estimates[m]
                    ax.plot(e["t"], k * e[c], label=m.split("+")[0], **styles[m])
            ax.set_ylabel(lab)
            ax.grid(alpha=0.3)
        axs[0].legend(loc="best", fontsize=8)
        axs[0].set_title(f"{r.name}: vehicle states")
        axs[-1].set_xlabel("t [s]")
        fig.tight_layout()
        p = outdir / f"{r.name}_states.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(str(p))
        # ---- per wheel ----
        e0 = r.estimates.get(MAIN) or next(iter(r.estimates.values()))
        quantities = [("slip", "true_slip", 1.0, "slip ratio [-]"), ("alpha", "true_alpha", np.degrees(1.0), "slip angle [deg]"),
                      ("fx", "true_fx", 1.0, "F_x [N]")]
        if "fy_fl" in e0:
            quantities.append(("fy", "true_fy", 1.0, "F_y [N]"))
        quantities.append(("mu", "true_mu", 1.0, "mu [-]"))
        fig, axs = plt.subplots(len(quantities), 4, figsize=(16, 2.6 * len(quantities)), sharex=True, squeeze=False)
        for j, w in enumerate(WHEELS):
            for i, (c, tc, k, lab) in enumerate(quantities):
                ax = axs[i][j]
                if f"{tc}_{w}" in g:
                    ax.plot(t, k * g[f"{tc}_{w}"], color="k", lw=1.2, label="truth")
                if c == "mu":
                    for m in ("ASRCKF+SP", "ASRCKF+SS"):
                        if m in r.estimates:
                            e = r.estimates[m]
                            y = np.where(e[f"mu_valid_{w}"] > 0.5, e[f"mu_{w}"], np.nan)
                            ax.plot(e["t"], y, label=m.split("+")[1] + " (valid)", marker=".", ms=1.5, **styles[m])
                    ax.set_ylim(0.0, 1.3)
                else:
                    ax.plot(e0["t"], k * e0[f"{c}_{w}"], label="estimate", **styles[MAIN])
                if j == 0:
                    ax.set_ylabel(lab)
                if i == 0:
                    ax.set_title(w)
                ax.grid(alpha=0.3)
        for ax in axs[-1]:
            ax.set_xlabel("t [s]")
        axs[0][0].legend(fontsize=7)
        axs[-1][0].legend(fontsize=7)
        fig.suptitle(f"{r.name}: per-wheel slip, forces and friction ({MAIN})")
        fig.tight_layout()
        p = outdir / f"{r.name}_wheels.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        paths.append(str(p))
    return paths


def _pct(v, nd: int) -> str:
    return "n/a" if v is None else f"{100 * v:.{nd}f}%"


def summary_lines(results: list[ScenarioResult], targets: list[Target]) -> list[str]:
    """A short plain-text summary (printed by ``vdse evaluate``)."""
    lines = [f"{'scenario':<20} {'method':<10} {'vx[m/s]':>8} {'vy[m/s]':>8} {'r[rad/s]':>9} {'beta[deg]':>9} "
             f"{'mu p95':>8} {'mu max':>8} {'cover':>6}"]
    for r in results:
        for m, met in r.metrics.items():
            s = met["state"]
            p95, mx = _worst(met, "p95_rel_err")[1], _worst(met, "max_rel_err")[1]
            cov = _worst(met, "coverage", worst_is_max=False)[1]
            lines.append(f"{r.name:<20} {m:<10} {s['vx_rmse']:8.4f} {s['vy_rmse']:8.4f} {s['yaw_rate_rmse']:9.5f} "
                         f"{s['beta_rmse_deg']:9.4f} {_pct(p95, 2):>8} {_pct(mx, 2):>8} {_pct(cov, 0):>6}")
    n_pass = sum(1 for t in targets if t.passed)
    n_miss = sum(1 for t in targets if t.passed is False)
    lines.append(f"targets: {n_pass} pass, {n_miss} miss, {len(targets) - n_pass - n_miss} n/a")
    for t in targets:
        if t.passed is False:
            lines.append(f"  MISS {t.key} {t.scenario}: {_f(t.value)} vs {t.sense} {t.threshold:g} ({t.detail})")
    return lines
