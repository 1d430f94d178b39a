"""`vdse fit-tire`: fit the estimator tire's coefficients to pure-slip samples (see :mod:`vdse.tire_fit`)."""
from __future__ import annotations

import sys
from pathlib import Path

from services.common import cliargs
from services.common.params import ConfigError, load_vehicle
from services.common.tire import MagicFormulaTire
from ..tire_fit import CONVENTIONS, fit_tire, read_options, read_samples, tire_toml


def add_arguments(p):
    toml = cliargs.input_file(True, "vehicle TOML file")
    p.add_argument("--input", required=True, type=cliargs.input_file(True, "CSV file"), metavar="TIRE.csv",
                   help="pure-slip samples, columns fz, slip, alpha, fx, fy (SI); alpha = 0 on longitudinal "
                        "rows, slip = 0 on lateral rows; a header line '# alpha_convention = vdse|iso' states "
                        "the slip-angle convention")
    p.add_argument("--out", required=True, type=cliargs.output_file, metavar="FILE.toml",
                   help="vehicle TOML with the fitted [tire] section (and the [vehicle] of --vehicle, if given)")
    p.add_argument("--vehicle", type=toml, metavar="FILE",
                   help="the car's vehicle TOML (its data sheet): start values and the held a1, a3, a5, a6, a7 "
                        "(default: paper car); its [vehicle] goes into --out, which is then the car's complete "
                        "vehicle file")
    p.add_argument("--nominal-load", type=cliargs.number(0.0, lo_open=True, unit="N"), metavar="N",
                   help="load [N] at which the longitudinal curve is fitted (default: the reference's)")
    p.add_argument("--theta", choices=("reference", "peaks"), default="reference",
                   help="theta_x/theta_y: keep the reference values, or use the fitted peak slips")
    p.add_argument("--alpha-convention", choices=CONVENTIONS, default=None,
                   help="slip-angle convention of the input: vdse (F_y = -C alpha) or iso (F_y = +C alpha, "
                        "converted); overrides nothing: it must agree with the file's header and the data")
    p.add_argument("--allow-bound", action="store_true",
                   help="a coefficient on its bound or an invalid fitted curve is a warning, not an error")


def run(args) -> int:
    from services.mu_sp.similarity import derive_baseline

    # every check before the fit: the reference vehicle, the samples, then the output path
    cfg = load_vehicle(args.vehicle)
    ref = cfg.tire
    samples = read_samples(args.input)
    cliargs.probe_file(args.out)
    stated = read_options(args.input).get("alpha_convention")
    if args.alpha_convention is not None:
        if stated is not None and stated != args.alpha_convention:
            raise ConfigError(f"{args.input}: the file states alpha_convention = {stated}, "
                              f"--alpha-convention says {args.alpha_convention}")
        stated = args.alpha_convention
    res = fit_tire(samples, ref, args.nominal_load, args.theta, source=str(args.input),
                   alpha_convention=stated, allow_bound=args.allow_bound)
    for note in res.notes:
        print(f"note: {note}")
    B, C, dn, E = res.long_shape
    print(f"longitudinal ({res.n_long} points, nominal load {res.tire.nominal_load:.0f} N): "
          f"B={B:.5g} C={C:.5g} D/Fz={dn:.5g} E={E:.5g}")
    print(f"  fit error: RMS {res.long_rms:.4g} N = {100 * res.long_rel:.3f} % of peak |Fx| {res.long_peak:.4g} N")
    print(f"lateral ({res.n_lat} points): b = [{', '.join(f'{v:.6g}' for v in res.tire.b)}]")
    print(f"  fit error: RMS {res.lat_rms:.4g} N = {100 * res.lat_rel:.3f} % of peak |Fy| {res.lat_peak:.4g} N")
    print(f"a = [{', '.join(f'{v:.6g}' for v in res.tire.a)}]  (a1, a3, a5, a6, a7 held at the reference)")
    print(f"fitted peaks (nominal load {res.tire.nominal_load:.0f} N): driving slip +{res.peak_slip:.4f} and "
          f"braking slip -{res.peak_slip:.4f}, peak mu {res.peak_mu_long:.4f} (the curve is odd); lateral slip "
          f"angle +-{res.peak_alpha:.4f} rad ({res.peak_alpha * 57.29577951308232:.2f} deg), peak mu "
          f"{res.peak_mu_lat:.4f}")
    names = {"driving": "driving", "braking": "braking", "lateral_pos": "lateral, alpha > 0",
             "lateral_neg": "lateral, alpha < 0"}
    for key, (x, mu, fz) in res.data_peaks.items():
        print(f"  samples' peak {names[key]}: mu {mu:.4f} at {'slip' if key in ('driving', 'braking') else 'alpha'} "
              f"{x:+.4f} (F_z {fz:.0f} N)")
    print(f"theta_x={res.tire.theta_x:.4g} theta_y={res.tire.theta_y:.4g} ({args.theta})")
    bl = derive_baseline(MagicFormulaTire(res.tire))
    print("SP block constants (derive_baseline): "
          f"peak_slip={bl.peak_slip:.4f} peak_mu={bl.peak_mu:.4f} k_lambda={bl.k_lambda:.4f} "
          f"b_lambda={bl.b_lambda:.4f} P=({bl.p_slip:.4f}, {bl.p_mu:.4f}) k_lambda1={bl.k_lambda1:.4f} "
          f"k_lambda2={bl.k_lambda2:.4f} k_mu={bl.k_mu:.4f}")
    for w in res.warnings:
        print(f"WARNING: {w}", file=sys.stderr)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = f"vdse fit-tire --input {Path(args.input).name}"
    if args.vehicle:
        cmd += f" --vehicle {Path(args.vehicle).name}"
    if args.nominal_load:
        cmd += f" --nominal-load {args.nominal_load:g}"
    if args.theta != "reference":
        cmd += f" --theta {args.theta}"
    comment = (f"Fitted by `{cmd}`: longitudinal RMS {res.long_rms:.4g} N "
               f"({100 * res.long_rel:.3f} % of peak), lateral RMS {res.lat_rms:.4g} N "
               f"({100 * res.lat_rel:.3f} % of peak); slip angles {res.alpha_convention}"
               f"{' (converted)' if res.alpha_convention == 'iso' else ''}.\n"
               f"Longitudinal shape at the nominal load: B={B:.6g} C={C:.6g} D/Fz={dn:.6g} E={E:.6g}; "
               f"a1, a3, a5, a6, a7 held at the reference (vdse/tire_fit.py).\n"
               f"Fitted peaks: slip +-{res.peak_slip:.4f} (mu {res.peak_mu_long:.4f}), slip angle "
               f"+-{res.peak_alpha:.4f} rad (mu {res.peak_mu_lat:.4f})."
               + (f"\n[vehicle]: the data sheet of {Path(args.vehicle).name}." if args.vehicle else ""))
    out.write_text(tire_toml(res.tire, comment, cfg.vehicle if args.vehicle else None))
    load_vehicle(out)  # round-trip check: the file must load
    print(f"wrote {out}")
    return 0
