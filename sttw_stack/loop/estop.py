"""Emergency stop: Ctrl-C, SIGTERM or a key at the terminal send Estop to every drive at once.

An :class:`EstopSwitch` is handed to :func:`sttw_stack.app.run.run`; the run attaches its open
I/O to it and ends its loop through it. :meth:`EstopSwitch.trigger` (called from a signal
handler, or from the key reader's thread):

1. sends Estop to every drive immediately (``io.estop()``: one frame per ODrive axis; it
   latches ESTOP_REQUESTED and the axis goes IDLE), so the drives stop within microseconds
   of the request, well inside one control period, whatever the main thread is doing;
2. records the reason (the first one wins);
3. while the control loop runs: nothing more. The loop's stop condition
   (:meth:`EstopSwitch.stop_reason`) ends it at the end of the current period, so the loop's
   ``finally`` (``io.safe_stop()``), its "stop" event and the telemetry sinks finish normally:
   the MCAP log is closed cleanly, with the reason in it. Before the loop (building,
   pre-arm, arming) it raises :class:`EmergencyStop` in the main thread, which the build's
   own ``except``/``finally`` turn into a safe stop and a closed I/O. After the loop
   (closing the logs) it only sends Estop again: nothing interrupts a log being finished.

The loop's ``finally`` on an ordinary exception or the end of a run is a *safe stop* (every
axis to IDLE, nothing latched), not an Estop: both leave the motors unpowered, but an Estop
latches an error that needs Clear_Errors before the next arming, which is right for a
person's emergency and wrong for, say, a configuration error found mid-run.

:func:`estop_signals` installs the SIGINT / SIGTERM handlers for the length of a ``with``
block and restores the previous ones. :class:`KeyReader` reads single keys from a terminal
(cbreak mode, restored afterwards) while the loop runs.
"""

from __future__ import annotations

import _thread
import contextlib
import os
import select
import signal
import threading
from collections.abc import Iterator
from typing import Any

from sttw_stack.loop.interfaces import VehicleIO


class EmergencyStop(BaseException):
    """An emergency stop before or outside the control loop; ``str()`` is the reason.

    A BaseException, like KeyboardInterrupt: no ``except Exception`` on the way may swallow it.
    """


class EstopSwitch:
    """The emergency-stop state of one run (see the module docstring).

    Attributes:
        reason: why the stop was requested ("" until it is).
        sent_to: the drives Estop went to (names), once sent.
        key: the terminal key that triggers it while the loop runs ("" for none).
    """

    def __init__(self, key: str = "", key_fd: int | None = None) -> None:
        self.reason = ""
        self.sent_to: list[str] = []
        self.key = key
        self._key_fd = key_fd
        self._io: VehicleIO | None = None
        self._phase = "before"  # "before" the loop, "loop", "after"
        self._lock = threading.RLock()  # re-entrant: a second signal may arrive inside the first handler

    def attach(self, io: VehicleIO) -> None:
        """The I/O whose drives an Estop goes to (open; attached by the run as soon as it is)."""
        self._io = io

    def trigger(self, reason: str, from_thread: bool = False) -> None:
        """Send Estop to every drive now and end the run (module docstring). Safe to call twice."""
        with self._lock:
            first = not self.reason
            if first:
                self.reason = reason
            io = self._io
        if io is not None:
            io.estop()  # never raises
            if first:
                self.sent_to = list(io.drive_names)
        if self._phase == "before":
            if from_thread:
                _thread.interrupt_main()  # KeyboardInterrupt in the main thread; the reason is kept here
            else:
                raise EmergencyStop(self.reason)

    def stop_reason(self, _result: Any = None) -> str | None:
        """The loop's stop condition: the reason once triggered, else None."""
        return f"emergency stop: {self.reason}" if self.reason else None

    @contextlib.contextmanager
    def running(self) -> Iterator[None]:
        """The loop's span: triggers end the loop instead of raising; the key reader listens."""
        self._phase = "loop"
        reader = KeyReader(self._key_fd, self.key, self) if self.key and self._key_fd is not None else None
        try:
            if reader is not None:
                reader.start()
            yield
        finally:
            self._phase = "after"
            if reader is not None:
                reader.stop()


class KeyReader:
    """Reads single keys from the terminal ``fd`` in a thread; ``key`` triggers ``switch``.

    The terminal is put in cbreak mode (keys arrive one at a time, not echoed; Ctrl-C still
    sends SIGINT) and restored by :meth:`stop`. Any other key is ignored.
    """

    def __init__(self, fd: int, key: str, switch: EstopSwitch) -> None:
        self.fd, self.key, self.switch = fd, key, switch
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sttw-estop-key", daemon=True)
        self._saved: Any = None

    def start(self) -> None:
        import termios
        import tty

        try:
            self._saved = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)
        except termios.error:
            self._saved = None  # not a terminal after all: read what comes anyway
        self._thread.start()

    def _run(self) -> None:
        while not self._done.is_set():
            ready, _, _ = select.select([self.fd], [], [], 0.05)
            if not ready:
                continue
            try:
                data = os.read(self.fd, 64)
            except OSError:
                return
            if not data:
                return
            if self.key.encode() in data:
                self.switch.trigger(f"key {self.key!r} pressed", from_thread=True)

    def stop(self) -> None:
        self._done.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        if self._saved is not None:
            import termios

            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            self._saved = None


@contextlib.contextmanager
def estop_signals(switch: EstopSwitch) -> Iterator[EstopSwitch]:
    """SIGINT and SIGTERM trigger ``switch`` inside the block; the previous handlers come back after."""
    names = {signal.SIGINT: "SIGINT (Ctrl-C)", signal.SIGTERM: "SIGTERM"}
    previous = {}

    def handler(signum: int, _frame: Any) -> None:
        switch.trigger(names.get(signum, f"signal {signum}"))

    for sig in names:
        previous[sig] = signal.signal(sig, handler)
    try:
        yield switch
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
