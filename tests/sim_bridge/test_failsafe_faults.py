"""The failsafe fault-injection suite through the virtual bike: each fault -> its documented outcome.

In one process, lock-step and deterministic (``[io] backend = "frames"``: real CAN frames on
a python-can ``virtual`` bus, real MAVLink 2 bytes, the real drivers; sim_bridge.experiments.failsafe_suite
holds the cases and their documented outcomes, which docs/deploy.md's table prints); and across
processes for the stack killed with SIGKILL while ``sttw bike`` runs: the emulated ODrive
watchdog must stop the axes.
"""

from __future__ import annotations

import math
import signal
import threading
import time

import pytest

from sim_bridge.experiments.failsafe_suite import CASES, case, check, run_case
from sttw_stack.app.config import shipped_config_text
from sttw_stack.core.msgs import BusVoltage, topic_of
from sttw_stack.telemetry.log_reader import log_info, read_messages
from sttw_stack.telemetry.sinks import Topics

#: ODrive AxisError ESTOP_REQUESTED (firmware 0.5.6)
ESTOP_REQUESTED = 0x4000


#: The ladder's main paths run with the quick suite; the rest (longer runs, or faults the drift
#: rides through) are slow.
QUICK = ("imu-dropout", "imu-nan", "motor-error", "imu-stuck", "mpc-failure", "ctrl-c", "imu-stuck-2")


@pytest.mark.parametrize(
    "name", [c.name if c.name in QUICK else pytest.param(c.name, marks=pytest.mark.slow) for c in CASES]
)
def test_each_fault_ends_as_documented(name, tmp_path):
    c = case(name)
    path = tmp_path / f"{name}.mcap"
    outcome = run_case(c, mcap_path=str(path))
    # the documented outcome: the ladder's step (within its time), recovery or not, axes out of
    # closed loop at the end, a log that holds the run to within 0.5 s
    assert check(c, outcome) == [], (outcome.transitions, outcome.stop_reason)
    states = [m for _, m in read_messages(path, [Topics.FAILSAFE])]
    assert max(s.step for s in states) == outcome.highest_level  # the log shows the ladder as it went
    events = [m for _, m in read_messages(path, [Topics.EVENT]) if m.kind == "failsafe"]
    assert len(events) == len(outcome.transitions)
    if name in ("imu-nan", "imu-nan-2"):
        assert outcome.counters["mavlink_bad_frames"] > 0  # the driver refused the NaN frames
    if c.imus > 1 and "bias" not in name:
        _assert_switched_to_the_other_imu(path, c)


def _assert_switched_to_the_other_imu(path, c) -> None:
    """The log's /health records: the EKF left the failed primary for IMU 1 right after the fault."""
    from sim_bridge.experiments.failsafe_suite import config_for, prearm_lead_s
    from sttw_stack.core.msgs import SourceHealth

    records = [m for _, m in read_messages(path, [topic_of(SourceHealth)]) if m.is_estimators]
    switches = [m for m in records if m.detail.startswith("IMU switch 0 -> 1")]
    fault_ns = int(round((c.fault_at_s + prearm_lead_s(config_for(c))) * 1e9))
    assert len(switches) == 1 and 0 <= switches[0].t_ns - fault_ns <= 60_000_000, [m.detail for m in records]


def test_the_summary_says_which_imu_was_used_when(tmp_path):
    from sim_bridge.experiments.failsafe_suite import config_for, prearm_lead_s
    from sttw_stack.app.run import run

    c = case("imu-stuck-2")
    config = config_for(c, duration_s=1.5, mcap_path=str(tmp_path / "s.mcap"))
    s = run(config, confirm_arm=lambda: True).summary
    fault_s = c.fault_at_s + prearm_lead_s(config)
    first, switch = s["estimator_health"]["imu_selection"]
    assert (first["from"], first["to"], first["t_s"] < fault_s) == (None, 0, True)
    assert (switch["from"], switch["to"]) == (0, 1) and switch["reason"].startswith("stuck")
    assert 0 <= switch["t_s"] - fault_s <= 0.06 and s["survived"]
    # the printed summary says it in one line
    from sttw_stack.app.commands.run import imu_lines

    assert imu_lines(s) == [
        f"imu: IMU 0 from the start; IMU 1 from {switch['t_s']:.3f} s ({switch['reason']})"
    ]
    assert imu_lines({"estimator_health": {"imu_selection": [first]}}) == []  # no switch, no line


