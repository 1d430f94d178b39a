"""How accurate the inputs of the friction stage must be for mu to be known to +-5 %: the friction stage fed the
plant's truth with a chosen input error, against the estimator's own inputs.

    python analysis/mu_observability.py [--scenarios evaluation] [--cars paper_car,suv] [--seed 0]
                                        [--speed-std 0.002,0.05] [--force-std 0.005,0.05] [--stage-error 0.02,0.005]
                                        [--model-error 0.02,0.01,0.005]

Issue 16 asks for recall >= 70 %: of the *observable* samples (SP on the plant's exact truth within 3 % of the
true mu, :func:`vdse.metrics.observable_mask`), 70 % valid (interval half-width <= 5 %) and within 5 %. This
script separates what the estimator loses from what the sensors allow. Per scenario and car it runs the
shipped friction stage (``SimilarityPrincipleFriction``, services/mu_sp/core.py, its shipped ``[friction]``
settings) on

* ``estimator``: the state messages of the full estimator (RLS -> ASRCKF), as `vdse replay` does;
* ``truth s_v / s_F``: the plant's true v_X, slip, slip angle, F_x and F_z, with a ground-speed error of
  standard deviation ``s_v`` [m/s] (it enters the slip as s_v / v_X, as the filter's v_X error does) and a
  force error of relative standard deviation ``s_F``, both first-order Gauss-Markov with a correlation time
  of ``--error-time`` (0.5 s: the filter's and the RLS's errors are slow, so they do not average away), and
  the stage told those standard deviations (``cov`` = s_v^2, ``fx_std`` = s_F |F_x|, ``speed_std_floor`` =
  s_v), and the stage's ``model_std``, ``load_std`` and ``force_std`` set to ``e`` of ``--stage-error`` (2 %,
  2 % and 1.5 % shipped; a smaller e says: if the tire model, the loads and the torque report were that
  accurate).

and prints, per case, the share of observable samples and the recall, precision and interval coverage (worst
wheel and mean of the wheels, over the samples `vdse evaluate` counts), and the worst time from a wheel's
arrival on a lower road to its interval excluding the old mu, over the drops the detection target counts
(to at most a third of the old mu, the wheel using more than half of the new one: `drop seen`, "never" when
one is not seen before the next change). The shipped estimator reports
``vx_std`` of 0.05-0.1 m/s and force errors of 3-10 %; the rows with smaller errors say what input accuracy
would reach the target (e.g. a ground-speed sensor, optical or GNSS-Doppler, and wheel-force or calibrated
motor-torque measurement).

A second table bounds the recall of *any* estimator that reads mu from the similarity relation with a
tire model and loads accurate to ``e`` (relative; 2 % each shipped: ``model_std``, ``load_std``), perfect
inputs otherwise. One sample of the combined force tells mu to a relative standard deviation
sigma_1 = sqrt(2) e / s, with s = |d ln F / d ln mu| the similarity curve's sensitivity at the true slip (the
stage's own curve). Model errors are not white: two samples less than ``information_time`` (0.25 s, the
stage's setting) apart are not independent, so a sample adds the information w / sigma_1^2,
w = min(1, dt / information_time), summed since the wheel's last change of the true mu and discounted by
exp(-distance / road_length) (an estimator that allows the road to change every ``road_length`` metres must
forget at least so fast; the stage's is 30 m; ``inf``: a road known never to change). Part of the error
does not average at all (the same tire misread the same way): a 90 % interval is at least
z sqrt(2) e wide on each side (z = 1.645; 4.65 % at e = 2 %), so it is within +-5 % only where
(z / sqrt(I))^2 + 2 (z e)^2 <= 0.05^2. ``bound`` is the share of observable samples where it can be; the
recall of the stage cannot exceed it (with exact inputs). The figures are written to ``analysis/results/mu_observability.json`` with the
machine (vdse/benchinfo.py).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common.layout import as_kernel_arg, columns_to_records, new_record  # noqa: E402
from services.common.params import WHEELS  # noqa: E402
from services.mu_sp import core as mc  # noqa: E402
from vdse import evaluation as ev  # noqa: E402
from vdse import metrics as vm  # noqa: E402
from vdse.benchinfo import machine_line, write_analysis  # noqa: E402


def gauss_markov(rng: np.random.Generator, t: np.ndarray, std: float, tau: float, shape=()) -> np.ndarray:
    """A first-order Gauss-Markov error of stationary standard deviation ``std`` and correlation time ``tau`` [s]
    sampled at the times ``t``; shape (len(t), *shape)."""
    out = np.empty((len(t), *shape))
    x = rng.normal(0.0, std, shape)
    for k in range(len(t)):
        if k:
            a = np.exp(-max(t[k] - t[k - 1], 0.0) / tau)
            x = a * x + np.sqrt(1.0 - a * a) * rng.normal(0.0, std, shape)
        out[k] = x
    return out


def truth_inputs(log, speed_std: float, force_std: float, tau: float, seed: int) -> dict[str, np.ndarray]:
    """The friction stage's input columns from the plant's truth with the stated errors (module docstring)."""
    rng = np.random.default_rng(seed)
    t = np.asarray(log["t"], dtype=float)
    vx_true = np.asarray(log["true_vx"], dtype=float)
    dv = gauss_markov(rng, t, speed_std, tau)
    df = gauss_markov(rng, t, force_std, tau, (4,))
    vx = vx_true + dv
    cols = {"t": t, "vx": vx, "yaw_rate": np.asarray(log["true_yaw_rate"], dtype=float),
            "ay": np.asarray(log["ay"], dtype=float), "low_speed": np.zeros_like(t), "recovering": np.zeros_like(t)}
    for i, w in enumerate(WHEELS):
        omega_r = (1.0 + np.asarray(log[f"true_slip_{w}"])) * vx_true      # the wheel's circumferential speed
        cols[f"slip_{w}"] = (omega_r - vx) / np.maximum(np.abs(vx), 0.1)
        cols[f"alpha_{w}"] = np.asarray(log[f"true_alpha_{w}"], dtype=float)
        fx = np.asarray(log[f"true_fx_{w}"], dtype=float)
        cols[f"fx_{w}"] = fx * (1.0 + df[:, i])
        cols[f"fz_{w}"] = np.asarray(log[f"true_fz_{w}"], dtype=float)
        cols[f"fx_std_{w}"] = force_std * np.abs(fx)
    cols["cov"] = np.zeros((len(t), 9))
    cols["cov"][:, 0] = speed_std ** 2
    return cols


def estimator_inputs(log, est) -> dict[str, np.ndarray]:
    """The friction stage's input columns as the full estimator feeds it (its estimates.csv columns)."""
    cols = {k: np.asarray(est[k], dtype=float) for k in ("t", "vx", "yaw_rate", "low_speed")}
    cols["ay"] = np.asarray(log["ay"], dtype=float)
    cols["recovering"] = np.zeros_like(cols["t"])
    for w in WHEELS:
        for q in ("slip", "alpha", "fx", "fz", "fx_std"):
            cols[f"{q}_{w}"] = np.asarray(est[f"{q}_{w}"], dtype=float)
    cols["cov"] = np.zeros((len(cols["t"]), 9))
    cols["cov"][:, 0] = np.asarray(est["vx_std"], dtype=float) ** 2
    return cols


