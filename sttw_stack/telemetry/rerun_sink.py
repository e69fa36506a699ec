"""The Rerun sink: every message's numbers as time series in a ``.rrd`` file and/or a live viewer.

Layout, derived from the message registry (no per-type code): each ``int``/``float``/``bool``
field of a message on ``topic`` is a scalar series at entity ``<topic>/<field>`` (bools as
0/1), on the timeline ``t`` (the message's ``t_ns`` as a duration). A message whose second
field is a string (the first after ``t_ns``: :class:`~sttw_stack.core.msgs.AxisFeedback`'s ``axis``,
:class:`~sttw_stack.core.msgs.SourceHealth`'s ``source``) names one of several sources on the same
topic, so its series go under ``<topic>/<that value>/<field>`` and three axes do not mix
into one line. Other strings, bytes and tuples (the covariance) are not plotted; the MCAP log
keeps everything. :class:`~sttw_stack.core.msgs.LoopEvent` is a ``TextLog`` at ``/loop/event``.
Topics under ``/raw/`` (CAN frames, MAVLink bytes) are left out by default: their numbers
(identifiers, flags) are no time series. A default blueprint puts each state and input
beside its reference and the truth (one time-series view per quantity) and the events below.

The 3D scene (with the vehicle's parameters, as every run's sink has): under ``/world``, the
paper's world frame (X forward, Y right, Z down: ``ViewCoordinates.FRD``),

- ``/world/truth`` and ``/world/estimate``: the bike -- frame (a box from the rear to the front
  axle), body (an ellipsoid at the centre of mass), rear wheel, and ``fork`` (the steering axis
  with the caster angle, turned by the steer angle; the front wheel on it) -- sized from
  :class:`~sttw_stack.core.params.VehicleParams` (wheelbase, trail, wheel radius, COM, caster).
  The truth's is placed by the simulator's pose (rear contact ``x_m``, ``y_m``, heading, roll,
  steer). The estimate has no position: it is drawn at the truth's position and heading of the
  same period where there is truth (so the two bikes differ by the estimated roll and steer),
  and elsewhere (a robot) dead-reckoned from its own yaw rate and front-wheel speed
  (``-omega_f r`` along the heading, which ignores the drift's side slip: the path drifts), unless it
  carries a pose of its own;
- ``/world/path/truth`` and ``/world/path/estimate``: the path trail as a line strip (a point
  every :data:`PATH_SPACING_M`);
- ``/world/floor``: the friction regions under it as boxes coloured by mu (from low, blue, to
  high, brown), when the run hands the sink a floor (the simulator's: :mod:`sttw_stack.app.plugins`);
- ``/world/circle/target`` and ``/world/circle/centre``: a drift circle placed in the world
  (:class:`~sttw_stack.core.msgs.PathState`): the wanted circle on the floor and the outer loop's
  estimate of the drift's centre (its error over time is a series, ``/control/path/centre_error_m``).
  An estimate with a pose of its own (``x_m``, ``y_m``, ``heading_rad``) is drawn there.

The blueprint adds views of mu-hat against the mu under the tyre, the solver's time and
iterations and the estimator's health (validity, friction std, each source's ok flag). The
MPC's predicted horizon is not drawn: the loop publishes no message that carries it.

Cost: the control loop's ``write`` only appends to a buffer (well under a microsecond); a
worker thread turns the buffer into columns every :data:`SEND_INTERVAL_S` and sends them
with ``send_columns`` (one call per series: ~0.1 ms each on this machine, hence not on the
loop's thread). A live server binds 127.0.0.1 only. :meth:`RerunSink.close` sends the rest,
flushes and ends the recording so the file passes ``rerun rrd verify``.
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from sttw_stack.core.errors import UserError
from sttw_stack.core.fileio import check_output_path
from sttw_stack.core.msgs import (
    INPUT_FIELDS,
    REGISTRY,
    STATE_FIELDS,
    GroundTruth,
    LoopEvent,
    PathState,
    PredictedHorizon,
    SourceHealth,
    StateEstimate,
    field_types,
    topic_of,
)

#: Longest wall time (s) between two sends of the buffer to Rerun.
SEND_INTERVAL_S = 0.2
#: Rerun's default gRPC port.
DEFAULT_PORT = 9876
#: Topics starting with one of these are not sent (raw wire traffic; it is in the MCAP log).
EXCLUDED_PREFIXES: tuple[str, ...] = ("/raw/",)
#: The timeline every series is on (the I/O source's clock).
TIMELINE = "t"
#: The only address a live server listens on: never all interfaces.
LIVE_BIND_IP = "127.0.0.1"
#: Event kinds shown as warnings in the viewer (the rest as info); shared with the MCAP log.
from sttw_stack.telemetry.sinks import WARNING_EVENTS, Sink, Topics  # noqa: E402

_NUMERIC = (int, float, bool)

#: Spacing (m) of the path trail's points.
PATH_SPACING_M = 0.05
#: The 3D scene's root (the paper's world frame).
WORLD = "/world"
#: Colours (RGBA) of the truth's bike and the estimate's (translucent: it overlays the truth).
TRUTH_RGBA = (60, 60, 70, 255)
ESTIMATE_RGBA = (255, 140, 0, 150)
#: The wanted drift circle's colour.
CIRCLE_RGBA = (30, 160, 70, 255)
#: Floor colours of the lowest and the highest mu drawn.
LOW_MU_RGB, HIGH_MU_RGB = np.array([90, 150, 220]), np.array([150, 95, 50])


def live_url(port: int = DEFAULT_PORT) -> str:
    """The URL a viewer connects to (``rerun --connect URL``) for a live server on ``port``."""
    return f"rerun+http://{LIVE_BIND_IP}:{port}/proxy"


@cache
def layout(cls: type) -> tuple[str | None, tuple[str, ...]]:
    """(key field or None, numeric fields) of message type ``cls`` (see the module docstring)."""
    types = field_types(cls)
    key = types[1][0] if len(types) > 1 and types[1][1] is str else None
    numeric = tuple(name for name, kind in types[1:] if kind in _NUMERIC)
    return key, numeric


def _path(*parts: str) -> str:
    """An entity path from topic-like parts ("/a/b") and free text (escaped per part)."""
    out = []
    for part in parts:
        out += [rr.escape_entity_path_part(p) for p in part.split("/") if p]
    return "/" + "/".join(out)


#: Time-series views beyond the states and inputs: (name, entity paths; "/**" for every source of a topic).
EXTRA_SERIES: tuple[tuple[str, tuple[str, ...]], ...] = (
    (
        "mu: estimate vs under the tyre",
        (
            f"{Topics.ESTIMATE}/friction_coefficient",
            f"{Topics.TRUTH}/mu_rear",
            f"{Topics.REFERENCE}/friction_coefficient",
        ),
    ),
    ("solver time (s)", (f"{Topics.SOLVER}/solve_time_s",)),
    (
        "drift circle: centre error (m), offsets",
        tuple(
            f"{topic_of(PathState)}/{name}"
            for name in ("centre_error_m", "radius_offset_m", "yaw_rate_offset_rad_s")
        ),
    ),
    ("solver iterations", (f"{Topics.SOLVER}/iterations",)),
    (
        "estimator health",
        (f"{Topics.ESTIMATE}/valid", f"{Topics.ESTIMATE}/friction_std", f"{topic_of(SourceHealth)}/**"),
    ),
)


#: The MPC plan's states drawn (the ones of similar scale, rad and rad/s) and their colours.
PLAN_FIELDS: tuple[tuple[str, tuple[int, int, int]], ...] = (
    ("steer_rad", (66, 133, 244)),
    ("roll_rad", (219, 68, 55)),
    ("yaw_rate_rad_s", (15, 157, 88)),
)


def default_blueprint(scene: bool = True) -> rrb.Blueprint:
    """The 3D scene (``scene``) beside one time-series view per state and input (every topic that
    carries it: estimate, reference, truth), friction, solver and estimator health; events below."""
    views = []
    for name in (*STATE_FIELDS, *INPUT_FIELDS):
        contents = [
            _path(topic, name)
            for topic, cls in sorted(REGISTRY.items())
            if not topic.startswith(EXCLUDED_PREFIXES) and layout(cls)[0] is None and name in layout(cls)[1]
        ]
        views.append(rrb.TimeSeriesView(name=name, origin="/", contents=contents))
    views += [
        rrb.TimeSeriesView(name=name, origin="/", contents=list(contents)) for name, contents in EXTRA_SERIES
    ]
    views.append(
        rrb.Spatial2DView(
            name="MPC plan: steer, roll (rad), yaw rate (rad/s) vs s ahead",
            origin=_path(topic_of(PredictedHorizon)),
        )
    )
    series = rrb.Grid(*views)
    events = rrb.TextLogView(name="events", origin=_path("/loop/event"))
    top: Any = series
    if scene:
        # An orbit camera behind and above the start, looking at where a right-turning drift circle
        # (yaw rate > 0, every shipped target; radius ~1-2 m) lies; z is down, so "up" is -Z.
        eye = rrb.EyeControls3D(
            kind="Orbital", position=[-2.3, 0.9, -2.0], look_target=[0.3, 0.9, 0.0], eye_up=[0.0, 0.0, -1.0]
        )
        top = rrb.Horizontal(
            rrb.Spatial3DView(name="bike", origin=WORLD, eye_controls=eye), series, column_shares=[2, 3]
        )
    return rrb.Blueprint(rrb.Vertical(top, events, row_shares=[4, 1]), collapse_panels=True)


def _pose_quaternions(heading: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(n, 4) xyzw quaternions of R = Rz(heading) Rx(roll): yaw about the world's down axis, then
    the lean about the bike's forward axis (positive roll leans right, positive heading turns right)."""
    cz, sz, cx, sx = np.cos(heading / 2), np.sin(heading / 2), np.cos(roll / 2), np.sin(roll / 2)
    return np.stack([cz * sx, sz * sx, sz * cx, cz * cx], axis=1)


