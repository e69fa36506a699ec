"""The failsafe fault-injection suite: each fault of the virtual bike -> the ladder's outcome -> when.

Every case runs the shipped ``steady-drift`` scenario through real frames in one process
(``[io] backend = "frames"``: the MuJoCo bike behind emulated ODrives and an emulated flight
controller, the stack behind the real drivers; lock-step, deterministic) with the
``sensors`` estimator, injects its fault at ``fault_at_s`` on the bike's clock and records
what the failsafe ladder (:mod:`sttw_stack.loop.failsafe`) did: the highest step, how long after
the fault it got there, how the run ended, the axes' states at the end, the largest roll
after the fault and how much of the run the MCAP log holds; for a case with ``rest_s`` (the cases that
end in a controlled stop, on the virtual bike's stand), how the bike stood that long after its stop, the
drives idle.

The redundant-IMU cases (``imus = 2``) run the same scenario with the EKF, which votes between the
flight controller's two IMUs (:mod:`estimators.imu_vote`); every other case runs the single-IMU
flight controller it documents (``[io] imus = 1``), the ``-1`` cases with the EKF (the only IMU
fails for good: the controlled stop's free-steer exit, :class:`sttw_stack.loop.failsafe.ExitManoeuvre`).

``python -m sim_bridge.experiments.failsafe_suite`` prints the table of docs/deploy.md (``--json`` for the
rows; ``--case NAME`` for some). The tests (``tests/sim_bridge/test_failsafe_faults.py``)
run the same cases and check each against its documented outcome (:attr:`FaultCase.expect`).
The process-kill case needs two processes and lives in the tests only.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

from sttw_stack.app.config import RunConfig
from sttw_stack.core.msgs import GroundTruth
from sttw_stack.core.params import VehicleParams
from sttw_stack.loop.control_loop import STOP_COMPLETE
from sttw_stack.loop.failsafe import Step

if TYPE_CHECKING:
    from sim_bridge.bike.frames_io import FramesIO

#: The ODrive AxisState numbers the outcome reports (drivers.odrive.cansimple.AxisState).
_IDLE, _CLOSED_LOOP = 1, 8


@dataclass(frozen=True)
class FaultCase:
    """One fault and its documented outcome.

    Attributes:
        name: short name (``--case``).
        fault: what is injected, for the table.
        faults: ``[io.faults]`` keys of the virtual bike.
        controller: ``[controller]`` overrides (the MPC failure hook: a deadline no solve meets).
        safety: ``[safety]`` overrides.
        io: ``[io]`` overrides of the virtual bike and the drivers (e.g. ``{"axes": {"steer":
            {"input_mode": 3}}, "input_filter_bandwidth": 50.0}``).
        interrupt_at_s: raise KeyboardInterrupt (Ctrl-C) in the loop at this bike time.
        fault_at_s: when the fault starts (s from the run's start; config_for moves it past the pre-arm window
            on the bike's clock); frame faults act from 0.
        expect: the highest ladder step the documented outcome allows (and requires, see ``exact``).
        exact: the ladder must reach exactly ``expect`` (False: at most ``expect``).
        within_s: the step must be reached within this long after the fault.
        recovers: the ladder ends at normal (it stepped back down) and the run survives.
        falls: the bike falls before the run ends (measured and documented, not wished away).
        duration_s: bike time the case runs for.
        imus: the flight controller's IMUs (``[io] imus``).
        estimator: the ``[estimator]`` name.
        upright_deg: the run must end in a complete controlled stop with the truth's |roll| within
            this (deg; None: not checked), and, with ``rest_s``, still be within it at the end of the rest.
        rest_s: after a complete controlled stop the bike runs on this long with the drives idle (s of
            bike time; 0: the stop's end is the end), watched for a fall (:func:`rest_after_stop`): a stop
            that ends upright at a speed the robot cannot stay up at is no stop that ends upright.
    """

    name: str
    fault: str
    faults: dict = field(default_factory=dict)
    controller: dict = field(default_factory=dict)
    safety: dict = field(default_factory=dict)
    io: dict = field(default_factory=dict)
    interrupt_at_s: float | None = None
    fault_at_s: float = 1.0
    expect: Step = Step.NORMAL
    exact: bool = True
    within_s: float = math.inf
    recovers: bool = False
    falls: bool = False
    duration_s: float = 3.0
    imus: int = 1
    estimator: str = "sensors"
    upright_deg: float | None = None
    rest_s: float = 0.0


#: How long the cases that end in a controlled stop watch the bike after it, drives idle (s): the free-steer
#: stop that ended upright at 1.5 m/s fell about 2.6 s later, the stop on a roll that ended at 0.82 m/s 0.5 s
#: later.
REST_AFTER_STOP_S = 3.0
#: ... on the virtual bike's stand (the steady-drift file's ``[io] launch_assist_m_s``, the assist:
#: it holds the roll below 0.8 m/s), which stands in for the robot's own at walking pace: nothing balances a
#: bike at rest by steering.

#: What the two-IMU cases' faults hit: the primary (IMU 0, whose lane ATTITUDE is), for the rest of the run.
_PRIMARY = {"imu_index": 0}

#: The suite. Times count from the run's start (after the pre-arm window; see prearm_lead_s).
CASES: tuple[FaultCase, ...] = (
    FaultCase(
        "frame-loss",
        "CAN frame loss 10 % (both directions, from t = 0)",
        {"frame_loss_percent": 10.0},
        fault_at_s=0.0,
        expect=Step.WARN,
        exact=False,
        recovers=True,
    ),
    FaultCase(
        "frame-delay",
        "CAN frames delayed 10 ms (both directions)",
        {"frame_delay_ms": 10.0},
        fault_at_s=0.0,
        expect=Step.WARN,
        exact=False,
        recovers=True,
    ),
    # Both directions: corrupted setpoints reach the drives (a real bus' CRC would refuse them) and act
    # there clamped to the drives' limits, as the firmware does. The driver refuses the implausible
    # values it receives (drivers.odrive.axis.Plausibility); the first one is a controlled stop on the
    # IMU's roll. The case measures the ladder once armed (corrupted arming frames can fail the arming,
    # and the pre-arm checks are skipped: the case is about the run).
    FaultCase(
        "corruption",
        "CAN payload corruption 5 % (one byte flipped, both directions, past the CRC)",
        {"corrupt_percent": 5.0},
        fault_at_s=0.0,
        expect=Step.STOP,
        within_s=1.0,
        duration_s=8.0,
        safety={"prearm": False},
        upright_deg=10.0,
        rest_s=REST_AFTER_STOP_S,
    ),
    FaultCase(
        "silent-node",
        "rear ODrive stops sending at 1 s",
        {"silent_node": "rear", "silent_at_s": 1.0},
        expect=Step.STOP,
        within_s=0.6,
        duration_s=9.0,
        upright_deg=10.0,
        rest_s=REST_AFTER_STOP_S,
    ),
    FaultCase(
        "motor-error",
        "steer motor error (DRV_FAULT) at 1 s",
        {"motor_error_node": "steer", "motor_error_at_s": 1.0},
        expect=Step.ESTOP,
        within_s=0.15,
    ),
    FaultCase(
        "imu-dropout",
        "IMU dropout 200 ms at 1 s",
        {"imu_dropout_at_s": 1.0, "imu_dropout_s": 0.2},
        expect=Step.HOLD,
        within_s=0.15,
        recovers=True,
    ),
    # No trusted roll: the free-steer exit (the steer in torque control on its encoder; with the open-loop
    # release of before, stop_free_steer = false, the unstable drift won and the bike fell at 3.08 s). A
    # roll propagated by the model from the last trusted state was tried too: it leaves the truth within
    # 0.3 s of the stop and the bike fell sooner than open loop (docs/deploy.md).
    FaultCase(
        "imu-stuck",
        "IMU stuck (repeats its last sample) from 1 s",
        {"imu_stuck_at_s": 1.0},
        expect=Step.STOP,
        within_s=0.15,
        duration_s=9.0,
        upright_deg=10.0,
        rest_s=REST_AFTER_STOP_S,
    ),
    # One IMU, EKF, the IMU fails for good at 1 s: no roll measurement is left. The free-steer exit: the
    # counter-steer eased for 0.3 s, then the steer in torque control on its encoder alone while the
    # rear wheel slows to 15 rad/s and is then braked to rest, onto the stand (docs/deploy.md, "One IMU,
    # and it fails").
    FaultCase(
        "imu-stuck-1",
        "1 IMU, EKF: the IMU stuck from 1 s (ATTITUDE with it)",
        {"imu_stuck_at_s": 1.0, **_PRIMARY},
        expect=Step.STOP,
        within_s=0.15,
        estimator="ekf",
        duration_s=9.0,
        upright_deg=10.0,
        rest_s=REST_AFTER_STOP_S,
    ),
    FaultCase(
        "imu-silent-1",
        "1 IMU, EKF: the IMU silent from 1 s (ATTITUDE with it)",
        {"imu_dropout_at_s": 1.0, "imu_dropout_s": 60.0, **_PRIMARY},
        expect=Step.STOP,
        within_s=0.6,
        estimator="ekf",
        duration_s=9.0,
        upright_deg=10.0,
        rest_s=REST_AFTER_STOP_S,
    ),
    FaultCase(
        "imu-nan-1",
        "1 IMU, EKF: the IMU's gyro NaN from 1 s",
        {"imu_nan_at_s": 1.0, "imu_nan_s": 60.0, **_PRIMARY},
        expect=Step.STOP,
        within_s=0.6,
        estimator="ekf",
        duration_s=9.0,
        upright_deg=10.0,
        rest_s=REST_AFTER_STOP_S,
    ),
    FaultCase(
        "gyro-bias",
        "gyro bias step 0.02 rad/s (z) at 1 s",
        {"gyro_bias_step_at_s": 1.0, "gyro_bias_step_rad_s": [0.0, 0.0, 0.02]},
        expect=Step.WARN,
        exact=False,
        recovers=True,
    ),
    # The MAVLink driver refuses non-finite values (bad frames), so the ladder sees a silent IMU.
    FaultCase(
        "imu-nan",
        "HIGHRES_IMU gyro NaN for 100 ms at 1 s",
        {"imu_nan_at_s": 1.0, "imu_nan_s": 0.1},
        expect=Step.WARN,
        within_s=0.07,
        recovers=True,
    ),
    # Two IMUs, the primary fails for good at 1 s: the EKF's vote leaves it (and ATTITUDE, its lane) and
    # the drift goes on on the other IMU, its offset to the first taken out (estimators.imu_vote).
    FaultCase(
        "imu-stuck-2",
        "2 IMUs, EKF: the primary IMU stuck from 1 s (ATTITUDE with it)",
        {"imu_stuck_at_s": 1.0, **_PRIMARY},
        expect=Step.WARN,
        exact=False,
        imus=2,
        estimator="ekf",
    ),
    FaultCase(
        "imu-silent-2",
        "2 IMUs, EKF: the primary IMU silent from 1 s (ATTITUDE with it)",
        {"imu_dropout_at_s": 1.0, "imu_dropout_s": 60.0, **_PRIMARY},
        expect=Step.WARN,
        exact=False,
        imus=2,
        estimator="ekf",
    ),
    FaultCase(
        "imu-nan-2",
        "2 IMUs, EKF: the primary IMU's gyro NaN from 1 s",
        {"imu_nan_at_s": 1.0, "imu_nan_s": 60.0, **_PRIMARY},
        expect=Step.WARN,
        exact=False,
        imus=2,
        estimator="ekf",
    ),
    FaultCase(
        "gyro-bias-2",
        "2 IMUs, EKF: the primary IMU's gyro bias steps 0.02 rad/s (z) at 1 s",
        {"gyro_bias_step_at_s": 1.0, "gyro_bias_step_rad_s": [0.0, 0.0, 0.02], **_PRIMARY},
        expect=Step.WARN,
        exact=False,
        imus=2,
        estimator="ekf",
    ),
    FaultCase(
        "mpc-failure",
        "every MPC solve late (deadline_s = 1 ns, enforced) from the start",
        controller={"enforce_deadline": True, "deadline_s": 1e-9},
        fault_at_s=0.0,
        expect=Step.STOP,
        within_s=1.5,
        duration_s=9.0,
        upright_deg=10.0,
        rest_s=REST_AFTER_STOP_S,
    ),
    FaultCase(
        "ctrl-c",
        "Ctrl-C (KeyboardInterrupt in the loop) at 1 s",
        interrupt_at_s=1.0,
        expect=Step.ESTOP,
        within_s=0.03,
    ),
)


def case(name: str) -> FaultCase:
    """The case called ``name`` (KeyError naming the known ones)."""
    for c in CASES:
        if c.name == name:
            return c
    raise KeyError(f"no fault case {name!r} (known: {', '.join(c.name for c in CASES)})")


@dataclass
class FaultOutcome:
    """What one case did (times in s on the bike's clock unless said otherwise)."""

    name: str
    fault: str
    highest_step: str
    highest_level: int
    reached_after_s: float | None  # from the fault to the highest step
    final_step: str
    stop_reason: str
    survived: bool
    interrupted: bool
    axis_states: dict  # axis -> ODrive AxisState number at the end
    axes_idle: bool  # every commanded axis out of closed loop at the end
    max_roll_after_fault_deg: float
    final_roll_deg: float  # the truth's roll when the run ended
    final_speed_m_s: float  # the rear contact's forward speed when the run ended
    run_end_s: float
    log_end_s: float  # the last message in the MCAP log
    transitions: list = field(default_factory=list)
    counters: dict = field(default_factory=dict)  # the I/O's frame counters (stack and bike side)
    #: after the stop (the case's rest_s, drives idle): how the bike fell ("": it did not, or no rest) ...
    rest_fell: str = ""
    #: ... the truth's roll and forward speed at the rest's end (or the fall), and when that was
    rest_roll_deg: float = math.nan
    rest_speed_m_s: float = math.nan
    rest_end_s: float = math.nan

    @property
    def log_loss_s(self) -> float:
        """How much of the run's end the MCAP log does not hold."""
        return self.run_end_s - self.log_end_s


def prearm_lead_s(config: RunConfig) -> float:
    """How long the bike's clock runs before the loop's first period: the pre-arm checks'
    listening window (the bike's faults are on its clock, sim_bridge.bike.faults; the cases'
    times count from the run's start, so the suite moves them by this)."""
    return config.safety.prearm_window_s if config.safety.prearm else 0.0


def config_for(c: FaultCase, duration_s: float = 3.0, seed: int = 0, mcap_path: str = "") -> RunConfig:
    """The run configuration of case ``c`` (steady-drift over frames with the case's IMUs and estimator,
    an MCAP log if asked)."""
    from sim_bridge.experiments.scenarios import scenario_config

    config = scenario_config(
        "steady-drift", duration_s=duration_s, seed=seed, io="frames", estimator=c.estimator
    )
    io = {**config.io.options, **c.io}
    io["imus"] = c.imus
    lead_s = prearm_lead_s(config)
    io["faults"] = {
        key: value + lead_s if key.endswith("_at_s") else value for key, value in c.faults.items()
    }
    config = config.replace(io=replace(config.io, options=io))
    if c.controller:
        mpc = {k: v for k, v in c.controller.items() if k != "enforce_deadline"}
        config = config.replace(controller_mpc=replace(config.controller_mpc, **mpc))
        if "enforce_deadline" in c.controller:
            config = config.with_overrides(controller__enforce_deadline=c.controller["enforce_deadline"])
    if c.safety:
        config = config.replace(safety=replace(config.safety, **c.safety))
    if mcap_path:
        config = config.replace(telemetry=replace(config.telemetry, sinks=("mcap",), mcap_path=mcap_path))
    return config


def run_case(
    c: FaultCase, duration_s: float | None = None, seed: int = 0, mcap_path: str | None = None
) -> FaultOutcome:
    """Run case ``c`` for ``duration_s`` of bike time (None: the case's) and measure its outcome
    (an MCAP log at ``mcap_path``, or in a temporary folder)."""
    duration_s = c.duration_s if duration_s is None else duration_s
    from sttw_stack.app.run import build_run, survival_check
    from sttw_stack.telemetry.log_reader import log_info
    from sttw_stack.telemetry.sinks import Topics

    with tempfile.TemporaryDirectory() as tmp:
        path = mcap_path or str(Path(tmp) / f"{c.name}.mcap")
        config = config_for(c, duration_s, seed, path)
        parts = build_run(config, confirm_arm=lambda: True)
        loop, io = parts.loop, parts.io
        fell = survival_check(config.vehicle, config.controller_mpc.dt_s)
        lead_s = prearm_lead_s(config)
        interrupt_ns = None if c.interrupt_at_s is None else int(round((c.interrupt_at_s + lead_s) * 1e9))

        def stop(result):
            if interrupt_ns is not None and result.t_ns >= interrupt_ns:
                raise KeyboardInterrupt  # what Ctrl-C raises in the loop's thread
            return fell(result)

        loop.stop = stop
        interrupted = False
        stop_reason = ""
        rest: list = []
        rest_fell = ""
        try:
            try:
                result = loop.run(config.run.duration_s)
                stop_reason = result.stop_reason
            except KeyboardInterrupt:
                interrupted = True
                stop_reason = "interrupted (Ctrl-C)"
            run_end_ns = io.clock.now_ns()
            if c.rest_s and stop_reason.startswith(STOP_COMPLETE):
                rest, rest_fell = rest_after_stop(io, config.vehicle, config.controller_mpc.dt_s, c.rest_s)
        finally:
            bike = io.bike
            counters = dict(io.counters)
            parts.close()
        states = {name: int(node.axis_state) for name, node in bike.nodes.items()}
        commanded = [a.name for a in bike.options.axes if a.commanded]
        fault_ns = int(round((c.fault_at_s + lead_s) * 1e9))
        truths = [t for t in parts.sink.messages(Topics.TRUTH) if t.t_ns >= fault_ns]
        max_roll = max((abs(t.roll_rad) for t in truths), default=math.nan)
        report = loop.ladder.report
        info = log_info(path)
    reached = None if report.highest_t_ns is None else (report.highest_t_ns - fault_ns) / 1e9
    return FaultOutcome(
        c.name,
        c.fault,
        report.highest.label,
        int(report.highest),
        reached,
        loop.ladder.step.label,
        stop_reason,
        not stop_reason,
        interrupted,
        states,
        all(states[a] != _CLOSED_LOOP for a in commanded),
        math.degrees(max_roll),
        math.degrees(truths[-1].roll_rad) if truths else math.nan,
        truths[-1].rear_contact_vx_m_s if truths else math.nan,
        run_end_ns / 1e9,
        info.end_ns / 1e9,
        [(tr.t_ns / 1e9, tr.before.label, tr.after.label, tr.cause) for tr in report.transitions],
        counters,
        rest_fell,
        math.degrees(rest[-1].roll_rad) if rest else math.nan,
        rest[-1].rear_contact_vx_m_s if rest else math.nan,
        rest[-1].t_ns / 1e9 if rest else math.nan,
    )


def rest_after_stop(
    io: FramesIO, vehicle: VehicleParams, period_s: float, rest_s: float
) -> tuple[list[GroundTruth], str]:
    """After the loop's end (its safe stop: the drives idle), run the in-process bike on for ``rest_s``
    (s of its time) one control period (``period_s``) at a time with nobody commanding it, as a robot
    rolls on after its stop; returns the truth of each period and how it fell ("": it did not; the
    loop's own fall check, :func:`~sttw_stack.app.run.truth_fall_check`, up to the fall)."""
    from sttw_stack.app.run import truth_fall_check

    fell = truth_fall_check(vehicle, period_s)
    bike, period_ns = io.bike, int(round(period_s * 1e9))
    end_ns = bike.t_ns + int(round(rest_s * 1e9))
    truths: list[GroundTruth] = []
    while bike.t_ns < end_ns:
        bike.advance_to(bike.t_ns + period_ns)
        truths.append(bike.truth())
        reason = fell(truths[-1])
        if reason:
            return truths, reason
    return truths, ""


def check(c: FaultCase, o: FaultOutcome) -> list[str]:
    """Where outcome ``o`` breaks case ``c``'s documented outcome (empty: it holds)."""
    problems = []
    if c.exact and o.highest_level != int(c.expect):
        problems.append(f"highest step {o.highest_step}, documented {c.expect.label}")
    if not c.exact and o.highest_level > int(c.expect):
        problems.append(f"highest step {o.highest_step}, documented at most {c.expect.label}")
    if (
        o.highest_level
        and c.exact
        and not (o.reached_after_s is not None and o.reached_after_s <= c.within_s)
    ):
        problems.append(
            f"{o.highest_step} {o.reached_after_s} s after the fault, documented within {c.within_s:g} s"
        )
    if c.recovers and (o.final_step != Step.NORMAL.label or not o.survived):
        problems.append(
            f"documented to recover; ended at {o.final_step}: {o.stop_reason or 'ran to the end'}"
        )
    if c.falls != o.stop_reason.startswith("fell"):
        problems.append(
            f"documented {'to fall' if c.falls else 'not to fall'}; ended: "
            f"{o.stop_reason or 'ran to the end'}"
        )
    if "corrupt_percent" not in c.faults and o.counters.get("can_implausible_frames", 0):
        problems.append(
            f"{o.counters['can_implausible_frames']} CAN values refused as implausible on a bus that "
            f"corrupts nothing (a false alarm of the plausibility checks)"
        )
    if c.upright_deg is not None and not (
        o.stop_reason.startswith(STOP_COMPLETE) and abs(o.final_roll_deg) <= c.upright_deg
    ):
        problems.append(
            f"documented to end upright (a complete controlled stop, |roll| within {c.upright_deg:g} deg); "
            f"ended {o.stop_reason or 'ran to the end'} at {o.final_roll_deg:.1f} deg"
        )
    elif (
        c.upright_deg is not None and c.rest_s and (o.rest_fell or not abs(o.rest_roll_deg) <= c.upright_deg)
    ):
        problems.append(
            f"documented to stay upright for {c.rest_s:g} s after the stop (drives idle, |roll| within "
            f"{c.upright_deg:g} deg); {o.rest_fell or f'{o.rest_roll_deg:.1f} deg at {o.rest_end_s:.2f} s'}"
        )
    if not o.axes_idle:
        problems.append(f"axes still in closed loop at the end: {o.axis_states}")
    if o.log_loss_s > 0.5:
        problems.append(f"the MCAP log ends {o.log_loss_s:.3f} s before the run")
    return problems


def table(outcomes: list[FaultOutcome]) -> str:
    """The markdown table of docs/deploy.md: fault -> outcome -> time."""
    lines = [
        "| fault | highest step | reached after the fault | end of the run | run ended at | max roll after "
        "the fault | roll, speed at the end |",
        "|---|---|---|---|---|---|---|",
    ]
    for o in outcomes:
        after = "-" if o.reached_after_s is None or not o.highest_level else f"{o.reached_after_s:.2f} s"
        if o.highest_level and o.final_step == Step.NORMAL.label:
            end = "recovered (back to normal), survived"
        elif o.survived:
            end = "survived"
        else:
            end = o.stop_reason
        end = end.replace("|", "\\|")  # a cell's own bars ("|roll|") must not split it
        rest = ""
        if math.isfinite(o.rest_end_s):  # the bike after the stop, run on with the drives idle
            fell = o.rest_fell.replace("|", "\\|") or "up"
            rest = (
                f"; {o.rest_end_s - o.run_end_s:.1f} s later: {fell}, {o.rest_roll_deg:.1f} deg, "
                f"{o.rest_speed_m_s:.2f} m/s"
            )
        lines.append(
            f"| {o.fault} | {o.highest_step} | {after} | {end} | {o.run_end_s:.2f} s "
            f"| {o.max_roll_after_fault_deg:.1f} deg | {o.final_roll_deg:.1f} deg, "
            f"{o.final_speed_m_s:.2f} m/s{rest} |"
        )
    return "\n".join(lines)


def safety_overrides(parser: argparse.ArgumentParser, flags: list[str]) -> dict:
    """The ``--safety KEY=VALUE`` flags as ``[safety]`` keys, checked by building a FailsafeConfig
    (a bad key or value: the parser's one-line error, exit 2)."""
    from sim_bridge.bike.fault_flags import parse_fault_flag
    from sttw_stack.core.errors import UserError
    from sttw_stack.loop.failsafe import FailsafeConfig

    try:
        safety = dict(parse_fault_flag(flag) for flag in flags)
        FailsafeConfig(**safety)
    except (UserError, TypeError) as exc:
        parser.error(f"--safety: {exc}")
    return safety


def span(values: list[float], spec: str, unit: str) -> str:
    """``"1.2-3.4 deg"`` (``spec`` the number format), one value where they agree, ``"-"`` where there are
    none."""
    if not values:
        return "-"
    low, high = f"{min(values):{spec}}", f"{max(values):{spec}}"
    return f"{low}{unit}" if low == high else f"{low}-{high}{unit}"


def progress_line(c: FaultCase, o: FaultOutcome, problems: list[str], seed: int | None = None) -> str:
    """A run's line on stderr: the case (and seed), its highest step and how it ended, and where that
    breaks the documented outcome (``problems``, :func:`check`)."""
    name = c.name if seed is None else f"{c.name} seed {seed}"
    return f"{name}: {o.highest_step} ({o.stop_reason or 'ran to the end'})" + (
        "" if not problems else " -- NOT AS DOCUMENTED: " + "; ".join(problems)
    )


def seed_row(c: FaultCase, outcomes: list[tuple[int, FaultOutcome]]) -> str:
    """One row of the fault table over seeds: the case's fault, in how many seeds it ended as documented
    (:func:`check`), how the others ended, when its highest step came after the fault, the largest roll
    after the fault and, for a case with a rest, the |roll| at rest."""
    checked = [(seed, o, check(c, o)) for seed, o in outcomes]
    held = [o for _, o, problems in checked if not problems]
    others = "; ".join(
        f"seed {seed}: {'; '.join(problems)}".replace("|", "\\|") for seed, _, problems in checked if problems
    )
    reached = [o.reached_after_s for o in held if o.highest_level and o.reached_after_s is not None]
    rolls = [o.max_roll_after_fault_deg for o in held]
    rest = [abs(o.rest_roll_deg) for o in held if math.isfinite(o.rest_roll_deg)]

    return (
        f"| {c.fault} | {c.expect.label if c.exact else 'at most ' + c.expect.label} | {len(held)} of "
        f"{len(outcomes)} | {others or '-'} | {span(reached, '.2f', ' s')} | {span(rolls, '.1f', ' deg')} "
        f"| {span(rest, '.1f', ' deg')} |"
    )


def seeds_table(chosen: list[FaultCase], seeds: list[int], duration_s: float | None) -> tuple[str, int]:
    """Every case of ``chosen`` over ``seeds``: the markdown table of docs/deploy.md's fault table over
    seeds (a row per case, :func:`seed_row`) and how many runs broke their documented outcome. Prints a
    line per run to stderr as it goes (a case runs 5-15 s of bike time)."""
    lines = [
        "| fault | documented step | as documented, of seeds | the others | step reached after the fault "
        "| max roll after the fault | \\|roll\\| at rest |",
        "|---|---|---|---|---|---|---|",
    ]
    broken = 0
    for c in chosen:
        outcomes = []
        for seed in seeds:
            o = run_case(c, duration_s, seed=seed)
            problems = check(c, o)
            broken += bool(problems)
            print(progress_line(c, o, problems, seed), file=sys.stderr, flush=True)
            outcomes.append((seed, o))
        lines.append(seed_row(c, outcomes))
    return "\n".join(lines), broken


def main(argv: list[str] | None = None) -> int:
    from sttw_stack.app.cli import seeds

    parser = argparse.ArgumentParser(
        prog="python -m sim_bridge.experiments.failsafe_suite", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument(
        "--case", action="append", choices=[c.name for c in CASES], help="run only these cases"
    )
    parser.add_argument(
        "--duration", type=float, default=None, help="bike time per case (s; default: the case's)"
    )
    parser.add_argument(
        "--safety",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a [safety] key in every case (e.g. stop_decel_rad_s2=10); repeatable",
    )
    parser.add_argument(
        "--rest",
        type=float,
        default=None,
        metavar="S",
        help="after a complete controlled stop, run the bike on S s with the drives idle and watch it "
        "(default: the case's rest_s)",
    )
    parser.add_argument(
        "--seeds",
        type=seeds,
        default=None,
        metavar="0-9",
        help="run each case over these seeds (0-9 or 0,3,5) and print a row per case: in how many it "
        "ended as documented (default: seed 0, a row per run)",
    )
    parser.add_argument("--json", action="store_true", help="print the outcomes as JSON lines")
    args = parser.parse_args(argv)
    if args.seeds is not None and args.json:
        parser.error("--json: expected without --seeds (the seeds' table is markdown)")
    safety = safety_overrides(parser, args.safety)
    if args.rest is not None and not (math.isfinite(args.rest) and args.rest >= 0):
        parser.error(f"--rest: expected a time >= 0 (s), got {args.rest!r}")
    chosen = [case(n) for n in args.case] if args.case else list(CASES)
    chosen = [
        replace(c, safety={**c.safety, **safety}, rest_s=c.rest_s if args.rest is None else args.rest)
        for c in chosen
    ]
    if args.seeds is not None:
        text, broken = seeds_table(chosen, args.seeds, args.duration)
        print(text)
        return 1 if broken else 0
    outcomes, failed = [], 0
    for c in chosen:
        o = run_case(c, args.duration)
        outcomes.append(o)
        problems = check(c, o)
        failed += bool(problems)
        if args.json:
            print(json.dumps({**asdict(o), "log_loss_s": o.log_loss_s, "problems": problems}))
        else:
            print(progress_line(c, o, problems), file=sys.stderr)
    if not args.json:
        print(table(outcomes))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
