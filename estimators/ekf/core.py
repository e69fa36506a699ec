"""The filter core: the EKF on the drift model (:class:`DriftEKF`) and each source's health record.

:class:`DriftEKF` is filterpy's :class:`~filterpy.kalman.ExtendedKalmanFilter` with its (linear)
predict replaced by the project's drift model (:class:`~estimators.ekf.process_model.ProcessModel`)
and a lean Joseph-form update in one compiled call
(:class:`~estimators.ekf.process_model.UpdateModel`). The gated update over the sources, the
times and the friction detection are :class:`~estimators.ekf.filter.EkfEstimator`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from estimators.ekf.process_model import (
    MU,
    MU_BOUNDS,
    N_STATES,
    STATE_SIZE,
    ProcessModel,
    SourceUpdate,
    UpdateModel,
)


@dataclass
class SensorHealth:
    """One sensor's record in :attr:`EkfEstimator.health` (counts since the last reset).

    Attributes:
        accepted: samples fused.
        rejected: samples refused by the innovation gate (the state was left unchanged).
        invalid: samples refused before the gate (non-finite, or out of the sensor's range).
        recovered: samples fused after a rejection streak of ``gate_recovery_s`` (covariance inflated).
        late: samples older than the filter's time, fused at the filter's time.
        skipped: samples more than ``max_backlog_s`` older than their frame, not fused (a loop
            that fell behind catches up on the newest data).
        last_nis: the NIS of the last sample that reached the gate (NaN before any).
        nis_sum, nis_count: for the mean NIS of accepted samples (about the measurement's
            dimension when the filter is tuned; see docs/ekf.md).
        last_accepted_ns: the sample time of the last fused sample (None before any).
    """

    accepted: int = 0
    rejected: int = 0
    invalid: int = 0
    recovered: int = 0
    late: int = 0
    skipped: int = 0
    last_nis: float = math.nan
    nis_sum: float = 0.0
    nis_count: int = 0
    last_accepted_ns: int | None = None
    rejected_since_ns: int | None = field(default=None, repr=False)

    @property
    def mean_nis(self) -> float:
        """Mean NIS of the fused samples (NaN before any)."""
        return self.nis_sum / self.nis_count if self.nis_count else math.nan


class DriftEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the predict step of the drift model (filterpy's own is linear) and
    a lean update on a linearisation the caller already has.

    filterpy's ``update`` recomputes S (already formed for the gate), inverts it with scipy
    and copies z, x and P into its bookkeeping attributes: ~50 us a sample, measured, a third
    of the filter's cost. :meth:`innovate` does the same Joseph-form update in one compiled
    call (:class:`~estimators.ekf.process_model.UpdateModel`: S, the NIS for the gate, K, the
    posterior), :meth:`fuse` takes its posterior when the gate accepts.
    """

    def __init__(self, model: ProcessModel, Q: np.ndarray, updates: dict[int, UpdateModel]) -> None:
        # The state lives in one flat array, z then P column-major (STATE_SIZE), the layout each
        # compiled predict and update starts its input and output with: a predict or a fused
        # update moves it in one copy each way. x and P are views of it (assigning copies in).
        self._state = np.zeros(STATE_SIZE)
        self._x = self._state[:N_STATES]
        self._P = self._state[N_STATES:].reshape((N_STATES, N_STATES), order="F")
        super().__init__(dim_x=N_STATES, dim_z=1)
        self.model = model
        self.Q = Q
        self.x = np.zeros(N_STATES)
        self._updates = updates
        self._last: UpdateModel | SourceUpdate | None = None
        #: mu held by the caller whatever the tyre does (its gain row zero): the friction change
        #: detection's hold after a jump (:attr:`FrictionChangeOptions.friction_change_hold_s`)
        self.mu_held = False

    @property
    def x(self) -> np.ndarray:
        """The state estimate (N,): a view of the filter's state (assigning copies the values in)."""
        return self._x

    @x.setter
    def x(self, value: np.ndarray) -> None:
        self._x[:] = np.asarray(value, dtype=float).reshape(N_STATES)

    @property
    def P(self) -> np.ndarray:
        """The state covariance (N x N): a view of the filter's state (assigning copies the values in)."""
        return self._P

    @P.setter
    def P(self, value: np.ndarray) -> None:
        self._P[...] = value

    @property
    def state(self) -> np.ndarray:
        """x, then P column-major, as one flat (N + N^2,) view (finite checks in one pass)."""
        return self._state

    def predict(self, u: Any = None, steps: int = 1, since_command_s: float | None = None) -> None:
        """``steps`` steps of h with ``u = (steer_rate_rad_s, rear_cmd_rad_s or None)``: x = f(x, u),
        P = F P F' + Q (the rates' Q after ``since_command_s`` from the last new command:
        ProcessModel.predict), in place."""
        steer_rate, rear_cmd = u
        self.model.predict_state(self._state, steer_rate, rear_cmd, steps, since_command_s)

    def innovate(self, y: np.ndarray, H: np.ndarray, R: np.ndarray) -> float:
        """The NIS y' S^-1 y of innovation ``y`` (S = H P H' + R); the posterior x + K y,
        (I - K H) P (I - K H)' + K R K' (Joseph form, K = P H' S^-1, symmetrised) is kept for
        :meth:`fuse`. While the rear tyre does not slide, mu's row of K is zero (mu held: the
        Joseph form stays exact for any gain)."""
        self._last = self._updates[len(y)]
        return self._last(self._x, self._P, y, H, R, hold=self._hold())

    def innovate_source(self, update: SourceUpdate, value: np.ndarray, R: np.ndarray) -> float:
        """:meth:`innovate` through a source's whole compiled update (its h, H and state-dependent R
        in the same call: :class:`~estimators.ekf.process_model.SourceUpdate`) on measurement
        ``value`` with base noise ``R``; the innovation is ``update.y``."""
        self._last = update
        return update(self._x, self._P, value, R, hold=self._hold())

    def _hold(self) -> int | None:
        """The state whose gain row is zero in an update: mu while the rear tyre does not slide or
        :attr:`mu_held`, else none."""
        return MU if self.mu_held or not self.model.sliding else None

    @property
    def posterior(self) -> UpdateModel | SourceUpdate:
        """The last :meth:`innovate`'s update: its posterior ``z`` and ``P`` (not yet taken)."""
        return self._last

    def fuse(self) -> None:
        """Take the posterior of the last :meth:`innovate` (mu clipped to MU_BOUNDS)."""
        state = self._state
        state[:] = self._last.state
        state[MU] = min(max(state[MU], MU_BOUNDS[0]), MU_BOUNDS[1])
