"""A soak: the stack against the virtual bike in two processes on the wall clock, for half an hour of
repeated drifts under a seeded random schedule of the non-fatal faults.

``sttw bike`` runs in real time with ``[io.faults] random_every_s`` (sim_bridge/bike/fault_schedule.py:
CAN frame loss bursts, IMU dropouts and NaN, gyro bias steps, one IMU stuck, one at a time) and
``sttw run`` drives it with the EKF through the shipped virtual-bike configuration, its target moving
between two drifts (-15 deg / 1.5 rad/s and ``--second`` deg / rad/s, 1.2 rad/s at -12 deg by default)
every ``--hold`` seconds over a ``--ramp`` of seconds, as the paper's transitions do, and logging to
MCAP. Every ``--sample`` seconds the script reads the stack's resident memory (``/proc/PID/status``
VmRSS). At the end it reports, as one line per check and with ``--json`` one object:

- the drift survived every fault (the run's summary: survived, the failsafe's highest step, its
  transitions), with the faults the bike injected (its event lines);
- the MCAP log complete (closed, indexed) and readable (every message of the stack's own types
  decoded; the Foxglove views are derived from them), and its estimate topic
  without a gap longer than two periods;
- memory: RSS at the end within 5 % of its value after the first minute (``--after``);
- no control period longer than 1.5 periods (the loop's ``period_ms_max``) and the overrun count.

Both processes are bounded in time and ended by their own process ids. Run from the repository::

    MUJOCO_GL=egl python benchmarks/soak.py --duration 1800 --seed 0        # the half-hour soak
    MUJOCO_GL=egl python benchmarks/soak.py --duration 120 --every 10       # a two-minute try

Exit 0 when every check passed, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from wallclock_pair import REPO, _rss_mb, _stop, _sttw

#: The state topic whose gaps are checked (the estimate, one per period).
STATE_TOPIC = "/estimate"


def _targets(duration_s: float, hold_s: float, ramp_s: float, second: tuple[float, float]) -> str:
    """``[targets]`` waypoints alternating between the default drift and ``second`` (deg, rad/s)."""
    first = (-15.0, 1.5)
    steer, yaw = [], []
    t, at_first = hold_s, True
    steer.append((0.0, first[0]))
    yaw.append((0.0, first[1]))
    while t + ramp_s < duration_s:
        to = second if at_first else first
        steer.append((t + ramp_s, to[0]))
        yaw.append((t + ramp_s, to[1]))
        # the ramp's start: the value held so far, again
        frm = first if at_first else second
        steer.insert(-1, (t, frm[0]))
        yaw.insert(-1, (t, frm[1]))
        t += ramp_s + hold_s
        at_first = not at_first

    def waypoints(points: list[tuple[float, float]]) -> str:
        return "[" + ", ".join(f"[{a:g}, {b:g}]" for a, b in points) + "]"

    return (
        f"[targets]\nsteer_deg = {waypoints(steer)}\nyaw_rate_rad_s = {waypoints(yaw)}\n"
        'interpolation = "linear"\n'
    )


def _config(folder: Path, args: argparse.Namespace) -> Path:
    """The shipped virtual-bike configuration with the EKF and the alternating target."""
    text = (REPO / "sttw_stack" / "configs" / "virtual-bike.toml").read_text()
    text = text.replace('name = "sensors"', 'name = "ekf"', 1)
    head, _, rest = text.partition("[targets]")
    # drop the file's own [targets] table (up to the next table)
    rest = rest[rest.index("\n[") :] if "\n[" in rest else ""
    text = head + _targets(args.duration, args.hold, args.ramp, tuple(args.second)) + rest
    path = folder / "soak.toml"
    path.write_text(text)
    return path


def _check_log(path: Path, period_s: float) -> dict:
    """Complete, readable, and the state topic's longest gap."""
    from sttw_stack.telemetry.log_reader import VIEW_SCHEMA_PREFIX, log_info, read_messages

    info = log_info(path)
    # the Foxglove views (/tf, /log) are derived and not decoded by the reader
    own = sum(t.count for t in info.topics if not t.schema.startswith(VIEW_SCHEMA_PREFIX))
    decoded, last, gap = 0, None, 0
    for topic, message in read_messages(path):
        decoded += 1
        if topic == STATE_TOPIC:
            if last is not None:
                gap = max(gap, message.t_ns - last)
            last = message.t_ns
    return {
        "complete": info.complete,
        "messages": info.message_count,
        "decoded": decoded,
        "stack_messages": own,
        "duration_s": info.duration_s,
        "size_mb": path.stat().st_size / 1e6,
        "state_gap_max_s": gap / 1e9,
        "state_gap_ok": 0 < gap <= 2.0 * period_s * 1e9 + 1e6,
    }


