"""``sttw log info|recover|plot FILE``: look into an MCAP log, repair a truncated one, plot the logged run.

``sttw log plot`` rebuilds the run from its log alone (:func:`outcome_from_log`); that needs
the configuration, the summary and the plots, floors above the telemetry, which is why it
lives here on the CLI's floor rather than beside the log reader.

``sttw log plot FILE.mcap --out FILE.png`` draws the same figure a scenario's ``--plot`` draws
(:func:`sttw_stack.app.run_plots.plot_run`), from nothing but the log:

- the messages: :func:`~sttw_stack.telemetry.log_reader.read_messages` into a
  :class:`~sttw_stack.telemetry.MemorySink`, in file order (the loop's order), each under the
  topic it was logged on;
- the configuration: the ``sttw/run`` metadata's ``document``
  (:meth:`~sttw_stack.app.config.RunConfig.to_document`), parsed as a file would be
  (:func:`sttw_stack.app.config.parse_config`); the user's targets come from its
  ``config.targets.schedule()``;
- the summary: :func:`sttw_stack.app.summary.summarise` over the rebuilt sink, like a run's own;
  why the run ended comes from its last ``stop`` loop event. What a log cannot know is left
  out or marked: the wall time (``realtime_factor`` is NaN), the I/O counters, the
  simulator's own event list; ``from_log`` names the file.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from sttw_stack.core.errors import UserError
from sttw_stack.core.fileio import check_output_path
from sttw_stack.telemetry.log_reader import log_info, logged_document, read_messages
from sttw_stack.telemetry.sinks import MemorySink, Topics

#: The ``stop`` event's detail is "<why>; vehicle brought to its safe state"; "<why>" is this for a full run.
DURATION_REACHED = "duration reached"
_SAFE_SUFFIX = "; vehicle brought to its safe state"


def stop_reason(sink: MemorySink) -> str:
    """Why the logged run ended early ("" when it ran its whole duration or the log has no stop event)."""
    stops = [e for e in sink.messages(Topics.EVENT) if e.kind == "stop"]
    if not stops:
        return ""
    why = stops[-1].detail.removesuffix(_SAFE_SUFFIX)
    return "" if why == DURATION_REACHED else why


def outcome_from_log(path: str | Path):
    """The :class:`~sttw_stack.app.run.RunOutcome` of the logged run (see the module docstring)."""
    from sttw_stack.app.config import parse_config
    from sttw_stack.app.run import RunOutcome
    from sttw_stack.app.summary import (
        RunStatistics,
        run_identity,
        steady_state_means,
        steady_state_source,
        summarise,
    )

    document = logged_document(path)  # first: a log without a configuration is refused before reading it all
    config = parse_config(document, str(path))
    sink, stats = MemorySink(), RunStatistics()
    first_ns = last_ns = None
    for topic, msg in read_messages(path):
        sink.write(topic, msg)
        stats.write(topic, msg)
        first_ns = msg.t_ns if first_ns is None else min(first_ns, msg.t_ns)
        last_ns = msg.t_ns if last_ns is None else max(last_ns, msg.t_ns)
    duration_s = (last_ns - first_ns) / 1e9 if first_ns is not None else 0.0
    reason = stop_reason(sink)
    steady = steady_state_means(stats)
    summary = summarise(stats, steady, {}, duration_s, 0.0, reason)
    summary.update(
        {
            **run_identity(config),
            "steady_state_source": steady_state_source(stats),
            "realtime_factor": float("nan"),  # the wall time is not in the log
            "from_log": str(path),
        }
    )
    return RunOutcome(config, summary, sink, config.targets.schedule())


def plot_log(path: str | Path, out: str | Path) -> Any:
    """Draw the logged run's figure (:func:`sttw_stack.app.run_plots.plot_run`) into ``out``; returns the
    outcome."""
    from sttw_stack.app.run_plots import plot_run

    out = check_output_path(out)  # before reading the log: a bad --out costs nothing
    outcome = outcome_from_log(path)
    if not outcome.sink.messages(Topics.TRUTH):
        raise UserError(
            f"{path}: the log has no {Topics.TRUTH} messages (not a simulator run): "
            "the run figure plots the simulator's state against the references"
        )
    plot_run(outcome, out)
    return outcome


def _cmd_info(args: argparse.Namespace) -> int:
    info = log_info(args.file)
    if args.json:
        print(json.dumps(info.to_dict()))
        return 0
    run = info.run
    state = (
        "complete" if info.complete else f"TRUNCATED ({info.cut}); `sttw log recover {info.path}` repairs it"
    )
    print(f"{info.path}: {state}")
    if run:
        print(
            f"  run {run.get('name', '?')} from {run.get('source', '?')}, sttw {run.get('version', '?')}, "
            f"started {run.get('created_utc', '?')}"
        )
    print(
        f"  {info.message_count} messages, {info.duration_s:.3f} s "
        f"(t = {info.start_ns / 1e9:.3f} .. {info.end_ns / 1e9:.3f} s)"
    )
    width = max((len(t.topic) for t in info.topics), default=5)
    for t in info.topics:
        print(f"  {t.topic:<{width}}  {t.count:>8}  {t.rate_hz:9.1f} Hz  {t.schema}")
    return 0


def _cmd_recover(args: argparse.Namespace) -> int:
    from sttw_stack.telemetry.log_reader import recover

    result = recover(args.file, args.out)
    where = "the source was complete" if not result.cut else f"the source ends early: {result.cut}"
    print(f"wrote {result.dst}: {result.messages} messages up to t = {result.end_ns / 1e9:.3f} s ({where})")
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    outcome = plot_log(args.file, args.out)
    print(f"wrote {args.out}: {outcome.name}, {len(outcome.sink.records)} messages from {args.file}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``log`` group (``info``, ``recover``, ``plot``)."""
    parser = subparsers.add_parser(
        "log",
        help="MCAP logs: what a log holds, recovering a truncated one, plotting the logged run",
        description="Look into MCAP logs written by `--log FILE.mcap` (or the [telemetry] mcap sink). "
        "Exit 2 for a missing file or one that is not MCAP.",
    )
    commands = parser.add_subparsers(dest="log_command", metavar="COMMAND", parser_class=type(parser))
    info = commands.add_parser(
        "info", help="topics, message counts, rates, duration and the run's configuration"
    )
    info.add_argument("file", metavar="FILE.mcap")
    info.add_argument(
        "--json", action="store_true", help="print one JSON object (the full configuration included)"
    )
    info.set_defaults(func=_cmd_info)
    rec = commands.add_parser(
        "recover",
        help="rewrite a truncated log (a killed writer) into a complete, indexed one",
        description="Copy every whole chunk of FILE (up to where a killed writer stopped) into a new, "
        "complete log; the output is written whole or not at all.",
    )
    rec.add_argument("file", metavar="FILE.mcap")
    rec.add_argument("--out", metavar="FILE.mcap", default=None, help="output (default: FILE.recovered.mcap)")
    rec.set_defaults(func=_cmd_recover)
    plot = commands.add_parser(
        "plot",
        help="the logged run's figure (states against references and targets), from the log alone",
        description="Draw the figure `sttw sim --scenario ... --plot` draws, rebuilt from FILE: its messages "
        "and the run configuration in its sttw/run metadata (a simulator run's log).",
    )
    plot.add_argument("file", metavar="FILE.mcap")
    plot.add_argument(
        "--out", metavar="FILE.png", required=True, help="the PNG to write (its folder must exist)"
    )
    plot.set_defaults(func=_cmd_plot)
