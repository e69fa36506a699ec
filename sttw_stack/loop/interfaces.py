"""The loop's declared interfaces: :class:`VehicleIO`, :class:`Estimator`, :class:`Controller`, ``Sink``.

Each is an abstract class that declares every method the loop and the composition root call,
with a default for the optional ones (python-can's ``BusABC``): nobody probes an object for
what it has. A :class:`VehicleIO` is where frames come from and commands go to (the robot's
CAN motor controllers and MAVLink IMU, the MuJoCo virtual bike, a recorded log); an
:class:`Estimator` turns frames into a state estimate; a :class:`Controller` turns estimates
into commands; a ``Sink`` takes every message. The last two are declared on the floor of
their implementations and gathered here: the controller's in :mod:`sttw_stack.control.output`
(the controllers sit below the loop), the sinks' in :mod:`sttw_stack.telemetry.sinks` (so does
telemetry). Which implementations exist, and how each is built from its configuration table,
is the application's plug-in table (:mod:`sttw_stack.app.plugins`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from sttw_stack.control.output import Controller, ControllerOutput  # noqa: F401 -- declared beside its output
from sttw_stack.core.checks import CheckReport
from sttw_stack.core.clock import Clock
from sttw_stack.core.config import ConfigError, RunFacts
from sttw_stack.core.msgs import AppliedCommand, GroundTruth, MotorCommand, SensorFrame, StateEstimate
from sttw_stack.core.params import VehicleParams
from sttw_stack.loop.failsafe import SafetyTable
from sttw_stack.telemetry.sinks import Sink  # noqa: F401 -- the sinks' interface, declared in telemetry

if TYPE_CHECKING:
    from sttw_stack.control.mpc.controller import MPCConfig


@dataclass(frozen=True)
class PrearmSpec:
    """What a back-end's pre-arm checks compare the vehicle with (handed over by the run).

    Attributes:
        safety: the ``[safety]`` table (the window, the pose to expect, the limits).
        mpc: the controller's MPC configuration (its steer bound and input bounds must fit the drives).
        steer_targets_rad: every steer target of the schedule (rad): each must lie inside the MPC's bound.
        yaw_rate_target_rad_s: the schedule's first yaw-rate target (rad/s): the signs a held
            start drift must show (0: none to compare with).
    """

    safety: SafetyTable
    mpc: MPCConfig
    steer_targets_rad: tuple[float, ...] = ()
    yaw_rate_target_rad_s: float = 0.0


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
    #: The steer drive can be switched to torque control (:meth:`write_steer_torque`): the controlled
    #: stop's free-steer exit when no roll measurement is left (sttw_stack.loop.failsafe.ExitManoeuvre).
    supports_steer_torque: bool = False
    #: ``sttw run --dry-run`` (set before :meth:`open`, on back-ends with ``supports_dry_run`` only).
    dry_run: bool = False
    #: Where the IMU sits: (ahead of the rear contact, above the ground) with the robot upright, m;
    #: None where the back-end does not know (an estimator then uses its own keys or the model's COM).
    imu_mount_m: tuple[float, float] | None = None
    #: Where its position fixes (:class:`~sttw_stack.core.msgs.PositionFix`) come from: "mocap",
    #: "gnss", or "none" (no pose: a drift stays where it began).
    position_source: str = "none"
    #: That source's own latency (s): how much older a fix's sample is than the transport shows.
    position_latency_s: float = 0.0

    @classmethod
    def from_config(cls, options: Mapping[str, Any], facts: RunFacts) -> VehicleIO:
        """The back-end its own ``[io]`` table (``options``: every key but ``backend``) describes, not opened.

        ``facts``: what it must know of the run beyond that table. It validates its own keys
        (:class:`~sttw_stack.core.config.ConfigError` naming ``[io] KEY``). A back-end that
        cannot be built from a configuration (made in code only) keeps this default, which refuses.
        """
        raise ConfigError(f"[io] backend {cls.__name__}: cannot be built from a configuration")

    @classmethod
    def imu_mount_for(cls, vehicle: VehicleParams) -> tuple[float, float] | None:
        """:attr:`imu_mount_m` of this back-end for ``vehicle``, without building it (a replay of its
        log asks, so the replayed estimator models the same mount); None: not known."""
        return None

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

    def write_steer_torque(self, cmd: MotorCommand, steer_torque_nm: float) -> AppliedCommand:
        """Like :meth:`write`, but the steer in torque control at ``steer_torque_nm`` (N m on the steer
        joint, positive turns it right) instead of following ``cmd.steer_rate_rad_s``; the drive stays
        in torque control for the rest of the run. The applied steer rate is NaN (none is sent). Only
        back-ends with :attr:`supports_steer_torque`."""
        raise NotImplementedError(f"{type(self).__name__} has no steer torque control")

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

    def prearm(self, spec: PrearmSpec, on_frame: Callable[[SensorFrame], None] | None = None) -> CheckReport:
        """Listen before arming and check the vehicle against ``spec`` (docs/deploy.md): a report.

        Sends nothing that moves an actuator; hands every frame read to ``on_frame``. A
        back-end without drives (``requires_arming`` False) has nothing to check: empty report.
        """
        return CheckReport()

    def confirm_idle(self, timeout_s: float = 1.0) -> dict[str, str]:
        """After :meth:`safe_stop` / :meth:`estop`: drive name -> the state it reports ("IDLE" when stopped).

        Waits at most ``timeout_s`` for the drives to report. A back-end without drives: {}.
        """
        return {}

    @property
    def drive_names(self) -> tuple[str, ...]:
        """The drives an :meth:`estop` goes to (their axis names); () for a back-end without drives."""
        return ()

    @property
    def counters(self) -> dict[str, int]:
        """Frames received, bad, sent, dropped on the wire (the summary's ``io_counters``); {} without one."""
        return {}

    @property
    def sim_events(self) -> list[str]:
        """The simulator's own event log, one line each in time order (faults, releases); [] for a robot."""
        return []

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

    _truths: tuple[GroundTruth, ...] = ()
    _latest_truth: GroundTruth | None = None

    def record_truth(self, truth: GroundTruth) -> None:
        """Queue ``truth`` for :meth:`read_truth` and make it the latest."""
        self._truths = (*self._truths, truth)  # one or a few a period: cleared by every read
        self._latest_truth = truth

    def clear_truth(self) -> None:
        """Forget the queued truth (a reset); the latest stays until a new one is recorded."""
        self._truths = ()

    def read_truth(self) -> tuple[GroundTruth, ...]:
        truths, self._truths = self._truths, ()
        return truths

    def latest_truth(self) -> GroundTruth | None:
        return self._latest_truth


class Estimator(ABC):
    """Turns sensor frames (and the commands applied) into a state estimate.

    :meth:`update` is the one method every estimator has; the others default to an estimator
    that keeps no records of its own and listens to nobody.
    """

    @abstractmethod
    def update(self, frame: SensorFrame, applied: AppliedCommand | None) -> StateEstimate | None:
        """The estimate after ``frame``, given the command applied since the previous update
        (None before the first); None while there is not enough data yet."""

    def reset(self) -> None:
        """Forget everything: the next update starts from the prior (the pre-arm window's frames
        are forgotten this way before the run)."""
        return None

    def observe(self, msg: Any) -> None:
        """A message the controller published (the loop hands over every one, after the step):
        the full-run supervisor's phase, say; it applies from the next update. Default: ignored."""
        return None

    def drain_messages(self) -> list[Any]:
        """The estimator's own records since the last call (health records), which the loop
        publishes under their topics; default none."""
        return []

    def health_summary(self) -> dict[str, Any]:
        """The estimator's own record for the run's summary (``estimator_health``); default {}."""
        return {}