#: The two-IMU cases the issue asks to hold over seeds: a stuck, silent or NaN primary in steady drift.
REDUNDANT = ("imu-stuck-2", "imu-silent-2", "imu-nan-2")


@pytest.mark.slow
@pytest.mark.parametrize("name", REDUNDANT)
@pytest.mark.parametrize("seed", range(1, 5))
def test_with_two_imus_the_drift_survives_a_failed_primary_over_seeds(name, seed):
    c = case(name)
    outcome = run_case(c, seed=seed)
    assert check(c, outcome) == [] and outcome.survived, (seed, outcome.transitions, outcome.stop_reason)


def test_an_estop_reaches_every_axis_and_is_reported_with_its_cause(tmp_path):
    c = case("motor-error")
    from sim_bridge.experiments.failsafe_suite import config_for
    from sttw_stack.app.run import run

    outcome = run(config_for(c, duration_s=1.5, mcap_path=str(tmp_path / "m.mcap")), confirm_arm=lambda: True)
    s = outcome.summary
    assert not s["survived"] and s["stop_reason"].startswith("failsafe: Estop (axis/steer")
    assert s["failsafe"]["highest_step"] == "Estop" and "MOTOR_FAILED" in s["failsafe"]["cause"]
    assert s["failsafe"]["transitions"][-1]["to"] == "Estop"
    # the rear axis had no fault of its own: it is stopped by the Estop the stack sent
    assert any("[odrive/rear] estop" in e for e in s["sim_events"])
    # the bus-voltage watchdog's input: every axis answers Get_Bus_Voltage_Current, asked every 0.5 s
    bus = [
        m for _, m in read_messages(tmp_path / "m.mcap", [topic_of(BusVoltage)])
    ]  # sensor topics: in the log
    assert {m.source for m in bus} == {"axis/steer", "axis/rear", "axis/front"}
    assert all(m.voltage_v == pytest.approx(24.0) for m in bus)  # the emulated nodes' vbus
    assert 2 <= len([m for m in bus if m.source == "axis/rear"]) <= 3  # 1.1 s of run at 2 Hz


def _reader(stream, lines: list[tuple[float, str]]) -> threading.Thread:
    def read() -> None:
        for line in iter(stream.readline, ""):
            lines.append((time.monotonic(), line))

    thread = threading.Thread(target=read, daemon=True)
    thread.start()
    return thread


def _wait_for(lines: list[tuple[float, str]], text: str, timeout_s: float) -> float | None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for t, line in list(lines):
            if text in line:
                return t
        time.sleep(0.05)
    return None


