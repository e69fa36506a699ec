"""The drift circle in the world, and the outer loop that puts it where the user wants it.

**The circle of a drift.** In a steady drift the whole robot turns about one point of the floor,
the instantaneous centre of rotation (ICR): every point of the frame, the rear contact included,
runs on a circle about it. With the rear contact's velocity v_r = (v_rx, v_ry) in body axes (x
forward, y right; the drift model's kinematics give it from the state x) and the yaw rate psidot
(positive turning right, about z down), the frame-fixed point r (body axes, from the rear contact)
has velocity v_r + psidot z x r = (v_rx - psidot r_y, v_ry + psidot r_x), zero at

    r_x = -v_ry / psidot,    r_y = v_rx / psidot,

so the centre in the world is c = p + Rot(psi) r (p the rear contact, psi the heading; the paper's
world frame: X forward at the start, Y right) and the drift's radius is R = |v_r| / |psidot|.

**Moving the centre.** Write c = p + R n with n the unit vector from the rear contact to the centre.
While the robot runs on a circle, p' = R psidot t (t the tangent) and n' = -psidot t, so
c' = R' n: the centre moves only while the radius changes, along the line from the robot to the
centre, outward when the radius grows. With the error e = c_target - c and V = |e|^2 / 2,

    V' = -e . c' = -R' (e . n),   and the law   R' = k (e . n)   gives   V' = -k (e . n)^2 <= 0.

V' is zero only where e is perpendicular to n; n turns with the heading (once a lap), so e . n
cannot stay zero unless e = 0 (LaSalle): the centre converges onto the target. The radius
oscillates about its target once a lap with an amplitude of about k |e| / psidot, and each lap moves
the centre about pi k |e| / psidot toward the target, a time constant of about 2 / k.

**Realised through the yaw-rate target.** The MPC holds an equilibrium chosen by (steer, yaw
rate); at a fixed steer the equilibria's radius R(psidot) changes with the yaw rate, so the loop
commands the radius offset rho (its integral of k (e . n)) as a yaw-rate offset rho / (dR/dpsidot),
slope measured on NDESA's equilibria at the target. The MPC and the drift take a while to follow
(the inner loop's lag tau): the radius offset takes effect when n has turned on by psidot tau, so the
law uses n turned ahead by that angle (``lead_s``). |rho| is limited (``max_radius_offset_m``) so the
drift stays near its equilibrium; the LaSalle argument holds for the unsaturated law and the limit
only slows convergence from far away.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np

from sttw_stack.core.config import check_positive
from sttw_stack.core.msgs import PathState, StateEstimate
from sttw_stack.model.drift import DriftModel

#: The centre estimate's low-pass time constant (s): the ICR from one state is noisy (the state's
#: noise divided by the yaw rate), and a few tenths of a second average it without a lag that matters
#: next to the lap (4 s at 1.5 rad/s).
CENTRE_FILTER_S = 0.3


@dataclass(frozen=True)
class DriftCircle:
    """A drift circle in the paper's world frame (X forward at the start, Y right; m)."""

    centre_x_m: float
    centre_y_m: float
    radius_m: float

    @property
    def centre(self) -> np.ndarray:
        return np.array([self.centre_x_m, self.centre_y_m])


def drift_centre(
    x_m: float, y_m: float, heading_rad: float, rear_contact_velocity: np.ndarray, yaw_rate_rad_s: float
) -> DriftCircle | None:
    """The instantaneous centre of rotation of the frame and the rear contact's distance from it.

    Args:
        x_m, y_m: the rear contact in the world (m); heading_rad: psi (rad, positive turning right).
        rear_contact_velocity: (v_rx, v_ry), the frame-fixed point at the rear contact (m/s, body axes).
        yaw_rate_rad_s: psidot (rad/s).

    Returns None while the robot barely turns (|psidot| < 0.05 rad/s: the centre is far away and
    meaningless).
    """
    if not abs(yaw_rate_rad_s) >= 0.05:
        return None
    v_rx, v_ry = float(rear_contact_velocity[0]), float(rear_contact_velocity[1])
    r_x, r_y = -v_ry / yaw_rate_rad_s, v_rx / yaw_rate_rad_s
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return DriftCircle(x_m + c * r_x - s * r_y, y_m + s * r_x + c * r_y, math.hypot(r_x, r_y))


