"""Clear errors for bad configuration files and bad logs; the replay command end to end on a small log."""

import numpy as np
import pytest

from vdse.cli import main
from services.common.logformat import ESTIMATES, MEASURED, LogError, read_log, write_csv
from services.common.params import ConfigError, load_stage_config, load_vehicle
from services.state_ckf.core import StateFilterConfig


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_default_vehicle_is_the_paper_car():
    v = load_vehicle()
    assert (v.vehicle.mass, v.vehicle.lf, v.vehicle.lr, v.vehicle.yaw_inertia) == (812.0, 1.1, 1.25, 808.0)
    assert v.tire.a[0] == 1.706 and v.tire.b[6] == 0.894


@pytest.mark.parametrize("text, words", [
    ("[vehicle]\nmass = -3\n", ["vehicle.mass", "out of range"]),
    ("[vehicle]\nmas = 800\n", ["unknown key", "vehicle.mas"]),
    ("[vehicle]\nmass = 'heavy'\n", ["vehicle.mass", "must be a number"]),
    ("[tire]\na = [1, 2]\n", ["tire.a", "list of 9"]),
    ("[tyre]\n", ["unknown section", "tyre"]),
    ("[vehicle\nmass=1", ["not valid TOML"]),
])
def test_bad_vehicle_file_names_key_and_file(tmp_path, text, words):
    p = _write(tmp_path, "car.toml", text)
    with pytest.raises(ConfigError) as e:
        load_vehicle(p)
    msg = str(e.value)
    assert str(p) in msg
    for w in words:
        assert w in msg


def test_stage_section_is_validated(tmp_path):
    p = _write(tmp_path, "car.toml", "[state_filter]\nc_r1 = -1.0\n")
    with pytest.raises(ConfigError, match="state_filter.c_r1"):
        load_stage_config(StateFilterConfig, "state_filter", p)
    p = _write(tmp_path, "car2.toml", "[state_filter]\nadaptive = false\nd_q = [1e-4, 1e-4, 1e-6]\n")
    cfg = load_stage_config(StateFilterConfig, "state_filter", p)
    assert cfg.adaptive is False


def _log_columns(n=50):
    cols = {c: np.zeros(n) for c in MEASURED}
    cols["t"] = np.arange(n) * 0.01
    for w in ("fl", "fr", "rl", "rr"):
        cols[f"omega_{w}"] = np.full(n, 30.0)
    return cols


def test_missing_column_names_it(tmp_path):
    cols = _log_columns()
    del cols["yaw_rate"]
    p = tmp_path / "log.csv"
    write_csv(p, cols, [c for c in MEASURED if c != "yaw_rate"])
    with pytest.raises(LogError, match="missing required column.*yaw_rate"):
        read_log(p)


def test_non_numeric_cell_names_column_and_row(tmp_path):
    p = tmp_path / "log.csv"
    write_csv(p, _log_columns(5), MEASURED)
    lines = p.read_text().splitlines()
    cells = lines[3].split(",")
    cells[MEASURED.index("ax")] = "abc"
    lines[3] = ",".join(cells)
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(LogError, match=r"column 'ax', row 4: not a number: 'abc'"):
        read_log(p)


def test_nan_and_time_order_are_errors(tmp_path):
    cols = _log_columns(5)
    cols["ay"][2] = np.nan
    p = tmp_path / "nan.csv"
    write_csv(p, cols, MEASURED)
    with pytest.raises(LogError, match="column 'ay', row 4: not finite"):
        read_log(p)
    cols = _log_columns(5)
    cols["t"][3] = cols["t"][2]
    write_csv(p, cols, MEASURED)
    with pytest.raises(LogError, match="column 't', row 5: time does not increase"):
        read_log(p)


def test_cli_reports_bad_log_clearly(tmp_path, capsys):
    p = tmp_path / "bad.csv"
    p.write_text("t,steer\n0,0\n")
    assert main(["replay", "--input", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "missing required column" in err and "omega_fl" in err


def test_replay_writes_estimates_and_handles_nonuniform_time(tmp_path):
    cols = _log_columns(120)
    cols["t"] = np.cumsum(np.r_[0.0, np.full(119, 0.01)] * np.where(np.arange(120) % 7 == 0, 1.5, 1.0))
    p = tmp_path / "log.csv"
    write_csv(p, cols, MEASURED)
    assert main(["replay", "--input", str(p), "--out", str(tmp_path / "o")]) == 0
    est = read_log(tmp_path / "o" / "estimates.csv", required=ESTIMATES)
    assert len(est["t"]) == 120
    assert all(np.all(np.isfinite(est[c])) for c in ESTIMATES)
    # a car rolling at 30 rad/s * 0.29 m with no torque: the filter stays near 8.7 m/s
    assert abs(est["vx"][-1] - 8.7) < 0.3
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_edge_runtime_default_and_user_override(monkeypatch):
    """Every vdse process selects the one-thread Zenoh runtime unless the user set ZENOH_RUNTIME;
    an empty value (which would make zenoh panic) counts as unset."""
    from services.common.zconfig import EDGE_RUNTIME, use_edge_runtime
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    assert use_edge_runtime() == EDGE_RUNTIME
    monkeypatch.setenv("ZENOH_RUNTIME", "")
    assert use_edge_runtime() == EDGE_RUNTIME
    monkeypatch.setenv("ZENOH_RUNTIME", "(app: (worker_threads: 2))")
    assert use_edge_runtime() == "(app: (worker_threads: 2))"
