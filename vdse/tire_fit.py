"""Fit the estimator's tire model (:mod:`services.common.tire`) to pure-slip samples (``vdse fit-tire``).

Input: a table of pure-slip samples with columns ``fz, slip, alpha, fx, fy`` (SI: N, -, rad, N, N).
Longitudinal rows have ``alpha = 0``, lateral rows ``slip = 0`` (a row with both zero counts for both).

**Sign conventions.** The slip ratio is positive when driving, with F_x of its sign. The slip angle has
one of two conventions, stated by a header line ``# alpha_convention = vdse|iso`` (or ``--alpha-convention``):

* ``vdse`` (the project's, Eq. 7 of the paper): alpha = atan(v_y/v_x) - delta, F_y = -C_alpha alpha in
  the linear range;
* ``iso`` (ISO/Pacejka, many tire data sets and simulators): alpha = delta - atan(v_y/v_x), F_y =
  +C_alpha alpha.

The convention of the data is also *detected*: the sign of F_y against alpha over the small-angle rows
(|alpha| <= :data:`LINEAR_ALPHA`, or the smallest quarter of the angles). ISO data are converted
(alpha -> -alpha, F_y unchanged: both use y to the left) with a message, whether the file states ``iso``
or states nothing; data that contradict the stated convention are refused with an error naming both, as
are data whose sign cannot be told (fewer than 80 % of the small-angle rows agree) and F_x against the
slip ratio with the wrong sign (a braking-positive slip convention). Nothing is fitted with a sign wrong.

**Validity.** A longitudinal coefficient that ends on its search bound, a lateral curve that is invalid at
a sampled load (D <= 0, B C D <= 0, E >= 1, C outside (0, 2)) or a peak slip on the search limit is an
error (``allow_bound=True`` / ``--allow-bound``: a loud warning instead); a peak beyond the sampled range
is a warning (the curve is extrapolated there).

**Longitudinal.** The model is ``F_x = F_z * mu_x0(slip)`` with the Magic Formula shape B, C, E and the
friction coefficient D/F_z all evaluated at ``nominal_load`` (module docstring of :mod:`services.common.tire`). Only
that one curve matters, so of a0..a8 only four combinations are identifiable: B, C, D/F_z and E at the
nominal load. We fit those four (``scipy.optimize.least_squares`` on the residuals of the normalised force
F_x/F_z, so that every load weighs the same in that one curve: with data whose D/F_z falls with load, as
real tires', the fitted D/F_z is the mean over the sampled loads rather than biased to the heaviest) and
map them back
to Table-1 coefficients by keeping a1, a3, a5, a6, a7 at the reference values (the paper's Table 1 unless
another reference is given) and solving, with F_z0 the nominal load in kN:

* a0 = C
* a2 = (D/F_z * 1000 F_z0 - a1 F_z0^2) / F_z0          (so D(F_z0) = a1 F_z0^2 + a2 F_z0 [N])
* a4 = (B C D exp(-a5 F_z0) - a3 F_z0^2) / F_z0           (so B(F_z0) = (a3 F_z0^2 + a4 F_z0) e^{a5 F_z0} / (C D))
* a8 = E - a6 F_z0^2 - a7 F_z0                            (so E(F_z0) = a6 F_z0^2 + a7 F_z0 + a8)

The mapping is exact: the fitted tire's curve at the nominal load is the fitted (B, C, D/F_z, E) curve.

**Lateral.** ``|F_y| = Y_0(|alpha|; B, C, D, E)`` with the Table-1 load dependence
(C = b0, D = b1 F_z^2 + b2 F_z, BCD = b3 sin(2 arctan(F_z / b4)), E = b5 F_z + b6, F_z in kN). All seven
b0..b6 are fitted; they are identifiable from samples at three or more distinct loads. The fit uses
``-sign(alpha) fy`` after the convention check above (F_y opposite to alpha).

theta_x, theta_y (the peak slips of Eq. 38) are kept at the reference values by default; the fitted peak
slip ratio and peak slip angle (at the nominal load) are reported and can be used instead
(``theta="peaks"``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.common.params import ConfigError, TireParams
from services.common.tire import (MagicFormulaTire, curve_peak, lateral_coefficients, longitudinal_coefficients,
                                  magic_formula_of)

COLUMNS = ("fz", "slip", "alpha", "fx", "fy")
CONVENTIONS = ("vdse", "iso")
#: slip angles [rad] taken as the linear range for the sign check (at least the smallest quarter is used)
LINEAR_ALPHA = 0.05
#: slip ratios taken as the linear range for the sign check of F_x
LINEAR_SLIP = 0.03
#: fraction of the linear-range rows that must agree on a sign
SIGN_AGREEMENT = 0.8
#: header options a sample file may state (``# key = value`` before the column header)
OPTIONS = {"alpha_convention": CONVENTIONS}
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
    peak_mu_long: float = float("nan")   # fitted peak F_x/F_z (driving and braking: the curve is odd)
    peak_mu_lat: float = float("nan")    # fitted peak |F_y|/F_z at the nominal load
    alpha_convention: str = "vdse"       # the convention the data came in (converted to vdse if "iso")
    notes: tuple[str, ...] = ()          # what was detected and converted
    warnings: tuple[str, ...] = ()       # loud warnings (bounds with allow_bound, extrapolated peaks)
    data_peaks: dict = dataclasses.field(default_factory=dict)   # the samples' own peaks per direction

    @property
    def long_rel(self) -> float:
        return self.long_rms / self.long_peak if self.long_peak > 0 else float("nan")

    @property
    def lat_rel(self) -> float:
        return self.lat_rms / self.lat_peak if self.lat_peak > 0 else float("nan")


def read_options(path: str | Path) -> dict[str, str]:
    """Header options of a sample file: ``# key = value`` lines before the column header (:data:`OPTIONS`).

    An unknown value of a known key raises ConfigError; other comment lines are ignored."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{p}: file not found") from None
    out = {}
    for ln_no, ln in enumerate(text.splitlines(), start=1):
        st = ln.strip()
        if not st:
            continue
        if not st.startswith("#"):
            break
        body = st.lstrip("#").strip()
        if "=" not in body:
            continue
        key, _, val = (x.strip() for x in body.partition("="))
        if key in OPTIONS:
            val = val.strip("'\"")
            if val not in OPTIONS[key]:
                raise ConfigError(f"{p}: line {ln_no}: {key} must be one of {', '.join(OPTIONS[key])}, got {val!r}")
            out[key] = val
    return out