def model_rear_contact_velocity(model: DriftModel) -> Callable[[np.ndarray], np.ndarray]:
    """x (5,) -> the rear contact's velocity (v_rx, v_ry) (m/s, body axes) by ``model``'s kinematics."""
    return lambda x: model.kinematics(x)["v_r"]


def equilibrium_radius(model: DriftModel, x_eq: np.ndarray) -> float:
    """The drift circle's radius (m) of the equilibrium state ``x_eq`` (the rear contact's)."""
    v_r = model.kinematics(x_eq)["v_r"]
    return float(np.hypot(v_r[0], v_r[1]) / abs(x_eq[3]))


@dataclass(frozen=True)
class CircleTrackerConfig:
    """The outer loop's settings.

    Attributes:
        centre_m: (X, Y) of the wanted circle's centre in the world (m).
        gain_1_s: k of R' = k (e . n) (1/s); the centre's error decays with a time constant of about
            2 / k.
        lead_s: how far ahead (s) of the inner loop's response n is taken.
        max_radius_offset_m: the limit of the commanded radius offset (m).
        radius_return_s: the time constant (s) with which the radius offset returns to zero: without
            it the centre would settle on the target with the radius off by whatever offset moved it
            there (0: no return).
        centre_integral_s: T_I of the integral on the centre error (s; 0: none): a push of the floor
            fixed in place (the tiles under the circle) needs a radius swing of its own every lap, which
            the proportional law makes only from a standing error; the integral makes it from its sum.
        max_integral_m: the limit of what the integral adds to the error (m).
        integrate_within_m: the integral integrates while the centre is this close to the target (m).
    """

    centre_m: tuple[float, float]
    gain_1_s: float = 1.0
    lead_s: float = 0.45
    max_radius_offset_m: float = 0.2
    radius_return_s: float = 8.0
    centre_integral_s: float = 10.0
    max_integral_m: float = 0.2
    integrate_within_m: float = 0.35

    def __post_init__(self) -> None:
        if len(self.centre_m) != 2 or not all(math.isfinite(v) for v in self.centre_m):
            raise ValueError(f"centre_m: expected two finite numbers (m), got {self.centre_m!r}")
        numbers = [f.name for f in fields(self) if f.name != "centre_m"]
        check_positive(self, CircleTrackerConfig, dict.fromkeys(numbers, "a finite number >= 0"), numbers)