def soak(args: argparse.Namespace, folder: Path) -> dict:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONPATH=str(REPO))
    log = folder / "soak.mcap"
    bike_cmd = [
        *_sttw(),
        "bike",
        "--seed",
        str(args.seed),
        "--duration",
        str(args.duration + 60),
        "--fault",
        f"random_every_s={args.every}",
        "--fault",
        f"random_from_s={args.first}",
    ]
    run_cmd = [
        *_sttw(),
        "run",
        str(_config(folder, args)),
        "--arm",
        "--json",
        "--seed",
        str(args.seed),
        "--duration",
        str(args.duration),
        "--log",
        str(log),
    ]
    # files, not pipes: half an hour of output would fill a pipe and block the writer
    bike_log, stack_out, stack_err = (
        open(folder / name, "w+") for name in ("bike.txt", "out.txt", "err.txt")
    )
    bike = subprocess.Popen(bike_cmd, env=env, cwd=REPO, stdout=bike_log, stderr=subprocess.STDOUT, text=True)
    stack = None
    samples: list[tuple[float, float]] = []  # (s since the stack started, RSS MB)
    try:
        time.sleep(2.0)
        stack = subprocess.Popen(run_cmd, env=env, cwd=REPO, stdout=stack_out, stderr=stack_err, text=True)
        started = time.monotonic()
        deadline = started + args.duration + 180
        next_print = started + 60
        while stack.poll() is None and time.monotonic() < deadline:
            time.sleep(args.sample)
            rss = _rss_mb(stack.pid)
            if rss is not None:
                samples.append((time.monotonic() - started, rss))
            if time.monotonic() >= next_print and samples:
                print(f"  {samples[-1][0]:6.0f} s: stack RSS {samples[-1][1]:.1f} MB", file=sys.stderr)
                next_print += 60
    finally:
        if stack is not None:
            _stop(stack)
        _stop(bike)
    out, err, bike_out = ((folder / n).read_text() for n in ("out.txt", "err.txt", "bike.txt"))
    for f in (bike_log, stack_out, stack_err):
        f.close()
    faults = [line.strip() for line in bike_out.splitlines() if "random fault" in line]
    try:
        summary = json.loads(out.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {"ok": False, "stop_reason": f"no summary: {err.strip()[-400:]}", "faults": faults}
    period_s = summary["compute"]["period_ms"] / 1e3 if "compute" in summary else 0.02
    duration = summary.get("duration_s") or args.duration
    run_start = (samples[-1][0] if samples else 0.0) - duration  # before it: the build and the pre-arm
    after = [s for s in samples if s[0] >= run_start + args.after]
    result: dict = {
        "seed": args.seed,
        "duration_s": duration,
        "survived": summary["survived"],
        "stop_reason": summary["stop_reason"],
        "failsafe_highest_step": summary.get("failsafe", {}).get("highest_step"),
        "failsafe_transitions": len(summary.get("failsafe", {}).get("transitions", [])),
        "faults": faults,
        "period_ms_max": summary["loop"]["period_ms_max"],
        "overruns": summary["loop"]["overruns"],
        "period_ok": summary["loop"]["period_ms_max"] <= 1.5 * period_s * 1e3,
    }
    if len(after) >= 2:
        rss0, rss1 = after[0][1], after[-1][1]
        result.update(
            rss_mb_after=rss0,
            rss_mb_end=rss1,
            rss_mb_max=max(r for _, r in after),
            rss_growth_pct=100.0 * (rss1 / rss0 - 1.0),
            memory_ok=abs(rss1 / rss0 - 1.0) <= 0.05,
        )
    # where the longest periods went (each part's max_ms): what to look at when period_ok is False
    result["compute"] = summary.get("compute")
    result["log"] = _check_log(log, period_s) if log.exists() else {"complete": False}
    result["ok"] = bool(
        result["survived"]
        and result["period_ok"]
        and result.get("memory_ok", False)
        and result["log"].get("complete")
        and result["log"].get("state_gap_ok")
        and result["log"].get("decoded") == result["log"].get("stack_messages")
    )
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--duration", type=float, default=1800.0, help="seconds of the run (default 1800)")
    parser.add_argument("--seed", type=int, default=0, help="the bike's, the stack's and the faults' seed")
    parser.add_argument(
        "--every", type=float, default=20.0, help="mean seconds between two faults (default 20; > 2)"
    )
    parser.add_argument("--first", type=float, default=10.0, help="no fault before this bike time (s)")
    parser.add_argument("--hold", type=float, default=25.0, help="seconds each drift is held (default 25)")
    parser.add_argument("--ramp", type=float, default=5.0, help="seconds of each change (default 5)")
    parser.add_argument(
        "--second",
        type=float,
        nargs=2,
        default=(-12.0, 1.2),
        metavar=("DEG", "RAD_S"),
        help="the second drift: steer (deg) and yaw rate (rad/s) (default -12 1.2)",
    )
    parser.add_argument(
        "--after", type=float, default=60.0, help="memory is compared from here (s into the run, default 60)"
    )
    parser.add_argument("--sample", type=float, default=5.0, help="seconds between RSS samples (default 5)")
    parser.add_argument("--keep", type=Path, default=None, help="copy the MCAP log here")
    parser.add_argument("--json", action="store_true", help="one JSON object")
    args = parser.parse_args(argv)
    if args.every <= 2.0:
        parser.error(f"--every: expected a mean time between faults above 2 s, got {args.every:g}")
    with tempfile.TemporaryDirectory() as tmp:
        r = soak(args, Path(tmp))
        if args.keep is not None and (Path(tmp) / "soak.mcap").exists():
            shutil.move(Path(tmp) / "soak.mcap", args.keep)
    if args.json:
        print(json.dumps(r))
    else:
        print(f"faults injected: {len(r.get('faults', []))}")
        print(
            f"survived: {r.get('survived')} {r.get('stop_reason', '')}; "
            f"failsafe {r.get('failsafe_highest_step')}"
        )
        if "rss_mb_after" in r:
            print(
                f"memory: RSS {r['rss_mb_after']:.1f} MB after {args.after:g} s -> {r['rss_mb_end']:.1f} MB "
                f"at the end ({r['rss_growth_pct']:+.2f} %; max {r['rss_mb_max']:.1f})"
            )
        if "period_ms_max" in r:
            print(f"longest period {r['period_ms_max']:.2f} ms, overruns {r['overruns']}")
        log = r.get("log", {})
        print(
            f"log: complete {log.get('complete')}, {log.get('messages')} messages, {log.get('decoded')} of "
            f"the stack's {log.get('stack_messages')} decoded, {log.get('duration_s', 0):.0f} s, "
            f"longest state gap {log.get('state_gap_max_s', 0):.3f} s"
        )
        print("OK" if r["ok"] else "FAILED")
    return 0 if r["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
