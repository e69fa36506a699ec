"""One IMU, and it fails: the fault suite's one-IMU cases over seeds, each a controlled stop upright or not.

Runs the fault suite's cases (:mod:`sim_bridge.experiments.failsafe_suite`) whose only IMU fails for
good (``imu-stuck-1``, ``imu-silent-1``, ``imu-nan-1``: steady-drift through the virtual bike's frames,
``[io] imus = 1``, the EKF; and ``imu-stuck``, the same with the sensors estimator) over seeds and prints
one row per case: in how many seeds the run ended in a complete controlled stop upright (the truth's
|roll| within the case's ``upright_deg``), how the others ended, the |roll| and speed at the end.
``--safety KEY=VALUE`` overrides a ``[safety]`` key in every run (e.g. ``stop_free_steer=false``, the
open-loop release of before). One process, one run after the other (about a minute each on a loaded
2-core machine).

``python -m sim_bridge.experiments.one_imu --seeds 0-9`` prints the table of docs/deploy.md ("One IMU,
and it fails").
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

#: the cases this runs by default
CASES = ("imu-stuck-1", "imu-silent-1", "imu-nan-1", "imu-stuck")


def _seeds(text: str) -> list[int]:
    """``"0-9"`` or ``"0,3,5"`` -> the seeds."""
    try:
        if "-" in text:
            first, last = (int(v) for v in text.split("-", 1))
            return list(range(first, last + 1))
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seeds as 0-9 or 0,3,5, got {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    from sim_bridge.experiments.failsafe_suite import case, check, run_case, safety_overrides

    parser = argparse.ArgumentParser(
        prog="python -m sim_bridge.experiments.one_imu", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--seeds", type=_seeds, default=_seeds("0-9"))
    parser.add_argument("--case", action="append", choices=CASES, help="only these cases")
    parser.add_argument("--safety", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    safety = safety_overrides(parser, args.safety)
    print(
        "| case | upright of seeds | how the others ended | \\|roll\\| at the end (upright ones) "
        "| speed at the end |"
    )
    print("|---|---|---|---|---|")
    for name in args.case or CASES:
        c = case(name)
        c = replace(c, safety={**c.safety, **safety})
        ok, others, rolls, speeds = [], [], [], []
        for seed in args.seeds:
            o = run_case(c, seed=seed)
            problems = check(c, o)
            line = (
                f"{name} seed {seed}: {o.stop_reason or 'ran to the end'}; roll {o.final_roll_deg:+.1f} deg"
            )
            print(line + ("" if not problems else " -- " + "; ".join(problems)), file=sys.stderr, flush=True)
            if problems:
                how = o.stop_reason.split(" (")[0] or "ran to the end"
                others.append(f"seed {seed}: {how} ({o.final_roll_deg:+.1f} deg)".replace("|", "\\|"))
            else:
                ok.append(seed)
                rolls.append(abs(o.final_roll_deg))
                speeds.append(o.final_speed_m_s)
        roll_range = f"{min(rolls):.1f}-{max(rolls):.1f} deg" if rolls else "-"
        speed_range = f"{min(speeds):.2f}-{max(speeds):.2f} m/s" if speeds else "-"
        print(
            f"| {c.fault} | {len(ok)} of {len(args.seeds)} | {'; '.join(others) or '-'} | {roll_range} "
            f"| {speed_range} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
