"""The emulated flight controller, read back with pymavlink's own parser (the vendor's
definitions): message ids, units, MAVLink 2 framing, noise statistics, seeds, faults."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.bike.flight_controller import EmulatedFlightController
from sim_bridge.bike.imu_noise import ImuNoiseError, NoiseTable
from sim_bridge.errors import SimConfigError
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import AttitudeSample, ImuSample

MS = 1_000_000
IMU = ImuSample(0, 0, 0, 0.1, -0.2, 0.3, 0.4, -0.5, -9.81)
ATT = AttitudeSample(0, 0, 0, 0.2, -0.1, 1.0, 0.3, 0.0, -0.4)
QUIET = NoiseTable(
    gyro_noise_density_rad_s_sqrt_hz=0.0,
    accel_noise_density_m_s2_sqrt_hz=0.0,
    gyro_initial_bias_rad_s=0.0,
    accel_initial_bias_m_s2=0.0,
    latency_ns=0,
    attitude_wander_std_rad=0.0,
    attitude_white_std_rad=0.0,
    attitude_rate_std_rad_s=0.0,
)


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def parse(data: bytes, key: bytes | None = None) -> list:
    """pymavlink's own parser (strict: a bad frame raises)."""
    m = mavlink2.MAVLink(None)
    if key is not None:
        m.signing.secret_key = key
    return m.parse_buffer(data) or []


def drive(
    fc: EmulatedFlightController,
    t_from_ns: int,
    t_to_ns: int,
    step_ns: int = MS,
    imu: ImuSample = IMU,
    att: AttitudeSample = ATT,
) -> list:
    msgs = []
    for t in range(t_from_ns, t_to_ns, step_ns):
        fc.sample(t, imu, att)
        msgs += [(t, m) for m in parse(fc.outgoing())]
    return msgs


def of(msgs: list, name: str) -> list:
    return [m for _, m in msgs if m.get_type() == name]


def test_frames_are_mavlink2_with_the_vendor_ids_units_and_boot_clock() -> None:
    fc = EmulatedFlightController(noise=QUIET, boot_time_ns=-5_000 * MS)  # booted 5 s before t=0
    msgs = drive(fc, 0, 1000 * MS)
    assert {m.get_type(): m.get_msgId() for _, m in msgs} == {
        "HEARTBEAT": 0,
        "HIGHRES_IMU": 105,
        "ATTITUDE": 30,
    }
    assert all(m.get_msgbuf()[0] == 0xFD for _, m in msgs)  # MAVLink 2 magic
    assert all((m.get_srcSystem(), m.get_srcComponent()) == (1, 1) for _, m in msgs)
    seqs = [m.get_seq() for _, m in msgs]
    assert seqs == [k % 256 for k in range(len(seqs))]
    imu = of(msgs, "HIGHRES_IMU")[0]
    # HIGHRES_IMU is FRD, rad/s and m/s^2, time_usec since boot.
    assert (imu.xgyro, imu.ygyro, imu.zgyro) == (f32(0.1), f32(-0.2), f32(0.3))
    assert (imu.xacc, imu.yacc, imu.zacc) == (f32(0.4), f32(-0.5), f32(-9.81))
    assert imu.time_usec == 5_000_000 and imu.fields_updated == 0x3F and imu.id == 0
    att = of(msgs, "ATTITUDE")[0]
    assert att.time_boot_ms == 5000
    assert (att.roll, att.pitch, att.yaw, att.rollspeed, att.pitchspeed, att.yawspeed) == tuple(
        f32(v) for v in (0.2, -0.1, 1.0, 0.3, 0.0, -0.4)
    )
    hb = of(msgs, "HEARTBEAT")[0]
    assert (hb.type, hb.autopilot, hb.system_status) == (
        mavlink2.MAV_TYPE_GROUND_ROVER,
        mavlink2.MAV_AUTOPILOT_PX4,
        mavlink2.MAV_STATE_ACTIVE,
    )


def test_default_rates_500_100_and_1_hz_from_a_1_khz_plant() -> None:
    msgs = drive(EmulatedFlightController(noise=QUIET), 0, 2000 * MS)
    assert len(of(msgs, "HIGHRES_IMU")) == 1000
    assert len(of(msgs, "ATTITUDE")) == 200
    assert [t for t, m in msgs if m.get_type() == "HEARTBEAT"] == [0, 1000 * MS]
    times = [m.time_usec for m in of(msgs, "HIGHRES_IMU")]
    assert set(np.diff(times)) == {2000}


