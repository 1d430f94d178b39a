"""Magic Formula tire with similarity scaling and similarity-principle combined slip (Section 2.2), as
compiled kernels on scalars, plus :class:`MagicFormulaTire`, the same kernels over numpy arrays for start-up
work (the similarity baseline, fits, figures).

The kernels take the tire record :data:`TIRE` (from :func:`tire_record`): Table 1's coefficients and the
longitudinal shape frozen at the nominal load (see below).

Decisions (see also docs/decisions.md):

* **Table 1 across the load range.** Read literally (F_z in kN), the longitudinal curvature factor
  E(F_z) = a6 F_z^2 + a7 F_z + a8 is 0.93 at 2.000 kN but exceeds 1 (a non-monotonic, invalid curve)
  below ~1.995 kN and falls to -2 at 2.2 kN, where the peak moves to a slip of 0.05. The paper car's static
  loads (1.9-2.1 kN) sit exactly in that range. We therefore evaluate the longitudinal B, C, E *and*
  the friction coefficient D/F_z at a nominal load (``TireParams.nominal_load``, 2 kN) and let the force
  scale linearly with F_z: ``F_x0 = F_z * mu_x0(slip)``. This is the similarity principle's own premise
  (a load-independent normalised curve mu' = F/F_z), gives the paper's baseline constants within a few
  per cent (tests/test_mu_sp.py), and keeps the curve valid at every load.
  The lateral set (Table 1, b0..b6) is well behaved with the slip angle in rad and is used literally,
  with its load dependence (cornering stiffness ~30 kN/rad at 2 kN).
* **Eq. 9 as printed** maps the theoretical slip back with ``sigma/(1+sigma)``, which would not reduce to
  the pure-slip curve at alpha = 0 (it gives lambda/(1+2 lambda)). The PDF lost a minus sign: the
  similarity method (Pacejka, *Tire and Vehicle Dynamics*, Sec. 4.3.2) inverts ``sigma = k/(1+k)`` as
  ``k = sigma/(1-sigma)``. We use the inverse, so the combined model is exact in pure slip.
  Eq. 39 and Eq. 46 inherit the same correction: lambda' = s / (1 + |lambda| - s).
* **Lateral theoretical slip** uses tan(alpha) (Pacejka) rather than alpha, so that alpha' = alpha in
  pure side slip (alpha' = arctan(sigma*_total sigma_Ymax) in Eq. 9). The two differ by <0.4 % below 0.1 rad.
* **Ratio of peak slips.** sigma_Xmax / sigma_Ymax = theta = theta_X / theta_Y (Eq. 38-39); only the ratio
  enters the combined model.
* **Eq. 4 and Eq. 9.** F*_X = Y_mu(lambda') with Y_mu(x) = (mu/mu0) Y_0((mu0/mu) x), mu0 = 1. The
  printed ``Y_mu(mu0 lambda'/mu)`` would apply the scaling twice. mu is held at >= :data:`MU_EPS`.
* **Signs.** Slip ratio positive when driving gives F_x of the same sign. Slip angle as in Eq. 7
  (alpha = direction of the wheel's velocity minus its heading, positive when the contact patch slides
  to the left) gives a lateral force of the opposite sign: F_y = -sign(alpha) |...|.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .jit import njit, ufunc
from .layout import config_dtype, pack_config
from .params import TireParams

#: Below this theoretical slip the combined-slip direction (cos eta, sin eta) is taken as pure longitudinal.
SLIP_EPS = 1e-9
#: Smallest peak friction the similarity scaling divides by.
MU_EPS = 1e-3

#: Points of the tire record's inverse table of the normalised curve (:func:`pure_slip_of_utilization`).
INVERSE_POINTS = 129
#: Points of the grid on which :func:`curve_peak` brackets the curve's maximum (a spacing of 1e-3 in slip).
PEAK_GRID = 1000

#: The record type of :class:`TireParams` plus the longitudinal shape at the nominal load
#: (``bx``, ``cx``, ``dx_per_fz``, ``ex``), the peak-slip ratio ``theta`` = theta_X / theta_Y, the peak of
#: the normalised curve (``peak_slip``, ``peak_mu``) and its inverse on the rising branch, ``inverse_slip``[k]
#: = the slip x with mu'_0(x) = peak_mu (1 - q_k^2), q_k = k / (INVERSE_POINTS - 1) (in q the inverse is
#: smooth up to the peak, where the slip's derivative in mu'_0 is infinite).
TIRE = config_dtype(TireParams, extra=("bx", "cx", "dx_per_fz", "ex", "theta", "peak_slip", "peak_mu",
                                       ("inverse_slip", (INVERSE_POINTS,))))


@njit
def magic_formula(x, B, C, D, E):
    """Eq. 3: Y_0(x) = D sin{C arctan[B x - E (B x - arctan(B x))]}."""
    bx = B * x
    return D * math.sin(C * math.atan(bx - E * (bx - math.atan(bx))))


@njit
def longitudinal_shape(a, fz):
    """Table 1 longitudinal set at load ``fz`` [N] (evaluated with F_z in kN; D in N).

    C = a0, D = a1 F_z^2 + a2 F_z, B = (a3 F_z^2 + a4 F_z) exp(a5 F_z) / (C D), E = a6 F_z^2 + a7 F_z + a8.
    Returns (B, C, D, E).
    """
    f = fz / 1000.0
    C = a[0]
    D = a[1] * f**2 + a[2] * f
    bcd = (a[3] * f**2 + a[4] * f) * math.exp(a[5] * f)
    return bcd / (C * D), C, D, a[6] * f**2 + a[7] * f + a[8]


@njit
def lateral_shape(b, fz):
    """Table 1 lateral set at load ``fz`` [N], held at >= 1 N: C = b0, D = b1 F_z^2 + b2 F_z,
    B = b3 sin[2 arctan(F_z/b4)]/(C D), E = b5 F_z + b6 (F_z in kN). Returns (B, C, D, E)."""
    f = max(fz, 1.0) / 1000.0
    D = b[1] * (f * f) + b[2] * f
    bcd = b[3] * math.sin(2.0 * math.atan(f / b[4]))
    return bcd / (b[0] * D), b[0], D, b[5] * f + b[6]


@njit
def magic_formula_slope(x, B, C, D, E):
    """dY_0/dx of Eq. 3 (:func:`magic_formula`)."""
    bx = B * x
    phi = bx - E * (bx - math.atan(bx))
    dphi = B - E * (B - B / (1.0 + bx * bx))
    return D * math.cos(C * math.atan(phi)) * C / (1.0 + phi * phi) * dphi


@njit
def mu_x0(tire, u):
    """The normalised pure longitudinal curve mu'_0(lambda) = F_x0/F_z at mu = 1 (odd in slip), frozen at
    the nominal load (module docstring); Eq. 44's baseline curve."""
    return magic_formula(u, tire.bx, tire.cx, tire.dx_per_fz, tire.ex)