@pytest.mark.wall_clock
@pytest.mark.slow
def test_killing_the_stack_lets_the_odrive_watchdog_stop_the_axes(sttw_processes, free_udp_port, tmp_path):
    group, can_port, mav_port = "239.74.163.92", free_udp_port(), free_udp_port()
    log = tmp_path / "killed.mcap"
    text = (
        shipped_config_text("virtual-bike")
        .replace('can_channel = "239.74.163.2"', f'can_channel = "{group}"')
        .replace("can_port = 43113", f"can_port = {can_port}")
        .replace('mavlink = "udpin:127.0.0.1:14550"', f'mavlink = "udpin:127.0.0.1:{mav_port}"')
    )
    # One configuration for both: the bike's emulated ODrives take the stack's [safety] watchdog
    # timeout. 1 s, not 0.5: on a loaded machine the gap from arming to the first setpoint
    # (the first MPC solve) can come near 0.5 s, and this test is about the stack dying later.
    assert "odrive_watchdog_timeout_s = 0.5" in text
    text = text.replace("odrive_watchdog_timeout_s = 0.5", "odrive_watchdog_timeout_s = 1.0")
    text += f'\n[telemetry]\nsinks = ["mcap"]\nmcap_path = "{log}"\n'
    config = tmp_path / "killed.toml"
    config.write_text(text)
    bike = sttw_processes.start(
        "bike",
        "--config",
        str(config),
        "--can-channel",
        group,
        "--can-port",
        str(can_port),
        "--mavlink",
        f"udpout:127.0.0.1:{mav_port}",
        "--duration",
        "120",
    )
    bike_lines: list[tuple[float, str]] = []
    _reader(bike.stderr, bike_lines)
    stack = sttw_processes.start("run", str(config), "--arm", "--duration", "60")
    released = _wait_for(bike_lines, "released", 90.0)
    assert released is not None, "".join(line for _, line in bike_lines)[-3000:]
    time.sleep(1.0)
    assert stack.poll() is None, "the stack ended before it was killed"
    stack.send_signal(signal.SIGKILL)
    killed = time.monotonic()
    stack.wait(timeout=10)
    # the bike's nodes: no frame for the watchdog timeout (1 s) -> WATCHDOG_TIMER_EXPIRED, IDLE
    for axis in ("steer", "rear"):
        expired = _wait_for(bike_lines, f"[odrive/{axis}] watchdog expired: no frame for 1.0 s", 6.0)
        assert expired is not None, "".join(line for _, line in bike_lines)[-3000:]
        # fed until the kill (not tripped early), then stopped within the timeout (plus the
        # real-time bike's own lag on a loaded machine)
        assert 0.9 <= expired - killed <= 2.5, expired - killed
    sttw_processes.stop(bike)
    out = "".join(line for _, line in bike_lines)
    assert "[odrive/steer] state CLOSED_LOOP_CONTROL -> IDLE (watchdog" in out
    assert "[odrive/rear] state CLOSED_LOOP_CONTROL -> IDLE (watchdog" in out
    assert "IDLE (requested)" not in out  # nobody asked for it: the drives stopped on their own
    # the log written until the kill: the stack's clock is its wall clock since it started, so
    # the run's time at the kill is the first command's time plus the wall time since the release
    info = log_info(log)
    first_command = min(t.first_ns for t in info.topics if t.topic == Topics.APPLIED)
    expected_end_ns = first_command + int((killed - released) * 1e9)
    assert expected_end_ns - info.end_ns <= 0.5e9, (expected_end_ns, info.end_ns)


def test_corrupted_frames_are_refused_and_the_first_one_is_a_controlled_stop(tmp_path):
    """5 % of CAN payloads with a byte flipped (both directions): the driver refuses what cannot be
    physical, nothing of it reaches the estimate, and the ladder stops at the first refusal (the
    whole row, to the end of the stop, is the slow parametrised case)."""
    c = case("corruption")
    outcome = run_case(c, duration_s=1.5, mcap_path=str(tmp_path / "c.mcap"))
    assert outcome.counters["bike_frames_corrupted"] > 0 and outcome.counters["can_implausible_frames"] > 0
    first = outcome.transitions[0]
    assert first[2] == "controlled stop" and "implausible axis/" in first[3] and first[0] <= 1.0
    assert not outcome.stop_reason.startswith("fell")
    # every refusal is on /health in the log, with what was wrong and the bound it broke
    refused = [m for _, m in read_messages(tmp_path / "c.mcap", ["/health"]) if m.source == "can"]
    assert len(refused) == outcome.counters["can_implausible_frames"]
    assert all("(plausible" in m.detail or "beyond" in m.detail or "firmware" in m.detail for m in refused)
    # no refused value reached the estimate: the steer estimate stays inside the fork's range
    estimates = [m for _, m in read_messages(tmp_path / "c.mcap", [Topics.ESTIMATE])]
    assert max(abs(e.steer_rad) for e in estimates) < 0.8


