"""The Rerun sink: a recording that Rerun's own CLI verifies, one series per numeric field, live on loopback
only."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import AxisFeedback, LoopEvent, StateEstimate
from sttw_stack.telemetry.rerun_sink import RerunSink, layout

RERUN = Path(sys.executable).with_name("rerun")


def _rows(path: Path) -> Counter:
    """Rows per entity path on the ``t`` timeline, read back with rerun's own reader."""
    import rerun.chunk

    rows: Counter = Counter()
    for chunk in rerun.chunk.RrdReader(str(path)).stream():
        if "t" in chunk.timeline_names:
            rows[str(chunk.entity_path)] += chunk.num_rows
    return rows


def test_the_run_recording_passes_rerun_rrd_verify(logged_run):
    done = subprocess.run(
        [str(RERUN), "rrd", "verify", str(logged_run.rrd)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert "1 file verified without error" in done.stderr


def test_every_numeric_field_is_one_series_with_every_message(logged_run):
    rows = _rows(logged_run.rrd)
    sink = logged_run.outcome.sink
    estimates = sink.messages("/estimate")
    for name in layout(StateEstimate)[1]:
        assert rows[f"/estimate/{name}"] == len(estimates)
    assert "/estimate/covariance" not in rows  # tuples are not plotted
    for axis in ("steer", "rear", "front"):  # several sources on one topic: a series each
        n = sum(1 for m in sink.messages("/sensors/axis") if m.axis == axis)
        assert n > 0 and rows[f"/sensors/axis/{axis}/position_rad"] == n
    assert rows["/loop/event"] == len(sink.messages("/loop/event"))
    assert not any(path.startswith("/raw/") for path in rows)  # raw frames stay in the MCAP log


def test_layout_keys_messages_by_a_leading_string_field():
    assert layout(AxisFeedback) == ("axis", ("position_rad", "velocity_rad_s", "axis_state", "axis_error"))
    assert layout(StateEstimate)[0] is None and "valid" in layout(StateEstimate)[1]


def test_cli_run_writes_both_files(tmp_path, capsys):
    from sttw_stack.app.cli import main

    code = main(
        [
            "sim",
            "--scenario",
            "steady-drift",
            "--duration",
            "0.2",
            "--json",
            "--log",
            str(tmp_path / "a.mcap"),
            "--rerun",
            str(tmp_path / "a.rrd"),
        ]
    )
    assert code == 0
    from sttw_stack.telemetry.log_reader import log_info

    info = log_info(tmp_path / "a.mcap")
    assert info.complete and {t.topic: t.count for t in info.topics}["/estimate"] == 10
    assert _rows(tmp_path / "a.rrd")["/estimate/roll_rad"] == 10


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening(port: int) -> list[str]:
    """Local addresses (hex, as /proc/net/tcp* spells them) listening on ``port``."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            if state == "0A" and int(local.rsplit(":", 1)[1], 16) == port:
                found.append(local.rsplit(":", 1)[0])
    return found


def test_a_live_server_listens_on_loopback_only_and_stops_on_close(tmp_path):
    port = _free_port()
    sink = RerunSink(tmp_path / "live.rrd", live=True, port=port)
    try:
        sink.write("/loop/event", LoopEvent(0, "stop", "test"))
        assert _listening(port) == ["0100007F"]  # 127.0.0.1, nothing else
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass
        with pytest.raises(UserError, match="cannot start"):
            RerunSink(None, live=True, port=port)  # the port is taken
    finally:
        sink.close()
    deadline = time.monotonic() + 10.0  # the server shuts down in the background: give it a bounded while
    while _listening(port) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _listening(port) == []


def test_the_sink_needs_a_file_or_a_viewer_and_refuses_writes_after_close(tmp_path):
    with pytest.raises(UserError, match="needs a recording file"):
        RerunSink()
    sink = RerunSink(tmp_path / "x.rrd")
    sink.close()
    sink.close()
    with pytest.raises(RuntimeError, match="after close"):
        sink.write("/loop/event", LoopEvent(0, "k", "d"))


# ----------------------------------------------------------------------------------------
# The 3D scene and the blueprint's entities


def _columns(path: Path, entity: str, component: str) -> list:
    """Every value of one component of one entity in the recording, in file order."""
    import rerun.chunk

    out: list = []
    for chunk in rerun.chunk.RrdReader(str(path)).stream():
        if str(chunk.entity_path) == entity:
            batch = chunk.to_record_batch()
            if component in batch.schema.names:
                out += [
                    v[0] for v in batch.column(component).to_pylist() if v
                ]  # each row: its first instance
    return out


def _entities(path: Path) -> set[str]:
    import rerun.chunk

    return {str(chunk.entity_path) for chunk in rerun.chunk.RrdReader(str(path)).stream()}


def test_the_recording_holds_the_3d_bike_its_path_the_floor_and_every_blueprint_series(logged_run):
    from sttw_stack.telemetry.rerun_sink import EXTRA_SERIES

    entities = _entities(logged_run.rrd)
    for name in ("truth", "estimate"):
        for part in (
            "",
            "/frame",
            "/body",
            "/rear_wheel",
            "/fork",
            "/fork/steer",
            "/fork/steer/wheel",
            "/fork/steer/stem",
        ):
            assert f"/world/{name}{part}" in entities, f"/world/{name}{part}"
        assert f"/world/path/{name}" in entities
    assert {"/world", "/world/floor"} <= entities
    for _name, contents in EXTRA_SERIES:  # what the blueprint's views show is in the recording
        for entity in contents:
            if entity.startswith("/control/path/"):
                continue  # a drift circle's: not in this run (its own test below)
            if entity.endswith("/**"):
                assert any(e.startswith(entity[:-3] + "/") for e in entities), entity
            else:
                assert entity in entities, entity
    sink = logged_run.outcome.sink
    truths = sink.messages("/sim/truth")
    rows = _rows(logged_run.rrd)
    assert rows["/world/truth"] == rows["/world/truth/fork/steer"] == len(truths)
    # The truth's bike stands where the simulator says, at every period.
    translations = _columns(logged_run.rrd, "/world/truth", "Transform3D:translation")
    assert len(translations) == len(truths)
    for (x, y, z), truth in zip(translations, truths):
        assert (x, y, z) == pytest.approx((truth.x_m, truth.y_m, 0.0), abs=1e-5)  # float32 in the file
    # With truth, the estimate's bike is placed at the truth's position of the same period.
    assert _columns(logged_run.rrd, "/world/estimate", "Transform3D:translation")[-1] == pytest.approx(
        translations[-1], abs=1e-6
    )
    # The path trail ends near the bike's last position.
    strip = _columns(logged_run.rrd, "/world/path/truth", "LineStrips3D:strips")[-1]
    assert strip[-1][:2] == pytest.approx(translations[-1][:2], abs=0.06)


def test_the_pose_quaternions_follow_the_papers_signs():
    import numpy as np

    from sttw_stack.telemetry.rerun_sink import _axis_quaternions, _pose_quaternions

    def rotate(q, v):
        x, y, z, w = q
        u = np.array([x, y, z])
        return v + 2 * np.cross(u, np.cross(u, v) + w * v)

    q = _pose_quaternions(np.array([np.pi / 2]), np.array([0.0]))[0]
    assert rotate(q, np.array([1.0, 0, 0])) == pytest.approx(
        [0, 1, 0], abs=1e-12
    )  # heading +90 deg: facing right
    q = _pose_quaternions(np.array([0.0]), np.array([0.3]))[0]
    top = rotate(q, np.array([0, 0, -1.0]))  # a point above the ground (z down)
    assert top[1] > 0 and top[2] == pytest.approx(-np.cos(0.3))  # positive roll leans right
    q = _axis_quaternions(np.array([0, 0, 1.0]), np.array([0.2]))[0]
    assert rotate(q, np.array([1.0, 0, 0]))[1] > 0  # positive steer about the down axis turns right


def test_the_floor_drawn_is_the_floor_driven_on(tmp_path):
    from sim_bridge.plant.floor_view import floor_rectangles
    from sim_bridge.plant.floors import TileFloor
    from sttw_stack.app.config import load_config
    from sttw_stack.app.plugins import run_facts

    config = load_config("variable-friction")
    rects = floor_rectangles(config.io.options, run_facts(config))
    options = config.io.options
    floor = TileFloor(
        tile_m=options.get("tile_m", 0.5),
        mu_min=options.get("friction_min", 0.25),
        mu_max=options.get("friction_max", 0.35),
        seed=config.run.seed,
    )
    from sim_bridge.plant.floor_view import VIEW_HALF_WIDTH_M

    assert len(rects) == (2 * VIEW_HALF_WIDTH_M / floor.tile_m) ** 2  # the tiles around the start
    for cx, cy, hx, hy, mu in rects[:: max(1, len(rects) // 50)]:
        assert hx == hy == floor.tile_m / 2
        assert mu == floor.mu_at(cx, -cy)  # paper Y is MuJoCo's -y


def test_without_truth_the_estimate_is_dead_reckoned_from_its_yaw_rate(tmp_path):
    from sttw_stack.core.params import DEFAULT_PARAMS

    path = tmp_path / "est.rrd"
    sink = RerunSink(path, vehicle=DEFAULT_PARAMS)
    r = DEFAULT_PARAMS.wheel_radius_m
    for k in range(101):  # 1 s at 1 rad/s yaw rate (turning right), 1 m/s
        sink.write("/estimate", StateEstimate(k * 10_000_000, -0.2, 0.1, 0.0, 1.0, -1.0 / r))
    sink.close()
    translations = _columns(path, "/world/estimate", "Transform3D:translation")
    assert len(translations) == 101 and "/world/truth" not in {e for e in _rows(path)}
    x, y, _ = translations[-1]
    # A 1 m arc of radius 1 m turning right: the chord ends at (sin 1, 1 - cos 1) (first-order integration:
    # 1 cm).
    assert (x, y) == pytest.approx((np.sin(1.0), 1 - np.cos(1.0)), abs=0.02)


def test_a_drift_circle_is_drawn_on_the_floor_with_the_loops_centre_and_its_error_as_a_series(tmp_path):
    from sttw_stack.core.msgs import PathState
    from sttw_stack.core.params import DEFAULT_PARAMS

    path = tmp_path / "circle.rrd"
    sink = RerunSink(path, vehicle=DEFAULT_PARAMS)
    for k in range(50):
        error = 0.5 - 0.01 * k
        sink.write(
            "/control/path", PathState(k * 20_000_000, 0.3, 1.6, 1.33, 0.3 + error, 1.6, error, 0.1, -0.06)
        )
        # an estimate with a pose of its own is drawn there, not dead-reckoned
        sink.write(
            "/estimate",
            StateEstimate(k * 20_000_000, -0.26, 0.37, 0.0, 1.5, -17.6, x_m=1.0, y_m=2.0, heading_rad=0.5),
        )
    sink.close()
    ring = _columns(path, "/world/circle/target", "LineStrips3D:strips")
    assert len(ring) == 1  # drawn once: the target did not change
    points = np.asarray(ring[0])
    assert np.hypot(points[:, 0] - 0.3, points[:, 1] - 1.6) == pytest.approx(
        np.full(len(points), 1.33), abs=1e-5
    )
    centre = _columns(path, "/world/circle/centre", "Points3D:positions")
    assert centre and centre[-1][:2] == pytest.approx((0.3, 1.6), abs=1e-6)  # the wanted centre first
    rows = _rows(path)
    assert rows["/control/path/centre_error_m"] == 50
    assert _columns(path, "/world/estimate", "Transform3D:translation")[-1] == pytest.approx((1.0, 2.0, 0.0))


def test_every_successful_mpc_step_plan_is_in_the_recording_from_the_state_it_solved_for(logged_run):
    from sttw_stack.core.msgs import PredictedHorizon, topic_of
    from sttw_stack.telemetry.rerun_sink import PLAN_FIELDS

    sink = logged_run.outcome.sink
    topic = topic_of(PredictedHorizon)
    plans = sink.messages(topic)
    from sttw_stack.telemetry.sinks import Topics

    solved = [s for s in sink.messages(Topics.SOLVER) if s.mode == "mpc"]
    assert plans and len(plans) == len(solved)
    cfg = logged_run.outcome.config.controller_mpc
    estimates = {e.t_ns: e for e in sink.messages("/estimate")}
    for plan in plans:
        assert (
            plan.dt_s == cfg.dt_s
            and len(plan.roll_rad) == cfg.horizon + 1
            and len(plan.rear_wheel_rad_s) == cfg.horizon
        )
        start = estimates[plan.t_ns]  # the plan starts at the state the step was given
        assert plan.roll_rad[0] == pytest.approx(start.roll_rad) and plan.steer_rad[0] == pytest.approx(
            start.steer_rad
        )
    rows = _rows(logged_run.rrd)
    for name, _colour in PLAN_FIELDS:
        assert rows[f"{topic}/{name}"] == len(plans)
        strip = _columns(logged_run.rrd, f"{topic}/{name}", "LineStrips2D:strips")[-1]
        assert [p[0] for p in strip] == pytest.approx(
            [k * cfg.dt_s for k in range(cfg.horizon + 1)], abs=1e-6
        )
        assert [p[1] for p in strip] == pytest.approx(getattr(plans[-1], name), abs=1e-5)  # float32


def test_the_figure_eights_two_circles_are_both_drawn_each_once(tmp_path):
    from sttw_stack.core.msgs import PathState
    from sttw_stack.core.params import DEFAULT_PARAMS

    path = tmp_path / "eight.rrd"
    sink = RerunSink(path, vehicle=DEFAULT_PARAMS)
    centres = ((2.4, 1.9), (2.4, 4.57))
    for k in range(60):  # the loop aims at A, B, A: each circle is drawn once, then both stay
        x, y = centres[(k // 20) % 2]
        sink.write("/control/path", PathState(k * 20_000_000, x, y, 1.33, x + 0.1, y, 0.1, 0.0, 0.0))
    sink.close()
    import rerun.chunk

    rows = []  # every row of the wanted circles: each a list of strips
    for chunk in rerun.chunk.RrdReader(str(path)).stream():
        if str(chunk.entity_path) == "/world/circle/target":
            rows += [v for v in chunk.to_record_batch().column("LineStrips3D:strips").to_pylist() if v]
    assert len(rows[-1]) == 2 and len(rows) <= 2  # drawn when A came, and again (A and B) when B came
    for strip, (x, y) in zip(rows[-1], centres):
        points = np.asarray(strip)
        assert np.hypot(points[:, 0] - x, points[:, 1] - y) == pytest.approx(
            np.full(len(points), 1.33), abs=1e-5
        )
