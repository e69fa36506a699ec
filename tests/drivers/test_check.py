"""The bring-up check (`sttw check`): against the virtual bike in this process (a python-can
virtual bus and an in-memory MAVLink byte link, the bike advanced 1 ms between reads), and
once against `sttw bike` in its own process through the CLI."""

from __future__ import annotations

import io
import itertools
import json
import os
import subprocess
from dataclasses import fields, replace

import can
import pytest

from drivers.bringup.check import CheckError, CheckReport, run_checks
from drivers.can_link import CanLink
from drivers.hardware_io import HardwareIO, HardwareOptions
from drivers.mavlink.imu import ByteLink
from drivers.odrive.axis import axes_from_tables
from drivers.odrive.cansimple import AxisState
from sim_bridge.bike.virtual_bike import VirtualBike
from sttw_stack.app.config import load_config, shipped_config_text, table_from_mapping
from sttw_stack.app.plugins import run_facts
from sttw_stack.core.clock import ManualClock

_channels = itertools.count()
_HARDWARE_KEYS = tuple(f.name for f in fields(HardwareOptions))
AXIS_CHECKS = ("heartbeat", "state", "encoder", "bus voltage")
IMU_CHECKS = ("heartbeat", "HIGHRES_IMU rate", "ATTITUDE rate", "signing", "gravity")
POSE_CHECKS = ("roll", "steer", "rear wheel", "front wheel")


def _with_io(config, **io_changes):
    """``config`` with ``[io]`` keys replaced (a nested table replaces the whole table)."""
    return config.replace(io=replace(config.io, options={**config.io.options, **io_changes}))


class Rig:
    """The virtual bike (its own configuration: its mechanics, its faults) and the stack's
    HardwareIO (the stack's configuration) on one virtual CAN channel and a byte link."""

    def __init__(self, stack_config, bike_config=None) -> None:
        bike_config = bike_config or stack_config
        channel = f"test-check-{os.getpid()}-{next(_channels)}"
        self.buses = [can.Bus(interface="virtual", channel=channel) for _ in range(2)]
        link_stack, link_bike = ByteLink.pair()
        self.bike = VirtualBike.from_config(
            bike_config.io.options,
            run_facts(bike_config),
            self.buses[0],
            link_bike,
            ignore_io_keys=_HARDWARE_KEYS,
        )
        self.clock = ManualClock(self.bike.t_ns)
        table = dict(stack_config.io.options)
        axes = axes_from_tables(table.pop("axes", None))
        options = table_from_mapping(HardwareOptions, table, "io")
        self.can_link = CanLink(self.buses[1])
        self.sent: list[can.Message] = []
        send = self.can_link.send

        def recording_send(msg: can.Message) -> None:
            self.sent.append(msg)
            send(msg)

        self.can_link.send = recording_send  # type: ignore[method-assign]
        self.hw = HardwareIO(
            options,
            axes,
            stack_config.controller_mpc.dt_s,
            self.clock,
            can_link=self.can_link,
            mavlink_transport=link_stack,
        )
        self.hw.open()
        self.config = stack_config

    def wait(self) -> None:
        self.clock.set(self.bike.advance_to(self.clock.now_ns() + 1_000_000))

    def check(self, **kwargs) -> CheckReport:
        kwargs.setdefault("duration_s", 2.0)
        kwargs.setdefault("out", io.StringIO())
        facts = run_facts(self.config)
        return run_checks(self.config.io.options, facts, hardware=self.hw, wait=self.wait, **kwargs)

    def close(self) -> None:
        self.hw.close()
        self.buses[0].shutdown()


@pytest.fixture
def rig_factory():
    rigs: list[Rig] = []

    def make(stack_config=None, bike_config=None) -> Rig:
        rigs.append(Rig(stack_config or load_config("virtual-bike"), bike_config))
        return rigs[-1]

    yield make
    for r in rigs:
        r.close()


def _failed(report: CheckReport) -> list[str]:
    return [c.name for c in report.checks if c.status == "fail"]


