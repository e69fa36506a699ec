"""The robot-side MAVLink IMU driver against pymavlink's own encoder (the vendor's XML) and
against the emulated flight controller (in memory and over UDP on 127.0.0.1)."""

from __future__ import annotations

import math
import struct
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from drivers.mavlink.imu import (
    GYRO_ACCEL_UPDATED,
    ByteLink,
    MavlinkConfigError,
    MavlinkDecoder,
    MavlinkImuLink,
    PymavlinkTransport,
    load_signing_key,
)
from sim_bridge.bike.flight_controller import EmulatedFlightController
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import AttitudeSample, ImuSample, MavlinkBytes, SourceHealth

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
MS = 1_000_000


def f32(x: float) -> float:
    """x as the float32 the wire carries."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def vendor(sys_id: int = 1, comp: int = 1) -> mavlink2.MAVLink:
    """pymavlink's own encoder (common dialect, MAVLink 2)."""
    return mavlink2.MAVLink(None, srcSystem=sys_id, srcComponent=comp)


def highres(
    m: mavlink2.MAVLink,
    time_usec=123_456_789,
    gyro=(0.1, -0.2, 0.3),
    accel=(0.5, -0.25, -9.81),
    fields=GYRO_ACCEL_UPDATED,
    imu_id=0,
) -> bytes:
    return m.highres_imu_encode(
        time_usec, *accel, *gyro, 0.2, 0.0, 0.4, 1013.0, 0.0, 12.0, 25.0, fields, imu_id
    ).pack(m)


def attitude(m: mavlink2.MAVLink, t_ms=4321, values=(0.3, -0.05, 1.5, 0.7, 0.01, -1.2)) -> bytes:
    return m.attitude_encode(t_ms, *values).pack(m)


def heartbeat(
    m: mavlink2.MAVLink, autopilot=mavlink2.MAV_AUTOPILOT_PX4, status=mavlink2.MAV_STATE_ACTIVE
) -> bytes:
    return m.heartbeat_encode(mavlink2.MAV_TYPE_GROUND_ROVER, autopilot, 0, 0, status).pack(m)


IMU = ImuSample(0, 0, 0, 0.1, 0.2, -0.3, 0.0, 0.0, -9.81)
ATT = AttitudeSample(0, 0, 0, 0.2, 0.0, 1.0, 0.1, 0.0, -0.4)


# ----------------------------------------------------------------------------------------
# Decoding pymavlink's own frames


def test_highres_imu_from_the_vendor_encoder_becomes_an_imu_sample_in_si_units() -> None:
    frame = highres(vendor(sys_id=7))
    assert frame[0] == 0xFD  # MAVLink 2 framing
    assert frame[7] | frame[8] << 8 | frame[9] << 16 == 105  # HIGHRES_IMU's id in the header
    dec = MavlinkDecoder()
    out = dec.feed(frame, t_ns=42)
    assert out == [
        ImuSample(42, 123_456_789_000, 7, f32(0.1), f32(-0.2), f32(0.3), f32(0.5), f32(-0.25), f32(-9.81))
    ]
    assert (dec.frames_decoded, dec.bad_frames, dec.ignored) == (1, 0, 0)


def test_attitude_from_the_vendor_encoder_becomes_an_attitude_sample() -> None:
    values = (0.3, -0.05, 1.5, 0.7, 0.01, -1.2)
    out = MavlinkDecoder().feed(attitude(vendor(sys_id=3), 4321, values), t_ns=5)
    assert out == [AttitudeSample(5, 4_321_000_000, 3, *(f32(v) for v in values))]


def test_flight_controller_heartbeat_is_health_and_teaches_its_address() -> None:
    dec = MavlinkDecoder()
    out = dec.feed(heartbeat(vendor(sys_id=2, comp=1)), t_ns=9)
    assert len(out) == 1 and isinstance(out[0], SourceHealth)
    assert (out[0].source, out[0].ok, out[0].state, out[0].t_ns) == (
        "imu",
        True,
        mavlink2.MAV_STATE_ACTIVE,
        9,
    )
    assert dec.flight_controller == (2, 1) and dec.last_heartbeat_ns == 9
    bad = dec.feed(heartbeat(vendor(), status=mavlink2.MAV_STATE_CRITICAL), t_ns=10)
    assert not bad[0].ok and bad[0].state == mavlink2.MAV_STATE_CRITICAL
    # A ground station's (or our own) heartbeat is not a flight controller's.
    assert (
        dec.feed(heartbeat(vendor(sys_id=255, comp=190), autopilot=mavlink2.MAV_AUTOPILOT_INVALID), 11) == []
    )
    assert dec.ignored == 1 and dec.flight_controller == (1, 1)


