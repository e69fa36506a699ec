"""The full-run supervisor's drift-lost failsafe on recorded drifts: a tile swing passes, spin-ups do not.

``data/drift_lost_traces.npz`` holds the estimates of three drift phases recorded with the failsafe
off (``FullRunConfig(drift_lost_yaw_fraction=100)``; docs/full_run.md, "The drift-lost band"):
``tile_swing``: the paper's tiles (0.25-0.35), -10 deg / 1.2 rad/s, seed 3, direct plant, truth: a
+70 % yaw-rate swing the MPC recovered from, its 10 s drift held; ``step_direct`` / ``step_frames``:
``full-run-friction-step`` (mu 0.2 west of X = 1.6 m, -15 deg / 1.5 rad/s, seed 0) directly with the
truth and through frames with the EKF, each until the bike fell. Times are from the drift's start.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from sttw_stack.control import ReferenceGenerator, steady
from sttw_stack.control.full_run.supervisor import FullRunConfig, FullRunController
from sttw_stack.control.loop_controller import MPCController
from sttw_stack.core.msgs import StateEstimate

TRACES = np.load(Path(__file__).parent / "data" / "drift_lost_traces.npz")
DT_S = 0.02


def _supervisor(
    mpc, params, steer_deg: float, yaw: float, config: FullRunConfig | None = None
) -> FullRunController:
    refs = ReferenceGenerator(
        steady(math.radians(steer_deg), yaw), mpc.config.horizon, mpc.config.dt_s, params
    )
    sup = FullRunController(MPCController(mpc, refs), params, DT_S, config)
    sup._go("drift", 0, "test: the drift phase starts here")
    return sup


def _first_lost(
    sup: FullRunController, t_ns: np.ndarray, x: np.ndarray, mirror: bool = False
) -> tuple[float | None, str]:
    """Feed the recorded estimates to the failsafe in order: (time of the first 'lost' in s, its text)."""
    for t, state in zip(t_ns, x):
        state = np.array(state)
        if mirror:  # the same drift turning left: steer, roll, roll rate, yaw rate change sign
            state[:4] = -state[:4]
        why = sup._drift_lost(StateEstimate.from_x(int(t), state))
        if why is not None:
            return t / 1e9, why
    return None, ""


@pytest.mark.parametrize("mirror", [False, True], ids=["right", "left"])
def test_a_tile_swing_to_plus_70_percent_that_the_mpc_recovers_is_not_a_lost_drift(mpc, params, mirror):
    t, x = TRACES["tile_swing_t_ns"], TRACES["tile_swing_x"]
    excess = (x[:, 3] - 1.2) / 1.2
    # the swing the plain 60 % band ended this drift on (+5.38 s), as measured
    assert excess.max() > 0.68 and t[np.argmax(excess > 0.6)] / 1e9 == pytest.approx(5.38, abs=0.021)
    sign = -1.0 if mirror else 1.0
    sup = _supervisor(mpc, params, -10.0 * sign, 1.2 * sign)
    assert _first_lost(sup, t, x, mirror) == (None, "")


@pytest.mark.parametrize("mirror", [False, True], ids=["right", "left"])
@pytest.mark.parametrize("trace, at_s", [("step_direct", 0.96), ("step_frames", 1.22)])
def test_the_spin_up_on_mu_0_2_is_a_lost_drift_as_soon_as_it_is_60_percent_over(
    mpc, params, trace, at_s, mirror
):
    # The spin-up is caught at the first sample more than 60 % over the target (the plain band's
    # time, from which both exits were measured clean): rising, counter-steered beyond the drift's.
    t, x = TRACES[f"{trace}_t_ns"], TRACES[f"{trace}_x"]
    assert t[np.argmax((x[:, 3] - 1.5) / 1.5 > 0.6)] / 1e9 == pytest.approx(at_s, abs=1e-9)
    sign = -1.0 if mirror else 1.0
    sup = _supervisor(mpc, params, -15.0 * sign, 1.5 * sign)
    when, why = _first_lost(sup, t, x, mirror)
    assert when == pytest.approx(at_s, abs=1e-9)
    assert "above it and rising" in why and "counter-steered" in why


def test_a_yaw_collapse_and_a_yaw_rate_twice_the_target_are_lost_whatever_the_steer(mpc, params):
    sup = _supervisor(mpc, params, -15.0, 1.5)
    steer_in = math.radians(-5.0)  # less counter-steer than the drift's -15 deg: the swing's condition fails
    held = StateEstimate.from_x(0, [steer_in, 0.35, 0.0, 1.5 * 1.55, -18.0])
    assert sup._drift_lost(held) is None  # +55 %: inside the band
    over = sup._drift_lost(StateEstimate.from_x(0, [steer_in, 0.35, 0.0, 1.5 * 2.05, -18.0]))
    assert over is not None and "more than 100% off" in over
    sup = _supervisor(mpc, params, -15.0, 1.5)
    under = sup._drift_lost(StateEstimate.from_x(0, [math.radians(-15.0), 0.2, 0.0, 1.5 * 0.35, -18.0]))
    assert under is not None and "below it" in under


def test_a_falling_yaw_rate_over_the_band_is_not_lost_until_it_rises_again(mpc, params):
    # Counter-steered beyond the drift's and 70 % over, but coming down: the controller is winning.
    sup = _supervisor(mpc, params, -15.0, 1.5, dataclasses.replace(FullRunConfig(), drift_lost_trend_s=0.04))
    steer = math.radians(-20.0)
    for k, excess in enumerate((0.80, 0.75, 0.70, 0.68, 0.66)):
        assert (
            sup._drift_lost(
                StateEstimate.from_x(k * 20_000_000, [steer, 0.35, 0.0, 1.5 * (1 + excess), -18.0])
            )
            is None
        )
    why = sup._drift_lost(StateEstimate.from_x(5 * 20_000_000, [steer, 0.35, 0.0, 1.5 * 1.72, -18.0]))
    assert why is not None and "rising (+68% 0.04 s before)" in why


@pytest.mark.parametrize(
    "name", ["drift_lost_yaw_fraction", "drift_lost_trend_s", "drift_lost_hard_fraction"]
)
@pytest.mark.parametrize("value", [float("nan"), math.inf, -0.1, 0.0, True, "0.1"])
def test_the_drift_lost_settings_are_checked_when_the_config_is_made(name, value):
    # Read first inside the drift phase: a NaN trend window raised there (int(round(nan))), a zero or
    # negative band would end every drift at once. One line naming the setting, before any run.
    from sttw_stack.core.errors import UserError

    with pytest.raises(UserError) as err:
        FullRunConfig(**{name: value})
    assert str(err.value) == f"FullRunConfig {name}: expected a positive finite number, got {value!r}"
    assert (
        FullRunConfig(drift_lost_yaw_fraction=100).drift_lost_yaw_fraction == 100
    )  # the band off, as measured
