"""The state-filter role: SRCKF (fixed noise) and ASRCKF (adaptive Q and R, Eq. 20-22) on the vehicle
model of Eq. 16-18.

Timing (Table 2): processing sample k predicts from k-1 with u(k-1) and Q(k-1), then updates with
z(k), u(k) and R(k). The adaptive Q(k-1) uses |a_X|, |a_Y|, |r| measured at k-1, R(k) those measured
at k; mu_max in Eq. 21 is the mean of the four wheels' friction as the filter uses it (see "Friction
feedback"). Q and R are clipped to [min, max] per diagonal entry: the bounds of Eq. 35 that keep both
positive definite and bounded (Sec. 3.3).

The steering angle over the step (``steer_hold``). A driver turns the wheel continuously, and the sample
k is at hand when the step from k-1 is predicted, so the prediction takes the road-wheel angle linearly
between delta(k-1) and delta(k) (its value at each sub-step's middle: a first-order hold), not delta(k-1)
held over the step (Table 2's zero-order hold, ``steer_hold = "zero_order"``), which lags the steering by
half a step: 5 ms at 100 Hz. With the simulator's driver updating at 1 kHz (a steering that is nearly
continuous) and the log kept every 10 ms, serpentine's beta RMSE was 0.040 deg with the zero-order hold,
0.024 with the first-order one, 0.020 on the 1 kHz log; on the evaluation's logs, whose driver holds its
command for 10 ms (docs/sensor_sim.md), 0.025 -> 0.021 deg at 100 Hz and nothing worse on any scenario.
The other inputs stay u(k-1): the forces are the RLS's (a filter with a memory of its own), and their
midpoint changed no figure.

Tuning in physical units, the same at any sample rate. The paper's Q and R are per step at a rate it
does not give. Here the process noise is a spectral density [(m/s)^2/s, (rad/s)^2/s]: Q(k) = q T for a step
of T seconds (Eq. 21 and its Eq. 35 bounds give q). A measurement's error has a variance sigma^2 (Eq. 22,
the wheel-speed row's sigma_4^2, ...) and a correlation time ``measurement_correlation_time`` tau_m: what
limits these measurements is the model's error, which does not become independent faster because the bus
samples faster, so the per-sample variance is R(k) = sigma^2 tau_m / T, and never below the sensor's own
noise variance (``accel_noise_std``, ``yaw_rate_noise_std``, ``wheel_speed_noise_std``). At T = tau_m =
10 ms (the rate the constants were calibrated at) this is the previous per-step tuning; at 1 kHz ten
times as many samples carry the same information per second. Non-uniform steps are fine (T is each
step's own). A step longer than ``max_step`` is predicted in sub-steps of at most that, so Q = q T and the
sub-step count stay bounded (T <= ``gap_time`` <= :data:`MAX_GAP_TIME`); R = sigma^2 tau_m / T has T >= 1 ns.

A gap: a step longer than ``gap_time`` (0.25 s: beyond it the prior of v_X, integrated open loop from
forces that changed meanwhile, is no better than a fresh start), or one of T <= 0 (time went back or stood
still: a restart of the source's clock), restarts the filter from the current sample: the estimate, its
covariance, u(k-1) and z(k-1) belong to another time. The restart differs from a log's first sample in
v_X and v_Y (the first sample keeps the mean wheel speed and v_Y = 0, with which the figures of
docs/evaluation.md are measured):

* v_X from the wheel that bounds it (:func:`restart_speed`): of the four slip-corrected, CG-mapped wheel
  speeds (z_4's map), the second fastest while the forces brake (a braked wheel never turns faster than the
  road; the second, so that one wheel's overshoot when a locked wheel is released does not count), else
  the second slowest (a driven wheel never turns slower), with that wheel's gate standard deviation as
  its std. From the mean of the four, a restart in a split-mu stop with a locked wheel started 4 m/s low,
  and the wheel gate then kept every wheel out for good (5 m/s off to the end of the log); with
  ``initial_std`` the gate let the slipping wheels of the other side in.
* v_Y = r l_r, the rear axle without slip: at parking speed and full lock the sideslip is the kinematic
  one (beta = 11.6 deg at 2.9 m/s on parking_slow: v_Y = 0.59 m/s, r l_r = 0.61), and v_Y = 0 sent the
  restarted filter the wrong way.
* While ``recovering`` and the forces brake, a prior below the second fastest wheel by more than the wheel
  gate moves up to it (:func:`recovery_bound`; not to a wheel that spun up beyond the body since the restart
  and beyond the wheels that did not: a released wheel overshoots the road): in an ABS stop on four wheels
  the restart wheel slips too, and its speed is only a lower bound.
* A bridge across a short gap (``gap_bridge_jerk``, :func:`bridge_restart`): the kinematic reference
  (below) is carried over the gap by the mean of the last a_X before it and the first after it, with the
  variance of what a_X may have done meanwhile (a random walk of ``gap_bridge_jerk``^2 pinned at both
  ends: q^2 T^3 / 12; 2 m/s^2 per sqrt(s), a driver's change of pedal over a second). Where that states a
  smaller standard deviation than the restart wheel's (with its slip range, while it may be beyond the
  road's peak) and agrees with that wheel as a bound, v_X and the reference restart from the bridge (the
  bias kept); the wheels then enter z_4 as their gates allow. Under TCS on ice (all four wheels at ~12 %
  slip) a restart from the wheel starts the reference ~1 m/s above the car, and only a wheel that rolls
  freely corrects it; the bridge keeps the reference on the car. Past a second or so the bridge is the
  less sure (T^3), and a clock that jumps states a gap it cannot bridge; after a restart from outputs
  there is no a_X before the gap, and no bridge. docs/reliability.md, section 7, measures it.

The outputs are flagged ``recovering`` for ``recovery_time`` (1 s; how fast v_X is back is measured in
docs/reliability.md, section 7), and while the forces say they are (the RLS settles for 0.1 s after its own
gap, ``gap_time`` 0.1 s, shorter than this filter's): a state computed from unsettled forces is marked, and
the friction stage skips it. The self-checks skip the gap's step.

Extension: a wheel-speed measurement of v_X (``wheel_speed_measurement``, on by default). In Eq. 16-18
nothing observes v_X: the F_X come from the RLS and a_X = sum(F)/m does not depend on v_X, so v_X is
integrated open loop and drifts with any force bias (drag, rolling resistance, torque gain error). We add
z_4, the wheels' speeds omega_i R / (1 + lambda_i) mapped to the CG (Eq. 6 with the measured yaw rate),
lambda_i the slip that the force the wheel carries explains on the road as the friction stage knows it
(:func:`explained_slip`): the tire's pure-slip curve (Eq. 4, the similarity scaling) inverted at
|F_X,i| / F_z,i and the friction estimate mu_i, with a standard deviation s_i from the ends of mu's 90 %
interval (the linear slip F_X / (C_0 F_z) of the first version read a wheel held by ABS near the peak of a
0.3 road at half its slip, and v_X 0.1-0.2 m/s low: the curve bends there), and h_4(X) = the same map of
the wheels' v_X,w. Which wheels, by the wheels' own evidence: a wheel enters when its corrected speed
agrees with the prior v_X, |v_i - v_X-| <= ``wheel_gate_sigmas`` sqrt(P_vx- + g_i^2), with
g_i = ``wheel_speed_noise_std`` + |v_i| (``wheel_gate_slip_gain`` |lambda_i| + s_i) (the slip correction is
trusted to that share of itself; a wheel whose slip goes beyond what its force explains is out, not merely
down-weighted: its error has a sign, and even a small weight biases v_X). The prior is Eq. 17's
integration of the forces, corrected by a_X: so a wheel whose slip the force it carries does not explain
(a wheel held by ABS at -8 % slip on ice, a spinning wheel, a locked one) stays out, and a wheel that rolls
freely (an in-wheel motor at zero torque: lambda_i ~ 0) counts most. z_4 is the mean of the wheels that
enter, weighted by 1/sigma_i^2, sigma_i = ``wheel_speed_noise_std`` + |v_i| (``wheel_slip_std_gain``
|lambda_i| + s_i), with sigma_4 = the smallest sigma_i (the wheels' errors share the tire model, so averaging does not
make them independent). It fails where every wheel slips more than its force
explains at once (ABS or TCS on all four wheels, or all four on ice at the friction limit): then no wheel
enters, and the kinematic reference (below) takes z_4's place until a wheel rolls freely again.

Spin-up (``wheel_spin_gate``, ``wheel_spin_time``, ``wheel_slide_time``). Below ``low_speed`` the gate was
wide (Q_vx grew there: "low speed" below), and at a pull-away on ice every wheel spins up together (+2 m/s in
0.1 s with the car at 0.1 m/s): the gate let them in, v_X followed them to 1.5 m/s and never came back
(tcs_ice_pull_away). A wheel's evidence against itself: its speed change against the measured a_X. e_i <- (e_i
+ dv_i - a_X T) exp(-T/tau), tau = ``wheel_spin_time`` (0.25 s), a high-pass of the wheel's speed beyond the
body's; a wheel whose e_i exceeds ``wheel_spin_gate`` (0.5 m/s, i.e. 2 m/s^2 beyond a_X held for tau) in the
direction of its force (ahead while driving, behind while braking: spinning or locking) stays out of z_4
(:func:`spin_gate`). A wheel that the gate saw lock or spin up stays out until it turns with the road again
(``st.wheel_slide``, :func:`wheel_slide_update`): the gate's high-pass forgets a slip that holds (in 0.1 s at
the end of a split-mu stop, where ABS hands over below walking speed and every wheel locks while the car still
moves at 1.2 m/s, the right rear wheel at 0.8 m/s came back in and took v_X 0.4 m/s below the car with 0.05
m/s of confidence), while its offset from the kinematic reference (below) keeps it: the latch is cleared once
that offset is back within ``wheel_drift_gate`` of what it was before the slide (its offset when the gate
fired, less e_i), or after ``wheel_slide_time`` (1 s: ABS releases a locked wheel, and a car stops from
walking speed, well within it; a gate misled by a grade holds the wheel no longer). Per-sample noise does not
accumulate in e_i (0.02 m/s at the shipped sensors); a grade adds g sin(theta) tau to it against the force
when driving uphill or braking downhill, and with it beyond the gate (a grade steeper than 20 %) when driving
downhill or braking uphill, where the wheels then stay out and v_X follows Eq. 17. Not caught by it: all four
wheels at a *steady* slip (TCS holding 12 % on ice for seconds): their speeds then change as the body does,
agree with each other, and once the prior has followed them nothing in the wheel speeds tells.

Kinematic reference (``wheel_drift_gate``, ``free_rolling_utilization``, ``accel_offset_std``,
``accel_bias_drift``, ``reference_restart_time``). What does tell is the accelerometer, on a path of its own: v_k' = a_X - b + r v_Y,
b the accelerometer's bias (its offset and the road's grade g sin(theta), one number: it measures both), in a
two-state Kalman filter (:func:`reference_predict`, :func:`reference_update`) whose b is a random walk of
density ``accel_bias_drift``^2 started at 0 with ``accel_offset_std`` (a datasheet's turn-on offset) and kept
across a gap. It is corrected by the wheels that roll freely (at most ``free_rolling_utilization`` of their
load in force, in z_4 this sample: an in-wheel motor near zero torque) and by v = 0 and a_X = b at a stop
(every wheel at 0, the prior below ``low_speed`` and a_X less b within its noise: four wheels locked in a
slide read 0 as well, but decelerate the car; the accelerometer then measures b directly, as an inertial
navigator's zero-velocity and zero-acceleration updates do). It acts twice: a wheel whose slip-corrected speed runs ahead of v_k (driving) or
behind it (braking) by more than ``wheel_drift_gate`` and ``wheel_gate_sigmas`` sqrt(P_k + g_i^2) stays out
of z_4 and of the watchdog's restart (:func:`drifting`); and when no wheel enters z_4, v_k is measured in its
place, with its variance P_k (per sample as z_4's). Without it, TCS at 12 % on ice carried v_X 0.5-1 m/s above
the car within 10 s, and at the end of a split-mu stop the forces of Eq. 17, which lag when the wheels lock,
took v_X 0.9 m/s below it within 0.15 s. What it cannot know: b is learned only while a wheel rolls freely or
the car stands, so a run that never does, or a grade that changes during a long slip of all four wheels,
leaves b off by up to its random walk; P_k counts that (after 5 s of slip its standard deviation is
~0.1 m/s), so a drift is caught once it exceeds 3 x that. A reference can lock itself out as the wheel
gate can: restarted after a gap from a braked wheel (:func:`restart_speed`), it was 0.7 m/s below the car and
sure to 0.06 m/s, turned away the wheels once they rolled freely, and its drift gate then kept every driven
wheel out of z_4, so v_X followed it 0.6 m/s low for 9 s (abs_curve_low_mu_patch, a 0.8 s gap at 10 s). So
free-rolling wheels in z_4 that its gate turns away on every sample for ``reference_restart_time`` restart
its speed from them (the bias kept), as the wheel gate's watchdog restarts v_X. The drift gate never holds out
a wheel that rolls freely (``drift_gate_exempts_free_rolling``): with no force to hold a slip, its speed is the
road's, and a reference it disagrees with is what is wrong. Without that, a reference restarted after a 2 s gap in
the ABS stop of abs_curve_low_mu_patch (SUV) from a front wheel that ABS had just released, and that
overshot the road (a released wheel spins back up under its tire's force, which lags the slip by the
relaxation length), was 0.85 m/s above the car; the rear wheels, their brakes released, rolled freely at the
car's speed, but were behind the reference while (barely) braking, so "drifting", and out of z_4 and of the
watchdog's restart for 5 s, and v_X followed the reference. The mirror of that: a reference restarted below
the car (from the second fastest braked wheel, in a dip) is told by the braked wheels themselves, since a
braked wheel does not turn faster than the road but for a release's overshoot, which lasts tens of
milliseconds: while the forces brake above ``low_speed`` and no wheel rolls freely, some braked wheel ahead of
it beyond its band on every sample for ``reference_restart_time`` restarts it at the second fastest braked
wheel, where that is above it (``braked_wheels_raise_reference``). Without it, after a 0.8 s gap at 9 s in the
ABS stop of abs_curve_low_mu_patch (paper car) the reference restarted 0.7 m/s low and sure to 0.1 m/s; when
the car drove again, the driven wheels were ahead of it, so "drifting", and v_X followed it 0.79 m/s low for 1
s. The other direction is not evidence: ABS may hold every wheel at a deep slip for seconds, all of them
behind the car.
``wheel_drift_gate = 0`` turns the reference off.

Beyond the road's peak (``slip_control_limit``). A force has two slips on the pure-slip curve: one on the
rising branch, which :func:`explained_slip` takes, and one beyond the peak, where the force falls again
(to 0.80 of the peak at 13 % slip on mu 0.07 for the paper car's tire; by the similarity principle the
peak's slip scales with mu: 1.1 % there, 15.8 % on dry asphalt). A wheel stays beyond its peak only while a
slip controller holds it there (unheld it spins up or locks, which the spin-up gate sees), so its slip is
at most the deepest the car's ABS and TCS let a wheel reach, ``slip_control_limit`` (a vehicle-file constant
the car maker states; 0.25, where the simulator's ABS releases a wheel whatever its deceleration; its TCS
held 13 % on ice). Where the lowest road that the wheel's own friction interval allows carries its force
beyond the peak too, at a slip up to that limit (|F_X| / F_z >= mu_lo mu'_0(``slip_control_limit`` / mu_lo)),
the wheel's speed bounds v_X (from above while driving, from below while braking) and measures it only to
the slip range up to the limit (``u.slip_range_sd``, a standard deviation of the slip). The estimate does
not change for it (the gate and z_4 use the wheels as before); what v_X is said to know does:

* While every wheel in z_4 is such a wheel, the state message's P_vx is at least the smaller of their common
  slip range, (sum_i w_i |v_i| s_i)^2 (:func:`wheels_at_peak_variance`: one error of every wheel, which
  z_4's per-sample rows would average away), and the kinematic reference's band
  (:func:`reference_band_variance`: P_k and the band its drift gate lets a wheel stray from it).
* A restart after a gap from such a wheel while the forces drive (:func:`restart_speed`) starts the
  reference with the range in its standard deviation, sqrt(g^2 + (v_X s)^2), and the state message keeps
  P_vx at least the smaller of (v_X s)^2 (a slip error: it grows with the speed) and that band until v_X is
  measured again (a wheel in z_4 whose force no road of its interval carries beyond the peak, a wheel that
  rolls freely, the car at rest). So does a restart by the watchdog (the reference is not restarted there).
  The filter's own P_vx stays the wheel gate's g, with which the gate takes the wheels that agree with the
  restart. While the forces brake the range is not added: ABS lets each wheel spin back up to the road in
  every release, and the restart takes the second fastest of four braked wheels, a bound from below that
  is near the road (with the range, the reference restarted in a mu-step ABS stop was wide for the rest of
  the stop and its drift gate no longer kept the wheels that ABS held deep out of z_4: 26 -> 19 of 35 gap
  cases on the SUV); TCS holds a wheel at a steady slip with no such release.

Without it, a restart during TCS on ice took a wheel at 13 % slip for one at 0.3 %, and v_X was 1.1 m/s high
while its standard deviation said 0.03 m/s (analysis/gap_confidence.py: 139 of the gap sweep's 150 misses
stated a standard deviation under a third of their error).

Bounded (``forward_only``, ``wheel_gate_timeout``). A gate can lock itself out: once the prior has
drifted further from every wheel than the gate allows, no wheel enters, and the gate only opens again if
P_vx grows faster than the drift. With the paper's fixed Q (the SRCKF baseline) it does not: at the end of
an ABS stop the held brake torque, which the RLS reads as a braking force, drove v_X to -189 m/s; after
four wheels spun on ice, v_X stayed 3 m/s above them once they rolled freely again. Two rules keep every
filter bounded. Braking forces stop a car, they do not reverse it: while no wheel turns backwards, v_X is
not below minus the gate's margin (``wheel_gate_sigmas`` x ``wheel_speed_noise_std``). And a gate that has
let no wheel in for ``wheel_gate_timeout`` (1 s) restarts v_X from the wheels as after a gap
(:func:`restart_speed`, P_vx from that wheel's gate, uncorrelated with the other states, the outputs
flagged ``recovering`` for ``recovery_time``). In the adaptive filter neither acts in normal driving
(tests/test_bounded.py); the restart acts where all four wheels slip for longer than the timeout (TCS on
ice), where v_X is not observed anyway.

``wheel_speed_measurement = false``, ``wheel_drift_gate = 0``, ``low_speed = 0``, ``yaw_rate_offset_std = 0``,
``steer_hold = "zero_order"`` and the tire's ``relaxation_length = 0`` give the paper's filter exactly.

Extension: tire lateral relaxation (the tire's ``relaxation_length`` sigma_alpha, [tire] of the vehicle file;
0.45 m for the paper car). A tire
builds up its side force over about sigma of travel, so F_y lags the kinematic slip angle of Eq. 7 by
~sigma/v_X (46 ms at 35 km/h). Eq. 17-18 take F_y at the kinematic angle; the a_Y measurement then pulls
v_Y to the angle that explains the lagged force, and that lag was the sideslip error left with
noise-free sensors (serpentine: beta RMSE 0.123 deg clean, 0.021 with a plant without relaxation).
Eq. R1 (ours): the contact patch carries the relaxed angle, d alpha_r / dt = |v_xw| / sigma (alpha - alpha_r),
and F_y is taken at alpha_r. The relaxed angle of each wheel is a state of the filter (X = [v_X, v_Y, r,
alpha_r,fl..rr], model.py): what a_Y measures is the force of the relaxed angles, and those carry the history
of v_Y; kept outside the state (known, not estimated), the filter had to learn v_Y from each step's share g of
the new angle alone, so its P_vy grew with the sample rate (at 1 kHz g is a tenth of its 100 Hz value: the
covariance tripled while the error halved). Their process noise is ``slip_angle_q`` (the relaxation model's
error); a start (and a restart) sets them to the kinematic angles with ``initial_slip_angle_std``. With
``relaxation_length = 0`` they follow the kinematic angle and F_y is the paper's.

Extension: low speed and standstill (``low_speed``). Below it the lateral model is singular (slip angles of
Eq. 7 divide by the speed). Its v_X rate used to be wrong as well (a brake torque held while the car stops
read as a braking force: the RLS saw T = F_X R with the wheel at rest, so Eq. 16 drove v_X to -1.6 m/s at
standstill), and Q_vx grew below ``low_speed`` to ``low_speed_q_vx`` at standstill so that the wheel speeds
held v_X. The RLS now gives a braked wheel held near rest the body's share of m a_x (services/tire_force_rls/
core.py, "Locked wheels"), so Eq. 16 at rest is the accelerometer's and ``low_speed_q_vx`` is 0 by default:
with it, the end of a split-mu ABS stop (every wheel locked below 1.5 m/s, then the body rocking on its
tires at up to 0.4 m/s) followed the locked wheels, and abs_split_mu_brake's v_X RMSE was 0.063 m/s on the
paper car (0.040 without it; the share of the last 1.5 s of the stop in it: 0.033). The yaw rate's rate,
Eq. 18's yaw moment, comes from those singular slip angles: below ``low_speed`` Q_r grows linearly to
``low_speed_q_r`` = 1 (rad/s)^2/s at rest (sqrt(q 0.1 s) = 0.3 rad/s: the yaw rate may change by 18 deg/s in
0.1 s, as the body does when it pivots about its locked wheels at the end of a split-mu stop and then rocks
on its tires at rest, 0.5 rad/s at 2 Hz in the simulator), so r follows the gyro there (abs_split_mu_brake,
paper car, after 8.8 s: 0.010 rad/s RMSE against the gyro's own 0.005, 0.022 without). Below ``low_speed`` of
the prior v_X: a row z_5: v_Y = 0 is measured with a standard deviation of
``rest_vy_std`` / (1 - |v_X|/low_speed), which holds v_Y at 0 at rest and fades out towards ``low_speed``
(no step when the car leaves that regime); beta is atan2(v_Y, max(|v_X|, low_speed)), 0 at rest and
continuous at ``low_speed``; the outputs carry ``low_speed`` = 1 (slips and slip angles are not estimates
there: the friction stage ignores them). Below ``low_speed`` a wheel's speed measures its rim, and the rim
runs ahead of the body or behind it by the rate at which the tire's carcass deflection changes
(omega R - v = u' + |v| u / sigma in a single-contact-point tire): as the car stops, the deflection a hard stop
stored is released, and in the simulator the wheels turned up to 0.4 m/s faster than the body in the last
0.3 s of a split-mu ABS stop, while z_4's standard deviation was the sensor's (|v_X error| / vx_std up to
7-9 there). The wheel's own evidence of it is its speed change beyond what a_X explains, e_i (spin-up,
above): beyond the gate's noise band, ``wheel_gate_sigmas`` x ``wheel_speed_noise_std``, it is added to the
wheel's sigma_i in z_4, with the weight 1 - |v_X|/low_speed (none at ``low_speed``, all of it at rest), so
a wheel whose rim moved against the body says so in R_4 and in the stated P_vx (``low_speed_rim_motion``).

Slip the force does not explain (``slip_excess_std``). Above ``low_speed`` the same e_i tells an ABS dip: a
braked wheel that ABS lets fall into deep slip and releases again drops behind the body faster than a_X
and its force's explained slip say, then returns to the road. In four-wheel ABS at a few m/s (the end of
``mu_step_braking`` on 0.3), all four wheels dipped together 0.2-0.3 m/s (5 %) below the car, inside both
gates (the spin-up gate is 0.5 m/s; the kinematic reference's band had grown over 5 s with no wheel rolling
freely), and z_4, their mean, took v_X 0.1-0.28 m/s low for a second, the same on every seed. So e_i in the
direction of the wheel's force (behind the body while braking, ahead of it while driving), past the noise
band, is added to the wheel's sigma_i in z_4, faded out towards rest (where ``low_speed_rim_motion`` counts
both directions, with the complementary weight): a dipping wheel weighs less and, when all dip, R_4 and P_vx
say so, while a wheel coming back from its dip (e_i against its force) keeps its weight, since it is the
one nearest the road. (Both directions at every speed was tried, and took that weight from the returning
wheels: docs/decisions.md.) No new constant.

Extension: gyro offset (``yaw_rate_offset_std``, ``yaw_rate_offset_drift``). A MEMS gyro reads
r + b_r, b_r a turn-on offset of a few tenths of a deg/s that wanders slowly; Eq. 18 takes the reading for r.
The filter then passes b_r through to its yaw rate, and through the lateral model into the sideslip: with
r off by b_r, v_Y' = a_Y - r v_X leans by b_r v_X, and the filter holds v_Y where the tires' force explains
that lean, so the sideslip error grows as the tires it believes get softer (the friction it is fed lower:
with the offset in, the true mu made beta worse than no feedback on mu_step_braking; with it known, the
feedback helped). b_r is a state (model.py, ``GYRO_OFFSET``): z_3 = r + b_r, a random walk of density
``yaw_rate_offset_drift``^2 started at 0 with ``yaw_rate_offset_std`` (a datasheet's turn-on offset, not the
simulator's) and kept across a gap (it is the sensor's). While the car moves it is seen through the lateral
model, as far as the other references of r allow: a_Y / v_X carries the accelerometer's offset
(0.05 m/s^2 / 20 m/s = 0.14 deg/s), the steering model the steering angle's, so the offset is learned to
about their size, not exactly (``analysis/yaw_rate_floor.py`` shows what is left, as logged and with the
offset known). At low speed a row z_6 ties r to the kinematic yaw rate of rolling without slip,
r = v_X tan(delta) / (l_f + l_r) (0 at rest), with the standard deviation ``rest_yaw_rate_std`` /
(1 - |v_X|/low_speed), as z_5 does v_Y: at a stop the gyro reads its offset alone. z_6 is measured only while
the gyro agrees with it (less the prior offset, within ``wheel_gate_sigmas`` standard deviations of the
offset, the gyro's noise and the row's own): at the end of a split-mu stop the car pivots about its locked
wheels at up to ~30 deg/s below 1 m/s, and a row that held it to Ackermann's yaw rate put the pivot into
the offset (yaw-rate RMSE 4.4 deg/s on abs_split_mu_brake). ``yaw_rate_offset_std = 0`` gives the paper's
filter (b_r = 0, no z_6). The ``state`` message carries b_r and its standard deviation
(``yaw_rate_offset``, ``yaw_rate_offset_std``), so a filter resumed from it keeps what it had learned
(:meth:`SRCKFStateFilter.seed_offset`; a seed whose offset is beyond ``wheel_gate_sigmas`` turn-on offsets is
refused, :meth:`SRCKFStateFilter.seed_consistent`).

Friction feedback (``mu_feedback``). The friction stage's mu enters F_y (Eq. 17-18) and Eq. 21 (on the
rows of v_Y and r: v_X's model takes the RLS forces, so its q does not depend on mu, ``kappa``). The tire's
Magic Formula describes it on its reference road (mu_0 = ``initial_mu`` = 1, Table 1); the similarity
scaling of Eq. 4 moves the curve to another road, and that changes the force well below the limit too
(F_y = mu Y_0(alpha/mu)). A wrong mu therefore biases F_y at every slip angle, whichever way it errs. By
default ("interval") the filter takes mu_0 clipped to the friction stage's 90 % interval [mu_lo, mu_hi]: the
reference road as long as the data allow it (then the feedback changes nothing), the nearest end of the
interval once the data exclude it (a road known to be icy, or one known to be better). "estimate" takes
the stage's best estimate ``mu`` (the paper's feedback), "upper" its ``mu_hi``, "off" always mu_0. A
safeguard in every mode: the road under the car carries at least the measured acceleration, so mu is at
least ``mu_floor_margin`` x sqrt(a_X^2 + a_Y^2)/g.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from services.common.jit import njit
from services.common.layout import (KernelStep, WireLayout, as_record, choice_index, config_dtype, new_record,
                                    pack_config, topic_layout)
from services.common.logformat import per_wheel
from services.common.params import GRAVITY, WHEELS, Z90, VehicleConfig, load_vehicle
from services.common.srckf import (cubature_points_into, measurement_update, normalized_innovation_squared,
                                   time_update)
from services.common.tire import TIRE, lateral_shape, mu_x0, pure_slip_of_utilization, sign, tire_record
from services.common.vehicle import VEHICLE, cg_speed, vehicle_record, vertical_load

from .model import (ALPHA, GYRO_OFFSET, MODEL_INPUTS, N_STATES, body_accelerations, kinematic_slip_angles,
                    kinematic_yaw_rate, measurement_model, process_model)
from .selfcheck import SELF_CHECK, self_check_messages, self_check_summary, self_check_update

_pos = {"lo": 0.0, "lo_open": True}
_nonneg = {"lo": 0.0}
#: The step (s) the shipped constants were calibrated at (per-step values / this = the densities here).
CALIBRATION_STEP = 0.01
#: The longest ``gap_time`` [s]: a step is predicted in at most MAX_GAP_TIME / max_step sub-steps.
MAX_GAP_TIME = 5.0
#: A resume seed (:meth:`SRCKFStateFilter.seed_consistent`) is taken if its v_X is within the first live sample's
#: wheel speeds (omega R) widened by SEED_SPEED_TOL + SEED_SPEED_TOL_REL * the fastest wheel's (slip under braking
#: or traction, up to ``gap_time`` of acceleration before the restart), and its yaw rate within
#: SEED_YAW_RATE_TOL of the gyro's.
SEED_SPEED_TOL = 2.0        # [m/s]
SEED_SPEED_TOL_REL = 0.2    # [-]
SEED_YAW_RATE_TOL = 0.5     # [rad/s]


@dataclass(frozen=True)
class StateFilterConfig:
    """TOML section ``[state_filter]``; physical units throughout, the same at any sample rate.

    Process noise is a spectral density q (Q = q T for a step of T s): [(m/s)^2/s] for v_X and v_Y,
    [(rad/s)^2/s] for r. Measurement variances are those of the measurement's error, whose correlation time
    is ``measurement_correlation_time`` (R = sigma^2 tau_m / T, at least the sensor's noise variance):
    [(m/s^2)^2] for a_X, a_Y, [(rad/s)^2] for r.

    The adaptive constants come from a ``vdse calibrate --start START --budget 300 --jobs 2`` run (grouped
    parameters, START = vdse/data/calibration_start.toml, Nelder-Mead, seed 0) on the calibration set at
    10 ms steps, converted to densities (x 1/10 ms). With them R_1 and R_2 sit at their upper bound (sigma 1
    m/s^2: the model carries v_Y and a_Y corrects it slowly) and R_3 adapts.

    Parameters
    ----------
    q_fixed : (3,) float
        The fixed-noise SRCKF baseline's process noise density (the paper's Q = diag(1e-4, 1e-4, 1e-6) per
        step, read at 10 ms steps).
    r_fixed : (3,) float
        The baseline's measurement variances (the paper's R = diag(1e-4, 1e-4, 1e-6)).
    c_q : (9,) float
        Eq. 21: q_i = (c_q[3i] |a_X| + c_q[3i+1] |a_Y| + c_q[3i+2] |r| + d_q[i]) / (kappa_i mu_max + rho_i),
        row-major, density per unit of |a| [m/s^2] or |r| [rad/s].
    d_q : (3,) float
        Eq. 21's constant density.
    kappa, rho : (3,) float
        Eq. 21's friction terms [-]. The v_X row has kappa = 0, rho = 1 (our change; the paper has 0.5, 0.5
        on every row, the same q on the reference road mu_0 = 1): its model (Eq. 16) takes the RLS forces,
        not the tire model, so how well mu is known does not change its error; with 0.5 the friction fed
        back made v_X worse wherever it was low (mu_step_braking: 7 % on the paper car at 100 Hz, the true
        mu too), since 1 / (0.5 mu + 0.5) raised Q_vx by half on 0.3.
    c_r1, d_r1, c_r21, d_r21, c_r22, d_r22, c_r3, d_r3 : float
        Eq. 22: R_1 = c_r1 (d_r1 - |a_X|), R_2 = c_r21 (d_r21 - |a_Y|) + c_r22 (d_r22 - |r|),
        R_3 = c_r3 (d_r3 - |r|) (variances; d in the unit of the measurement).
    q_min, q_max : (3,) float
        Eq. 35 bounds of the density q.
    r_min, r_max : (3,) float
        Eq. 35 bounds of the variances R_1..3.
    adaptive : bool
        False: the ASRCKF uses q_fixed / r_fixed (the SRCKF).
    measurement_correlation_time : float
        tau_m [s] of the measurement errors (module docstring).
    accel_noise_std : float
        The accelerometer's noise [m/s^2], the floor of R_1, R_2.
    yaw_rate_noise_std : float
        The gyro's noise [rad/s], the floor of R_3.
    initial_mu : float
        Friction used before the friction stage's first value, and always with ``mu_feedback = "off"``.
    initial_std : (3,) float
        Standard deviation of the first estimate [m/s, m/s, rad/s].
    initial_slip_angle_std : float
        ... of the first relaxed slip angles [rad].
    slip_angle_q : float
        Process noise density of the relaxed slip angles [rad^2/s] (the relaxation model's error).
    mu_feedback : str
        "interval" (mu_0 clipped to the friction interval), "estimate" (mu), "upper" (mu_hi) or "off"
        (module docstring).
    mu_floor_margin : float
        mu is at least this x the measured acceleration / g [-].
    mu_min, mu_max : float
        The friction input is clipped to this range [-].
    wheel_speed_measurement : bool
        The z_4 row (module docstring).
    wheel_speed_noise_std : float
        sigma of one wheel's speed reference at zero slip [m/s] (sensor noise and the slip model at rest).
    wheel_slip_std_gain : float
        sigma_i grows by this x |v| |lambda_i| [-].
    wheel_gate_sigmas : float
        A wheel enters z_4 when its speed is within this many standard deviations of the prior [-].
    wheel_gate_slip_gain : float
        ... the gate's standard deviation growing by this x |v| |lambda_i| [-].
    wheel_spin_gate : float
        A wheel stays out of z_4 while its speed ran ahead of (driving) or behind (braking) the measured
        a_X by more than this over the last ``wheel_spin_time`` [m/s] (module docstring, "spin-up").
    wheel_spin_time : float
        The time constant of that comparison [s].
    wheel_slide_time : float
        A wheel that the spin-up gate saw lock or spin up stays out of z_4 until its offset from the kinematic
        reference is back to what it was, at most this long [s] (module docstring, "spin-up"; 0: not at all).
    wheel_drift_gate : float
        A wheel stays out of z_4 while its speed runs ahead of (driving) or behind (braking) the kinematic
        reference by more than this, or more than ``wheel_gate_sigmas`` of the reference's and the wheel's
        standard deviation [m/s] (module docstring, "Kinematic reference"; 0: no reference, the filter of
        the gates above alone).
    free_rolling_utilization : float
        A wheel that transmits at most this |F_x| / F_z rolls freely: its speed teaches the kinematic
        reference [-].
    drift_gate_exempts_free_rolling : bool
        A wheel that rolls freely is never held out of z_4 (nor of the watchdog's restart) by the kinematic
        reference's drift gate: it carries no force to hold a slip with (module docstring, "Kinematic
        reference").
    braked_wheels_raise_reference : bool
        A braked wheel (not rolling freely) that runs ahead of the kinematic reference beyond its band on every
        sample for ``reference_restart_time`` says the reference is low (a braked wheel does not turn faster
        than the road, but for a release's overshoot, which does not last): it restarts at the second fastest
        braked wheel where that is above it (module docstring, "Kinematic reference").
    accel_offset_std : float
        The accelerometer's turn-on offset, 1-sigma [m/s^2]: the reference's bias at the start.
    accel_bias_drift : float
        How fast the reference's bias (the accelerometer's offset and the road's grade, g sin theta)
        wanders, as a random walk [m/s^2 per sqrt(s)].
    slip_control_limit : float
        The deepest slip |lambda| the car's ABS and TCS let a wheel reach [-] (the car maker states it; module
        docstring, "Beyond the road's peak"): a wheel whose force the lowest road carries beyond its peak
        too has a slip up to this.
    reference_restart_time : float
        Wheels that roll freely and are in z_4, but that the reference's gate has turned away on every
        sample for this long, restart its speed from them [s] (module docstring, "Kinematic reference"; 0:
        never); so does a braked wheel ahead of it for this long (``braked_wheels_raise_reference``). As
        long as the spin-up's memory (``wheel_spin_time``): a wheel's transient is over by then.
    forward_only : bool
        v_X is not below minus the gate's margin while no wheel turns backwards (module docstring,
        "bounded").
    wheel_gate_timeout : float
        With no wheel in z_4 for this long, v_X restarts from the wheels as after a gap [s] (module
        docstring, "bounded"; 0: never).
    low_speed : float
        Below this prior |v_X| [m/s] the low-speed terms apply (0: off, the paper).
    low_speed_q_vx : float
        Density added to q_vx at standstill [(m/s)^2/s] (linear in speed up to ``low_speed``; 0 by default
        since the RLS holds a braked wheel at rest: module docstring, "low speed").
    low_speed_q_r : float
        Density added to q_r at standstill [(rad/s)^2/s] (linear in speed up to ``low_speed``): Eq. 18's yaw
        moment comes from slip angles that are singular there (module docstring, "low speed").
    low_speed_rim_motion : bool
        Below ``low_speed`` a wheel's speed change beyond a_X, past the gate's noise band, is added to its
        sigma_i in z_4, faded in to rest: the rim moving against the body as the tire unwinds at a stop
        (module docstring, "low speed").
    slip_excess_std : bool
        A wheel's speed change beyond a_X in the direction of its force (behind the body while braking, ahead
        of it while driving), past the gate's noise band, is added to its sigma_i in z_4 above ``low_speed``
        (faded out towards rest, where ``low_speed_rim_motion`` counts both directions): slip that the force
        it carries does not explain, as in an ABS dip (module docstring, "Slip the force does not explain").
    rest_vy_std : float
        sigma of the z_5 row (v_Y = 0) at standstill [m/s].
    rest_yaw_rate_std : float
        sigma of the z_6 row (r = v_X tan(delta) / L, the kinematic yaw rate) at standstill [rad/s].
    yaw_rate_offset_std : float
        The gyro's turn-on offset, 1-sigma [rad/s]: the standard deviation of the offset state b_r at the
        start (module docstring, "Gyro offset"; 0: no offset state, the paper's filter).
    yaw_rate_offset_drift : float
        How fast the offset wanders, as a random walk [rad/s per sqrt(s)] (its density is the square; not
        used with ``yaw_rate_offset_std = 0``).
    max_step : float
        A longer step is predicted in sub-steps of at most this [s].
    gap_time : float
        A longer step (or one back in time) restarts the filter [s] (at most :data:`MAX_GAP_TIME`).
    recovery_time : float
        Outputs are flagged ``recovering`` this long after a restart [s].
    gap_bridge_jerk : float
        How fast the car's acceleration may change while no sample comes, as a random walk
        [m/s^2 per sqrt(s)]: the kinematic reference carried across a gap (:func:`bridge_restart`)
        is that uncertain (0: no bridge, every restart from the wheels).
    steer_hold : str
        The road-wheel angle over a predicted step: "first_order" (linear from delta(k-1) to delta(k)) or
        "zero_order" (delta(k-1), Table 2) (module docstring).
    """

    q_fixed: tuple[float, float, float] = (1e-2, 1e-2, 1e-4)
    r_fixed: tuple[float, float, float] = (1e-4, 1e-4, 1e-6)
    c_q: tuple[float, ...] = (0.00440865568651925, 0.00440865568651925, 0.022043278432596253,
                              4.3707054582765655e-06, 1.0926763645691412e-05, 4.370705458276565e-05,
                              0.38565471550196326, 0.7713094310039265, 7.713094310039265)
    d_q: tuple[float, float, float] = (0.022043278432596253, 2.1853527291382824e-05, 3.856547155019632)
    kappa: tuple[float, float, float] = (0.0, 0.5, 0.5)
    rho: tuple[float, float, float] = (1.0, 0.5, 0.5)
    c_r1: float = field(default=0.15269430265030284, metadata=_nonneg)
    d_r1: float = field(default=2652.7308130342244, metadata=_nonneg)
    c_r21: float = field(default=22.43577039303612, metadata=_nonneg)
    d_r21: float = field(default=6.519259122881789, metadata=_nonneg)
    c_r22: float = field(default=22.43577039303612, metadata=_nonneg)
    d_r22: float = field(default=0.3176003364636557, metadata=_nonneg)
    c_r3: float = field(default=0.0002519375558550821, metadata=_nonneg)
    d_r3: float = field(default=4.7693581832916125, metadata=_nonneg)
    q_min: tuple[float, float, float] = (1e-5, 1e-5, 1e-7)
    q_max: tuple[float, float, float] = (1.0, 1.0, 0.1)
    r_min: tuple[float, float, float] = (1e-6, 1e-6, 1e-8)
    r_max: tuple[float, float, float] = (1.0, 1.0, 1e-2)
    adaptive: bool = True
    measurement_correlation_time: float = field(default=0.01, metadata=_pos)
    accel_noise_std: float = field(default=0.08, metadata=_nonneg)
    yaw_rate_noise_std: float = field(default=0.0052, metadata=_nonneg)
    initial_mu: float = field(default=1.0, metadata={"lo": 0.05, "hi": 1.5})
    initial_std: tuple[float, float, float] = (0.5, 0.2, 0.02)
    initial_slip_angle_std: float = field(default=0.02, metadata=_pos)
    slip_angle_q: float = field(default=1e-4, metadata=_nonneg)
    mu_feedback: str = field(default="interval", metadata={"choices": ("interval", "estimate", "upper", "off")})
    mu_floor_margin: float = field(default=1.2, metadata=_nonneg)
    mu_min: float = field(default=0.05, metadata=_pos)
    mu_max: float = field(default=1.5, metadata=_pos)
    wheel_speed_measurement: bool = True
    wheel_speed_noise_std: float = field(default=0.03, metadata=_pos)
    wheel_slip_std_gain: float = field(default=1.0, metadata=_nonneg)
    wheel_gate_sigmas: float = field(default=3.0, metadata=_pos)
    wheel_gate_slip_gain: float = field(default=0.2, metadata=_nonneg)
    wheel_spin_gate: float = field(default=0.5, metadata=_pos)
    wheel_spin_time: float = field(default=0.25, metadata=_pos)
    wheel_slide_time: float = field(default=1.0, metadata=_nonneg)
    wheel_drift_gate: float = field(default=0.15, metadata=_nonneg)
    free_rolling_utilization: float = field(default=0.05, metadata=_nonneg)
    drift_gate_exempts_free_rolling: bool = True
    braked_wheels_raise_reference: bool = True
    accel_offset_std: float = field(default=0.05, metadata=_pos)
    accel_bias_drift: float = field(default=0.01, metadata=_nonneg)
    reference_restart_time: float = field(default=0.25, metadata=_nonneg)
    slip_control_limit: float = field(default=0.25, metadata={"lo": 0.0, "lo_open": True, "hi": 1.0})
    forward_only: bool = True
    wheel_gate_timeout: float = field(default=1.0, metadata=_nonneg)
    low_speed: float = field(default=1.5, metadata=_nonneg)
    low_speed_q_vx: float = field(default=0.0, metadata=_nonneg)
    low_speed_q_r: float = field(default=1.0, metadata=_nonneg)
    low_speed_rim_motion: bool = True
    slip_excess_std: bool = True
    rest_vy_std: float = field(default=0.02, metadata=_pos)
    rest_yaw_rate_std: float = field(default=0.002, metadata=_pos)
    yaw_rate_offset_std: float = field(default=math.radians(0.3), metadata=_nonneg)
    yaw_rate_offset_drift: float = field(default=1e-4, metadata=_nonneg)
    max_step: float = field(default=0.02, metadata=_pos)
    gap_time: float = field(default=0.25, metadata={"lo": 0.0, "lo_open": True, "hi": MAX_GAP_TIME})
    recovery_time: float = field(default=1.0, metadata=_nonneg)
    gap_bridge_jerk: float = field(default=2.0, metadata=_nonneg)
    steer_hold: str = field(default="first_order", metadata={"choices": ("first_order", "zero_order")})



#: The filter's parameters: the vehicle, its tire, the config and a derived value.
PARAMS = config_dtype(StateFilterConfig, extra=(("vehicle", VEHICLE), ("tire", TIRE), "adaptive_noise"))
FEEDBACK_INTERVAL = choice_index(StateFilterConfig, "mu_feedback", "interval")
FEEDBACK_UPPER = choice_index(StateFilterConfig, "mu_feedback", "upper")
FEEDBACK_OFF = choice_index(StateFilterConfig, "mu_feedback", "off")
STEER_FIRST_ORDER = choice_index(StateFilterConfig, "steer_hold", "first_order")

#: The most rows a measurement has: a_X, a_Y, r, z_4 (wheel speeds), z_5 (v_Y at rest), z_6 (r at rest).
MAX_ROWS = 6

#: The filter's state: x = [v_X, v_Y, r, alpha_r,fl..rr, b_r], its square root S, and what the next step needs
#: of this one.
STATE = np.dtype([
    ("started", "f8"),            # 1 once x holds an estimate
    ("has_inputs", "f8"),         # 1 once u(k-1) and z(k-1) below are known (0 after a restart from outputs)
    ("t_prev", "f8"),             # time of x [s]
    ("recover_until", "f8"),      # [s] outputs flagged `recovering` until then
    ("wheel_seen", "f8"),         # [s] the last update with a wheel in z_4 (or the start)
    ("x", "f8", (N_STATES,)),
    ("S", "f8", (N_STATES, N_STATES)),   # lower-triangular square root of P
    ("u_prev", MODEL_INPUTS),     # u(k-1)
    ("u", MODEL_INPUTS),          # u(k), while a step builds it (kernels allocate no record of their own)
    ("z_prev", "f8", (3,)),       # z(k-1): a_X, a_Y, r (the adaptive Q(k-1) of Eq. 21)
    ("innovation", "f8", (MAX_ROWS,)),   # z - z_pred of the last update (NIS), and its rows
    ("innovation_std", "f8", (MAX_ROWS, MAX_ROWS)),   # square root of its covariance
    ("rows", "f8"),
    ("check", SELF_CHECK),        # the self-checks of the vehicle file (selfcheck.py)
    ("wheel_speed_prev", "f8", (4,)),  # each wheel's slip-corrected CG speed of the previous sample [m/s]
    ("wheel_excess", "f8", (4,)),      # its change beyond the integrated a_X, fading with wheel_spin_time [m/s]
    ("wheel_slide", "f8", (4,)),       # -1: locked, +1: spun up (the spin-up gate fired), until it rolls again
    ("wheel_slide_offset", "f8", (4,)),  # its slip-corrected speed less the reference's before it slid [m/s]
    ("wheel_slide_since", "f8", (4,)),   # [s] when the latch was set
    ("ref", "f8", (2,)),               # the kinematic reference: speed [m/s] and the accelerometer's bias [m/s^2]
    ("ref_P", "f8", (2, 2)),           # its covariance
    ("ref_rejected", "f8"),            # [s] its gate has turned away every free-rolling wheel in z_4 this long
    ("ref_behind", "f8"),              # [s] a braked wheel has run ahead of it beyond its band this long
    ("bound_slip_sd", "f8"),           # > 0: v_X restarted from a wheel that only bounds it, with this slip
                                       # range (u.slip_range_sd) [-], not measured since
])

#: Inputs: the sensors, the RLS forces (with their std and their ``recovering`` flag) and (optional) the friction
#: stage's latest mu and its interval.
INPUTS = WireLayout.of_fields(("t", "ax", "ay", "yaw_rate", "steer", *per_wheel("omega"), *per_wheel("fx"),
                               *per_wheel("fx_std"), *per_wheel("mu"), *per_wheel("mu_lo"), *per_wheel("mu_hi"),
                               "recovering"),
                              optional={"fx_std": 0.0, "mu": 1.0, "mu_lo": 1.0, "mu_hi": 1.0, "recovering": 0.0})
#: Outputs: the ``state`` topic.
OUTPUTS = topic_layout("state")
#: The record types of the inputs and outputs (kernel constants).
INPUT_RECORD, OUTPUT_RECORD = INPUTS.dtype, OUTPUTS.dtype


# ---------------------------------------------------------------------------------------------- noise
@njit
def low_speed_fade(par, vx):
    """The low-speed terms' weight at speed vx: 1 - |vx| / ``low_speed`` below it (1 at rest), 0 from it on
    and with ``low_speed = 0`` (module docstring, "low speed")."""
    return max(0.0, 1.0 - abs(vx) / par.low_speed) if par.low_speed > 0.0 else 0.0


@njit
def speed_noise_band(par):
    """``wheel_gate_sigmas`` x ``wheel_speed_noise_std`` [m/s]: a wheel speed within it of another is the same
    speed as far as the sensor tells."""
    return par.wheel_gate_sigmas * par.wheel_speed_noise_std


@njit
def process_noise(par, z_prev, mu_max, vx_prior, T, Q):
    """Q(k-1) for a step of T s, diagonal: T x the density of Eq. 21 (adaptive) or ``q_fixed``, bounded by
    Eq. 35, plus the low-speed terms on v_X and r (``low_speed``, ``low_speed_q_vx``, ``low_speed_q_r``;
    ``vx_prior`` = the prior); the
    relaxed slip angles T x ``slip_angle_q``; the gyro offset T x ``yaw_rate_offset_drift``^2 (0 without an
    offset state, ``yaw_rate_offset_std = 0``)."""
    fade = low_speed_fade(par, vx_prior)
    low = (par.low_speed_q_vx * fade, 0.0, par.low_speed_q_r * fade)     # v_X, v_Y, r
    for i in range(3):
        if par.adaptive_noise == 0.0:
            q = par.q_fixed[i]
        else:
            v = (par.c_q[3 * i] * abs(z_prev[0]) + par.c_q[3 * i + 1] * abs(z_prev[1])
                 + par.c_q[3 * i + 2] * abs(z_prev[2]))
            q = min(max((v + par.d_q[i]) / (par.kappa[i] * mu_max + par.rho[i]), par.q_min[i]), par.q_max[i])
        Q[i] = (q + low[i]) * T
    for i in range(ALPHA, ALPHA + 4):
        Q[i] = par.slip_angle_q * T
    drift = par.yaw_rate_offset_drift if par.yaw_rate_offset_std > 0.0 else 0.0    # 0: no offset state
    Q[GYRO_OFFSET] = drift * drift * T


@njit
def per_sample_variance(par, variance, sensor_std, T):
    """R(k) of a measurement error of ``variance`` over a step of T s: variance tau_m / T, at least the
    sensor's own noise variance (module docstring)."""
    return max(sensor_std * sensor_std, variance * par.measurement_correlation_time / max(T, 1e-9))


@njit
def measurement_noise(par, z, T, R):
    """R(k) of a_X, a_Y, r, diagonal: the variances of Eq. 22 (adaptive) or ``r_fixed``, bounded by Eq. 35,
    per sample (:func:`per_sample_variance`)."""
    if par.adaptive_noise == 0.0:
        v0, v1, v2 = par.r_fixed[0], par.r_fixed[1], par.r_fixed[2]
    else:
        ax, ay, r = abs(z[0]), abs(z[1]), abs(z[2])
        v0 = min(max(par.c_r1 * (par.d_r1 - ax), par.r_min[0]), par.r_max[0])
        v1 = min(max(par.c_r21 * (par.d_r21 - ay) + par.c_r22 * (par.d_r22 - r), par.r_min[1]), par.r_max[1])
        v2 = min(max(par.c_r3 * (par.d_r3 - r), par.r_min[2]), par.r_max[2])
    R[0] = per_sample_variance(par, v0, par.accel_noise_std, T)
    R[1] = per_sample_variance(par, v1, par.accel_noise_std, T)
    R[2] = per_sample_variance(par, v2, par.yaw_rate_noise_std, T)


# ---------------------------------------------------------------------------------------------- inputs
@njit
def model_inputs(par, inp, u):
    """u(k) from the sample's inputs: loads (Eq. 8), the lateral curves at those loads, the mu used for F_y
    (``mu_feedback``, clipped to [mu_min, mu_max], at least ``mu_floor_margin`` x sqrt(a_X^2 + a_Y^2)/g:
    the road carries at least the measured acceleration), and each wheel's small slip and slip-corrected CG
    speed (once per sample, for the wheel-speed row, the spin-up gate and a restart)."""
    veh = par.vehicle
    u.steer = inp.steer
    u.cos_d = math.cos(inp.steer)
    u.sin_d = math.sin(inp.steer)
    u.yaw_rate_meas = inp.yaw_rate
    floor = par.mu_floor_margin * math.hypot(inp.ax, inp.ay) / GRAVITY
    for i in range(4):
        u.omega[i] = inp.omega[i]
        u.fx[i] = inp.fx[i]
        u.fz[i] = vertical_load(veh, i, inp.ax, inp.ay)
        if par.mu_feedback == FEEDBACK_OFF or inp.has_mu == 0.0:
            m = par.initial_mu
        elif par.mu_feedback == FEEDBACK_INTERVAL and inp.has_mu_lo != 0.0 and inp.has_mu_hi != 0.0:
            m = min(max(par.initial_mu, inp.mu_lo[i]), inp.mu_hi[i])
        elif par.mu_feedback == FEEDBACK_UPPER and inp.has_mu_hi != 0.0:
            m = inp.mu_hi[i]
        else:
            m = inp.mu[i]
        u.mu[i] = max(min(max(m, par.mu_min), par.mu_max), floor)
        explained_slip(par, inp, u, i, floor)
        B, C, D, E = lateral_shape(par.tire.b, u.fz[i])
        u.lateral[i, 0] = B
        u.lateral[i, 1] = C
        u.lateral[i, 2] = D
        u.lateral[i, 3] = E
    for i in range(4):              # after every F_z: cg_speed needs the whole u
        u.wheel_speed[i] = wheel_cg_speed(par, u, i)
    u.speed_row = 0.0
    u.ref_row = 0.0
    u.rest_row = 0.0
    u.rest_yaw_row = 0.0
    u.relax = 1.0 if par.tire.relaxation_length > 0.0 else 0.0


@njit
def explained_slip(par, inp, u, i, floor):
    """lambda_i, the slip the force wheel i carries explains on the road the friction stage knows, and its
    standard deviation from what it does not know (module docstring): the tire's pure-slip curve inverted at
    the utilization |F_X,i| / F_z,i (:func:`~services.common.tire.pure_slip_of_utilization`) at the friction
    estimate mu_i (the slip's median) and at the interval's ends mu_hi (the least slip) and mu_lo (the most);
    sd = (lambda(mu_lo) - lambda(mu_hi)) / (2 x 1.645), the interval being a 90 % one. Every mu is held in
    [``mu_min``, ``mu_max``], at >= ``floor`` (the road carries the measured acceleration) and at >= the
    utilization over the curve's peak (the road carries this wheel's force), so the slip falls with mu
    (at the peak it is the peak's slip, a lower bound of a slip beyond it), and the utilization at <= the
    interval's upper end times the peak (a force beyond what any plausible road carries is an RLS transient,
    as when a wheel locks). Where the lowest road of the wheel's own interval (mu_lo, held at >= the
    utilization over the peak; not the car's acceleration ``floor``, which does not say which wheel's road
    carries it) carries this force beyond its peak too, at a slip up to ``slip_control_limit``
    (|F_X| / F_z >= mu_lo mu'_0(``slip_control_limit`` / mu_lo), Eq. 4's similarity), the slip may be anywhere
    up to that limit (module docstring, "Beyond the road's peak"): ``u.slip_range_sd[i]`` =
    (``slip_control_limit`` - lambda(mu_lo)) / (2 x 1.645), else 0. (A brake that holds its wheel near rest
    carries its force without the rolling slip the curve describes; the RLS gives such a wheel the body's
    share of the force, not the commanded torque's: services/tire_force_rls/core.py, "Locked wheels".) Without
    a friction message (or ``mu_feedback = "off"``) mu_i = ``initial_mu`` and sd = 0. Sets
    ``u.small_slip[i]``, ``u.slip_sd[i]`` and ``u.slip_range_sd[i]``."""
    if par.mu_feedback == FEEDBACK_OFF or inp.has_mu == 0.0:
        mc = lo = hi = par.initial_mu
    elif inp.has_mu_lo != 0.0 and inp.has_mu_hi != 0.0:
        lo = inp.mu_lo[i]
        hi = inp.mu_hi[i]
        mc = min(max(inp.mu[i], lo), hi)
    else:
        mc = lo = hi = inp.mu[i]
    util = abs(u.fx[i]) / max(u.fz[i], 1.0)
    peak = par.tire.peak_mu
    hi = max(min(max(hi, par.mu_min), par.mu_max), floor)
    util = min(util, hi * peak)     # beyond the highest road's peak: not the road's force (a transient)
    carried = max(floor, util / peak)
    mc = min(max(min(max(mc, par.mu_min), par.mu_max), carried), hi)
    own = min(max(min(max(lo, par.mu_min), par.mu_max), util / peak), hi)   # the lowest road of this wheel's data
    lo = max(own, floor)
    lam = pure_slip_of_utilization(par.tire, util, mc)
    u.small_slip[i] = sign(u.fx[i]) * lam
    most = pure_slip_of_utilization(par.tire, util, lo)
    if hi > lo:
        least = pure_slip_of_utilization(par.tire, util, hi)
        u.slip_sd[i] = (most - least) / (2.0 * Z90)
    else:
        u.slip_sd[i] = 0.0
    if util > 0.0 and util >= own * abs(mu_x0(par.tire, par.slip_control_limit / own)):
        # the lowest road carries this force beyond its peak too (at a slip up to the slip control's limit);
        # the wheel's own: the car's acceleration (``floor``) does not say which wheel's road carries it
        rising = most if lo == own else pure_slip_of_utilization(par.tire, util, own)
        beyond = par.slip_control_limit - rising
        u.slip_range_sd[i] = max(beyond, 0.0) / (2.0 * Z90)
    else:
        u.slip_range_sd[i] = 0.0


@njit
def wheel_cg_speed(par, u, i):
    """Wheel i's speed omega_i R / (1 + lambda_i) mapped to the CG (Eq. 6 with the measured yaw rate) [m/s]."""
    veh = par.vehicle
    return cg_speed(veh, i, u.omega[i] * veh.wheel_radius / (1.0 + u.small_slip[i]), u.cos_d, u.sin_d,
                    u.yaw_rate_meas)


@njit
def wheel_excess_update(par, st, u, ax, T, restart):
    """Each wheel's speed change beyond what the measured a_X explains (module docstring, "spin-up"):
    e_i <- (e_i + (v_i - v_i,prev) - a_X T) exp(-T / ``wheel_spin_time``); 0 at a (re)start."""
    fade = math.exp(-T / par.wheel_spin_time) if T > 0.0 else 1.0
    for i in range(4):
        v = u.wheel_speed[i]
        if restart:
            st.wheel_excess[i] = 0.0
        else:
            st.wheel_excess[i] = (st.wheel_excess[i] + (v - st.wheel_speed_prev[i]) - ax * T) * fade
        st.wheel_speed_prev[i] = v


@njit
def spin_gate(par, u, excess, i):
    """The spin-up gate on wheel i (module docstring, "spin-up"): -1 when its e_i is beyond
    -``wheel_spin_gate`` while it brakes (locking), +1 beyond +``wheel_spin_gate`` while it drives (spinning
    up), else 0."""
    if excess[i] < -par.wheel_spin_gate and u.fx[i] < 0.0:
        return -1.0
    if excess[i] > par.wheel_spin_gate and u.fx[i] > 0.0:
        return 1.0
    return 0.0


@njit
def wheel_slide_update(par, st, u, excess, t, restart):
    """Each wheel's slide latch (module docstring, "spin-up"): set when the spin-up gate fires in the direction
    of the wheel's force (e_i < -``wheel_spin_gate`` braking: locking; > it driving: spinning up), with the
    wheel's offset from the kinematic reference before it (its offset now less e_i, the change that the gate
    saw); cleared once that offset is back within ``wheel_drift_gate`` of it (the wheel turns with the road
    again, as far as the accelerometer integrated tells), after ``wheel_slide_time`` (a slide that lasts is
    a slip controller's steady slip, which the drift gate and the slip range judge, or a gate misled by a
    grade), and at a (re)start. Off without a reference (``wheel_drift_gate = 0``)."""
    for i in range(4):
        if restart or par.wheel_drift_gate <= 0.0 or par.wheel_slide_time <= 0.0:
            st.wheel_slide[i] = 0.0
            continue
        d = u.wheel_speed[i] - st.ref[0]
        if st.wheel_slide[i] != 0.0:
            if (st.wheel_slide[i] * (d - st.wheel_slide_offset[i]) <= par.wheel_drift_gate
                    or t - st.wheel_slide_since[i] > par.wheel_slide_time):
                st.wheel_slide[i] = 0.0
        else:
            fired = spin_gate(par, u, excess, i)
            if fired != 0.0:
                st.wheel_slide[i] = fired
                st.wheel_slide_offset[i] = d - excess[i]
                st.wheel_slide_since[i] = t


@njit
def within_gate(par, u, i, v_ref, var_ref):
    """Whether wheel i's slip-corrected speed is within ``wheel_gate_sigmas`` standard deviations of a
    reference speed of variance var_ref (its own: :func:`wheel_gate_std`)."""
    g = wheel_gate_std(par, u, i)
    return abs(u.wheel_speed[i] - v_ref) <= par.wheel_gate_sigmas * math.sqrt(var_ref + g * g)


@njit
def reference_start(par, st, v, v_sd, keep_bias, T):
    """The kinematic reference at a (re)start: speed v with standard deviation v_sd; the bias kept (its
    variance grown by its random walk over T) or 0 with ``accel_offset_std``."""
    if keep_bias:
        st.ref_P[1, 1] += par.accel_bias_drift * par.accel_bias_drift * max(T, 0.0)
    else:
        st.ref[1] = 0.0
        st.ref_P[1, 1] = par.accel_offset_std * par.accel_offset_std
    st.ref[0] = v
    st.ref_P[0, 0] = v_sd * v_sd
    st.ref_P[0, 1] = 0.0
    st.ref_P[1, 0] = 0.0
    st.ref_behind = 0.0


@njit
def reference_propagated(par, st, ax, r, vy, noise_var, T):
    """The kinematic reference after T s, not written back: v_k + (a_X - b + r v_Y) T, its covariance with
    ``noise_var`` [(m/s)^2] added to P_k for what the accelerometer's a_X does not tell, and b's random walk
    of density ``accel_bias_drift``^2. Returns (v, P_00, P_01, P_11)."""
    P = st.ref_P
    v = st.ref[0] + (ax - st.ref[1] + r * vy) * T
    p00 = P[0, 0] - 2.0 * T * P[0, 1] + T * T * P[1, 1] + noise_var
    return v, p00, P[0, 1] - T * P[1, 1], P[1, 1] + par.accel_bias_drift * par.accel_bias_drift * T


@njit
def reference_set(st, v, p00, p01, p11):
    """The kinematic reference := speed v with the covariance [[p00, p01], [p01, p11]]."""
    st.ref[0] = v
    st.ref_P[0, 0] = p00
    st.ref_P[0, 1] = p01
    st.ref_P[1, 0] = p01
    st.ref_P[1, 1] = p11


@njit
def bridge_restart(par, st, ax, braking, v_w, sd_w, T):
    """Whether a restart after a gap of T s takes the kinematic reference carried across it (module
    docstring, "A bridge across a short gap"), and that reference: v_k + (a - b + r v_Y) T with a the mean
    of the last a_X before the gap and the first after it (the trapezoid), P_k grown by both ends'
    accelerometer noise, sigma_a^2 T^2 / 2, and by what a_X did meanwhile that the trapezoid misses, a
    random walk of density ``gap_bridge_jerk``^2 pinned at both ends (a Brownian bridge, whose integral has
    variance q^2 T^3 / 12). Taken where it states a smaller standard deviation than the wheel's ``sd_w``
    and agrees with the wheel as a bound (a braked wheel is not faster than the road, a driven one not
    slower: within ``wheel_gate_sigmas`` of both). Returns (taken, v, P_00, P_01, P_11)."""
    if (par.gap_bridge_jerk <= 0.0 or par.wheel_drift_gate <= 0.0 or st.has_inputs == 0.0 or not T > 0.0
            or math.isnan(v_w)):      # (no a_X before the gap after a restart from outputs)
        return False, math.nan, 0.0, 0.0, 0.0
    q = par.gap_bridge_jerk
    v, p00, p01, p11 = reference_propagated(
        par, st, 0.5 * (st.z_prev[0] + ax), st.x[2], st.x[1],
        0.5 * (par.accel_noise_std * T) ** 2 + q * q * T ** 3 / 12.0, T)
    taken = p00 < sd_w * sd_w
    if taken:
        margin = par.wheel_gate_sigmas * math.sqrt(p00 + sd_w * sd_w)
        taken = v >= v_w - margin if braking else v <= v_w + margin
    return taken, v, p00, p01, p11


@njit
def reference_predict(par, st, ax, r, vy, T):
    """The kinematic reference over T: v' = a_X - b + r v_Y (the accelerometer, less its bias), b a random
    walk of density ``accel_bias_drift``^2; the accelerometer's noise integrated as white."""
    if T <= 0.0:
        return
    v, p00, p01, p11 = reference_propagated(par, st, ax, r, vy, (par.accel_noise_std * T) ** 2, T)
    reference_set(st, v, p00, p01, p11)


@njit
def reference_update(par, st, u, ax, vx_prior, T, step):
    """The kinematic reference corrected by the wheels that roll freely (|F_x| / F_z at most
    ``free_rolling_utilization``, in z_4 this sample, within the gate of the reference), by the mean of their
    slip-corrected speeds, or by v = 0 when the car stands (every wheel within ``wheel_gate_sigmas`` of the
    wheel speed noise of 0, the prior below ``low_speed`` and the accelerometer, less its bias, within
    ``wheel_gate_sigmas`` of its noise of 0: four wheels locked in a slide read 0 too, but decelerate the
    car), with the variance per sample as z_4's; and standing, b by a_X (the accelerometer's noise per
    sample)."""
    z = 0.0
    n = 0
    zc = 0.0          # the free-rolling wheels in z_4 that the gate turned away: their speeds, their largest gate std
    nc = 0
    gc = 0.0
    sd = par.wheel_speed_noise_std
    rest = abs(vx_prior) < par.low_speed and abs(ax - st.ref[1]) <= par.wheel_gate_sigmas * par.accel_noise_std
    for i in range(4):
        v = u.wheel_speed[i]
        if abs(v) > speed_noise_band(par):
            rest = False
        free = rolls_freely(par, u, i)
        if free and u.speed_weights[i] > 0.0:
            if within_gate(par, u, i, st.ref[0], st.ref_P[0, 0]):
                z += v
                n += 1
            else:
                zc += v
                nc += 1
                gc = max(gc, wheel_gate_std(par, u, i))
    if (par.braked_wheels_raise_reference != 0.0 and n == 0 and forces_brake(u)
            and abs(vx_prior) >= par.low_speed):        # (standing needs the prior below low_speed)
        reference_below_braked(par, st, u, step)
    else:
        st.ref_behind = 0.0
    if rest or n > 0:
        st.bound_slip_sd = 0.0               # measured: by a wheel that rolls freely, or standing
    if rest or n > 0 or nc == 0:
        st.ref_rejected = 0.0
    else:
        st.ref_rejected += step
        if par.reference_restart_time > 0.0 and st.ref_rejected > par.reference_restart_time:
            # locked out: the wheels that roll freely, and that z_4 took, have disagreed with it for
            # reference_restart_time; it restarts from them (the bias kept), as the filter's gate does
            reference_start(par, st, zc / nc, gc, True, 0.0)
            st.ref_rejected = 0.0
            st.bound_slip_sd = 0.0
            return
    if rest:
        z, n = 0.0, 1
        # standing, the car does not accelerate either: a_X reads b alone (a zero-acceleration update, as an
        # inertial navigator's at a stop), with the accelerometer's noise per sample
        a_sd = par.accel_noise_std
        reference_correct(st, 0.0, 1.0, ax, per_sample_variance(par, a_sd * a_sd, a_sd, T))
    if n == 0:
        return
    reference_correct(st, 1.0, 0.0, z / n, per_sample_variance(par, sd * sd, 0.5 * sd, T))


@njit
def reference_below_braked(par, st, u, step):
    """While the forces brake, the prior v_X is at least ``low_speed`` (below it the rims move against the body
    as the tires unwind: module docstring, "low speed") and no wheel rolls freely in the reference's gate: a
    braked wheel (not rolling freely) ahead of the reference by more than ``wheel_drift_gate`` and its gate on
    every sample for ``reference_restart_time`` restarts it at the second fastest braked wheel
    (:func:`restart_speed`, a bound from below near the road), where that is above it, the bias kept (module
    docstring, "Kinematic reference")."""
    ahead = False
    braked = np.empty(4, dtype=np.bool_)
    for i in range(4):
        braked[i] = u.fx[i] < 0.0
        if (braked[i] and not rolls_freely(par, u, i) and u.wheel_speed[i] - st.ref[0] > par.wheel_drift_gate
                and not within_gate(par, u, i, st.ref[0], st.ref_P[0, 0])):
            ahead = True
    st.ref_behind = st.ref_behind + step if ahead else 0.0
    if par.reference_restart_time <= 0.0 or st.ref_behind <= par.reference_restart_time:
        return
    v, sd, _ = restart_speed(par, u, braked)
    if not math.isnan(v) and v > st.ref[0]:
        reference_start(par, st, v, sd, True, 0.0)


@njit
def reference_correct(st, h0, h1, z, R):
    """The kinematic reference's Kalman update with one scalar measurement z = h0 v_k + h1 b (variance R)."""
    P = st.ref_P
    ph0 = P[0, 0] * h0 + P[0, 1] * h1          # P h
    ph1 = P[1, 0] * h0 + P[1, 1] * h1
    s = h0 * ph0 + h1 * ph1 + R
    k0 = ph0 / s
    k1 = ph1 / s
    e = z - (h0 * st.ref[0] + h1 * st.ref[1])
    st.ref[0] += k0 * e
    st.ref[1] += k1 * e
    p00 = P[0, 0] - k0 * ph0                    # P - K (P h)^T
    p01 = P[0, 1] - k0 * ph1
    p11 = P[1, 1] - k1 * ph1
    P[0, 0] = p00
    P[0, 1] = p01
    P[1, 0] = p01
    P[1, 1] = p11


@njit
def rolls_freely(par, u, i):
    """Whether wheel i transmits at most ``free_rolling_utilization`` of its load in force (|F_x| / F_z)."""
    return abs(u.fx[i]) <= par.free_rolling_utilization * max(u.fz[i], 1.0)


@njit
def drifting(par, st, u, i):
    """Whether wheel i's slip-corrected speed runs ahead of (driving) or behind (braking) the kinematic
    reference by more than ``wheel_drift_gate`` and ``wheel_gate_sigmas`` of their standard deviations; never
    for a wheel that rolls freely where ``drift_gate_exempts_free_rolling`` (module docstring, "Kinematic
    reference")."""
    if par.wheel_drift_gate <= 0.0:
        return False
    if par.drift_gate_exempts_free_rolling != 0.0 and rolls_freely(par, u, i):
        return False
    d = u.wheel_speed[i] - st.ref[0]
    if abs(d) <= par.wheel_drift_gate or within_gate(par, u, i, st.ref[0], st.ref_P[0, 0]):
        return False
    return (d > 0.0 and u.fx[i] > 0.0) or (d < 0.0 and u.fx[i] < 0.0)


@njit
def wheel_gate_std(par, u, i):
    """g_i, the standard deviation of wheel i's slip-corrected speed v_i in the wheel gate (module
    docstring): the sensor's noise, ``wheel_gate_slip_gain`` of the slip correction lambda_i and the slip's
    own standard deviation on the road as known (:func:`explained_slip`), both times |v_i|."""
    v = abs(u.wheel_speed[i])
    return par.wheel_speed_noise_std + v * (par.wheel_gate_slip_gain * abs(u.small_slip[i]) + u.slip_sd[i])


@njit
def wheel_below_peak_in_z4(u):
    """Whether a wheel in z_4 this sample is one whose force no road of the interval carries beyond its peak
    (``u.slip_range_sd`` = 0): its speed measures v_X."""
    if u.speed_row == 0.0:
        return False
    for i in range(4):
        if u.speed_weights[i] > 0.0 and u.slip_range_sd[i] <= 0.0:
            return True
    return False


@njit
def wheels_at_peak_variance(u):
    """While every wheel in z_4 may be beyond the road's peak (``u.slip_range_sd`` > 0), the variance of their
    common slip error there, (sum_i w_i |v_i| slip_range_sd_i)^2 (one error of every wheel, not
    independent ones: the car's slip control holds them all); 0 when a wheel in z_4 is below its peak or z_4
    is not measured (module docstring, "Beyond the road's peak")."""
    if u.speed_row == 0.0 or wheel_below_peak_in_z4(u):
        return 0.0
    b = 0.0
    for i in range(4):
        b += u.speed_weights[i] * abs(u.wheel_speed[i]) * u.slip_range_sd[i]
    return b * b


@njit
def reference_band_variance(par, st):
    """The variance of v_X about the truth while the wheels in z_4 tell it only to a slip range: the kinematic
    reference's P_k and the band its drift gate (:func:`drifting`) lets a wheel stray from it,
    b = max(``wheel_drift_gate``, ``wheel_gate_sigmas`` sqrt(P_k)), as a uniform spread, b^2 / 3; infinite
    without a reference (``wheel_drift_gate = 0``)."""
    if par.wheel_drift_gate <= 0.0:
        return math.inf
    p = st.ref_P[0, 0]
    b = max(par.wheel_drift_gate, par.wheel_gate_sigmas * math.sqrt(max(p, 0.0)))
    return p + b * b / 3.0


@njit
def raise_vx_variance(out, var):
    """The state message's P_vx raised to ``var`` where it is below, the v_X row and column scaled with it (the
    correlations kept)."""
    if var <= out.cov[0]:
        return
    c = math.sqrt(var / max(out.cov[0], 1e-300))
    out.cov[0] = var
    for j in (1, 2):
        out.cov[j] *= c
        out.cov[3 * j] *= c


@njit
def wheel_speed_measurement(par, u, excess, slide, vx_prior, var_vx_prior, T):
    """z_4 and its per-sample variance (module docstring): the wheels whose slip-corrected speed agrees with
    the prior, weighted by 1/sigma_i^2 (sigma_i counts the wheel's speed change beyond a_X, ``excess``, past
    its noise band: below ``low_speed`` in either direction, above it in the direction of its force; module
    docstring, "low speed" and "Slip the force does not explain"). Sets ``u.speed_weights`` and
    ``u.speed_row``; returns (z_4, R_4), or (nan, nan) when no wheel agrees."""
    z = 0.0
    wsum = 0.0
    sd_min = math.inf
    slow = low_speed_fade(par, vx_prior)
    fade = slow if par.low_speed_rim_motion != 0.0 else 0.0
    band = speed_noise_band(par)
    for i in range(4):
        v = u.wheel_speed[i]
        sd = par.wheel_speed_noise_std + abs(v) * (par.wheel_slip_std_gain * abs(u.small_slip[i]) + u.slip_sd[i])
        # the wheel's speed change beyond a_X past the noise band: towards rest in either direction (the rim
        # moving against the body as the carcass unwinds), towards low_speed and above in its force's
        # direction only (slip its force does not explain, an ABS dip): module docstring
        sd += fade * max(abs(excess[i]) - band, 0.0)
        if par.slip_excess_std != 0.0:
            sd += (1.0 - slow) * max(sign(u.fx[i]) * excess[i] - band, 0.0)
        u.speed_weights[i] = 0.0
        spinning = spin_gate(par, u, excess, i) != 0.0 or u.wheel_drift[i] != 0.0 or slide[i] != 0.0
        if not spinning and within_gate(par, u, i, vx_prior, var_vx_prior):
            w = 1.0 / (sd * sd)
            u.speed_weights[i] = w
            z += w * v
            wsum += w
            sd_min = min(sd_min, sd)
    if wsum == 0.0:
        return math.nan, math.nan
    for i in range(4):
        u.speed_weights[i] /= wsum
    u.speed_row = 1.0
    sensor = par.wheel_speed_noise_std * 0.5
    return z / wsum, per_sample_variance(par, sd_min * sd_min, sensor, T)


@njit
def state_variance(S, i):
    """P_ii of the square root S (the squared norm of row i)."""
    v = 0.0
    for j in range(S.shape[1]):
        v += S[i, j] * S[i, j]
    return v


@njit
def vx_variance(S):
    """P_vx of the square root S."""
    return state_variance(S, 0)


@njit
def rest_yaw_rate_agrees(par, u, gyro, x, S):
    """Whether the low-speed row z_6 (r = the kinematic yaw rate) holds (module docstring, "Gyro offset"):
    the gyro, less the prior offset, within ``wheel_gate_sigmas`` standard deviations (the offset's, the
    gyro's noise and z_6's own) of the kinematic yaw rate at the prior v_X. A car that slides at low speed
    (it pivots about its locked wheels at the end of a split-mu stop) does not roll as Ackermann says."""
    if par.yaw_rate_offset_std <= 0.0:
        return False
    kin = kinematic_yaw_rate(par.vehicle, x[0], u.steer)
    sd = math.sqrt(state_variance(S, GYRO_OFFSET) + par.yaw_rate_noise_std * par.yaw_rate_noise_std
                   + par.rest_yaw_rate_std * par.rest_yaw_rate_std)
    return abs(gyro - x[GYRO_OFFSET] - kin) <= par.wheel_gate_sigmas * sd


@njit
def forward_bound(par, u, x):
    """v_X >= -m, m = ``wheel_gate_sigmas`` x ``wheel_speed_noise_std``, while no wheel turns backwards
    faster than m (module docstring, "bounded"): braking forces stop a car, they do not reverse it."""
    veh = par.vehicle
    m = speed_noise_band(par)
    for i in range(4):
        if cg_speed(veh, i, u.omega[i] * veh.wheel_radius, u.cos_d, u.sin_d, u.yaw_rate_meas) < -m:
            return
    x[0] = max(x[0], -m)


@njit
def gate_watchdog(par, st, t, u, x, S):
    """No wheel in z_4 for ``wheel_gate_timeout``: v_X restarts from the wheels (:func:`restart_speed`, as
    after a gap), uncorrelated with the other states, and the outputs are flagged ``recovering`` (module
    docstring, "bounded")."""
    if par.wheel_gate_timeout <= 0.0 or t - st.wheel_seen <= par.wheel_gate_timeout:
        return
    counted = np.ones(4, dtype=np.bool_)
    for i in range(4):
        counted[i] = u.wheel_drift[i] == 0.0 and st.wheel_slide[i] == 0.0
    v, sd, slip_range = restart_speed(par, u, counted)
    if math.isnan(v):
        return
    if slip_range > 0.0:    # a wheel that only bounds v_X: the state message says so (write_outputs)
        st.bound_slip_sd = max(st.bound_slip_sd, slip_range)
    x[0] = v
    for j in range(N_STATES):
        S[0, j] = 0.0
        S[j, 0] = 0.0
    S[0, 0] = max(sd, par.wheel_speed_noise_std)
    st.wheel_seen = t
    st.recover_until = max(st.recover_until, t + par.recovery_time)


# ---------------------------------------------------------------------------------------------- steps
@njit
def predict(par, st, t, x, S):
    """Table 2, steps 2-7: the prior (x, S) at t from the state at t_prev with u(k-1) and Q(k-1), in
    sub-steps of at most ``max_step``; the steering angle at each sub-step's middle between delta(k-1) and
    delta(k) (``steer_hold``, module docstring)."""
    u = st.u_prev
    T = t - st.t_prev
    n = max(1, int(math.ceil(T / par.max_step - 1e-9)))
    u.dt = T / n
    Q = np.empty(N_STATES)
    process_noise(par, st.z_prev, (u.mu[0] + u.mu[1] + u.mu[2] + u.mu[3]) / 4.0, st.x[0], u.dt, Q)
    sqrt_q = np.sqrt(Q)
    X = np.empty((2 * N_STATES, N_STATES))
    Xp = np.empty((2 * N_STATES, N_STATES))
    x[:] = st.x
    S[:, :] = st.S
    d0 = u.steer
    d1 = st.u.steer if par.steer_hold == STEER_FIRST_ORDER else d0    # u(k) is at hand (module docstring)
    for j in range(n):
        u.steer = d0 + (j + 0.5) / n * (d1 - d0)          # at the sub-step's middle
        u.cos_d = math.cos(u.steer)
        u.sin_d = math.sin(u.steer)
        cubature_points_into(x, S, X)
        process_model(par, u, X, Xp)
        time_update(Xp, sqrt_q, x, S)


@njit
def update(par, st, t, u, z, R, x, S, x_new, S_new, innovation, S_z):
    """Table 2, steps 8-18: the posterior from the prior (x, S) with z(k), u(k), R(k)."""
    X = np.empty((2 * N_STATES, N_STATES))
    cubature_points_into(x, S, X)
    Z = np.empty((2 * N_STATES, z.shape[0]))
    measurement_model(par, u, X, Z)
    measurement_update(x, X, Z, z, np.sqrt(R), x_new, S_new, innovation, S_z)


@njit
def write_outputs(par, st, t, u, inp, out):
    """The state message at the posterior st.x: body states, sideslip, per-wheel forces, slip ratio and
    kinematic slip angle, the covariance of [v_X, v_Y, r]."""
    x = st.x
    w = np.empty((4, 4))
    body_accelerations(par, u, x, w[0], w[1], w[2], w[3])
    for i in range(4):
        alpha = math.atan(w[2, i])
        out.fx[i] = u.fx[i]
        out.fx_std[i] = inp.fx_std[i]
        out.fy[i] = w[3, i]
        out.fz[i] = u.fz[i]
        out.slip[i] = w[1, i]
        out.alpha[i] = alpha
    slow = par.low_speed > 0.0 and abs(x[0]) < par.low_speed
    out.t = t
    out.vx = x[0]
    out.vy = x[1]
    out.yaw_rate = x[2]
    out.beta = math.atan2(x[1], max(abs(x[0]), par.low_speed if slow else 1e-3))
    out.low_speed = 1.0 if slow else 0.0
    out.ay = inp.ay
    out.recovering = 1.0 if t < st.recover_until or inp.recovering != 0.0 else 0.0
    S = st.S
    out.yaw_rate_offset = x[GYRO_OFFSET]
    out.yaw_rate_offset_std = math.sqrt(state_variance(S, GYRO_OFFSET))
    out.ax_bias = st.ref[1]
    out.ax_bias_std = math.sqrt(max(st.ref_P[1, 1], 0.0))
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for m in range(N_STATES):
                acc += S[i, m] * S[j, m]
            out.cov[3 * i + j] = acc
    if u.ref_row != 0.0:
        # v_X from the kinematic reference alone: known no better than the reference. Its row, per sample,
        # takes the samples as independent, but the reference's error is one slow drift, so the filter's own
        # P_vx shrinks below it; the v_X row and column are scaled up to P_k
        raise_vx_variance(out, st.ref_P[0, 0])
    else:
        # every wheel in z_4 may be beyond the road's peak: their speeds tell v_X only to the slip range the
        # car's slip control allows, one error of them all that z_4's per-sample rows average away; v_X is
        # known to the better of that and the reference's band (module docstring, "Beyond the road's peak")
        if st.bound_slip_sd > 0.0:       # restarted from such a wheel: a slip error that it keeps (its speed's)
            e = x[0] * st.bound_slip_sd
            raise_vx_variance(out, min(e * e, reference_band_variance(par, st)))
        else:
            peak_var = wheels_at_peak_variance(u)
            if peak_var > 0.0:
                raise_vx_variance(out, min(peak_var, reference_band_variance(par, st)))


@njit
def start_slip_angles(par, u, x, S):
    """The relaxed slip angles of a start: the kinematic ones at (x[0], x[1], x[2]), with
    ``initial_slip_angle_std`` on S's diagonal."""
    a = np.empty(4)
    v = np.empty(4)
    kinematic_slip_angles(par, u, x[0], x[1], x[2], a, v)
    for i in range(4):
        x[ALPHA + i] = a[i]
        S[ALPHA + i, ALPHA + i] = par.initial_slip_angle_std


@njit
def forces_brake(u):
    """True while the RLS forces of the four wheels add up to braking."""
    return u.fx[0] + u.fx[1] + u.fx[2] + u.fx[3] < 0.0


@njit
def restart_speed(par, u, counted):
    """v_X of a restart after a gap (module docstring): the wheel speeds mapped to the CG as z_4 maps them
    (slip-corrected by the force each carries); while the forces brake, the second fastest of the
    ``counted`` wheels (a braked wheel never turns faster than the road under it; the second, so that one
    wheel's overshoot, e.g. when a locked wheel is released, does not count), else the second slowest (a
    driven one never turns slower). Returns (v_X, sigma, s): sigma is that wheel's gate standard deviation
    (:func:`wheel_gate_std`: the wheel as a bound), s, while the forces drive, its slip range where its force
    may be beyond the road's peak (``u.slip_range_sd``; 0 where not, and while braking: module docstring,
    "Beyond the road's peak"); (nan, 0, 0) when fewer than two wheels are counted."""
    braking = forces_brake(u)
    key = np.empty(4)
    n = 0
    for i in range(4):
        if counted[i]:
            key[i] = u.wheel_speed[i]
            n += 1
        else:                            # sorted to the end that is not picked
            key[i] = -math.inf if braking else math.inf
    if n < 2:
        return math.nan, 0.0, 0.0
    order = np.argsort(key)
    k = order[2] if braking else order[1]
    return u.wheel_speed[k], wheel_gate_std(par, u, k), 0.0 if braking else u.slip_range_sd[k]


@njit
def recovery_bound(par, u, excess, x, S):
    """While recovering from a gap and the forces brake: the car is at least as fast as its second fastest
    braked wheel (:func:`restart_speed`); a prior below that bound by more than the wheel gate moves to it.
    A wheel whose speed rose by more than ``wheel_spin_gate`` beyond the body's since the restart
    (``excess``, :func:`wheel_excess_update`) counts only up to the fastest wheel that did not (plus its
    gate): a locked wheel that is released spins back up and overshoots the road, and on split mu both
    wheels of a side are released together (the SUV's rebound moved a restarted prior 2.7 m/s above the car,
    and the wheel gate then kept every wheel out for 8 s), while a wheel that recovers from an ABS dip
    right after the restart comes back to the road's speed, not beyond the wheels that stayed on it.
    (The mirror bound, no faster than the slowest driven wheel, is not used: after a wheel spun, the RLS
    force lags and calls a wheel driven that already brakes.)"""
    if not forces_brake(u):
        return
    steady = -math.inf                 # the fastest wheel that did not spin up since the restart
    for i in range(4):
        if excess[i] <= par.wheel_spin_gate:
            steady = max(steady, u.wheel_speed[i])
    counted = np.empty(4, dtype=np.bool_)
    for i in range(4):                 # not a wheel spun up beyond every steady one: overshooting the road
        v = u.wheel_speed[i]
        counted[i] = not (excess[i] > par.wheel_spin_gate
                          and v > steady + par.wheel_gate_sigmas * wheel_gate_std(par, u, i))
    v, sd, _ = restart_speed(par, u, counted)
    if math.isnan(v):
        return
    if v > x[0] + par.wheel_gate_sigmas * math.sqrt(vx_variance(S) + sd * sd):
        x[0] = v


@njit
def filter_step(par, st, inp, out):
    """One SRCKF/ASRCKF step, in place on the state record ``st``: inputs, predict, update, outputs.

    Timing (Table 2): the predict goes from k-1 to k with u(k-1) and Q(k-1) (from |z(k-1)|); the update
    uses z(k), u(k) and R(k) (from |z(k)|). The first sample (no estimate yet) starts from v_X = the mean
    wheel speed, v_Y = 0, r = measured, S = diag(``initial_std``), and is only updated; so is a state
    restarted from outputs (no u(k-1)) and a step after a gap (module docstring).
    """
    t = inp.t
    T = t - st.t_prev
    step = T if st.started != 0.0 else 0.0
    gap = st.started != 0.0 and (T <= 0.0 or T > par.gap_time)
    if gap:
        st.started = 0.0
        st.recover_until = t + par.recovery_time
    u = st.u
    model_inputs(par, inp, u)
    wheel_excess_update(par, st, u, inp.ax, step, st.started == 0.0)
    x = np.empty(N_STATES)
    S = np.zeros((N_STATES, N_STATES))
    if st.started == 0.0:
        vx_sd = par.initial_std[0]
        slip_range = 0.0
        bridged = False
        if gap:         # from the wheel that bounds v_X, as sure of it as the wheel gate is of that wheel
            x[0], vx_sd, slip_range = restart_speed(par, u, np.ones(4, dtype=np.bool_))
            bridged, v_b, p00, p01, p11 = bridge_restart(par, st, inp.ax, forces_brake(u), x[0],
                                                         math.hypot(vx_sd, x[0] * slip_range), T)
            if bridged:   # or from the reference carried across the gap, where that is surer
                x[0], vx_sd, slip_range = v_b, math.sqrt(p00), 0.0
        else:
            x[0] = (u.omega[0] + u.omega[1] + u.omega[2] + u.omega[3]) / 4.0 * par.vehicle.wheel_radius
        # the gyro offset: kept across a gap (the sensor's, not the filter's), with its standard deviation
        # grown by the random walk over the gap (a restart from outputs comes here too)
        if gap:
            drift = par.yaw_rate_offset_drift if par.yaw_rate_offset_std > 0.0 else 0.0
            x[GYRO_OFFSET] = st.x[GYRO_OFFSET]
            S[GYRO_OFFSET, GYRO_OFFSET] = math.sqrt(state_variance(st.S, GYRO_OFFSET) + drift * drift * max(T, 0.0))
        else:
            x[GYRO_OFFSET] = 0.0
            S[GYRO_OFFSET, GYRO_OFFSET] = par.yaw_rate_offset_std
        x[2] = inp.yaw_rate - x[GYRO_OFFSET]
        x[1] = x[2] * par.vehicle.lr if gap else 0.0
        start_slip_angles(par, u, x, S)
        for i in range(3):
            S[i, i] = par.initial_std[i]
        S[0, 0] = vx_sd
        # from a wheel whose speed only bounds v_X (beyond the road's peak, possibly, and driven): the reference
        # knows no better, and the state message says so until v_X is measured (write_outputs); the filter's
        # own P is the wheel gate's, with which the gate takes the wheels that agree with the restart
        if bridged:
            reference_set(st, v_b, p00, p01, p11)
        else:
            reference_start(par, st, x[0], math.hypot(vx_sd, x[0] * slip_range), gap, T)
        st.bound_slip_sd = slip_range
        T = par.measurement_correlation_time
    elif st.has_inputs == 0.0:     # restarted from outputs: the reference's bias from them (initial_state)
        x[:] = st.x
        S[:, :] = st.S
        reference_start(par, st, x[0], math.sqrt(vx_variance(S)), True, T)
        st.bound_slip_sd = 0.0
        T = par.measurement_correlation_time
    else:
        reference_predict(par, st, st.z_prev[0], st.x[2], st.x[1], T)
        predict(par, st, t, x, S)
        if t < st.recover_until:
            recovery_bound(par, u, st.wheel_excess, x, S)
    z = np.empty(MAX_ROWS)
    R = np.empty(MAX_ROWS)
    z[0] = inp.ax
    z[1] = inp.ay
    z[2] = inp.yaw_rate
    measurement_noise(par, z, T, R)
    m = 3
    u.ref_speed = st.ref[0]
    u.ref_var = st.ref_P[0, 0]
    for i in range(4):
        u.wheel_drift[i] = 1.0 if drifting(par, st, u, i) else 0.0
    wheel_slide_update(par, st, u, st.wheel_excess, t, st.started == 0.0)
    if par.wheel_speed_measurement != 0.0:
        if st.started == 0.0:
            st.wheel_seen = t
        else:
            gate_watchdog(par, st, t, u, x, S)
        z4, r4 = wheel_speed_measurement(par, u, st.wheel_excess, st.wheel_slide, x[0], vx_variance(S), T)
        if wheel_below_peak_in_z4(u):
            st.bound_slip_sd = 0.0      # v_X measured, not only bounded (module docstring, "Beyond the road's peak")
        if u.speed_row != 0.0:
            st.wheel_seen = t
            z[m] = z4
            R[m] = r4
            m += 1
        elif par.wheel_drift_gate > 0.0 and st.started != 0.0:
            # no wheel tells v_X: the kinematic reference does, as sure as it is (its variance per sample
            # as z_4's, so the same per second at any rate)
            u.ref_row = 1.0
            z[m] = u.ref_speed
            R[m] = per_sample_variance(par, u.ref_var, 0.0, T)
            m += 1
    fade = low_speed_fade(par, x[0])
    if fade > 0.0:
        sd = par.rest_vy_std / fade
        z[m] = 0.0
        R[m] = per_sample_variance(par, sd * sd, 0.0, T)
        u.rest_row = 1.0
        m += 1
        if rest_yaw_rate_agrees(par, u, inp.yaw_rate, x, S):
            sd = par.rest_yaw_rate_std / fade
            z[m] = 0.0
            R[m] = per_sample_variance(par, sd * sd, 0.0, T)
            u.rest_yaw_row = 1.0
            m += 1
    st.rows = m
    update(par, st, t, u, z[:m], R[:m], x, S, st.x, st.S, st.innovation[:m], st.innovation_std[:m, :m])
    if par.wheel_speed_measurement != 0.0 and par.forward_only != 0.0:
        forward_bound(par, u, st.x)
    if par.wheel_drift_gate > 0.0:
        reference_update(par, st, u, inp.ax, st.x[0], T, step if not gap else 0.0)
    write_outputs(par, st, t, u, inp, out)
    out.nis = normalized_innovation_squared(st.innovation[:m], st.innovation_std[:m, :m])
    out.nis_dof = float(m)
    self_check_update(par, st.check, t, inp.ax, inp.ay, inp.yaw_rate, inp.steer, inp.omega, u.fx, u.fz, st.x[0],
                      step if not gap else 0.0)
    st.started = 1.0
    st.has_inputs = 1.0
    st.t_prev = t
    for i in range(3):
        st.z_prev[i] = z[i]
    st.u_prev = u


@njit
def filter_step_on_buffers(par, st, inp, out):
    """:func:`filter_step` on the float64 buffers of its records (the stage core's call, :class:`KernelStep`)."""
    filter_step(as_record(par, PARAMS), as_record(st, STATE), as_record(inp, INPUT_RECORD), as_record(out, OUTPUT_RECORD))


# ---------------------------------------------------------------------------------------------- stage core
def seeded_estimate(from_outputs: Mapping[str, float], key: str, prior_std: float) -> tuple[float, float]:
    """A sensor bias a resume starts from: the message's ``key`` and ``key``_std where both are finite and
    the std is > 0, else (0, ``prior_std``).

    Parameters
    ----------
    from_outputs : mapping
        A ``state`` message's fields.
    key : str
        The field, e.g. ``"yaw_rate_offset"``.
    prior_std : float
        The turn-on standard deviation.

    Returns
    -------
    (float, float)
        The value and its standard deviation.
    """
    try:
        b, sd = float(from_outputs[key]), float(from_outputs[f"{key}_std"])
    except (KeyError, TypeError, ValueError):
        return 0.0, prior_std
    if not (math.isfinite(b) and math.isfinite(sd) and sd > 0.0):
        return 0.0, prior_std
    return b, sd


class SRCKFStateFilter:
    """The state-filter role with the fixed Q and R of the paper's baseline (``q_fixed``, ``r_fixed``).

    Parameters
    ----------
    vehicle : VehicleConfig, optional
        The car (default: the paper car).
    config : StateFilterConfig, optional
        The ``[state_filter]`` settings (default: the shipped ones).
    """

    name = "srckf"
    adaptive = False

    def __init__(self, vehicle: VehicleConfig | None = None, config: StateFilterConfig | None = None):
        self.vehicle = vehicle or load_vehicle()
        self.config = config or StateFilterConfig()
        tire = tire_record(self.vehicle.tire)
        self.params = pack_config(PARAMS, self.config, vehicle=vehicle_record(self.vehicle.vehicle)[0],
                                  tire=tire[0],
                                  adaptive_noise=1.0 if (self.adaptive and self.config.adaptive) else 0.0)
        self._kernel_step = KernelStep(filter_step_on_buffers, self.params, INPUTS, OUTPUTS)

    def initial_state(self, from_outputs: Mapping[str, float] | None = None) -> np.ndarray:
        """The state before the first sample, or restarted from the filter's own last outputs.

        Parameters
        ----------
        from_outputs : mapping, optional
            A ``state`` message (vx, vy, yaw_rate, t and optionally cov): the filter resumes from it.

        Returns
        -------
        numpy.ndarray
            A :data:`STATE` record (shape (1,)).
        """
        st = new_record(STATE)
        st[0]["recover_until"] = -np.inf
        if from_outputs is not None and all(k in from_outputs for k in ("vx", "vy", "yaw_rate")):
            s = st[0]
            s["started"] = 1.0
            # the body states and their covariance from the message; the relaxed slip angles start at the
            # message's (kinematic) slip angles, or 0 (a message without them); the gyro offset from the
            # message (yaw_rate_offset with its std, grown by its random walk over the time to the first live
            # sample), or at 0 with its turn-on standard deviation (a message without it, or from a filter
            # without an offset state: std 0)
            alpha = [float(from_outputs.get(f"alpha_{w}", 0.0)) for w in WHEELS]
            offset, offset_std = self.seed_offset(from_outputs)
            s["x"] = [float(from_outputs[k]) for k in ("vx", "vy", "yaw_rate")] + alpha + [offset]
            S = np.diag([*self.config.initial_std, *([self.config.initial_slip_angle_std] * 4), offset_std])
            cov = from_outputs.get("cov")
            if cov is not None and len(cov) == 9:
                P = np.asarray(cov, dtype=float).reshape(3, 3)
                S[:3, :3] = np.linalg.cholesky(0.5 * (P + P.T) + 1e-12 * np.eye(3))
            s["S"] = S
            s["t_prev"] = float(from_outputs.get("t", np.nan))
            # the kinematic reference at v_X, its bias from the message (ax_bias with its std; its random
            # walk over the time to the first live sample is added there), or 0 with accel_offset_std
            bias, bias_std = self.seed_ax_bias(from_outputs)
            s["ref"] = [s["x"][0], bias]
            s["ref_P"] = np.diag([S[0, 0] ** 2, bias_std ** 2])
        return st

    def step(self, state: np.ndarray, inputs: Mapping[str, float]) -> tuple[np.ndarray, dict]:
        """One sample: predict from the previous one, update with this one's measurements.

        Parameters
        ----------
        state : numpy.ndarray
            From :meth:`initial_state` or the previous step (not modified).
        inputs : mapping
            ``t``, ``ax``, ``ay``, ``yaw_rate``, ``steer``, ``omega_*``, ``fx_*`` and optionally ``mu_*``.

        Returns
        -------
        (numpy.ndarray, dict)
            The new state and the ``state`` message fields.
        """
        return self._kernel_step(state, inputs)


    def seed_offset(self, from_outputs: Mapping[str, float]) -> tuple[float, float]:
        """The gyro offset a resume starts from, and its standard deviation [rad/s]: the seed's
        ``yaw_rate_offset`` and ``yaw_rate_offset_std`` where it has them (std > 0), else 0 with
        ``yaw_rate_offset_std`` (the turn-on offset); (0, 0) for a filter without an offset state.

        Parameters
        ----------
        from_outputs : mapping
            A ``state`` message's fields.

        Returns
        -------
        (float, float)
        """
        prior = self.config.yaw_rate_offset_std
        return (0.0, 0.0) if prior <= 0.0 else seeded_estimate(from_outputs, "yaw_rate_offset", prior)

    def seed_ax_bias(self, from_outputs: Mapping[str, float]) -> tuple[float, float]:
        """The kinematic reference's accelerometer bias a resume starts from, and its standard deviation
        [m/s^2]: the seed's ``ax_bias`` and ``ax_bias_std`` where it has them (std > 0), else 0 with
        ``accel_offset_std`` (the turn-on offset).

        Parameters
        ----------
        from_outputs : mapping
            A ``state`` message's fields.

        Returns
        -------
        (float, float)
        """
        return seeded_estimate(from_outputs, "ax_bias", self.config.accel_offset_std)

    def seed_consistent(self, from_outputs: Mapping[str, float], inputs: Mapping[str, float]) -> str | None:
        """Whether a resume seed (the filter's own last message on the bus) fits the first live sample: its
        v_X within the wheel speeds and its yaw rate near the gyro's (constants ``SEED_*``).

        Parameters
        ----------
        from_outputs : mapping
            The seed: a ``state`` message's fields.
        inputs : mapping
            The first live sample's merged inputs (``omega_*``, ``yaw_rate``).

        Returns
        -------
        str or None
            None if it fits, else why not (the sequencer then starts fresh and reports it).
        """
        try:
            v = [float(inputs[f"omega_{w}"]) * self.vehicle.vehicle.wheel_radius for w in WHEELS]
            vx, r = float(from_outputs["vx"]), float(from_outputs["yaw_rate"])
            r_meas = float(inputs["yaw_rate"])
        except (KeyError, TypeError, ValueError):
            return None         # nothing to check against
        tol = SEED_SPEED_TOL + SEED_SPEED_TOL_REL * max(abs(x) for x in v)
        if not min(v) - tol <= vx <= max(v) + tol:
            return (f"its vx {vx:.4g} m/s is outside the live wheel speeds {min(v):.4g} .. {max(v):.4g} m/s "
                    f"(+- {tol:.3g})")
        if not abs(r - r_meas) <= SEED_YAW_RATE_TOL:
            return f"its yaw rate {r:.4g} rad/s is {abs(r - r_meas):.3g} rad/s from the gyro's ({r_meas:.4g})"
        b, _ = self.seed_offset(from_outputs)
        limit = self.config.wheel_gate_sigmas * self.config.yaw_rate_offset_std
        if abs(b) > limit:
            return (f"its gyro offset {b:.3g} rad/s is beyond {self.config.wheel_gate_sigmas:g} x the turn-on "
                    f"offset ({limit:.3g} rad/s)")
        return None

    def self_checks(self, state: np.ndarray) -> dict:
        """The self-checks of the vehicle file so far (selfcheck.py): per check its ratio of true to
        configured value, std and samples, and ``messages`` for the checks that speak.

        Parameters
        ----------
        state : numpy.ndarray
            A state of this filter.

        Returns
        -------
        dict
        """
        s = self_check_summary(np.asarray(state)[0]["check"], self.vehicle.vehicle)
        s["messages"] = self_check_messages(s)
        return s


class ASRCKFStateFilter(SRCKFStateFilter):
    """SRCKF whose Q and R adapt to |a_X|, |a_Y|, |r| and mu_max (Eq. 20-22), bounded (Eq. 35).

    Parameters
    ----------
    vehicle : VehicleConfig, optional
        The car (default: the paper car).
    config : StateFilterConfig, optional
        The ``[state_filter]`` settings (default: the shipped ones).
    """

    name = "asrckf"
    adaptive = True


STATE_FILTERS = {"asrckf": ASRCKFStateFilter, "srckf": SRCKFStateFilter}


def make_state_filter(kind: str = "asrckf", vehicle: VehicleConfig | None = None,
                      config: StateFilterConfig | None = None) -> SRCKFStateFilter:
    """The state filter ``kind`` ("asrckf" or "srckf").

    Parameters
    ----------
    kind : str
    vehicle : VehicleConfig, optional
    config : StateFilterConfig, optional

    Returns
    -------
    SRCKFStateFilter
    """
    try:
        cls = STATE_FILTERS[kind]
    except KeyError:
        raise ValueError(f"unknown state filter {kind!r} (choose from {', '.join(STATE_FILTERS)})") from None
    return cls(vehicle, config)