def test_fields_updated_without_fresh_gyro_and_accel_is_ignored() -> None:
    dec = MavlinkDecoder()
    only_mag = mavlink2.HIGHRES_IMU_UPDATED_XMAG | mavlink2.HIGHRES_IMU_UPDATED_YMAG
    assert dec.feed(highres(vendor(), fields=only_mag), 0) == []
    assert (
        dec.feed(highres(vendor(), fields=GYRO_ACCEL_UPDATED & ~mavlink2.HIGHRES_IMU_UPDATED_ZGYRO), 0) == []
    )
    assert (dec.frames_decoded, dec.bad_frames, dec.ignored) == (0, 0, 2)
    # Extra bits (mag, baro, temperature) next to gyro+accel are fine.
    assert len(dec.feed(highres(vendor(), fields=0x1FFF), 0)) == 1


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_payload_is_a_bad_frame_and_not_emitted(bad: float) -> None:
    dec = MavlinkDecoder()
    assert dec.feed(highres(vendor(), gyro=(0.0, bad, 0.0)), 0) == []
    assert dec.feed(attitude(vendor(), values=(0.0, 0.0, bad, 0.0, 0.0, 0.0)), 0) == []
    assert (dec.frames_decoded, dec.bad_frames, dec.ignored) == (0, 2, 0)
    assert "non-finite" in dec.last_bad_reason
    # Non-finite values in fields the driver does not use do not matter.
    m = vendor()
    frame = m.highres_imu_encode(
        1, 0, 0, -9.8, 0, 0, 0, bad, bad, bad, bad, 0, 0, 0, GYRO_ACCEL_UPDATED
    ).pack(m)
    assert len(dec.feed(frame, 0)) == 1


