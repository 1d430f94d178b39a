"""Tire longitudinal force by recursive least squares, per wheel (Section 3.1, Eq. 10-15).

The wheel-spin equation (Eq. 2) in identification form (Eq. 10-11):

    y_ij = T_ij - F_f,ij R - I_w omega'_ij = R * F_X,ij + e,     psi = R,  Theta = F_X.

Forgetting as a time constant. The paper's lambda_y = 0.95 is a per-sample factor at its sample rate, which
it does not give; we take it as 0.95 per 1 ms (a 1 kHz controller, as the dSPACE MicroAutoBox of the paper's
tests typically runs), i.e. a memory of ``forgetting_time`` = -1 ms / ln 0.95 = 19.5 ms, and apply it at any
step dt as lambda = exp(-dt / forgetting_time) (0.60 at 100 Hz, 0.95 at 1 kHz). Read literally at 100 Hz,
0.95 gives a 0.2 s memory, and the force lags every braking onset by that much (RMS force error 70 N instead
of 24 N on clothoid_split_mu).

Any step, any gap. The covariance update of Eq. 15 is evaluated as P / (lambda + psi^2 P), which is the same
algebra as (1 - K psi) P / lambda but neither divides by lambda nor cancels: after an input gap of any
length (lambda -> 0) the estimate jumps to the current measurement and the covariance to 1/psi^2, instead
of 0/0 (the form as printed froze the gain at zero for good after gaps of 0.8 s and more). Every per-step
factor is bounded for any dt: lambda in (0, 1], the differentiator's and the torque lag's weights
dt / (tau + dt) in [0, 1], the residual average's min(1, dt / ``noise_time``).

A gap: a step of dt > ``gap_time`` (0.1 s, 5 forgetting times; or dt <= 0: time went back or stood still,
a restart of the source's clock) restarts every memory from the current sample, since they belong to
another time: the RLS forgets everything (lambda = 0: F_X = this sample's y / R, P = 1/psi^2; after a
forward gap exp(-dt / forgetting_time) < 0.006 anyway, but a step back would otherwise forget nothing),
the wheel-acceleration differentiator restarts at 0 and the torque lag at the reported torque. The outputs
are flagged ``recovering`` for ``recovery_time`` seconds (0.1 s), the time the differentiator and the RLS
need to settle (5 tau and 5 forgetting times); the force is within its normal error after that.

Force uncertainty. Each output carries ``fx_std``: the RLS covariance times the variance of its a-priori
residual (a running mean over ``noise_time``), var(F_X) = P sigma_e^2 / (1 + lambda) (the variance of the
exponentially weighted mean that the RLS is), plus ``force_std_floor`` x |F_X| for what the residual does not
show (the inverter's torque report error, the wheel inertia). The friction stage propagates it.

Because psi = R diag(1,1,1,1) and the forgetting matrix is lambda_y I (Sec. 3.1), the 4-wheel RLS
decouples exactly into four scalar RLS filters; we run them as one vectorised update.

Wheel acceleration (the paper: "differentiating wheel rotation rate and high-pass filter"): a
band-limited differentiator, the backward-Euler discretisation of omega'_f = s/(tau s + 1) omega,

    d_k = (omega_k - omega_{k-1} + tau d_{k-1}) / (tau + dt_k),

with tau = ``accel_filter_tau`` (20 ms default: at 100 Hz it passes the wheel-slip dynamics below
~8 Hz and attenuates wheel-speed sensor noise). dt_k comes from the time stamps (non-uniform OK).
The rolling resistance F_f = f_roll F_z uses F_z from Eq. 8 with the measured a_x, a_y.

Motor torque lag (our addition): the inverter reports the torque it commands; the torque at the wheel
follows through the current loop, modelled as a first-order lag of ``torque_lag`` seconds (0 = the
paper's Eq. 10 as printed). Without it every fast torque change shows as a force transient of
(dT/dt tau)/R, a few hundred N at the end of a braking phase.

Locked wheels (our addition; the paper is silent). When a braked wheel stops turning while the car moves
(omega R < ``lock_ratio`` x the fastest wheel's omega R, fastest above ``lock_speed``), the friction brake
holds it: the torque it transmits is no longer the reported torque, so Eq. 10 would turn the whole
commanded brake torque into tire force. For such wheels the force is taken from the body instead: the
IMU's m a_x minus the forces of the rolling wheels, shared among the locked wheels in proportion to F_z,
and the RLS of that wheel restarts from there.

A braked wheel that turns slower than ``brake_hold_speed`` (|omega| R, 1 m/s) is held the same way, whatever
the other wheels do: a friction brake's torque is its command only while the wheel slides against the pads;
near rest the pads stick and the brake transmits what the tire pushes back, up to the command (the
simulator's brake fades as tanh(omega / 3 rad/s)). So at the end of a stop, where ABS lets every wheel lock
below a walking speed, and at rest on the brake, where the car rocks on its tires' compliance, Eq. 10 would
read the whole commanded torque as tire force (3.8 kN on each front wheel of the paper car at rest, a
deceleration of 8 m/s^2 that the state filter's Eq. 17 then integrated). With every wheel held, the forces
are m a_x shared by F_z, of either sign (the tires push the body back as it rocks). The sum is the body's;
the share is a guess, and ``fx_std`` says so: each held wheel's is raised by its whole force.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from services.common.jit import njit
from services.common.layout import KernelStep, as_record, config_dtype, new_record, pack_config, topic_layout
from services.common.params import WHEELS, VehicleConfig, load_vehicle
from services.common.vehicle import VEHICLE, rolling_resistance_force, vehicle_record, vertical_load

FX_KEYS = tuple(f"fx_{w}" for w in WHEELS)


@dataclass(frozen=True)
class RLSConfig:
    """Configuration of the tire-force RLS (TOML section ``[rls]`` of a vehicle file); every time in seconds.

    Parameters
    ----------
    forgetting_time : float
        Memory of the RLS [s]: lambda_y = exp(-dt / forgetting_time) at a step dt (the paper's 0.95 per 1 ms).
    initial_covariance : float
        P_y(0) per wheel [1/m^2 per unit residual variance].
    accel_filter_tau : float
        Time constant of the wheel-acceleration differentiator [s].
    torque_lag : float
        The motor's torque lag behind the reported torque [s] (0: the paper's Eq. 10 as printed).
    lock_ratio : float
        A braked wheel is locked when its omega R is below this share of the fastest wheel's.
    lock_speed : float
        ... and the fastest wheel's omega R is above this [m/s].
    brake_hold_speed : float
        A braked wheel turning slower than this (|omega| R) is held by its brake, whatever the others do: its
        torque is not the reported one (module docstring, "Locked wheels"; 0: off) [m/s].
    gap_time : float
        A step longer than this [s] (or not positive) is a gap: the RLS, the differentiator and the torque
        lag restart from the current sample.
    recovery_time : float
        Outputs are flagged ``recovering`` this long after a gap [s].
    noise_time : float
        Averaging time of the residual variance behind ``fx_std`` [s].
    force_std_floor : float
        Relative force uncertainty added to ``fx_std`` (torque report, inertia) [-].
    """

    forgetting_time: float = field(default=0.0195, metadata={"lo": 0.0, "hi": 10.0, "lo_open": True})
    initial_covariance: float = field(default=1.0e4, metadata={"lo": 0.0, "hi": 1e12, "lo_open": True})
    accel_filter_tau: float = field(default=0.02, metadata={"lo": 0.0, "hi": 1.0})
    torque_lag: float = field(default=0.015, metadata={"lo": 0.0, "hi": 1.0})
    lock_ratio: float = field(default=0.3, metadata={"lo": 0.0, "hi": 1.0})
    lock_speed: float = field(default=2.0, metadata={"lo": 0.0})
    brake_hold_speed: float = field(default=1.0, metadata={"lo": 0.0})
    gap_time: float = field(default=0.1, metadata={"lo": 0.0, "lo_open": True})
    recovery_time: float = field(default=0.1, metadata={"lo": 0.0})
    noise_time: float = field(default=0.2, metadata={"lo": 0.0, "lo_open": True})
    force_std_floor: float = field(default=0.03, metadata={"lo": 0.0, "hi": 1.0})


#: The estimator's parameters: the vehicle and the config.
PARAMS = config_dtype(RLSConfig, extra=(("vehicle", VEHICLE),))

#: Per wheel: the force estimate and its RLS covariance, and the differentiator and torque-lag memories.
STATE = np.dtype([
    ("started", "f8"),            # 1 once t_prev and the memories below hold a sample
    ("t_prev", "f8"),             # [s]
    ("recover_until", "f8"),      # [s] outputs flagged `recovering` until then (after a gap)
    ("theta", "f8", (4,)),        # F_X estimate per wheel [N]
    ("P", "f8", (4,)),            # its RLS covariance (Eq. 15) [1/m^2 per unit noise]
    ("residual_var", "f8", (4,)),  # running mean of the a-priori residual's square [(N m)^2]
    ("omega_prev", "f8", (4,)),   # last wheel speeds [rad/s]
    ("domega", "f8", (4,)),       # filtered wheel acceleration [rad/s^2]
    ("torque_act", "f8", (4,)),   # lag-filtered torque [N m]
])

#: Inputs: the ``sensors`` topic; outputs: the ``tire_force`` topic.
INPUTS = topic_layout("sensors")
OUTPUTS = topic_layout("tire_force")
#: The record types of the inputs and outputs (kernel constants).
INPUT_RECORD, OUTPUT_RECORD = INPUTS.dtype, OUTPUTS.dtype


@njit
def forgetting_factor(forgetting_time, dt):
    """lambda_y = exp(-dt / forgetting_time) for a step of dt >= 0 (module docstring), in (0, 1]."""
    return math.exp(-max(dt, 0.0) / forgetting_time)


@njit
def wheel_acceleration(omega, omega_prev, domega_prev, tau, dt):
    """The band-limited derivative of the wheel speed: backward Euler of s/(tau s + 1) (module docstring)."""
    return (omega - omega_prev + tau * domega_prev) / (tau + dt)


@njit
def torque_at_wheel(torque_prev, torque, lag, dt):
    """The reported torque through the motor's first-order lag of ``lag`` seconds (module docstring)."""
    return torque_prev + dt / (lag + dt) * (torque - torque_prev)


