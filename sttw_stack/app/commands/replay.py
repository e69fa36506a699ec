"""``sttw replay FILE.mcap``: rerun the logged run's estimator and controller on its recorded sensors.

The logged configuration is rebuilt from the log, ``--set TABLE.KEY=VALUE`` overrides are
applied, ``[io]`` becomes the replay of the log (:class:`sttw_stack.app.replay.ReplayIO`) and the
run goes through the composition root (:func:`sttw_stack.app.run.run`). The report compares the
new run's outputs with the log's; a replay is open loop (the recorded vehicle does not react).
"""

from __future__ import annotations

import argparse
import json
import tomllib
from pathlib import Path
from typing import Any

from sttw_stack.app.cli import CliError
from sttw_stack.core.fileio import check_output_path


def parse_set(items: list[str]) -> dict[str, dict[str, Any]]:
    """``["controller.horizon=20", ...]`` -> {"controller": {"horizon": 20}}.

    A value is read as TOML (``[10,300,1,50,0.1]``, ``true``, ``"x"``); a bare word that is
    not TOML (``sensors``) is the string itself. Tables and keys are checked by the
    configuration parser later; here only the ``TABLE.KEY=VALUE`` shape.
    """
    from sttw_stack.app.config import TABLES

    out: dict[str, dict[str, Any]] = {}
    for item in items:
        name, sep, text = item.partition("=")
        table, dot, key = name.strip().partition(".")
        if not sep or not dot or not table or not key or "." in key:
            raise CliError(f"--set {item}: expected TABLE.KEY=VALUE (e.g. controller.horizon=20)")
        if table not in TABLES:
            raise CliError(f"--set {item}: unknown table [{table}] (expected one of {', '.join(TABLES)})")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()  # a bare word: `estimator.name=sensors`
        out.setdefault(table, {})[key] = value
    return out


