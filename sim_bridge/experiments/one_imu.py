"""One IMU, and it fails: the fault suite's one-IMU cases over seeds, each a controlled stop upright or not.

Runs the fault suite's cases (:mod:`sim_bridge.experiments.failsafe_suite`) whose only IMU fails for
good (``imu-stuck-1``, ``imu-silent-1``, ``imu-nan-1``: steady-drift through the virtual bike's frames,
``[io] imus = 1``, the EKF; and ``imu-stuck``, the same with the sensors estimator) over seeds and prints
one row per case: in how many seeds the run ended in a complete controlled stop upright and the bike was
still upright at rest, the case's ``rest_s`` later with the drives idle (the truth's |roll| within the
case's ``upright_deg`` at both times), how the others ended, when the stop was complete (the bike's
clock), the speed and |roll| then, and the |roll| and speed at rest.
``--safety KEY=VALUE`` overrides a ``[safety]`` key in every run (e.g. ``stop_free_steer=false``, the
open-loop release of before). One process, one run after the other (about a minute each on a loaded
2-core machine).

``python -m sim_bridge.experiments.one_imu --seeds 0-9`` prints the table of docs/deploy.md ("One IMU,
and it fails").
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace

#: the cases this runs by default
CASES = ("imu-stuck-1", "imu-silent-1", "imu-nan-1", "imu-stuck")


def main(argv: list[str] | None = None) -> int:
    from sim_bridge.experiments.failsafe_suite import case, check, run_case, safety_overrides, span
    from sttw_stack.app.cli import seeds

    parser = argparse.ArgumentParser(
        prog="python -m sim_bridge.experiments.one_imu", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--seeds", type=seeds, default=seeds("0-9"))
    parser.add_argument("--case", action="append", choices=CASES, help="only these cases")
    parser.add_argument("--safety", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    safety = safety_overrides(parser, args.safety)
    print(
        "| case | upright at rest of seeds | how the others ended | stop complete at "
        "| speed at the stop's end | \\|roll\\| at the stop's end | \\|roll\\| at rest | speed at rest |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name in args.case or CASES:
        c = case(name)
        c = replace(c, safety={**c.safety, **safety})
        ok, others, ends, speeds, rolls, rest_rolls, rest_speeds = [], [], [], [], [], [], []
        for seed in args.seeds:
            o = run_case(c, seed=seed)
            problems = check(c, o)
            line = (
                f"{name} seed {seed}: {o.stop_reason or 'ran to the end'} at {o.run_end_s:.2f} s, "
                f"{o.final_speed_m_s:.2f} m/s, roll {o.final_roll_deg:+.1f} deg; after it: "
                f"{o.rest_fell or 'up'}, roll {o.rest_roll_deg:+.1f} deg, {o.rest_speed_m_s:.2f} m/s at "
                f"{o.rest_end_s:.2f} s"
            )
            print(line + ("" if not problems else " -- " + "; ".join(problems)), file=sys.stderr, flush=True)
            if problems:
                if o.rest_fell:
                    how, roll = f"after the stop, {o.rest_fell}", o.rest_roll_deg
                elif math.isfinite(o.rest_roll_deg) and abs(o.final_roll_deg) <= (c.upright_deg or 90.0):
                    how, roll = "at rest, leaning", o.rest_roll_deg
                else:
                    how, roll = o.stop_reason.split(" (")[0] or "ran to the end", o.final_roll_deg
                others.append(f"seed {seed}: {how} ({roll:+.1f} deg)".replace("|", "\\|"))
            else:
                ok.append(seed)
                ends.append(o.run_end_s)
                speeds.append(o.final_speed_m_s)
                rolls.append(abs(o.final_roll_deg))
                rest_rolls.append(abs(o.rest_roll_deg))
                rest_speeds.append(o.rest_speed_m_s)
        print(
            f"| {c.fault} | {len(ok)} of {len(args.seeds)} | {'; '.join(others) or '-'} "
            f"| {span(ends, '.2f', ' s')} | {span(speeds, '.2f', ' m/s')} | {span(rolls, '.1f', ' deg')} "
            f"| {span(rest_rolls, '.1f', ' deg')} | {span(rest_speeds, '.2f', ' m/s')} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
