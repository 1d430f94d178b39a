"""Fit the estimator's tire model (:mod:`services.common.tire`) to pure-slip samples (``vdse fit-tire``).

Input: a table of pure-slip samples with columns ``fz, slip, alpha, fx, fy`` (SI: N, -, rad, N, N).
Longitudinal rows have ``alpha = 0``, lateral rows ``slip = 0`` (a row with both zero counts for both).

**Longitudinal.** The model is ``F_x = F_z * mu_x0(slip)`` with the Magic Formula shape B, C, E and the
friction coefficient D/F_z all evaluated at ``nominal_load`` (module docstring of :mod:`services.common.tire`). Only
that one curve matters, so of a0..a8 only four combinations are identifiable: B, C, D/F_z and E at the
nominal load. We fit those four (``scipy.optimize.least_squares`` on the force residuals) and map them back
to Table-1 coefficients by keeping a1, a3, a5, a6, a7 at the reference values (the paper's Table 1 unless
another reference is given) and solving, with F_z0 the nominal load in kN:

* a0 = C
* a2 = (D/F_z * 1000 F_z0 - a1 F_z0^2) / F_z0          (so D(F_z0) = a1 F_z0^2 + a2 F_z0 [N])
* a4 = (B C D exp(-a5 F_z0) - a3 F_z0^2) / F_z0           (so B(F_z0) = (a3 F_z0^2 + a4 F_z0) e^{a5 F_z0} / (C D))
* a8 = E - a6 F_z0^2 - a7 F_z0                            (so E(F_z0) = a6 F_z0^2 + a7 F_z0 + a8)

The mapping is exact: the fitted tire's curve at the nominal load is the fitted (B, C, D/F_z, E) curve.

**Lateral.** ``|F_y| = Y_0(|alpha|; B, C, D, E)`` with the Table-1 load dependence
(C = b0, D = b1 F_z^2 + b2 F_z, BCD = b3 sin(2 arctan(F_z / b4)), E = b5 F_z + b6, F_z in kN). All seven
b0..b6 are fitted; they are identifiable from samples at three or more distinct loads. The sign convention
is the project's (F_y opposite to alpha); the fit uses ``-sign(alpha) fy`` so either sign works.

theta_x, theta_y (the peak slips of Eq. 38) are kept at the reference values by default; the fitted peak
slip ratio and peak slip angle (at the nominal load) are reported and can be used instead
(``theta="peaks"``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares, minimize_scalar

from services.common.params import ConfigError, TireParams
from services.common.tire import MagicFormulaTire, lateral_coefficients, longitudinal_coefficients, magic_formula_of

COLUMNS = ("fz", "slip", "alpha", "fx", "fy")
#: Minimum number of rows per direction (more than the 4 resp. 7 unknowns, with margin).
MIN_LONG = 8
MIN_LAT = 14
MIN_LAT_LOADS = 3


@dataclass(frozen=True)
class FitResult:
    tire: TireParams
    long_shape: tuple[float, float, float, float]     # B, C, D/F_z, E at the nominal load
    n_long: int
    n_lat: int
    long_rms: float        # RMS force residual [N]
    long_peak: float       # max |F_x| of the samples [N]
    lat_rms: float
    lat_peak: float
    peak_slip: float       # of the fitted normalised longitudinal curve
    peak_alpha: float      # of the fitted lateral curve at the nominal load [rad]

    @property
    def long_rel(self) -> float:
        return self.long_rms / self.long_peak if self.long_peak > 0 else float("nan")

    @property
    def lat_rel(self) -> float:
        return self.lat_rms / self.lat_peak if self.lat_peak > 0 else float("nan")


def read_samples(path: str | Path) -> dict[str, np.ndarray]:
    """Read the CSV of pure-slip samples; raises ConfigError naming missing columns or bad values."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{p}: file not found") from None
    # (row number, line): row N is the file's N-th line, as in services/common/logformat.py (the header is
    # row 1 when no comment line precedes it)
    numbered = [(i, ln) for i, ln in enumerate(text.splitlines(), start=1)
                if ln.strip() and not ln.lstrip().startswith("#")]
    if not numbered:
        raise ConfigError(f"{p}: empty file (need a header with columns {', '.join(COLUMNS)})")
    header = [h.strip() for h in numbered[0][1].split(",")]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise ConfigError(f"{p}: missing column(s) {', '.join(missing)} (need {', '.join(COLUMNS)}; "
                          f"found {', '.join(header)})")
    idx = {c: header.index(c) for c in COLUMNS}
    cols = {c: [] for c in COLUMNS}
    for row, ln in numbered[1:]:
        cells = [x.strip() for x in ln.split(",")]
        for c, i in idx.items():
            try:
                v = float(cells[i])
            except (IndexError, ValueError):
                cell = cells[i] if i < len(cells) else "<missing>"
                raise ConfigError(f"{p}: column '{c}', row {row}: not a number: {cell!r}") from None
            if not np.isfinite(v):
                raise ConfigError(f"{p}: column '{c}', row {row}: not finite: {cells[i]!r}")
            cols[c].append(v)
    return {c: np.asarray(v, dtype=float) for c, v in cols.items()}


