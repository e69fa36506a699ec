"""The EKF's process and measurement models, on the project's drift model (no dynamics re-derived here).

Filter state (15), SI units, the paper's signs:

    z = [delta, phi, phidot, psidot, omega_f, omega_r, b_gx, b_gy, b_gz, mu, b_ax, b_ay, b_az, e_att, e_pitch]
         0      1    2       3       4        5        6     7     8     9   10    11    12    13     14

The first five are the paper's x; omega_r is the rear wheel's realised spin (the model's
second input); b_g is the gyro's bias (FRD, rad/s); mu the rear tyre's friction coefficient
(the model's p[MU_INDEX], a random walk while the tyre slides, clipped to MU_BOUNDS); b_a the
accelerometer's bias (FRD, m/s^2, a random walk); e_att the flight controller's ATTITUDE roll
error (rad; a first-order Gauss-Markov process, as the sensor table models it); e_pitch its
pitch error (rad; the same process: the sensor table wanders roll and pitch alike). The
pitch is not a state of the drift model: the kinematics take ATTITUDE's pitch minus e_pitch.

Process model over one fixed step h (input held over the step):

    x_{k+1}       = F_rk4(x_k, [deltadot_cmd, omega_r,k], p)    (the model's xdot, rear tyre law below)
    omega_r,k+1   = a omega_r,k + (1 - a) omega_r,cmd,   a = exp(-h / tau_r)
    b_g,k+1       = b_g,k
    mu_k+1        = mu_k
    b_a,k+1       = b_a,k
    e_att,k+1     = a_att e_att,k,   a_att = exp(-h / tau_att)   (Q: (1 - a_att^2) sigma_att^2)
    e_pitch,k+1   = a_att e_pitch,k                              (the same)

with the exact Jacobian of that step (CasADi, through the model's RK4 with mu from the state),
built with the covariance product into one compiled function (ProcessModel).

The rear tyre has two modes, a runtime flag w of the compiled predict, chosen per step from
the slip at its start (``sliding_threshold_m_s``) or held at rolling by the controller's phase
(:attr:`ProcessModel.hold_mu`). Sliding (w = 1): the drift model's Coulomb law, |f| = mu N_r,
exactly, mu the state's. Rolling (w = 0): the Coulomb law cannot describe a rolling tyre (at
zero slip its direction is undefined), so the regularised law f = -mu N_r s / sqrt(|s|^2 +
v_eps^2) (:func:`rolling_friction`; s the rear contact's slip velocity, v_eps =
``rolling_slip_m_s``): below v_eps a stiff lateral and longitudinal damper mu N_r / v_eps that
holds the slip near zero, i.e. the rolling constraint, as long as the load stays below mu N_r;
at the threshold (5 v_eps) within 2 % of the Coulomb law, so the switch is nearly continuous.
mu enters the rolling law as a constant (its value, no Jacobian column): the constraint's force
does not inform it (docs/ekf.md, "Rolling").

Measurement models (each a function h(z) with its Jacobian H = dh/dz):

- gyro (3): the IMU's FRD rates through the attitude kinematics of R = Rz(psi) Rx(phi)
  Ry(theta) (see :mod:`estimators.sensor_direct`), pitch theta = the last ATTITUDE's pitch minus
  e_pitch, the pitch rate taken as 0 (its variance is part of the y axis' noise), plus the bias:
      g_x = cos(th) phidot - sin(th) cos(phi) psidot + b_gx
      g_y = sin(phi) psidot + b_gy
      g_z = sin(th) phidot + cos(th) cos(phi) psidot + b_gz
- attitude (3): the flight controller's ATTITUDE: its roll, h = phi + e_att, and its body rates
  about x and z, the gyro kinematics above without the bias: PX4's ATTITUDE rates are its
  own bias-corrected gyro, which is what makes the bias observable at all in a steady drift
  (the model alone would absorb its own error into the bias);
- accel (3): the accelerometer's specific force at the IMU's mount (FRD, m/s^2), see
  :func:`_accel_function`: the mount point's acceleration from the model's kinematics (the
  yawing frame's centripetal and Coriolis terms, the roll about the rear contact line, the
  model's own accelerations phiddot, psiddot, omegadot_f), minus gravity, rotated into the
  rolled and pitched body, plus the bias b_a;
- steer (1): the steer encoder's position, h = delta;
- front (1) / rear (1): the wheel encoders' velocities, h = omega_f / omega_r.
"""

from __future__ import annotations

import math
from functools import lru_cache

import casadi as ca
import numpy as np

from sttw_stack.core.params import VehicleParams
from sttw_stack.model.compiled import compiled_function
from sttw_stack.model.discrete import rk4_steps
from sttw_stack.model.drift import (
    MU_INDEX,
    PARAM_NAMES,
    SLIP_EPS_M_S,
    drift_functions,
    param_vector,
    rear_slip_velocity,
)

#: Filter state size and the index of each component.
N_STATES = 15
STEER, ROLL, ROLL_RATE, YAW_RATE, FRONT, REAR = range(6)
BIAS = slice(6, 9)
MU = 9
ACCEL_BIAS = slice(10, 13)
ATTITUDE_ERROR = 13
PITCH_ERROR = 14
#: The filter's state as one flat vector: z (N), then P (N x N) column-major. Every compiled predict
#: and update starts its input and its output with it.
STATE_SIZE = N_STATES + N_STATES * N_STATES
#: Scalars of the predict's input after z and P: steer rate, rear command, a_r, a_att, v_eps,
#: and w (1: the tyre slides, the law's mu is the state's; 0: it rolls, the law's mu is p's, held).
_N_U = 6
#: The physical range mu is kept in (clipped after every predict and update).
MU_BOUNDS = (0.05, 1.5)
#: The filter state's names (for health records and documents).
EKF_STATE_NAMES: tuple[str, ...] = (
    "steer_rad",
    "roll_rad",
    "roll_rate_rad_s",
    "yaw_rate_rad_s",
    "front_wheel_rad_s",
    "rear_wheel_rad_s",
    "gyro_bias_x_rad_s",
    "gyro_bias_y_rad_s",
    "gyro_bias_z_rad_s",
    "friction_coefficient",
    "accel_bias_x_m_s2",
    "accel_bias_y_m_s2",
    "accel_bias_z_m_s2",
    "attitude_roll_error_rad",
    "attitude_pitch_error_rad",
)


