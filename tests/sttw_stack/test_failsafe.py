"""sttw_stack.loop.failsafe: the watchdogs, the ladder's rules, the exit manoeuvre and the [safety] table."""

from __future__ import annotations

import math

import pytest

from sttw_stack.app.config import ConfigError, parse_config
from sttw_stack.core.msgs import (
    AxisFeedback,
    BusVoltage,
    FailsafeState,
    ImuSample,
    SensorFrame,
    SolverStats,
    SourceHealth,
    StateEstimate,
    from_dict,
    to_dict,
    topic_of,
)
from sttw_stack.core.params import VehicleParams
from sttw_stack.loop.failsafe import (
    OVERRUN_FACTOR,
    ExitManoeuvre,
    FailsafeConfig,
    FailsafeConfigError,
    FailsafeLadder,
    Request,
    Step,
)

PERIOD_S = 0.02
MS = 1_000_000


def imu(t_ns: int, gz: float = 0.1) -> ImuSample:
    return ImuSample(t_ns, t_ns, 1, 0.0, 0.0, gz, 0.0, 0.0, -9.81)


def encoder(t_ns: int, axis: str = "steer", position: float = -0.26) -> AxisFeedback:
    return AxisFeedback(t_ns, axis, position, 0.0, 8, 0)


def estimate(t_ns: int, roll: float = 0.3, valid: bool = True) -> StateEstimate:
    return StateEstimate(t_ns, -0.26, roll, 0.0, 1.5, -20.0, valid=valid)


