"""The pose filter: where the robot is on the floor, from dead reckoning and position fixes.

States s = [x, y, psi]: the rear contact in the world frame of the position source (m) and the
heading (rad, about z down, positive turning toward y), with their 3x3 covariance. It runs beside
the estimator of the drift state (the EKF, or any other: :class:`PosedEstimator` wraps it), which it
reads: the drift state x gives the rear contact's velocity in body axes through the drift model's
kinematics (the rolling front wheel's constraint: the front tyre rolls, the rear slides, so the rear
wheel is no odometer), and the yaw rate turns the heading. The pose does not feed back into the drift
state (nothing in the drift's dynamics depends on where on the floor it is), so the two filters are
one EKF with a block-diagonal covariance, kept apart.

    predict:  x' = cos(psi) v_rx - sin(psi) v_ry,   y' = sin(psi) v_rx + cos(psi) v_ry,   psi' = psidot

A fix (:class:`~sttw_stack.core.msgs.PositionFix`: motion capture's position and heading, or a
GNSS position) is fused as a linear measurement of (x, y[, psi]), gated on its normalised
innovation squared like every other source of the EKF. A fix arrives late (the source's latency):
its innovation is taken against the pose at its own sample time (kept for :data:`HISTORY_S`) and
the correction applied to the pose now, the standard first-order treatment of a delayed
measurement (the correction's effect on the motion since is of second order over tens of ms).

Without a heading in the fixes (GNSS), the heading is initialised once the robot has moved
:data:`HEADING_BASELINE_M` between two fixes: the course between them minus the direction of the
rear contact's velocity in body axes (the drift's side slip), and from then on corrected through
the position innovations (the covariance couples them).

The pose is reported while fixes keep coming: after ``timeout_s`` without an accepted fix it is
NaN again (dead reckoning drifts: a heading error of 1 deg moves the drift circle's centre 2 cm a
lap) and the filter re-initialises from the next fixes.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
from scipy.stats import chi2

from sttw_stack.core.config import check_positive
from sttw_stack.core.msgs import AppliedCommand, PositionFix, SensorFrame, SourceHealth, StateEstimate
from sttw_stack.loop.interfaces import Estimator
from sttw_stack.model.drift import DriftModel

#: How long the pose history is kept for late fixes (s).
HISTORY_S = 0.5
#: The distance between two heading-less fixes that initialises the heading from their course (m).
HEADING_BASELINE_M = 0.3


def wrap_angle(angle: float) -> float:
    """``angle`` wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class PoseOptions:
    """The pose filter's tuning.

    Attributes:
        velocity_std_m_s: the dead-reckoned velocity's error (m/s, each axis, white): the drift
            model's kinematics against the robot's (front tyre creep, the fork's geometry).
        yaw_rate_std_rad_s: the yaw rate's error (rad/s, white): what the EKF's gyro leaves.
        gate_sigma: fixes whose innovation is beyond this many standard deviations are refused.
        timeout_s: without an accepted fix for this long the pose is not reported (s).
        initial_heading_std_rad: the heading's standard deviation when it is initialised from a
            course (rad).
    """

    velocity_std_m_s: float = 0.05
    yaw_rate_std_rad_s: float = 0.01
    gate_sigma: float = 5.0
    timeout_s: float = 1.0
    initial_heading_std_rad: float = 0.1

    def __post_init__(self) -> None:
        check_positive(self, PoseOptions)


