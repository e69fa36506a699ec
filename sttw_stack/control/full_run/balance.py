"""Upright riding: an LQR balance controller for the rolling bike, scheduled on speed.

Why not the drift model. The project's model (:mod:`sttw_stack.model.drift`) has a rear
tyre that always slides (Coulomb, |f| = mu N_r): at the rolling state (slip 0) its friction
direction is undefined and its linearisation is meaningless. A rolling rear wheel is a
non-holonomic contact instead: no lateral slip, and the tyre supplies whatever lateral force
that takes. For upright riding the classic linear rolling-bicycle model (Astrom, Klein and
Lennartsson, "Bicycle dynamics and control", IEEE CSM 2005, eq. (5)) on the paper's
parameters is enough:

    J phiddot = m g h phi - (m h v^2 / b) delta_f - (m h a v / b) deltadot_f,
    delta_f = delta cos(lambda),   J = Ixx + m h^2,

with the paper's signs (roll right positive, steer right positive: steering into the lean
pulls the contact line back under the COM). The state is z = [phi, phidot, delta] and the
input is the steer rate (what the steering servo takes); the LQR is designed on the zero-
order-hold discretisation at the control period, at a grid of forward speeds, and
interpolated (gain scheduling). The rear wheel's gyroscope, the trail's self-aligning moment
and the front wheel's gyroscope are left out: they stabilise a real bike above ~4 m/s and
are small at 1-2.5 m/s (docs/full_run.md measures the closed loop on the MuJoCo bike, which
has all of them).

Turning. A steady rolling turn at speed v and yaw rate W has delta_f = b W / v and
phi = atan(v W / g) (the lean that balances gravity against the centripetal load); the
controller tracks z_ref = [phi_ref, 0, delta_ref] of the turn it is asked to ride, with the
feedforward steer rate zero.

Robust to the rear tyre's stick/slip switch: the law needs no tyre state (only roll, roll
rate, steer and the speed from the front wheel, which always rolls), and when the rear
breaks loose the supervisor hands over to the drift MPC; the design and measurements are in
docs/full_run.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sttw_stack.core.params import VehicleParams
from sttw_stack.model.discrete import lqr_gain

#: Speeds (m/s) at which the LQR is designed; below the first one the law is not used.
SPEED_GRID_M_S = tuple(np.round(np.arange(0.6, 4.01, 0.2), 6))


@dataclass(frozen=True)
class BalanceWeights:
    """LQR weights of :class:`BalanceController` (z = [phi, phidot, delta], input deltadot).

    Bryson's rule (1 / acceptable deviation^2): phi 2 deg, phidot 20 deg/s, delta 10 deg,
    deltadot 1.5 rad/s. With deltadot 3 rad/s the MuJoCo bike weaves (steer +-5 deg limit
    cycle, the rear tyre at its grip) above 2.6 m/s; 1.5 rad/s rides 1-3.6 m/s without it
    (docs/full_run.md has the sweep).
    """

    roll: float = 1.0 / math.radians(2.0) ** 2
    roll_rate: float = 1.0 / math.radians(20.0) ** 2
    steer: float = 1.0 / math.radians(10.0) ** 2
    steer_rate: float = 1.0 / 1.5**2


def rolling_bike_matrices(params: VehicleParams, speed_m_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (A, B) of the linear rolling bike at forward speed ``speed_m_s`` (module docstring).

    z = [phi (rad), phidot (rad/s), delta (rad)], input deltadot (rad/s).
    """
    m, h, a, b, g = (
        params.mass_kg,
        params.com_height_m,
        params.com_to_rear_contact_m,
        params.wheelbase_m,
        params.gravity_m_s2,
    )
    J = params.ixx_kg_m2 + m * h * h
    c = math.cos(params.caster_rad)
    v = speed_m_s
    A = np.array([[0.0, 1.0, 0.0], [m * g * h / J, 0.0, -m * h * v * v * c / (b * J)], [0.0, 0.0, 0.0]])
    B = np.array([[0.0], [-m * h * a * v * c / (b * J)], [1.0]])
    return A, B


