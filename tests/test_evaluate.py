"""`vdse evaluate` on a truncated scenario: the report, its tables, the targets and the figures."""
from __future__ import annotations

import json

import numpy as np
import pytest

from vdse import evaluation as ev
from vdse.cli import main
from services.common.params import ConfigError


def test_report_and_figures_from_short_run(tmp_path, capsys):
    out = tmp_path / "eval"
    rc = main(["evaluate", "--out", str(out), "--scenarios", "serpentine", "--duration", "2", "--seed", "1",
               "--cache-dir", str(tmp_path / "cache")])
    assert rc == 0
    stdout = capsys.readouterr().out
    assert "targets:" in stdout and "serpentine" in stdout
    report = (out / "report.md").read_text()
    for heading in ("## Targets", "## State RMSE", "## Friction coefficient per wheel", "## Figures"):
        assert heading in report
    for method in ev.METHODS:
        assert f"| serpentine | {method} |" in report
    for key in ("beta RMSE", "vx RMSE", "mu p95 rel. err", "mu coverage", "|mean mu / 0.85 - 1|", "SP / SS"):
        assert key in report
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["serpentine"]) == set(ev.METHODS)
    assert metrics["serpentine"]["ASRCKF+SP"]["samples"] == 201
    if not ev.matplotlib_available():
        assert "Figures were skipped" in report
        pytest.skip("matplotlib is not installed: figure files not produced (the report says so)")
    for name in ("serpentine_states.png", "serpentine_wheels.png"):
        p = out / name
        assert p.exists() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"({name})" in report


def test_cache_reused_and_keyed_by_seed(tmp_path):
    a = ev.simulate_cached("serpentine", seed=0, duration=1.0, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 1
    b = ev.simulate_cached("serpentine", seed=0, duration=1.0, cache_dir=tmp_path)
    np.testing.assert_array_equal(a["ax"], b["ax"])
    c = ev.simulate_cached("serpentine", seed=1, duration=1.0, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 2
    assert not np.array_equal(a["ax"], c["ax"])
    np.testing.assert_array_equal(a["true_vx"], c["true_vx"])   # the plant is deterministic


def test_targets_pass_miss_and_margin():
    t = ev.Target("beta_rmse", "x", "beta RMSE", 0.10, 0.15, "<=", "deg")
    assert t.passed and t.margin == pytest.approx(0.05)
    t = ev.Target("mu_coverage", "x", "cov", 0.5, 0.6, ">=")
    assert t.passed is False and t.margin == pytest.approx(-0.1)
    assert ev.Target("mu_p95", "x", "p95", None, 0.03, "<=").passed is None


def test_scenario_selection():
    from services.sensor_sim.core import list_scenarios
    sets = {s.name: s.set for s in list_scenarios()}
    evaluation = ev.select_scenarios("evaluation")
    assert "serpentine" in evaluation and all(sets[n] == "evaluation" for n in evaluation)
    assert all(sets[n] == "calibration" for n in ev.select_scenarios("calibration"))
    assert ev.select_scenarios("serpentine,lane_change") == ["serpentine", "lane_change"]
    with pytest.raises(ConfigError):
        ev.select_scenarios("no_such_scenario")


def test_every_missed_target_gets_why_and_what_would_reach_it():
    import re
    from pathlib import Path
    keys = set(re.findall(r'Target\("(\w+)"', Path(ev.__file__).read_text()))
    assert keys and keys <= set(ev.MISS_NOTES)
    targets = [ev.Target("mu_coverage", "serpentine", "cov", 0.0, 0.6, ">="),
               ev.Target("mu_coverage", "clothoid_split_mu", "cov", 0.1, 0.6, ">="),
               ev.Target("vx_rmse", "serpentine", "vx", 0.01, 0.05, "<=", "m/s")]
    text = ev.misses_section(targets)
    assert text.count("**mu_coverage** (serpentine, clothoid_split_mu)") == 1 and "vx_rmse" not in text
    assert "What would reach it:" in text
    assert ev.misses_section(targets[2:]) == "Every target with data is met."


def test_a_met_target_with_a_caveat_says_so():
    met = ev.Target("beta_ratio", "serpentine", "ratio", 0.2, 0.7, "<=")
    missed = ev.Target("beta_ratio", "clothoid_split_mu", "ratio", 0.9, 0.7, "<=")
    assert "calibrate --params fixed" in ev.pass_notes_section([met, missed])
    assert ev.pass_notes_section([missed]) == "None."


def test_worst_wheel_is_never_hidden_by_a_wheel_without_samples():
    # fr has counted samples and misses; fl has none: the target must report fr's value, not n/a
    m = {"mu": {"fl": {"p95_rel_err": None}, "fr": {"p95_rel_err": 0.0517},
                "rl": {"p95_rel_err": None}, "rr": {"p95_rel_err": 0.0354}}}
    detail, v = ev._worst(m, "p95_rel_err")
    assert v == pytest.approx(0.0517) and detail.startswith("wheel fr") and "fl, rl" in detail
    assert ev.Target("mu_p95", "x", "p95", v, ev.MU_P95, "<=").passed is False
    detail, v = ev._worst({"mu": {"fl": {"p95_rel_err": None}}}, "p95_rel_err")
    assert v is None and detail == "no counted sample"
