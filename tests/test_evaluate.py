"""`vdse evaluate`: the report, its tables, the targets over seeds, rates and cars, and the figures."""
from __future__ import annotations

import json

import numpy as np
import pytest

from vdse import evaluation as ev
from vdse.cli import main
from services.common.params import ConfigError


def test_report_and_figures_from_short_run(tmp_path, capsys):
    out = tmp_path / "eval"
    rc = main(["evaluate", "--out", str(out), "--scenarios", "serpentine", "--duration", "2", "--quick",
               "--cars", "paper_car", "--cache-dir", str(tmp_path / "cache")])
    assert rc == 0
    stdout = capsys.readouterr().out
    assert "targets:" in stdout and "serpentine" in stdout
    report = (out / "report.md").read_text()
    for heading in ("## Targets by kind", "## State errors", "## Friction per wheel", "## Every target", "## Figures"):
        assert heading in report
    for method in ev.METHODS:
        assert f"| serpentine | paper_car | 100 | {method} |" in report
    for key in ("vx RMSE, worst seed", "beta RMSE, worst seed", "interval coverage", "feedback off"):
        assert key in report
    metrics = json.loads((out / "metrics.json").read_text())
    run = metrics["serpentine"]["paper_car"]["100"]["0"]
    assert set(run) == set(ev.METHODS)
    assert run["ASRCKF+SP"]["samples"] == 201
    assert {"interval_coverage", "recall", "precision", "observable"} <= set(run["ASRCKF+SP"]["mu"]["fl"])
    assert {"rmse", "mean", "median", "p95", "max", "bias"} <= set(run["ASRCKF+SP"]["errors"]["beta"])
    assert {"nees", "nis"} <= set(run["ASRCKF+SP"]["consistency"])
    assert "## Consistency of the covariance" in (out / "report.md").read_text()
    if not ev.matplotlib_available():
        assert "Figures were skipped" in report
        pytest.skip("matplotlib is not installed: figure files not produced (the report says so)")
    for name in ("serpentine_paper_car_states.png", "serpentine_paper_car_mu.png",
                 "serpentine_paper_car_mu_summary.png"):
        p = out / name
        assert p.exists() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"({name})" in report


def test_cache_reused_and_keyed_by_seed_and_car(tmp_path):
    a = ev.simulate_cached("serpentine", seed=0, duration=1.0, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 1
    b = ev.simulate_cached("serpentine", seed=0, duration=1.0, cache_dir=tmp_path)
    np.testing.assert_array_equal(a["ax"], b["ax"])
    c = ev.simulate_cached("serpentine", seed=1, duration=1.0, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 2
    assert not np.array_equal(a["ax"], c["ax"])
    np.testing.assert_array_equal(a["true_vx"], c["true_vx"])   # the plant is deterministic
    d = ev.simulate_cached("serpentine", seed=0, duration=1.0, cache_dir=tmp_path, car="suv")
    assert len(list(tmp_path.glob("*.npz"))) == 3 and not np.array_equal(a["omega_fl"], d["omega_fl"])


def test_targets_pass_and_miss():
    assert ev.Target("beta_rmse", "x", "beta RMSE", 0.08, 0.10, "<=", "deg").passed
    assert ev.Target("mu_coverage", "x", "cov", 0.85, 0.90, ">=").passed is False
    assert ev.Target("mu_recall", "x", "recall", None, 0.7, ">=").passed is None


def _fake(vx, beta, cov=0.95, recall=None, obs=0.0, delay=None):
    """A run's metrics with the given figures (the shape compute_metrics gives)."""
    mu = {w: {"interval_coverage": cov, "observable": obs, "recall": recall, "precision": None, "samples": 100,
              "valid_share": 0.0, "valid_max_err": None, "detection": []} for w in ("fl", "fr", "rl", "rr")}
    if delay is not None:
        mu["fl"]["detection"] = [{"t": 1.0, "from": 0.85, "to": 0.2, "delay": delay, "excited": True}]
    return {"state": {"vx_rmse": vx, "vy_rmse": 0.01, "yaw_rate_rmse": 0.004, "beta_rmse_deg": beta}, "mu": mu}


def test_targets_take_the_worst_seed_and_compare_rates_and_feedback():
    res = ev.Results()
    for seed, (vx, beta) in enumerate(((0.01, 0.03), (0.02, 0.12))):
        res.metrics[ev.Case("s", "car", 100.0, seed)] = {"ASRCKF+SP": _fake(vx, beta, delay=0.2),
                                                         "ASRCKF no-fb": _fake(vx, 0.05)}
        res.metrics[ev.Case("s", "car", 1000.0, seed)] = {"ASRCKF+SP": _fake(vx, 2 * beta, cov=0.8, recall=0.5,
                                                                            obs=0.1, delay=None)}
    t = {(x.key, x.where): x for x in ev.check_targets(res) if "fl" in x.description or x.key not in
         ("mu_coverage", "mu_recall")}
    assert t[("vx_rmse", "s / car / 100 Hz")].value == pytest.approx(0.02)          # the worst seed
    assert t[("beta_rmse", "s / car / 100 Hz")].passed is False                      # 0.12 > 0.10
    assert t[("rate_ratio", "s / car")].value is not None
    ratios = [x for x in ev.check_targets(res) if x.key == "rate_ratio" and x.description.startswith("beta")]
    assert ratios[0].value == pytest.approx(2.0) and ratios[0].passed is False
    fb = [x for x in ev.check_targets(res) if x.key == "feedback" and x.description.startswith("beta")]
    assert fb[0].value == pytest.approx(0.075 / 0.05)                                 # seed means
    assert t[("mu_coverage", "s / car / 1000 Hz")].passed is False
    assert t[("mu_recall", "s / car / 1000 Hz")].value == pytest.approx(0.5)
    det = {x.where: x for x in ev.check_targets(res) if x.key == "mu_detection"}
    assert det["s / car / 100 Hz"].passed and "s / car / 1000 Hz" not in det


def test_every_target_key_gets_a_note():
    import re
    from pathlib import Path
    keys = set(re.findall(r'Target\("(\w+)"', Path(ev.__file__).read_text()))
    assert keys and keys <= set(ev.MISS_NOTES), keys - set(ev.MISS_NOTES)


def test_scenario_and_car_selection():
    from services.sensor_sim.core import list_scenarios
    sets = {s.name: s.set for s in list_scenarios()}
    evaluation = ev.select_scenarios("evaluation")
    assert "serpentine" in evaluation and all(sets[n] == "evaluation" for n in evaluation)
    assert all(sets[n] == "calibration" for n in ev.select_scenarios("calibration"))
    assert ev.select_scenarios("serpentine,lane_change") == ["serpentine", "lane_change"]
    with pytest.raises(ConfigError):
        ev.select_scenarios("no_such_scenario")
    assert set(ev.select_cars("all")) >= {"paper_car", "suv", "sedan"}
    with pytest.raises(ConfigError, match="unknown car"):
        ev.select_cars("tractor")
