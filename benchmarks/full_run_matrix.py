"""The full run's seed matrix: 40 whole runs from rest, each judged by the full run's criterion.

Two targets (-15 deg / 1.5 rad/s and -10 deg / 1.2 rad/s) x two floors (uniform, the paper's
tiles of mu 0.25-0.35) x two paths (the MuJoCo plant directly with the truth, the virtual bike
through frames with the EKF) x seeds 0-4, each as ``sttw sim --scenario full-run ... --json`` in
its own process, ``--workers`` at a time. A run meets the criterion when it survives, reaches the
drift, holds it for the whole ``drift_s`` with its last-5-s yaw rate within 5 % of the target,
and stops upright (docs/full_run.md, "The seed matrix")::

    MUJOCO_GL=egl python benchmarks/full_run_matrix.py [--seeds 0-4] [--workers 2] [--json]

Prints one row per run and the count that meet the criterion; ``--json`` prints the rows as
JSON lines instead. Exit code 0 when every run meets it, 1 otherwise.
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TARGETS = ((-15.0, 1.5), (-10.0, 1.2))
FLOORS = ("uniform", "tiles")
PATHS = {
    "direct": ("--io", "direct", "--estimator", "truth"),
    "frames EKF": ("--io", "frames", "--estimator", "ekf"),
}
#: The steady drift's yaw rate within this share of its target (the full run's criterion).
YAW_RATE_TOLERANCE = 0.05
#: Upright at the stop: the roll at the end within this (deg).
UPRIGHT_DEG = 5.0
#: A single run never takes longer than this (s of wall time); past it the run counts as failed.
RUN_TIMEOUT_S = 900.0


def _tiles_config(folder: Path) -> Path:
    """The shipped full run with the paper's friction tiles (0.5 m, mu 0.25-0.35)."""
    from sttw_stack.app.config import shipped_config_text

    text = shipped_config_text("full-run").replace('floor = "uniform"', 'floor = "tiles"', 1)
    tiles = 'floor = "tiles"\nfriction_min = 0.25\nfriction_max = 0.35\ntile_m = 0.5'
    text = text.replace('floor = "tiles"', tiles, 1)
    path = folder / "full-run-tiles.toml"
    path.write_text(text)
    return path


def judge(summary: dict, yaw_rate: float) -> tuple[bool, str]:
    """(meets the criterion, why not) for one run's JSON summary."""
    phases = summary.get("phases") or {}
    if not summary.get("survived"):
        return False, f"did not survive: {summary.get('stop_reason', '')}"
    if "drift" not in phases or "exit" not in phases:
        return False, "never held a drift to its exit"
    held = summary.get("steady_state", {}).get("yaw_rate_rad_s", float("nan"))
    if not abs(held - yaw_rate) <= YAW_RATE_TOLERANCE * abs(yaw_rate):
        return False, f"drift at {held:.3f} rad/s, not within 5 % of {yaw_rate}"
    if not summary.get("stopped"):
        return False, "did not stop"
    end_roll = summary.get("full_run", {}).get("exit_end_roll_deg", float("nan"))
    if not abs(end_roll) <= UPRIGHT_DEG:
        return False, f"roll {end_roll:.1f} deg after the exit"
    return True, ""


def run_one(scenario: str, floor: str, path: str, steer_deg: float, yaw_rate: float, seed: int) -> dict:
    target = ("--steer-deg", str(steer_deg), "--yaw-rate", str(yaw_rate))
    command = [
        sys.executable,
        "-m",
        "sttw_stack.app.cli",
        "sim",
        "--scenario",
        scenario,
        *PATHS[path],
        *target,
        "--seed",
        str(seed),
        "--json",
    ]
    row = {"floor": floor, "path": path, "steer_deg": steer_deg, "yaw_rate_rad_s": yaw_rate, "seed": seed}
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=REPO)
    except subprocess.TimeoutExpired:
        return {**row, "ok": False, "why": f"no result within {RUN_TIMEOUT_S:g} s"}
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode not in (0, 1) or not lines:
        return {**row, "ok": False, "why": f"exit {done.returncode}: {done.stderr.strip()[-200:]}"}
    summary = json.loads(lines[-1])
    ok, why = judge(summary, yaw_rate)
    phases = summary.get("phases") or {}
    return {
        **row,
        "ok": ok,
        "why": why,
        "time_to_drift_s": phases.get("drift"),
        "yaw_rate_held_rad_s": summary.get("steady_state", {}).get("yaw_rate_rad_s"),
        "stopped_s": phases.get("stopped"),
        "exit_s": summary.get("full_run", {}).get("exit_time_to_upright_s"),
    }


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(REPO))  # run as a script from a checkout
    from sttw_stack.app.cli import seeds

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=seeds, default="0-4", help="seeds, e.g. 0-4 or 0,3 (default 0-4)")
    parser.add_argument("--workers", type=int, default=2, help="runs at a time (default 2)")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON lines")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as folder:
        scenarios = {"uniform": "full-run", "tiles": str(_tiles_config(Path(folder)))}
        cases = [
            (scenarios[floor], floor, path, steer, yaw, seed)
            for (steer, yaw), floor, path, seed in itertools.product(TARGETS, FLOORS, PATHS, args.seeds)
        ]
        with ThreadPoolExecutor(max_workers=max(1, args.workers)) as pool:
            rows = []
            for k, row in enumerate(pool.map(lambda case: run_one(*case), cases), 1):
                rows.append(row)
                print(f"\r{k}/{len(cases)} runs", end="", file=sys.stderr, flush=True)
        print(file=sys.stderr)
    if args.json:
        for row in rows:
            print(json.dumps(row))
    else:
        print(f"{'path':11s} {'floor':8s} {'target':>14s} {'seed':>4s}  {'drift at':>8s} {'held':>6s} "
              f"{'stopped':>7s}  result")  # fmt: skip
        for r in rows:
            target = f"{r['steer_deg']:g} deg {r['yaw_rate_rad_s']:g}"
            drift = f"{r.get('time_to_drift_s') or float('nan'):8.2f}"
            held = f"{r.get('yaw_rate_held_rad_s') or float('nan'):6.3f}"
            stopped = f"{r.get('stopped_s') or float('nan'):7.2f}"
            print(f"{r['path']:11s} {r['floor']:8s} {target:>14s} {r['seed']:4d}  {drift} {held} {stopped}  "
                  f"{'ok' if r['ok'] else r['why']}")  # fmt: skip
    met = sum(r["ok"] for r in rows)
    print(f"{met} of {len(rows)} meet the criterion", file=sys.stderr if args.json else sys.stdout)
    return 0 if met == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