def long_shape_of(tire: TireParams) -> tuple[float, float, float, float]:
    """(B, C, D/F_z, E) of the longitudinal curve at the nominal load."""
    c = longitudinal_coefficients(tire.a, tire.nominal_load)
    return float(c.B), float(c.C), float(c.D) / tire.nominal_load, float(c.E)


def a_from_shape(shape, nominal_load: float, ref_a) -> tuple[float, ...]:
    """Map (B, C, D/F_z, E) at ``nominal_load`` [N] to a0..a8, keeping a1, a3, a5, a6, a7 of ``ref_a``."""
    B, C, dn, E = (float(v) for v in shape)
    f0 = nominal_load / 1000.0
    a = list(float(v) for v in ref_a)
    D = dn * nominal_load
    a[0] = C
    a[2] = (D - a[1] * f0**2) / f0
    a[4] = (B * C * D * np.exp(-a[5] * f0) - a[3] * f0**2) / f0
    a[8] = E - a[6] * f0**2 - a[7] * f0
    return tuple(a)


def _split(samples, tol=1e-12):
    slip, alpha = samples["slip"], samples["alpha"]
    lon = np.abs(alpha) <= tol
    lat = np.abs(slip) <= tol
    other = ~(lon | lat)
    return lon, lat, other


def fit_tire(samples: dict[str, np.ndarray], reference: TireParams | None = None,
             nominal_load: float | None = None, theta: str = "reference", source: str = "<samples>") -> FitResult:
    """Fit the longitudinal shape and the lateral b0..b6 to pure-slip samples (module docstring)."""
    ref = reference or TireParams()
    fz0 = float(nominal_load if nominal_load is not None else ref.nominal_load)
    for c in COLUMNS:
        if c not in samples:
            raise ConfigError(f"{source}: missing column '{c}'")
    fz = samples["fz"]
    if np.any(fz <= 0):
        raise ConfigError(f"{source}: column 'fz' must be > 0 N in every row")
    lon, lat, other = _split(samples)
    if other.any():
        raise ConfigError(f"{source}: {int(other.sum())} row(s) have both slip and alpha non-zero "
                          f"(pure-slip samples only: alpha = 0 for longitudinal rows, slip = 0 for lateral rows)")
    lon_rows = lon & (np.abs(samples["slip"]) > 0)
    lat_rows = lat & (np.abs(samples["alpha"]) > 0)
    n_lon, n_lat = int(lon_rows.sum()), int(lat_rows.sum())
    if n_lon < MIN_LONG:
        raise ConfigError(f"{source}: too few longitudinal points ({n_lon}; need >= {MIN_LONG} rows with "
                          f"alpha = 0 and slip != 0)")
    if n_lat < MIN_LAT:
        raise ConfigError(f"{source}: too few lateral points ({n_lat}; need >= {MIN_LAT} rows with "
                          f"slip = 0 and alpha != 0)")
    n_loads = len(np.unique(np.round(fz[lat_rows], 3)))
    if n_loads < MIN_LAT_LOADS:
        raise ConfigError(f"{source}: lateral points at {n_loads} distinct load(s); need >= {MIN_LAT_LOADS} "
                          f"to identify the load dependence of b0..b6")

    # ---- longitudinal: (B, C, D/Fz, E) at the nominal load ----
    s_l, fz_l, fx_l = samples["slip"][lon_rows], fz[lon_rows], samples["fx"][lon_rows]
    x0 = np.array(long_shape_of(dataclasses.replace(ref, nominal_load=fz0)))
    scale_l = max(float(np.max(np.abs(fx_l))), 1.0)

    def res_l(p):
        B, C, dn, E = p
        return (fx_l - fz_l * magic_formula_of(s_l, B, C, dn, E)) / scale_l

    lb = [1e-3, 0.1, 1e-3, -20.0]
    ub = [1e3, 3.0, 5.0, 0.999]
    x0 = np.clip(x0, np.array(lb) + 1e-9, np.array(ub) - 1e-9)
    rl = least_squares(res_l, x0, bounds=(lb, ub), x_scale=np.abs(x0) + 1e-3, ftol=1e-15, xtol=1e-15,
                       gtol=1e-15, max_nfev=20000)
    shape = tuple(float(v) for v in rl.x)
    a = a_from_shape(shape, fz0, ref.a)

    # ---- lateral: b0..b6 with load dependence ----
    al, fz_y = samples["alpha"][lat_rows], fz[lat_rows]
    fy_mag = -np.sign(al) * samples["fy"][lat_rows]
    scale_y = max(float(np.max(np.abs(fy_mag))), 1.0)
    b_ref = np.asarray(ref.b, dtype=float)
    bscale = np.where(np.abs(b_ref) > 1e-6, np.abs(b_ref), 1.0)

    def model_y(b):
        c = lateral_coefficients(b, fz_y)
        return magic_formula_of(np.abs(al), c.B, c.C, c.D, c.E)

    def res_y(q):
        with np.errstate(all="ignore"):
            r = (fy_mag - model_y(q * bscale)) / scale_y
        return np.where(np.isfinite(r), r, 1e3)

    ry = least_squares(res_y, b_ref / bscale, ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=20000)
    b = tuple(float(v) for v in ry.x * bscale)

    tire = dataclasses.replace(ref, a=a, b=b, nominal_load=fz0)
    try:
        mf = MagicFormulaTire(tire)
    except ValueError as e:
        raise ConfigError(f"{source}: the fitted longitudinal curve is invalid: {e}") from None
    peak_slip = float(minimize_scalar(lambda x: -float(mf.mu_x0(x)), bounds=(1e-4, 1.0), method="bounded",
                                      options={"xatol": 1e-10}).x)
    peak_alpha = float(minimize_scalar(lambda x: -float(mf.fy0_mag(x, fz0)), bounds=(1e-4, 1.0),
                                       method="bounded", options={"xatol": 1e-10}).x)
    if theta == "peaks":
        tire = dataclasses.replace(tire, theta_x=peak_slip, theta_y=peak_alpha)
    elif theta != "reference":
        raise ConfigError(f"theta must be 'reference' or 'peaks', got {theta!r}")
    long_res = rl.fun * scale_l
    lat_res = ry.fun * scale_y
    return FitResult(tire=tire, long_shape=shape, n_long=n_lon, n_lat=n_lat,
                     long_rms=float(np.sqrt(np.mean(long_res**2))), long_peak=float(np.max(np.abs(fx_l))),
                     lat_rms=float(np.sqrt(np.mean(lat_res**2))), lat_peak=float(np.max(np.abs(fy_mag))),
                     peak_slip=peak_slip, peak_alpha=peak_alpha)