def noisy_samples(seed: int, table: NoiseTable, n: int = 5000) -> np.ndarray:
    fc = EmulatedFlightController(noise=table, seed=seed)
    imu = of(drive(fc, 0, (n + 1) * 2 * MS, step_ns=2 * MS), "HIGHRES_IMU")[:n]  # +1: the latency
    return np.array([[m.xgyro, m.ygyro, m.zgyro, m.xacc, m.yacc, m.zacc] for m in imu])


def test_noise_standard_deviation_and_bias_match_the_table() -> None:
    table = NoiseTable()
    x = noisy_samples(11, table)
    assert len(x) == 5000
    sigma = np.array([table.gyro_sigma_rad_s] * 3 + [table.accel_sigma_m_s2] * 3)
    assert np.all(np.abs(x.std(axis=0) / sigma - 1.0) < 0.10), x.std(axis=0) / sigma
    ideal = np.array([0.1, -0.2, 0.3, 0.4, -0.5, -9.81])
    bias = x.mean(axis=0) - ideal
    bound = np.array([table.gyro_initial_bias_rad_s] * 3 + [table.accel_initial_bias_m_s2] * 3)
    assert np.all(np.abs(bias) <= bound + 4 * sigma / math.sqrt(5000))
    fc = EmulatedFlightController(noise=table, seed=11)
    expected = np.concatenate([fc.gyro_bias_rad_s, fc.accel_bias_m_s2])
    assert np.allclose(bias, expected, atol=4 * sigma.max() / math.sqrt(5000))


def test_datasheet_defaults_in_si_units() -> None:
    t = NoiseTable()
    assert t.gyro_noise_density_rad_s_sqrt_hz == pytest.approx(0.0028 * math.pi / 180)
    assert t.accel_noise_density_m_s2_sqrt_hz == pytest.approx(70e-6 * 9.80665)
    assert t.gyro_sigma_rad_s == pytest.approx(0.0028 * math.pi / 180 * math.sqrt(500))


def test_the_same_seed_gives_the_same_bytes_another_seed_does_not() -> None:
    def run(seed: int) -> bytes:
        fc = EmulatedFlightController(seed=seed)
        out = b""
        for t in range(0, 300 * MS, 2 * MS):
            fc.sample(t, IMU, ATT)
            out += fc.outgoing()
        return out

    assert run(4) == run(4)
    assert run(4) != run(5)


def test_bias_random_walk_grows_like_sqrt_time() -> None:
    walk = 1e-3
    table = NoiseTable(
        gyro_noise_density_rad_s_sqrt_hz=0.0,
        accel_noise_density_m_s2_sqrt_hz=0.0,
        gyro_initial_bias_rad_s=0.0,
        accel_initial_bias_m_s2=0.0,
        gyro_bias_random_walk_rad_s2_sqrt_hz=walk,
    )
    finals = []
    for seed in range(200):
        fc = EmulatedFlightController(noise=table, seed=seed)
        for t in range(0, 1000 * MS, 20 * MS):  # 1 s of samples every 20 ms
            fc.sample(t, IMU, ATT)
        finals.append(fc.gyro_bias_rad_s)
    std = np.std(np.array(finals))  # 0.98 s of walk -> sigma = walk * sqrt(0.98)
    assert std == pytest.approx(walk * math.sqrt(0.98), rel=0.15)


def test_dropout_stops_the_sensor_streams_not_the_heartbeat() -> None:
    fc = EmulatedFlightController(noise=QUIET)
    fc.dropout_until_ns = 1500 * MS
    msgs = drive(fc, 0, 2000 * MS)
    imu_times = [t for t, m in msgs if m.get_type() == "HIGHRES_IMU"]
    assert min(imu_times) == 1500 * MS and len(imu_times) == 250
    assert min(t for t, m in msgs if m.get_type() == "ATTITUDE") == 1500 * MS
    assert [t for t, m in msgs if m.get_type() == "HEARTBEAT"] == [0, 1000 * MS]
    assert fc.events == [(0, "dropout: no IMU output until t_ns=1500000000"), (1500 * MS, "dropout ended")]


def test_stuck_repeats_the_last_values_while_time_advances() -> None:
    fc = EmulatedFlightController(seed=2)
    before = of(drive(fc, 0, 10 * MS), "HIGHRES_IMU")
    fc.stuck = True
    moving = ImuSample(0, 0, 0, 5.0, 5.0, 5.0, 1.0, 1.0, 1.0)
    stuck = of(drive(fc, 10 * MS, 30 * MS, imu=moving), "HIGHRES_IMU")
    values = lambda m: (m.xgyro, m.ygyro, m.zgyro, m.xacc, m.yacc, m.zacc)  # noqa: E731
    assert {values(m) for m in stuck} == {values(before[-1])}
    assert [m.time_usec for m in stuck] == list(range(10_000, 30_000, 2000))
    fc.stuck = False
    after = of(drive(fc, 30 * MS, 32 * MS, imu=moving), "HIGHRES_IMU")
    assert after[0].xgyro == pytest.approx(5.0, abs=0.05)
    assert [text for _, text in fc.events] == ["stuck: repeating the last sample", "stuck cleared"]