class PoseFilter:
    """The 3-state pose filter (module docstring). Times are integer nanoseconds of the I/O clock."""

    def __init__(self, options: PoseOptions | None = None) -> None:
        self.options = options or PoseOptions()
        self.accepted = 0
        self.rejected = 0
        self.last_nis = math.nan
        self.reset()

    def reset(self) -> None:
        """Forget the pose (the next fixes initialise it)."""
        self.s = np.full(3, np.nan)
        self.P = np.diag([1.0, 1.0, math.pi**2])
        self.t_ns: int | None = None
        self.heading_known = False
        self.last_fix_ns: int | None = None
        self._first_fix: PositionFix | None = None  # a heading-less fix waiting for a baseline
        self._history: deque[tuple[int, np.ndarray]] = deque()

    @property
    def initialised(self) -> bool:
        return bool(np.all(np.isfinite(self.s)))

    def pose(self, t_ns: int) -> tuple[float, float, float]:
        """(x, y, psi) at the filter's time, or NaNs: not initialised, or no fix for ``timeout_s``."""
        if not self.initialised or self.last_fix_ns is None:
            return (math.nan, math.nan, math.nan)
        if (t_ns - self.last_fix_ns) / 1e9 > self.options.timeout_s:
            return (math.nan, math.nan, math.nan)
        return float(self.s[0]), float(self.s[1]), wrap_angle(float(self.s[2]))

    def predict(self, t_ns: int, rear_contact_velocity: np.ndarray, yaw_rate_rad_s: float) -> None:
        """Dead-reckon from the filter's time to ``t_ns`` with the rear contact's body velocity (m/s)
        and the yaw rate (rad/s) held over the interval (midpoint heading: exact for a constant turn's
        heading, second-order in position)."""
        if self.t_ns is None or not self.initialised:
            self.t_ns = t_ns
            return
        dt = (t_ns - self.t_ns) / 1e9
        self.t_ns = t_ns
        if dt <= 0:
            return
        if (t_ns - (self.last_fix_ns or t_ns)) / 1e9 > self.options.timeout_s:
            self.reset()  # dead reckoning alone for too long: start again from the next fixes
            self.t_ns = t_ns
            return
        v_x, v_y = float(rear_contact_velocity[0]), float(rear_contact_velocity[1])
        psi_mid = self.s[2] + 0.5 * dt * yaw_rate_rad_s
        c, s = math.cos(psi_mid), math.sin(psi_mid)
        world_x, world_y = c * v_x - s * v_y, s * v_x + c * v_y
        self.s += dt * np.array([world_x, world_y, yaw_rate_rad_s])
        F = np.array([[1.0, 0.0, -dt * world_y], [0.0, 1.0, dt * world_x], [0.0, 0.0, 1.0]])
        o = self.options
        Q = np.diag(
            [o.velocity_std_m_s**2 * dt**2, o.velocity_std_m_s**2 * dt**2, o.yaw_rate_std_rad_s**2 * dt**2]
        )
        self.P = F @ self.P @ F.T + Q
        self._history.append((t_ns, self.s.copy()))
        while self._history and (t_ns - self._history[0][0]) / 1e9 > HISTORY_S:
            self._history.popleft()

    def _state_at(self, t_ns: int) -> np.ndarray:
        """The pose at ``t_ns``: interpolated between the two kept poses around it (the oldest kept
        before the history, the current after it)."""
        later_t, later = self.t_ns, self.s
        for t, s in reversed(self._history):
            if t <= t_ns:
                if later_t is None or later_t <= t:
                    return s
                w = (t_ns - t) / (later_t - t)
                return s + min(1.0, w) * (later - s)
            later_t, later = t, s
        return later

    def fuse(
        self,
        fix: PositionFix,
        fix_time_ns: int,
        body_velocity: np.ndarray | None = None,
        yaw_rate_rad_s: float = 0.0,
    ) -> bool:
        """Fuse ``fix``, sampled at ``fix_time_ns`` on the I/O clock; returns whether it was accepted.

        ``body_velocity`` (the rear contact's, body axes) and the yaw rate carry the pose forward to a
        fix newer than it, and initialise the heading from two heading-less fixes. A non-finite fix
        is refused."""
        values = (fix.x_m, fix.y_m, fix.position_std_m)
        if not all(math.isfinite(v) for v in values) or not fix.position_std_m > 0:
            self.rejected += 1
            return False
        has_heading = math.isfinite(fix.heading_rad) and math.isfinite(fix.heading_std_rad)
        if not self.initialised:
            return self._initialise(fix, fix_time_ns, has_heading, body_velocity, yaw_rate_rad_s)
        if self.t_ns is not None and fix_time_ns > self.t_ns and body_velocity is not None:
            self.predict(fix_time_ns, body_velocity, yaw_rate_rad_s)  # a fix newer than the pose: catch up
        past = self._state_at(fix_time_ns)
        rows = [0, 1, 2] if has_heading else [0, 1]
        z = np.array([fix.x_m, fix.y_m, fix.heading_rad][: len(rows)])
        innovation = z - past[rows]
        if has_heading:
            innovation[2] = wrap_angle(innovation[2])
        H = np.eye(3)[rows]
        stds = [fix.position_std_m, fix.position_std_m, fix.heading_std_rad][: len(rows)]
        R = np.diag(np.square(stds))
        S = H @ self.P @ H.T + R
        nis = float(innovation @ np.linalg.solve(S, innovation))
        self.last_nis = nis
        if nis > chi2.ppf(chi2.cdf(self.options.gate_sigma**2, 1), len(rows)):
            self.rejected += 1
            return False
        K = self.P @ H.T @ np.linalg.inv(S)
        correction = K @ innovation
        self.s = self.s + correction
        self._history = deque((t, s + correction) for t, s in self._history)
        joseph = np.eye(3) - K @ H
        self.P = joseph @ self.P @ joseph.T + K @ R @ K.T
        self.P = 0.5 * (self.P + self.P.T)
        self.accepted += 1
        self.last_fix_ns = max(self.last_fix_ns or fix_time_ns, fix_time_ns)
        return True

    def _initialise(
        self,
        fix: PositionFix,
        fix_time_ns: int,
        has_heading: bool,
        body_velocity: np.ndarray | None,
        yaw_rate_rad_s: float,
    ) -> bool:
        std = fix.position_std_m
        if has_heading:
            heading, heading_std = fix.heading_rad, fix.heading_std_rad
        else:
            first = self._first_fix
            if first is None or (fix.sample_time_ns - first.sample_time_ns) / 1e9 > self.options.timeout_s:
                self._first_fix = fix  # the baseline's start (again, if the last one is too old)
                return False
            if math.hypot(fix.x_m - first.x_m, fix.y_m - first.y_m) < HEADING_BASELINE_M:
                return False
            if body_velocity is None or not np.all(np.isfinite(body_velocity)):
                return False
            # The chord's direction is the course halfway along the arc: the course now is half the
            # arc's turn further. The heading is the course minus the velocity's direction in body
            # axes (the drift's side slip).
            chord = math.atan2(fix.y_m - first.y_m, fix.x_m - first.x_m)
            turned = yaw_rate_rad_s * (fix.sample_time_ns - first.sample_time_ns) / 1e9
            slip = math.atan2(float(body_velocity[1]), float(body_velocity[0]))
            heading = chord + 0.5 * turned - slip
            heading_std = self.options.initial_heading_std_rad
        self.s = np.array([fix.x_m, fix.y_m, wrap_angle(heading)])
        self.P = np.diag([std**2, std**2, heading_std**2])
        self.heading_known = True
        self.t_ns = fix_time_ns  # the pose is the fix's, at its time: the next predict carries it on
        self.last_fix_ns = fix_time_ns
        self._history.clear()
        self._history.append((self.t_ns, self.s.copy()))
        self.accepted += 1
        return True


