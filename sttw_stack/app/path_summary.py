"""The summary's ``path`` object: how well a drift circle was placed in the world.

A sink (:class:`PathStatistics`) fed every message of the run; it keeps the last lap of positions and
a few sums, nothing that grows with the run. The drift's circle is the circle fitted to the rear
contact's path over the last lap (:func:`~sttw_stack.control.path.circle.fit_circle`), every
:data:`FIT_EVERY_S`: what a person sees on the floor, not the instantaneous centre of rotation (which
swings with every disturbance of the drift state). It is measured on the simulator's truth where there
is one (what the floor saw), else on the estimates that carry a pose.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sttw_stack.control.path.circle import DriftCircle, fit_circle
from sttw_stack.core.msgs import PathState, PhaseState, StateEstimate
from sttw_stack.core.running_stats import TimeWindow
from sttw_stack.telemetry import Topics
from sttw_stack.telemetry.sinks import Sink

#: The drift has settled on the circle once its centre first comes this close to the target (m);
#: the RMS errors count everything after, excursions included.
PATH_SETTLE_M = 0.15
#: How often the last lap is fitted (s).
FIT_EVERY_S = 0.1


class PathStatistics(Sink):
    """The drift circle against the wanted one, accumulated as the run goes.

    Args:
        target: the wanted circle (centre and radius, m, the paper's world frame).
        lap_s: the duration of one lap of the target drift (2 pi / its yaw rate, s): the fit's window.
        source: the position source the run used ("truth", "mocap", "gnss", "none").
    """

    def __init__(self, target: DriftCircle, lap_s: float, source: str) -> None:
        self.target = target
        self.lap_s = float(lap_s)
        self.source = source
        self.measured_on: str | None = None  # "truth" or "estimate"
        self._lap: TimeWindow[tuple[int, float, float]] = TimeWindow(lap_s, time_ns=lambda item: item[0])
        self._first_ns: int | None = None
        self._next_fit_ns: int | None = None
        self._settle_ns: int | None = None
        self._count = 0
        self._sum_centre_sq = 0.0
        self._sum_radius_sq = 0.0
        self._last_heading: float | None = None
        self._turned_rad = 0.0
        self.last_fit: DriftCircle | None = None
        self.fits = 0  # lap fits made

    def write(self, topic: str, msg: Any) -> None:
        if topic == Topics.TRUTH:
            self.measured_on = "truth"
            self._add(msg.t_ns, msg.x_m, msg.y_m, msg.heading_rad)
        elif topic == Topics.ESTIMATE and self.measured_on != "truth" and isinstance(msg, StateEstimate):
            if msg.valid:
                self.measured_on = "estimate"
                self._add(msg.t_ns, msg.x_m, msg.y_m, msg.heading_rad)

    def close(self) -> None:
        return None

    def _add(self, t_ns: int, x: float, y: float, heading: float) -> None:
        if not all(math.isfinite(v) for v in (x, y, heading)):
            return
        if self._last_heading is not None:  # the heading is wrapped to (-pi, pi]: its step, unwrapped
            self._turned_rad += abs((heading - self._last_heading + math.pi) % (2 * math.pi) - math.pi)
        self._last_heading = heading
        self._lap.append((t_ns, x, y))
        if self._first_ns is None:
            self._first_ns = t_ns
        if self._next_fit_ns is None:
            self._next_fit_ns = t_ns + int(self.lap_s * 1e9)  # the first full lap
        if t_ns < self._next_fit_ns:
            return
        self._next_fit_ns = t_ns + int(FIT_EVERY_S * 1e9)
        points = np.array([(px, py) for _, px, py in self._lap])
        circle = fit_circle(points[:, 0], points[:, 1])
        if circle is None:
            return
        self.last_fit = circle
        self.fits += 1
        error = float(np.linalg.norm(circle.centre - self.target.centre))
        if self._settle_ns is None and error <= PATH_SETTLE_M:
            self._settle_ns = t_ns
        if self._settle_ns is not None:
            self._count += 1
            self._sum_centre_sq += error**2
            self._sum_radius_sq += (circle.radius_m - self.target.radius_m) ** 2

    def restart_lap(self) -> None:
        """Forget the lap of positions: the next fit comes a full lap after the next position (a drift
        on this circle begins again: the figure-8's next visit)."""
        self._lap = TimeWindow(self.lap_s, time_ns=lambda item: item[0])
        self._next_fit_ns = None
        self._last_heading = None

    def centre_error_m(self) -> float:
        """The centre error of the last fit (m; NaN before the first lap)."""
        if self.last_fit is None:
            return math.nan
        return float(np.linalg.norm(self.last_fit.centre - self.target.centre))

    def summary(self) -> dict[str, Any]:
        """``centre_error_rms_m`` and ``radius_error_rms_m`` (the lap fits' from the settling on; NaN if
        it never settled), ``settle_s`` (from the first pose, None if never), ``laps`` (the heading's
        turning over 2 pi), ``final_centre_error_m``, ``target`` (centre_m, radius_m),
        ``position_source``, ``measured_on``."""
        settled = self._settle_ns is not None and self._count > 0
        return {
            "centre_error_rms_m": math.sqrt(self._sum_centre_sq / self._count) if settled else math.nan,
            "radius_error_rms_m": math.sqrt(self._sum_radius_sq / self._count) if settled else math.nan,
            "settle_s": (self._settle_ns - self._first_ns) / 1e9 if settled else None,
            "settle_threshold_m": PATH_SETTLE_M,
            "final_centre_error_m": self.centre_error_m(),
            "laps": self._turned_rad / (2 * math.pi),
            "target": {
                "centre_m": [self.target.centre_x_m, self.target.centre_y_m],
                "radius_m": self.target.radius_m,
            },
            "position_source": self.source,
            "measured_on": self.measured_on,
        }


class FigureEightPathStatistics(Sink):
    """The figure-8's two circles against the wanted ones: one :class:`PathStatistics` per circle, fed
    the positions of the ``drift`` phases on that circle only (the supervisor's
    :class:`~sttw_stack.core.msgs.PhaseState`; the circle: the one whose centre the outer loop's
    :class:`~sttw_stack.core.msgs.PathState` targets), its lap window begun again at each visit: every
    fit is of a lap of that circle's drift, none of the switch between them.

    Args:
        targets: the wanted circles (A, B).
        lap_s, source: as :class:`PathStatistics`'s.
    """

    def __init__(self, targets: tuple[DriftCircle, DriftCircle], lap_s: float, source: str) -> None:
        self.circles = tuple(PathStatistics(t, lap_s, source) for t in targets)
        self.source = source
        self._phase: str | None = None
        self._circle: int | None = None
        self._feeding: int | None = None  # the circle being fed (None: not in a drift phase)
        self._visits = [0 for _ in targets]  # drift phases on each circle with a full lap fitted
        self._visit_fits = 0

    def write(self, topic: str, msg: Any) -> None:
        if isinstance(msg, PhaseState):
            self._phase = msg.phase
        elif isinstance(msg, PathState):
            point = np.array([msg.target_x_m, msg.target_y_m])
            self._circle = int(np.argmin([np.linalg.norm(point - c.target.centre) for c in self.circles]))
        feeding = self._circle if self._phase == "drift" else None
        if feeding != self._feeding:
            self._count_visit()
            self._feeding = feeding
            if feeding is not None:
                self.circles[feeding].restart_lap()
                self._visit_fits = self.circles[feeding].fits
        if self._feeding is not None and topic in (Topics.TRUTH, Topics.ESTIMATE):
            self.circles[self._feeding].write(topic, msg)

    def _count_visit(self) -> None:
        """The visit being left counts if a full lap of it was fitted."""
        if self._feeding is None:
            return
        if self.circles[self._feeding].fits > self._visit_fits:
            self._visits[self._feeding] += 1

    def close(self) -> None:
        return None

    def summary(self) -> dict[str, Any]:
        """The worse circle's ``centre_error_rms_m``, ``radius_error_rms_m``, ``settle_s`` (the later
        settling; None if either never settled) and ``final_centre_error_m``; ``laps``: figure-8 laps
        (the fewer of the circles' visits with a full lap of drift); ``circles``: each circle's
        :meth:`PathStatistics.summary` (its ``laps``: its drift's turning there) with its ``visits``;
        ``target`` (both centres, the radius), ``position_source``, ``measured_on``."""
        self._count_visit()
        self._visit_fits = math.inf  # (counted: a second summary does not count it again)
        each = [c.summary() for c in self.circles]
        for one, visits in zip(each, self._visits):
            one["visits"] = visits

        def worst(key: str) -> float:
            values = [one[key] for one in each]
            return math.nan if any(not math.isfinite(v) for v in values) else max(values)

        settles = [one["settle_s"] for one in each]
        return {
            "centre_error_rms_m": worst("centre_error_rms_m"),
            "radius_error_rms_m": worst("radius_error_rms_m"),
            "settle_s": None if None in settles else max(settles),
            "settle_threshold_m": PATH_SETTLE_M,
            "final_centre_error_m": worst("final_centre_error_m"),
            "laps": min(self._visits),
            "circles": each,
            "target": {
                "centres_m": [[c.target.centre_x_m, c.target.centre_y_m] for c in self.circles],
                "centre_m": [self.circles[0].target.centre_x_m, self.circles[0].target.centre_y_m],
                "radius_m": self.circles[0].target.radius_m,
            },
            "position_source": self.source,
            "measured_on": next((c.measured_on for c in self.circles if c.measured_on), None),
        }
