"""The PLANT's tire (not the estimator's): Magic Formula pure slip from the Table-1 normalised curves,
a load sensitivity of its own, similarity scaling with the road mu under each contact patch, and
Pacejka-style combined-slip weighting functions instead of the paper's Eq. 9.

References
----------
* Pacejka, H.B., *Tire and Vehicle Dynamics*, 2nd ed. (2006), Sec. 4.3.2 (Magic Formula, pure slip) and
  Sec. 4.3.2 Eqs. (4.E50)-(4.E67) (MF-Tyre combined slip: weighting functions G_xalpha, G_ykappa).
* Chen et al. 2022, Eq. 3 (MF), Eq. 4 (similarity scaling), Table 1 (coefficients).

Decisions
---------
* Longitudinal: the B, C, E shape of Table 1 is frozen at the nominal load (2 kN) exactly as in
  :mod:`services.common.tire` (Table 1's E(F_z) is invalid away from 2 kN). The friction coefficient
  D/F_z gets a mild load sensitivity of its own: D/F_z = mu_x,nom (1 + p_dx1 dfz), dfz = (F_z-F_z0)/F_z0,
  with p_dx1 = -0.04 (4 % less grip per 100 % more load, a typical MF-Tyre p_Dx2-like value). The
  slip stiffness therefore scales as F_z (1 + p_dx1 dfz) as well.
* Lateral: Table 1 literally (slip angle in rad), with its own load dependence of D and of the
  cornering stiffness b3 sin(2 atan(F_z/b4)).
* Similarity: the whole combined model is scaled, F(kappa, alpha; mu) = mu F(kappa/mu, alpha/mu; 1),
  so that ``true_mu`` keeps its meaning (F ~ mu F0(slip/mu)) under combined slip as well.
* Combined slip (MF-Tyre, Pacejka 2006 Eq. 4.E51-4.E67, camber and shifts omitted):
  G_xalpha = cos(C_xa arctan(B_xa alpha)),  B_xa = r_Bx1 cos(arctan(r_Bx2 kappa)),
  G_ykappa = cos(C_yk arctan(B_yk kappa)),  B_yk = r_By1 cos(arctan(r_By2 alpha)),
  F_x = G_xalpha F_x0, F_y = G_ykappa F_y0. Coefficients are Pacejka's 205/60R15 example values.
* Signs: F_x has the sign of kappa; alpha > 0 gives F_y < 0 (project convention).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.common.params import TireParams
from services.common.tire import longitudinal_coefficients


def _rng(lo=None, hi=None, *, lo_open=False):
    return {"lo": lo, "hi": hi, "lo_open": lo_open}


@dataclass(frozen=True)
class PlantTireParams:
    """Plant-tire extras on top of Table 1 (the [plant_tire] section of a scenario may override them)."""

    p_dx1: float = field(default=-0.04, metadata=_rng(-0.5, 0.5))       # load sensitivity of D_x/F_z [-]
    r_bx1: float = field(default=13.05, metadata=_rng(0.0, 100.0))     # G_xalpha: B_xa = r_bx1 cos(atan(r_bx2 kappa))
    r_bx2: float = field(default=9.72, metadata=_rng(0.0, 100.0))
    r_cx1: float = field(default=1.059, metadata=_rng(0.0, 2.0))
    r_by1: float = field(default=10.62, metadata=_rng(0.0, 100.0))     # G_ykappa: B_yk = r_by1 cos(atan(r_by2 alpha))
    r_by2: float = field(default=7.82, metadata=_rng(0.0, 100.0))
    r_cy1: float = field(default=1.0587, metadata=_rng(0.0, 2.0))
    min_mu: float = field(default=0.02, metadata=_rng(1e-4, 1.0))      # floor of the road mu in the scaling


class PlantTire:
    """Vectorised (4 wheels, or any shape) plant tire: :meth:`forces` (kappa, alpha, F_z, mu) -> (F_x, F_y)."""

    def __init__(self, tire: TireParams | None = None, extra: PlantTireParams | None = None):
        self.tire = tire or TireParams()
        self.extra = extra or PlantTireParams()
        p = self.tire
        c = longitudinal_coefficients(p.a, p.nominal_load)
        self.fz0 = float(p.nominal_load)
        self.bx, self.cx, self.ex = float(c.B), float(c.C), float(c.E)
        self.mux_nom = float(c.D) / self.fz0
        b = p.b
        self._b = tuple(float(v) for v in b)

    def forces(self, kappa, alpha, fz, mu):
        """Combined-slip forces [N]. kappa: slip ratio (+ driving), alpha: slip angle [rad], fz [N], mu [-]."""
        e = self.extra
        mu = np.maximum(mu, e.min_mu)
        fz = np.maximum(fz, 0.0)
        kn = kappa / mu
        an = alpha / mu
        # --- longitudinal pure slip, nominal-load shape, own load sensitivity on D/F_z ---
        dfz = (fz - self.fz0) / self.fz0
        dx = fz * self.mux_nom * (1.0 + e.p_dx1 * dfz)
        bx = self.bx * kn
        fx0 = dx * np.sin(self.cx * np.arctan(bx - self.ex * (bx - np.arctan(bx))))
        # --- lateral pure slip, Table 1 literally (F_z in kN) ---
        b0, b1, b2, b3, b4, b5, b6 = self._b
        fzk = np.maximum(fz, 1.0) * 1e-3
        dy = (b1 * fzk + b2) * fzk
        by = b3 * np.sin(2.0 * np.arctan(fzk / b4)) / (b0 * dy) * an
        ey = b5 * fzk + b6
        fy0 = -dy * np.sin(b0 * np.arctan(by - ey * (by - np.arctan(by))))
        # --- MF-Tyre combined-slip weighting functions ---
        bxa = e.r_bx1 * np.cos(np.arctan(e.r_bx2 * kn))
        gxa = np.cos(e.r_cx1 * np.arctan(bxa * an))
        byk = e.r_by1 * np.cos(np.arctan(e.r_by2 * an))
        gyk = np.cos(e.r_cy1 * np.arctan(byk * kn))
        return mu * fx0 * gxa, mu * fy0 * gyk

    def forces_scalar(self, kappa: float, alpha: float, fz: float, mu: float):
        """:meth:`forces` for one wheel with Python floats (the plant's hot loop; ~5x faster than numpy
        on 4-element arrays). Must agree with :meth:`forces` (tests/test_sensor_sim.py)."""
        e = self.extra
        if mu < e.min_mu:
            mu = e.min_mu
        if fz < 0.0:
            fz = 0.0
        kn = kappa / mu
        an = alpha / mu
        dx = fz * self.mux_nom * (1.0 + e.p_dx1 * (fz - self.fz0) / self.fz0)
        bx = self.bx * kn
        fx0 = dx * math.sin(self.cx * math.atan(bx - self.ex * (bx - math.atan(bx))))
        b0, b1, b2, b3, b4, b5, b6 = self._b
        fzk = (fz if fz > 1.0 else 1.0) * 1e-3
        dy = (b1 * fzk + b2) * fzk
        by = b3 * math.sin(2.0 * math.atan(fzk / b4)) / (b0 * dy) * an
        ey = b5 * fzk + b6
        fy0 = -dy * math.sin(b0 * math.atan(by - ey * (by - math.atan(by))))
        bxa = e.r_bx1 * math.cos(math.atan(e.r_bx2 * kn))
        gxa = math.cos(e.r_cx1 * math.atan(bxa * an))
        byk = e.r_by1 * math.cos(math.atan(e.r_by2 * an))
        gyk = math.cos(e.r_cy1 * math.atan(byk * kn))
        return mu * fx0 * gxa, mu * fy0 * gyk