@njit
def pure_slip_of_utilization(tire, utilization, mu):
    """The slip ratio |lambda| at which the tire carries F_x = ``utilization`` F_z in pure slip on a road of
    peak friction ``mu``: the inverse of Eq. 4 on the rising branch of the normalised curve,
    lambda = mu x with mu'_0(x) = utilization / mu (x in [0, ``tire.peak_slip``]); mu ``tire.peak_slip``
    where the force reaches the road's peak or beyond it (the slip is then only bounded below). From the
    record's inverse table (linear in q = sqrt(1 - mu'_0 / peak_mu)), polished by two Newton steps kept
    between the table's neighbours.

    Parameters
    ----------
    tire : record of :data:`TIRE`
    utilization : float
        |F_x| / F_z [-].
    mu : float
        Peak friction (held at >= MU_EPS).

    Returns
    -------
    float
        |lambda| [-], within 1e-9 of the curve's slip (tests/test_explained_slip.py).
    """
    mu_s = max(mu, MU_EPS)
    y = abs(utilization) / mu_s
    if y >= tire.peak_mu:
        return mu_s * tire.peak_slip
    q = math.sqrt(1.0 - y / tire.peak_mu) * (INVERSE_POINTS - 1)
    k = min(int(q), INVERSE_POINTS - 2)
    f = q - k
    hi = tire.inverse_slip[k]           # q grows as the slip falls: entry k is the larger slip
    lo = tire.inverse_slip[k + 1]
    x = hi + f * (lo - hi)
    for _ in range(2):
        d = magic_formula_slope(x, tire.bx, tire.cx, tire.dx_per_fz, tire.ex)
        if d <= 0.0:
            break
        xn = x - (mu_x0(tire, x) - y) / d
        if not (lo <= xn <= hi):
            break
        x = xn
    return mu_s * x