@njit
def rls_update(theta, P, y, psi, forgetting):
    """Eq. 12-15 for a scalar regressor: returns (theta, P) after the measurement y = psi theta + e.

    Eq. 15's (1 - K psi) P / lambda is evaluated as P / (lambda + psi^2 P): the same value, without the
    cancellation and the division by lambda that break it for lambda -> 0 (module docstring)."""
    e = y - psi * theta                                  # Eq. 12
    d = forgetting + psi * P * psi
    K = P * psi / d                                      # Eq. 14
    return theta + K * e, P / d                          # Eq. 13, 15


@njit
def brake_holds(par, omega, torque):
    """Whether a wheel at omega [rad/s] under torque [N m] is braked and turns slower than
    ``brake_hold_speed``: its brake holds it (module docstring, "Locked wheels")."""
    return torque < 0.0 and abs(omega) * par.vehicle.wheel_radius < par.brake_hold_speed


@njit
def locked_wheel_forces(par, omega, torque, fz, ax, theta):
    """Replace the force of locked, braked wheels and of braked wheels held near rest (:func:`brake_holds`) by
    the body's share (module docstring, "Locked wheels"), in theta (4,)."""
    Rw = par.vehicle.wheel_radius
    v_ref = omega[0] * Rw
    for i in range(1, 4):
        v_ref = max(v_ref, omega[i] * Rw)
    locked = np.zeros(4, dtype=np.bool_)
    n_locked = 0
    n_held = 0
    for i in range(4):
        held = brake_holds(par, omega[i], torque[i])
        n_held += 1 if held else 0
        locked[i] = held or (omega[i] * Rw < par.lock_ratio * v_ref and torque[i] < 0.0 and v_ref > par.lock_speed)
        n_locked += 1 if locked[i] else 0
    if n_locked == 0 or (n_locked == 4 and n_held == 0):
        return
    rest_sum = 0.0
    fz_sum = 0.0
    for i in range(4):
        if locked[i]:
            fz_sum += fz[i]
        else:
            rest_sum += theta[i]
    rest = par.vehicle.mass * ax - rest_sum
    if n_held == 0:         # sliding on locked wheels at speed: they brake
        rest = min(rest, 0.0)
    for i in range(4):
        if locked[i]:
            theta[i] = rest * (fz[i] / max(fz_sum, 1.0))