def read_samples(path: str | Path) -> dict[str, np.ndarray]:
    """Read the CSV of pure-slip samples; raises ConfigError naming missing columns or bad values.

    Header options (``# alpha_convention = ...``) are read by :func:`read_options`."""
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


def _linear_rows(x: np.ndarray, limit: float) -> np.ndarray:
    """Rows in the linear range: |x| <= limit, or the smallest quarter of |x| if that holds more."""
    ax = np.abs(x)
    q = np.quantile(ax, 0.25) if len(ax) else 0.0
    return (ax > 0) & (ax <= max(limit, q))


def detect_alpha_convention(alpha: np.ndarray, fy: np.ndarray) -> tuple[str | None, float, float]:
    """The slip-angle convention of lateral samples from the sign of F_y against alpha in the linear range.

    Returns (convention or None if undecided, fraction of the linear-range rows with F_y opposite to alpha
    (vdse), the largest |alpha| used [rad])."""
    m = _linear_rows(alpha, LINEAR_ALPHA) & (fy != 0)
    if not m.any():
        return None, float("nan"), 0.0
    frac = float(np.mean(fy[m] * alpha[m] < 0))
    amax = float(np.abs(alpha[m]).max())
    if frac >= SIGN_AGREEMENT:
        return "vdse", frac, amax
    if frac <= 1.0 - SIGN_AGREEMENT:
        return "iso", frac, amax
    return None, frac, amax