def run_friction(cols, vehicle, config) -> dict[str, np.ndarray]:
    """The friction stage (compiled kernel) over input columns; its mu columns."""
    sp = mc.SimilarityPrincipleFriction(vehicle, config)
    inputs = columns_to_records(mc.INPUTS, cols)
    par = sp.params[0]
    rec = as_kernel_arg(sp.initial_state())[0]
    out = new_record(mc.OUTPUTS.dtype, len(inputs))
    for k in range(len(inputs)):
        mc.friction_step(par, rec, inputs[k], out[k])
    res = {}
    for q in ("mu", "mu_lo", "mu_hi", "mu_valid"):
        arr = np.asarray(out[q])
        for i, w in enumerate(WHEELS):
            res[f"{q}_{w}"] = arr[:, i]
    return res


def recall_bound(log, vehicle, config, model_error: float, road_length: float) -> dict[str, float | None]:
    """Per wheel, the share of observable samples (counted as `vdse evaluate` does) where the accumulated
    information of the similarity relation allows a 90 % interval within +-5 % (module docstring)."""
    sp = mc.SimilarityPrincipleFriction(vehicle, config)
    par = sp.params[0]
    t = np.asarray(log["t"], dtype=float)
    dt = np.diff(t, prepend=t[0])
    w_info = np.minimum(1.0, np.maximum(dt, 0.0) / config.information_time)
    obs = vm.observable_mask(log, vehicle)
    z = 1.6448536269514722
    room = config.valid_width ** 2 - 2.0 * (z * model_error) ** 2     # what the random part may use
    out = {}
    for w in WHEELS:
        mu_t = np.asarray(log[f"true_mu_{w}"], dtype=float)
        slip, alpha = np.asarray(log[f"true_slip_{w}"]), np.asarray(log[f"true_alpha_{w}"])
        lam_eq = np.abs(np.asarray(sp.tire.equivalent_slip(slip, alpha), dtype=float))
        sens = np.zeros(len(t))
        for k in range(len(t)):
            f0 = mc.similarity_model(par, mu_t[k], lam_eq[k])[0]
            f1 = mc.similarity_model(par, mu_t[k] * 1.01, lam_eq[k])[0]
            if f0 > 1e-9 and f1 > 1e-9:
                sens[k] = abs(np.log(f1 / f0)) / np.log(1.01)
        info_k = w_info * sens ** 2 / (2.0 * model_error ** 2)
        info = np.zeros(len(t))
        keep = np.exp(-np.abs(np.asarray(log["true_vx"], dtype=float)) * np.maximum(dt, 0.0) / road_length)
        acc = 0.0
        for k in range(len(t)):
            if k and mu_t[k] != mu_t[k - 1]:
                acc = 0.0
            acc = acc * keep[k] + info_k[k]
            info[k] = acc
        counted = vm.settled_mask(t, mu_t) & (np.abs(np.asarray(log["true_vx"])) >= vm.MU_MIN_SPEED)
        o = obs[w] & counted
        ok = (z * z / np.maximum(info, 1e-300) <= room) if room > 0.0 else np.zeros(len(t), bool)
        out[w] = float(ok[o].mean()) if o.any() else None
    return out