def _axis_quaternions(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(n, 4) xyzw quaternions of a rotation by ``angle`` about the unit ``axis``."""
    half = angle / 2
    return np.concatenate([np.outer(np.sin(half), axis), np.cos(half)[:, None]], axis=1)


def _mu_colours(mu: np.ndarray) -> np.ndarray:
    """RGB per mu, from LOW_MU_RGB at the lowest drawn to HIGH_MU_RGB at the highest."""
    lo, hi = float(np.min(mu)), float(np.max(mu))
    w = (mu - lo) / (hi - lo) if hi > lo else np.full_like(mu, 0.5)
    return (LOW_MU_RGB[None, :] * (1 - w[:, None]) + HIGH_MU_RGB[None, :] * w[:, None]).astype(np.uint8)


class _Scene:
    """The 3D bike, its path and the floor (see the module docstring); runs on the sink's worker thread."""

    def __init__(self, recording: rr.RecordingStream, vehicle: Any, floor: list | None) -> None:
        self.recording = recording
        self.vehicle = vehicle
        caster = np.radians(vehicle.caster_deg)
        # The steering axis, pointing down (body z is down), tilted forward at its foot by the caster.
        self.steer_axis = np.array([np.sin(caster), 0.0, np.cos(caster)])
        self.paths: dict[str, list[tuple[float, float]]] = {"truth": [], "estimate": []}
        self.truth_pose: dict[int, tuple[float, float, float]] = {}  # t_ns -> (x, y, heading), recent periods
        self.reckoned: tuple[int, float, float, float] | None = None  # (t_ns, x, y, heading) of the estimate
        self.target: tuple[float, float, float] | None = None  # the drift circle drawn: (x, y, radius)
        self.targets: list[tuple[float, float, float]] = []  # every wanted circle so far (the figure-8's two)
        self._static(floor)

    def _static(self, floor: list | None) -> None:
        log = self.recording.log
        p = self.vehicle
        r, b, c, a, h = p.wheel_radius_m, p.wheelbase_m, p.trail_m, p.com_to_rear_contact_m, p.com_height_m
        log(WORLD, rr.ViewCoordinates.FRD, static=True)
        if floor:
            rect = np.asarray(floor, dtype=float)
            # A thin slab just below the ground (z down: positive z is below).
            log(
                f"{WORLD}/floor",
                rr.Boxes3D(
                    centers=np.column_stack([rect[:, 0], rect[:, 1], np.full(len(rect), 0.002)]),
                    half_sizes=np.column_stack(
                        [rect[:, 2] * 0.98, rect[:, 3] * 0.98, np.full(len(rect), 0.001)]
                    ),
                    colors=_mu_colours(rect[:, 4]),
                    fill_mode="solid",
                    labels=[f"mu {m:.3f}" for m in rect[:, 4]],
                    show_labels=False,
                ),
                static=True,
            )
        stem_top = -2.2 * r * self.steer_axis  # up the steering axis from its foot on the ground
        for name, rgba in (("truth", TRUTH_RGBA), ("estimate", ESTIMATE_RGBA)):
            base = f"{WORLD}/{name}"
            log(
                f"{base}/frame",
                rr.Boxes3D(
                    centers=[[b / 2, 0.0, -r]],
                    half_sizes=[[b / 2, 0.012, 0.02]],
                    colors=[rgba],
                    fill_mode="solid",
                ),
                static=True,
            )
            log(
                f"{base}/body",
                rr.Ellipsoids3D(
                    centers=[[a, 0.0, -h]], half_sizes=[[0.09, 0.045, 0.05]], colors=[rgba], fill_mode="solid"
                ),
                static=True,
            )
            log(
                f"{base}/rear_wheel",
                rr.Ellipsoids3D(
                    centers=[[0.0, 0.0, -r]], half_sizes=[[r, 0.012, r]], colors=[rgba], fill_mode="solid"
                ),
                static=True,
            )
            # The fork's frame sits where the steering axis meets the ground, the trail c ahead of the front
            # contact.
            log(f"{base}/fork", rr.Transform3D(translation=[b + c, 0.0, 0.0]), static=True)
            log(
                f"{base}/fork/steer/stem",
                rr.LineStrips3D([[[-c, 0.0, -r], stem_top.tolist()]], radii=[0.008], colors=[rgba]),
                static=True,
            )
            log(
                f"{base}/fork/steer/wheel",
                rr.Ellipsoids3D(
                    centers=[[-c, 0.0, -r]], half_sizes=[[r, 0.012, r]], colors=[rgba], fill_mode="solid"
                ),
                static=True,
            )

    def send(
        self, truths: list[GroundTruth], estimates: list[StateEstimate], circles: list[PathState] = ()
    ) -> None:
        """Poses of this batch's truth and estimate, the path trails up to now, the drift circle."""
        if circles:
            self._circle(circles[-1], circles[:-1])
        if truths:
            t = np.array([m.t_ns for m in truths], dtype=np.int64)
            x = np.array([m.x_m for m in truths], dtype=float)
            y = np.array([m.y_m for m in truths], dtype=float)
            heading = np.array([m.heading_rad for m in truths], dtype=float)
            ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(heading)
            if ok.any():
                roll = np.nan_to_num(np.array([m.roll_rad for m in truths], dtype=float))
                steer = np.nan_to_num(np.array([m.steer_rad for m in truths], dtype=float))
                self._pose("truth", t[ok], x[ok], y[ok], heading[ok], roll[ok], steer[ok])
                for ti, xi, yi, hi in zip(
                    t[ok].tolist(), x[ok].tolist(), y[ok].tolist(), heading[ok].tolist()
                ):
                    self.truth_pose[ti] = (xi, yi, hi)
        if estimates:
            self._estimates(estimates)
        # Keep the truth poses of the last few periods only: estimates come in the same batch or the next.
        if len(self.truth_pose) > 256:
            for key in sorted(self.truth_pose)[:-64]:
                del self.truth_pose[key]

    def _circle(self, state: PathState, before: list[PathState] = ()) -> None:
        """The wanted circles (every one the loop has aimed at, drawn again only when one is new: the
        figure-8's two, ``before`` in this batch too) and the loop's centre, at ``state``'s time."""
        self.recording.set_time(TIMELINE, duration=np.timedelta64(int(state.t_ns), "ns"))
        target = (state.target_x_m, state.target_y_m, state.target_radius_m)
        if target != self.target and all(np.isfinite(target)):
            self.target = target
            aimed = [(m.target_x_m, m.target_y_m, m.target_radius_m) for m in (*before, state)]
            new = [t for t in dict.fromkeys(aimed) if t not in self.targets and all(np.isfinite(t))]
            if new:
                self.targets += new
                angle = np.linspace(0.0, 2 * np.pi, 181)
                rings = [
                    np.column_stack(
                        [x + r * np.cos(angle), y + r * np.sin(angle), np.full(len(angle), -0.004)]
                    )
                    for x, y, r in self.targets
                ]
                labels = ["wanted circle"] if len(rings) == 1 else [f"wanted circle {n}" for n in "AB"]
                self.recording.log(
                    f"{WORLD}/circle/target",
                    rr.LineStrips3D(
                        rings,
                        radii=[0.012] * len(rings),
                        colors=[CIRCLE_RGBA] * len(rings),
                        labels=labels[: len(rings)] + ["wanted circle"] * (len(rings) - len(labels)),
                    ),
                )
        self.recording.log(
            f"{WORLD}/circle/centre",
            rr.Points3D(
                [[state.target_x_m, state.target_y_m, -0.004], [state.centre_x_m, state.centre_y_m, -0.004]],
                radii=[0.03, 0.04],
                colors=[CIRCLE_RGBA, ESTIMATE_RGBA],
                labels=["wanted centre", f"centre (error {state.centre_error_m:.2f} m)"],
            ),
        )

    def _estimates(self, estimates: list[StateEstimate]) -> None:
        rows = []
        for m in estimates:
            if not m.valid:
                continue
            own = (m.x_m, m.y_m, m.heading_rad)
            pose = own if all(np.isfinite(own)) else self.truth_pose.get(m.t_ns)
            if pose is None:  # no truth: dead reckoning from the estimate's own yaw rate and wheel speed
                if self.reckoned is None:
                    pose = (0.0, 0.0, 0.0)
                else:
                    t0, x0, y0, h0 = self.reckoned
                    dt = (m.t_ns - t0) / 1e9
                    speed = -m.front_wheel_rad_s * self.vehicle.wheel_radius_m
                    h1 = h0 + m.yaw_rate_rad_s * dt
                    pose = (x0 + speed * np.cos(h0) * dt, y0 + speed * np.sin(h0) * dt, h1)
                if not all(np.isfinite(pose)):
                    continue
                self.reckoned = (m.t_ns, *pose)
            rows.append((m.t_ns, *pose, m.roll_rad, m.steer_rad))
        if rows:
            data = np.array(rows, dtype=float)
            self._pose(
                "estimate",
                data[:, 0].astype(np.int64),
                data[:, 1],
                data[:, 2],
                data[:, 3],
                np.nan_to_num(data[:, 4]),
                np.nan_to_num(data[:, 5]),
            )

    def _pose(
        self,
        name: str,
        t: np.ndarray,
        x: np.ndarray,
        y: np.ndarray,
        heading: np.ndarray,
        roll: np.ndarray,
        steer: np.ndarray,
    ) -> None:
        send = self.recording.send_columns
        times = [rr.TimeColumn(TIMELINE, duration=t.astype("timedelta64[ns]"))]
        base = f"{WORLD}/{name}"
        send(
            base,
            indexes=times,
            columns=rr.Transform3D.columns(
                translation=np.column_stack([x, y, np.zeros_like(x)]),
                quaternion=_pose_quaternions(heading, roll),
            ),
        )
        send(
            f"{base}/fork/steer",
            indexes=times,
            columns=rr.Transform3D.columns(quaternion=_axis_quaternions(self.steer_axis, steer)),
        )
        path = self.paths[name]
        spacing2 = PATH_SPACING_M**2
        for xi, yi in zip(x.tolist(), y.tolist()):  # Python floats: numpy scalars are ~10x slower here
            if not path or (xi - path[-1][0]) ** 2 + (yi - path[-1][1]) ** 2 >= spacing2:
                path.append((xi, yi))
        if len(path) >= 2:
            # The whole trail so far at the batch's last time (the viewer shows the latest strip).
            strip = np.column_stack([np.asarray(path), np.full(len(path), -0.003)])
            self.recording.set_time(TIMELINE, duration=np.timedelta64(int(t[-1]), "ns"))
            self.recording.log(
                f"{WORLD}/path/{name}",
                rr.LineStrips3D(
                    [strip], radii=[0.01], colors=[TRUTH_RGBA if name == "truth" else ESTIMATE_RGBA]
                ),
            )


class RerunSink(Sink):
    """Sends every message's numeric fields to Rerun (see the module docstring).

    Args:
        path: a ``.rrd`` file to record into (its folder must exist; :class:`UserError`
            otherwise), or None.
        live: also serve the recording to viewers (gRPC, 127.0.0.1 only) on ``port``.
        port: the live server's port (default 9876).
        recording_name: shown by the viewer (e.g. the run's name).
        send_interval_s: the longest wall time between two sends of the buffer.
        excluded_prefixes: topics starting with these are not sent.
        vehicle: the vehicle's parameters (:class:`~sttw_stack.core.params.VehicleParams`): with them,
            the 3D scene (the bike, its path; the module docstring) is drawn; None: series only.
        floor: the friction regions to draw under the bike, ``(centre X, centre Y, half X, half Y,
            mu)`` in the paper's world frame (m), or None.

    ``write`` may be called from one thread (the loop's); sending happens on a worker thread.
    An error while sending is raised by the next ``write`` or by ``close``.
    """

    def __init__(
        self,
        path: str | Path | None = None,
        live: bool = False,
        port: int | None = None,
        *,
        recording_name: str = "",
        send_interval_s: float = SEND_INTERVAL_S,
        excluded_prefixes: tuple[str, ...] = EXCLUDED_PREFIXES,
        vehicle: Any = None,
        floor: list | None = None,
    ) -> None:
        if path is None and not live:
            raise UserError(
                "the rerun sink needs a recording file (--rerun FILE.rrd) or a live viewer (--rerun-live)"
            )
        self.path = None if path is None else check_output_path(path)
        self.port = DEFAULT_PORT if port is None else int(port)
        self.send_interval_s = send_interval_s
        self.excluded_prefixes = tuple(excluded_prefixes)
        self.recording = rr.RecordingStream("sttw", make_default=False)
        sinks: list[Any] = []
        if self.path is not None:
            sinks.append(rr.FileSink(str(self.path)))
        if live:
            sinks.append(rr.GrpcServerSink(bind_ip=LIVE_BIND_IP, port=self.port))
        try:
            # A live server binds here.
            self.recording.set_sinks(*sinks, default_blueprint=default_blueprint(scene=vehicle is not None))
        except RuntimeError as exc:  # the bindings' error for a port in use, a file that cannot be created
            self.recording.disconnect()
            where = f"live server on {LIVE_BIND_IP}:{self.port}" if live else f"recording {self.path}"
            raise UserError(f"rerun {where}: cannot start ({exc})") from None
        if recording_name:
            self.recording.send_recording_name(recording_name)
        self._scene = _Scene(self.recording, vehicle, floor) if vehicle is not None else None
        self._buffer: list[tuple[str, Any]] = []
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closing = False
        self._closed = False
        self._error: BaseException | None = None
        #: wall time (s) the worker spent turning buffers into columns and sending them, and how many sends
        self.send_seconds = 0.0
        self.sends = 0
        self._worker = threading.Thread(target=self._run, name="rerun-sink", daemon=True)
        self._worker.start()

    def write(self, topic: str, msg: Any) -> None:
        """Queue ``msg`` for the next send (cheap: the loop's cost is one append)."""
        if self._error is not None:
            raise RuntimeError(f"rerun sink: sending failed: {self._error}") from self._error
        if self._closed:
            raise RuntimeError("rerun sink: write after close")
        if topic.startswith(self.excluded_prefixes):
            return
        with self._lock:
            self._buffer.append((topic, msg))

    def _run(self) -> None:
        while not self._closing:
            self._wake.wait(self.send_interval_s)
            try:
                self.send_pending()
            except BaseException as exc:  # noqa: BLE001 - kept and raised on the loop's thread
                self._error = exc
                return

    def send_pending(self) -> None:
        """Send everything buffered so far (the worker calls this; so does ``close``)."""
        with self._lock:
            batch, self._buffer = self._buffer, []
        if not batch:
            return
        start = time.perf_counter()
        self._send(batch)
        self.send_seconds += time.perf_counter() - start
        self.sends += 1

    def _send(self, batch: list[tuple[str, Any]]) -> None:
        groups: dict[tuple[str, type, str | None], list[Any]] = defaultdict(list)
        for topic, msg in batch:
            cls = type(msg)
            key = layout(cls)[0]
            groups[(topic, cls, getattr(msg, key) if key else None)].append(msg)
        send = self.recording.send_columns
        for (topic, cls, key_value), msgs in groups.items():
            if cls is PredictedHorizon:
                self._plans(topic, msgs)
                continue
            times = rr.TimeColumn(
                TIMELINE, duration=np.array([m.t_ns for m in msgs], dtype="timedelta64[ns]")
            )
            if cls is LoopEvent:
                send(
                    _path(topic),
                    indexes=[times],
                    columns=rr.TextLog.columns(
                        text=[f"{m.kind}: {m.detail}" for m in msgs],
                        level=["WARN" if m.kind in WARNING_EVENTS else "INFO" for m in msgs],
                    ),
                )
                continue
            base = _path(topic) if key_value is None else _path(topic, str(key_value))
            for name in layout(cls)[1]:
                values = np.fromiter((getattr(m, name) for m in msgs), dtype=np.float64, count=len(msgs))
                send(
                    f"{base}/{rr.escape_entity_path_part(name)}",
                    indexes=[times],
                    columns=rr.Scalars.columns(scalars=values),
                )
        if self._scene is not None:
            self._scene.send(
                [m for topic, m in batch if isinstance(m, GroundTruth)],
                [m for topic, m in batch if topic == Topics.ESTIMATE and isinstance(m, StateEstimate)],
                [m for topic, m in batch if isinstance(m, PathState)],
            )

    def _plans(self, topic: str, plans: list[PredictedHorizon]) -> None:
        """Each MPC plan as line strips (seconds ahead, value) of the states :data:`PLAN_FIELDS`, at
        the plan's time: scrubbing the timeline shows the plan the MPC had then."""
        for plan in plans:
            self.recording.set_time(TIMELINE, duration=np.timedelta64(plan.t_ns, "ns"))
            ahead = np.arange(len(plan.steer_rad)) * plan.dt_s
            for name, colour in PLAN_FIELDS:
                values = np.asarray(getattr(plan, name), dtype=np.float64)
                self.recording.log(
                    _path(topic, name),
                    rr.LineStrips2D([np.column_stack([ahead, values])], colors=[colour], labels=[name]),
                )

    def close(self) -> None:
        """Send the rest, flush the recording, end it (the file is then complete); idempotent."""
        if self._closed:
            return
        self._closed = True
        self._closing = True
        self._wake.set()
        self._worker.join()
        try:
            if self._error is None:
                self.send_pending()
            self.recording.flush()
        finally:
            # Ending the stream writes the file's footer and stops a live server.
            self.recording.disconnect()
        if self._error is not None:
            raise RuntimeError(f"rerun sink: sending failed: {self._error}") from self._error

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
