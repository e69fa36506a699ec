"""Does the steer motor's current tell the roll? A measurement for a stop without an IMU.

With one IMU that fails, the controlled stop has no roll to steer on (docs/deploy.md, "The exit
manoeuvre"). The steer motor's current (ODrive Get_Iq) carries the torque that holds the fork, and
a bicycle's steer equation has the roll in it (the front assembly's weight and the tyre's side
force act on the steering axis). This module measures how much of the roll that torque, with what
else the robot measures without an IMU (the steer encoder's angle, rate and acceleration, the rear
wheel's speed), explains during a controlled stop that does end upright: the fault suite's
"silent-node" case (one IMU, trusted; the rear node falls silent at 1 s and the stop steers on
ATTITUDE's roll). Per period of the stop: the truth's roll and rates, the steer joint torque of the
emulated node's Iq_measured (times the torque constant, the gear ratio and the direction: what
Get_Iq gives the stack), the steer encoder's state and the rear contact's speed. A least-squares map
roll = w . features is fitted on the first seed and evaluated on the others: its RMS roll error
against the roll's own spread over the stop. With the unmeasurable roll rate and acceleration
added (from the truth) it shows what a model-based observer could at best take from the torque.

``python -m sim_bridge.experiments.steer_torque_roll --seeds 0-2`` prints the table of docs/deploy.md.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from sim_bridge.experiments.failsafe_suite import case, config_for
from sttw_stack.loop.failsafe import Step

#: Features from what the robot measures without an IMU, and the unmeasurable ones added to them.
MEASURED = ("torque", "steer", "steer_rate", "steer_accel", "v2_steer", "v_steer_rate", "one")
WITH_ROLL_RATES = (*MEASURED, "roll_rate", "v_roll_rate", "roll_accel")


def record(seed: int, duration_s: float = 5.0) -> dict[str, np.ndarray]:
    """The silent-node case at ``seed``: per period of its controlled stop, the features and the roll."""
    from sttw_stack.app.run import build_run, survival_check

    config = config_for(case("silent-node"), duration_s, seed)
    parts = build_run(config, confirm_arm=lambda: True)
    loop, io = parts.loop, parts.io
    fell = survival_check(config.vehicle, config.controller_mpc.dt_s)
    rows: list[tuple[float, ...]] = []

    def stop(result):
        bike = io.bike
        if loop.ladder.step >= Step.STOP:
            truth, axis = bike.truth(), bike.axes["steer"]
            torque = bike.nodes["steer"].iq_measured * bike.options.torque_constant_nm_a
            rows.append(
                (
                    truth.roll_rad,
                    truth.roll_rate_rad_s,
                    truth.steer_rad,
                    truth.steer_rate_rad_s,
                    truth.rear_contact_vx_m_s,
                    torque * axis.gear_ratio * axis.direction,
                )
            )
        return fell(result)

    loop.stop = stop
    try:
        loop.run(config.run.duration_s)
    finally:
        parts.close()
    roll, roll_rate, steer, steer_rate, v, torque = np.array(rows).T
    dt = config.controller_mpc.dt_s
    return {
        "roll": roll,
        "torque": torque,
        "steer": steer,
        "steer_rate": steer_rate,
        "steer_accel": np.gradient(steer_rate, dt),
        "v2_steer": v**2 * steer,
        "v_steer_rate": v * steer_rate,
        "roll_rate": roll_rate,
        "v_roll_rate": v * roll_rate,
        "roll_accel": np.gradient(roll_rate, dt),
        "one": np.ones_like(roll),
    }


def fit_errors(runs: list[dict[str, np.ndarray]], features: tuple[str, ...]) -> list[float]:
    """The RMS roll error (rad) of the map fitted on ``runs[0]``, on each run."""
    X0 = np.column_stack([runs[0][f] for f in features])
    w, *_ = np.linalg.lstsq(X0, runs[0]["roll"], rcond=None)
    return [
        float(math.sqrt(np.mean((np.column_stack([r[f] for f in features]) @ w - r["roll"]) ** 2)))
        for r in runs
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sim_bridge.experiments.steer_torque_roll", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--seeds", default="0-2", metavar="A-B", help="seeds A to B (the first: the fit)")
    args = parser.parse_args(argv)
    first, _, last = args.seeds.partition("-")
    try:
        seeds = list(range(int(first), int(last or first) + 1))
    except ValueError:
        parser.error(f"--seeds: expected A-B (integers), got {args.seeds!r}")
    runs = [record(s) for s in seeds]
    measured, best = fit_errors(runs, MEASURED), fit_errors(runs, WITH_ROLL_RATES)
    print(
        "| seed | periods of the stop | roll spread (std) | from torque + steer + speed "
        "| + the true roll rate and acceleration |"
    )
    print("|---|---|---|---|---|")
    for s, r, a, b in zip(seeds, runs, measured, best, strict=True):
        role = " (fit)" if s == seeds[0] else ""
        print(
            f"| {s}{role} | {len(r['roll'])} | {math.degrees(float(np.std(r['roll']))):.2f} deg "
            f"| {math.degrees(a):.2f} deg | {math.degrees(b):.2f} deg |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
