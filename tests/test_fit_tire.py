"""`vdse fit-tire`: recovers the identifiable coefficients of a known tire; rejects bad input."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vdse.cli import main
from services.common.params import ConfigError, TireParams, load_vehicle
from vdse.tire_fit import fit_tire, long_shape_of, read_samples, synthetic_samples, write_samples

# A "true" tire different from the paper's (the start values of the fit), still a valid curve.
PAPER = TireParams()
TRUE_SHAPE = None


def true_tire() -> TireParams:
    from vdse.tire_fit import a_from_shape
    B, C, dn, E = long_shape_of(PAPER)
    a = a_from_shape((B * 1.15, C * 0.95, dn * 0.9, E - 0.2), PAPER.nominal_load, PAPER.a)
    b = np.array(PAPER.b) * np.array([1.04, 0.95, 0.93, 1.1, 1.08, 0.9, 1.05])
    return dataclasses.replace(PAPER, a=a, b=tuple(b))


def _rel(x, y):
    return abs(x - y) / max(abs(y), 1e-12)


def test_recovers_identifiable_coefficients(tmp_path):
    truth = true_tire()
    csv = tmp_path / "tire.csv"
    write_samples(csv, synthetic_samples(truth, loads=(1000.0, 1800.0, 2600.0, 3400.0)))
    out = tmp_path / "fitted.toml"
    assert main(["fit-tire", "--input", str(csv), "--out", str(out)]) == 0
    fitted = load_vehicle(out).tire
    for got, want, name in zip(long_shape_of(fitted), long_shape_of(truth), ("B", "C", "D/Fz", "E")):
        assert _rel(got, want) < 0.01, (name, got, want)
    # with a1, a3, a5, a6, a7 held at the paper's (= truth's) values, a0, a2, a4, a8 are identifiable too
    for i in range(9):
        assert _rel(fitted.a[i], truth.a[i]) < 0.01, (f"a{i}", fitted.a[i], truth.a[i])
    for i in range(7):
        assert _rel(fitted.b[i], truth.b[i]) < 0.01, (f"b{i}", fitted.b[i], truth.b[i])


def test_noisy_samples_fit_error_reported(tmp_path, capsys):
    csv = tmp_path / "tire.csv"
    write_samples(csv, synthetic_samples(true_tire(), noise=5.0, seed=3))
    out = tmp_path / "fitted.toml"
    assert main(["fit-tire", "--input", str(csv), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "fit error: RMS" in text and "% of peak" in text and "k_mu=" in text
    res = fit_tire(read_samples(csv))
    assert 3.0 < res.long_rms < 7.0 and 3.0 < res.lat_rms < 7.0   # ~ the noise level, no worse


def test_rejects_missing_columns(tmp_path, capsys):
    csv = tmp_path / "bad.csv"
    csv.write_text("fz,slip,fx\n2000,0.1,1800\n")
    assert main(["fit-tire", "--input", str(csv), "--out", str(tmp_path / "o.toml")]) == 2
    err = capsys.readouterr().err
    assert "missing column(s) alpha, fy" in err
    with pytest.raises(ConfigError, match="missing column"):
        read_samples(csv)


def test_rejects_too_few_points(tmp_path, capsys):
    s = synthetic_samples(PAPER, loads=(2000.0,), n=5)
    csv = tmp_path / "few.csv"
    write_samples(csv, s)
    assert main(["fit-tire", "--input", str(csv), "--out", str(tmp_path / "o.toml")]) == 2
    assert "too few longitudinal points" in capsys.readouterr().err
    # enough points but one load only: the lateral load dependence is not identifiable
    with pytest.raises(ConfigError, match="distinct load"):
        fit_tire(synthetic_samples(PAPER, loads=(2000.0,), n=41))


def test_rejects_combined_slip_rows(tmp_path):
    s = synthetic_samples(PAPER)
    s["alpha"][0] = 0.05
    with pytest.raises(ConfigError, match="both slip and alpha"):
        fit_tire(s)