@njit
def theoretical_slip(theta, slip, tan_alpha):
    """Normalised combined-slip quantities of Eq. 9 / Eq. 39 / Eq. 46.

    Parameters
    ----------
    theta : float
        theta_X / theta_Y.
    slip, tan_alpha : float
        Slip ratio and tan of the slip angle.

    Returns
    -------
    (s, lambda_eq, alpha_eq, cos_eta, sin_eta)
        s = sqrt(lambda^2 + theta^2 tan^2 alpha); lambda' = s/(1+|lambda|-s) (the inverse of the module
        docstring, denominator held at >= 1e-3); alpha' = arctan(s / ((1+|lambda|) theta));
        cos eta = |lambda|/s, sin eta = theta |tan alpha|/s (1 and 0 below SLIP_EPS).
    """
    lam = abs(slip)
    ty = theta * abs(tan_alpha)
    s = math.sqrt(lam * lam + ty * ty)
    lam_eq = s / max(1.0 + lam - s, 1e-3)
    alpha_eq = math.atan(s / ((1.0 + lam) * theta))
    if s > SLIP_EPS:
        return s, lam_eq, alpha_eq, lam / s, ty / s
    return s, lam_eq, alpha_eq, 1.0, 0.0


@njit
def sign(x):
    """-1, 0 or +1 (and nan for nan), as numpy's sign."""
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return x


@njit
def lateral_force(theta, B, C, D, E, slip, tan_alpha, mu):
    """Eq. 9, the lateral force of the combined model [N]: F_y = -sign(alpha) Y_mu(alpha') sin(eta), with
    Y_mu(x) = mu Y_0(x / mu) (Eq. 4) of the lateral curve (B, C, D, E) at this wheel's load.

    Parameters
    ----------
    theta : float
        theta_X / theta_Y.
    B, C, D, E : float
        The lateral Magic Formula at the wheel's F_z (:func:`lateral_shape`).
    slip, tan_alpha : float
        Slip ratio and tan of the slip angle.
    mu : float
        Peak friction (held at >= MU_EPS).

    Returns
    -------
    float
        F_y [N].
    """
    mu_s = max(mu, MU_EPS)
    _, _, alpha_eq, _, sin_eta = theoretical_slip(theta, slip, tan_alpha)
    return -sign(tan_alpha) * (mu_s * magic_formula(alpha_eq / mu_s, B, C, D, E)) * sin_eta


@njit
def longitudinal_force(tire, slip, tan_alpha, fz, mu):
    """Eq. 9, the longitudinal force of the combined model [N]: F_x = sign(lambda) F_z mu mu'_0(lambda'/mu)
    cos(eta) (Eq. 4 on the normalised curve)."""
    mu_s = max(mu, MU_EPS)
    _, lam_eq, _, cos_eta, _ = theoretical_slip(tire.theta, slip, tan_alpha)
    return sign(slip) * (mu_s * (max(fz, 0.0) * mu_x0(tire, lam_eq / mu_s))) * cos_eta


@njit
def equivalent_utilization(cos_eta, fx, fz):
    """Eq. 47: mu'_utilize = |F_x| / (cos(eta) F_z) (= |F*_X|/F_z, Eq. 41-43), cos eta and F_z held at
    >= 1e-6 and 1 N."""
    return abs(fx) / (max(cos_eta, 1e-6) * max(fz, 1.0))


