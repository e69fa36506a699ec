"""The pre-arm checks of a HardwareIO: what must hold before any axis is put in closed loop.

:func:`hardware_prearm` listens for ``[safety] prearm_window_s`` (nothing that moves a motor
is sent: RTR requests for the bus voltage only), handing every frame it reads to
``on_frame`` (the run layer runs the configured estimator on them), and reports, each with a
one-line detail:

- per configured axis (the bring-up check's own tests, :func:`drivers.bringup.listening.axis_checks`):
  ``NAME: heartbeat`` (present, >= 5 Hz), ``NAME: state`` (no axis error bits, no
  motor/encoder/controller error flag), ``NAME: encoder`` (>= 50 Hz), ``NAME: bus voltage``
  (answered and above ``[safety] min_bus_voltage_v``: unlike ``sttw check``, no answer fails);
- the IMU (:func:`drivers.bringup.listening.imu_checks`): ``imu: heartbeat``, ``imu: HIGHRES_IMU rate`` and
  ``imu: ATTITUDE rate`` within ``[safety] imu_rate_tolerance`` of the requested rates,
  ``imu: signing``, ``imu: gravity`` (only at rest: skipped for the poses "drift" and "any");
- the pose (``[safety] prearm_pose``): "upright" -> ``pose: roll`` (|mean roll| <=
  ``prearm_max_roll_rad``), ``pose: body rates`` (RMS gyro roll and yaw rate <=
  ``prearm_max_rate_rad_s``), ``pose: wheels`` (|mean wheel speed| <= ``prearm_max_wheel_rad_s``);
  "stand" -> the first two (the wheels are free on a stand); "drift" -> the held start
  drift's signs (:func:`drivers.bringup.listening.drift_pose_checks`); "any" -> ``pose`` skipped;
- the limits (:func:`limit_checks`, pure configuration): ``limits: steer angle``,
  ``limits: steer rate``, ``limits: rear wheel``;
- ``can: plausibility`` (:func:`plausibility_check`): no decoded value refused by the CAN
  driver's plausibility checks during the window (on a bus with a CRC a refused value means a
  broken node; in the run the first one asks for a controlled stop, so arming on such a bus
  would only stop again).

The estimator's own check (``estimator``) is added by the run layer (it owns the estimator).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from drivers.bringup.listening import (
    ListenedVehicle,
    Window,
    ask_bus_voltage,
    axis_checks,
    drift_pose_checks,
    imu_checks,
    listen,
    mean_or_nan,
    skip_gravity,
)
from drivers.odrive.axis import AxisConfig
from drivers.odrive.cansimple import CMD_MASK, Cmd
from sttw_stack.core.checks import CheckReport
from sttw_stack.core.msgs import CanFrame, SourceHealth
from sttw_stack.loop.interfaces import PrearmSpec

#: How often a bus-voltage request is repeated to a node that has not answered (ns of the I/O clock).
_REASK_NS = 100_000_000
#: What ``prearm_pose = "auto"`` means for a HardwareIO: nothing is known about the robot's
#: start, so the conservative pose (standing still, upright).
DEFAULT_POSE = "upright"


def hardware_prearm(
    hw: ListenedVehicle,
    spec: PrearmSpec,
    *,
    on_frame: Callable[[Any], None] | None = None,
    wait: Callable[[], None] | None = None,
    pose: str | None = None,
) -> CheckReport:
    """Listen ``spec.safety.prearm_window_s`` on ``hw`` (open, not armed) and check it (module docstring).

    Args:
        hw: the open HardwareIO.
        spec: what to compare with (``[safety]``, the MPC's bounds, the targets).
        on_frame: sees every SensorFrame read during the window.
        wait: called between reads (an in-process simulator advances itself there).
        pose: the pose to expect when ``[safety] prearm_pose`` is "auto" (default "upright").
    """
    safety = spec.safety
    expected = safety.prearm_pose if safety.prearm_pose != "auto" else (pose or DEFAULT_POSE)
    # Empty the receive queue first: while the MPC was built nobody read the bus, and a full
    # socket buffer (~256 frames on udp_multicast) would drop the bus-voltage answers; and in
    # lock-step the clock must stand at the vehicle's present before the window opens on it
    # (HardwareIO.catch_up: the buffers lost the seconds after their oldest frames).
    stale = hw.catch_up()
    # Those frames sat in the queue (catch_up judged none against the one before it): count only
    # the window's refusals as evidence of a corrupting node.
    seen = [m for m in stale if not _is_refusal(m)]
    asked_ns = [hw.clock.now_ns()]

    def each_frame(frame: Any) -> None:
        seen.extend(frame.messages)
        if on_frame is not None:
            on_frame(frame)
        # A request or its answer can be lost (a lossy bus): ask again, every 0.1 s, those still silent.
        if hw.clock.now_ns() - asked_ns[0] >= _REASK_NS:
            asked_ns[0] = hw.clock.now_ns()
            for cfg in hw.axis_configs:
                if hw.axes.axes[cfg.name].last_bus is None:
                    hw.can.send(hw.axes.axes[cfg.name].request_frame(Cmd.GET_BUS_VOLTAGE_CURRENT))

    window = listen(
        hw, safety.prearm_window_s, wait, on_start=lambda: ask_bus_voltage(hw), on_frame=each_frame
    )
    # Each axis' last heartbeat (its raw frame and what it decoded to) goes to the run's first
    # read: the log then starts from the drivers' state (a replay that redecodes it decodes the
    # same axis states), without handing the estimator a second of pre-run samples.
    hw.hold(_last_heartbeats(seen))
    report = CheckReport()
    axis_checks(report, hw, window, safety.min_bus_voltage_v, require_bus_voltage=True)
    imu_checks(report, hw, window, safety.imu_rate_tolerance)
    if expected in ("drift", "any"):
        skip_gravity(report, f"not at rest (prearm_pose {expected!r})")
    pose_checks(report, hw, window, spec, expected)
    limit_checks(report, hw.axis_configs, spec)
    plausibility_check(report, seen)
    return report


def _is_refusal(msg: Any) -> bool:
    return isinstance(msg, SourceHealth) and msg.is_refused_value


def plausibility_check(report: CheckReport, messages: list[Any]) -> None:
    """``can: plausibility``: fails when the window holds a CAN value refused as implausible
    (:attr:`SourceHealth.is_refused_value` records), naming how many and the first one."""
    refused = [m for m in messages if _is_refusal(m)]
    if refused:
        report.add(
            "can: plausibility",
            False,
            f"{len(refused)} decoded value(s) refused as implausible (a node corrupting frames?); first: "
            f"{refused[0].detail}",
        )
    else:
        report.add("can: plausibility", True, "no decoded value refused")


def _last_heartbeats(messages: list[Any]) -> list[Any]:
    """Per axis, its last heartbeat: the received CanFrame and the SourceHealth decoded from it, in order."""
    last: dict[str, tuple[Any, Any]] = {}
    raw = None
    for msg in messages:
        if isinstance(msg, CanFrame) and msg.direction == "rx":
            raw = msg
        elif (
            isinstance(msg, SourceHealth)
            and msg.source.startswith("axis/")
            and not msg.detail.startswith("silent:")
        ):
            if raw is not None and raw.t_ns == msg.t_ns and raw.arbitration_id & CMD_MASK == Cmd.HEARTBEAT:
                last[msg.source] = (raw, msg)
    return [m for pair in last.values() for m in pair]


def _rms(values: list[float]) -> float:
    return math.sqrt(sum(v * v for v in values) / len(values)) if values else math.nan


def pose_checks(report: CheckReport, hw: ListenedVehicle, w: Window, spec: PrearmSpec, pose: str) -> None:
    """The ``pose: ...`` checks for ``pose`` ("upright", "stand", "drift", "any"; see the module
    docstring)."""
    safety = spec.safety
    if pose == "any":
        report.add("pose", None, '[safety] prearm_pose = "any": the pose is not checked')
        return
    if pose == "drift":
        drift_pose_checks(report, hw, w, spec.yaw_rate_target_rad_s)
        return
    where = f"[safety] prearm_pose = {pose!r}"
    roll = mean_or_nan([a.roll_rad for a in w.attitude])
    limit = safety.prearm_max_roll_rad
    report.add(
        "pose: roll",
        bool(w.attitude) and abs(roll) <= limit,
        f"roll {math.degrees(roll):+.1f} deg (pass |roll| <= {math.degrees(limit):.1f} deg, {where}: "
        f"tilted, stand it up or hold it upright)"
        if w.attitude and abs(roll) > limit
        else f"roll {math.degrees(roll):+.1f} deg (pass |roll| <= {math.degrees(limit):.1f} deg)"
        if w.attitude
        else "no ATTITUDE from the flight controller: roll unknown",
    )
    rates = [(s.gyro_x_rad_s, s.gyro_z_rad_s) for s in w.imu]
    roll_rate, yaw_rate = _rms([r[0] for r in rates]), _rms([r[1] for r in rates])
    moving = max(roll_rate, yaw_rate) > safety.prearm_max_rate_rad_s
    report.add(
        "pose: body rates",
        bool(rates) and not moving,
        f"RMS roll rate {roll_rate:.3f}, yaw rate {yaw_rate:.3f} rad/s (pass <= "
        f"{safety.prearm_max_rate_rad_s:g}{'; the robot is moving: hold it still' if moving else ''})"
        if rates
        else "no HIGHRES_IMU from the flight controller: body rates unknown",
    )
    if pose == "stand":
        report.add("pose: wheels", None, "on a stand the wheels are free: not checked")
        return
    speeds = {
        c.name: mean_or_nan([f.velocity_rad_s for f in w.feedback.get(c.name, [])])
        for c in hw.axis_configs
        if c.control_mode != "position"
    }
    unknown = [n for n, v in speeds.items() if not math.isfinite(v)]
    fast = {n: v for n, v in speeds.items() if math.isfinite(v) and abs(v) > safety.prearm_max_wheel_rad_s}
    text = ", ".join(f"{n} {v:+.2f}" for n, v in speeds.items() if math.isfinite(v))
    report.add(
        "pose: wheels",
        not unknown and not fast,
        f"no encoder estimates from {', '.join(unknown)}: wheel speed unknown"
        if unknown
        else f"{text} rad/s (pass |speed| <= {safety.prearm_max_wheel_rad_s:g}"
        + (
            f"; {', '.join(fast)} turning: stop the wheels, or {where} is not how the robot stands)"
            if fast
            else ")"
        ),
    )


def _axis_for(axes: list[AxisConfig], command_field: str) -> AxisConfig | None:
    return next((a for a in axes if a.commanded and a.command_field == command_field), None)


def limit_checks(report: CheckReport, axes: list[AxisConfig], spec: PrearmSpec) -> None:
    """The configuration's limits against each other (module docstring); nothing is read from the robot.

    - ``limits: steer angle``: the steer axis' ``max_angle_rad`` within the fork's range
      (``[safety] steer_range_rad``), the MPC's steer bound (``[controller] x_min/x_max[0]``)
      within the axis' limit, and every steer target inside the MPC's bound.
    - ``limits: steer rate``, ``limits: rear wheel``: the drive's ``max_velocity_rad_s`` positive
      and at least the MPC's input bound (``[controller] u_min/u_max``): a plan beyond what the
      drive delivers would be clipped on the wire, and the controller would not know.
    """
    mpc = spec.mpc
    steer = _axis_for(axes, "steer_rate_rad_s")
    rear = _axis_for(axes, "rear_wheel_rad_s")
    fork = spec.safety.steer_range_rad
    if steer is None:
        report.add("limits: steer angle", False, "no position axis commands the steer rate ([io.axes])")
    else:
        bound = max(abs(mpc.x_min[0]), abs(mpc.x_max[0]))
        target = max(abs(v) for v in spec.steer_targets_rad)
        problems = []
        if steer.max_angle_rad > fork:
            problems.append(
                f"[io.axes.{steer.name}] max_angle_rad {steer.max_angle_rad:.3f} rad is beyond the fork's "
                f"range ([safety] steer_range_rad {fork:.3f})"
            )
        if bound > steer.max_angle_rad:
            problems.append(
                f"the MPC's steer bound ([controller] x_min/x_max) {bound:.3f} rad is beyond "
                f"[io.axes.{steer.name}] max_angle_rad {steer.max_angle_rad:.3f}"
            )
        if target >= bound:
            problems.append(
                f"the steer target {math.degrees(target):.1f} deg is not inside the MPC's bound "
                f"{math.degrees(bound):.1f} deg"
            )
        report.add(
            "limits: steer angle",
            not problems,
            "; ".join(problems)
            if problems
            else f"target {math.degrees(target):.1f} < MPC {math.degrees(bound):.1f} <= drive "
            f"{math.degrees(steer.max_angle_rad):.1f} <= fork {math.degrees(fork):.1f} deg",
        )
    for label, axis, index, unit in (("steer rate", steer, 0, "rad/s"), ("rear wheel", rear, 1, "rad/s")):
        name = f"limits: {label}"
        if axis is None:
            report.add(name, False, f"no axis commands the {label} ([io.axes])")
            continue
        bound = max(abs(mpc.u_min[index]), abs(mpc.u_max[index]))
        limit = axis.max_velocity_rad_s
        ok = 0 < limit and bound <= limit
        report.add(
            name,
            ok,
            f"MPC bound {bound:g} <= drive limit {limit:g} {unit}"
            if ok
            else f"the MPC's {label} bound ([controller] u_min/u_max) {bound:g} {unit} exceeds "
            f"[io.axes.{axis.name}] max_velocity_rad_s {limit:g}: the drive would clip the plan",
        )
