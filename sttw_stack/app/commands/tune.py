"""``sttw tune``: a grid or random search of ``--set`` values over logs and scenarios, on Ray, ranked by a
cost."""

from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap
import time
from typing import Any

from sttw_stack.app.cli import CliError, finite_float
from sttw_stack.core.fileio import check_output_path

#: Width of the progress bar (characters).
BAR_WIDTH = 30


class Progress:
    """A progress bar on stderr: redrawn in place on a terminal, one line per finished trial otherwise."""

    def __init__(self, cost: str, stream: Any = None) -> None:
        self.cost = cost
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.start = time.perf_counter()
        self.failed = 0

    def __call__(self, done: int, total: int, record: dict[str, Any]) -> None:
        from sttw_stack.app.tune import describe

        self.failed += bool(record["error"])
        elapsed = time.perf_counter() - self.start
        filled = round(BAR_WIDTH * done / total)
        bar = (
            f"[{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {done}/{total} trials, {self.failed} failed, "
            f"{elapsed:.1f} s"
        )
        if self.tty:
            print(f"\rtune {bar}", end="\n" if done == total else "", file=self.stream, flush=True)
            return
        value = record["costs"].get(self.cost, math.nan)
        what = f"error: {record['error']}" if record["error"] else f"{self.cost} {value:.4g}"
        print(
            f"tune {bar}: {record['target']} {describe(record['setting'])}: {what}",
            file=self.stream,
            flush=True,
        )


def print_ranking(ranking: list, cost: str, unit: str, top: int) -> None:
    """The best ``top`` settings as a table: rank, mean cost, the cost on each target, the values."""
    from sttw_stack.app.tune import describe

    if not ranking:
        return
    targets = list(ranking[0].costs)
    head = f"{'rank':>4}  {'mean ' + cost:>{max(14, len(cost) + 5)}}  " + "  ".join(
        f"{t[:18]:>18}" for t in targets
    )
    print(f"ranking by {cost} ({unit}), mean over {len(targets)} target(s); lower is better")
    print(f"{head}  setting")
    width = max(14, len(cost) + 5)
    for row in ranking[:top]:
        mean = f"{row.mean_cost:.5g}" if math.isfinite(row.mean_cost) else "failed"
        per = "  ".join(f"{v:>18.5g}" for v in row.costs.values())
        print(f"{row.rank:>4}  {mean:>{width}}  {per}  {describe(row.setting)}")
        for failure in row.failures:
            print(f"{'':>4}  {'':>{width}}  ! {failure}")
    if len(ranking) > top:
        print(f"  ... {len(ranking) - top} more (see --out)")


