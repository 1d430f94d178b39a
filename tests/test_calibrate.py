"""`vdse calibrate`: a tiny budget improves a deliberately bad start on a truncated calibration scenario."""
from __future__ import annotations

import dataclasses
import re

import numpy as np

from services.state_ckf.core import StateFilterConfig
from vdse.cli import main
from vdse.commands.calibrate import from_theta, to_theta, vehicle_toml
from services.common.params import load_stage_config, load_vehicle


def bad_start() -> StateFilterConfig:
    """Process noise 1000x too large (its Eq. 35 bound raised with it): the filter trusts the model far too
    little, and the noisy a_Y drives v_Y."""
    cfg = StateFilterConfig()
    return dataclasses.replace(cfg, c_q=tuple(v * 1e3 for v in cfg.c_q), d_q=tuple(v * 1e3 for v in cfg.d_q),
                               q_max=tuple(v * 1e3 for v in cfg.q_max))


def test_tiny_budget_improves_bad_start(tmp_path, capsys):
    start = tmp_path / "bad.toml"
    start.write_text(vehicle_toml(bad_start()))
    out = tmp_path / "cal.toml"
    rc = main(["calibrate", "--out", str(out), "--budget", "30", "--seed", "0", "--start", str(start),
               "--scenarios", "lane_change", "--eval-scenarios", "serpentine", "--duration", "3",
               "--cache-dir", str(tmp_path / "cache")])
    assert rc == 0
    text = capsys.readouterr().out
    m = re.search(r"calibration set: J ([0-9.]+) -> ([0-9.]+)", text)
    assert m, text
    j0, j1 = float(m.group(1)), float(m.group(2))
    assert j1 < 0.95 * j0, (j0, j1)
    assert "evaluation scenarios, before" in text and "evaluation scenarios, after" in text
    cfg = load_stage_config(StateFilterConfig, "state_filter", out)
    assert cfg != bad_start()
    # the Eq. 35 bounds are kept
    assert (cfg.q_min, cfg.q_max, cfg.r_min, cfg.r_max) == (bad_start().q_min, bad_start().q_max,
                                                            bad_start().r_min, bad_start().r_max)
    load_vehicle(out)   # a valid vehicle file


def test_parametrisations_round_trip():
    cfg = StateFilterConfig()
    for mode in ("grouped", "full"):
        back = from_theta(to_theta(cfg, mode), cfg, mode)
        for f in ("c_q", "d_q", "kappa", "rho", "c_r1", "d_r1", "c_r21", "d_r21", "c_r22", "d_r22", "c_r3", "d_r3"):
            np.testing.assert_allclose(getattr(back, f), getattr(cfg, f), rtol=1e-12, atol=1e-14)  # 0 -> 1e-15
    th = to_theta(cfg, "grouped")
    th[0] += np.log(10.0)
    scaled = from_theta(th, cfg, "grouped")
    np.testing.assert_allclose(scaled.c_q[:3], np.array(cfg.c_q[:3]) * 10)
    np.testing.assert_allclose(scaled.c_q[3:], cfg.c_q[3:])
    np.testing.assert_allclose(scaled.d_q[0], cfg.d_q[0] * 10)


def test_written_file_loads_with_base_sections(tmp_path):
    base = {"vehicle": {"mass": 900.0}, "rls": {}}
    p = tmp_path / "v.toml"
    p.write_text(vehicle_toml(StateFilterConfig(), base, "comment"))
    assert load_vehicle(p).vehicle.mass == 900.0
    assert load_stage_config(StateFilterConfig, "state_filter", p) == StateFilterConfig()


def test_fixed_mode_fits_only_the_baselines_q_and_r(tmp_path, capsys):
    """--params fixed tunes the SRCKF baseline's q_fixed/r_fixed (J measured on SRCKF+SP) and leaves the
    adaptive constants alone."""
    cfg = StateFilterConfig()
    back = from_theta(to_theta(cfg, "fixed"), cfg, "fixed")
    np.testing.assert_allclose(back.q_fixed + back.r_fixed, cfg.q_fixed + cfg.r_fixed, rtol=1e-12)
    start = tmp_path / "bad_fixed.toml"
    bad = dataclasses.replace(cfg, q_fixed=(1e2, 1e2, 1.0))         # the model trusted 1e4x too little
    start.write_text(vehicle_toml(bad))
    out = tmp_path / "fixed.toml"
    rc = main(["calibrate", "--params", "fixed", "--out", str(out), "--budget", "30", "--start", str(start),
               "--scenarios", "lane_change", "--eval-scenarios", "none", "--duration", "3",
               "--cache-dir", str(tmp_path / "cache")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "(SRCKF+SP)" in text
    j0, j1 = map(float, re.search(r"calibration set: J ([0-9.]+) -> ([0-9.]+)", text).groups())
    assert j1 < 0.95 * j0, (j0, j1)
    got = load_stage_config(StateFilterConfig, "state_filter", out)
    assert got.q_fixed != bad.q_fixed
    assert dataclasses.replace(got, q_fixed=bad.q_fixed, r_fixed=bad.r_fixed) == bad


def test_the_shipped_calibration_start_loads():
    """vdse/data/calibration_start.toml is the --start of the run that gave the shipped defaults."""
    from pathlib import Path

    import vdse
    path = Path(vdse.__file__).parent / "data" / "calibration_start.toml"
    start = load_stage_config(StateFilterConfig, "state_filter", path)
    assert load_vehicle(path).tire.relaxation_length == 0.45
    assert start.c_r1 == 0.0025 and start != StateFilterConfig()
    assert "--start vdse/data/calibration_start.toml" in path.read_text()
