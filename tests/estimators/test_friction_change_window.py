"""The friction change detection's longer windows (``friction_change_max_window_s``: the score over
every window ending now, a GLR over the step's onset) and its hold of mu after a jump
(``friction_change_hold_s``), on the score's own arithmetic: a sequence of rate innovations whose
mu direction (dmu, v) is set sample by sample, as the filter's updates hand them over."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from estimators.ekf.friction_change import FrictionChangeDetector, FrictionChangeOptions
from estimators.ekf.process_model import MU, N_STATES
from sttw_stack.core.errors import UserError

STEP_NS = 2_000_000  # the gyro's 500 Hz
P_MU = 0.0055**2  # mu's variance in a steady drift (docs/ekf.md, "Friction changes")
V = 0.05 * P_MU  # each sample's share of it


class _Filter:
    """What :meth:`FrictionChangeDetector.changed` reads of the filter: the prior x, P and the last
    update's posterior (z, P), for a sample whose mu update is ``dmu`` with variance ``V``."""

    def __init__(self) -> None:
        self.x = np.zeros(N_STATES)
        self.x[MU] = 0.30
        self.P = np.eye(N_STATES) * 1e-4
        self.P[MU, MU] = P_MU

    def sample(self, dmu: float) -> None:
        z, P = self.x.copy(), self.P.copy()
        z[MU] += dmu
        P[MU, MU] -= V
        self.posterior = SimpleNamespace(z=z, P=P)


def _feed(options: FrictionChangeOptions, z_after: float, onset_s: float = 0.5, end_s: float = 0.7):
    """Samples of per-sample score z = dmu / sqrt(v): 0 until ``onset_s``, ``z_after`` from then on;
    the gyro's NIS 0.05 (quiet) before the onset, 2.0 (a transient) after it. Returns the detector."""
    detector, ekf = FrictionChangeDetector(options), _Filter()
    for k in range(int(end_s * 1e9 / STEP_NS)):
        t_ns = k * STEP_NS
        after = t_ns >= onset_s * 1e9
        detector.note_nis(t_ns, 2.0 if after else 0.05)
        ekf.sample(z_after * math.sqrt(V) if after else 0.0)
        detector.changed(ekf, t_ns)
    return detector


def test_a_step_a_20_ms_window_scores_below_the_threshold_is_found_by_the_longer_windows():
    # z -1.4 a sample: T = -1.4 sqrt(10) = -4.4 over 20 ms (10 samples), below 5 however long it
    # lasts; the windows up to 60 ms reach -5 at the 13th sample (26 ms after the onset), and the
    # quiet test looks before the onset the window found, not into the transient after it.
    fixed = _feed(FrictionChangeOptions(friction_change_sigma=5.0), -1.4)
    assert fixed.changes == []
    longer = _feed(FrictionChangeOptions(friction_change_sigma=5.0, friction_change_max_window_s=0.06), -1.4)
    assert len(longer.changes) == 1, longer.changes
    change = longer.changes[0]
    assert 0.5 + 0.02 <= change.t_ns / 1e9 <= 0.5 + 0.03 and change.score <= -5.0
    # the window's estimate of the change: P_mu sum(dmu) / sum(v) = P_mu z / sqrt(V) per sample's mean
    assert change.mu_after - change.mu_before == pytest.approx(P_MU * -1.4 / math.sqrt(V), rel=1e-9)


def test_with_no_longer_window_the_score_is_the_20_ms_windows_alone():
    # A step strong enough for 20 ms (z -2: T -6.3) is found 20 ms after its onset either way, with
    # the same score and jump (the longest window defaults to the window: the score as it was).
    a = _feed(FrictionChangeOptions(friction_change_sigma=5.0), -2.0).changes
    b = _feed(
        FrictionChangeOptions(friction_change_sigma=5.0, friction_change_max_window_s=0.02), -2.0
    ).changes
    assert len(a) == len(b) == 1 and a[0] == b[0]


def test_mu_is_held_for_hold_s_after_a_detection():
    options = FrictionChangeOptions(friction_change_sigma=5.0, friction_change_hold_s=0.5)
    detector = _feed(options, -2.0, end_s=0.6)
    t = detector.changes[0].t_ns
    assert detector.holds(t) and detector.holds(t + int(0.49e9)) and not detector.holds(t + int(0.5e9))
    assert not FrictionChangeDetector(FrictionChangeOptions(friction_change_sigma=5.0)).holds(0)


@pytest.mark.parametrize("longest", [0.01, 1.5])
def test_a_longest_window_outside_the_window_and_1_s_is_refused_with_the_key_named(longest):
    with pytest.raises(
        UserError, match="friction_change_max_window_s: expected from friction_change_window_s"
    ):
        FrictionChangeOptions(friction_change_sigma=5.0, friction_change_max_window_s=longest)
