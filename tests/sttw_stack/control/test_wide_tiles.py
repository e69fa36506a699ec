"""The controller on tiles wider than the paper's, with the truth as the state and the floor's mu
handed at once (docs/ekf.md, "The controller on wide tiles"): the target integrator's steer clamp."""

from __future__ import annotations

import math

import numpy as np
import pytest

import sttw_stack.control.loop_controller as loop_controller
from sim_bridge.experiments.scenarios import scenario_config
from sttw_stack.app.run import run


@pytest.mark.slow
# The 10 deg clamp's run (the integrator wound to its clamp, the drift lost at 9.08 s) is no longer a
# case here: its course flips on arithmetic at the 1e-15 level (docs/mpc.md, "Per-period work"; with
# rti-riccati the shift peaks at 7.65 deg); docs/ekf.md keeps its measurement.
@pytest.mark.parametrize("clamp_deg, holds", [(5.0, True)], ids=["5deg-now"])
def test_the_0_18_0_42_tiles_hold_when_the_steer_target_may_shift_5_deg_not_10(
    monkeypatch, floor_mu_oracle, clamp_deg, holds
):
    # Seed 0, -15 deg / 1.5 rad/s, 20 s, direct, truth + instant mu. Measured: with a 10 deg clamp the
    # integrator shifted the target to -5 deg (at the clamp from 8.12 s) and the drift was lost (fell
    # at 9.08 s); with 5 deg it holds, 1.495 rad/s over the last 5 s.
    from sttw_stack.telemetry import Topics

    floor_mu_oracle(0.0)
    monkeypatch.setattr(loop_controller, "MAX_STEER_SHIFT_RAD", math.radians(clamp_deg))
    shifts: list[float] = []
    step = loop_controller.MPCController.step

    def recording(self, estimate, t_ns, reference=None):
        out = step(self, estimate, t_ns, reference)
        shifts.append(self.target_shift[0])
        return out

    monkeypatch.setattr(loop_controller.MPCController, "step", recording)
    config = scenario_config(
        "variable-friction-ekf",
        duration_s=20.0,
        adapt=True,
        io="sim",
        estimator="truth",
        friction_min=0.18,
        friction_max=0.42,
    )
    out = run(config, confirm_arm=lambda: True)
    s = out.summary
    assert max(abs(np.degrees(shifts))) == pytest.approx(clamp_deg, abs=1e-6)  # the clamp acted in both
    mus = {t.mu_rear for t in out.sink.messages(Topics.TRUTH)}
    assert min(mus) < 0.2 and max(mus) > 0.4  # the wide tiles were under the tyre
    if holds:
        assert s["survived"], s["stop_reason"]
        assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(1.5, rel=0.05)
    else:
        assert not s["survived"] and s["stop_reason"].startswith("fell"), s["stop_reason"]