@pytest.mark.slow
@pytest.mark.parametrize("seed", [5, 7, 9])
def test_with_corrupted_frames_the_controlled_stop_ends_upright_in_every_seed(seed):
    """The seeds that fell at the end of the stop (7, 9: the exit manoeuvre's fixed gain could not
    right the robot below ~1.5 m/s once corrupted setpoints had kicked the steer) and the one that
    did not arm (5: a garbled Set_Axis_State) end in a complete controlled stop, upright, drives
    idle (seeds 0-10 are measured in docs/deploy.md)."""
    c = case("corruption")
    outcome = run_case(c, seed=seed)
    assert check(c, outcome) == [], (outcome.transitions, outcome.stop_reason)
    assert outcome.stop_reason.startswith("failsafe: controlled stop complete"), outcome.stop_reason
    assert abs(outcome.final_roll_deg) <= 10.0 and outcome.axes_idle


#: One IMU that fails for good: no roll measurement is left; the free-steer exit must end at rest, upright.
ONE_IMU = ("imu-stuck-1", "imu-silent-1", "imu-nan-1")


@pytest.mark.slow
@pytest.mark.parametrize("name", ONE_IMU)
@pytest.mark.parametrize("seed", [1, 3, 9])
def test_with_one_imu_that_fails_the_free_steer_stop_ends_at_rest_upright_over_seeds(name, seed):
    # seeds 3 and 9 fell (silent) when the IMU's stop waited for stale_stop_s (0.5 s of open-loop hold);
    # every seed fell after the stop when it ended at 1.5 m/s, the drives idle (about 2.6 s later)
    c = case(name)
    outcome = run_case(c, seed=seed)
    assert check(c, outcome) == [], (seed, outcome.transitions, outcome.stop_reason, outcome.rest_fell)
    # braked to rest: the stop is complete at walking pace at most, and the bike, drives idle on its
    # stand, is still upright and at rest the case's rest_s later
    assert outcome.stop_reason.startswith("failsafe: controlled stop complete")
    assert outcome.final_speed_m_s < 0.2 and abs(outcome.final_roll_deg) <= 10.0
    assert c.rest_s > 0 and outcome.rest_end_s - outcome.run_end_s == pytest.approx(c.rest_s, abs=0.03)
    assert not outcome.rest_fell and abs(outcome.rest_roll_deg) <= 10.0 and abs(outcome.rest_speed_m_s) < 0.1


def test_a_one_imu_case_fails_its_check_when_the_bike_falls_or_leans_after_the_stop():
    """The check looks at the bike rest_s after the stop (drives idle), not only at the stop's end."""
    from dataclasses import replace

    from sim_bridge.experiments.failsafe_suite import FaultOutcome, config_for, main, seed_row, table

    c = case("imu-stuck-1")
    assert c.rest_s == 3.0 and config_for(c).io.options["launch_assist_m_s"] == 0.8  # the file's stand
    stopped = FaultOutcome(
        c.name, c.fault, "controlled stop", 3, 0.12, "controlled stop",
        "failsafe: controlled stop complete (imu stuck)", False, False, {"steer": 1, "rear": 1}, True,
        21.3, -0.2, 0.02, 8.18, 8.18, rest_roll_deg=-0.1, rest_speed_m_s=0.01, rest_end_s=11.18,
    )  # fmt: skip
    assert check(c, stopped) == []
    down = "fell: |roll| 63.0 deg at t = 9.00 s"
    fell = replace(stopped, rest_fell=down, rest_roll_deg=63.0, rest_end_s=9.0)
    assert check(c, fell) == [
        f"documented to stay upright for 3 s after the stop (drives idle, |roll| within 10 deg); {down}"
    ]
    row = "| -0.2 deg, 0.02 m/s; 0.8 s later: fell: \\|roll\\| 63.0 deg at t = 9.00 s, 63.0 deg, 0.01 m/s |"
    assert table([fell]).endswith(row)  # the bars of |roll| escaped: they must not split the cell
    leaning = replace(stopped, rest_roll_deg=-15.2)
    assert check(c, leaning)[0].endswith("-15.2 deg at 11.18 s")
    assert check(c, replace(stopped, rest_roll_deg=math.nan, rest_end_s=math.nan))  # not watched: not upright
    # the row over seeds: as documented in 1 of 2, the other's problem named, bars escaped
    row = seed_row(c, [(0, stopped), (4, fell)])
    assert row.startswith(f"| {c.fault} | controlled stop | 1 of 2 | seed 4: documented to stay upright")
    assert "\\|roll\\| 63.0 deg" in row and row.endswith("| 0.12 s | 21.3 deg | 0.1 deg |")
    with pytest.raises(SystemExit) as exit_:
        main(["--rest", "-1"])
    assert exit_.value.code == 2