def test_gyro_bias_step() -> None:
    fc = EmulatedFlightController(noise=QUIET)
    drive(fc, 0, 10 * MS)
    fc.gyro_bias_step([0.01, -0.02, 0.0])
    m = of(drive(fc, 10 * MS, 12 * MS), "HIGHRES_IMU")[0]
    assert (m.xgyro, m.ygyro, m.zgyro) == (f32(0.11), f32(-0.22), f32(0.3))
    assert (m.xacc, m.zacc) == (f32(0.4), f32(-9.81))
    assert fc.events[-1] == (9 * MS, "gyro bias step (0.01, -0.02, 0) rad/s")
    with pytest.raises(ImuNoiseError, match="gyro bias step"):
        fc.gyro_bias_step([math.nan, 0, 0])


def test_latency_delays_each_frame_by_the_table_value() -> None:
    fc = EmulatedFlightController(noise=NoiseTable(latency_ns=3 * MS))
    msgs = drive(fc, 0, 50 * MS)
    imu = [(t, m) for t, m in msgs if m.get_type() == "HIGHRES_IMU"]
    assert all(t - m.time_usec * 1000 == 3 * MS for t, m in imu)
    assert imu[0][0] == 3 * MS
    assert [t for t, m in msgs if m.get_type() == "HEARTBEAT"] == [0]  # not delayed


def command(
    target_system=1, target_component=1, command=mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, p1=105.0, p2=4000.0
) -> bytes:
    m = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    return m.command_long_encode(target_system, target_component, command, 0, p1, p2, 0, 0, 0, 0, 0).pack(m)


def acks(fc: EmulatedFlightController) -> list:
    return [(m.command, m.result, m.target_component) for m in parse(fc.outgoing()) if m.get_msgId() == 77]


def test_set_message_interval_is_applied_and_acknowledged() -> None:
    fc = EmulatedFlightController(noise=QUIET)
    fc.sample(0, IMU, ATT)
    fc.outgoing()
    fc.incoming(command(p1=105.0, p2=4000.0), 1 * MS)
    assert acks(fc) == [(511, mavlink2.MAV_RESULT_ACCEPTED, 191)]
    assert fc.imu_rate_hz == pytest.approx(250)
    fc.incoming(command(p1=30.0, p2=-1.0), 2 * MS)
    assert acks(fc) == [(511, mavlink2.MAV_RESULT_ACCEPTED, 191)] and fc.attitude_rate_hz == 0
    assert len(of(drive(fc, 2 * MS, 100 * MS), "ATTITUDE")) == 0
    fc.incoming(command(p1=30.0, p2=0.0), 100 * MS)  # 0: back to the default
    acks(fc)
    assert fc.attitude_rate_hz == pytest.approx(100)
    fc.incoming(command(p1=0.0, p2=1000.0), 101 * MS)  # HEARTBEAT's rate is not ours to change
    fc.incoming(command(command=mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, p1=1.0), 101 * MS)
    assert acks(fc) == [
        (511, mavlink2.MAV_RESULT_DENIED, 191),
        (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, mavlink2.MAV_RESULT_UNSUPPORTED, 191),
    ]
    fc.incoming(command(target_system=9), 102 * MS)  # someone else's
    assert acks(fc) == [] and fc.decoder.ignored == 1
    assert fc.events[0] == (1 * MS, "HIGHRES_IMU rate 250 Hz (SET_MESSAGE_INTERVAL)")


def test_signed_output_and_only_signed_commands() -> None:
    key = bytes(range(32))
    fc = EmulatedFlightController(noise=QUIET, signing_key=key, signing_timestamp=1000)
    fc.sample(0, IMU, ATT)
    data = fc.outgoing()
    frames = parse(data, key=key)
    assert frames and all(m.get_signed() for m in frames)
    with pytest.raises(Exception, match="signature"):
        parse(data, key=bytes(32))
    fc.incoming(command(), 1 * MS)  # unsigned: rejected, counted
    assert acks(fc) == [] and fc.decoder.bad_frames == 1 and fc.imu_rate_hz == 500


