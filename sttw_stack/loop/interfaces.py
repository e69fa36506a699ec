"""The vehicle I/O interface and the registry of its back-ends.

A :class:`VehicleIO` is where frames come from and commands go to: the real robot (CAN
motor controllers and a MAVLink IMU), the MuJoCo virtual bike, or a recorded log. The
loop only sees this interface. Back-ends are named in :data:`IO_BACKENDS` as
``"module:Class"`` strings (extendable through the ``sttw_stack.loop.interfaces`` entry-point group)
and imported only when created, so ``import sttw_stack`` never needs MuJoCo, python-can
or pymavlink -- the pattern python-can uses for its bus interfaces.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from importlib import metadata
from typing import Any

from sttw_stack.core.checks import CheckReport
from sttw_stack.core.clock import Clock
from sttw_stack.core.msgs import AppliedCommand, GroundTruth, MotorCommand, SensorFrame
from sttw_stack.core.registry import resolve

#: name -> "module:Class" of the built-in back-ends.
IO_BACKENDS: dict[str, str] = {
    "sim": "sim_bridge.plant.sim_io:PlantIO",
    "frames": "sim_bridge.bike.frames_io:FramesIO",
    "hardware": "drivers.hardware_io:HardwareIO",
    "replay": "sttw_stack.app.replay:ReplayIO",
}
ENTRY_POINT_GROUP = "sttw_stack.loop.interfaces"


class VehicleIO(ABC):
    """One vehicle: ``open()``, then ``read()``/``write()`` each control period, ``close()``.

    Contract (tested for every back-end by ``tests/sttw_stack/test_io_contract.py``):
        - ``clock`` is the source's time base; every message it returns is stamped from it.
        - ``read(timeout_s)`` returns every sensor message that arrived since the previous
          ``read()``, oldest first, possibly many per control period (a 1 kHz IMU). It
          waits at most ``timeout_s`` for the first one; with nothing arrived it returns
          an empty frame. Messages are decoded to the precision the wire carries.
        - ``write(cmd)`` sends a command and returns what was applied (an
          :class:`~sttw_stack.core.msgs.AppliedCommand`: after clipping to the actuator limits
          and rounding to the wire's precision). On a lock-step simulator it also advances
          time by one control period.
        - ``safe_stop()`` leaves the vehicle in its safe state (motors stopped or idle); it
          never raises for a connection that is already gone and may be called at any time.
        - ``close()`` is idempotent; the object is a context manager.
        - Ground truth (simulators only) never travels in a :class:`SensorFrame`: it comes
          from :meth:`read_truth` and :meth:`latest_truth`, a side channel that real
          hardware does not have.
    """

    clock: Clock
    #: The finest step the wire carries for (steer rate, rear wheel speed), rad/s: an applied
    #: command is within this of the asked one when no limit clips it (0: exact).
    command_resolution: tuple[float, float] = (0.0, 0.0)
    #: The actuators stay off until :meth:`arm` is called (real drives; a simulator's servos are always on).
    requires_arming: bool = False
    #: Send no command frame at all (``sttw run --dry-run``): ``write`` returns what would have
    #: been applied, ``arm``/``safe_stop``/``estop`` send nothing. Only back-ends with drives have it.
    supports_dry_run: bool = False
    #: CPU time (ns, cumulative) this back-end spent simulating the vehicle inside ``read`` /
    #: ``write``: an in-process simulator's plant and emulated hardware, which a robot does not
    #: run; 0 for a real vehicle. The loop's compute budget keeps it apart from the drivers'.
    simulation_cpu_ns: int = 0

    @abstractmethod
    def open(self) -> None:
        """Connect (or build the simulator); ``read``/``write`` are valid afterwards."""

    @abstractmethod
    def close(self) -> None:
        """Release the connection; safe to call more than once."""

    @abstractmethod
    def read(self, timeout_s: float = 0.0) -> SensorFrame:
        """All sensor messages since the last read, in arrival order, stamped with ``clock``."""

    @abstractmethod
    def write(self, cmd: MotorCommand) -> AppliedCommand:
        """Send ``cmd``; return the command actually applied (clipped to limits)."""

    @abstractmethod
    def safe_stop(self) -> None:
        """Bring the vehicle to its safe state (stop the motors); idempotent, never raises on a lost link."""

    def arm(self, timeout_s: float = 3.0) -> None:
        """Engage the actuators and wait until they confirm it; raises UserError naming what did not answer.

        A back-end that needs no arming (``requires_arming`` False) does nothing.
        """
        return None

    def estop(self) -> None:
        """Emergency stop: every drive stops at once and latches it (real drives: Estop frames).

        Never raises; callable from a signal handler. A back-end without drives does nothing
        (its loop still ends in :meth:`safe_stop`).
        """
        return None

    def prearm(self, config: Any, on_frame: Callable[[SensorFrame], None] | None = None) -> CheckReport:
        """Listen before arming and check the vehicle (``[safety]``; docs/deploy.md): a report.

        Sends nothing that moves an actuator; hands every frame read to ``on_frame``. A
        back-end without drives (``requires_arming`` False) has nothing to check: empty report.
        """
        return CheckReport()

    def confirm_idle(self, timeout_s: float = 1.0) -> dict[str, str]:
        """After :meth:`safe_stop` / :meth:`estop`: drive name -> the state it reports ("IDLE" when stopped).

        Waits at most ``timeout_s`` for the drives to report. A back-end without drives: {}.
        """
        return {}

    def read_truth(self) -> tuple[GroundTruth, ...]:
        """The simulator's ground truth since the last call (empty for real hardware)."""
        return ()

    def latest_truth(self) -> GroundTruth | None:
        """The newest ground truth (None for real hardware), without consuming anything."""
        return None

    def __enter__(self) -> VehicleIO:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class TruthSideChannel:
    """For back-ends that know the true state (simulators, replays of simulator logs): ground
    truth on the side channel, never in a frame (see :class:`VehicleIO`).

    Mix in before :class:`VehicleIO`; call :meth:`record_truth` for each new truth and
    :meth:`clear_truth` on a reset.
    """

    _truths: list[GroundTruth]
    _latest_truth: GroundTruth | None = None

    def record_truth(self, truth: GroundTruth) -> None:
        """Queue ``truth`` for :meth:`read_truth` and make it the latest."""
        if not hasattr(self, "_truths"):
            self._truths = []
        self._truths.append(truth)
        self._latest_truth = truth

    def clear_truth(self) -> None:
        """Forget the queued truth (a reset); the latest stays until a new one is recorded."""
        self._truths = []

    def read_truth(self) -> tuple[GroundTruth, ...]:
        truths, self._truths = tuple(getattr(self, "_truths", ())), []
        return truths

    def latest_truth(self) -> GroundTruth | None:
        return self._latest_truth


def available_backends() -> dict[str, str]:
    """Built-in and entry-point back-ends, name -> "module:Class"."""
    backends = dict(IO_BACKENDS)
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        backends.setdefault(ep.name, ep.value)
    return backends


def create_io(name: str, **kwargs: Any) -> VehicleIO:
    """Instantiate back-end ``name`` with ``kwargs`` (not opened yet)."""
    return resolve(available_backends(), name, "io backend")(**kwargs)
