"""The bring-up check (``sttw check CONFIG.toml``): listen to the robot and say what works.

:func:`run_checks` opens a :class:`~drivers.hardware_io.HardwareIO` from its ``[io]`` table and
the run's facts and only listens: it never arms an axis and never sends a setpoint. What it
does send moves nothing: RTR requests (Get_Bus_Voltage_Current) on CAN, and on MAVLink the
companion heartbeat and the stream-rate requests (MAV_CMD_SET_MESSAGE_INTERVAL) every
HardwareIO sends when it opens.

The checks, each a :class:`CheckResult` (``pass`` / ``fail`` / ``skip``) in a :class:`CheckReport`:

- per configured axis: heartbeat rate (>= 5 Hz; ODrive default 10 Hz), axis state and errors
  (no error bits, no error flags), encoder estimate rate (>= 50 Hz; default 100 Hz), bus
  voltage (Get_Bus_Voltage_Current above a minimum; skipped when a live node does not answer);
- the IMU: the flight controller's HEARTBEAT, HIGHRES_IMU and ATTITUDE rates against the
  requested ones (within 20 %), signing (a configured key: frames arrive signed and
  accepted; no key: "unsigned", reported, not a failure), gravity (the mean specific force
  within 5 % of 9.81 m/s^2 with z negative, FRD: a flipped mounting fails it);
- sign checks a person does by hand (lean right: roll +; bars right: steer +; rear wheel
  forward: rear speed -), offered when ``interactive`` and skipped otherwise;
- ``expect_pose="drift"``: a static sign check against a known pose, the virtual bike held in
  its configured start drift (roll with the yaw-rate target's sign, counter-steer, both
  wheels rolling forward). A wrong ``direction`` in ``[io.axes.NAME]`` fails it.

Time is the HardwareIO's clock (the wall clock on the robot, the bike's in lock-step or in
process); ``wait()`` is called between reads (default: none, the read itself waits), so an
in-process simulator can advance itself there, as with :meth:`HardwareIO.arm`.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Mapping
from typing import Any, TextIO

import can

from drivers.bringup.listening import (
    SIGN_ANGLE_RAD,
    SIGN_WHEEL_RAD_S,
    ask_bus_voltage,
    axis_checks,
    drift_pose_checks,
    imu_checks,
    listen,
    mean_or_nan,
)
from drivers.hardware_io import HardwareIO
from sttw_stack.core.checks import CheckReport, CheckResult, Status  # noqa: F401 -- the report types live in the core
from sttw_stack.core.config import RunFacts
from sttw_stack.core.errors import UserError

#: How long a hand sign check samples after the person pressed Enter (s).
SIGN_SAMPLE_S = 1.0
#: The poses ``expect_pose`` knows.
POSES = ("drift",)


class CheckError(UserError):
    """The check could not start (bad configuration, unreachable bus); one line, exit code 2."""


def _open(io_options: Mapping[str, Any], facts: RunFacts) -> HardwareIO:
    hw = HardwareIO.from_config(io_options, facts)
    try:
        hw.open()
    except UserError:
        raise
    except (OSError, can.CanError) as exc:
        raise CheckError(
            f"cannot open the robot's bus or link ([io] can_interface {hw.options.can_interface!r}, "
            f"can_channel {hw.options.can_channel!r}, mavlink {hw.options.mavlink!r}): "
            f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
        ) from None
    return hw


HAND_CHECKS = (
    ("sign: roll", "Lean the robot RIGHT and hold it, then press Enter", "roll > +3 deg"),
    ("sign: steer", "Turn the handlebars RIGHT and hold them, then press Enter", "steer > +3 deg"),
    (
        "sign: rear wheel",
        "Roll the rear wheel FORWARD by hand and keep it turning, then press Enter",
        "rear speed < -1 rad/s",
    ),
)


def _hand_checks(
    report: CheckReport,
    hw: HardwareIO,
    interactive: bool,
    prompt: Callable[[str], Any],
    wait: Callable[[], None] | None,
) -> None:
    for name, text, rule in HAND_CHECKS:
        if not interactive:
            report.add(name, None, f"needs a person ({rule}): run with --interactive at a terminal")
            continue
        try:
            prompt(f"{text} ({rule}; Ctrl-D skips): ")
        except EOFError:
            report.add(name, None, "skipped by the person")
            continue
        hw.catch_up()  # drop what came while waiting for the person (and, lock-step, re-sync the clock)
        w = listen(hw, SIGN_SAMPLE_S, wait)
        if name == "sign: roll":
            roll = [a.roll_rad for a in w.attitude]
            report.add(
                name,
                bool(roll) and mean_or_nan(roll) > SIGN_ANGLE_RAD,
                f"roll {math.degrees(mean_or_nan(roll)):+.1f} deg ({rule}; else the IMU's mounting or its "
                f"roll sign is wrong)"
                if roll
                else "no ATTITUDE",
            )
        elif name == "sign: steer":
            fb = [f.position_rad for f in w.feedback.get("steer", [])]
            report.add(
                name,
                bool(fb) and mean_or_nan(fb) > SIGN_ANGLE_RAD,
                (
                    f"steer {math.degrees(mean_or_nan(fb)):+.1f} deg ({rule}; else flip [io.axes.steer] "
                    "direction)"
                )
                if fb
                else "no steer encoder estimates",
            )
        else:
            fb = [f.velocity_rad_s for f in w.feedback.get("rear", [])]
            report.add(
                name,
                bool(fb) and min(fb) < -SIGN_WHEEL_RAD_S,
                f"rear speed reached {min(fb):+.2f} rad/s ({rule}; else flip [io.axes.rear] direction)"
                if fb
                else "no rear encoder estimates",
            )


def run_checks(
    io_options: Mapping[str, Any],
    facts: RunFacts,
    duration_s: float = 2.0,
    interactive: bool = False,
    prompt: Callable[[str], Any] = input,
    out: TextIO | None = None,
    *,
    min_bus_voltage_v: float = 10.0,
    expect_pose: str | None = None,
    hardware: HardwareIO | None = None,
    wait: Callable[[], None] | None = None,
) -> CheckReport:
    """Listen to the robot for ``duration_s`` and check what it sends (see the module docstring).

    Args:
        io_options: the ``[io]`` table of ``backend = "hardware"`` (every key but ``backend``).
        facts: the run's facts (the actuators' limits, the period; the first yaw-rate target
            for ``expect_pose="drift"``).
        duration_s: how long to listen (s, on the HardwareIO's clock).
        interactive: offer the hand sign checks (``prompt`` asks the person); else they are skipped.
        prompt: asks the person and waits (``input``); EOFError skips that check.
        out: where progress lines go (default stderr).
        min_bus_voltage_v: the bus-voltage check passes above this (V).
        expect_pose: "drift": also check the signs against the virtual bike's held start drift.
        hardware: an open HardwareIO to use (not closed here); default: opened from ``io_options``.
        wait: called between reads (an in-process simulator advances itself there).

    Raises:
        CheckError: the configuration or the bus cannot be used (one line).
    """
    out = out if out is not None else sys.stderr
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise CheckError(f"duration: expected a positive number of seconds, got {duration_s!r}")
    if expect_pose is not None and expect_pose not in POSES:
        raise CheckError(f"expect_pose: expected one of {', '.join(POSES)}, got {expect_pose!r}")
    hw = hardware if hardware is not None else _open(io_options, facts)
    try:
        print(
            f"sttw check: listening for {duration_s:g} s (nothing is armed, no setpoint is sent)",
            file=out,
            flush=True,
        )
        hw.catch_up()  # measure the vehicle's present, not what queued since the bus was opened
        window = listen(hw, duration_s, wait, on_start=lambda: ask_bus_voltage(hw))
        report = CheckReport()
        axis_checks(report, hw, window, min_bus_voltage_v)
        imu_checks(report, hw, window)
        if expect_pose == "drift":
            drift_pose_checks(report, hw, window, facts.start_target[1])
        _hand_checks(report, hw, interactive, prompt, wait)
        return report
    finally:
        if hardware is None:
            hw.close()