def _cmd_tune(args: argparse.Namespace) -> int:
    from sttw_stack.app import tune

    cost = tune.check_cost(args.cost)
    outs = [check_output_path(p) for p in args.out or []]
    for path in outs:
        if path.suffix not in (".csv", ".json"):
            raise CliError(f"--out {path}: expected a .csv or .json file")
    if args.workers < 1:
        raise CliError(f"--workers: expected at least 1 trial at a time, got {args.workers}")
    if args.top < 1:
        raise CliError(f"--top: expected at least 1 row, got {args.top}")
    if args.duration is not None and not args.duration > 0:
        raise CliError(f"--duration: expected a positive number of seconds, got {args.duration:g}")
    settings = tune.build_settings(args.grid or [], args.random or [], args.samples, args.seed)
    targets = tune.targets_from(args.log or [], args.scenario or [], args.duration)
    tune.check_trials(settings, targets)  # every configuration is valid before anything runs
    trials = tune.make_trials(settings, targets)
    compiled = sorted({k for s in settings for k in s} & set(tune.compiled_keys()))
    if compiled:
        print(
            f"tune: {', '.join(compiled)} is compiled into the MPC: each new value compiles it once "
            "(about two minutes, then cached)",
            file=sys.stderr,
        )
    where = (
        "this process"
        if args.serial
        else (args.address or f"a local Ray instance ({args.workers} workers, 127.0.0.1)")
    )
    print(
        f"tune: {len(settings)} settings x {len(targets)} targets = {len(trials)} trials on {where}",
        file=sys.stderr,
    )
    progress = Progress(cost.name)
    start = time.perf_counter()
    if args.serial:
        records = tune.run_serial(trials, progress)
    else:
        records = tune.run_on_ray(trials, args.workers, args.address, progress)
    wall = time.perf_counter() - start
    ranking = tune.rank(records, cost.name)
    extra = {
        "targets": [{"kind": t.kind, "name": t.name, "label": t.label} for t in targets],
        "settings": len(settings),
        "trials_failed": sum(bool(r["error"]) for r in records),
        "wall_s": wall,
        "backend": "serial" if args.serial else "ray",
        "workers": 1 if args.serial else args.workers,
    }
    for path in outs:
        tune.write_results(path, records, ranking, cost.name, extra)
    if args.json:
        print(json.dumps(tune.results_document(records, ranking, cost.name, extra)))
    else:
        print_ranking(ranking, cost.name, cost.unit, args.top)
        print(f"{len(trials)} trials in {wall:.1f} s ({extra['trials_failed']} failed)")
        for path in outs:
            print(f"wrote {path}")
    return 0 if any(math.isfinite(r.mean_cost) for r in ranking) else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``tune`` command."""
    from sttw_stack.app.tune import COSTS, compiled_keys, solver_option_keys

    costs = "; ".join(f"{c.name} ({c.unit}): {c.help}" for c in COSTS.values())
    paragraphs = [
        (
            "",
            "Try every setting of a search space on every target and rank the settings by the mean of a "
            "named cost over the targets.",
        ),
        (
            "targets: ",
            "--log FILE.mcap (the log is replayed with the setting: open loop, it scores what the "
            "estimator/controller compute on the recorded measurements) and/or --scenario NAME|FILE.toml "
            "(a closed-loop run; e.g. seeds x friction x targets: --grid run.seed=0,1,2 --grid io.mu=0.3,0.5 "
            "--grid targets.yaw_rate_rad_s=1.2,1.5)",
        ),
        (
            "space: ",
            "--grid TABLE.KEY=v1,v2,... (product of all grids) and/or --random TABLE.KEY=lo:hi --samples N "
            "--seed S (uniform; integers when both bounds are)",
        ),
        (
            "Ray: ",
            "a local instance on 127.0.0.1 with --workers CPUs (no dashboard, no usage statistics), or "
            "--address HOST:PORT of an existing cluster (its nodes need this project installed; logs are "
            "shipped through Ray's object store)",
        ),
        ("costs: ", costs + "."),
        (
            "",
            "Compiled into the MPC's solver: "
            + ", ".join(compiled_keys())
            + " and controller.model; each new "
            "value compiles it once (about two minutes, then cached). "
            + ", ".join(solver_option_keys())
            + " are the "
            "solver's options: a new solver from the same compiled library, no compile. Its weights and "
            "bounds, controller.mu, the estimator's keys, targets, seeds and friction are runtime values and "
            "cost nothing extra. A failed trial is recorded with its error; a setting with a failed trial or "
            "a fall ranks last. Exit 0 when at least one setting has a finite cost, 1 otherwise, 2 for a bad "
            "--grid/--random, an unknown key or cost.",
        ),
    ]
    description = "\n\n".join(
        textwrap.fill(text, width=100, initial_indent=head, subsequent_indent=" " * len(head))
        for head, text in paragraphs
    )
    parser = subparsers.add_parser(
        "tune",
        help=(
            "grid/random search of --set values over logs and scenarios, in parallel on Ray, ranked by a cost"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=description,
    )
    parser.add_argument(
        "--grid",
        action="append",
        metavar="TABLE.KEY=v1,v2,...",
        help="values to try, as TOML (controller.mu=0.3,0.4; controller.q_diag=[10,200,1,50,0.1],"
        "[10,300,1,50,0.1]); repeatable",
    )
    parser.add_argument(
        "--random",
        action="append",
        metavar="TABLE.KEY=lo:hi",
        help="a uniform range to draw --samples values from; repeatable",
    )
    parser.add_argument("--samples", type=int, default=0, metavar="N", help="random draws (with --random)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random draws (default 0)")
    parser.add_argument(
        "--log", action="append", metavar="FILE.mcap", help="a log to replay with each setting; repeatable"
    )
    parser.add_argument(
        "--scenario",
        action="append",
        metavar="NAME|FILE.toml",
        help="a run configuration to run closed loop with each setting; repeatable",
    )
    parser.add_argument(
        "--duration",
        type=finite_float("--duration"),
        default=None,
        metavar="S",
        help="seconds of each scenario run (default: the scenario's); logs are replayed whole",
    )
    parser.add_argument(
        "--cost", default="yaw_rate_rms", metavar="NAME", help="the ranking cost (default yaw_rate_rms)"
    )
    parser.add_argument(
        "--workers", type=int, default=2, help="trials at a time (local Ray: its CPUs; default 2)"
    )
    parser.add_argument(
        "--address", default=None, metavar="HOST:PORT", help="an existing Ray cluster to run on"
    )
    parser.add_argument(
        "--serial", action="store_true", help="run the trials one by one in this process (no Ray)"
    )
    parser.add_argument(
        "--out",
        action="append",
        metavar="FILE.csv|FILE.json",
        help="write the results (CSV: one row per trial; JSON: ranking and trials); repeatable",
    )
    parser.add_argument(
        "--top", type=int, default=10, metavar="N", help="rows of the printed ranking (default 10)"
    )
    parser.add_argument("--json", action="store_true", help="print the results as one JSON object")
    parser.set_defaults(func=_cmd_tune)