def test_every_check_passes_against_the_virtual_bike_held_in_its_drift(rig_factory):
    rig = rig_factory()
    report = rig.check(expect_pose="drift")
    names = [c.name for c in report.checks]
    for axis in ("steer", "rear", "front"):
        assert [f"{axis}: {c}" for c in AXIS_CHECKS] == [n for n in names if n.startswith(f"{axis}:")]
    assert [f"imu: {c}" for c in IMU_CHECKS] == [n for n in names if n.startswith("imu:")]
    assert [f"pose: {c}" for c in POSE_CHECKS] == [n for n in names if n.startswith("pose:")]
    assert report.passed and _failed(report) == [], report.table()
    assert report.exit_code == 0
    # rates are measured, not assumed: the bike's ODrives at 10 / 100 Hz, the IMU at 500 / 100 Hz
    assert "10.0 Hz" in report.by_name("rear: heartbeat").detail
    assert "24.00 V" in report.by_name("front: bus voltage").detail
    assert report.by_name("imu: signing").detail.startswith("unsigned")
    # listening only: the stack sent nothing but RTR requests, the bike is still held, every node IDLE
    assert rig.sent and all(m.is_remote_frame for m in rig.sent)
    assert not rig.bike.released
    assert all(rig.hw.axis_states[a] == AxisState.IDLE for a in ("steer", "rear", "front"))
    json.dumps(report.to_dict())  # the --json object


def test_a_wrong_steer_direction_in_the_configuration_fails_only_the_steer_sign_check(rig_factory):
    bike_config = load_config("virtual-bike")
    stack_config = _with_io(bike_config, axes={"steer": {"direction": -1}})  # the bike keeps its mechanics
    report = rig_factory(stack_config, bike_config).check(expect_pose="drift")
    assert _failed(report) == ["pose: steer"], report.table()
    assert "flip [io.axes.steer] direction" in report.by_name("pose: steer").detail
    assert "flip" not in report.by_name("pose: rear wheel").detail
    assert report.exit_code == 1


def test_a_silent_node_fails_its_heartbeat_check(rig_factory):
    stack_config = load_config("virtual-bike")
    bike_config = _with_io(stack_config, faults={"silent_node": "rear", "silent_at_s": 0.0})
    report = rig_factory(stack_config, bike_config).check()
    failed = _failed(report)
    assert "rear: heartbeat" in failed and all(name.startswith("rear:") for name in failed), report.table()
    assert "no heartbeat from node 1" in report.by_name("rear: heartbeat").detail
    assert report.by_name("steer: heartbeat").status == "pass"
    assert report.exit_code == 1


def test_without_a_person_the_hand_sign_checks_are_skipped_and_the_exit_code_is_0(rig_factory):
    report = rig_factory().check(interactive=False)
    hand = [c for c in report.checks if c.name.startswith("sign:")]
    assert [c.name for c in hand] == ["sign: roll", "sign: steer", "sign: rear wheel"]
    assert all(c.status == "skip" for c in hand)
    assert report.passed and report.exit_code == 0, report.table()
    assert "SKIPPED" not in report.table() and "3 skipped" in report.table()


def test_interactive_sign_checks_judge_the_live_data(rig_factory):
    """Nobody can move the virtual bike: the checks see its held drift (leaning right, +20.8 deg:
    pass; bars counter-steered left, -15 deg: fail; rear wheel rolling forward: pass)."""
    prompts: list[str] = []
    report = rig_factory().check(interactive=True, prompt=prompts.append)
    assert len(prompts) == 3 and "lean the robot right" in prompts[0].lower()
    assert report.by_name("sign: roll").status == "pass"
    assert report.by_name("sign: steer").status == "fail"
    assert report.by_name("sign: rear wheel").status == "pass"