def apply_alpha_convention(samples: dict[str, np.ndarray], stated: str | None, source: str = "<samples>"):
    """Check the slip-angle (and slip-ratio) signs of the samples and return them in the vdse convention.

    Parameters
    ----------
    samples : dict of arrays
        Pure-slip samples (columns :data:`COLUMNS`).
    stated : {"vdse", "iso"} or None
        The convention the input states (None: not stated).
    source : str
        Name of the input for messages.

    Returns
    -------
    (dict of arrays, str, list of str)
        The samples in the vdse convention (a copy if converted), the convention the data came in, and
        the messages on what was detected or converted.

    Raises
    ------
    ConfigError
        The data contradict the stated convention, the sign cannot be told, or F_x has the wrong sign
        against the slip ratio.
    """
    if stated is not None and stated not in CONVENTIONS:
        raise ConfigError(f"{source}: alpha_convention must be one of {', '.join(CONVENTIONS)}, got {stated!r}")
    notes = []
    lon, lat, _ = _split(samples)
    sl = samples["slip"][lon]
    ml = _linear_rows(sl, LINEAR_SLIP) & (samples["fx"][lon] != 0)
    if ml.any():
        frac_x = float(np.mean(samples["fx"][lon][ml] * sl[ml] > 0))
        if frac_x < SIGN_AGREEMENT:
            raise ConfigError(
                f"{source}: F_x has the sign of the slip ratio in only {100 * frac_x:.0f} % of the rows with "
                f"|slip| <= {float(np.abs(sl[ml]).max()):.3g}: the slip ratio must be positive when driving "
                f"(F_x > 0), e.g. (omega R - v)/max(omega R, v); a braking-positive slip (SAE J670) must be "
                f"negated first")
    al, fy = samples["alpha"][lat], samples["fy"][lat]
    big = float(np.abs(al).max()) if len(al) else 0.0
    if big > np.pi / 2:
        raise ConfigError(f"{source}: slip angles up to {big:.3g}: beyond 90 deg; the column 'alpha' must be in rad")
    detected, frac, amax = detect_alpha_convention(al, fy)
    if detected is None:
        raise ConfigError(
            f"{source}: cannot tell the slip-angle convention from the data: F_y is opposite to alpha in "
            f"{100 * frac:.0f} % of the rows with |alpha| <= {amax:.3g} rad (vdse needs >= "
            f"{100 * SIGN_AGREEMENT:.0f} %, iso <= {100 * (1 - SIGN_AGREEMENT):.0f} %)")
    evidence = (f"F_y {'opposite to' if detected == 'vdse' else 'with the sign of'} alpha in "
                f"{100 * (frac if detected == 'vdse' else 1 - frac):.0f} % of the rows with |alpha| <= {amax:.3g} rad")
    if stated is not None and stated != detected:
        raise ConfigError(
            f"{source}: the input states alpha_convention = {stated}, but the data follow the "
            f"{detected.upper() if detected == 'iso' else detected} convention ({evidence}); fix the "
            f"header or the data (vdse: F_y = -C_alpha alpha, iso: F_y = +C_alpha alpha)")
    if detected == "iso":
        how = "stated" if stated == "iso" else "detected from the data, not stated"
        notes.append(f"slip angles in the ISO convention ({how}: {evidence}): converted to vdse, alpha -> -alpha"
                     + ("" if stated == "iso" else "; state it with '# alpha_convention = iso' or "
                        "--alpha-convention iso"))
        out = {k: np.array(v, dtype=float) for k, v in samples.items()}
        out["alpha"] = -out["alpha"]
        return out, "iso", notes
    notes.append(f"slip angles in the vdse convention ({'stated' if stated else 'detected'}: {evidence})")
    return samples, "vdse", notes


def _data_peaks(samples, lon_rows, lat_rows, fz0: float) -> dict:
    """The samples' own peaks |F|/F_z per direction (driving, braking, lateral +alpha and -alpha), at the
    sampled load nearest ``fz0``: {direction: (slip or alpha at the peak, peak |F|/F_z, F_z)}."""
    out = {}
    fz = samples["fz"]
    loads = np.unique(fz[lon_rows | lat_rows])
    near = loads[np.argmin(np.abs(loads - fz0))] if len(loads) else fz0
    lon_rows = lon_rows & (fz == near)
    lat_rows = lat_rows & (fz == near)
    for name, rows, x, f in (("driving", lon_rows & (samples["slip"] > 0), "slip", "fx"),
                             ("braking", lon_rows & (samples["slip"] < 0), "slip", "fx"),
                             ("lateral_pos", lat_rows & (samples["alpha"] > 0), "alpha", "fy"),
                             ("lateral_neg", lat_rows & (samples["alpha"] < 0), "alpha", "fy")):
        if rows.any():
            mu = np.abs(samples[f][rows]) / fz[rows]
            k = int(np.argmax(mu))
            out[name] = (float(samples[x][rows][k]), float(mu[k]), float(fz[rows][k]))
    return out