def test_other_messages_systems_and_imu_instances_are_ignored() -> None:
    m = vendor()
    sys_status = m.sys_status_encode(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(m)
    dec = MavlinkDecoder(system_id=1, imu_instance=0)
    assert dec.feed(sys_status, 0) == []
    assert dec.feed(highres(vendor(sys_id=2)), 0) == []  # another system
    assert dec.feed(highres(m, imu_id=1), 0) == []  # the second IMU
    assert (dec.frames_decoded, dec.bad_frames, dec.ignored) == (0, 0, 3)
    assert len(MavlinkDecoder(imu_instance=None).feed(highres(m, imu_id=1), 0)) == 1


def test_every_imu_is_decoded_with_its_index_by_default() -> None:
    # HIGHRES_IMU id: "Ids are numbered from 0 and map to IMUs numbered from 1" (common.xml)
    m = vendor()
    out = MavlinkDecoder().feed(highres(m) + highres(m, imu_id=1) + highres(m, imu_id=2), 0)
    assert [s.imu_index for s in out] == [0, 1, 2] and all(s.device_id == 1 for s in out)


def test_frames_split_at_every_byte_decode_the_same() -> None:
    m = vendor()
    stream = highres(m) + attitude(m) + heartbeat(m) + highres(m, time_usec=5)
    whole = MavlinkDecoder().feed(stream, 1)
    dec = MavlinkDecoder()
    pieces = [msg for i in range(len(stream)) for msg in dec.feed(stream[i : i + 1], 1)]
    assert pieces == whole and len(whole) == 4 and dec.bad_frames == 0


def test_truncated_frame_at_a_datagram_end_is_counted_and_the_next_datagram_decodes() -> None:
    m = vendor()
    frame = highres(m)
    dec = MavlinkDecoder()
    assert dec.feed(frame[:20], 0, datagram=True) == []
    assert dec.bad_frames == 1 and "truncated" in dec.last_bad_reason
    assert len(dec.feed(frame, 0, datagram=True)) == 1
    # On a byte stream the same cut swallows the next frame (MAVLink framing has no resync
    # point); it is counted, and the frame after that decodes.
    stream = MavlinkDecoder()
    out = stream.feed(frame[:20] + frame + attitude(m) + attitude(m), 0)
    assert stream.bad_frames >= 1 and [type(x) for x in out][-1] is AttitudeSample


def test_garbage_never_raises_and_is_counted() -> None:
    dec = MavlinkDecoder()
    assert dec.feed(b"\x00\x01garbage" * 10, 0) == []
    assert dec.bad_frames >= 1 and dec.frames_decoded == 0


def test_refused_command_ack_is_unhealthy() -> None:
    m = vendor()
    dec = MavlinkDecoder()
    ack = m.command_ack_encode(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAV_RESULT_DENIED).pack(m)
    out = dec.feed(ack, 3)
    assert len(out) == 1 and not out[0].ok and "refused" in out[0].detail
    assert dec.acks[mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL] == (mavlink2.MAV_RESULT_DENIED, 3)


# ----------------------------------------------------------------------------------------
# Signing


def signed_vendor(key: bytes, link_id: int = 0, timestamp: int = 1_000_000) -> mavlink2.MAVLink:
    m = vendor()
    m.signing.secret_key, m.signing.sign_outgoing = key, True
    m.signing.link_id, m.signing.timestamp = link_id, timestamp
    return m


def test_signed_frames_are_accepted_unsigned_and_wrong_key_rejected_and_counted() -> None:
    dec = MavlinkDecoder()
    dec.setup_signing(KEY, initial_timestamp=1_000_000)
    good = highres(signed_vendor(KEY))
    assert good[2] & mavlink2.MAVLINK_IFLAG_SIGNED
    assert len(dec.feed(good, 0)) == 1
    assert dec.feed(highres(vendor()), 0) == []  # unsigned
    assert dec.feed(highres(signed_vendor(OTHER_KEY, link_id=3)), 0) == []  # wrong key
    assert dec.feed(good, 0) == []  # the same signed frame replayed
    assert (dec.frames_decoded, dec.bad_frames) == (1, 3)
    assert dec.last_bad_reason == "Invalid signature"


def test_key_file_raw_and_hex(tmp_path) -> None:
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    hexfile = tmp_path / "hex.key"
    hexfile.write_text(KEY.hex().upper() + "\n")
    assert load_signing_key(raw) == KEY == load_signing_key(hexfile)


@pytest.mark.parametrize("content", [b"", bytes(31), bytes(33), b"zz" * 32, ("ab" * 31).encode()])
def test_key_file_errors_are_one_line_and_name_the_file(tmp_path, content: bytes) -> None:
    path = tmp_path / "bad.key"
    path.write_bytes(content)
    with pytest.raises(MavlinkConfigError) as err:
        load_signing_key(path)
    assert isinstance(err.value, UserError)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_missing_key_file(tmp_path) -> None:
    with pytest.raises(MavlinkConfigError, match="missing.key: cannot read"):
        load_signing_key(tmp_path / "missing.key")


# ----------------------------------------------------------------------------------------
# The link against the emulated flight controller (in memory, lock-step)


def run(
    fc: EmulatedFlightController,
    link: MavlinkImuLink,
    fc_end: ByteLink,
    t_from_ns: int,
    t_to_ns: int,
    step_ns: int = 2 * MS,
) -> list:
    out = []
    for t in range(t_from_ns, t_to_ns, step_ns):
        fc.sample(t, IMU, ATT)
        fc.exchange(fc_end, t)
        out += link.poll(t)
    return out


def test_companion_heartbeat_at_1_hz_on_the_injected_clock() -> None:
    fc_end, robot_end = ByteLink.pair()
    link = MavlinkImuLink(robot_end)
    sent = []
    for t in range(0, 5_000 * MS, 10 * MS):
        link.poll(t)
        data = fc_end.recv()
        while data:
            sent += [(t, msg) for msg in vendor().parse_buffer(data)]
            data = fc_end.recv()
    assert [t for t, _ in sent] == [0, 1000 * MS, 2000 * MS, 3000 * MS, 4000 * MS]
    hb = sent[0][1]
    assert hb.get_msgId() == 0 and hb.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb.autopilot == mavlink2.MAV_AUTOPILOT_INVALID
    assert hb.get_srcComponent() == mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
    assert hb.get_msgbuf()[0] == 0xFD
    assert link.heartbeats_sent == 5


def test_requested_rates_change_the_streams_and_are_acknowledged() -> None:
    fc = EmulatedFlightController(seed=3)
    fc_end, robot_end = ByteLink.pair()
    link = MavlinkImuLink(robot_end)
    link.request_rates(highres_imu_hz=250, attitude_hz=50)
    assert not link.rates_acknowledged() and link.rates_pending
    run(fc, link, fc_end, 0, 100 * MS)  # heartbeat -> target learned -> requests -> acks
    assert link.rates_acknowledged() and not link.rates_pending
    assert fc.imu_rate_hz == pytest.approx(250) and fc.attitude_rate_hz == pytest.approx(50)
    assert [text for _, text in fc.events] == [
        "HIGHRES_IMU rate 250 Hz (SET_MESSAGE_INTERVAL)",
        "ATTITUDE rate 50 Hz (SET_MESSAGE_INTERVAL)",
    ]
    out = run(fc, link, fc_end, 100 * MS, 1100 * MS)
    assert sum(isinstance(m, ImuSample) for m in out) == 250
    assert sum(isinstance(m, AttitudeSample) for m in out) == 50
    assert link.stats["bad_frames"] == 0 and fc.decoder.bad_frames == 0


def test_rate_request_waits_for_a_heartbeat_and_is_retried_until_it_gives_up() -> None:
    fc_end, robot_end = ByteLink.pair()
    link = MavlinkImuLink(robot_end, rate_attempts=3)
    link.request_rates(500, 100)

    def commands(t):
        found = []
        data = fc_end.recv()
        while data:
            found += [m for m in vendor().parse_buffer(data) if m.get_type() == "COMMAND_LONG"]
            data = fc_end.recv()
        return found

    link.poll(0)
    assert commands(0) == []  # no flight controller heard yet
    fc_end.send(heartbeat(vendor(sys_id=4, comp=1)))
    sends, health = [], []
    for t in range(10 * MS, 5_000 * MS, 10 * MS):
        health += [m for m in link.poll(t) if isinstance(m, SourceHealth) and not m.ok]
        sends += [(t, c) for c in commands(t)]
    # One request outstanding at a time: HIGHRES_IMU three times, then ATTITUDE.
    assert [(t, c.param1) for t, c in sends] == [
        (10 * MS, 105.0),
        (1010 * MS, 105.0),
        (2010 * MS, 105.0),
        (3010 * MS, 30.0),
        (4010 * MS, 30.0),
    ]
    c = sends[0][1]
    assert (c.get_msgId(), c.command, c.param1, c.param2) == (76, 511, 105.0, 2000.0)
    assert (c.target_system, c.target_component) == (4, 1)
    assert any("no COMMAND_ACK" in h.detail for h in health)
    assert not link.rates_acknowledged() and link.rates_unacknowledged == {105}
    assert [c.confirmation for _, c in sends[:3]] == [0, 1, 2]  # COMMAND_LONG retransmissions
    assert link.rates_pending  # ATTITUDE's third attempt is still out
    for t in range(5_000 * MS, 7_100 * MS, 10 * MS):
        link.poll(t)
    # both given up on: nothing left to wait for (the checks report the rates they measure)
    assert not link.rates_pending and link.rates_unacknowledged == {105, 30}


def test_after_the_clock_changes_its_epoch_requests_and_heartbeats_go_on_on_the_new_clock() -> None:
    """A HardwareIO that finds a lock-step bike swaps its wall clock (here 5 s since it was made) for
    the bike's (0.002 s): restart_clock() forgets the old clock's times, or every ack would look
    older than its request and the companion heartbeat would wait 5 s."""
    fc = EmulatedFlightController(seed=3)
    fc_end, robot_end = ByteLink.pair()
    link = MavlinkImuLink(robot_end)
    link.request_rates(highres_imu_hz=250, attitude_hz=50)
    fc.sample(0, IMU, ATT)
    fc.exchange(fc_end, 0)  # its HEARTBEAT names it
    link.poll(5_000 * MS)  # on the old clock: the first request and the companion heartbeat go out
    assert link.heartbeats_sent == 1 and link.rates_pending
    link.restart_clock()
    run(fc, link, fc_end, 2 * MS, 100 * MS)
    assert link.rates_acknowledged() and not link.rates_pending
    assert fc.imu_rate_hz == pytest.approx(250) and fc.attitude_rate_hz == pytest.approx(50)
    assert link.heartbeats_sent == 2  # at once on the new clock, not 5 s later


def test_heartbeat_loss_is_reported_once() -> None:
    fc_end, robot_end = ByteLink.pair()
    link = MavlinkImuLink(robot_end, heartbeat_timeout_s=0.5)
    fc_end.send(heartbeat(vendor()))
    assert [m.ok for m in link.poll(0) if isinstance(m, SourceHealth)] == [True]
    lost = [m for t in range(0, 2000 * MS, 100 * MS) for m in link.poll(t) if isinstance(m, SourceHealth)]
    assert len(lost) == 1 and not lost[0].ok and lost[0].t_ns == 600 * MS


def test_raw_bytes_are_returned_for_logging() -> None:
    fc = EmulatedFlightController(seed=0)
    fc_end, robot_end = ByteLink.pair()
    link = MavlinkImuLink(robot_end, log_raw=True)
    fc.sample(0, IMU, ATT)
    fc.sample(2 * MS, IMU, ATT)
    sent = fc.outgoing()
    fc_end.send(sent)
    out = link.poll(2 * MS)
    rx = [m for m in out if isinstance(m, MavlinkBytes) and m.direction == "rx"]
    tx = [m for m in out if isinstance(m, MavlinkBytes) and m.direction == "tx"]
    assert b"".join(m.data for m in rx) == sent
    assert [m.get_type() for m in vendor().parse_buffer(tx[0].data)] == ["HEARTBEAT"]
    replay = MavlinkDecoder().feed(b"".join(m.data for m in rx), 2 * MS)
    assert replay == [m for m in out if not isinstance(m, MavlinkBytes)]


def test_signed_link_with_the_emulator_and_a_wrong_key() -> None:
    fc = EmulatedFlightController(seed=0, signing_key=KEY, signing_timestamp=10_000)
    fc_end, robot_end = ByteLink.pair()
    link = MavlinkImuLink(robot_end, signing_key=KEY, signing_timestamp=10_000, link_id=2)
    link.request_rates(100, 10)
    out = run(fc, link, fc_end, 0, 200 * MS)
    assert sum(isinstance(m, ImuSample) for m in out) >= 20
    assert link.rates_acknowledged() and fc.imu_rate_hz == pytest.approx(100)
    assert link.stats["bad_frames"] == 0 and fc.decoder.bad_frames == 0

    fc2 = EmulatedFlightController(seed=0, signing_key=KEY, signing_timestamp=10_000)
    fc_end2, robot_end2 = ByteLink.pair()
    wrong = MavlinkImuLink(robot_end2, signing_key=OTHER_KEY, signing_timestamp=10_000)
    out = run(fc2, wrong, fc_end2, 0, 200 * MS)
    assert out == [] and wrong.stats["frames_decoded"] == 0 and wrong.stats["bad_frames"] > 100
    assert fc2.decoder.bad_frames > 0 and fc2.companion_heartbeats_ns == []  # and the other way


def test_bad_options_are_refused() -> None:
    _, end = ByteLink.pair()
    with pytest.raises(MavlinkConfigError, match="heartbeat_timeout_s"):
        MavlinkImuLink(end, heartbeat_timeout_s=0)
    with pytest.raises(MavlinkConfigError, match="signing key"):
        MavlinkImuLink(end, signing_key=b"short")
    link = MavlinkImuLink(end)
    with pytest.raises(MavlinkConfigError, match="stream rate"):
        link.request_rates(-1, 10)


# ----------------------------------------------------------------------------------------
# A real UDP round trip on 127.0.0.1


def test_udp_round_trip_between_the_emulated_fc_and_the_driver() -> None:
    link = MavlinkImuLink("udpin:127.0.0.1:0")  # port 0: the kernel picks a free one
    fc_transport = None
    try:
        host, port = link.transport.local_address
        assert host == "127.0.0.1" and port > 0
        fc_transport = PymavlinkTransport(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        fc = EmulatedFlightController(seed=5)
        link.request_rates(200, 20)
        received: list = []
        deadline = time.monotonic() + 10.0
        k = 0
        # Sim time runs as fast as the loop; the test waits on real arrivals, bounded in time.
        while time.monotonic() < deadline and not (
            link.rates_acknowledged() and sum(isinstance(m, ImuSample) for m in received) >= 200
        ):
            t = k * 2 * MS
            fc.sample(t, IMU, ATT)
            fc.exchange(fc_transport, t)
            received += link.poll(t)
            k += 1
            time.sleep(0.0005)
        assert link.rates_acknowledged(), "rate requests not acknowledged over UDP within 10 s"
        assert fc.imu_rate_hz == pytest.approx(200) and fc.attitude_rate_hz == pytest.approx(20)
        imu = [m for m in received if isinstance(m, ImuSample)]
        assert len(imu) >= 200 and all(m.device_id == 1 for m in imu)
        assert abs(imu[-1].accel_z_m_s2 + 9.81) < 0.5 and abs(imu[-1].gyro_x_rad_s - 0.1) < 0.05
        assert len(fc.companion_heartbeats_ns) >= 1
        assert link.stats["bad_frames"] == 0
    finally:
        link.close()
        if fc_transport is not None:
            fc_transport.close()


def test_a_bad_connection_string_is_one_line() -> None:
    with pytest.raises(MavlinkConfigError, match="MAVLink connection 'udpin:127.0.0.1'"):
        MavlinkImuLink("udpin:127.0.0.1")
