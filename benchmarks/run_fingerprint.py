"""A seeded run's fingerprint: the SHA-256 of every telemetry record and of its summary.

For speed work that must not change behaviour: run it on the tree before and the tree after a
change (``PYTHONPATH`` decides which); equal hashes mean every message (sensor frames, raw
CAN and MAVLink bytes, truth, estimates, references, commands, events) and every summary
figure are bit for bit the same. The wall-time figures (the realtime factor, solve times) are
left out: they are the only ones a faster tree may change.

Run: PYTHONPATH=. MUJOCO_GL=egl python benchmarks/run_fingerprint.py [--scenario steady-drift]
[--estimator ekf] [--io frames] [--seconds 2] [--faults '{"frame_loss_percent": 5}'] [--dump out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
from dataclasses import replace
from typing import Any


def canonical(value: Any) -> Any:
    """``value`` as JSON-able data that keeps every float's exact value (its repr)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = {f.name: canonical(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if type(value).__name__ == "SolverStats":
            fields["solve_time_s"] = None  # wall time
        return [type(value).__name__, fields]
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return [canonical(v) for v in value]
    if isinstance(value, dict):
        return {str(k): canonical(v) for k, v in value.items()}
    if isinstance(value, (bytes, bytearray)):
        return value.hex()
    if hasattr(value, "tolist"):
        return canonical(value.tolist())
    if value is None or isinstance(value, (bool, int, str)):
        return value
    return repr(value)


def _without_wall_time(summary: Any) -> Any:
    if isinstance(summary, dict):
        return {
            k: _without_wall_time(v)
            for k, v in summary.items()
            if k != "realtime_factor" and not k.startswith("solve_ms")
        }
    if isinstance(summary, list):
        return [_without_wall_time(v) for v in summary]
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="steady-drift")
    parser.add_argument("--estimator", default="ekf")
    parser.add_argument("--io", default="frames")
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--faults", default="", help="an [io.faults] table as JSON (frames only)")
    parser.add_argument(
        "--dump", default="", help="also write the canonical records and summary to this JSON file"
    )
    args = parser.parse_args(argv)
    from sim_bridge.experiments.scenarios import scenario_config
    from sttw_stack.app.run import run

    config = scenario_config(args.scenario, duration_s=args.seconds)
    options = dict(config.io.options)
    if args.faults:
        options["faults"] = json.loads(args.faults)
    config = config.replace(
        io=replace(config.io, name=args.io, options=options),
        estimator=replace(config.estimator, name=args.estimator),
    )
    outcome = run(config, confirm_arm=lambda: True)
    records = [[topic, canonical(msg)] for topic, msg in outcome.sink.records]
    blob = json.dumps(
        {"records": records, "summary": _without_wall_time(canonical(outcome.summary))}, sort_keys=True
    )
    if args.dump:
        with open(args.dump, "w", encoding="utf-8") as f:
            f.write(blob)
    print(
        f"{hashlib.sha256(blob.encode()).hexdigest()}  {len(records)} records, {args.scenario} {args.io} "
        f"{args.estimator} {args.seconds:g} s{' faults ' + args.faults if args.faults else ''}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