def test_noise_table_validation_is_one_line_naming_the_field() -> None:
    cases = {
        "gyro_noise_density_rad_s_sqrt_hz": -1.0,
        "accel_initial_bias_m_s2": math.nan,
        "sample_rate_hz": 0.0,
        "latency_ns": 1.5,
        "gyro_bias_random_walk_rad_s2_sqrt_hz": True,
    }
    for name, value in cases.items():
        with pytest.raises(ImuNoiseError) as err:
            NoiseTable(**{name: value})
        assert isinstance(err.value, UserError) and name in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ImuNoiseError, match="unknown field 'gyro_noise'"):
        NoiseTable.from_mapping({"gyro_noise": 1.0})
    assert NoiseTable.from_mapping({"latency_ns": 0}).latency_ns == 0
    with pytest.raises(SimConfigError, match="imu_rate_hz"):
        EmulatedFlightController(imu_rate_hz=-5)


# ----------------------------------------------------------------------------------------
# Several IMUs


def test_each_imu_streams_its_own_highres_imu_with_its_id_and_its_own_noise() -> None:
    fc = EmulatedFlightController(seed=3, imus=3)
    msgs = drive(fc, 0, 200 * MS)
    by_id = {i: [m for m in of(msgs, "HIGHRES_IMU") if m.id == i] for i in range(3)}
    # MAVLink common.xml: "Ids are numbered from 0 and map to IMUs numbered from 1"
    assert [len(v) for v in by_id.values()] == [100, 100, 100]
    assert all([m.time_usec for m in v] == [m.time_usec for m in by_id[0]] for v in by_id.values())
    means = [np.mean([[m.xgyro, m.zgyro, m.yacc] for m in v], axis=0) for v in by_id.values()]
    assert len({tuple(np.round(m, 5)) for m in means}) == 3  # independent biases
    assert len(of(msgs, "ATTITUDE")) == 20  # one ATTITUDE stream: the primary IMU's lane
    # IMU 0 draws the single-IMU controller's numbers: adding IMUs changes nothing of it
    alone = of(drive(EmulatedFlightController(seed=3), 0, 200 * MS), "HIGHRES_IMU")
    assert [(m.xgyro, m.zacc) for m in alone] == [(m.xgyro, m.zacc) for m in by_id[0]]


def test_a_fault_hits_its_imu_only_and_attitude_goes_with_the_primary() -> None:
    fc = EmulatedFlightController(noise=QUIET, imus=2)
    fc.set_dropout(1500 * MS, imu_index=1)
    fc.set_stuck(True, imu_index=1)
    msgs = drive(fc, 0, 2000 * MS)
    ids = [(t, m.id) for t, m in msgs if m.get_type() == "HIGHRES_IMU"]
    assert len([1 for t, i in ids if i == 0]) == 1000 and min(t for t, i in ids if i == 1) == 1500 * MS
    assert min(t for t, m in msgs if m.get_type() == "ATTITUDE") == 0  # IMU 1's fault: not ATTITUDE's
    assert [text for _, text in fc.events][:2] == [
        "IMU 1: dropout: no IMU output until t_ns=1500000000",
        "IMU 1: stuck: repeating the last sample",
    ]
    fc = EmulatedFlightController(noise=QUIET, imus=2)
    fc.stuck = True  # the primary's (imu_index 0)
    moving = ImuSample(0, 0, 0, 5.0, 5.0, 5.0, 1.0, 1.0, 1.0)
    drive(fc, 0, 2 * MS)
    later = drive(fc, 2 * MS, 40 * MS, imu=moving, att=AttitudeSample(0, 0, 0, 0.5, 0, 0, 0, 0, 0))
    assert {m.xgyro for m in of(later, "HIGHRES_IMU") if m.id == 0} == {f32(0.1)}
    assert {m.xgyro for m in of(later, "HIGHRES_IMU") if m.id == 1} == {5.0}
    assert {m.roll for m in of(later, "ATTITUDE")} == {f32(0.2)}  # stuck with its IMU
    fc.set_nan(60 * MS, imu_index=1)
    nan = of(drive(fc, 40 * MS, 70 * MS), "HIGHRES_IMU")
    assert not any(math.isnan(m.xgyro) for m in nan if m.id == 0)
    assert [math.isnan(m.xgyro) for m in nan if m.id == 1] == [True] * 10 + [False] * 5


def test_imu_counts_and_indices_are_refused_in_one_line() -> None:
    with pytest.raises(SimConfigError, match=r"^flight controller imus: expected 1, 2 or 3, got 4$"):
        EmulatedFlightController(imus=4)
    fc = EmulatedFlightController(imus=2)
    with pytest.raises(SimConfigError, match=r"imu_index: expected 0\.\.1 \(2 IMUs\), got 2$"):
        fc.set_stuck(True, imu_index=2)