class Feed:
    """Drive a ladder period by period with real messages on a 20 ms clock."""

    def __init__(self, config: FailsafeConfig | None = None) -> None:
        self.ladder = FailsafeLadder(config or FailsafeConfig(), PERIOD_S)
        self.t_ns = 0
        self.moves = []

    def period(self, messages=(), est=None, unusable=None, stats=None, start_ns=None):
        self.t_ns += int(PERIOD_S * 1e9)
        start = self.t_ns if start_ns is None else start_ns
        self.moves += self.ladder.observe(
            self.t_ns, start, SensorFrame(self.t_ns, tuple(messages)), est, unusable, stats
        )
        return self.ladder.step

    def healthy(self, n: int = 1, gz: float | None = None):
        for i in range(n):
            t = self.t_ns + int(PERIOD_S * 1e9)
            # a noisy IMU: never two identical samples
            self.period(
                [imu(t, 0.1 + 1e-6 * (t // MS) if gz is None else gz), encoder(t), encoder(t, "rear", 0.0)],
                estimate(t),
            )
        return self.ladder.step


def test_a_silent_imu_walks_up_warn_hold_stop_at_its_thresholds():
    feed = Feed()
    feed.healthy(5)
    silent_from = feed.t_ns
    steps = {}
    while feed.ladder.step < Step.STOP and feed.t_ns - silent_from < 1_000 * MS:
        t = feed.t_ns + 20 * MS
        step = feed.period([encoder(t), encoder(t, "rear", 0.0)], estimate(t))
        steps.setdefault(step, feed.t_ns - silent_from)
    # stale_warn_s 0.05, stale_hold_s 0.1, and for the IMU imu_stale_stop_s 0.25 (sooner than
    # stale_stop_s 0.5: without a roll the hold runs open loop): the first period past each
    assert steps[Step.WARN] == 60 * MS and steps[Step.HOLD] == 120 * MS and steps[Step.STOP] == 260 * MS
    assert [m.after for m in feed.moves] == [Step.WARN, Step.HOLD, Step.STOP]
    assert "imu silent for 0.260 s (imu_stale_stop_s 0.25 s)" in feed.moves[-1].cause
    # an encoder silent: stale_stop_s
    feed = Feed()
    feed.healthy(5)
    silent_from = feed.t_ns
    while feed.ladder.step < Step.STOP and feed.t_ns - silent_from < 1_000 * MS:
        t = feed.t_ns + 20 * MS
        feed.period([imu(t, 0.1 + 1e-6 * (t // MS)), encoder(t)], estimate(t))
    assert feed.t_ns - silent_from == 520 * MS and "axis/rear silent for 0.520 s" in feed.moves[-1].cause
    with pytest.raises(FailsafeConfigError, match="imu_stale_stop_s"):
        FailsafeConfig(imu_stale_stop_s=0.05)


def test_hold_steps_back_to_normal_after_clear_periods_but_a_stop_is_latched():
    feed = Feed(FailsafeConfig(clear_periods=4))
    feed.healthy(3)
    t = feed.t_ns
    for _ in range(6):  # 120 ms without the IMU: hold
        t += 20 * MS
        feed.period([encoder(t), encoder(t, "rear", 0.0)], estimate(t))
    assert feed.ladder.step == Step.HOLD
    assert feed.healthy(3) == Step.HOLD  # the cause cleared, not yet for 4 periods
    assert feed.healthy(1) == Step.NORMAL
    assert feed.moves[-1].before == Step.HOLD and "clear for 4 periods" in feed.moves[-1].cause
    # a controlled stop never steps down
    feed.ladder.decide(feed.t_ns, [Request(Step.STOP, "test")])
    assert feed.healthy(50) == Step.STOP
    assert feed.ladder.report.highest == Step.STOP


def test_a_hold_longer_than_hold_max_becomes_a_controlled_stop_and_a_long_stop_an_estop():
    ladder = FailsafeLadder(FailsafeConfig(hold_max_s=0.3, stop_max_s=0.5), PERIOD_S)
    t = 0
    while ladder.step != Step.STOP:
        t += 20 * MS
        ladder.decide(t, [Request(Step.HOLD, "test cause")])
    assert t == 20 * MS + 320 * MS  # entered at the first period, left at the first past 0.3 s
    assert "hold_max_s" in ladder.report.highest_cause and "test cause" in ladder.report.highest_cause
    stop_at = t
    while ladder.step != Step.ESTOP:
        t += 20 * MS
        ladder.decide(t, [])
    assert t - stop_at == 520 * MS and "stop_max_s" in ladder.report.highest_cause


def test_a_drive_fault_needs_two_heartbeats_for_estop():
    feed = Feed()
    feed.healthy(2)
    bad = SourceHealth(feed.t_ns + 20 * MS, "axis/steer", False, 1, 0x40, "IDLE: axis error MOTOR_FAILED")
    feed.period([bad, imu(feed.t_ns + 20 * MS)], estimate(feed.t_ns + 20 * MS))
    assert (
        feed.ladder.step == Step.HOLD and "unconfirmed" in feed.moves[-1].cause
    )  # could be a corrupted frame
    feed.period([bad, imu(feed.t_ns + 20 * MS, 0.2)], estimate(feed.t_ns + 20 * MS))
    assert feed.ladder.step == Step.ESTOP and "MOTOR_FAILED" in feed.moves[-1].cause
    # a lone bad heartbeat followed by a good one is no fault
    feed = Feed()
    feed.healthy(2)
    feed.period([bad], estimate(feed.t_ns + 20 * MS))
    good = SourceHealth(feed.t_ns + 20 * MS, "axis/steer", True, 8, 0, "CLOSED_LOOP_CONTROL")
    feed.period([good], estimate(feed.t_ns + 20 * MS))
    assert feed.healthy(12) == Step.NORMAL and feed.ladder.report.highest == Step.HOLD
    # a silent heartbeat is the staleness watchdog's, not a drive fault
    feed = Feed()
    feed.healthy(2)
    feed.period(
        [SourceHealth(feed.t_ns + 20 * MS, "axis/rear", False, 8, 0, "silent: no heartbeat for 0.310 s")],
        estimate(feed.t_ns + 20 * MS),
    )
    assert feed.ladder.report.highest <= Step.WARN


def test_a_stuck_imu_and_a_nan_sample_are_caught():
    feed = Feed()
    feed.healthy(3)
    feed.healthy(5, gz=0.123)  # bit-identical samples: 80 ms, under imu_stuck_s 0.1
    assert feed.ladder.step == Step.NORMAL
    feed.healthy(2, gz=0.123)
    assert feed.ladder.step == Step.STOP and "imu stuck" in feed.moves[-1].cause
    feed = Feed()
    feed.healthy(3)
    t = feed.t_ns + 20 * MS
    feed.period([imu(t, math.nan), encoder(t)], estimate(t))
    assert feed.ladder.step == Step.HOLD and "non-finite sample from imu 1" in feed.moves[-1].cause


def test_one_stuck_or_silent_imu_of_two_is_a_warning_both_a_stop():
    def two(feed: Feed, n: int, stuck: set[int] = frozenset(), silent: set[int] = frozenset()):
        for _ in range(n):
            t = feed.t_ns + 20 * MS
            live = 0.1 + 1e-6 * (t // MS)
            samples = [
                ImuSample(t, t, 1, 0.0, 0.0, 0.123 if i in stuck else live, 0.0, 0.0, -9.81, imu_index=i)
                for i in (0, 1)
                if i not in silent
            ]
            feed.period([*samples, encoder(t), encoder(t, "rear", 0.0)], estimate(t))
        return feed.ladder.step

    feed = Feed()
    two(feed, 3)
    assert two(feed, 10, stuck={0}) == Step.WARN  # the estimator's vote leaves it; the run goes on
    assert "imu 0 stuck" in feed.moves[-1].cause and "imu 1 live" in feed.moves[-1].cause
    assert not feed.ladder.watchdogs.imu_trusted()  # ATTITUDE is the primary's lane: not steered on
    assert two(feed, 10, stuck={0, 1}) == Step.STOP and "imu 1 stuck" in feed.moves[-1].cause
    feed = Feed()
    two(feed, 3)
    assert two(feed, 30, silent={0}) == Step.WARN and "imu 0 silent" in feed.moves[-1].cause
    assert two(feed, 30, silent={0, 1}) == Step.STOP  # every IMU silent: the IMU stream is


def test_estimator_mpc_roll_and_bus_voltage_watchdogs():
    feed = Feed()
    feed.period([], None, "no-estimate")  # no estimate yet at the start: nothing to hold
    assert feed.ladder.step == Step.NORMAL
    feed.healthy(2)
    feed.period([imu(feed.t_ns + 20 * MS)], estimate(feed.t_ns + 20 * MS, valid=False), "invalid-estimate")
    assert feed.ladder.step == Step.HOLD and "invalid-estimate" in feed.moves[-1].cause

    feed = Feed()
    feed.healthy(2)
    for i in range(3):
        late = SolverStats(feed.t_ns, 0.03, 1, "ok", True, True, "shifted_plan", "rti")
        t = feed.t_ns + 20 * MS
        feed.period([imu(t, 0.3 + i), encoder(t), encoder(t, "rear", 0.0)], estimate(t), stats=late)
    assert [m.after for m in feed.moves] == [Step.WARN, Step.HOLD]
    assert "3 late MPC solves in a row (deadline_miss_streak 3)" in feed.moves[-1].cause

    feed = Feed()
    feed.healthy(2)
    t = feed.t_ns + 20 * MS
    feed.period([imu(t, 0.5)], estimate(t, roll=math.radians(46.0)))
    assert feed.ladder.step == Step.STOP and "roll_limit_deg 45" in feed.moves[-1].cause

    feed = Feed(FailsafeConfig(bus_voltage_warn_v=21.0, min_bus_voltage_v=18.0))
    feed.healthy(2)
    t = feed.t_ns + 20 * MS
    feed.period([imu(t, 0.6), BusVoltage(t, "axis/rear", 20.5, 3.0)], estimate(t))
    assert feed.ladder.step == Step.WARN
    feed.period(
        [imu(t + 20 * MS, 0.7), BusVoltage(t + 20 * MS, "axis/rear", 17.5, 3.0)], estimate(t + 20 * MS)
    )
    assert feed.ladder.step == Step.STOP and "17.50 V" in feed.moves[-1].cause


def test_loop_overruns_feed_the_command_rate_watchdog():
    feed = Feed(FailsafeConfig(overrun_streak=3))
    feed.healthy(2)
    start = feed.t_ns
    long = int(OVERRUN_FACTOR * PERIOD_S * 1e9) + MS  # a period just past the overrun limit
    for i in range(3):
        start += long
        feed.t_ns = start
        feed.period(
            [imu(start, 1.0 + i), encoder(start), encoder(start, "rear", 0.0)],
            estimate(start),
            start_ns=start,
        )
    assert feed.ladder.watchdogs.overruns == 3
    assert [m.after for m in feed.moves] == [Step.WARN, Step.HOLD] and "3 loop period overruns" in feed.moves[
        -1
    ].cause


def test_the_exit_manoeuvre_steers_into_the_lean_and_ramps_the_rear_down():
    cfg = (
        FailsafeConfig()
    )  # roll gain 2, roll-rate gain 0.5 s, tau 0.1 s, 6 rad/s; release 0.2 rad/s; 5 rad/s^2
    m = ExitManoeuvre(cfg, PERIOD_S, steer_rad=-0.26, rear_wheel_rad_s=-24.0)
    # the drift: counter-steer -0.26 rad at roll +0.37 rad; the balance law wants +0.74: steer right,
    # rate-limited
    first = m.command(0, -0.26, (0.37, 0.0))
    assert first.steer_rate_rad_s == pytest.approx(6.0)
    assert first.rear_wheel_rad_s == pytest.approx(-24.0 + 5.0 * PERIOD_S)
    # near the target the law's rate is the error over the time constant; the command is the mean
    # of this period's law and the last one's (a zero at the Nyquist frequency, where it rang)
    law = (2.0 * 0.05 + 0.5 * 0.02 - 0.1) / 0.1
    near = m.command(1, 0.1, (0.05, 0.02))
    assert near.steer_rate_rad_s == pytest.approx(0.5 * (law + 6.0))
    assert m.command(1, 0.1, (0.05, 0.02)).steer_rate_rad_s == pytest.approx(law)
    # a law alternating sign every period (the ringing) averages out
    ring = ExitManoeuvre(cfg, PERIOD_S, steer_rad=0.0, rear_wheel_rad_s=-24.0)
    rates = [ring.command(k, 0.0, (0.0, 0.05 * (-1) ** k)).steer_rate_rad_s for k in range(6)]
    assert rates[0] == pytest.approx(0.5 * 0.05 / 0.1) and all(abs(r) < 1e-12 for r in rates[1:])
    assert m.feedback_periods == 3
    # no trusted roll: open-loop release toward zero at 0.2 rad/s, never past zero
    assert m.command(2, -0.26, None).steer_rate_rad_s == pytest.approx(0.2)
    assert m.command(3, -0.001, None).steer_rate_rad_s == pytest.approx(0.001 / PERIOD_S)
    steps = 5  # commands so far
    while not m.done:
        m.command(steps, 0.0, (0.0, 0.0))
        steps += 1
    # done once the rear wheel is down to stop_end_rear_rad_s = 0, at rest: 24 / (5 * 0.02) periods
    assert steps == math.ceil(24.0 / (5.0 * PERIOD_S)) and m.rear == 0.0
    assert m.command(steps, 0.0).rear_wheel_rad_s == 0.0  # it never goes past rest (the run ends there)
    # a stop that ends rolling (the key set, for a robot without a stand): it stops ramping there
    rolling = ExitManoeuvre(FailsafeConfig(stop_end_rear_rad_s=8.0), PERIOD_S, 0.0, -24.0)
    while not rolling.done:
        rolling.command(0, 0.0, (0.0, 0.0))
    assert rolling.rear == -8.0 and rolling.command(0, 0.0).rear_wheel_rad_s == -8.0
    # no steer measurement: it integrates its own command
    blind = ExitManoeuvre(cfg, PERIOD_S, -0.1, -5.0)
    blind.command(0, None)
    assert blind.steer_rad == pytest.approx(-0.1 + 0.2 * PERIOD_S)


def test_the_exit_manoeuvre_scales_its_gains_with_one_over_speed_squared_below_the_knee():
    # The balance law delta = k phi rights a rolling bike only while k > g b / (v^2 cos lambda): a
    # fixed gain that does at speed lets the lean diverge at walking pace, so below the knee both
    # gains grow as (knee / |omega_r|)^2 (the commanded rear speed stands in for v).
    cfg = FailsafeConfig(stop_gain_rear_rad_s=14.0)
    fast = ExitManoeuvre(cfg, PERIOD_S, steer_rad=0.0, rear_wheel_rad_s=-24.0)
    assert fast.gain_scale() == 1.0  # above the knee: the plain law (the drift's overspun rear)
    slow = ExitManoeuvre(cfg, PERIOD_S, steer_rad=0.0, rear_wheel_rad_s=-9.0)
    assert slow.gain_scale() == pytest.approx((14.0 / 9.0) ** 2)
    # the target steer is scaled (here within the rate limit: 2.42 x (2 x 0.01 + 0.5 x 0.002) rad)
    rate = slow.command(0, 0.0, (0.01, 0.002)).steer_rate_rad_s
    assert rate == pytest.approx((14.0 / 9.0) ** 2 * (2.0 * 0.01 + 0.5 * 0.002) / 0.1)
    # ... and capped at stop_gain_scale_max (3: the factor at 8 rad/s, where the stand takes the roll):
    # uncapped it reached 784 at 0.5 rad/s, and the roll's noise on the stand banged the steer from one
    # rate limit to the other
    for rear, scale in ((-8.0, (14.0 / 8.0) ** 2), (-7.0, 3.0), (-0.5, 3.0), (0.0, 3.0)):
        assert ExitManoeuvre(cfg, PERIOD_S, 0.0, rear).gain_scale() == pytest.approx(min(scale, 3.0))
    wide = FailsafeConfig(stop_gain_scale_max=math.inf)
    assert ExitManoeuvre(wide, PERIOD_S, 0.0, -0.5).gain_scale() == pytest.approx(784.0)
    with pytest.raises(FailsafeConfigError, match="stop_gain_scale_max: expected a factor >= 1"):
        FailsafeConfig(stop_gain_scale_max=0.5)
    off = ExitManoeuvre(FailsafeConfig(stop_gain_rear_rad_s=0.0), PERIOD_S, 0.0, -7.0)
    assert off.gain_scale() == 1.0  # 0 turns it off: the fixed law of before
    with pytest.raises(FailsafeConfigError, match="stop_gain_rear_rad_s"):
        FailsafeConfig(stop_gain_rear_rad_s=-1.0)


def test_the_safety_table_is_validated_with_one_line_errors():
    config = parse_config({"safety": {"hold_max_s": 2.0, "roll_limit_deg": 40}}, "x.toml")
    assert config.safety.hold_max_s == 2.0 and config.safety.roll_limit_deg == 40.0
    assert parse_config(config.to_document(), "x.toml").safety == config.safety
    for table, key in (
        ({"hold_max_s": -1.0}, "[safety] hold_max_s"),
        ({"nonsense": 1}, "[safety] nonsense"),
        ({"stale_warn_s": 0.2}, "stale_warn_s <= stale_hold_s"),
        ({"clear_periods": 0}, "[safety] clear_periods"),
        ({"odrive_watchdog_timeout_s": 0.03}, "[safety] odrive_watchdog_timeout_s"),
    ):
        with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")) as err:
            parse_config({"safety": table}, "x.toml")
        assert str(err.value).startswith("x.toml: ") and "\n" not in str(err.value)
    with pytest.raises(FailsafeConfigError):
        FailsafeLadder(FailsafeConfig(odrive_watchdog_timeout_s=0.03), PERIOD_S)


def test_the_failsafe_state_is_a_registered_message():
    msg = FailsafeState(5, int(Step.HOLD), Step.HOLD.label, "imu silent")
    assert topic_of(msg) == "/failsafe/state"
    assert from_dict(FailsafeState, to_dict(msg)) == msg


def test_sttw_run_refuses_a_bad_safety_key_with_one_line_and_exit_2(tmp_path, capsys):
    from sttw_stack.app.cli import main

    path = tmp_path / "bad.toml"
    path.write_text("[safety]\nroll_limit_deg = 120\n")
    assert main(["run", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert (
        err.count("\n") == 0 and "[safety] roll_limit_deg: expected an angle in (0, 90) deg, got 120.0" in err
    )


def implausible(
    t_ns: int, detail: str = "implausible axis/steer encoder estimate: position jump +0.243 rad"
) -> SourceHealth:
    """What drivers.odrive.axis.Plausibility emits in place of a refused frame."""
    return SourceHealth(t_ns, "can", False, -1, 0, detail)


def test_an_implausible_can_value_requests_a_controlled_stop():
    feed = Feed()
    feed.healthy(3)
    t = feed.t_ns + 20 * MS
    assert feed.period([imu(t, 0.3), encoder(t), implausible(t)], estimate(t)) == Step.STOP
    assert (
        "1 implausible CAN value within 1 s (implausible_stop_count 1: a node corrupts"
        in feed.moves[-1].cause
    )
    assert "position jump +0.243 rad" in feed.moves[-1].cause and feed.ladder.watchdogs.implausible_count == 1


def test_implausible_values_below_the_count_warn_and_age_out_of_the_window():
    feed = Feed(FailsafeConfig(implausible_stop_count=2, implausible_window_s=0.1, clear_periods=2))
    feed.healthy(2)
    t = feed.t_ns + 20 * MS
    assert feed.period([imu(t, 0.3), encoder(t), implausible(t)], estimate(t)) == Step.WARN
    feed.healthy(6)  # 120 ms later the first one is out of the 0.1 s window
    assert feed.ladder.step == Step.NORMAL
    t = feed.t_ns + 20 * MS
    assert feed.period([imu(t, 0.4), encoder(t), implausible(t)], estimate(t)) == Step.WARN
    t += 20 * MS
    assert feed.period([imu(t, 0.5), encoder(t), implausible(t)], estimate(t)) == Step.STOP
    assert feed.moves[-1].cause.startswith("2 implausible CAN values within 0.1 s")
    assert feed.ladder.watchdogs.implausible_count == 3  # every one of the run


def test_the_exit_manoeuvre_is_done_only_upright_while_it_steers_on_a_roll():
    cfg = FailsafeConfig()  # stop_end_rear_rad_s 0 (at rest), stop_end_roll_deg 10
    m = ExitManoeuvre(cfg, PERIOD_S, steer_rad=0.0, rear_wheel_rad_s=-0.05)
    m.command(0, 0.0, (math.radians(30.0), 0.0))
    assert m.rear == 0.0 and not m.done  # at rest, but 30 deg of lean: not done (stop_max_s decides)
    m.command(1, 0.0, (math.radians(9.0), 0.0))
    assert m.done
    blind = ExitManoeuvre(cfg, PERIOD_S, steer_rad=0.0, rear_wheel_rad_s=-0.05)
    blind.command(0, 0.0, None)
    assert blind.done  # open loop there is no roll to wait for
    with pytest.raises(FailsafeConfigError, match="stop_end_roll_deg"):
        FailsafeConfig(stop_end_roll_deg=0.0)
    with pytest.raises(FailsafeConfigError, match="implausible_stop_count"):
        FailsafeConfig(implausible_stop_count=0)


def _forward_force_periods(feed: Feed, n: int, forward, imus=(0, 1)) -> Step:
    """``n`` periods of two 500 Hz IMUs whose forward specific force at time t (ns) is forward(t, index)."""
    for _ in range(n):
        t0 = feed.t_ns
        samples = [
            ImuSample(t, t, 1, 0.0, 0.0, 0.1 + 1e-6 * (t // MS) + i, forward(t, i), 0.0, -9.81, imu_index=i)
            for t in range(t0 + 2 * MS, t0 + 22 * MS, 2 * MS)
            for i in imus
        ]
        t = t0 + 20 * MS
        feed.period([*samples, encoder(t), encoder(t, "rear", 0.0)], estimate(t))
    return feed.ladder.step


def test_a_sustained_forward_push_is_the_front_tyre_lifting_and_a_controlled_stop():
    """A mean forward specific force above front_lift_accel_m_s2 (4.8 m/s^2) over front_lift_window_s
    (16 ms) on every live IMU: a controlled stop "front tyre lifting" (the sudden grip of docs/ekf.md,
    "The friction envelope"); a landing's few-ms spike, one IMU alone, or the key at 0 do not stop."""
    config = FailsafeConfig()
    assert (config.front_lift_accel_m_s2, config.front_lift_window_s) == (4.8, 0.016)
    feed = Feed()
    _forward_force_periods(feed, 5, lambda t, i: 1.3)  # the steady drift's 1.0-1.3 m/s^2
    grip = feed.t_ns
    # the push begun 12 ms into the period: 10 of its last 16 ms at 5.5, a mean of 3.9
    assert _forward_force_periods(feed, 1, lambda t, i: 1.3 if t < grip + 12 * MS else 5.5) == Step.NORMAL
    assert _forward_force_periods(feed, 1, lambda t, i: 5.5) == Step.STOP  # 16 ms above by this frame
    assert feed.moves[-1].cause.startswith("front tyre lifting: forward specific force 5.50 m/s^2 over 16 ms")
    assert "front_lift_accel_m_s2 4.8" in feed.moves[-1].cause

    spike = Feed()  # a landing: 6 ms of 6 m/s^2 in each period, the rest at 3 (a mean of 4.1 at most)
    assert _forward_force_periods(spike, 10, lambda t, i: 6.0 if (t // MS) % 20 < 6 else 3.0) == Step.NORMAL
    one = Feed()  # one IMU's forward axis biased (a fault the vote handles), the other at the drift's
    assert _forward_force_periods(one, 10, lambda t, i: 5.5 if i == 0 else 1.3) == Step.NORMAL
    off = Feed(FailsafeConfig(front_lift_accel_m_s2=0.0))
    assert _forward_force_periods(off, 10, lambda t, i: 9.0) == Step.NORMAL
    slow = Feed()  # an IMU at the control rate (the direct plant's 50 Hz): a window covered by two samples
    steps = []
    for _ in range(2):
        t = slow.t_ns + 20 * MS
        sample = ImuSample(t, t, 1, 0.0, 0.0, 0.1 + 1e-6 * (t // MS), 5.5, 0.0, -9.81)
        steps.append(slow.period([sample, encoder(t), encoder(t, "rear", 0.0)], estimate(t)))
    assert steps == [Step.NORMAL, Step.STOP]
    with pytest.raises(FailsafeConfigError, match="front_lift_accel_m_s2: expected a specific force >= 0"):
        FailsafeConfig(front_lift_accel_m_s2=-1.0)
    with pytest.raises(FailsafeConfigError, match="front_lift_window_s: expected a positive number"):
        FailsafeConfig(front_lift_window_s=0.0)


def test_without_a_roll_the_exit_eases_the_counter_steer_then_steers_by_torque_on_the_encoder():
    # The only IMU stuck or silent on a back-end whose steer drive takes a torque: the counter-steer
    # is eased open loop for stop_lean_out_s, then T = k^2 kp delta - k kd deltadot (k = |omega_r| /
    # stop_gain_rear_rad_s), and the rear slows at stop_torque_decel_rad_s2 to stop_torque_end_rear_rad_s
    # (then the brake to stop_end_rear_rad_s: the next test).
    cfg = FailsafeConfig()
    m = ExitManoeuvre(cfg, PERIOD_S, -0.26, -28.0, free_steer=True, lean_rad=0.37)
    assert m.lean_out_rad == pytest.approx(-0.15)  # a counter-steer kept, on the lean's side
    first = m.command(0, -0.26, None, 0.0)
    assert first.steer_rate_rad_s == pytest.approx(1.0) and m.steer_torque_nm is None  # the servo, limited
    t = int(cfg.stop_lean_out_s * 1e9)
    k = abs(m.rear) / 14.0  # the commanded rear speed of this period, before its ramp step
    command = m.command(t, 0.1, None, 0.5)
    assert m.free_steer_since_ns == t and m.steer_torque_nm == pytest.approx(
        k * k * 0.174 * 0.1 - k * 0.056 * 0.5
    )
    assert command.steer_rate_rad_s == 0.5  # what the steer did (the estimator's input)
    assert m.command(t + 2, math.nan, None).rear_wheel_rad_s < 0 and m.steer_torque_nm == 0.0  # steer free
    # a roll that comes back does not take the drive out of torque control (latched)
    m.command(t + 3, 0.0, (0.1, 0.0), 0.0)
    assert m.steer_torque_nm is not None and m.feedback_periods == 0
    before = abs(m.rear)
    m.command(t + 4, 0.0, None, 0.0)
    assert before - abs(m.rear) == pytest.approx(cfg.stop_torque_decel_rad_s2 * PERIOD_S)
    while not m.done:
        m.command(t + 5, 0.0, None, 0.0)
    assert m.rear == 0.0  # braked to rest at the end (the next test)
    # a left drift mirrors the target
    left = ExitManoeuvre(cfg, PERIOD_S, 0.26, -28.0, free_steer=True, lean_rad=-0.37)
    assert left.lean_out_rad == pytest.approx(0.15)
    # without torque control (or with stop_free_steer off): the open-loop release of before
    for plain in (
        ExitManoeuvre(cfg, PERIOD_S, -0.26, -28.0, lean_rad=0.37),
        ExitManoeuvre(FailsafeConfig(stop_free_steer=False), PERIOD_S, -0.26, -28.0, True, 0.37),
    ):
        assert plain.command(0, -0.26, None).steer_rate_rad_s == pytest.approx(0.2)
        assert plain.steer_torque_nm is None and plain.end_rear_rad_s == cfg.stop_end_rear_rad_s
    with pytest.raises(FailsafeConfigError, match="stop_free_steer"):
        FailsafeConfig(stop_free_steer=1)
    assert plain.free_steer_since_ns is None and plain.rear_ramp() == (cfg.stop_decel_rad_s2, 0.0)
    with pytest.raises(FailsafeConfigError, match="stop_lean_out_steer_rad"):
        FailsafeConfig(stop_lean_out_steer_rad=2.0)


def _free_steer_rear(cfg: FailsafeConfig, rear_wheel_rad_s: float) -> tuple[ExitManoeuvre, list[float]]:
    """A free-steer exit from ``rear_wheel_rad_s`` run until done: the manoeuvre and its rear command
    (rad/s) of every period of the free steer."""
    m = ExitManoeuvre(cfg, PERIOD_S, -0.26, rear_wheel_rad_s, free_steer=True, lean_rad=0.37)
    t, rears = 0, []
    while not m.done:
        m.command(t, 0.05, None, 0.1)
        if m.free_steer_since_ns is not None:
            rears.append(m.rear)
        t += int(PERIOD_S * 1e9)
    return m, rears


def test_the_free_steer_exit_brakes_from_its_slow_ramps_end_to_rest():
    # Below about 1.0 m/s nothing balances the robot by steering: from stop_torque_end_rear_rad_s (15)
    # the rear is braked at stop_torque_brake_rad_s2 (7 rad/s^2), the law still on, to rest, where the
    # stand holds it (as the stop with a roll ends, at rest, since it too was left at 0.81 m/s, above the
    # virtual bike's stand, and fell).
    cfg = FailsafeConfig()
    assert (cfg.stop_torque_brake_rad_s2, cfg.stop_torque_end_rear_rad_s) == (7.0, 15.0)
    m, rears = _free_steer_rear(cfg, -20.0)
    steps = [a - b for a, b in zip(rears, rears[1:])]  # < 0: slower (forward rolling is omega < 0)
    slow = rears.index(-15.0)  # the slow ramp ends exactly there: no step past it
    assert steps[0] == pytest.approx(-0.04) and all(-0.04 - 1e-9 < v < 0 for v in steps[:slow])
    assert steps[slow:-1] == pytest.approx([-0.14] * (len(steps) - 1 - slow))
    assert -0.14 - 1e-9 < steps[-1] < 0 and rears[-1] == 0.0 and m.done  # the last step stops at rest
    assert len(steps) - slow == pytest.approx(15.0 / (7.0 * PERIOD_S), abs=1)  # 2.1 s of brake
    # during the brake the torque law is on, its gains scheduled on the commanded rear speed (the
    # period's, before its ramp step)
    before = _free_steer_rear(cfg, -20.0)[0]
    while abs(before.rear) > 10.0:
        before.command(0, 0.05, None, 0.1)
    k = abs(before.rear) / 14.0
    before.command(0, 0.05, None, 0.1)
    assert before.steer_torque_nm == pytest.approx(k * k * 0.174 * 0.05 - k * 0.056 * 0.1)
    assert m.rear_ramp() == (7.0, 0.0) and m.end_rear_rad_s == 0.0
    text = "down to 15 rad/s of rear wheel speed, then braked at 7 rad/s^2 to rest"
    assert m.free_steer_ramp_text() == text
    # the brake off (0): the slow ramp's end is the stop's end, as before the brake
    off, rears = _free_steer_rear(FailsafeConfig(stop_torque_brake_rad_s2=0.0), -20.0)
    assert rears[-1] == -15.0 and off.end_rear_rad_s == 15.0 and off.done
    assert off.free_steer_ramp_text() == "down to 15 rad/s of rear wheel speed"
    # a free steer that begins below stop_torque_end_rear_rad_s brakes from where it is
    low, rears = _free_steer_rear(cfg, -13.0)
    assert rears[0] - rears[1] == pytest.approx(-7.0 * PERIOD_S) and rears[-1] == 0.0
    # with a roll the stop ends at stop_end_rear_rad_s (rest), whatever the brake
    assert ExitManoeuvre(cfg, PERIOD_S, 0.0, -20.0).end_rear_rad_s == cfg.stop_end_rear_rad_s == 0.0
    assert ExitManoeuvre(FailsafeConfig(stop_end_rear_rad_s=8.0), PERIOD_S, 0.0, -20.0).end_rear_rad_s == 8.0


def test_the_free_steer_brake_is_refused_beyond_the_rear_tyres_grip():
    # braking on the rear alone: mu g (b - a) / (b + mu h) / r; on the default vehicle
    # 0.3 x 9.81 x 0.238 / (0.402 + 0.3 x 0.195) / 0.1 = 15.2 rad/s^2 of wheel deceleration
    vehicle = VehicleParams()
    FailsafeConfig().check_grip(vehicle)
    FailsafeConfig(stop_torque_brake_rad_s2=15.0).check_grip(vehicle)
    too_hard = r"stop_torque_brake_rad_s2: expected at most .* = 15.2 rad/s\^2, got 16.0"
    with pytest.raises(FailsafeConfigError, match=too_hard):
        FailsafeConfig(stop_torque_brake_rad_s2=16.0).check_grip(vehicle)
    with pytest.raises(FailsafeConfigError, match="stop_torque_brake_rad_s2: expected a number >= 0"):
        FailsafeConfig(stop_torque_brake_rad_s2=-1.0)
    refused = r"x.toml: \[safety\] stop_torque_brake_rad_s2: .*friction_coefficient = 0.3\)$"
    with pytest.raises(ConfigError, match=refused):
        parse_config({"safety": {"stop_torque_brake_rad_s2": 16.0}}, "x.toml")
    config = parse_config({"safety": {"stop_torque_brake_rad_s2": 10.0}}, "x.toml")
    assert config.safety.stop_torque_brake_rad_s2 == 10.0
    # a grippier floor allows more
    FailsafeConfig(stop_torque_brake_rad_s2=16.0).check_grip(VehicleParams(friction_coefficient=0.5))