def tire_record(p: TireParams) -> np.ndarray:
    """The kernels' tire record of ``p``, with the longitudinal shape at the nominal load (shape (1,)).

    Parameters
    ----------
    p : TireParams

    Returns
    -------
    numpy.ndarray
        A record of :data:`TIRE`.

    Raises
    ------
    ValueError
        When the longitudinal curve at the nominal load is not a valid Magic Formula (B, D > 0, E < 1).
    """
    a = np.asarray(p.a, dtype=float)
    B, C, D, E = longitudinal_shape(a, float(p.nominal_load))
    if not (E < 1.0 and D > 0 and B > 0):
        raise ValueError(f"longitudinal MF at nominal load {p.nominal_load} N is invalid: "
                         f"B={B:.4g}, D={D:.4g}, E={E:.4g} (need B, D > 0, E < 1)")
    dpf = D / p.nominal_load
    peak_slip = _peak_slip(B, C, dpf, E)
    peak_mu = magic_formula(peak_slip, B, C, dpf, E)
    return pack_config(TIRE, p, bx=B, cx=C, dx_per_fz=dpf, ex=E, theta=p.theta_x / p.theta_y, peak_slip=peak_slip,
                       peak_mu=peak_mu, inverse_slip=_inverse_table(B, C, dpf, E, peak_slip, peak_mu))


def curve_peak(f, lo: float = 1e-4, hi: float = 1.0) -> float:
    """The argument of the maximum of a tire curve ``f`` on [lo, hi]: the best point of a grid of PEAK_GRID
    points, then a golden-section search of the interval between its neighbours, to 1e-10 (numpy only:
    scipy's import costs a stage ~0.2 s of its start).

    Parameters
    ----------
    f : callable
        The curve, on arrays and on scalars (e.g. :data:`magic_formula_of` at fixed coefficients).
    lo, hi : float
        The interval searched (slip ratio, or slip angle [rad]).

    Returns
    -------
    float
    """
    x = np.linspace(lo, hi, PEAK_GRID)
    k = int(np.argmax(f(x)))
    a, b = float(x[max(k - 1, 0)]), float(x[min(k + 1, PEAK_GRID - 1)])
    g = 0.5 * (math.sqrt(5.0) - 1.0)
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = float(f(c)), float(f(d))
    while b - a > 1e-10:
        if fc >= fd:                  # the maximum is in [a, d]
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = float(f(c))
        else:                         # ... in [c, b]
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = float(f(d))
    return 0.5 * (a + b)


def _peak_slip(B, C, D, E) -> float:
    """The slip of the maximum of the curve (B, C, D, E) on [1e-4, 1] (:func:`curve_peak`)."""
    return curve_peak(lambda x: magic_formula_of(x, B, C, D, E))


def _inverse_table(B, C, D, E, peak_slip, peak_mu) -> np.ndarray:
    """``TIRE.inverse_slip``: the rising branch's slip at mu'_0 = peak_mu (1 - q^2) on INVERSE_POINTS q in
    [0, 1], by bisection (60 halvings of [0, peak_slip], all points at once)."""
    target = peak_mu * (1.0 - np.linspace(0.0, 1.0, INVERSE_POINTS) ** 2)
    lo = np.zeros(INVERSE_POINTS)
    hi = np.full(INVERSE_POINTS, peak_slip)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        above = magic_formula_of(mid, B, C, D, E) > target
        hi = np.where(above, mid, hi)
        lo = np.where(above, lo, mid)
    out = 0.5 * (lo + hi)
    out[0], out[-1] = peak_slip, 0.0
    return out


#: :func:`magic_formula` over arrays.
magic_formula_of = ufunc(magic_formula, 5)


@dataclass(frozen=True)
class MFCoefficients:
    """Magic Formula coefficients (floats or arrays)."""

    B: float | np.ndarray
    C: float | np.ndarray
    D: float | np.ndarray
    E: float | np.ndarray


