"""Fault injection of the virtual bike: the ``[io.faults]`` table and the CAN link impairments.

Keys of ``[io.faults]`` (all optional; times in seconds on the bike's clock, which starts
at 0 when the bike is built and runs while it is held)::

    frame_loss_percent = 0.0      CAN frames dropped, both directions (seeded)
    frame_delay_ms = 0.0          CAN frames delivered this late, both directions
    corrupt_percent = 0.0         CAN frames with one random payload byte flipped (seeded) ...
    corrupt_direction = "both"    ... in "both" directions, only "to_drives" (the setpoints and
                                  requests the drives receive) or only "from_drives" (what they send)
    silent_node = "rear"          an axis ("steer", "rear", "front") that stops sending ...
    silent_at_s = 0.0             ... from this time
    motor_error_node = "steer"    an axis that latches a motor error ...
    motor_error_at_s = 0.0        ... at this time
    motor_error_bits = 8          ... with these MotorError bits (0x8: DRV_FAULT, firmware 0.5.6)
    imu_dropout_at_s = 1.0        the flight controller sends no HIGHRES_IMU/ATTITUDE ...
    imu_dropout_s = 0.2           ... for this long
    imu_stuck_at_s = 1.0          HIGHRES_IMU/ATTITUDE repeat their last values from here on
    imu_nan_at_s = 1.0            HIGHRES_IMU carries NaN gyro rates (valid frames, broken values) ...
    imu_nan_s = 0.1               ... for this long
    gyro_bias_step_at_s = 1.0     the gyro bias jumps ...
    gyro_bias_step_rad_s = [0.0, 0.0, 0.01]   ... by this vector (rad/s, FRD)
    imu_index = 0                 the IMU the imu_* and gyro_bias_step_* faults hit (0: the
                                  primary, whose lane ATTITUDE is; below [io] imus)
    position_silent_at_s = 10.0   the position source ([io] position) sends no fixes ...
    position_silent_s = 2.0       ... for this long (motion capture lost the body, GNSS its signal)
    position_stuck_at_s = 10.0    the position source repeats its last pose from here on (times advance)
    gnss_fix_type_at_s = 10.0     GNSS: the fix type drops ...
    gnss_fix_type = 3             ... to this GPS_FIX_TYPE (3: a plain 3D fix, 5: RTK float), with that
                                  fix's accuracy (sim_bridge.plant.position)
    random_every_s = 0.0          a seeded random schedule of the non-fatal faults, one at a time,
                                  this many seconds apart on average (> 2; 0: none) ...
    random_from_s = 5.0           ... the first no earlier than this ...
    random_kinds = []             ... drawn from these kinds (default: every kind the IMU count
                                  allows; sim_bridge.bike.fault_schedule)

The link impairments act on every frame in both directions, in this order: loss (the
frame vanishes), corruption (one byte of a non-empty payload is XORed with a random
non-zero value; an empty frame such as Estop or an RTR request cannot be corrupted), delay
(the frame is held back; frames never overtake each other, as on a CAN bus).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import can
import numpy as np

from sim_bridge.bike.fault_schedule import MIN_GAP_S, RANDOM_FAULT_KINDS
from sim_bridge.errors import SimConfigError

#: ``corrupt_direction`` values: every frame, the frames the drives receive, the frames they send.
CORRUPT_DIRECTIONS = ("both", "to_drives", "from_drives")
#: Axis names a fault can name.
AXIS_NAMES = ("steer", "rear", "front")
#: ODrive firmware 0.5.6 MotorError DRV_FAULT (Firmware/MotorControl/motor.hpp).
DRV_FAULT = 0x8


class BikeFaultError(SimConfigError):
    """A refused fault setting; the message names the ``[io.faults]`` key."""


def _check_percent(name: str, value: float) -> None:
    if not (math.isfinite(value) and 0.0 <= value <= 100.0):
        raise BikeFaultError(f"{name}: expected a percentage 0..100, got {value!r}")


def _check_time(name: str, value: float | None, positive: bool = False) -> None:
    if value is None:
        return
    if not math.isfinite(value) or value < 0.0 or (positive and value == 0.0):
        raise BikeFaultError(f"{name}: expected a time {'> 0' if positive else '>= 0'} s, got {value!r}")


@dataclass(frozen=True)
class BikeFaults:
    """The ``[io.faults]`` table (see the module docstring); the defaults inject nothing."""

    frame_loss_percent: float = 0.0
    frame_delay_ms: float = 0.0
    corrupt_percent: float = 0.0
    corrupt_direction: str = "both"
    silent_node: str = ""
    silent_at_s: float = 0.0
    motor_error_node: str = ""
    motor_error_at_s: float = 0.0
    motor_error_bits: int = DRV_FAULT
    imu_dropout_at_s: float | None = None
    imu_dropout_s: float = 0.0
    imu_stuck_at_s: float | None = None
    imu_nan_at_s: float | None = None
    imu_nan_s: float = 0.1
    gyro_bias_step_at_s: float | None = None
    gyro_bias_step_rad_s: tuple[float, ...] = (0.0, 0.0, 0.0)
    imu_index: int = 0
    position_silent_at_s: float | None = None
    position_silent_s: float = 0.0
    position_stuck_at_s: float | None = None
    gnss_fix_type_at_s: float | None = None
    gnss_fix_type: int = 3
    random_every_s: float = 0.0
    random_from_s: float = 5.0
    random_kinds: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        every = self.random_every_s
        if not (math.isfinite(every) and (every == 0.0 or every > MIN_GAP_S)):
            raise BikeFaultError(
                f"random_every_s: expected 0 (none) or a mean time between faults above {MIN_GAP_S:g} s, "
                f"got {self.random_every_s!r}"
            )
        unknown = [k for k in self.random_kinds if k not in RANDOM_FAULT_KINDS]
        if unknown:
            raise BikeFaultError(
                f"random_kinds: expected kinds among {', '.join(RANDOM_FAULT_KINDS)}, got {unknown!r}"
            )
        if isinstance(self.imu_index, bool) or not isinstance(self.imu_index, int) or self.imu_index < 0:
            raise BikeFaultError(f"imu_index: expected an IMU index 0, 1 or 2, got {self.imu_index!r}")
        _check_percent("frame_loss_percent", self.frame_loss_percent)
        _check_percent("corrupt_percent", self.corrupt_percent)
        if self.corrupt_direction not in CORRUPT_DIRECTIONS:
            raise BikeFaultError(
                f"corrupt_direction: expected one of {', '.join(CORRUPT_DIRECTIONS)}, got "
                f"{self.corrupt_direction!r}"
            )
        if not (math.isfinite(self.frame_delay_ms) and self.frame_delay_ms >= 0.0):
            raise BikeFaultError(f"frame_delay_ms: expected a delay >= 0 ms, got {self.frame_delay_ms!r}")
        for key in ("silent_node", "motor_error_node"):
            value = getattr(self, key)
            if value not in ("", *AXIS_NAMES):
                raise BikeFaultError(f"{key}: expected one of {', '.join(AXIS_NAMES)}, got {value!r}")
        for key in (
            "silent_at_s",
            "motor_error_at_s",
            "imu_dropout_at_s",
            "imu_stuck_at_s",
            "imu_nan_at_s",
            "gyro_bias_step_at_s",
            "position_silent_at_s",
            "position_stuck_at_s",
            "gnss_fix_type_at_s",
            "random_from_s",
        ):
            _check_time(key, getattr(self, key))
        if self.position_silent_at_s is not None:
            _check_time("position_silent_s", self.position_silent_s, positive=True)
        if isinstance(self.gnss_fix_type, bool) or self.gnss_fix_type not in range(9):
            raise BikeFaultError(
                "gnss_fix_type: expected a GPS_FIX_TYPE 0..8 (3: 3D, 5: RTK float), "
                f"got {self.gnss_fix_type!r}"
            )
        if (
            isinstance(self.motor_error_bits, bool)
            or not isinstance(self.motor_error_bits, int)
            or not 0 < self.motor_error_bits < 1 << 32
        ):
            raise BikeFaultError(
                f"motor_error_bits: expected non-zero u32 MotorError bits, got {self.motor_error_bits!r}"
            )
        if self.imu_dropout_at_s is not None:
            _check_time("imu_dropout_s", self.imu_dropout_s, positive=True)
        if self.imu_nan_at_s is not None:
            _check_time("imu_nan_s", self.imu_nan_s, positive=True)
        bias = self.gyro_bias_step_rad_s
        if len(bias) != 3 or not all(isinstance(b, (int, float)) and math.isfinite(b) for b in bias):
            raise BikeFaultError(
                f"gyro_bias_step_rad_s: expected 3 finite values (rad/s, FRD), got {list(bias)!r}"
            )


class CanImpairment:
    """One direction of the CAN link with loss, corruption and delay (see the module docstring).

    ``offer(msg, t_ns)`` takes a frame at ``t_ns``; ``due(t_ns)`` returns, oldest first, the
    frames to deliver by ``t_ns``. Counters: ``dropped``, ``corrupted``, ``delayed``.
    """

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.loss = 0.0
        self.corrupt = 0.0
        self.delay_ns = 0
        self.dropped = self.corrupted = self.delayed = 0
        self._queue: deque[tuple[int, can.Message]] = deque()

    def offer(self, msg: can.Message, t_ns: int) -> None:
        """Take ``msg`` (modified in place when corrupted) sent or received at ``t_ns``."""
        # Draw only for active impairments: a fault-free link consumes no random numbers.
        if self.loss > 0.0 and self.rng.random() * 100.0 < self.loss:
            self.dropped += 1
            return
        if (
            self.corrupt > 0.0
            and self.rng.random() * 100.0 < self.corrupt
            and msg.dlc > 0
            and not msg.is_remote_frame
        ):
            data = bytearray(msg.data)
            data[int(self.rng.integers(len(data)))] ^= int(self.rng.integers(1, 256))
            msg.data = data
            self.corrupted += 1
        if self.delay_ns > 0:
            self.delayed += 1
        self._queue.append((t_ns + self.delay_ns, msg))

    def due(self, t_ns: int) -> list[can.Message]:
        """The frames whose delivery time is ``<= t_ns``, in the order they were offered."""
        out = []
        queue = self._queue
        while queue and queue[0][0] <= t_ns:
            out.append(queue.popleft()[1])
        return out