def fit_tire(samples: dict[str, np.ndarray], reference: TireParams | None = None,
             nominal_load: float | None = None, theta: str = "reference", source: str = "<samples>",
             alpha_convention: str | None = None, allow_bound: bool = False) -> FitResult:
    """Fit the longitudinal shape and the lateral b0..b6 to pure-slip samples (module docstring).

    Parameters
    ----------
    samples : dict of arrays
        Columns :data:`COLUMNS` (SI).
    reference : TireParams, optional
        Start values and the held a1, a3, a5, a6, a7 (default: the paper's Table 1).
    nominal_load : float, optional
        Load [N] of the longitudinal shape (default: the reference's).
    theta : {"reference", "peaks"}
        theta_x, theta_y from the reference or the fitted peak slips.
    source : str
        Name of the input for messages.
    alpha_convention : {"vdse", "iso"} or None
        The slip-angle convention the input states (None: not stated); see :func:`apply_alpha_convention`.
    allow_bound : bool
        A coefficient on its bound or an invalid curve is a warning instead of an error.

    Returns
    -------
    FitResult
    """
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
    samples, conv, notes = apply_alpha_convention(samples, alpha_convention, source)
    warnings: list[str] = []

    def problem(msg):
        if allow_bound:
            warnings.append(msg)
        else:
            raise ConfigError(f"{source}: {msg} (allow_bound / --allow-bound makes this a warning)")

    from scipy.optimize import least_squares    # here: every command's parser imports this module (~0.2 s)

    # ---- longitudinal: (B, C, D/Fz, E) at the nominal load ----
    s_l, fz_l, fx_l = samples["slip"][lon_rows], fz[lon_rows], samples["fx"][lon_rows]
    x0 = np.array(long_shape_of(dataclasses.replace(ref, nominal_load=fz0)))

    def res_l(p):       # in mu' = F_x/F_z: every load weighs the same in the one normalised curve
        B, C, dn, E = p
        return fx_l / fz_l - magic_formula_of(s_l, B, C, dn, E)

    lb = [1e-3, 0.1, 1e-3, -20.0]
    ub = [1e3, 3.0, 5.0, 0.999]
    x0 = np.clip(x0, np.array(lb) + 1e-9, np.array(ub) - 1e-9)
    rl = least_squares(res_l, x0, bounds=(lb, ub), x_scale=np.abs(x0) + 1e-3, ftol=1e-15, xtol=1e-15,
                       gtol=1e-15, max_nfev=20000)
    shape = tuple(float(v) for v in rl.x)
    for name, v, lo, hi in zip(("B", "C", "D/Fz", "E"), shape, lb, ub):
        span = hi - lo
        if v <= lo + 1e-6 * span or v >= hi - 1e-6 * span:
            problem(f"longitudinal {name} = {v:.6g} ended on its bound [{lo:g}, {hi:g}]: the Magic Formula "
                    f"does not describe these samples (slip in the wrong unit, not pure slip, or too few "
                    f"points around the peak?)")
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
    loads = np.unique(fz_y)
    cl = lateral_coefficients(b, loads)
    bcd = np.asarray(cl.B * cl.C * cl.D)
    bad = []
    if not 0.0 < b[0] < 2.0:
        bad.append(f"C = b0 = {b[0]:.4g} outside (0, 2)")
    if np.any(np.asarray(cl.D) <= 0):
        bad.append(f"D <= 0 at {', '.join(f'{f:g}' for f in loads[np.asarray(cl.D) <= 0])} N")
    if np.any(bcd <= 0):
        bad.append(f"cornering stiffness B C D <= 0 at {', '.join(f'{f:g}' for f in loads[bcd <= 0])} N")
    if np.any(np.asarray(cl.E) >= 1):
        bad.append(f"E >= 1 at {', '.join(f'{f:g}' for f in loads[np.asarray(cl.E) >= 1])} N")
    if bad:
        problem("the fitted lateral curve is invalid at sampled loads: " + "; ".join(bad))

    tire = dataclasses.replace(ref, a=a, b=b, nominal_load=fz0)
    try:
        mf = MagicFormulaTire(tire)
    except ValueError as e:
        raise ConfigError(f"{source}: the fitted longitudinal curve is invalid: {e}") from None
    peak_slip = mf.peak_slip()
    peak_alpha = curve_peak(lambda x: mf.fy0_mag(x, fz0))
    peak_mu_long = float(mf.mu_x0(peak_slip))
    peak_mu_lat = float(mf.fy0_mag(peak_alpha, fz0)) / fz0
    for what, pk, unit, data_max in (("peak slip ratio", peak_slip, "", float(np.abs(s_l).max())),
                                     ("peak slip angle", peak_alpha, " rad", float(np.abs(al).max()))):
        if pk >= 1.0 - 1e-6 or pk <= 1e-4 + 1e-9:
            problem(f"the fitted {what} {pk:.4g}{unit} is on the search limit [1e-4, 1]: the curve has no "
                    f"peak (wrong sign convention or unit?)")
        elif pk > data_max:
            warnings.append(f"the fitted {what} {pk:.4g}{unit} lies beyond the largest sampled one "
                            f"({data_max:.4g}{unit}): the curve is extrapolated there")
    if theta == "peaks":
        tire = dataclasses.replace(tire, theta_x=peak_slip, theta_y=peak_alpha)
    elif theta != "reference":
        raise ConfigError(f"theta must be 'reference' or 'peaks', got {theta!r}")
    long_res = rl.fun * fz_l
    lat_res = ry.fun * scale_y
    return FitResult(tire=tire, long_shape=shape, n_long=n_lon, n_lat=n_lat,
                     long_rms=float(np.sqrt(np.mean(long_res**2))), long_peak=float(np.max(np.abs(fx_l))),
                     lat_rms=float(np.sqrt(np.mean(lat_res**2))), lat_peak=float(np.max(np.abs(fy_mag))),
                     peak_slip=peak_slip, peak_alpha=peak_alpha, peak_mu_long=peak_mu_long,
                     peak_mu_lat=peak_mu_lat, alpha_convention=conv, notes=tuple(notes),
                     warnings=tuple(warnings), data_peaks=_data_peaks(samples, lon_rows, lat_rows, fz0))


