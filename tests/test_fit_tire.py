"""`vdse fit-tire`: recovers the identifiable coefficients of a known tire; rejects bad input."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vdse.cli import main
from services.common.params import ConfigError, TireParams, load_vehicle
from services.common.tire import MagicFormulaTire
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


# ------------------------------------------------------------------ sign conventions (issue 15, item 6)
def _iso(samples):
    """The same samples in the ISO/Pacejka convention: alpha = delta - atan(v_y/v_x), F_y = +C alpha."""
    out = {k: v.copy() for k, v in samples.items()}
    out["alpha"] = -out["alpha"]
    return out


def _lateral_ok(tire, fz):
    from services.common.tire import lateral_coefficients
    c = lateral_coefficients(tire.b, fz)
    return float(c.D) > 0 and float(c.B * c.C * c.D) > 0 and float(c.E) < 1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_iso_samples_are_converted_never_fitted_wrong(tmp_path, seed, capsys):
    """ISO samples, stated in the header or not: converted (alpha -> -alpha) with a message, and fitted to
    the same tire as the same samples in the vdse convention; never a negative peak (the issue's b2 = -1000)."""
    truth = true_tire()
    s = synthetic_samples(truth, loads=(1000.0, 1800.0, 2600.0, 3400.0), noise=3.0, seed=seed)
    ref = fit_tire(s)
    for header in ("iso", None):
        csv = tmp_path / f"iso_{header}.csv"
        write_samples(csv, _iso(s), alpha_convention=header)
        out = tmp_path / "fitted.toml"
        assert main(["fit-tire", "--input", str(csv), "--out", str(out)]) == 0
        text = capsys.readouterr().out
        assert "ISO convention" in text and "alpha -> -alpha" in text
        assert ("detected from the data, not stated" in text) == (header is None)
        fitted = load_vehicle(out).tire
        np.testing.assert_allclose(fitted.b, ref.tire.b, rtol=1e-9)
        np.testing.assert_allclose(fitted.a, ref.tire.a, rtol=1e-9)
        assert _lateral_ok(fitted, 2000.0)
        res = fit_tire(read_samples(csv), alpha_convention=header)
        assert res.alpha_convention == "iso" and 0.05 < res.peak_alpha < 0.4


def test_iso_samples_stated_vdse_are_refused(tmp_path, capsys):
    s = _iso(synthetic_samples(true_tire()))
    csv = tmp_path / "wrong.csv"
    write_samples(csv, s, alpha_convention="vdse")
    out = tmp_path / "o.toml"
    assert main(["fit-tire", "--input", str(csv), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "states alpha_convention = vdse" in err and "ISO convention" in err
    assert not out.exists()
    write_samples(csv, s)                                           # unstated, but told vdse on the command line
    assert main(["fit-tire", "--input", str(csv), "--alpha-convention", "vdse", "--out", str(out)]) == 2
    assert "ISO convention" in capsys.readouterr().err
    write_samples(csv, s, alpha_convention="iso")                   # header and option disagree
    assert main(["fit-tire", "--input", str(csv), "--alpha-convention", "vdse", "--out", str(out)]) == 2
    with pytest.raises(ConfigError, match="ISO"):
        fit_tire(s, alpha_convention="vdse")


def test_vdse_samples_stated_iso_are_refused():
    with pytest.raises(ConfigError, match="states alpha_convention = iso, but the data follow the vdse"):
        fit_tire(synthetic_samples(true_tire()), alpha_convention="iso")


def test_undecidable_signs_and_braking_positive_slip_are_refused():
    s = synthetic_samples(true_tire())
    rng = np.random.default_rng(0)
    mixed = {k: v.copy() for k, v in s.items()}
    lat = mixed["slip"] == 0
    flip = lat & (rng.random(len(lat)) < 0.5)
    mixed["fy"][flip] = -mixed["fy"][flip]
    with pytest.raises(ConfigError, match="cannot tell the slip-angle convention"):
        fit_tire(mixed)
    sae = {k: v.copy() for k, v in s.items()}
    sae["slip"] = -sae["slip"]                                      # braking-positive slip
    with pytest.raises(ConfigError, match="positive when driving"):
        fit_tire(sae)
    deg = {k: v.copy() for k, v in s.items()}
    deg["alpha"] = np.degrees(deg["alpha"])
    with pytest.raises(ConfigError, match="in rad"):
        fit_tire(deg)


def test_header_option_values_checked(tmp_path):
    csv = tmp_path / "h.csv"
    write_samples(csv, synthetic_samples(PAPER))
    csv.write_text("# alpha_convention = sae\n" + csv.read_text())
    from vdse.tire_fit import read_options
    with pytest.raises(ConfigError, match="line 1: alpha_convention must be one of vdse, iso"):
        read_options(csv)


def test_coefficient_on_its_bound_is_an_error_or_a_loud_warning(tmp_path, capsys):
    """Longitudinal samples without a peak (F_x linear in slip, as from a slip ratio in per cent) drive the
    shape to its bounds: an error naming the coefficient, or with --allow-bound a WARNING on stderr."""
    s = synthetic_samples(PAPER)
    lon = s["alpha"] == 0
    s["fx"][lon] = 5.0 * s["fz"][lon] * s["slip"][lon]
    csv = tmp_path / "nopeak.csv"
    write_samples(csv, s)
    out = tmp_path / "o.toml"
    assert main(["fit-tire", "--input", str(csv), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "on its bound" in err or "on the search limit" in err
    assert main(["fit-tire", "--input", str(csv), "--out", str(out), "--allow-bound"]) == 0
    err = capsys.readouterr().err
    assert "WARNING:" in err and ("on its bound" in err or "on the search limit" in err)


def test_prints_peaks_in_each_direction_and_rms_relative_to_peak(tmp_path, capsys):
    csv = tmp_path / "t.csv"
    write_samples(csv, synthetic_samples(true_tire(), noise=2.0, seed=5))
    assert main(["fit-tire", "--input", str(csv), "--out", str(tmp_path / "o.toml")]) == 0
    text = capsys.readouterr().out
    res = fit_tire(read_samples(csv))
    assert f"driving slip +{res.peak_slip:.4f}" in text and f"braking slip -{res.peak_slip:.4f}" in text
    assert f"peak mu {res.peak_mu_long:.4f}" in text and f"peak mu {res.peak_mu_lat:.4f}" in text
    assert "samples' peak driving" in text and "samples' peak lateral, alpha < 0" in text
    assert text.count("% of peak") == 2
    mf = MagicFormulaTire(res.tire)
    assert res.peak_mu_long == pytest.approx(float(mf.mu_x0(res.peak_slip)))
    # the samples' peak at the nominal load is near the fitted one
    x, mu, fz = res.data_peaks["driving"]
    assert fz == 2000.0 and abs(mu - res.peak_mu_long) < 0.02


def test_vehicle_data_sheet_goes_into_the_output(tmp_path):
    sheet = tmp_path / "sheet.toml"
    sheet.write_text("[vehicle]\nmass = 1500.0\nwheel_radius = 0.33\n")
    csv = tmp_path / "t.csv"
    write_samples(csv, synthetic_samples(true_tire()))
    out = tmp_path / "car.toml"
    assert main(["fit-tire", "--input", str(csv), "--vehicle", str(sheet), "--out", str(out)]) == 0
    cfg = load_vehicle(out)
    assert cfg.vehicle == load_vehicle(sheet).vehicle and cfg.vehicle.mass == 1500.0
    assert "[vehicle]" in out.read_text()
