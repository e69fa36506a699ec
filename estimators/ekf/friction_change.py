"""Friction change detection: a step of the rear tyre's mu, from the rates' innovations (off by default).

Not a measurement source: it watches the updates of the sources that score it (the gyro and the
gyro + ATTITUDE pair: a mu error shows at once as a yaw and roll acceleration the model does not
have; the accelerometer's mu direction is ~0, the encoders' is the servo models' error) and moves
mu when their window asks for it (docs/ekf.md, "Friction changes").
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

from estimators.ekf.process_model import MU, MU_BOUNDS
from sttw_stack.core.config import check_positive
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import FRICTION_CHANGE_DETAIL


@dataclass(frozen=True)
class FrictionChangeOptions:
    """The detection's ``[estimator]`` keys (docs/ekf.md, "Friction changes"; off by default).

    Attributes:
        friction_change_sigma: the threshold on the friction score T, in T's standard deviations
            (0: no detection). T = sum(dmu) / sqrt(sum(v)) over the gyro's and the gyro + ATTITUDE
            pair's samples of the last ``friction_change_window_s`` while the rear tyre slides:
            dmu the mu update each sample's innovation asks for (gated or not), v its variance
            if mu were right. Beyond the threshold mu jumps by the window's own estimate of the
            change, P_mu sum(dmu) / sum(v), and its variance grows by that estimate's,
            P_mu^2 / sum(v); the detection goes into the health record.
        friction_change_window_s: the score's window (s, at most 1).
        friction_change_max_window_s: the longest window (s, at most 1; omitted: the window
            alone). Longer, T is the largest over every window from ``friction_change_window_s`` to
            this one that ends now: a generalised likelihood ratio over the step's onset, whose
            score grows as the step's samples add up (sqrt(n)) where a fixed window's stays near
            its 20 ms value (measured at the 0.30 -> 0.20 step 5 s into the drift: T -4.87 at 20 ms,
            then -3.9 to -4.2 for 0.1 s while the quiet span before it filled with the transient:
            never detected with the fixed window).
        friction_change_holdoff_s: after a detection the score restarts only this long after it
            (s): the transient a step sets off, and the controller's answer to the new mu, are
            model errors of their own, not friction changes (scored, they swung mu 0.05-0.40).
        friction_change_max_std: a window whose estimate of the change is less certain than this
            (its std, P_mu / sqrt(sum(v))) does not count: the rear tyre's force then says little
            about mu (measured while a drift was lost: a jump to the 1.5 bound with std 1.45; a
            steady drift's window: 0.02).
        friction_change_quiet_nis, friction_change_quiet_s: a change counts only if the gyro's mean
            NIS over the ``quiet_s`` before the window is at most ``quiet_nis`` (0: no such test):
            a step from a steady drift (NIS 0.05 there), not the model error of a transient (1.8-37
            after the 0.30 -> 0.20 step, where it set off false detections: mu 0.22 -> 0.39).
        friction_change_hold_s: after a detection mu is held at the jump's value this long (its
            gain row zero, s; 0: not held): the transient the step sets off is a model error the
            filter would otherwise read as mu (measured after the 0.30 -> 0.15 step: the jump to
            0.149, then 0.25 within 0.1 s as the MPC braked the rear wheel, and a fall).
    """

    friction_change_sigma: float = 0.0
    friction_change_window_s: float = 0.02
    friction_change_max_window_s: float | None = None
    friction_change_holdoff_s: float = 0.5
    friction_change_max_std: float = 0.05
    friction_change_quiet_nis: float = 0.5
    friction_change_quiet_s: float = 0.1
    friction_change_hold_s: float = 0.0

    def __post_init__(self) -> None:
        self.check()

    def check(self) -> None:
        """UserError naming the first key out of range."""
        check_positive(
            self,
            FrictionChangeOptions,
            {
                "friction_change_sigma": "0 (no friction change detection) or a positive threshold",
                "friction_change_quiet_nis": "0 (no quiet test) or a positive mean NIS",
                "friction_change_hold_s": "0 (mu not held after a jump) or a positive time",
            },
        )
        if self.friction_change_window_s > 1.0:
            raise UserError(
                f"friction_change_window_s: expected at most 1 s, got {self.friction_change_window_s!r}"
            )
        longest = self.friction_change_max_window_s
        if longest is not None and not self.friction_change_window_s <= longest <= 1.0:
            raise UserError(
                f"friction_change_max_window_s: expected from friction_change_window_s "
                f"({self.friction_change_window_s:g} s) to 1 s, got {longest!r}"
            )

    @property
    def longest_window_s(self) -> float:
        """The longest window scored (s): ``friction_change_max_window_s``, else the window."""
        longest = self.friction_change_max_window_s
        return self.friction_change_window_s if longest is None else longest


@dataclass(frozen=True)
class FrictionChange:
    """A friction change the EKF detected (:attr:`EkfEstimator.friction_changes`).

    Attributes:
        t_ns: the sample time of the detection (I/O clock, ns).
        mu_before, std_before: mu's estimate and standard deviation just before it.
        mu_after, std_after: after the jump (the window's estimate of the change, its variance added).
        score: the friction score T at the detection (negative: the data ask for a lower mu).
    """

    t_ns: int
    mu_before: float
    std_before: float
    mu_after: float
    std_after: float
    score: float

    def as_dict(self) -> dict:
        """For summaries: the time in s (I/O clock)."""
        return {
            "t_s": self.t_ns / 1e9,
            "mu_before": self.mu_before,
            "std_before": self.std_before,
            "mu_after": self.mu_after,
            "std_after": self.std_after,
            "score": self.score,
        }

    def describe(self) -> str:
        """One line for a person (the health record's detail)."""
        return (
            f"{FRICTION_CHANGE_DETAIL} at {self.t_ns / 1e9:.3f} s: "
            f"mu {self.mu_before:.3f} -> {self.mu_after:.3f} "
            f"(std {self.std_before:.3f} -> {self.std_after:.3f}, score {self.score:+.1f})"
        )


class FrictionChangeDetector:
    """The score over the scoring sources' innovations (module docstring); :meth:`reset` with the filter."""

    def __init__(self, options: FrictionChangeOptions) -> None:
        self.options = options
        self.reset()

    def reset(self) -> None:
        #: the friction changes detected since the last reset, oldest first
        self.changes: list[FrictionChange] = []
        self._window: deque[tuple[int, float, float]] = deque()  # (t_ns, dmu, v) of the score's samples
        self._quiet_nis: deque[tuple[int, float]] = deque()  # (t_ns, NIS) of the gyro's, for the quiet test

    def holds(self, t_ns: int) -> bool:
        """mu is held at ``t_ns``: within ``friction_change_hold_s`` after the last detection."""
        changes = self.changes
        return bool(changes) and t_ns - changes[-1].t_ns < self.options.friction_change_hold_s * 1e9

    @property
    def on(self) -> bool:
        """Detection asked for (``friction_change_sigma`` > 0)."""
        return bool(self.options.friction_change_sigma)

    def note_nis(self, t_ns: int, nis: float) -> None:
        """Keep the quiet source's (the gyro's) NIS over the score's window and the quiet span before it."""
        o, kept = self.options, self._quiet_nis
        kept.append((t_ns, nis))
        oldest = t_ns - int((o.longest_window_s + o.friction_change_quiet_s) * 1e9)
        while kept[0][0] <= oldest:
            kept.popleft()

    def changed(self, ekf: Any, t_ns: int) -> FrictionChange | None:
        """Score the last innovation's mu direction; on a detected change move mu and its variance
        in ``ekf`` (the filter core's EKF) and return the change.

        The last innovation (gated or not) asks mu to move by dmu = (K y)_mu; if mu were right,
        dmu would be zero-mean with variance v = (K S K')_mu,mu = P_mu - P+_mu, and the sum over
        independent innovations has variance sum(v). So T = sum(dmu) / sqrt(sum(v)) over
        ``friction_change_window_s`` is ~N(0, 1) (narrower: the filter is conservative on the
        rates); a mu step biases every sample the same way (docs/ekf.md, "Friction changes").
        While the tyre does not slide mu's gain row is zero (v = 0): nothing is scored.
        """
        o = self.options
        if not o.friction_change_sigma:
            return None
        post = ekf.posterior
        v = float(ekf.P[MU, MU] - post.P[MU, MU])
        if not v > 0.0:
            return None
        changes = self.changes
        if changes and t_ns - changes[-1].t_ns < o.friction_change_holdoff_s * 1e9:
            return None
        window = self._window
        window.append((t_ns, float(post.z[MU] - ekf.x[MU]), v))
        start = t_ns - int(o.friction_change_window_s * 1e9)
        while window[0][0] <= t_ns - int(o.longest_window_s * 1e9):
            window.popleft()
        sum_dmu, sum_v, start = self._best_window(start)
        score = sum_dmu / math.sqrt(sum_v)
        var = float(ekf.P[MU, MU])
        if abs(score) < o.friction_change_sigma or var / math.sqrt(sum_v) > o.friction_change_max_std:
            return None
        # quiet before the window: a step from a steady drift, not a transient's model error (the
        # rates' NIS: 0.05 in a steady drift, 1.8-37 in the transient after a step)
        before = [n for t, n in self._quiet_nis if t <= start]
        if o.friction_change_quiet_nis and (
            not before or sum(before) / len(before) > o.friction_change_quiet_nis
        ):
            return None
        # The window's own estimate of the change: each sample's dmu has mean (v / P_mu) e for a mu
        # error e (the regression of the state's error on mu's, P[:, mu] / P_mu), so the least-squares
        # e is P_mu sum(dmu) / sum(v), with variance P_mu^2 / sum(v) (T is their ratio). Measured on
        # the 0.30 -> 0.20 step: -0.106 at 20 ms, mu 0.303 -> 0.197, std 0.022 (docs/ekf.md).
        mu = float(ekf.x[MU])
        ekf.x[MU] = min(max(mu + var * sum_dmu / sum_v, MU_BOUNDS[0]), MU_BOUNDS[1])
        ekf.P[MU, MU] += var**2 / sum_v  # a larger diagonal: P stays positive definite
        window.clear()
        change = FrictionChange(t_ns, mu, math.sqrt(var), float(ekf.x[MU]), math.sqrt(ekf.P[MU, MU]), score)
        changes.append(change)
        return change

    def _best_window(self, start: int) -> tuple[float, float, int]:
        """(sum(dmu), sum(v), the time before its first sample) of the scored window with the largest
        abs(T): the samples after ``start`` (the shortest window), or with a longer
        ``friction_change_max_window_s`` any window ending now that holds them (the onset's GLR)."""
        window = self._window
        shortest = [w for w in window if w[0] > start]
        sum_dmu, sum_v = sum(w[1] for w in shortest), sum(w[2] for w in shortest)
        if len(shortest) == len(window):
            return sum_dmu, sum_v, start
        best = (abs(sum_dmu) / math.sqrt(sum_v), sum_dmu, sum_v, start)
        older = len(window) - len(shortest)
        for i in range(older - 1, -1, -1):  # the onset one sample earlier each time
            t, dmu, v = window[i]
            sum_dmu += dmu
            sum_v += v
            score = abs(sum_dmu) / math.sqrt(sum_v)
            if score > best[0]:
                best = (score, sum_dmu, sum_v, window[i - 1][0] if i else t - 1)
        return best[1], best[2], best[3]