def tire_toml(tire: TireParams, comment: str = "") -> str:
    """The [tire] section of a vehicle file (loadable by :func:`services.common.params.load_vehicle`)."""
    fmt = lambda v: repr(float(v))
    lines = []
    if comment:
        lines += [f"# {ln}" for ln in comment.splitlines()]
    lines += ["[tire]",
              f"a = [{', '.join(fmt(v) for v in tire.a)}]",
              f"b = [{', '.join(fmt(v) for v in tire.b)}]",
              f"nominal_load = {fmt(tire.nominal_load)}",
              f"theta_x = {fmt(tire.theta_x)}",
              f"theta_y = {fmt(tire.theta_y)}", ""]
    return "\n".join(lines)


def synthetic_samples(tire: TireParams, loads=(1000.0, 2000.0, 3000.0, 4000.0), n: int = 41,
                      slip_max: float = 0.6, alpha_max: float = 0.4, noise: float = 0.0,
                      seed: int = 0) -> dict[str, np.ndarray]:
    """Pure-slip samples made by the model itself (for tests and demos); ``noise`` = force std [N]."""
    mf = MagicFormulaTire(tire)
    rng = np.random.default_rng(seed)
    rows = []
    s = np.linspace(-slip_max, slip_max, n)
    s = s[s != 0]
    a = np.linspace(-alpha_max, alpha_max, n)
    a = a[a != 0]
    for fz in loads:
        fx = mf.fx0(s, fz)
        rows.append(np.column_stack([np.full_like(s, fz), s, np.zeros_like(s), fx, np.zeros_like(s)]))
        fy = -np.sign(a) * mf.fy0_mag(np.abs(a), fz)
        rows.append(np.column_stack([np.full_like(a, fz), np.zeros_like(a), a, np.zeros_like(a), fy]))
    m = np.vstack(rows)
    if noise > 0:
        m[:, 3] += np.where(m[:, 2] == 0, rng.normal(0, noise, len(m)), 0.0)
        m[:, 4] += np.where(m[:, 1] == 0, rng.normal(0, noise, len(m)), 0.0)
    return {c: m[:, i].copy() for i, c in enumerate(COLUMNS)}


def write_samples(path: str | Path, samples: dict[str, np.ndarray]) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    n = len(samples["fz"])
    with open(p, "w") as fh:
        fh.write(",".join(COLUMNS) + "\n")
        for k in range(n):
            fh.write(",".join(repr(float(samples[c][k])) for c in COLUMNS) + "\n")