def rolling_friction(x: ca.SX, u: ca.SX, p: ca.SX, rolling_slip_m_s: ca.SX) -> tuple[ca.SX, ca.SX]:
    """(p_rolling, slip): the parameters under which the model's Coulomb rear tyre obeys the
    regularised law f = -mu N_r s / sqrt(|s|^2 + v_eps^2), and the slip speed |s| (m/s).

    The model's force is -mu N_r s / sqrt(|s|^2 + e0^2) (e0 = SLIP_EPS_M_S), with mu entering
    nowhere else, so replacing mu by mu sqrt((|s|^2 + e0^2) / (|s|^2 + e0^2 + v_eps^2)) gives
    -mu N_r s / sqrt(|s|^2 + e0^2 + v_eps^2) exactly, with no dynamics re-derived. s is the
    model's own (v_rx + omega_r r, v_ry) at (x, u); v_eps = 0 is the model unchanged.
    """
    slip = rear_slip_velocity(x, u, p)
    s2 = slip[0] ** 2 + slip[1] ** 2
    r2 = s2 + SLIP_EPS_M_S**2
    mu = p[MU_INDEX] * ca.sqrt(r2 / (r2 + rolling_slip_m_s**2))
    return ca.vertcat(p[:MU_INDEX], mu, p[MU_INDEX + 1 :]), ca.sqrt(r2)


def rolling_xdot(x: ca.SX, u: ca.SX, p: ca.SX, rolling_slip_m_s: ca.SX) -> ca.SX:
    """The model's xdot with the rear tyre's regularised law (:func:`rolling_friction`)."""
    return drift_functions().xdot(x, u, rolling_friction(x, u, p, rolling_slip_m_s)[0])


def _rk4_with_jacobian(
    x: ca.SX, steer_rate: ca.SX, rear: ca.SX, p_mu: ca.SX, w: ca.SX, v_eps: ca.SX, step_s: float
) -> tuple[ca.SX, ca.SX]:
    """(x_next, d x_next / d(x, rear, mu) (5 x 7)): one step of the model's RK4 (:func:`rk4_steps`)
    of :func:`rolling_xdot`, and its exact Jacobian, mu's column scaled by w (the rolling mode's
    mu is a constant, no column).

    The Jacobian is the same RK4 step of the variational equation dX/dt = A X + B, carried
    beside x (an explicit Runge-Kutta step's derivative is the step of its derivative: the
    same stages, exactly): each stage's xdot Jacobian is formed once, 13.4k instructions for
    the whole predict against 19.4k for differentiating the step afterwards (docs/ekf.md, "Cost").
    """
    rs, ms, srs, vs = (ca.SX.sym(name) for name in ("r", "mu", "sr", "ve"))
    xs, ps = ca.SX.sym("x", 5), ca.SX.sym("p", p_mu.numel())
    f = rolling_xdot(xs, ca.vertcat(srs, rs), ca.vertcat(ps[:MU_INDEX], ms, ps[MU_INDEX + 1 :]), vs)
    stage = ca.Function("stage", [xs, rs, ms, srs, ps, vs], [f, ca.jacobian(f, ca.vertcat(xs, rs, ms))])
    B_scale = ca.diag(ca.vertcat(1.0, w))

    def augmented(xa: ca.SX, u: ca.SX, p: ca.SX) -> ca.SX:
        f_i, A = stage(xa[:5], u[1], p[MU_INDEX], u[0], p, v_eps)
        X = ca.reshape(xa[5:], 5, 7)
        return ca.vertcat(f_i, ca.vec(ca.mtimes(A[:, :5], X) + ca.horzcat(ca.SX(5, 5), A[:, 5:] @ B_scale)))

    start = ca.vertcat(x, ca.vec(ca.horzcat(ca.SX.eye(5), ca.SX(5, 2))))
    out = rk4_steps(augmented, start, ca.vertcat(steer_rate, rear), p_mu, step_s)
    return out[:5], ca.reshape(out[5:], 5, 7)


def _predict_function(step_s: float) -> ca.Function:
    """The symbolic predict over one step h: (z, P, u, p, q) -> (z_next, F P F' + diag(q)), flat.

    Input (one vector): z (N), P (N x N, column-major), [steer_rate, rear_cmd, a_r, a_att, v_eps, w],
    p, q (N);
    output (one vector): z_next (N), P_next (N x N, column-major, symmetrised), the rear
    slip speed at z (m/s). With w = 1 (sliding) the model's Coulomb tyre with the state's mu;
    with w = 0 (rolling) the regularised law (slip scale v_eps, :func:`rolling_xdot`) on p's mu
    (the caller sets it to the state's value), so F has no mu column: the rolling tyre's force
    is the constraint's, which does not inform mu. The drift dynamics are the model's own
    ``xdot`` integrated by the model's RK4 (:func:`rk4_steps`, one step);
    F is their exact Jacobian (the RK4 step of the variational equation: :func:`_rk4_with_jacobian`),
    so one call replaces the
    RK4 call, the Jacobian call and the numpy covariance product.
    """
    n, n_p = N_STATES, len(PARAM_NAMES)
    flat = ca.SX.sym("in", n + n * n + _N_U + n_p + n)
    z = flat[:n]
    P = ca.reshape(flat[n : n + n * n], n, n)
    steer_rate, rear_cmd, a, a_att, v_eps, w = (flat[n + n * n + i] for i in range(_N_U))
    p = flat[n + n * n + _N_U : n + n * n + _N_U + n_p]
    q = flat[n + n * n + _N_U + n_p :]
    # sliding (w = 1): the model's mu is the filter's state (its Jacobian column comes with the
    # others); rolling (w = 0): the same value from p, a constant (no column: mu held)
    p_mu = ca.vertcat(p[:MU_INDEX], w * z[MU] + (1.0 - w) * p[MU_INDEX], p[MU_INDEX + 1 :])
    u = ca.vertcat(steer_rate, z[REAR])
    # the regularised law in the rolling mode only (sliding: v_eps 0, the model's Coulomb tyre exactly;
    # always on, its 1e-4 change of the sliding tyre flipped a knife-edge dropout recovery, docs/ekf.md)
    x_next, dx = _rk4_with_jacobian(z[:5], steer_rate, z[REAR], p_mu, w, (1.0 - w) * v_eps, step_s)
    # biases and mu held, ATTITUDE's roll and pitch errors decay towards 0
    z_next = ca.vertcat(
        x_next,
        a * z[REAR] + (1.0 - a) * rear_cmd,
        z[REAR + 1 : ATTITUDE_ERROR],
        a_att * z[ATTITUDE_ERROR : PITCH_ERROR + 1],
    )
    F = ca.SX(n, n)
    F[:5, : REAR + 1] = dx[:, :6]
    F[:5, MU] = dx[:, 6]
    F[REAR, REAR] = a
    for i in range(REAR + 1, ATTITUDE_ERROR):
        F[i, i] = 1.0
    F[ATTITUDE_ERROR, ATTITUDE_ERROR] = F[PITCH_ERROR, PITCH_ERROR] = a_att
    P_next = ca.mtimes([F, P, F.T]) + ca.diag(q)
    P_next = 0.5 * (P_next + P_next.T)
    # the rear tyre's slip speed at the step's start (m/s): mu is informed only while it slides
    s = rear_slip_velocity(z[:5], u, p_mu)  # u's rear wheel is z[REAR]
    slip = ca.sqrt(s[0] ** 2 + s[1] ** 2)
    out = ca.vertcat(z_next, ca.vec(ca.densify(P_next)), slip)
    return ca.Function(f"sttw_ekf_predict_{n}", [flat], [ca.densify(out)], {"cse": True})