def tire_toml(tire: TireParams, comment: str = "", vehicle=None) -> str:
    """A vehicle file (loadable by :func:`services.common.params.load_vehicle`): the [tire] section, after
    a [vehicle] section with every key of ``vehicle`` (a VehicleParams) if given."""
    fmt = lambda v: repr(float(v))
    lines = []
    if comment:
        lines += [f"# {ln}" for ln in comment.splitlines()]
    if vehicle is not None:
        lines += ["[vehicle]"] + [f"{f.name} = {fmt(getattr(vehicle, f.name))}"
                                  for f in dataclasses.fields(vehicle)] + [""]
    lines += ["[tire]",
              f"a = [{', '.join(fmt(v) for v in tire.a)}]",
              f"b = [{', '.join(fmt(v) for v in tire.b)}]",
              f"nominal_load = {fmt(tire.nominal_load)}",
              f"theta_x = {fmt(tire.theta_x)}",
              f"theta_y = {fmt(tire.theta_y)}",
              f"relaxation_length = {fmt(tire.relaxation_length)}", ""]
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


def write_samples(path: str | Path, samples: dict[str, np.ndarray], alpha_convention: str | None = None) -> None:
    """Write samples as CSV; with ``alpha_convention`` the header line ``# alpha_convention = ...`` first."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    n = len(samples["fz"])
    with open(p, "w") as fh:
        if alpha_convention is not None:
            fh.write(f"# alpha_convention = {alpha_convention}\n")
        fh.write(",".join(COLUMNS) + "\n")
        for k in range(n):
            fh.write(",".join(repr(float(samples[c][k])) for c in COLUMNS) + "\n")
