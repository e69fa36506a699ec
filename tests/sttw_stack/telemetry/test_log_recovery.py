"""A writer killed with SIGKILL loses at most 0.5 s; recovery turns what is left into a complete log."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from sttw_stack.telemetry import log_reader
from sttw_stack.telemetry.log_reader import LogError, log_info, read_messages, recover

ROOT = Path(__file__).resolve().parents[3]

#: The child: 20 messages every 20 ms (a control period's worth), stamped with CLOCK_MONOTONIC,
#: which is the same clock in every process, so the parent can compare with its kill time.
WRITER = textwrap.dedent("""
    import sys, time
    from sttw_stack.core.msgs import StateEstimate
    from sttw_stack.telemetry.mcap_sink import McapSink
    sink = McapSink(sys.argv[1], foxglove=False)  # the run's own messages only: counts compare 1:1
    print("ready", flush=True)
    next_t = time.monotonic()
    while True:
        now = time.monotonic_ns()
        for k in range(20):
            sink.write("/estimate", StateEstimate(now, 0.1 * k, 0.2, 0.3, 0.4, -20.0))
        next_t += 0.02
        time.sleep(max(0.0, next_t - time.monotonic()))
""")


@pytest.mark.wall_clock
def test_a_killed_writer_loses_at_most_half_a_second_and_recovers(tmp_path):
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    child = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, env=env, text=True
    )
    try:
        assert child.stdout.readline().strip() == "ready"  # bounded: the child prints it at once or dies
        started = time.monotonic_ns()
        time.sleep(2.0)
        assert child.poll() is None, "the writer died on its own"
        killed_ns = time.monotonic_ns()
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            os.kill(child.pid, signal.SIGKILL)
            child.wait(timeout=10)
    assert child.returncode == -signal.SIGKILL
    info = log_info(path)
    assert not info.complete and info.message_count > 0
    with pytest.raises(Exception):  # mcap's indexed reader refuses the truncated file ...
        with open(path, "rb") as f:
            list(make_reader(f).iter_messages())
    result = recover(path)  # ... the recovered copy is complete and indexed
    assert result.cut and result.dst == str(tmp_path / "killed.recovered.mcap")
    with open(result.dst, "rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages()]
    assert len(times) == result.messages == info.message_count
    assert started - 1e9 < times[0] and times[-1] >= killed_ns - 0.5e9, (
        f"lost {(killed_ns - times[-1]) / 1e9:.3f} s before the kill"
    )
    recovered = log_info(result.dst)
    assert recovered.complete and recovered.topics[0].count == result.messages
    assert [m.t_ns for _, m in read_messages(result.dst)] == times


def test_recovering_a_complete_log_copies_it_whole(logged_run, tmp_path):
    result = recover(logged_run.mcap, tmp_path / "copy.mcap")
    assert result.cut == ""
    before, after = log_info(logged_run.mcap), log_info(tmp_path / "copy.mcap")
    assert after.complete and after.topics == before.topics and after.metadata == before.metadata


def test_recovery_never_leaves_half_a_file(logged_run, tmp_path, monkeypatch):
    written = 0

    class Failing(log_reader.Writer):
        def add_message(self, *args, **kwargs):
            nonlocal written
            written += 1
            if written > 100:
                raise OSError("disk full")
            super().add_message(*args, **kwargs)

    monkeypatch.setattr(log_reader, "Writer", Failing)
    with pytest.raises(OSError, match="disk full"):
        recover(logged_run.mcap, tmp_path / "out.mcap")
    assert list(tmp_path.iterdir()) == []  # neither the output nor its temporary file


def test_recovery_refuses_to_replace_its_source(logged_run):
    with pytest.raises(LogError, match="must not replace its source"):
        recover(logged_run.mcap, logged_run.mcap)