class CircleTracker:
    """The outer loop: from the estimated pose and state, the yaw-rate offset that moves the drift's
    circle onto the wanted one (module docstring).

    Args:
        config: the wanted centre and the loop's settings.
        rear_contact_velocity: x (5,) -> (v_rx, v_ry) (m/s, body axes): the drift model's kinematics
            (:func:`model_rear_contact_velocity`).
        radius_slope_m_per_rad_s: dR/dpsidot of the target's equilibria at the fixed steer (m per
            rad/s; NDESA's: :func:`plan_circle`).
        base_yaw_offset_rad_s: the constant yaw-rate offset from the schedule's target to the drift of
            the wanted radius (0 at the target drift's own radius).
        radius_m: the wanted circle's radius (m; for the record, :attr:`circle`: the loop moves the
            centre, the radius is the equilibrium's).
        yaw_rate_rad_s: the yaw rate of the drift on that circle (rad/s; for the record, :attr:`lap_s`).
    """

    def __init__(
        self,
        config: CircleTrackerConfig,
        rear_contact_velocity: Callable[[np.ndarray], np.ndarray],
        radius_slope_m_per_rad_s: float,
        base_yaw_offset_rad_s: float = 0.0,
        radius_m: float = math.nan,
        yaw_rate_rad_s: float = math.nan,
    ):
        if not (math.isfinite(radius_slope_m_per_rad_s) and abs(radius_slope_m_per_rad_s) > 1e-6):
            raise ValueError(
                "radius_slope_m_per_rad_s: expected a finite non-zero slope, "
                f"got {radius_slope_m_per_rad_s!r}"
            )
        self.config = config
        self.rear_contact_velocity = rear_contact_velocity
        self.slope = float(radius_slope_m_per_rad_s)
        self.base_yaw_offset_rad_s = float(base_yaw_offset_rad_s)
        self.target = np.asarray(config.centre_m, dtype=float)
        self.circle = DriftCircle(float(self.target[0]), float(self.target[1]), float(radius_m))
        #: one lap of the drift on the wanted circle (s)
        self.lap_s = 2 * math.pi / abs(yaw_rate_rad_s)
        self.reset()

    def reset(self) -> None:
        """Forget the centre estimate and the radius offset."""
        self.centre: np.ndarray | None = None  # the low-passed centre estimate (m)
        self.radius_offset_m = 0.0
        self.error_integral = np.zeros(2)  # the integral of the centre error (m s)
        self._last_ns: int | None = None

    def restart(self) -> None:
        """Forget the centre estimate and the radius offset but keep the integral of the centre error:
        a drift that comes back to this circle (the figure-8's) meets the same push of the floor."""
        integral = self.error_integral
        self.reset()
        self.error_integral = integral

    @property
    def yaw_rate_offset_rad_s(self) -> float:
        """The yaw-rate offset from the schedule's target: the wanted radius' and the one that realises
        the current radius offset (rad/s)."""
        return self.base_yaw_offset_rad_s + self.radius_offset_m / self.slope

    def message(self, t_ns: int) -> PathState | None:
        """The loop's state as a message (None before its first centre estimate)."""
        if self.centre is None:
            return None
        c = self.circle
        return PathState(
            int(t_ns),
            c.centre_x_m,
            c.centre_y_m,
            c.radius_m,
            float(self.centre[0]),
            float(self.centre[1]),
            self.centre_error_m(),
            self.radius_offset_m,
            self.yaw_rate_offset_rad_s,
        )

    def centre_error_m(self) -> float:
        """|c_target - c| of the current centre estimate (NaN before the first)."""
        return float("nan") if self.centre is None else float(np.linalg.norm(self.target - self.centre))

    def update(self, estimate: StateEstimate, t_ns: int) -> float:
        """One period: the centre from ``estimate`` (its pose must be finite, else nothing changes),
        then the offset's integral; returns :attr:`yaw_rate_offset_rad_s`."""
        pose = (estimate.x_m, estimate.y_m, estimate.heading_rad)
        if not all(math.isfinite(v) for v in pose):
            return self.yaw_rate_offset_rad_s
        circle = drift_centre(*pose, self.rear_contact_velocity(estimate.x), estimate.yaw_rate_rad_s)
        if circle is None:
            return self.yaw_rate_offset_rad_s
        dt = 0.0 if self._last_ns is None else (t_ns - self._last_ns) / 1e9
        self._last_ns = t_ns
        if self.centre is None:
            self.centre = circle.centre
        else:
            self.centre = self.centre + min(1.0, dt / CENTRE_FILTER_S) * (circle.centre - self.centre)
        p = np.array([estimate.x_m, estimate.y_m])
        to_centre = self.centre - p
        distance = float(np.linalg.norm(to_centre))
        if distance < 1e-6 or dt <= 0:
            return self.yaw_rate_offset_rad_s
        # n turned ahead by the angle the heading turns over the inner loop's lag: n turns with the
        # heading, in its sense (psidot > 0 turns X toward Y, the rotation by +angle).
        angle = estimate.yaw_rate_rad_s * self.config.lead_s
        c, s = math.cos(angle), math.sin(angle)
        n = to_centre / distance
        n_lead = np.array([c * n[0] - s * n[1], s * n[0] + c * n[1]])
        error = self.target - self.centre
        ti = self.config.centre_integral_s
        if ti > 0:
            # The integral of the error near the target only (conditional integration: the approach
            # from far away would wind it up and overshoot), limited to what it may add (anti-windup).
            bound = self.config.max_integral_m * ti
            if float(np.linalg.norm(error)) < self.config.integrate_within_m:
                self.error_integral = np.clip(self.error_integral + dt * error, -bound, bound)
            error = error + self.error_integral / ti
        limit, ret = self.config.max_radius_offset_m, self.config.radius_return_s
        change = self.config.gain_1_s * float(error @ n_lead) - (
            self.radius_offset_m / ret if ret > 0 else 0.0
        )
        self.radius_offset_m = float(np.clip(self.radius_offset_m + dt * change, -limit, limit))
        return self.yaw_rate_offset_rad_s


