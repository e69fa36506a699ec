"""The CAN corruption case over seeds: how each seed's run ends, and the count that end upright.

Runs the fault suite's ``corruption`` case (sim_bridge.experiments.failsafe_suite: steady-drift
through the virtual bike's frames, 5 % of CAN payloads with one byte flipped past the CRC) once
per seed, in this process (lock-step, deterministic), with optional variants: the corrupted
direction (``--direction to_drives``: only the setpoints the drives receive; ``from_drives``: only
what they send), ``[safety]`` overrides (``--safety stop_gain_rear_rad_s=0``: the exit
manoeuvre's fixed gains of before) and the drives' input modes (``--input-modes``: the steer in
POS_FILTER, the rear in VEL_RAMP, with the firmware settings ``--filter-bandwidth`` and
``--ramp-rate``)::

    MUJOCO_GL=egl python benchmarks/can_corruption_seeds.py [--seeds 0-10] [--direction both]
        [--safety KEY=VALUE ...] [--input-modes --filter-bandwidth 50 --ramp-rate 300] [--json]

Prints one row per seed (how the run ended, the truth's roll and speed at the end, the largest roll)
and the count that survived (ran to the end, still in its drift) or ended in a complete controlled
stop with the roll at the end within 10 deg. Exit code 0 when every seed did, 1 otherwise
(docs/deploy.md, "Corrupted CAN frames (past the CRC)").
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace

#: Upright at the end: the truth's |roll| when the run ended, at most this (deg; the exit manoeuvre's
#: own end band, ``[safety] stop_end_roll_deg``, is on the IMU's roll).
UPRIGHT_DEG = 10.0
#: ODrive InputMode numbers (drivers.odrive.cansimple.InputMode).
_VEL_RAMP, _POS_FILTER = 2, 3


def main(argv: list[str] | None = None) -> int:
    from sttw_stack.app.cli import seeds

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--seeds", type=seeds, default="0-10", help="a range 0-10 or a list 4,7,9 (default 0-10)"
    )
    parser.add_argument("--direction", default="both", choices=("both", "to_drives", "from_drives"))
    parser.add_argument("--safety", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--input-modes", action="store_true", help="steer POS_FILTER, rear VEL_RAMP")
    parser.add_argument("--filter-bandwidth", type=float, default=50.0, help="POS_FILTER bandwidth (1/s)")
    parser.add_argument("--ramp-rate", type=float, default=300.0, help="VEL_RAMP rate (motor turns/s^2)")
    parser.add_argument("--json", action="store_true", help="one JSON line per seed")
    args = parser.parse_args(argv)
    from sim_bridge.bike.fault_flags import parse_fault_flag
    from sim_bridge.experiments.failsafe_suite import case, check, run_case

    c = case("corruption")
    io: dict = {}
    if args.input_modes:
        io = {
            "axes": {"steer": {"input_mode": _POS_FILTER}, "rear": {"input_mode": _VEL_RAMP}},
            "input_filter_bandwidth": args.filter_bandwidth,
            "vel_ramp_rate": args.ramp_rate,
        }
    c = replace(
        c,
        faults={**c.faults, "corrupt_direction": args.direction},
        safety={**c.safety, **dict(parse_fault_flag(flag) for flag in args.safety)},
        io=io,
    )
    upright = 0
    seeds = args.seeds
    for seed in seeds:
        try:
            o = run_case(c, seed=seed)
        except Exception as exc:  # noqa: BLE001 -- an arming that fails is this seed's outcome
            row = {"seed": seed, "end": f"{type(exc).__name__}: {exc}", "upright": False}
        else:
            # survived (ran to the end: still riding its drift) or stopped upright, never a fall
            ok = not o.stop_reason.startswith("fell") and (
                not o.stop_reason or abs(o.final_roll_deg) <= UPRIGHT_DEG
            )
            row = {
                "seed": seed,
                "end": o.stop_reason or "ran to the end",
                "highest_step": o.highest_step,
                "run_end_s": round(o.run_end_s, 3),
                "final_roll_deg": round(o.final_roll_deg, 1),
                "final_speed_m_s": round(o.final_speed_m_s, 2),
                "max_roll_deg": round(o.max_roll_after_fault_deg, 1),
                "upright": ok and not o.stop_reason.startswith("failsafe: Estop"),
                "problems": check(c, o),
            }
        upright += row["upright"]
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            roll, speed = row.get("final_roll_deg", math.nan), row.get("final_speed_m_s", math.nan)
            peak, end_s = row.get("max_roll_deg", math.nan), row.get("run_end_s", math.nan)
            print(
                f"seed {seed:2d}: {'ok' if row['upright'] else 'NOT ok'}, roll {roll:+.1f} deg, "
                f"{speed:.2f} m/s at the end ({end_s:.2f} s), max roll {peak:.1f} deg: {row['end'][:90]}",
                flush=True,
            )
    print(
        f"{upright} of {len(seeds)} seeds survived or ended upright",
        file=sys.stderr if args.json else sys.stdout,
    )
    return 0 if upright == len(seeds) else 1


if __name__ == "__main__":
    sys.exit(main())
