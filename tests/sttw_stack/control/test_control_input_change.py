"""The MPC's penalty on the applied input's change (``MPCConfig.s_diag``, issues 10 and 12).

Without it the drift MPC's gain at the loop's Nyquist frequency was held in check only by the
steer servo's lag: through frames (the driver's velocity feed-forward removes that lag) and
directly with a 4x stiffer servo, a steady drift at mu 0.2 alternated period by period (steer
-10 to +9 deg, rear wheel commands -35 to +11 rad/s) and fell on the stiffer servo (docs/mpc.md,
"The Nyquist alternation").
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim_bridge.experiments.scenarios import scenario_config
from sttw_stack.app.run import run
from sttw_stack.control import DriftMPC
from sttw_stack.control.mpc.controller import MPCConfig, MPCConfigError
from sttw_stack.telemetry import Topics

DT_NS = 20_000_000


def _pair(rti_mpc, params, s_diag):
    """A fresh MPC on the session's compiled problem with ``s_diag`` (a runtime parameter: no rebuild)."""
    mpc = DriftMPC(params, dataclasses.replace(rti_mpc.config, s_diag=s_diag))
    assert mpc.solver is rti_mpc.solver
    return mpc


def test_the_first_input_is_held_near_the_command_sent_the_period_before(rti_mpc, params, steady_generator):
    reference = steady_generator.reference(0.0)
    x_a = reference.x_target + np.array([0.05, -0.03, 0.2, 0.1, 0.5])
    x_b = reference.x_target + np.array([-0.05, 0.03, -0.2, -0.1, -0.5])
    plain, damped = _pair(rti_mpc, params, (0.0, 0.0)), _pair(rti_mpc, params, (50.0, 20.0))
    # no previous command on the first step: the term is off, both solve the same problem
    u_plain, u_damped = (m.step(x_a, reference, t_ns=0).u for m in (plain, damped))
    np.testing.assert_allclose(u_damped, u_plain, rtol=1e-9, atol=1e-9)
    # the next period: the damped first input stays nearer to what was sent
    next_plain = plain.step(x_b, reference, t_ns=DT_NS).u
    next_damped = damped.step(x_b, reference, t_ns=DT_NS).u
    assert np.all(np.abs(next_damped - u_damped) < 0.5 * np.abs(next_plain - u_plain)), (
        next_plain,
        next_damped,
    )


def test_a_command_older_than_the_last_period_is_not_weighed(rti_mpc, params, steady_generator):
    reference = steady_generator.reference(0.0)
    x_a = reference.x_target + np.array([0.05, -0.03, 0.2, 0.1, 0.5])
    x_b = reference.x_target + np.array([-0.05, 0.03, -0.2, -0.1, -0.5])
    plain, damped = _pair(rti_mpc, params, (0.0, 0.0)), _pair(rti_mpc, params, (50.0, 20.0))
    for m in (plain, damped):
        m.step(x_a, reference, t_ns=0)
    # three periods later (a hold, or another controller, sent the commands in between)
    late_plain = plain.step(x_b, reference, t_ns=3 * DT_NS).u
    late_damped = damped.step(x_b, reference, t_ns=3 * DT_NS).u
    np.testing.assert_allclose(late_damped, late_plain, rtol=1e-9, atol=1e-9)
    # and a reset forgets it
    damped.reset()
    np.testing.assert_allclose(
        damped.step(x_a, reference, t_ns=4 * DT_NS).u,
        _pair(rti_mpc, params, (0.0, 0.0)).step(x_a, reference, t_ns=4 * DT_NS).u,
        rtol=1e-9,
        atol=1e-9,
    )


def test_a_negative_input_change_weight_is_refused():
    with pytest.raises(MPCConfigError, match="s_diag"):
        MPCConfig(s_diag=(-0.1, 0.2))
    with pytest.raises(MPCConfigError, match="s_diag"):
        MPCConfig(s_diag=(0.1,))


def nyquist_amplitude(values: np.ndarray) -> float:
    """The amplitude of the period-2 component of ``values`` (|mean of (-1)^k x_k|; a pure
    alternation between m - a and m + a gives a)."""
    v = np.asarray(values, dtype=float)
    return float(abs(np.mean(v * (-1.0) ** np.arange(v.size))))


def _steady_drift_at(mu: float, io: str, actuators: dict | None = None):
    config = scenario_config("steady-drift", duration_s=3.0, io=io, estimator="truth")
    config = config.replace(
        io=dataclasses.replace(config.io, options={**config.io.options, "mu": mu}), actuators=actuators or {}
    )
    return run(config.with_overrides(controller__mu=mu), confirm_arm=lambda: True)


@pytest.mark.slow
@pytest.mark.parametrize(
    "io, actuators",
    [("frames", None), ("sim", {"steer_kp_nm_rad": 240.0, "steer_kv_nms_rad": 2.0})],
    ids=["frames", "direct-stiff-steer-servo"],
)
def test_a_steady_drift_at_mu_0_2_holds_without_a_nyquist_alternation(io, actuators):
    # Measured with s_diag = 0 (seed 0, truth as the state, the right mu, 3 s): frames survives
    # alternating (steer Nyquist amplitude ~4 deg, rear commands -35..+11 rad/s), the stiffer
    # servo directly falls at 1.9 s. With the term: 0.97 / 1.00 deg steer std in the last second,
    # rear commands within 0.5 rad/s, yaw 1.490 rad/s on both.
    outcome = _steady_drift_at(0.2, io, actuators)
    s = outcome.summary
    assert s["survived"], s["stop_reason"]
    last = outcome.sink.messages(Topics.ESTIMATE)[-50:]  # the last second
    commands = outcome.sink.messages(Topics.COMMAND)[-50:]
    assert nyquist_amplitude([math.degrees(m.steer_rad) for m in last]) < 0.5
    assert nyquist_amplitude([c.rear_wheel_rad_s for c in commands]) < 0.5
    assert np.mean([m.yaw_rate_rad_s for m in last]) == pytest.approx(1.5, rel=0.05)