def summarize(est, log, mu_cols, observable) -> dict:
    """Worst wheel and wheel mean of recall, precision and interval coverage (vdse.metrics definitions), and
    the drops `vdse evaluate`'s detection target counts (:func:`vdse.evaluation.detection_delays`): their
    number, how many are never seen, and the worst delay [s] of those seen."""
    e = dict(est)
    e.update(mu_cols)
    m = vm.compute_metrics(e, log, observable=observable)["mu"]
    out = {}
    for key, worst in (("observable", max), ("recall", min), ("precision", min), ("interval_coverage", min),
                       ("width_observable", max)):
        vals = [m[w].get(key) for w in WHEELS if m[w].get(key) is not None]
        out[key] = {"worst": worst(vals) if vals else None, "mean": float(np.mean(vals)) if vals else None}
    seen = [d["delay"] for _, d in ev.detection_delays({"mu": m})]
    out["detection"] = {"drops": len(seen), "never_seen": sum(x is None for x in seen),
                        "worst_seen": max((x for x in seen if x is not None), default=None)}
    return out


def _delay(d):
    if not d["drops"]:
        return "     -"
    return "never" if d["never_seen"] else f"{d['worst_seen']:5.2f}s"


def _pct(v):
    return "   -  " if v is None else f"{100 * v:5.1f}%"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default="evaluation", help="scenario names or 'evaluation' (default)")
    ap.add_argument("--cars", default="paper_car,suv")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--speed-std", default="0.002,0.05", help="ground-speed errors to try [m/s]")
    ap.add_argument("--force-std", default="0.005,0.05", help="relative force errors to try")
    ap.add_argument("--stage-error", type=lambda v: [float(x) for x in v.split(",") if x], default=[0.02, 0.005],
                    help="the stage's model_std = load_std = force_std for the truth cases (default 0.02,0.005)")
    ap.add_argument("--error-time", type=float, default=0.5, help="correlation time of the input errors [s]")
    ap.add_argument("--model-error", type=lambda v: [float(x) for x in v.split(",") if x], default=[0.02, 0.01, 0.005],
                    help="relative errors of the tire model and of the loads for the recall bound "
                         "(default 0.02,0.01,0.005; '' for none)")
    ap.add_argument("--out", default=None, help="JSON path (default analysis/results/mu_observability.json)")
    a = ap.parse_args(argv)
    scenarios = ev.select_scenarios(a.scenarios)
    cars = ev.select_cars(a.cars)
    sv = [float(x) for x in a.speed_std.split(",")]
    sf = [float(x) for x in a.force_std.split(",")]
    print(machine_line())
    print(f"seed {a.seed}, {a.rate:g} Hz, input errors Gauss-Markov with correlation time {a.error_time:g} s; "
          "per case: observable share, recall, precision, interval coverage (worst wheel / wheel mean), the "
          "worst time to see a counted drop of mu")
    figures = {}
    bounds = {}
    hdr = (f"{'scenario':24s} {'car':10s} {'inputs':32s} {'observable':>15s} {'recall':>15s} {'precision':>15s} "
           f"{'coverage':>15s} {'drop seen':>9s}")
    print(hdr)
    for name in scenarios:
        for car, vehicle_file in cars.items():
            log = ev.simulate_cached(name, seed=a.seed, rate_hz=a.rate, car=None if car == "paper_car" else car)
            from vdse.estimator import Estimator
            estimator = Estimator(vehicle_file=vehicle_file)
            est = estimator.replay(log)
            vehicle = estimator.vehicle
            obs = vm.observable_mask(log, vehicle)
            base = mc.FrictionConfig()
            cases = {"estimator": (estimator_inputs(log, est), base)}
            for e in a.stage_error:
                for v in sv:
                    for f in sf:
                        cases[f"truth s_v {v:g} s_F {f:g} e {e:g}"] = (
                            truth_inputs(log, v, f, a.error_time, a.seed),
                            dataclasses.replace(base, speed_std_floor=v, model_std=e, load_std=e, force_std=e))
            for label, (cols, cfg) in cases.items():
                s = summarize(est, log, run_friction(cols, vehicle, cfg), obs)
                figures.setdefault(name, {}).setdefault(car, {})[label] = s
                cell = lambda k: f"{_pct(s[k]['worst'])} / {_pct(s[k]['mean'])}"  # noqa: E731
                print(f"{name:24s} {car:10s} {label:32s} {cell('observable'):>15s} {cell('recall'):>15s} "
                      f"{cell('precision'):>15s} {cell('interval_coverage'):>15s} "
                      f"{_delay(s['detection']):>9s}", flush=True)
            if a.model_error:
                for road in (base.road_length, np.inf):
                    for m in a.model_error:
                        b = recall_bound(log, vehicle, base, m, road)
                        bounds.setdefault(name, {}).setdefault(car, {})[f"errors {m:g}, road {road:g} m"] = b
    if a.model_error:
        print("\nrecall bound with exact inputs (share of observable samples where a 90 % interval within +-5 % is "
              "possible), per wheel fl / fr / rl / rr:")
        for name, by_car in bounds.items():
            for car, by_m in by_car.items():
                for label, b in by_m.items():
                    print(f"{name:24s} {car:10s} {label:28s} " + " ".join(_pct(b[w]) for w in WHEELS))
        figures["recall_bound"] = bounds
    write_analysis(__file__, figures, argv, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
