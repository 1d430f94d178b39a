"""`vdse fit-tire`: fit the estimator tire's coefficients to pure-slip samples (see :mod:`vdse.tire_fit`)."""
from __future__ import annotations

from services.common import cliargs
from services.common.params import load_vehicle
from services.common.tire import MagicFormulaTire
from ..tire_fit import fit_tire, read_samples, tire_toml


def add_arguments(p):
    toml = cliargs.input_file(True, "vehicle TOML file")
    p.add_argument("--input", required=True, type=cliargs.input_file(True, "CSV file"), metavar="TIRE.csv",
                   help="pure-slip samples, columns fz, slip, alpha, fx, fy (SI); alpha = 0 on longitudinal "
                        "rows, slip = 0 on lateral rows")
    p.add_argument("--out", required=True, type=cliargs.output_file, metavar="FILE.toml",
                   help="vehicle TOML with the fitted [tire] section")
    p.add_argument("--vehicle", type=toml, metavar="FILE",
                   help="reference vehicle TOML: start values and the held a1, a3, a5, a6, a7 (default: paper car)")
    p.add_argument("--nominal-load", type=cliargs.number(0.0, lo_open=True, unit="N"), metavar="N",
                   help="load [N] at which the longitudinal curve is fitted (default: the reference's)")
    p.add_argument("--theta", choices=("reference", "peaks"), default="reference",
                   help="theta_x/theta_y: keep the reference values, or use the fitted peak slips")


def run(args) -> int:
    from services.mu_sp.similarity import derive_baseline

    # every check before the fit: the reference vehicle, the samples, then the output path
    ref = load_vehicle(args.vehicle).tire
    samples = read_samples(args.input)
    out = cliargs.probe_file(args.out)
    res = fit_tire(samples, ref, args.nominal_load, args.theta, source=str(args.input))
    B, C, dn, E = res.long_shape
    print(f"longitudinal ({res.n_long} points, nominal load {res.tire.nominal_load:.0f} N): "
          f"B={B:.5g} C={C:.5g} D/Fz={dn:.5g} E={E:.5g}")
    print(f"  fit error: RMS {res.long_rms:.4g} N = {100 * res.long_rel:.3f} % of peak |Fx| {res.long_peak:.4g} N")
    print(f"lateral ({res.n_lat} points): b = [{', '.join(f'{v:.6g}' for v in res.tire.b)}]")
    print(f"  fit error: RMS {res.lat_rms:.4g} N = {100 * res.lat_rel:.3f} % of peak |Fy| {res.lat_peak:.4g} N")
    print(f"a = [{', '.join(f'{v:.6g}' for v in res.tire.a)}]  (a1, a3, a5, a6, a7 held at the reference)")
    print(f"peak slip ratio {res.peak_slip:.4f}, peak slip angle at nominal load {res.peak_alpha:.4f} rad; "
          f"theta_x={res.tire.theta_x:.4g} theta_y={res.tire.theta_y:.4g} ({args.theta})")
    bl = derive_baseline(MagicFormulaTire(res.tire))
    print("SP block constants (derive_baseline): "
          f"peak_slip={bl.peak_slip:.4f} peak_mu={bl.peak_mu:.4f} k_lambda={bl.k_lambda:.4f} "
          f"b_lambda={bl.b_lambda:.4f} P=({bl.p_slip:.4f}, {bl.p_mu:.4f}) k_lambda1={bl.k_lambda1:.4f} "
          f"k_lambda2={bl.k_lambda2:.4f} k_mu={bl.k_mu:.4f}")
    comment = (f"Fitted by `vdse fit-tire --input {args.input}`: longitudinal RMS {res.long_rms:.4g} N "
               f"({100 * res.long_rel:.3f} % of peak), lateral RMS {res.lat_rms:.4g} N "
               f"({100 * res.lat_rel:.3f} % of peak).\n"
               f"Longitudinal shape at the nominal load: B={B:.6g} C={C:.6g} D/Fz={dn:.6g} E={E:.6g}; "
               f"a1, a3, a5, a6, a7 held at the reference (vdse/tire_fit.py).")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(tire_toml(res.tire, comment))
    load_vehicle(out)  # round-trip check: the file must load
    print(f"wrote {out}")
    return 0
