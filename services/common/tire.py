"""Magic Formula tire with similarity scaling and similarity-principle combined slip (Section 2.2).

Everything here broadcasts over numpy arrays, so one call serves four wheels, all cubature points,
or many vehicles at once.

Decisions (see also docs/decisions.md):

* **Table 1 across the load range.** Read literally (F_z in kN), the longitudinal curvature factor
  E(F_z) = a6 F_z^2 + a7 F_z + a8 is 0.93 at 2.000 kN but exceeds 1 (a non-monotonic, invalid curve)
  below ~1.995 kN and falls to -2 at 2.2 kN, where the peak moves to a slip of 0.05. The car's static
  loads (2.06-2.31 kN) sit exactly in that range. We therefore evaluate the longitudinal B, C, E *and*
  the friction coefficient D/F_z at a nominal load (``TireParams.nominal_load``, 2 kN) and let the force
  scale linearly with F_z: ``F_x0 = F_z * f_x(slip)``. This is the similarity principle's own premise
  (a load-independent normalised curve mu' = F/F_z), gives the paper's baseline constants within a few
  per cent (tests/test_tire.py), and keeps the curve valid at every load.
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
  printed ``Y_mu(mu0 lambda'/mu)`` would apply the scaling twice.
* **Signs.** Slip ratio positive when driving gives F_x of the same sign. Slip angle as in Eq. 7
  (alpha = direction of the wheel's velocity minus its heading, positive when the contact patch slides
  to the left) gives a lateral force of the opposite sign: F_y = -sign(alpha) |...|.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import TireParams

_EPS = 1e-9


def magic_formula(x, B, C, D, E):
    """Eq. 3: Y_0(x) = D sin{C arctan[B x - E (B x - arctan(B x))]}."""
    bx = B * x
    return D * np.sin(C * np.arctan(bx - E * (bx - np.arctan(bx))))


@dataclass(frozen=True)
class MFCoefficients:
    B: float | np.ndarray
    C: float | np.ndarray
    D: float | np.ndarray
    E: float | np.ndarray


def longitudinal_coefficients(a, fz_newton) -> MFCoefficients:
    """Table 1 longitudinal set at load ``fz_newton`` [N] (evaluated with F_z in kN; D in N).

    C = a0, D = a1 F_z^2 + a2 F_z, B = (a3 F_z^2 + a4 F_z) exp(a5 F_z) / (C D), E = a6 F_z^2 + a7 F_z + a8.
    """
    fz = np.asarray(fz_newton, dtype=float) / 1000.0
    C = a[0]
    D = a[1] * fz**2 + a[2] * fz
    bcd = (a[3] * fz**2 + a[4] * fz) * np.exp(a[5] * fz)
    B = bcd / (C * D)
    E = a[6] * fz**2 + a[7] * fz + a[8]
    return MFCoefficients(B, C, D, E)


def lateral_coefficients(b, fz_newton) -> MFCoefficients:
    """Table 1 lateral set: C = b0, D = b1 F_z^2 + b2 F_z, B = b3 sin[2 arctan(F_z/b4)]/(C D), E = b5 F_z + b6."""
    fz = np.maximum(np.asarray(fz_newton, dtype=float), 1.0) / 1000.0
    C = b[0]
    D = b[1] * fz**2 + b[2] * fz
    bcd = b[3] * np.sin(2.0 * np.arctan(fz / b[4]))
    B = bcd / (C * D)
    E = b[5] * fz + b[6]
    return MFCoefficients(B, C, D, E)


class MagicFormulaTire:
    """The estimator's tire: pure slip (Eq. 3), similarity scaling (Eq. 4), combined slip (Eq. 9)."""

    def __init__(self, params: TireParams | None = None):
        self.params = params or TireParams()
        p = self.params
        c = longitudinal_coefficients(p.a, p.nominal_load)
        if not (float(c.E) < 1.0 and float(c.D) > 0 and float(c.B) > 0):
            raise ValueError(f"longitudinal MF at nominal load {p.nominal_load} N is invalid: "
                             f"B={float(c.B):.4g}, D={float(c.D):.4g}, E={float(c.E):.4g} (need B, D > 0, E < 1)")
        # Normalised longitudinal curve mu'_0(lambda) = Y_0(lambda)/F_z, frozen at the nominal load.
        self._bx, self._cx, self._ex = float(c.B), float(c.C), float(c.E)
        self._dx_per_fz = float(c.D) / p.nominal_load
        self.theta = p.theta_x / p.theta_y

    # ---- pure slip, mu0 = 1 ----
    def mu_x0(self, slip):
        """Normalised pure longitudinal curve mu'_0(lambda) = F_x0/F_z at mu = 1 (odd in slip)."""
        return magic_formula(slip, self._bx, self._cx, self._dx_per_fz, self._ex)

    def fx0(self, slip, fz):
        """Pure longitudinal force at mu0 = 1 [N], Eq. 3 with the nominal-load shape (module docstring)."""
        return np.asarray(fz) * self.mu_x0(slip)

    def fy0_mag(self, alpha, fz):
        """Pure lateral force magnitude-form Y_0(alpha) at mu0 = 1 [N], Table 1 lateral set (odd in alpha)."""
        c = lateral_coefficients(self.params.b, fz)
        return magic_formula(alpha, c.B, c.C, c.D, c.E)

    # ---- similarity scaling ----
    @staticmethod
    def scaled(y0, x, mu, *args):
        """Eq. 4: Y_mu(x) = (mu/mu0) Y_0((mu0/mu) x) with mu0 = 1."""
        mu = np.maximum(mu, 1e-3)
        return mu * y0(x / mu, *args)

    # ---- combined slip ----
    def theoretical_slip(self, slip, alpha):
        """Normalised combined-slip quantities of Eq. 9 / Eq. 39.

        Returns (s, lambda_eq, alpha_eq, cos_eta, sin_eta) with
        s = sqrt(lambda^2 + theta^2 tan^2 alpha), lambda' = s/(1+|lambda|-s) (Eq. 39/46 with the sign
        correction of the module docstring), alpha' = arctan(s / ((1+|lambda|) theta)),
        cos eta = |lambda|/s, sin eta = theta |tan alpha| / s.
        """
        lam = np.abs(slip)
        ta = np.abs(np.tan(alpha))
        ty = self.theta * ta
        s = np.sqrt(lam**2 + ty**2)
        denom = np.maximum(1.0 + lam - s, 1e-3)
        lam_eq = s / denom
        alpha_eq = np.arctan(s / ((1.0 + lam) * self.theta))
        safe = np.where(s > _EPS, s, 1.0)
        cos_eta = np.where(s > _EPS, lam / safe, 1.0)
        sin_eta = np.where(s > _EPS, ty / safe, 0.0)
        return s, lam_eq, alpha_eq, cos_eta, sin_eta

    def combined_forces(self, slip, alpha, fz, mu):
        """Eq. 9: tire forces (F_x, F_y) [N] under combined slip on a road of peak friction mu."""
        fz = np.maximum(np.asarray(fz, dtype=float), 0.0)
        _, lam_eq, alpha_eq, cos_eta, sin_eta = self.theoretical_slip(slip, alpha)
        fx_star = self.scaled(self.fx0, lam_eq, mu, fz)
        fy_star = self.scaled(self.fy0_mag, alpha_eq, mu, fz)
        fx = np.sign(slip) * fx_star * cos_eta
        fy = -np.sign(alpha) * fy_star * sin_eta
        return fx, fy

    def lateral_force(self, slip, alpha, fz, mu):
        """F_y alone of :meth:`combined_forces` (the state filter's lateral model, Eq. 17-18)."""
        fz = np.maximum(np.asarray(fz, dtype=float), 0.0)
        _, _, alpha_eq, _, sin_eta = self.theoretical_slip(slip, alpha)
        return -np.sign(alpha) * self.scaled(self.fy0_mag, alpha_eq, mu, fz) * sin_eta

    # ---- quantities for the similarity principle (Section 4.2) ----
    def equivalent_slip(self, slip, alpha):
        """Eq. 46: equivalent longitudinal slip ratio lambda' of the measured (lambda, alpha)."""
        return self.theoretical_slip(slip, alpha)[1]

    def equivalent_utilization(self, slip, alpha, fx, fz):
        """Eq. 47: mu'_utilize = (s/|lambda|) |F_x| / F_z (= |F*_X|/F_z, Eq. 41-43)."""
        s, _, _, cos_eta, _ = self.theoretical_slip(slip, alpha)
        return np.abs(fx) / (np.maximum(cos_eta, 1e-6) * np.maximum(fz, 1.0))