def test_a_signed_link_passes_the_signing_check_and_a_wrong_key_fails_it(rig_factory, tmp_path):
    key, other = tmp_path / "fc.key", tmp_path / "other.key"
    key.write_text("11" * 32)
    other.write_text("22" * 32)
    signed = _with_io(load_config("virtual-bike"), mavlink_signing_key=str(key))
    report = rig_factory(signed).check()
    assert report.by_name("imu: signing").status == "pass", report.table()
    assert report.by_name("imu: signing").detail.startswith("signed")
    wrong = rig_factory(_with_io(signed, mavlink_signing_key=str(other)), signed).check()
    assert wrong.by_name("imu: signing").status == "fail"
    assert "refused" in wrong.by_name("imu: signing").detail


def test_a_configuration_without_a_hardware_backend_is_a_one_line_error(capsys):
    from sttw_stack.app.cli import main

    assert main(["check", "steady-drift"]) == 2  # [io] backend = "sim"
    err = capsys.readouterr().err
    assert "[io] backend" in err and 'expected "hardware"' in err and len(err.strip().splitlines()) == 1
    config = load_config("virtual-bike")
    with pytest.raises(CheckError, match="duration"):
        run_checks(config.io.options, run_facts(config), duration_s=0.0)


def test_the_cli_refuses_an_unknown_configuration_with_exit_code_2(capsys):
    from sttw_stack.app.cli import main

    assert main(["check", "/nonexistent/robot.toml"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sttw: error:") and len(err.strip().splitlines()) == 1


# ---------------------------------------------------------------------------------------
# Against `sttw bike` in its own process


@pytest.mark.wall_clock
@pytest.mark.slow
def test_sttw_check_passes_against_sttw_bike_in_another_process(tmp_path, sttw_processes, free_udp_port):
    group, can_port, mav_port = "239.74.163.97", free_udp_port(), free_udp_port()
    config = tmp_path / "bike.toml"
    config.write_text(
        shipped_config_text("virtual-bike")
        .replace('can_channel = "239.74.163.2"', f'can_channel = "{group}"')
        .replace("can_port = 43113", f"can_port = {can_port}")
        .replace('mavlink = "udpin:127.0.0.1:14550"', f'mavlink = "udpin:127.0.0.1:{mav_port}"')
    )
    bike = sttw_processes.start(
        "bike",
        "--can-channel",
        group,
        "--can-port",
        str(can_port),
        "--mavlink",
        f"udpout:127.0.0.1:{mav_port}",
        "--duration",
        "60",
    )
    check = sttw_processes.start(
        "check", str(config), "--expect-pose", "drift", "--json", "--duration", "2", stdin=subprocess.DEVNULL
    )
    out, err = check.communicate(timeout=90)
    log = sttw_processes.stop(bike)
    report = json.loads(out)
    failed = [c for c in report["checks"] if c["status"] == "fail"]
    assert check.returncode == 0 and report["passed"] and not failed, (failed, err[-1000:], log[-1000:])
    assert {c["name"] for c in report["checks"] if c["status"] == "skip"} == {
        "sign: roll",
        "sign: steer",
        "sign: rear wheel",
    }
    assert "released" not in log  # nothing was armed: the bike stayed held


def test_each_imu_is_reported_and_a_missing_second_one_is_a_warning(rig_factory):
    stack = load_config("virtual-bike")
    assert stack.io.options.get("imus", 2) == 2  # the stack expects two IMUs (the default)
    report = rig_factory(stack).check()
    assert report.by_name("imu 1: HIGHRES_IMU rate").status == "pass"
    assert report.by_name("imu 1: agreement").status == "pass"  # its specific force against the primary's
    # a flight controller with one IMU where the configuration says two: a warning, not a failure
    rig = rig_factory(stack, _with_io(stack, imus=1))
    report = rig.check()
    missing = report.by_name("imu 1: HIGHRES_IMU rate")
    assert (
        missing.status == "warn" and "no HIGHRES_IMU with id 1 ([io] imus = 2 expects it)" in missing.detail
    )
    assert report.passed and "1 warned" in report.table()
    assert report.by_name("imu: HIGHRES_IMU rate").status == "pass"