@dataclass(frozen=True)
class CirclePlan:
    """The drift that lies on the wanted circle: its yaw-rate target, radius, and dR/dpsidot there."""

    yaw_rate_rad_s: float
    radius_m: float
    radius_slope_m_per_rad_s: float


def plan_circle(
    equilibrium_at: Callable[[float], np.ndarray],
    model: DriftModel,
    yaw_rate_rad_s: float,
    radius_m: float | None = None,
    step_rad_s: float = 0.02,
) -> CirclePlan:
    """The yaw rate whose equilibrium (at the target's steer) runs on ``radius_m`` (None: the target
    ``yaw_rate_rad_s`` itself), by the secant method on the equilibria's radius, and dR/dpsidot there.

    Args:
        equilibrium_at: psidot (rad/s) -> the equilibrium state x (5,) at the target's steer
            (NDESA; raises :class:`~sttw_stack.control.mpc.reference.ScheduleError` where none).
        model: the drift model (the radius from the equilibrium's kinematics).

    Raises ValueError when no equilibrium near the target has the wanted radius.
    """

    def radius(yaw: float) -> float:
        return equilibrium_radius(model, equilibrium_at(yaw))

    def slope(yaw: float) -> float:
        return (radius(yaw + step_rad_s) - radius(yaw - step_rad_s)) / (2 * step_rad_s)

    yaw = float(yaw_rate_rad_s)
    if radius_m is not None:
        for _ in range(20):
            error = radius(yaw) - radius_m
            if abs(error) < 1e-4:
                break
            yaw = yaw - error / slope(yaw)
            if not 0.05 < abs(yaw) < 10 or yaw * yaw_rate_rad_s <= 0:
                break
        if not abs(radius(yaw) - radius_m) < 1e-3:
            raise ValueError(
                f"radius_m: no drift at this steer runs on a {radius_m:g} m circle "
                f"(the target's own radius is {radius(yaw_rate_rad_s):.3f} m)"
            )
    return CirclePlan(yaw, radius(yaw), slope(yaw))


def fit_circle(x_m: np.ndarray, y_m: np.ndarray) -> DriftCircle | None:
    """The least-squares circle through the points (the algebraic fit: x^2 + y^2 = 2 a x + 2 b y + c,
    linear in the centre (a, b) and c = r^2 - a^2 - b^2); None for fewer than 3 points or a line."""
    x, y = np.asarray(x_m, dtype=float), np.asarray(y_m, dtype=float)
    if len(x) < 3:
        return None
    design = np.column_stack((2 * x, 2 * y, np.ones_like(x)))
    (a, b, c), *_ = np.linalg.lstsq(design, x * x + y * y, rcond=None)
    r2 = c + a * a + b * b
    if not (np.isfinite(r2) and r2 > 0):
        return None
    return DriftCircle(float(a), float(b), float(math.sqrt(r2)))