def plot_replay(log_path: str | Path, sink: Any, path: str | Path) -> None:
    """The log's estimate and command against the replay's, one panel per state and input (PNG, atomic)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from sttw_stack.core.fileio import atomic_write
    from sttw_stack.core.msgs import INPUT_FIELDS, STATE_FIELDS
    from sttw_stack.telemetry import Topics
    from sttw_stack.telemetry.log_reader import read_messages

    old: dict[str, list] = {Topics.ESTIMATE: [], Topics.COMMAND: []}
    for topic, msg in read_messages(log_path, old):
        old[topic].append(msg)
    panels = [(Topics.ESTIMATE, name) for name in STATE_FIELDS] + [
        (Topics.COMMAND, name) for name in INPUT_FIELDS
    ]
    fig, axes = plt.subplots(len(panels), 1, figsize=(10, 1.6 * len(panels)), sharex=True)
    for ax, (topic, name) in zip(axes, panels):
        for msgs, label, style in (
            (old[topic], "log", dict(color="C0", lw=1.4)),
            (sink.messages(topic), "replay", dict(color="C3", lw=1.0, ls="--")),
        ):
            ax.plot(
                np.array([m.t_ns for m in msgs]) / 1e9, [getattr(m, name) for m in msgs], label=label, **style
            )
        ax.set_ylabel(f"{topic}\n{name}", fontsize=7)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="best")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"replay of {Path(log_path).name}: log against replay (open loop)", fontsize=10)
    fig.tight_layout()
    with atomic_write(path, "wb") as handle:
        fig.savefig(handle, format="png", dpi=110)
    plt.close(fig)


def replay_report(
    log_path: str | Path, overrides: dict[str, dict[str, Any]] | None = None, out_log: str | None = None
) -> tuple[dict[str, Any], Any]:
    """Replay ``log_path`` with ``overrides``; (the report, the run's outcome)."""
    from sttw_stack.app.replay import OPEN_LOOP_NOTE, compare, replay_config
    from sttw_stack.app.run import run

    config = replay_config(log_path, overrides, out_log)
    outcome = run(config, confirm_arm=lambda: True)
    counters = outcome.summary.get("io_counters", {})
    report = {
        "log": str(log_path),
        "overrides": overrides or {},
        "open_loop": True,
        "note": OPEN_LOOP_NOTE,
        "periods": counters.get("periods_replayed", 0),
        "messages_replayed": counters.get("messages_replayed", 0),
        "redecoded": "can_frames_redecoded" in counters,
        "io_counters": counters,
        "estimator": config.estimator.name,
        "realtime_factor": outcome.summary.get("realtime_factor"),
        "friction_changes": friction_changes(log_path, outcome.sink),
        **compare(log_path, outcome.sink),
    }
    return report, outcome


def friction_changes(log_path: str | Path, sink: Any) -> dict[str, list[dict[str, Any]]]:
    """The friction changes the recorded estimator detected (the log's ``/health`` records) and those the
    replayed one detected (the replay's): ``{"log": [...], "replay": [...]}``, each ``{"t_s", "detail"}``.

    The logged records are not replayed (sttw_stack.app.replay), so the two lists are the two estimators'.
    """
    from sttw_stack.core.msgs import SourceHealth, topic_of
    from sttw_stack.telemetry.log_reader import read_messages

    topic = topic_of(SourceHealth)

    def listed(records) -> list[dict[str, Any]]:
        return [{"t_s": m.t_ns / 1e9, "detail": m.detail} for m in records if m.is_friction_change]

    return {
        "log": listed(m for _, m in read_messages(log_path, [topic])),
        "replay": listed(sink.messages(topic)),
    }


def _print_report(r: dict[str, Any]) -> None:
    print(
        f"replay of {r['log']}: {r['periods']} periods, {r['messages_replayed']} messages"
        f"{' (raw frames decoded again)' if r['redecoded'] else ''}, estimator {r['estimator']}, "
        f"{r['realtime_factor']:.1f}x real time"
    )
    same = (
        "identical to the log"
        if r["commands_identical"]
        else f"differ from the log from period {r['first_different_command']}"
    )
    print(f"  commands {same}")
    changes = r.get("friction_changes") or {}
    if changes.get("log") or changes.get("replay"):

        def listed(found: list) -> str:
            return f"{len(found)}" + (
                " (" + ", ".join(f"{c['t_s']:.3f} s" for c in found) + ")" if found else ""
            )

        print(
            f"  friction changes detected: log {listed(changes.get('log', []))}, "
            f"replay {listed(changes.get('replay', []))}"
        )
    print(f"  {r['note']}")
    for topic, d in r["differences"].items():
        worst = sorted(d["fields"].items(), key=lambda kv: -kv[1]["max"])[:3]
        text = ", ".join(f"{k} rms {v['rms']:.3g} max {v['max']:.3g}" for k, v in worst)
        print(f"  {topic} ({d['count_replay']} of {d['count_log']}): {text}")


def _cmd_replay(args: argparse.Namespace) -> int:
    from sttw_stack.telemetry.log_reader import log_info

    overrides = parse_set(args.set or [])
    log_info(args.file)  # a missing or non-MCAP file: one line, before anything is built
    plot = check_output_path(args.plot) if args.plot else None
    out_log = None
    if args.log:
        out_log = str(check_output_path(args.log))
        if Path(out_log).resolve() == Path(args.file).resolve():
            raise CliError(f"--log {args.log}: the replay's log must not overwrite the log it replays")
    report, outcome = replay_report(args.file, overrides, out_log)
    if plot:
        plot_replay(args.file, outcome.sink, plot)
    if args.json:
        print(json.dumps(report))
    else:
        _print_report(report)
        if plot:
            print(f"wrote {plot}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``replay`` command."""
    parser = subparsers.add_parser(
        "replay",
        help="rerun a logged run's estimator and controller on its recorded sensors (open loop)",
        description="Rebuild the run configuration from FILE.mcap, apply --set overrides, replay the "
        "recorded sensor messages period by period (raw CAN/MAVLink frames decoded again by the drivers when "
        "the log has them; --set io.redecode=false replays the decoded messages instead) and compare "
        "the new estimate, reference and commands with the log. Open loop: the recorded vehicle does "
        "not react. Exit 2 for a missing log, a log without its configuration or a bad --set.",
    )
    parser.add_argument("file", metavar="FILE.mcap")
    parser.add_argument(
        "--set",
        action="append",
        metavar="TABLE.KEY=VALUE",
        help="override a key of the logged configuration, value as TOML "
        "(controller.q_diag=[10,300,1,50,0.1], estimator.name=sensors); repeatable",
    )
    parser.add_argument(
        "--log", metavar="OUT.mcap", default=None, help="log the replay itself to an MCAP file"
    )
    parser.add_argument(
        "--plot", metavar="FILE.png", default=None, help="the log's estimate and command against the replay's"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON report")
    parser.set_defaults(func=_cmd_replay)
