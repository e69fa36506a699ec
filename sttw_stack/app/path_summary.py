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
from sttw_stack.core.msgs import StateEstimate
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
            self._next_fit_ns = t_ns + int(self.lap_s * 1e9)  # the first full lap
        if t_ns < self._next_fit_ns:
            return
        self._next_fit_ns = t_ns + int(FIT_EVERY_S * 1e9)
        points = np.array([(px, py) for _, px, py in self._lap])
        circle = fit_circle(points[:, 0], points[:, 1])
        if circle is None:
            return
        self.last_fit = circle
        error = float(np.linalg.norm(circle.centre - self.target.centre))
        if self._settle_ns is None and error <= PATH_SETTLE_M:
            self._settle_ns = t_ns
        if self._settle_ns is not None:
            self._count += 1
            self._sum_centre_sq += error**2
            self._sum_radius_sq += (circle.radius_m - self.target.radius_m) ** 2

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