@pytest.mark.slow
def test_the_free_steer_exit_is_a_health_record_an_event_and_a_summary_line(tmp_path):
    from sim_bridge.experiments.failsafe_suite import config_for
    from sttw_stack.app.run import run
    from sttw_stack.core.msgs import SourceHealth

    c = case("imu-stuck-1")
    path = tmp_path / "one.mcap"
    s = run(config_for(c, duration_s=c.duration_s, mcap_path=str(path)), confirm_arm=lambda: True).summary
    assert s["failsafe"]["exit"].startswith("no trusted roll measurement (the only IMU stuck or silent)")
    assert s["stop_reason"].startswith("failsafe: controlled stop complete")
    records = [m for _, m in read_messages(path, [topic_of(SourceHealth)]) if m.source == "failsafe/exit"]
    assert len(records) == 1 and not records[0].ok and "free-steer exit" in records[0].detail
    events = [m for _, m in read_messages(path, [Topics.EVENT]) if "free-steer exit" in m.detail]
    assert len(events) == 1


def test_the_seed_flags_take_ranges_and_lists_and_refuse_the_rest_in_one_line(capsys):
    """Every seed-sweeping command shares one parser (``sttw_stack.app.cli.seeds``): ranges with both
    ends in, lists, both mixed; a bad text is argparse's one-line error naming the flag, exit 2."""
    import argparse

    from sim_bridge.experiments.failsafe_suite import main
    from sttw_stack.app.cli import seeds

    assert seeds("0-3") == [0, 1, 2, 3] and seeds("4,7,9") == [4, 7, 9] and seeds("1-2,5") == [1, 2, 5]
    assert seeds("6") == [6]
    for bad in ("", "a-b", "3-1", "-1", "1,,2"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected seeds as 0-9"):
            seeds(bad)
    with pytest.raises(SystemExit) as exit_:
        main(["--seeds", "0-x"])
    assert exit_.value.code == 2
    assert (
        "argument --seeds: expected seeds as 0-9, 0,3,5 or 1-3,7 (each >= 0), got '0-x'"
        in capsys.readouterr().err
    )


@pytest.mark.slow
@pytest.mark.parametrize("name", ["silent-node", "corruption"])
def test_the_controlled_stop_on_a_roll_does_not_chatter_down_to_rest(name, tmp_path):
    """The stop that balances on the roll down to rest (issue 21, item 5's bar for an exit manoeuvre's
    steer: ripple at most 1 rad/s RMS, the applied steer rate about its 0.1 s moving mean, here from the
    stop's start to its end). Measured (seeds 0-2): with the balance law's gain growing as (14 /
    |omega_r|)^2 without a cap and its time constant 0.05 s, 1.2-1.6 rad/s, and +-6 rad/s below 8 rad/s
    of rear wheel speed on the stand; with the cap at 3 and 0.1 s, 0.03-0.65."""
    from .test_exit_steer_ripple import RIPPLE_MAX_RAD_S, steer_rate_ripple

    c = case(name)
    path = tmp_path / f"{name}.mcap"
    outcome = run_case(c, mcap_path=str(path))
    assert check(c, outcome) == [], (outcome.transitions, outcome.stop_reason)
    stop_s = next(t for t, _, to, _ in outcome.transitions if to == "controlled stop")
    rates = [
        m.steer_rate_rad_s
        for _, m in read_messages(path, [Topics.APPLIED])
        if stop_s <= m.t_ns / 1e9 <= outcome.run_end_s
    ]
    assert len(rates) > 100  # the stop to rest: 3-5 s of periods
    assert steer_rate_ripple(rates) <= RIPPLE_MAX_RAD_S
