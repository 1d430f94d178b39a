"""The vehicle PLANT: a 27-state model richer than the estimator's 7-DOF model (vdse/vehicle.py).

States (vector ``x``, see :data:`IDX`): world pose X, Y, psi; body velocities v_x, v_y, yaw rate r;
sprung-mass roll phi, phi' and pitch theta, theta'; four wheel spins omega_i; four longitudinal and four
lateral contact-patch deflections u_i, y_i (tire relaxation); four actuator torques T_i (first-order lag);
the odometer.

Equations (ISO axes, x forward, y left, z up; wheels fl, fr, rl, rr; front wheels steered by delta):

* Planar body (Newton-Euler in the body frame)::

    m (v_x' - r v_y) = sum_i F_xb,i - F_aero,   F_aero = 1/2 rho C_d A v_x |v_x|
    m (v_y' + r v_x) = sum_i F_yb,i
    I_z r'          = sum_i (x_i F_yb,i - y_i F_xb,i)

  with (F_xb, F_yb) the tire forces rotated by the steer angle. The IMU reads a_x = v_x' - r v_y and
  a_y = v_y' + r v_x (no gravity, no roll-induced components: project convention).
* Sprung mass roll and pitch (spring-damper about the roll / pitch axes, Milliken & Milliken,
  *Race Car Vehicle Dynamics*, ch. 16 and 18)::

    I_xx phi''   = m_s a_y h_r + m_s g h_r sin(phi)   - K_phi phi     - C_phi phi'
    I_yy theta'' = -m_s a_x h_p + m_s g h_p sin(theta) - K_theta theta - C_theta theta'

  phi > 0: right side down; theta > 0: nose down. h_r, h_p = sprung-CG height above the roll / pitch
  centre. The sprung CG height h_s follows from the vehicle's total CG height h:
  m h = m_s h_s + m_u R.
* Dynamic wheel loads: static share + elastic transfer through the suspension (spring and damper
  moments of the roll / pitch modes) + geometric transfer through the roll / pitch centres +
  unsprung-mass transfer::

    dF_axle,lat = [eps_a (K_phi phi + C_phi phi') + m_s,a a_y h_rc + m_u,a a_y R] / B_w  (to the right side)
    dF_front    = [K_theta theta + C_theta theta' - (m_s h_pc + m_u R) a_x] / L       (per axle, halved per wheel)

  In steady state the totals are m a_y h / B_w and m a_x h / L, as in the quasi-static Eq. 8. The
  accelerations in the geometric terms and in the roll/pitch equations are those of the previous
  sub-step (1 ms), which breaks the algebraic loop F_z -> F -> a -> F_z.
* Tire transient slip (single-contact-point model with carcass damping, Pacejka 2006, Sec. 7.2)::

    u' = (omega R - v_xw) - |v_xw| u / sigma_k,      kappa' = (u + tau_x u') / sigma_k
    y' = v_yw - |v_xw| y / sigma_a,                  tan alpha' = (y + tau_y y') / sigma_a

  so the slip lags the kinematic slip with the speed-dependent time constant sigma/|v_x| and the tire
  acts as a damped spring at standstill (no singularity at v = 0). kappa' is the SAE slip (denominator
  |v|); it is mapped to the project's slip (omega R - v)/max(omega R, v) for driving (k/(1+k)) before
  entering the tire, so that in steady state the force is a function of exactly the logged slip.
* Wheel spin::

    I_w omega' = T_app - F_x R - f_roll F_z R tanh(omega / 0.5)

  T_app = T for drive; a braking torque (T < 0) is a friction torque: T_app = T tanh(omega/omega_b), so
  a locked wheel does not spin backwards.
* Actuator: T' = (T_cmd - T) / tau_m (in-wheel motor + brake torque build-up, tau_m = 15 ms).

Integration: classical RK4 at ``substep_hz`` (default 500 Hz), inputs (torque command, steer) and road
mu under each patch held over a sub-step. The wheel-tire torsional mode (~28 Hz, zeta ~0.4) and the
friction-brake stiction term are the fastest dynamics; see docs/sensor_sim.md for the convergence check.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.common.params import GRAVITY, VehicleParams

from .tire import PlantTire


def _rng(lo=None, hi=None, *, lo_open=False):
    return {"lo": lo, "hi": hi, "lo_open": lo_open}


@dataclass(frozen=True)
class PlantParams:
    """Plant parameters not in :class:`services.common.params.VehicleParams` (values for an ~800 kg city car)."""

    roll_inertia: float = field(default=250.0, metadata=_rng(1.0, 1e5))      # I_xx sprung [kg m^2]
    pitch_inertia: float = field(default=700.0, metadata=_rng(1.0, 1e5))     # I_yy sprung [kg m^2]
    roll_stiffness: float = field(default=30000.0, metadata=_rng(100.0, 1e7))   # K_phi [N m/rad] (~3 deg/g)
    roll_damping: float = field(default=2700.0, metadata=_rng(0.0, 1e6))     # C_phi [N m s/rad] (zeta ~0.5)
    pitch_stiffness: float = field(default=60000.0, metadata=_rng(100.0, 1e7))  # K_theta [N m/rad] (~1.5 deg/g)
    pitch_damping: float = field(default=6500.0, metadata=_rng(0.0, 1e6))    # C_theta (zeta ~0.5)
    roll_stiffness_front: float = field(default=0.55, metadata=_rng(0.0, 1.0))  # eps: front share of K_phi
    roll_centre_height: float = field(default=0.05, metadata=_rng(0.0, 1.0))    # h_rc [m]
    pitch_centre_height: float = field(default=0.05, metadata=_rng(0.0, 1.0))   # h_pc [m]
    relax_long: float = field(default=0.3, metadata=_rng(0.01, 5.0))         # sigma_kappa [m]
    relax_lat: float = field(default=0.45, metadata=_rng(0.01, 5.0))         # sigma_alpha [m]
    carcass_damping_x: float = field(default=0.0045, metadata=_rng(0.0, 0.1))  # tau_x [s]
    carcass_damping_y: float = field(default=0.003, metadata=_rng(0.0, 0.1))   # tau_y [s]
    motor_lag: float = field(default=0.015, metadata=_rng(1e-4, 1.0))        # tau_m [s]
    brake_omega: float = field(default=3.0, metadata=_rng(0.05, 50.0))       # omega_b [rad/s]
    drag_area: float = field(default=0.6, metadata=_rng(0.0, 10.0))          # C_d A [m^2]
    air_density: float = field(default=1.2, metadata=_rng(0.0, 2.0))         # rho [kg/m^3]
    substep_hz: float = field(default=500.0, metadata=_rng(100.0, 100000.0))


#: state layout
IDX = dict(X=0, Y=1, psi=2, vx=3, vy=4, r=5, phi=6, phid=7, theta=8, thetad=9)
OMEGA = slice(10, 14)
DEFL_X = slice(14, 18)
DEFL_Y = slice(18, 22)
TORQUE = slice(22, 26)
ODO = 26
NSTATE = 27

SIDE = np.array([1.0, -1.0, 1.0, -1.0])
FRONT = np.array([1.0, 1.0, 0.0, 0.0])


class Plant:
    """Vehicle plant; :meth:`deriv` is the right-hand side, :meth:`step` one RK4 sub-step."""

    def __init__(self, vehicle: VehicleParams, tire: PlantTire, params: PlantParams | None = None):
        self.v = v = vehicle
        self.tire = tire
        self.p = p = params or PlantParams()
        self.xi = np.array([v.lf, v.lf, -v.lr, -v.lr])
        self.yi = SIDE * 0.5 * v.track
        L = v.wheelbase
        self.mu_ = 4.0 * v.wheel_mass
        self.ms = v.mass - self.mu_
        self.hs = (v.mass * v.cg_height - self.mu_ * v.wheel_radius) / self.ms
        self.hr = self.hs - p.roll_centre_height
        self.hp = self.hs - p.pitch_centre_height
        l_other = np.where(FRONT > 0, v.lr, v.lf)
        self.fz_static = v.wheel_mass * GRAVITY + self.ms * GRAVITY * l_other / (2.0 * L)
        eps = np.where(FRONT > 0, p.roll_stiffness_front, 1.0 - p.roll_stiffness_front)
        # lateral transfer per wheel (+ for the right wheels), per unit of (K phi + C phi'), a_y
        self.k_roll = -SIDE * eps / v.track
        ms_axle = self.ms * l_other / L
        self.k_ay = -SIDE * (ms_axle * p.roll_centre_height + 2 * v.wheel_mass * v.wheel_radius) / v.track
        sx = np.where(FRONT > 0, 1.0, -1.0)
        self.k_pitch = sx / (2.0 * L)
        self.k_ax = -sx * (self.ms * p.pitch_centre_height + self.mu_ * v.wheel_radius) / (2.0 * L)
        self.cosd = np.ones(4)
        self.sind = np.zeros(4)
        # Python-float copies for the scalar hot loop
        self._R = float(v.wheel_radius)
        self._inv_sk, self._inv_sa = 1.0 / p.relax_long, 1.0 / p.relax_lat
        self._xi, self._yi = self.xi.tolist(), self.yi.tolist()
        self._fzs, self._kroll, self._kay = self.fz_static.tolist(), self.k_roll.tolist(), self.k_ay.tolist()
        self._kpitch, self._kax = self.k_pitch.tolist(), self.k_ax.tolist()
        self._froll, self._iw, self._inv_m = float(v.rolling_resistance), float(v.wheel_inertia), 1.0 / v.mass
        self._kaero = 0.5 * p.air_density * p.drag_area
        self._mshr, self._mshp = self.ms * self.hr, self.ms * self.hp
        self._inv_tm = 1.0 / p.motor_lag
        self._cd, self._sd = [1.0] * 4, [0.0] * 4
        # held accelerations (previous sub-step) for load transfer
        self.ax_hold = 0.0
        self.ay_hold = 0.0

    def initial_state(self, speed: float, torque=None) -> np.ndarray:
        """Straight running at ``speed`` with actuator torques ``torque`` (4,), near equilibrium: the
        longitudinal deflections carry F_x = T/R - f_roll F_z (linear slip stiffness at the static load)
        and the wheel speeds match that slip, so the log starts without a settling transient."""
        v = self.v
        x = np.zeros(NSTATE)
        x[IDX["vx"]] = speed
        tq = np.zeros(4) if torque is None else np.asarray(torque, dtype=float)
        x[TORQUE] = tq
        if speed > 0.5:
            fz = self.fz_static
            t = self.tire
            c_kappa = fz * t.mux_nom * t.bx * t.cx * (1.0 + t.extra.p_dx1 * (fz - t.fz0) / t.fz0)
            fx = tq / v.wheel_radius - v.rolling_resistance * fz
            kappa = fx / c_kappa                       # small: SAE and project slip coincide
            x[DEFL_X] = kappa * self.p.relax_long
            x[OMEGA] = speed * (1.0 + kappa) / v.wheel_radius
        else:
            x[OMEGA] = speed / v.wheel_radius
        return x

    def set_steer(self, delta: float):
        c, s = math.cos(delta), math.sin(delta)
        self.cosd = np.array([c, c, 1.0, 1.0])
        self.sind = np.array([s, s, 0.0, 0.0])
        self._cd, self._sd = [c, c, 1.0, 1.0], [s, s, 0.0, 0.0]

    def deriv(self, x, tcmd, mu, out=None):
        """dx/dt at state x for torque command tcmd (4,), road mu (4,) and the current steer.

        Scalar Python per wheel (faster than numpy on 4-element arrays in the sub-step loop). If ``out``
        is a dict, the truth quantities of this evaluation are stored in it (as arrays).
        """
        p = self.p
        (X, Y, psi, vx, vy, r, phi, phid, th, thd, om0, om1, om2, om3, u0, u1, u2, u3,
         y0, y1, y2, y3, t0, t1, t2, t3, _odo) = x.tolist() if isinstance(x, np.ndarray) else x
        oms = (om0, om1, om2, om3); uds = (u0, u1, u2, u3); yds = (y0, y1, y2, y3); tqs = (t0, t1, t2, t3)
        tc = tcmd.tolist() if isinstance(tcmd, np.ndarray) else tcmd
        mus = mu.tolist() if isinstance(mu, np.ndarray) else mu
        R = self._R
        inv_sk, inv_sa, taux, tauy = self._inv_sk, self._inv_sa, p.carcass_damping_x, p.carcass_damping_y
        axh, ayh = self.ax_hold, self.ay_hold
        mroll = p.roll_stiffness * phi + p.roll_damping * phid
        mpitch = p.pitch_stiffness * th + p.pitch_damping * thd
        # plant-tire constants as locals (the tire is inlined below: same arithmetic as PlantTire.forces_scalar)
        tr = self.tire; te = tr.extra
        mu_min, fz0, mux_nom, pdx = te.min_mu, tr.fz0, tr.mux_nom, te.p_dx1
        tbx, tcx, tex = tr.bx, tr.cx, tr.ex
        b0, b1, b2, b3, b4, b5, b6 = tr._b
        rbx1, rbx2, rcx1, rby1, rby2, rcy1 = te.r_bx1, te.r_bx2, te.r_cx1, te.r_by1, te.r_by2, te.r_cy1
        atan, sin, cos, tanh = math.atan, math.sin, math.cos, math.tanh
        cd, sd = self._cd, self._sd
        xi, yi = self._xi, self._yi
        fzs, kroll, kay, kpitch, kax = self._fzs, self._kroll, self._kay, self._kpitch, self._kax
        f_roll, bo, iw = self._froll, p.brake_omega, self._iw
        sfx = sfy = mz = 0.0
        domega = [0.0] * 4; dud = [0.0] * 4; dyd = [0.0] * 4
        if out is not None:
            rec = {k: np.empty(4) for k in ("fx", "fy", "fz", "vxw", "vyw", "t_applied", "frr",
                                             "omega_dot", "kappa_tire", "alpha_tire")}
        for i in range(4):
            c = cd[i]; s = sd[i]
            ux = vx - r * yi[i]
            uy = vy + r * xi[i]
            vxw = ux * c + uy * s
            vyw = -ux * s + uy * c
            av = vxw if vxw >= 0.0 else -vxw
            fz = fzs[i] + kroll[i] * mroll + kay[i] * ayh + kpitch[i] * mpitch + kax[i] * axh
            if fz < 0.0:
                fz = 0.0
            om = oms[i]
            du = om * R - vxw - av * uds[i] * inv_sk
            dy = vyw - av * yds[i] * inv_sa
            ks = (uds[i] + taux * du) * inv_sk
            kap = ks / (1.0 + ks) if ks > 0.0 else (ks if ks > -1.0 else -1.0)
            alpha = atan((yds[i] + tauy * dy) * inv_sa)
            # --- plant tire (tire.PlantTire.forces_scalar, inlined) ---
            mu_i = mus[i]
            if mu_i < mu_min:
                mu_i = mu_min
            kn = kap / mu_i
            an = alpha / mu_i
            dxf = fz * mux_nom * (1.0 + pdx * (fz - fz0) / fz0)
            bx = tbx * kn
            fx0 = dxf * sin(tcx * atan(bx - tex * (bx - atan(bx))))
            fzk = (fz if fz > 1.0 else 1.0) * 1e-3
            dyf = (b1 * fzk + b2) * fzk
            by = b3 * sin(2.0 * atan(fzk / b4)) / (b0 * dyf) * an
            ey = b5 * fzk + b6
            fy0 = -dyf * sin(b0 * atan(by - ey * (by - atan(by))))
            bxa = rbx1 * cos(atan(rbx2 * kn))
            byk = rby1 * cos(atan(rby2 * an))
            fx = mu_i * fx0 * cos(rcx1 * atan(bxa * an))
            fy = mu_i * fy0 * cos(rcy1 * atan(byk * kn))
            fxb = fx * c - fy * s
            fyb = fx * s + fy * c
            sfx += fxb
            sfy += fyb
            mz += xi[i] * fyb - yi[i] * fxb
            tq = tqs[i]
            tapp = tq if tq >= 0.0 else tq * tanh(om / bo)
            frr = f_roll * fz * tanh(om * 2.0)
            domega[i] = (tapp - (fx + frr) * R) / iw
            dud[i] = du
            dyd[i] = dy
            if out is not None:
                for k, val in (("fx", fx), ("fy", fy), ("fz", fz), ("vxw", vxw), ("vyw", vyw),
                               ("t_applied", tapp), ("frr", frr), ("omega_dot", domega[i]),
                               ("kappa_tire", kap), ("alpha_tire", alpha)):
                    rec[k][i] = val
        faero = self._kaero * vx * abs(vx)
        ax = (sfx - faero) * self._inv_m
        ay = sfy * self._inv_m
        rd = mz / self.v.yaw_inertia
        phidd = (self._mshr * (ayh + GRAVITY * math.sin(phi)) - mroll) / p.roll_inertia
        thdd = (self._mshp * (-axh + GRAVITY * math.sin(th)) - mpitch) / p.pitch_inertia
        cp, sp = math.cos(psi), math.sin(psi)
        inv_tm = self._inv_tm
        dx = [vx * cp - vy * sp, vx * sp + vy * cp, r, ax + r * vy, ay - r * vx, rd, phid, phidd, thd, thdd,
              *domega, *dud, *dyd,
              (tc[0] - t0) * inv_tm, (tc[1] - t1) * inv_tm, (tc[2] - t2) * inv_tm, (tc[3] - t3) * inv_tm, vx]
        self._last_a = (ax, ay)
        if out is not None:
            out.update(rec)
            out.update(ax=ax, ay=ay, f_aero=faero)
        return np.array(dx)

    def step(self, x, tcmd, mu, h):
        """One classical RK4 step of length h; updates the held accelerations from the first stage."""
        k1 = self.deriv(x, tcmd, mu)
        a1 = self._last_a
        k2 = self.deriv(x + 0.5 * h * k1, tcmd, mu)
        k3 = self.deriv(x + 0.5 * h * k2, tcmd, mu)
        k4 = self.deriv(x + h * k3, tcmd, mu)
        self.ax_hold, self.ay_hold = a1
        return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def wheel_positions(self, x):
        """World (X, Y) of the four contact patches (wheel centres projected on the ground)."""
        psi = x[2]
        cp, sp = math.cos(psi), math.sin(psi)
        return x[0] + cp * self.xi - sp * self.yi, x[1] + sp * self.xi + cp * self.yi
