"""What the MPC sees of an IMU switch: the two-IMU fault cases against the same run without the fault.

Each two-IMU case of the fault suite (:mod:`sim_bridge.experiments.failsafe_suite`: steady-drift
through the virtual bike's frames, the EKF voting between two IMUs, the primary failing at 1 s) runs
next to the same seed without its fault; the two runs are bit-identical until the fault (the IMUs'
noise streams are their own), so the difference of the MPC's steer-rate command afterwards is what
the fault and the switch did to it. Per case and seed: whether the drift survived, when the EKF
switched IMU (after the fault), the largest and the RMS difference of the steer-rate command over
``window_s`` after the switch, the fault-free command's own RMS variation (its ripple about its mean)
over that window for scale, and the estimate's roll error (RMS against the truth, from the switch to
the end) in both runs.

``python -m sim_bridge.experiments.imu_switch --seeds 0-4`` prints the table of docs/deploy.md
(``--json`` for the rows).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass, replace

import numpy as np

from sim_bridge.experiments.failsafe_suite import CASES, FaultCase, config_for, prearm_lead_s

#: The cases measured: the fault suite's two-IMU ones.
SWITCH_CASES = tuple(c for c in CASES if c.imus > 1)


@dataclass
class SwitchOutcome:
    """One case at one seed (times in s after the fault; commands in rad/s; angles in deg)."""

    case: str
    seed: int
    survived: bool
    stop_reason: str
    switch_after_s: float | None  # the first IMU switch after the fault (None: none)
    switch_reason: str
    max_command_diff_rad_s: float
    rms_command_diff_rad_s: float
    reference_ripple_rad_s: float  # the fault-free steer-rate command's RMS about its mean, same window
    roll_error_deg: float  # the faulted run's estimate against the truth, RMS from the switch on
    reference_roll_error_deg: float  # the fault-free run's, same span


def _run(config):
    """(summary, {t_ns: steer-rate command}, [(t_ns, estimate roll, truth roll)], health records)."""
    from sttw_stack.app.run import build_run, survival_check
    from sttw_stack.core.msgs import SourceHealth, topic_of
    from sttw_stack.telemetry.sinks import Topics

    parts = build_run(config, confirm_arm=lambda: True)
    loop = parts.loop
    loop.stop = survival_check(config.vehicle, config.controller_mpc.dt_s)
    try:
        result = loop.run(config.run.duration_s)
    finally:
        parts.close()
    sink = parts.sink
    commands = {m.t_ns: m.steer_rate_rad_s for m in sink.messages(Topics.COMMAND)}
    truths = {t.t_ns: t.roll_rad for t in sink.messages(Topics.TRUTH)}
    rolls = [(e.t_ns, e.roll_rad, truths[e.t_ns]) for e in sink.messages(Topics.ESTIMATE) if e.t_ns in truths]
    health = [m for m in sink.messages(topic_of(SourceHealth)) if m.is_estimators]
    return result.stop_reason, commands, rolls, health


def _rms(values: list[float]) -> float:
    return float(math.sqrt(np.mean(np.square(values)))) if values else math.nan


def measure(c: FaultCase, seed: int, duration_s: float = 3.0, window_s: float = 0.5) -> SwitchOutcome:
    """Case ``c`` at ``seed`` against the same run without its fault (module docstring)."""
    stop, commands, rolls, health = _run(config_for(c, duration_s, seed))
    stop_ref, commands_ref, rolls_ref, _ = _run(config_for(replace(c, faults={}), duration_s, seed))
    fault_ns = int(round((c.fault_at_s + prearm_lead_s(config_for(c, duration_s, seed))) * 1e9))
    switches = [h for h in health if h.t_ns >= fault_ns and h.detail.startswith("IMU switch")]
    start_ns = switches[0].t_ns if switches else fault_ns
    end_ns = start_ns + int(round(window_s * 1e9))
    common = sorted(t for t in commands if t in commands_ref and start_ns <= t <= end_ns)
    diff = [commands[t] - commands_ref[t] for t in common]
    ref = [commands_ref[t] for t in common]
    ripple = _rms([v - float(np.mean(ref)) for v in ref]) if ref else math.nan

    def roll_error(series: list[tuple[int, float, float]]) -> float:
        return math.degrees(_rms([e - t for t_ns, e, t in series if t_ns >= start_ns]))

    return SwitchOutcome(
        c.name,
        seed,
        not stop,
        stop,
        (switches[0].t_ns - fault_ns) / 1e9 if switches else None,
        switches[0].detail if switches else "",
        float(max((abs(d) for d in diff), default=math.nan)),
        _rms(diff),
        ripple,
        roll_error(rolls),
        roll_error(rolls_ref) if not stop_ref else math.nan,
    )


def table(outcomes: list[SwitchOutcome]) -> str:
    """The markdown table of docs/deploy.md: one row per case, over the seeds."""
    lines = [
        "| case | seeds | survived | switch after the fault | steer-rate command vs no fault: max, RMS "
        "(worst seed) | the fault-free command's ripple | roll error after the switch (no fault) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in dict.fromkeys(o.case for o in outcomes):
        rows = [o for o in outcomes if o.case == name]
        after = [o.switch_after_s for o in rows if o.switch_after_s is not None]
        span = f"{min(after) * 1e3:.0f}" + ("" if min(after) == max(after) else f"-{max(after) * 1e3:.0f}")
        switched = f"{span} ms ({len(after)} of {len(rows)})" if after else "none"
        lines.append(
            f"| {name} | {rows[0].seed}-{rows[-1].seed} | {sum(o.survived for o in rows)} of {len(rows)} "
            f"| {switched} | {max(o.max_command_diff_rad_s for o in rows):.3f}, "
            f"{max(o.rms_command_diff_rad_s for o in rows):.3f} rad/s "
            f"| {max(o.reference_ripple_rad_s for o in rows):.3f} rad/s "
            f"| {max(o.roll_error_deg for o in rows):.2f} deg "
            f"({max(o.reference_roll_error_deg for o in rows):.2f}) |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from sttw_stack.app.cli import seeds

    parser = argparse.ArgumentParser(
        prog="python -m sim_bridge.experiments.imu_switch", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--case", action="append", choices=[c.name for c in SWITCH_CASES], help="only these")
    parser.add_argument("--seeds", type=seeds, default="0-4", help="e.g. 0-4 or 0,3 (default 0-4)")
    parser.add_argument("--window", type=float, default=0.5, metavar="S", help="after the switch (s)")
    parser.add_argument("--json", action="store_true", help="print the outcomes as JSON lines")
    args = parser.parse_args(argv)
    chosen = [c for c in SWITCH_CASES if not args.case or c.name in args.case]
    outcomes = []
    for c in chosen:
        for seed in args.seeds:
            o = measure(c, seed, window_s=args.window)
            outcomes.append(o)
            if args.json:
                print(json.dumps(asdict(o)), flush=True)
            else:
                print(
                    f"{c.name} seed {seed}: {o.stop_reason or 'survived'}; {o.switch_reason}", file=sys.stderr
                )
    if not args.json:
        print(table(outcomes))
    return 0 if all(o.survived for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