@lru_cache(maxsize=8)
def predict_function(step_s: float) -> ca.Function:
    """:func:`_predict_function`, compiled to native code and cached on disk
    (:func:`sttw_stack.model.compiled.compiled_function`; the CasADi virtual machine without gcc)."""
    return compiled_function(_predict_function(step_s))


class ProcessModel:
    """The filter's predict over one fixed step h (module docstring): state and covariance.

    One call of a compiled CasADi function per step, through a :class:`casadi.FunctionBuffer`
    bound to numpy arrays (no per-call conversions): ~5 us against ~250 us for separate
    RK4 and Jacobian calls through CasADi's Python interface.

    Args:
        params: the vehicle parameters the model runs on (the controller's ``model_params``).
        step_s: the step h (s).
        rear_time_constant_s: tau_r of the rear wheel's first-order lag to its command (s).
        process_noise: Q per step, (N,) diagonal.
        attitude_error_time_s: tau_att of ATTITUDE's roll and pitch errors (s; None: held, constants).
        command_noise: (hold, tau_c, floor): the rates' process noise after a new command (the
            roll and yaw rate entries of ``process_noise`` are their density right after it)
            scaled by floor + (1 - floor) exp(-max(t - hold, 0) / tau_c), t the time since the
            command (s; docs/ekf.md, "The rates' process noise"); None: constant.
        rolling_slip_m_s: v_eps of the rear tyre's regularised law in the rolling mode (m/s;
            module docstring; 0: the drift model's Coulomb tyre in both modes).
            :attr:`rolling_slip_m_s` may be changed between calls (a runtime input of the compiled predict).
        rolling_noise: (accel_scale, roll_noise_rad_s_sqrt_hz): while :attr:`hold_mu` (the rear
            tyre rolls by design: the full-run supervisor's upright riding, exit, braking, rest)
            the roll and yaw acceleration densities are ``accel_scale`` times their value right
            after a command for the whole period (no ``command_noise`` decay), and the roll's
            own density is ``roll_noise_rad_s_sqrt_hz``: the model's roll and yaw dynamics are
            held loosely, so the roll follows ATTITUDE's (minus its error state) rather than the
            integrated rates (docs/ekf.md, "Rolling": the rolling tyre's rate alias and the
            stand's unmodelled moment). A 0 in either keeps that part as in the drift; None: both.
    """

    def __init__(
        self,
        params: VehicleParams,
        step_s: float,
        rear_time_constant_s: float,
        process_noise: np.ndarray,
        sliding_threshold_m_s: float = 0.05,
        attitude_error_time_s: float | None = None,
        command_noise: tuple[float, float, float] | None = None,
        rolling_slip_m_s: float = 0.0,
        rolling_noise: tuple[float, float] | None = None,
    ) -> None:
        n = N_STATES
        self.p = param_vector(params)
        self.step_s = step_s
        self._a_rear = math.exp(-step_s / rear_time_constant_s)
        self._fn = predict_function(step_s)
        self._in = np.zeros(n + n * n + _N_U + self.p.size + n)
        self._a_att = 1.0 if attitude_error_time_s is None else math.exp(-step_s / attitude_error_time_s)
        self._out = np.zeros(n + n * n + 1)
        self._in[n + n * n + _N_U : n + n * n + _N_U + self.p.size] = self.p
        self._p_mu = n + n * n + _N_U + MU_INDEX  # p's mu in the input: the held value while rolling
        self._q = self._in[n + n * n + _N_U + self.p.size :]  # a view: mu's entry is set per step
        self._q[:] = np.asarray(process_noise, dtype=float).reshape(n)
        self._q_mu = float(self._q[MU])
        self._q_rates = (float(self._q[ROLL_RATE]), float(self._q[YAW_RATE]))
        # while the tyre rolls by design: the rates' variance per step (held, None: as in the drift)
        # and the roll's (the drift's if not set)
        accel_scale, roll_density = rolling_noise or (0.0, 0.0)
        self._q_rates_rolling = (
            (self._q_rates[0] * accel_scale**2, self._q_rates[1] * accel_scale**2) if accel_scale else None
        )
        self._q_roll = float(self._q[ROLL])
        self._q_roll_rolling = roll_density**2 * step_s if roll_density else self._q_roll
        self._command_noise = command_noise
        self._sliding_threshold = sliding_threshold_m_s
        self.rolling_slip_m_s = rolling_slip_m_s
        self.reset()
        self._buffer, self._eval = self._fn.buffer()
        self._buffer.set_arg(0, memoryview(self._in))
        self._buffer.set_res(0, memoryview(self._out))
        # column-major views: P is copied in once (ravel(order="F") copied it twice)
        self._P_in = self._in[n : n + n * n].reshape((n, n), order="F")
        self._P_out = self._out[n : n + n * n].reshape((n, n), order="F")
        self._z_in = self._in[:n]
        # the state (z, then P column-major) at the head of the input and the output
        self._state_in, self._state_out = self._in[:STATE_SIZE], self._out[:STATE_SIZE]

    def reset(self) -> None:
        """Forget the tyre's state (the filter's reset): what the next step knows of the slip comes
        from its own state, not from before the reset (a replay, whose filter never saw the
        recorded run's pre-arm window, then predicts the same steps)."""
        #: the rear slip speed at the last step's start (m/s), and whether it counted as sliding
        self.slip_m_s = math.nan
        self.sliding = False
        #: True: the tyre counts as rolling whatever its slip (the controller says it rolls by
        #: design, e.g. the full-run supervisor's upright riding): mu held, the rolling mode
        self.hold_mu = False

    def predict(
        self,
        z: np.ndarray,
        P: np.ndarray,
        steer_rate_rad_s: float,
        rear_cmd_rad_s: float | None,
        steps: int = 1,
        since_command_s: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(z, P) after ``steps`` steps of h with the input held (new arrays).

        ``since_command_s``: the time from the last new command to the first step's start
        (s); the rates' process noise decays with it (``command_noise``). None: full noise.

        ``rear_cmd_rad_s`` None (no command applied yet): the rear wheel is a random walk.
        mu random-walks only over steps that start with the rear tyre sliding (slip speed
        above the threshold, and :attr:`hold_mu` False); otherwise it is held, its variance
        too, and the tyre law runs on its value as a constant (the rolling mode: no mu column
        in F, so no covariance between mu and the states builds up while the data cannot
        inform it). It is clipped to :data:`MU_BOUNDS`.
        """
        n = N_STATES
        self._z_in[:] = z
        self._P_in[...] = P
        self._steps(steer_rate_rad_s, rear_cmd_rad_s, steps, since_command_s)
        z_next = self._out[:n].copy()
        z_next[MU] = min(max(z_next[MU], MU_BOUNDS[0]), MU_BOUNDS[1])
        return z_next, self._P_out.copy()

    def predict_state(
        self,
        state: np.ndarray,
        steer_rate_rad_s: float,
        rear_cmd_rad_s: float | None,
        steps: int = 1,
        since_command_s: float | None = None,
    ) -> None:
        """:meth:`predict` in place on ``state``: z then P column-major, one flat (N + N^2,) array
        (:data:`STATE_SIZE`; the layout every compiled predict and update starts its input and
        output with), so the filter's state moves in and out in one copy each way."""
        self._state_in[:] = state
        self._steps(steer_rate_rad_s, rear_cmd_rad_s, steps, since_command_s)
        state[:] = self._state_out
        state[MU] = min(max(state[MU], MU_BOUNDS[0]), MU_BOUNDS[1])

    def _steps(
        self, steer_rate_rad_s: float, rear_cmd_rad_s: float | None, steps: int, since_command_s: float | None
    ) -> None:
        """The compiled steps from the state in the input buffer; the result is in the output buffer."""
        n, buf_in, buf_out = N_STATES, self._in, self._out
        a, cmd = (1.0, 0.0) if rear_cmd_rad_s is None else (self._a_rear, rear_cmd_rad_s)
        buf_in[n + n * n : n + n * n + _N_U - 1] = (
            steer_rate_rad_s,
            cmd,
            a,
            self._a_att,
            self.rolling_slip_m_s,
        )
        buf_in[self._p_mu] = buf_in[MU]  # mu is constant over the steps (held, or a walk through Q only)
        rolling = self.hold_mu  # the rear tyre rolls by design: the loose roll dynamics (rolling_noise)
        self._q[ROLL] = self._q_roll_rolling if rolling else self._q_roll
        held_rates = self._q_rates_rolling if rolling else None
        if held_rates is not None or self._command_noise is None:
            self._q[ROLL_RATE], self._q[YAW_RATE] = held_rates or self._q_rates
        for i in range(steps):
            if i:
                self._state_in[:] = self._state_out
            self._q[MU] = self._q_mu if self.sliding else 0.0
            if self._command_noise is not None and held_rates is None:
                hold, tau_c, floor = self._command_noise
                scale = (
                    1.0
                    if since_command_s is None
                    else (
                        floor
                        + (1.0 - floor)
                        * math.exp(-max(since_command_s + (i + 0.5) * self.step_s - hold, 0.0) / tau_c)
                    )
                )
                self._q[ROLL_RATE], self._q[YAW_RATE] = self._q_rates[0] * scale, self._q_rates[1] * scale
            buf_in[n + n * n + _N_U - 1] = 1.0 if self.sliding else 0.0
            self._eval()
            self.slip_m_s = float(buf_out[-1])
            self.sliding = self.slip_m_s > self._sliding_threshold and not self.hold_mu


def body_rates(z: np.ndarray, pitch_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """(w, H): the FRD body rates (3,) at state ``z`` (pitch rate 0) and their Jacobian (3xN).

    ``pitch_rad`` is ATTITUDE's pitch; the kinematics use theta = pitch_rad - e_pitch (its
    wander, a state): an uncorrected +2.6e-3 rad of pitch wander put +3.8e-3 rad/s of bias
    into the roll rate through -sin(theta) cos(phi) psidot (docs/ekf.md, "The rates")."""
    phi, phidot, psidot = z[ROLL], z[ROLL_RATE], z[YAW_RATE]
    theta = pitch_rad - z[PITCH_ERROR]
    cth, sth = math.cos(theta), math.sin(theta)
    cphi, sphi = math.cos(phi), math.sin(phi)
    w = np.array([cth * phidot - sth * cphi * psidot, sphi * psidot, sth * phidot + cth * cphi * psidot])
    H = np.zeros((3, N_STATES))
    H[0, ROLL], H[0, ROLL_RATE], H[0, YAW_RATE] = sth * sphi * psidot, cth, -sth * cphi
    H[1, ROLL], H[1, YAW_RATE] = cphi * psidot, sphi
    H[2, ROLL], H[2, ROLL_RATE], H[2, YAW_RATE] = -cth * sphi * psidot, sth, cth * cphi
    # d w / d e_pitch = -d w / d theta
    H[0, PITCH_ERROR], H[2, PITCH_ERROR] = (
        sth * phidot + cth * cphi * psidot,
        -cth * phidot + sth * cphi * psidot,
    )
    return w, H


_BIAS_DIAG = (np.arange(3), np.arange(BIAS.start, BIAS.stop))  # H's gyro-bias entries


def gyro_model(z: np.ndarray, pitch_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """(h, H): the gyro's expected FRD reading (3,), body rates plus bias, and its Jacobian (3xN)."""
    w, H = body_rates(z, pitch_rad)
    H[_BIAS_DIAG] = 1.0
    return w + z[BIAS], H


def attitude_model(z: np.ndarray, pitch_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """(h, H): ATTITUDE's [roll, roll speed, yaw speed] (3,): phi and the x and z body rates
    without bias (the flight controller's rates are its bias-corrected gyro), Jacobian (3xN)."""
    w, Hw = body_rates(z, pitch_rad)
    H = np.zeros((3, N_STATES))
    H[0, ROLL] = H[0, ATTITUDE_ERROR] = 1.0
    H[1:] = Hw[[0, 2]]
    return np.array([z[ROLL] + z[ATTITUDE_ERROR], w[0], w[2]]), H


def direct_model(z: np.ndarray, index: int) -> tuple[np.ndarray, np.ndarray]:
    """(h, H) of a sensor that reads one state directly (roll, steer, wheel speeds)."""
    H = np.zeros((1, N_STATES))
    H[0, index] = 1.0
    return np.array([z[index]]), H


def imu_pair_model(z: np.ndarray, pitch_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """(h, H): a gyro sample and an ATTITUDE sample of the same instant as one measurement (7,):
    [gyro (3), ATTITUDE (3), ATTITUDE's body y rate], Jacobian (7xN): :func:`gyro_model`'s
    rows, :func:`attitude_model`'s, and the body y rate's (the body rates computed once). Fused
    together, their difference is the gyro bias, seen by one gate (a bias step makes the pair
    disagree whatever the rates' prior). The y rates: both read the pitch rate the model does
    not carry; their R shares that term (EkfEstimator), so their difference, b_gy, is seen
    to the sensors' white noise, their common part (sin(phi) psidot) to the pitch rate's."""
    w, Hw = body_rates(z, pitch_rad)
    H = np.zeros((7, N_STATES))
    H[:3] = Hw
    H[_BIAS_DIAG] = 1.0
    H[3, ROLL] = H[3, ATTITUDE_ERROR] = 1.0
    H[4:] = Hw[[0, 2, 1]]
    b = z[BIAS]
    h = np.array([w[0] + b[0], w[1] + b[1], w[2] + b[2], z[ROLL] + z[ATTITUDE_ERROR], w[0], w[2], w[1]])
    return h, H


def _specific_force(dynamic: bool = False) -> ca.Function:
    """(x, u, p, theta, imu_x, imu_height) -> (f (3), omitted (3)): the specific force at the IMU's
    mount, and what the model's accelerations add to it.

    The specific force the accelerometer reads at the IMU's mount: the mount sits at
    ``imu_x`` ahead of the rear contact and ``imu_height`` above the ground (upright), in the
    frame's plane, so in the yawing heading frame (x forward, z down) it is at
    r = (imu_x, imu_height sin phi, -imu_height cos phi) from the rear contact, which moves at
    the model's v_r. Its velocity and acceleration are built as the model builds the COM's
    (``sttw_stack.model.drift.build_symbols``):

        v = v_r + dr/dt + w x r,   a = dv/dt + w x v,   w = (0, 0, psidot)

    with d/dt the chain rule over the state, and the force is
    f = Ry(theta)' Rx(phi)' (a - (0, 0, g)) + b_a (FRD; at rest (0, 0, -g)). mu and omega_r
    are the filter's states, the steer rate the measured one. The second output is what the
    model's accelerations add to f (the quasi-steady form's omission, below).

    ``dynamic`` False (the filter's): the accelerations phiddot, psiddot, omegadot_f in d/dt
    are taken as 0 (quasi-steady: the yawing frame's centripetal and Coriolis terms, the
    roll's and the steer's rates, gravity). True: the model's own accelerations (xdot). With
    them the accelerometer pulled the roll towards the model's equilibrium, which MuJoCo's
    robot does not share (docs/ekf.md: roll RMS 0.35 deg against 0.15 without the sensor).
    """
    sym = drift_functions().symbols
    x, u, p, acc = sym.x, sym.u, sym.p, sym.acc
    imu_x, imu_h = ca.SX.sym("imu_x"), ca.SX.sym("imu_h")
    phi, phidot, psidot = x[1], x[2], x[3]
    coords = x
    rates = ca.vertcat(u[0], phidot, acc[0], acc[1], acc[2])

    def d_dt(expr: ca.SX) -> ca.SX:
        return ca.mtimes(ca.jacobian(expr, coords), rates)

    yaw = ca.vertcat(0, 0, psidot)
    r = ca.vertcat(imu_x, imu_h * ca.sin(phi), -imu_h * ca.cos(phi))
    v = ca.vertcat(sym.rear_contact_velocity, 0) + d_dt(r) + ca.cross(yaw, r)
    a = d_dt(v) + ca.cross(yaw, v)
    a_qs = ca.substitute(a, acc, ca.DM.zeros(3))
    a_dyn = ca.substitute(a, acc, sym.xdot[2:])  # (xdot holds no acc symbols)
    g = p[PARAM_NAMES.index("gravity_m_s2")]
    theta = ca.SX.sym("theta")
    c, s = ca.cos(phi), ca.sin(phi)
    Rx_t = ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, s), ca.horzcat(0, -s, c))
    ct, st = ca.cos(theta), ca.sin(theta)
    Ry_t = ca.vertcat(ca.horzcat(ct, 0, -st), ca.horzcat(0, 1, 0), ca.horzcat(st, 0, ct))
    f_body = ca.mtimes([Ry_t, Rx_t, (a_dyn if dynamic else a_qs) - ca.vertcat(0, 0, g)])
    # what the model's accelerations add (the quasi-steady model's known omission, FRD)
    omitted = ca.mtimes([Ry_t, Rx_t, a_dyn - a_qs])
    return ca.Function("specific", [x, u, p, theta, imu_x, imu_h], [f_body, omitted])


def _accel_measurement(z: ca.SX, c: ca.SX, dynamic: bool = False) -> tuple[ca.SX, ca.SX]:
    """(h, omitted) of the accelerometer at state ``z`` with ``c`` = [steer_rate, pitch, imu_x,
    imu_height, p] (:func:`_accel_function`)."""
    steer_rate, pitch, mx, mh, pp = c[0], c[1], c[2], c[3], c[4:]
    p_mu = ca.vertcat(pp[:MU_INDEX], z[MU], pp[MU_INDEX + 1 :])
    f, omitted = _specific_force(dynamic)(
        z[:5], ca.vertcat(steer_rate, z[REAR]), p_mu, pitch - z[PITCH_ERROR], mx, mh
    )
    return f + z[ACCEL_BIAS], omitted


def _accel_function(dynamic: bool = False) -> ca.Function:
    """(z, steer_rate, pitch, imu_x, imu_height, p) -> (h (3), H (3 x N) column-major, omitted (3)),
    one flat vector each way: the accelerometer's model (:func:`_specific_force`). ``pitch`` is
    ATTITUDE's; the rotation uses pitch - e_pitch (the state), so H has its column."""
    n, n_p = N_STATES, len(PARAM_NAMES)
    flat = ca.SX.sym("in", n + 4 + n_p)
    z = flat[:n]
    h, omitted = _accel_measurement(z, flat[n:], dynamic)
    H = ca.jacobian(h, z)
    return ca.Function(
        f"sttw_ekf_accel_{n}{'_dynamic' if dynamic else ''}",
        [flat],
        [ca.densify(ca.vertcat(h, ca.vec(ca.densify(H)), omitted))],
        {"cse": True},
    )


@lru_cache(maxsize=2)
def accel_function(dynamic: bool = False) -> ca.Function:
    """:func:`_accel_function`, compiled and cached on disk (the CasADi VM without gcc)."""
    return compiled_function(_accel_function(dynamic))


class AccelModel:
    """The accelerometer's h(z) and H (:func:`_accel_function`) through a FunctionBuffer (no conversions).

    Args:
        params: the vehicle parameters (the model's; mu comes from the state).
        imu_x_m, imu_height_m: the IMU's mount, ahead of the rear contact and above the
            ground with the robot upright (m).
        dynamic: with the model's accelerations (:func:`_accel_function`; the filter: without).
    """

    def __init__(
        self, params: VehicleParams, imu_x_m: float, imu_height_m: float, dynamic: bool = False
    ) -> None:
        n = N_STATES
        p = param_vector(params)
        self._in = np.zeros(n + 4 + p.size)
        self._in[n + 2 : n + 4] = imu_x_m, imu_height_m
        self._in[n + 4 :] = p
        self._out = np.zeros(3 + 3 * n + 3)
        #: at the last call: what the model's own accelerations would add to h (FRD, m/s^2);
        #: the quasi-steady h leaves it out, the filter counts it as measurement noise
        self.omitted_m_s2 = np.zeros(3)
        self._fn = accel_function(dynamic)
        self._buffer, self._eval = self._fn.buffer()
        self._buffer.set_arg(0, memoryview(self._in))
        self._buffer.set_res(0, memoryview(self._out))

    def __call__(
        self, z: np.ndarray, steer_rate_rad_s: float, pitch_rad: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(h (3,), H (3 x N)) at state ``z`` with the steer moving at ``steer_rate_rad_s``."""
        n = N_STATES
        self._in[:n] = z
        self._in[n], self._in[n + 1] = steer_rate_rad_s, pitch_rad
        self._eval()
        self.omitted_m_s2 = self._out[3 + 3 * n :].copy()
        return self._out[:3].copy(), self._out[3 : 3 + 3 * n].reshape((3, n), order="F").copy()


def _cholesky_solve(S: ca.SX, B: ca.SX) -> ca.SX:
    """S^-1 B for a symmetric positive definite S (m x m, small), by an unrolled Cholesky
    factorisation: m^3/6 operations, against a symbolic QR's many more (CasADi's ``solve`` on SX)."""
    m = S.shape[0]
    L = [[ca.SX(0)] * m for _ in range(m)]
    for j in range(m):
        d = S[j, j] - sum((L[j][k] ** 2 for k in range(j)), ca.SX(0))
        L[j][j] = ca.sqrt(d)
        for i in range(j + 1, m):
            L[i][j] = (S[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), ca.SX(0))) / L[j][j]
    cols = []
    for c in range(B.shape[1]):
        w = [None] * m  # L w = b
        for i in range(m):
            w[i] = (B[i, c] - sum((L[i][k] * w[k] for k in range(i)), ca.SX(0))) / L[i][i]
        v = [None] * m  # L' v = w
        for i in reversed(range(m)):
            v[i] = (w[i] - sum((L[k][i] * v[k] for k in range(i + 1, m)), ca.SX(0))) / L[i][i]
        cols.append(ca.vertcat(*v))
    return ca.horzcat(*cols)


def _update_function(m: int) -> ca.Function:
    """The Kalman update of an m-dimensional measurement as one function:
    (z, P, y, H, R, g) -> (z + K y, P+, NIS), one flat vector each way (column-major).

        S = H P H' + R,   NIS = y' S^-1 y,   W = P H' S^-1,   K = diag(g) W,
        P+ = (I - K H) P (I - K H)' + K R K'   (the Joseph form: exact for any K, so for g's zeroed rows)

    g (N) scales the gain's rows: 1, or 0 for a state held (mu while the rear tyre grips).
    The Joseph form is evaluated in its expanded form, which is the same matrix: with
    M = W (P H')' (symmetric), K H P = G M, K S K' = G M G, so
    P+_ij = P_ij - (g_i + g_j - g_i g_j) M_ij, i.e. P - M with the held block unchanged.
    That is n^2 m operations and symmetric by construction (its lower triangle, mirrored),
    against the Joseph product's 2 n^3 (15-28k instructions for m = 1..7, now ~1-3k; measured in
    docs/ekf.md, "Cost").
    """
    n = N_STATES
    flat = ca.SX.sym("in", n + n * n + m + m * n + m * m + n)
    i = 0

    def take(rows: int, cols: int = 1) -> ca.SX:
        nonlocal i
        block = ca.reshape(flat[i : i + rows * cols], rows, cols)
        i += rows * cols
        return block

    z, P, y, H, R, g = take(n), take(n, n), take(m), take(m, n), take(m, m), take(n)
    z_next, P_next, nis = _kalman_update(z, P, y, H, R, g)
    out = ca.vertcat(z_next, ca.vec(ca.densify(P_next)), nis)
    return ca.Function(f"sttw_ekf_update_{n}_{m}", [flat], [ca.densify(out)], {"cse": True})


def _kalman_update(z: ca.SX, P: ca.SX, y: ca.SX, H: ca.SX, R: ca.SX, g: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """(z + K y, P+, NIS) of :func:`_update_function`, symbolic."""
    n = N_STATES
    PHt = ca.mtimes(P, H.T)
    S = ca.mtimes(H, PHt) + R
    S = 0.5 * (S + S.T)
    Si_y = _cholesky_solve(S, y)
    nis = ca.dot(y, Si_y)
    W = ca.transpose(_cholesky_solve(S, PHt.T))  # P H' S^-1 (S symmetric)
    K = ca.diag(g) @ W
    P_next = ca.SX(n, n)
    for c in range(n):
        for r in range(c, n):
            M_rc = ca.dot(W[r, :].T, PHt[c, :].T)
            v = 0.5 * (P[r, c] + P[c, r]) - (g[r] + g[c] - g[r] * g[c]) * M_rc
            P_next[r, c] = v
            if r != c:
                P_next[c, r] = v
    return z + ca.mtimes(K, y), P_next, nis


def _body_rates_sx(z: ca.SX, pitch: ca.SX) -> ca.SX:
    """:func:`body_rates`' w, symbolic (the same expressions; H comes by differentiation)."""
    phi, phidot, psidot = z[ROLL], z[ROLL_RATE], z[YAW_RATE]
    theta = pitch - z[PITCH_ERROR]
    cth, sth, cphi, sphi = ca.cos(theta), ca.sin(theta), ca.cos(phi), ca.sin(phi)
    return ca.vertcat(cth * phidot - sth * cphi * psidot, sphi * psidot, sth * phidot + cth * cphi * psidot)


def _pitch_rate_variance_sx(z: ca.SX, body_y_rate: ca.SX) -> ca.SX:
    """:func:`~estimators.ekf.aid_sources.gyro.pitch_rate_variance`, symbolic."""
    return (body_y_rate - ca.sin(z[ROLL]) * z[YAW_RATE]) ** 2


def _gyro_measurement(z: ca.SX, c: ca.SX, R: ca.SX) -> tuple[ca.SX, ca.SX]:
    """The gyro's (h, R(z)) with ``c`` = [pitch, body_y_rate] (GyroSource.measure and .noise)."""
    pr2 = _pitch_rate_variance_sx(z, c[1])
    return _body_rates_sx(z, c[0]) + z[BIAS], R + ca.SX(ca.Sparsity.triplet(3, 3, [1], [1]), pr2)


def _imu_pair_measurement(z: ca.SX, c: ca.SX, R: ca.SX) -> tuple[ca.SX, ca.SX]:
    """The gyro + ATTITUDE pair's (h, R(z)) with ``c`` = [pitch, body_y_rate] (ImuPairSource)."""
    w = _body_rates_sx(z, c[0])
    h = ca.vertcat(w + z[BIAS], z[ROLL] + z[ATTITUDE_ERROR], w[0], w[2], w[1])
    pr2 = _pitch_rate_variance_sx(z, c[1])
    return h, R + ca.SX(ca.Sparsity.triplet(7, 7, [1, 6, 1, 6], [1, 6, 6, 1]), ca.vertcat(pr2, pr2, pr2, pr2))


def _accel_update_measurement(z: ca.SX, c: ca.SX, R: ca.SX) -> tuple[ca.SX, ca.SX]:
    """The accelerometer's (h, R(z)) with ``c`` = [steer_rate, pitch, imu_x, imu_height, p]
    (AccelSource.measure and .noise: what the quasi-steady model leaves out counts as noise)."""
    h, omitted = _accel_measurement(z, c)
    return h, R + ca.diag(omitted**2)


#: The sources with one compiled call for their whole update: (dimension, context size, measurement).
_SOURCE_MEASUREMENTS = {
    "gyro": (3, 2, _gyro_measurement),
    "imu_pair": (7, 2, _imu_pair_measurement),
    "accel": (3, 4 + len(PARAM_NAMES), _accel_update_measurement),
}


def _source_update_function(kind: str) -> ca.Function:
    """A source's whole update in one function: (z, P, value, c, R, g) -> (z + K y, P+, NIS, y),
    one flat vector each way (column-major): its measurement h(z, c), H = dh/dz, its noise
    R(z, c) from the base ``R`` (the source's, plus a recovery's), y = value - h, and the
    update of :func:`_update_function` on them. ``c``: what the measurement takes besides z
    (the context's pitch and rates, the mount, the model's parameters; ``_SOURCE_MEASUREMENTS``).
    """
    n = N_STATES
    m, n_c, measurement = _SOURCE_MEASUREMENTS[kind]
    flat = ca.SX.sym("in", n + n * n + m + n_c + m * m + n)
    o = np.cumsum([0, n, n * n, m, n_c, m * m, n])
    z, P, value, c, R, g = (flat[a:b] for a, b in zip(o[:-1], o[1:]))
    P, R = ca.reshape(P, n, n), ca.reshape(R, m, m)
    h, R_z = measurement(z, c, R)
    y = value - h
    z_next, P_next, nis = _kalman_update(z, P, y, ca.jacobian(h, z), R_z, g)
    out = ca.vertcat(z_next, ca.vec(ca.densify(P_next)), nis, y)
    return ca.Function(f"sttw_ekf_{kind}_update_{n}", [flat], [ca.densify(out)], {"cse": True})


@lru_cache(maxsize=8)
def source_update_function(kind: str) -> ca.Function:
    """:func:`_source_update_function`, compiled and cached on disk (the CasADi VM without gcc)."""
    return compiled_function(_source_update_function(kind))


@lru_cache(maxsize=8)
def update_function(m: int) -> ca.Function:
    """:func:`_update_function`, compiled and cached on disk (the CasADi VM without gcc)."""
    return compiled_function(_update_function(m))


class UpdateModel:
    """One Kalman update of an m-dimensional measurement (:func:`_update_function`) through a
    FunctionBuffer: one compiled call for S, the NIS, the gain and the Joseph form (~26 updates
    per 20 ms period; numpy's 14x14 steps and small inverses were ~70 % of the filter's cost).

    Call it with the prior and the measurement; it returns the NIS and keeps the posterior in
    :attr:`z` and :attr:`P` (views of its output buffer: copy to keep them past the next call).
    """

    def __init__(self, m: int) -> None:
        n = N_STATES
        self.m = m
        self._in = np.zeros(n + n * n + m + m * n + m * m + n)
        self._out = np.zeros(n + n * n + 1)
        o = np.cumsum([0, n, n * n, m, m * n, m * m, n])
        self._z, self._P, self._y, self._H, self._R, self._g = (self._in[a:b] for a, b in zip(o[:-1], o[1:]))
        # column-major views of the input: a matrix is copied in once (ravel(order="F") copied twice)
        self._P = self._P.reshape((n, n), order="F")
        self._H = self._H.reshape((m, n), order="F")
        self._R = self._R.reshape((m, m), order="F")
        self._g[:] = 1.0
        self.z = self._out[:n]
        self.P = self._out[n : n + n * n].reshape((n, n), order="F")
        #: the posterior as one flat state (:data:`STATE_SIZE`: z, then P column-major), a view
        self.state = self._out[:STATE_SIZE]
        self._fn = update_function(m)
        self._buffer, self._eval = self._fn.buffer()
        self._buffer.set_arg(0, memoryview(self._in))
        self._buffer.set_res(0, memoryview(self._out))

    def __call__(
        self,
        z: np.ndarray,
        P: np.ndarray,
        y: np.ndarray,
        H: np.ndarray,
        R: np.ndarray,
        hold: int | None = None,
    ) -> float:
        """The NIS of innovation ``y`` (m,) for measurement Jacobian ``H`` (m x N) and noise ``R``
        (m x m) at the prior (z, P); the posterior goes to :attr:`z`, :attr:`P`. ``hold``: a state
        index whose gain row is zero (held by the update), or None."""
        self._z[:] = z
        self._P[...] = P
        self._y[:] = y
        self._H[...] = H
        self._R[...] = R
        if hold is not None:
            self._g[hold] = 0.0
        self._eval()
        if hold is not None:
            self._g[hold] = 1.0
        return float(self._out[-1])


class SourceUpdate:
    """A source's whole update (:func:`_source_update_function`: its h, H and state-dependent R,
    the NIS, the gain and the posterior) in one compiled call through a FunctionBuffer.

    The numpy path (the source's ``measure`` and ``noise``, then :class:`UpdateModel`) is the
    reference; this is the same update with ~5-10 numpy steps per sample folded into the call.
    After a call: the NIS is returned, the posterior is in :attr:`z` and :attr:`P` and the
    innovation in :attr:`y` (views of the output buffer: copy to keep them past the next call).

    Args:
        kind: "gyro", "imu_pair" or "accel".
        constants: the tail of the context vector ``c`` that never changes (the accelerometer's
            mount and the model's parameters); the head, :attr:`c`, is set before each call.
    """

    def __init__(self, kind: str, constants: np.ndarray | None = None) -> None:
        n = N_STATES
        self.m, n_c, _ = _SOURCE_MEASUREMENTS[kind]
        m = self.m
        self._in = np.zeros(n + n * n + m + n_c + m * m + n)
        self._out = np.zeros(n + n * n + 1 + m)
        o = np.cumsum([0, n, n * n, m, n_c, m * m, n])
        self._z, P, self._value, c, R, self._g = (self._in[a:b] for a, b in zip(o[:-1], o[1:]))
        self._P, self._R = P.reshape((n, n), order="F"), R.reshape((m, m), order="F")
        k = n_c if constants is None else n_c - len(constants)
        if constants is not None:
            c[k:] = constants
        #: the varying head of the context vector (set before each call)
        self.c = c[:k]
        self._g[:] = 1.0
        self.z = self._out[:n]
        self.P = self._out[n : n + n * n].reshape((n, n), order="F")
        #: the posterior as one flat state (:data:`STATE_SIZE`: z, then P column-major), a view
        self.state = self._out[:STATE_SIZE]
        self.y = self._out[n + n * n + 1 :]
        self._fn = source_update_function(kind)
        self._buffer, self._eval = self._fn.buffer()
        self._buffer.set_arg(0, memoryview(self._in))
        self._buffer.set_res(0, memoryview(self._out))

    def __call__(
        self, z: np.ndarray, P: np.ndarray, value: np.ndarray, R: np.ndarray, hold: int | None = None
    ) -> float:
        """The NIS of measurement ``value`` (m,) with base noise ``R`` (m x m) at the prior (z, P)
        and the context head :attr:`c`; ``hold``: a state index whose gain row is zero, or None."""
        self._z[:] = z
        self._P[...] = P
        self._value[:] = value
        self._R[...] = R
        if hold is not None:
            self._g[hold] = 0.0
        self._eval()
        if hold is not None:
            self._g[hold] = 1.0
        return float(self._out[N_STATES + N_STATES * N_STATES])
