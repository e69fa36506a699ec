"""A seeded random schedule of the non-fatal faults, one after another, for soaks.

``[io.faults] random_every_s = T`` (``sttw bike --fault random_every_s=20``) makes the virtual bike
inject, from ``random_from_s`` on its clock, one fault at a time drawn from ``random_kinds`` (default:
every kind below); between one fault's end and the next one's start lie :data:`MIN_GAP_S` plus an
exponential wait, T on average, so faults never overlap. Kinds, their
sizes and why each is non-fatal by design (a stack that holds its drift through it is right to):

``frame-loss-burst``
    every CAN frame lost, both directions, for 20-40 ms: a bus-off recovery or a loose connector.
    Shorter than the failsafe's ``stale_warn_s`` (50 ms) at the encoders' 300 Hz.
``imu-dropout``
    one IMU (any, uniformly) sends nothing for 0.1-0.3 s (with two or more the vote switches away;
    with one the failsafe holds, then recovers).
``imu-nan``
    one IMU's HIGHRES_IMU carries NaN gyro rates for 0.05-0.1 s (the driver refuses them: silent).
``gyro-bias-step``
    one IMU's gyro bias steps by 0.01 rad/s on a random axis and back after 5-15 s (the EKF's bias
    states follow it; the suite's 0.02 rad/s step is held).
``imu-stuck``
    one IMU repeats its last sample for 2-10 s, then streams again (needs two IMUs or more: the
    only IMU stuck is not survivable, and the kind is refused for one).

The schedule is a pure function of the seed, the IMU count and the keys: the same seed gives the same
faults at the same bike times (the faults' own randomness, e.g. which frames a loss burst drops,
is none: a burst drops every frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: The kinds the schedule draws from (module docstring), in a fixed order (the draw indexes it).
RANDOM_FAULT_KINDS: tuple[str, ...] = (
    "frame-loss-burst",
    "imu-dropout",
    "imu-nan",
    "gyro-bias-step",
    "imu-stuck",
)
#: The least time between one fault's end and the next one's start (s): longer than the IMU vote's
#: rejoin time (0.5 s) and the EKF's gate recoveries, so each fault meets a healthy stack.
MIN_GAP_S = 2.0
#: Each kind's duration range (s, uniform).
DURATION_S: dict[str, tuple[float, float]] = {
    "frame-loss-burst": (0.02, 0.04),
    "imu-dropout": (0.1, 0.3),
    "imu-nan": (0.05, 0.1),
    "gyro-bias-step": (5.0, 15.0),
    "imu-stuck": (2.0, 10.0),
}
#: The gyro bias step's size (rad/s).
BIAS_STEP_RAD_S = 0.01


@dataclass(frozen=True)
class RandomFault:
    """One drawn fault: ``kind`` on ``imu_index`` (IMU kinds) from ``start_ns`` to ``end_ns`` (bike clock).

    ``bias_rad_s`` is the gyro bias step (3, rad/s, FRD) of a ``gyro-bias-step``, undone at the end.
    """

    kind: str
    start_ns: int
    end_ns: int
    imu_index: int = 0
    bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def describe(self) -> str:
        """One line for the bike's event log."""
        where = "" if self.kind == "frame-loss-burst" else f" on IMU {self.imu_index}"
        return f"random fault {self.kind}{where} for {(self.end_ns - self.start_ns) / 1e9:.3f} s"


class RandomFaultSchedule:
    """The faults one after another (module docstring); :meth:`next_fault` draws the next.

    Args:
        seed: the schedule's own seed (the bike derives it from its seed).
        every_s: the mean time from one fault's end to the next one's start (s, > :data:`MIN_GAP_S`).
        from_s: the first fault starts no earlier than this (s on the bike's clock).
        imus: the flight controller's IMU count (the IMU kinds hit one of them).
        kinds: the kinds to draw from (a subset of :data:`RANDOM_FAULT_KINDS`).

    Raises:
        ValueError: ``imu-stuck`` with one IMU, an unknown kind, or an ``every_s`` not above the gap.
    """

    def __init__(
        self,
        seed: int | list[int],
        every_s: float,
        from_s: float,
        imus: int,
        kinds: tuple[str, ...] = RANDOM_FAULT_KINDS,
    ) -> None:
        unknown = [k for k in kinds if k not in RANDOM_FAULT_KINDS]
        if unknown or not kinds:
            raise ValueError(f"expected kinds among {', '.join(RANDOM_FAULT_KINDS)}, got {list(kinds)!r}")
        if "imu-stuck" in kinds and imus < 2:
            raise ValueError("imu-stuck needs two IMUs or more (the only IMU stuck is fatal)")
        if not (math.isfinite(every_s) and every_s > MIN_GAP_S):
            raise ValueError(f"expected a mean time between faults above {MIN_GAP_S:g} s, got {every_s!r}")
        self._rng = np.random.default_rng(seed)
        self._kinds = tuple(kinds)
        self._imus = imus
        self._mean_wait_s = every_s - MIN_GAP_S
        self._next_start_s = from_s

    def next_fault(self) -> RandomFault:
        """The next fault; it starts after the previous one's end plus the gap."""
        rng = self._rng
        start_s = self._next_start_s + rng.exponential(self._mean_wait_s)
        kind = self._kinds[int(rng.integers(len(self._kinds)))]
        lo, hi = DURATION_S[kind]
        end_s = start_s + rng.uniform(lo, hi)
        imu = int(rng.integers(self._imus))
        bias = (0.0, 0.0, 0.0)
        if kind == "gyro-bias-step":
            axis, sign = int(rng.integers(3)), float(rng.choice((-1.0, 1.0)))
            bias = tuple(sign * BIAS_STEP_RAD_S if i == axis else 0.0 for i in range(3))
        self._next_start_s = end_s + MIN_GAP_S
        return RandomFault(kind, int(round(start_s * 1e9)), int(round(end_s * 1e9)), imu, bias)