def longitudinal_coefficients(a, fz_newton) -> MFCoefficients:
    """:func:`longitudinal_shape` at a load or an array of loads [N]."""
    a = np.asarray(a, dtype=float)
    out = np.vectorize(lambda f: longitudinal_shape(a, float(f)), otypes=[float] * 4)(fz_newton)
    return MFCoefficients(*out)


def lateral_coefficients(b, fz_newton) -> MFCoefficients:
    """:func:`lateral_shape` at a load or an array of loads [N]."""
    b = np.asarray(b, dtype=float)
    out = np.vectorize(lambda f: lateral_shape(b, float(f)), otypes=[float] * 4)(fz_newton)
    return MFCoefficients(*out)


class MagicFormulaTire:
    """The estimator's tire over numpy arrays (start-up work, fits, figures): the kernels of this module
    broadcast with ``np.vectorize``; the kernels themselves are the implementation.

    Parameters
    ----------
    params : TireParams, optional
        Default: Table 1.
    """

    def __init__(self, params: TireParams | None = None):
        self.params = params or TireParams()
        self.record = tire_record(self.params)
        self.theta = float(self.record[0]["theta"])
        rec = self.record[0]
        self.longitudinal = MFCoefficients(float(rec["bx"]), float(rec["cx"]), float(rec["dx_per_fz"]),
                                           float(rec["ex"]))
        b = np.asarray(self.params.b, dtype=float)
        self._theoretical = np.vectorize(lambda s, t: theoretical_slip(self.theta, s, t), otypes=[float] * 5)
        self._fx = np.vectorize(lambda s, t, fz, mu: longitudinal_force(rec, s, t, fz, mu), otypes=[float])
        self._fy = np.vectorize(lambda s, t, fz, mu: lateral_force(self.theta, *lateral_shape(b, fz), s, t, mu),
                                otypes=[float])

    def mu_x0(self, slip):
        """Normalised pure longitudinal curve mu'_0(lambda) = F_x0/F_z at mu = 1 (:func:`mu_x0`)."""
        c = self.longitudinal
        return magic_formula_of(slip, c.B, c.C, c.D, c.E)

    def peak_slip(self) -> float:
        """The slip of the maximum of :meth:`mu_x0` (the record's ``peak_slip``: a grid and a golden-section
        search on [1e-4, 1], to 1e-10).

        Returns
        -------
        float
            lambda at the peak of the normalised curve [-].
        """
        return float(self.record[0]["peak_slip"])

    def fx0(self, slip, fz):
        """Pure longitudinal force at mu = 1 [N]: F_z mu'_0(lambda)."""
        return np.asarray(fz) * self.mu_x0(slip)

    def fy0_mag(self, alpha, fz):
        """Pure lateral curve Y_0(alpha) at mu = 1 and load fz [N] (odd in alpha)."""
        c = lateral_coefficients(self.params.b, fz)
        return magic_formula_of(alpha, c.B, c.C, c.D, c.E)

    def theoretical_slip(self, slip, alpha):
        """:func:`theoretical_slip` of slip ratios and slip angles [rad]: (s, lambda', alpha', cos eta, sin eta)."""
        return self._theoretical(slip, np.tan(alpha))

    def combined_forces(self, slip, alpha, fz, mu):
        """Eq. 9: (F_x, F_y) [N] under combined slip on a road of peak friction mu."""
        t = np.tan(alpha)
        return self._fx(slip, t, fz, mu), self._fy(slip, t, fz, mu)

    def equivalent_slip(self, slip, alpha):
        """Eq. 46: the equivalent longitudinal slip ratio lambda' of (lambda, alpha)."""
        return self.theoretical_slip(slip, alpha)[1]

    def equivalent_utilization(self, slip, alpha, fx, fz):
        """Eq. 47: mu'_utilize of the force fx at (lambda, alpha)."""
        cos_eta = self.theoretical_slip(slip, alpha)[3]
        return np.vectorize(equivalent_utilization, otypes=[float])(cos_eta, fx, fz)
