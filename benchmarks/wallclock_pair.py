"""The stack against the virtual bike in two processes on the wall clock: does it hold, and does its memory
stay flat?

For each seed this starts ``sttw bike`` (real time, or ``--lockstep``) and, ``--delay`` seconds
later, ``sttw run CONFIG --arm`` against it, as the two terminals of docs/getting_started.md do;
it samples the stack's resident memory (``/proc/PID/status`` VmRSS) every second and reads the run's JSON
summary. Both processes are bounded in time and ended by their own process ids.

Per seed it prints one line and, with ``--json``, a JSON object: ``survived``, ``stop_reason``,
``rss_mb`` at ``--after`` seconds of the run and at its end, ``rss_growth_pct`` between them, the
loop's ``overruns`` and longest period, and the stack's CPU time per control period
(``cpu_ms_per_period``, from ``/proc/PID/stat`` at the same two instants, so the build and the
arming are outside it). Run from the repository:

    MUJOCO_GL=egl python benchmarks/wallclock_pair.py --seeds 1-8 --duration 30
    MUJOCO_GL=egl python benchmarks/wallclock_pair.py --seeds 0 --duration 120 --after 20   # memory

The stack's configuration defaults to the shipped virtual-bike with the EKF (``--estimator``);
``--tree`` runs another checkout (the baseline) the same way, for a side-by-side figure.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS  # utime + stime


def _sttw() -> list[str]:
    return [
        sys.executable,
        "-c",
        # the `sttw` entry point of whichever tree is on PYTHONPATH: a baseline tree from before the
        # folders (sttw_stack/cli.py) as well as this one (sttw_stack/app/cli.py)
        "import sys\ntry:\n    from sttw_stack.app.cli import main\nexcept ModuleNotFoundError:\n"
        "    from sttw_stack.cli import main\nsys.exit(main(sys.argv[1:]))",
    ]


def _config(tree: Path, estimator: str, folder: Path, solver: str | None = None) -> Path:
    """The tree's shipped virtual-bike configuration with ``estimator`` (and ``solver``), written into
    ``folder``."""
    text = (tree / "sttw_stack" / "configs" / "virtual-bike.toml").read_text()
    text = text.replace('name = "sensors"', f'name = "{estimator}"', 1)
    if solver is not None:
        text = re.sub(r'(?m)^solver = "[a-z-]+"', f'solver = "{solver}"', text)
    path = folder / f"virtual-bike-{estimator}.toml"
    path.write_text(text)
    return path


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def one(seed: int, args: argparse.Namespace, folder: Path) -> dict:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONPATH=str(args.tree))
    bike_cmd = [*_sttw(), "bike", "--seed", str(seed), "--duration", str(args.duration + 30)]
    if args.lockstep:
        bike_cmd.append("--lockstep")
    config = _config(args.tree, args.estimator, folder, args.solver)
    run_cmd = [
        *_sttw(),
        "run",
        str(config),
        "--arm",
        "--json",
        "--seed",
        str(seed),
        "--duration",
        str(args.duration),
    ]
    # cwd: `python -c` puts the working directory first on the path, before PYTHONPATH
    bike = subprocess.Popen(
        bike_cmd, env=env, cwd=args.tree, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    stack = None
    try:
        time.sleep(args.delay)
        stack = subprocess.Popen(
            run_cmd, env=env, cwd=args.tree, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        started = time.monotonic()
        samples: list[tuple[float, float, float]] = []  # (s since the stack started, RSS MB, CPU s)
        deadline = started + args.duration + 120
        while stack.poll() is None and time.monotonic() < deadline:
            time.sleep(1.0)
            rss, cpu = _rss_mb(stack.pid), _cpu_s(stack.pid)
            if rss is not None and cpu is not None:
                samples.append((time.monotonic() - started, rss, cpu))
        if stack.poll() is None:
            _stop(stack)
        out, err = stack.communicate(timeout=10)
    finally:
        if stack is not None:
            _stop(stack)
        _stop(bike)
    try:
        summary = json.loads(out.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {"seed": seed, "survived": False, "stop_reason": f"no summary: {err.strip()[-300:]}"}
    duration = summary.get("duration_s") or args.duration
    # the run's own seconds are the samples' last `duration` (before them: the build and the pre-arm window)
    t_end = samples[-1][0] if samples else 0.0
    run_start = t_end - duration
    after = [s for s in samples if s[0] >= run_start + args.after]
    result = {
        "seed": seed,
        "survived": summary["survived"],
        "stop_reason": summary["stop_reason"],
        "overruns": summary["loop"]["overruns"],
        "period_ms_max": summary["loop"].get("period_ms_max"),
        "jitter_ms_p99": summary["loop"]["jitter_ms_p99"],
        "estimator": summary["estimator"],
    }
    if len(after) >= 2:
        (t0, rss0, cpu0), (t1, rss1, cpu1) = after[0], after[-1]
        periods = (t1 - t0) / 0.02
        result.update(
            rss_mb_after=rss0,
            rss_mb_end=rss1,
            rss_growth_pct=100.0 * (rss1 / rss0 - 1.0),
            cpu_ms_per_period=1e3 * (cpu1 - cpu0) / periods if periods > 0 else None,
            measured_s=t1 - t0,
        )
    if "compute" in summary:
        result["compute"] = summary["compute"]
    return result


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(REPO))  # run as a script from a checkout
    from sttw_stack.app.cli import seeds

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=seeds, default="1-8", help="seeds, e.g. 1-8 or 0,3,5 (default 1-8)")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds of each run (default 30)")
    parser.add_argument(
        "--after",
        type=float,
        default=5.0,
        help="memory and CPU are measured from this many seconds into the run (default 5)",
    )
    parser.add_argument(
        "--delay", type=float, default=2.0, help="seconds between the bike's start and the stack's"
    )
    parser.add_argument("--lockstep", action="store_true", help="the bike in lock-step (default: real time)")
    parser.add_argument("--estimator", default="ekf", help="[estimator] name of the stack (default ekf)")
    parser.add_argument(
        "--solver", default=None, help="[controller] solver of the stack (default: the file's)"
    )
    parser.add_argument("--json", action="store_true", help="one JSON object per seed")
    parser.add_argument(
        "--tree",
        type=Path,
        default=REPO,
        help="the source tree both processes run (default: this repository; another checkout, "
        "e.g. `git worktree add /tmp/base 9f1369c`, for a side-by-side figure)",
    )
    args = parser.parse_args(argv)
    held = 0
    seeds = args.seeds
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            r = one(seed, args, Path(tmp))
            held += bool(r["survived"])
            if args.json:
                print(json.dumps(r), flush=True)
            else:
                mem = (
                    f"RSS {r['rss_mb_after']:.0f} -> {r['rss_mb_end']:.0f} MB "
                    f"({r['rss_growth_pct']:+.1f} %), CPU {r['cpu_ms_per_period']:.2f} ms/period"
                    if "rss_mb_after" in r
                    else ""
                )
                print(
                    f"seed {seed}: {'held' if r['survived'] else 'FAILED: ' + r['stop_reason'][:120]}; "
                    f"overruns {r.get('overruns')}, longest period {r.get('period_ms_max')} ms; {mem}",
                    flush=True,
                )
    print(f"{held} of {len(seeds)} held", file=sys.stderr)
    return 0 if held == len(seeds) else 1


if __name__ == "__main__":
    raise SystemExit(main())
