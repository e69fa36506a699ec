"""Does the MuJoCo bike ride without a roll measurement? The steer in torque control on its encoder alone.

A bicycle with trail and front-assembly mass ahead of the steering axis steers into a lean by itself;
in a speed band the Whipple bicycle is self-stable with the steer free. This measures the virtual
bike's plant (:class:`~sim_bridge.plant.mujoco_plant.Plant` with ``actuation="motor"``: joint
torques, no servo) rolling straight and upright at ``v`` with ``roll0_deg`` of initial lean, the steer
joint driven by

    T = kp * delta - kd * deltadot          (N m on the steer joint; paper signs, positive steers right)

on the steer angle and rate alone (``kp = kd = 0``: the steer free), the rear wheel held at ``-v / r``
by a proportional torque. A run *holds* when the bike is up (|roll| < 60 deg) after ``duration_s``;
the table gives the worst |roll| of its last second (a steady turn at a few degrees of lean is a
balanced bike). ``--decel`` instead slows the rear wheel from ``v`` to ``--v-end`` with the gains
scheduled as the failsafe's free-steer exit does (``kp = a v^2``, ``kd = c v``), reporting the lowest
speed the bike stayed up to.

``python -m sim_bridge.experiments.free_steer`` prints the table of docs/deploy.md ("One IMU, and it
fails"); deterministic, in-process, a few seconds per row.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass

import numpy as np

#: |roll| beyond this ends a run as fallen (deg)
FALLEN_DEG = 60.0
#: the rear wheel's speed-holding gain (N m per rad/s of wheel speed error)
REAR_GAIN_NMS_RAD = 2.0


@dataclass(frozen=True)
class FreeSteerRun:
    """One run's outcome: ``held`` (up at the end), the worst |roll| of its last second (deg), the
    time it ran (s) and the rear contact's speed at the end (m/s)."""

    held: bool
    last_second_max_roll_deg: float
    ran_s: float
    end_speed_m_s: float


def run(
    v_m_s: float,
    kp_nm_rad: float,
    kd_nms_rad: float,
    roll0_deg: float = 3.0,
    duration_s: float = 4.0,
    v_end_m_s: float | None = None,
    decel_m_s2: float = 0.5,
    schedule: tuple[float, float] | None = None,
    period_s: float = 0.01,
) -> FreeSteerRun:
    """Roll the bike at ``v_m_s`` with the steer torque law ``kp delta - kd deltadot``; with ``v_end_m_s``
    the rear wheel slows to it at ``decel_m_s2`` after 1 s (the run lasts until 1 s past it), and
    ``schedule = (a, c)`` replaces the gains by ``a v^2`` and ``c v`` at the rear wheel's speed v."""
    from sim_bridge.plant.mjcf import SimOptions
    from sim_bridge.plant.mujoco_plant import Plant
    from sttw_stack.core.params import VehicleParams

    params = VehicleParams()
    r = params.wheel_radius_m
    plant = Plant(params, options=SimOptions(actuation="motor"), control_period_s=period_s)
    wheel = -v_m_s / r
    plant.set_state(np.array([0.0, math.radians(roll0_deg), 0.0, 0.0, wheel]), np.array([0.0, wheel]))
    if v_end_m_s is not None:
        duration_s = 1.0 + max(0.0, v_m_s - v_end_m_s) / decel_m_s2 + 1.0
    rolls: list[float] = []
    speed, steps = v_m_s, int(round(duration_s / period_s))
    truth = plant.truth()
    for k in range(steps):
        if v_end_m_s is not None and k * period_s > 1.0:
            speed = max(v_end_m_s, speed - decel_m_s2 * period_s)
        kp, kd = kp_nm_rad, kd_nms_rad
        if schedule is not None:
            v = max(-truth.rear_wheel_rad_s * r, 0.3)
            kp, kd = schedule[0] * v * v, schedule[1] * v
        plant.apply_joint_torques(
            kp * truth.steer_rad - kd * truth.steer_rate_rad_s,
            REAR_GAIN_NMS_RAD * (-speed / r - truth.rear_wheel_rad_s),
        )
        plant.step_physics(plant.substeps)
        truth = plant.truth()
        rolls.append(abs(math.degrees(truth.roll_rad)))
        if rolls[-1] > FALLEN_DEG:
            break
    last = rolls[-int(round(1.0 / period_s)) :]
    return FreeSteerRun(
        rolls[-1] <= FALLEN_DEG, max(last), len(rolls) * period_s, float(truth.rear_contact_vx_m_s)
    )


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sim_bridge.experiments.free_steer", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--speeds", type=_floats, default=[1.2, 1.5, 2.0, 2.5, 3.0, 4.0], help="m/s")
    parser.add_argument("--kp", type=_floats, default=[0.0, 0.2, 0.5, 1.0, 2.0], help="N m/rad")
    parser.add_argument("--kd", type=_floats, default=[0.0, 0.06, 0.2], help="N m s/rad")
    parser.add_argument("--duration", type=float, default=4.0, help="s per run")
    parser.add_argument(
        "--decel",
        type=_floats,
        metavar="V0,V_END,A,C",
        help="one slowing run instead: from V0 to V_END m/s at 0.5 m/s^2, kp = A v^2, kd = C v",
    )
    args = parser.parse_args(argv)
    if args.decel is not None:
        if len(args.decel) != 4:
            parser.error("--decel: expected V0,V_END,A,C")
        v0, v_end, a, c = args.decel
        out = run(v0, 0.0, 0.0, v_end_m_s=v_end, schedule=(a, c))
        print(
            f"from {v0:g} to {v_end:g} m/s, kp = {a:g} v^2, kd = {c:g} v: "
            + ("held" if out.held else f"fell at {out.end_speed_m_s:.2f} m/s")
            + f", worst |roll| of the last second {out.last_second_max_roll_deg:.1f} deg"
        )
        return 0
    print("| v (m/s) | " + " | ".join(f"kp {kp:g}, kd {kd:g}" for kp in args.kp for kd in args.kd) + " |")
    print("|---|" + "---|" * (len(args.kp) * len(args.kd)))
    for v in args.speeds:
        cells = []
        for kp in args.kp:
            for kd in args.kd:
                out = run(v, kp, kd, duration_s=args.duration)
                cells.append(f"{out.last_second_max_roll_deg:.0f}" if out.held else f"fell {out.ran_s:.1f} s")
        print(f"| {v:g} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