@njit
def rls_step(par, st, inp, out):
    """One sample, in place on the state record ``st``: Eq. 10 per wheel, then Eq. 12-15, then the locked-
    wheel rule; the ``tire_force`` message into ``out``."""
    veh = par.vehicle
    Rw = veh.wheel_radius
    dt = inp.t - st.t_prev
    gap = st.started != 0.0 and (dt <= 0.0 or dt > par.gap_time)
    first = st.started == 0.0 or gap            # the memories restart from this sample
    if gap:
        st.recover_until = inp.t + par.recovery_time
    # a gap forgets everything (lambda = 0: the estimate restarts from this sample); exp(-dt/T) <= 0.006 there
    # anyway for a forward gap, but a step back in time would otherwise forget nothing
    lam = 0.0 if gap else forgetting_factor(par.forgetting_time, dt if st.started != 0.0 else 0.0)
    lag = not first and par.torque_lag > 0.0
    w = min(1.0, max(dt, 0.0) / par.noise_time) if not first else 1.0
    out.t = inp.t
    for i in range(4):
        fz = vertical_load(veh, i, inp.ax, inp.ay)
        out.fz[i] = fz
        omega = inp.omega[i]
        domega = 0.0 if first else wheel_acceleration(omega, st.omega_prev[i], st.domega[i], par.accel_filter_tau, dt)
        torque = torque_at_wheel(st.torque_act[i], inp.torque[i], par.torque_lag, dt) if lag else inp.torque[i]
        y = torque - rolling_resistance_force(veh.rolling_resistance, fz, omega) * Rw - veh.wheel_inertia * domega  # Eq. 10
        e = y - Rw * st.theta[i]
        st.residual_var[i] += w * (e * e - st.residual_var[i])
        out.fx[i], st.P[i] = rls_update(st.theta[i], st.P[i], y, Rw, lam)
        st.omega_prev[i] = omega
        st.domega[i] = domega
        st.torque_act[i] = torque
    locked_wheel_forces(par, inp.omega, inp.torque, out.fz, inp.ax, out.fx)
    for i in range(4):
        st.theta[i] = out.fx[i]
        sd = math.sqrt(st.P[i] * st.residual_var[i] / (1.0 + lam))
        guess = 1.0 if brake_holds(par, inp.omega[i], inp.torque[i]) else 0.0    # the body's share: a guess
        out.fx_std[i] = sd + (par.force_std_floor + guess) * abs(out.fx[i])
    out.recovering = 1.0 if inp.t < st.recover_until else 0.0
    st.started = 1.0
    st.t_prev = inp.t


