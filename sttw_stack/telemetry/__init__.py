"""Telemetry sinks: every message on the loop's way is written to each sink as (topic, msg).

A sink has ``write(topic, msg)`` and ``close()``. :class:`MemorySink` keeps messages in
memory (tests, summaries, plots); the MCAP (file: :mod:`~sttw_stack.telemetry.mcap_sink`) and
Rerun (file or live: :mod:`~sttw_stack.telemetry.rerun_sink`) sinks implement the same two
methods (docs/telemetry.md).
"""

from sttw_stack.telemetry.sinks import MemorySink, Sink, Topics

__all__ = ["MemorySink", "Sink", "Topics"]