#: The ``source`` of the pose filter's health records.
POSE_HEALTH_SOURCE = "estimator/pose"


class PosedEstimator(Estimator):
    """An estimator of the drift state with the pose filter beside it: its estimates carry the pose
    (``x_m``, ``y_m``, ``heading_rad``) while position fixes come and are accepted.

    Args:
        inner: the estimator of the drift state (its estimates drive the dead reckoning).
        model: the drift model (the rear contact's velocity from the state).
        source: the position source the fixes come from ("mocap", "gnss"; fixes of another source are
            refused and counted).
        latency_s: how much older than its receive time a fix's sample is, beyond the transport (the
            source's own latency, s): a fix's time on the I/O clock is its sample time plus the smallest
            delay seen so far (receive minus sample time: the clocks' offset and the transport) minus
            this.
        options: the pose filter's tuning.
    """

    def __init__(
        self,
        inner: Estimator,
        model: DriftModel,
        source: str,
        latency_s: float = 0.0,
        options: PoseOptions | None = None,
    ) -> None:
        self.inner = inner
        self.name = inner.name
        self.model = model
        self.source = source
        self.latency_ns = int(round(latency_s * 1e9))
        self.pose_filter = PoseFilter(options)
        self.foreign = 0  # fixes of another source than the configured one
        self._delay_ns: int | None = None
        self._messages: list = []
        self._was_valid = False
        self.lost = 0  # times the pose was dropped after it had come

    def reset(self) -> None:
        self.inner.reset()
        self.pose_filter.reset()
        self._delay_ns = None

    def observe(self, msg) -> None:
        self.inner.observe(msg)

    def update(self, frame: SensorFrame, applied: AppliedCommand | None = None) -> StateEstimate | None:
        estimate = self.inner.update(frame, applied)
        if estimate is None:
            return None
        pose_filter = self.pose_filter
        v_r = self.model.kinematics(estimate.x)["v_r"] if estimate.valid else None
        if v_r is not None:
            pose_filter.predict(estimate.t_ns, v_r, estimate.yaw_rate_rad_s)
        for fix in frame.of_type(PositionFix):
            if fix.source != self.source:
                self.foreign += 1
                continue
            delay = fix.t_ns - fix.sample_time_ns
            self._delay_ns = delay if self._delay_ns is None else min(self._delay_ns, delay)
            fix_time = fix.sample_time_ns + self._delay_ns - self.latency_ns
            pose_filter.fuse(fix, fix_time, v_r, estimate.yaw_rate_rad_s)
        x, y, heading = pose_filter.pose(estimate.t_ns)
        valid = math.isfinite(x)
        if valid != self._was_valid:  # a health record when the pose comes or goes
            self._was_valid = valid
            self.lost += 0 if valid else 1
            detail = (
                f"pose from {self.source}"
                if valid
                else f"no pose: no accepted {self.source} fix for {pose_filter.options.timeout_s:g} s"
            )
            self._messages.append(SourceHealth(estimate.t_ns, POSE_HEALTH_SOURCE, valid, detail=detail))
        return replace(estimate, x_m=x, y_m=y, heading_rad=heading)

    def drain_messages(self) -> list:
        out, self._messages = [*self.inner.drain_messages(), *self._messages], []
        return out

    def health_summary(self) -> dict:
        f = self.pose_filter
        return {
            **self.inner.health_summary(),
            "pose": {
                "source": self.source,
                "accepted": f.accepted,
                "rejected": f.rejected,
                "other_source": self.foreign,
                "lost": self.lost,
                "last_nis": f.last_nis,
            },
        }