@njit
def rls_step_on_buffers(par, st, inp, out):
    """:func:`rls_step` on the float64 buffers of its records (the stage core's call, :class:`KernelStep`)."""
    rls_step(as_record(par, PARAMS), as_record(st, STATE), as_record(inp, INPUT_RECORD), as_record(out, OUTPUT_RECORD))


class TireForceRLS:
    """The tire-force estimator role: sensors in, per-wheel F_X (and the F_z it used) out.

    Parameters
    ----------
    vehicle : VehicleConfig, optional
        The car (default: the paper car).
    config : RLSConfig, optional
        The ``[rls]`` settings.
    """

    name = "tire_force_rls"

    def __init__(self, vehicle: VehicleConfig | None = None, config: RLSConfig | None = None):
        self.vehicle = vehicle or load_vehicle()
        self.config = config or RLSConfig()
        self.params = pack_config(PARAMS, self.config, vehicle=vehicle_record(self.vehicle.vehicle)[0])
        self._kernel_step = KernelStep(rls_step_on_buffers, self.params, INPUTS, OUTPUTS)

    def initial_state(self, from_outputs: Mapping[str, float] | None = None) -> np.ndarray:
        """The state before the first sample (forces 0, covariance ``initial_covariance``), or with the forces
        of a ``tire_force`` message to resume from.

        Parameters
        ----------
        from_outputs : mapping, optional
            A ``tire_force`` message.

        Returns
        -------
        numpy.ndarray
            A :data:`STATE` record (shape (1,)).
        """
        st = new_record(STATE)
        st[0]["P"] = self.config.initial_covariance
        st[0]["recover_until"] = -np.inf
        if from_outputs is not None and all(k in from_outputs for k in FX_KEYS):
            st[0]["theta"] = [float(from_outputs[k]) for k in FX_KEYS]
        return st

    def step(self, state: np.ndarray, inputs: Mapping[str, float]) -> tuple[np.ndarray, dict]:
        """One sample.

        Parameters
        ----------
        state : numpy.ndarray
            From :meth:`initial_state` or the previous step (not modified).
        inputs : mapping
            The ``sensors`` fields.

        Returns
        -------
        (numpy.ndarray, dict)
            The new state and the ``tire_force`` message fields.
        """
        return self._kernel_step(state, inputs)


def make_tire_force_estimator(vehicle: VehicleConfig | None = None, config: RLSConfig | None = None) -> TireForceRLS:
    """The tire-force RLS.

    Parameters
    ----------
    vehicle : VehicleConfig, optional
    config : RLSConfig, optional

    Returns
    -------
    TireForceRLS
    """
    return TireForceRLS(vehicle, config)