def expm(M: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a 20-term Taylor series (numpy only: the core
    package does not depend on scipy). For the small matrices here the truncation is < 1e-20."""
    norm = float(np.linalg.norm(M, 1))
    squarings = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0 else 0
    scaled = M / 2.0**squarings
    term = result = np.eye(M.shape[0])
    for k in range(1, 21):
        term = term @ scaled / k
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


def zoh(A: np.ndarray, B: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation (A_d, B_d) of (A, B) over ``dt_s``."""
    n, k = A.shape[0], B.shape[1]
    block = np.zeros((n + k, n + k))
    block[:n, :n], block[:n, n:] = A, B
    e = expm(block * dt_s)
    return e[:n, :n], e[:n, n:]


def turn_lean(params: VehicleParams, speed_m_s: float, yaw_rate_rad_s: float) -> tuple[float, float]:
    """(roll, steer) in rad of a steady rolling turn at ``speed_m_s`` and ``yaw_rate_rad_s`` (paper signs)."""
    v = max(speed_m_s, 1e-3)
    delta_f = math.atan(params.wheelbase_m * yaw_rate_rad_s / v)
    roll = math.atan(v * yaw_rate_rad_s / params.gravity_m_s2)
    # tan(delta_f) cos(phi) = tan(delta) cos(lambda) (the model's projected steer)
    steer = math.atan(math.tan(delta_f) * math.cos(roll) / math.cos(params.caster_rad))
    return roll, steer


class BalanceController:
    """Steer-rate command that keeps the rolling bike upright (or in a leaned turn).

    Args:
        params: the vehicle (the paper's Table I by default).
        dt_s: control period (s): the LQR is designed on this discretisation.
        weights: LQR weights.
        steer_rate_max_rad_s: the command is clipped to this (the servo's limit).

    Attributes:
        gains: (len(SPEED_GRID_M_S), 3) LQR gains K (deltadot = -K (z - z_ref)) per grid speed.
    """

    def __init__(
        self,
        params: VehicleParams | None = None,
        dt_s: float = 0.02,
        weights: BalanceWeights | None = None,
        steer_rate_max_rad_s: float = 6.0,
    ) -> None:
        self.params = params or VehicleParams()
        self.dt_s = dt_s
        self.weights = weights or BalanceWeights()
        self.steer_rate_max_rad_s = steer_rate_max_rad_s
        w = self.weights
        Q = np.diag([w.roll, w.roll_rate, w.steer])
        R = np.array([[w.steer_rate]])
        gains = []
        for v in SPEED_GRID_M_S:
            Ad, Bd = zoh(*rolling_bike_matrices(self.params, float(v)), dt_s)
            K, _ = lqr_gain(Ad, Bd, Q, R)
            gains.append(K.ravel())
        self.gains = np.array(gains)

    @property
    def min_speed_m_s(self) -> float:
        """The lowest speed the law is designed for (m/s)."""
        return float(SPEED_GRID_M_S[0])

    def gain(self, speed_m_s: float) -> np.ndarray:
        """K (3,) at ``speed_m_s``, linearly interpolated on the grid (clamped to its ends)."""
        grid = np.asarray(SPEED_GRID_M_S)
        return np.array([np.interp(speed_m_s, grid, self.gains[:, i]) for i in range(3)])

    def steer_rate(
        self,
        roll_rad: float,
        roll_rate_rad_s: float,
        steer_rad: float,
        speed_m_s: float,
        yaw_rate_ref_rad_s: float = 0.0,
    ) -> float:
        """The steer-rate command (rad/s) that balances the bike at ``speed_m_s`` riding a turn at
        ``yaw_rate_ref_rad_s`` (0: straight), clipped to +-``steer_rate_max_rad_s``."""
        roll_ref, steer_ref = turn_lean(self.params, speed_m_s, yaw_rate_ref_rad_s)
        return self.steer_rate_about(roll_rad, roll_rate_rad_s, steer_rad, speed_m_s, roll_ref, steer_ref)

    def steer_rate_about(
        self,
        roll_rad: float,
        roll_rate_rad_s: float,
        steer_rad: float,
        speed_m_s: float,
        roll_ref_rad: float,
        steer_ref_rad: float,
    ) -> float:
        """The steer-rate command (rad/s) toward ``z_ref = [roll_ref_rad, 0, steer_ref_rad]`` at
        ``speed_m_s`` (a reference the caller chooses, e.g. the exit's, blended from the drift's
        state), clipped to +-``steer_rate_max_rad_s``."""
        z = np.array([roll_rad - roll_ref_rad, roll_rate_rad_s, steer_rad - steer_ref_rad])
        cmd = -float(self.gain(speed_m_s) @ z)
        return float(np.clip(cmd, -self.steer_rate_max_rad_s, self.steer_rate_max_rad_s))
