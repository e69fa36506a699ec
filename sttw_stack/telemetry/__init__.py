"""Telemetry sinks: every message on the loop's way is written to each sink as (topic, msg).

A sink has ``write(topic, msg)`` and ``close()``. :class:`MemorySink` keeps messages in
memory (tests, summaries, plots); the Rerun (live) and MCAP (file) sinks come in a later
issue and implement the same two methods, so the loop does not change when they arrive.
"""

from sttw_stack.telemetry.sinks import MemorySink, Sink, Topics

__all__ = ["MemorySink", "Sink", "Topics"]
