"""``[controller] hold_speed_below_mu``: below that mu the drift MPC's yaw-rate target is scaled by
mu / hold_speed_below_mu (the drift's speed kept, v psidot ~ mu g; docs/ekf.md, "The friction
envelope"), the integrator chasing the scaled target; above it the targets are as written."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sttw_stack.app.config import ConfigError, ControllerTable
from sttw_stack.control import ReferenceGenerator, steady
from sttw_stack.control.loop_controller import SHIFT_GRID, MPCController
from sttw_stack.core.msgs import StateEstimate
from sttw_stack.equilibrium import ndesa

STEER = math.radians(-15.0)


def _controller(mpc, params, floor: float | None) -> MPCController:
    refs = ReferenceGenerator(steady(STEER, 1.5), mpc.config.horizon, mpc.config.dt_s, params)
    return MPCController(mpc, refs, mu=0.3, hold_speed_below_mu=floor)


def test_below_the_floor_the_yaw_target_follows_mu_and_above_it_is_as_written(mpc, params):
    ctl = _controller(mpc, params, 0.3)
    assert ctl.reference_at(0).x_target[3] == pytest.approx(1.5)  # the prior: as written
    ctl.set_mu(0.15)
    ref = ctl.reference_at(0)
    # the yaw target halved, the speed kept: the equilibrium there (front wheel -18 rad/s, roll
    # ~11 deg), where the written target's at 0.15 is a 0.7 m/s drift (front wheel -6.9 rad/s)
    assert ref.x_target[3] == pytest.approx(0.75, abs=SHIFT_GRID)
    np.testing.assert_allclose(ref.x_target, ndesa(STEER, 0.75, params, mu=0.15).state, atol=1e-6)
    assert abs(ref.x_target[4]) > 2 * abs(ndesa(STEER, 1.5, params, mu=0.15).state[4])
    ctl.set_mu(0.4)  # above the floor: as written
    assert ctl.reference_at(0).x_target[3] == pytest.approx(1.5)
    # off (the default): as written at any mu
    off = _controller(mpc, params, None)
    off.set_mu(0.15)
    assert off.reference_at(0).x_target[3] == pytest.approx(1.5)


def test_the_target_integrator_chases_the_scaled_target(mpc, params):
    # A drift at exactly the scaled target leaves the yaw integrator still (it would wind towards
    # the written 1.5 rad/s otherwise).
    ctl = _controller(mpc, params, 0.3)
    ctl.set_mu(0.15)
    eq = ndesa(STEER, 0.75, params, mu=0.15)
    x = eq.state
    for k in range(3):
        t_ns = k * 20_000_000
        estimate = StateEstimate(t_ns, float(x[0]), float(x[1]), float(x[2]), float(x[3]), float(x[4]))
        ctl.step(estimate, t_ns)
    assert abs(ctl.target_shift[1]) < 1e-6, ctl.target_shift


def test_a_bad_floor_is_refused_with_the_key_named():
    with pytest.raises(ConfigError, match="hold_speed_below_mu: expected a friction coefficient"):
        ControllerTable(hold_speed_below_mu=0.0)
