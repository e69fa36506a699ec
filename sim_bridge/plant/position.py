"""Emulated position sources: motion capture and RTK GNSS fixes from the simulator's truth.

A lab robot gets its pose from motion capture, an outdoor one from RTK GNSS. The emulation gives
each its rate, latency, noise and dropouts (seeded), and emits what the drivers would decode:
:class:`~sttw_stack.core.msgs.PositionFix` in the world frame (the paper's: X forward at the start, Y
right), of the rear contact.

=========  =======  ========  =================  =======================  ==========
source     rate     latency   position noise     heading                  fix type
=========  =======  ========  =================  =======================  ==========
mocap      100 Hz   10 ms     2 mm per axis      0.3 deg                  0
gnss       10 Hz    100 ms    20 mm per axis     none (GNSS has no yaw)   6 (RTK fixed)
=========  =======  ========  =================  =======================  ==========

(motion-capture systems of the class labs use track a rigid body to a millimetre or two at
100-360 Hz with 5-20 ms to the robot; RTK GNSS receivers give 1-2 cm at 5-20 Hz, 50-150 ms late.)

The source samples the truth of each control period at its rate (a lock-step simulator has a state
only then); a fix is delivered ``latency`` after its sample (its receive time ``t_ns``), in the first
frame read from then on, and a share ``dropout_percent`` of fixes is lost.

Faults (the virtual bike's ``[io.faults]`` position keys call them): :meth:`PositionEmulator.set_silent`
(no fixes before a time: the motion-capture system lost the rigid body, the GNSS receiver its
signal), :meth:`~PositionEmulator.set_stuck` (every fix repeats the last pose, its times advancing:
a tracker frozen on a stale pose) and :meth:`~PositionEmulator.set_fix_type` (GNSS: the fix type
drops, e.g. from RTK fixed to a plain 3D fix, with that fix's accuracy).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from sttw_stack.core.config import ConfigError
from sttw_stack.core.msgs import GroundTruth, PositionFix

#: Where the emulated GNSS's world frame lies on the Earth (degrees, WGS-84): PX4 SITL's default home.
SIM_GNSS_ORIGIN_DEG = (47.397742, 8.545594)
#: The position standard deviation (m per axis) of an emulated GNSS fix by fix type: RTK fixed is the
#: source's own; RTK float a few decimetres; a plain 3D fix (single-point, SBAS) metres.
GNSS_STD_BY_FIX_TYPE_M = {5: 0.3, 3: 1.5, 2: 3.0}
#: (rate Hz, latency s, position std m, heading std deg or None, fix type) of each emulated source.
SOURCE_DEFAULTS: dict[str, tuple[float, float, float, float | None, int]] = {
    "mocap": (100.0, 0.010, 0.002, 0.3, 0),
    "gnss": (10.0, 0.100, 0.020, None, 6),
}


@dataclass(frozen=True)
class PositionSourceSettings:
    """One emulated source: its name and its rate, latency, noise and dropouts."""

    source: str
    rate_hz: float
    latency_s: float
    position_std_m: float
    heading_std_deg: float | None
    fix_type: int
    dropout_percent: float = 0.0

    @classmethod
    def for_source(
        cls,
        source: str,
        rate_hz: float | None = None,
        latency_s: float | None = None,
        position_std_m: float | None = None,
        dropout_percent: float = 0.0,
    ) -> PositionSourceSettings:
        """The source's defaults (:data:`SOURCE_DEFAULTS`) with the given overrides; ConfigError
        naming ``[io] position_*`` for a value out of range."""
        if source not in SOURCE_DEFAULTS:
            raise ConfigError(f'[io] position: expected "none", "mocap" or "gnss", got {source!r}')
        rate, latency, std, heading, fix_type = SOURCE_DEFAULTS[source]
        settings = cls(
            source,
            rate if rate_hz is None else float(rate_hz),
            latency if latency_s is None else float(latency_s),
            std if position_std_m is None else float(position_std_m),
            heading,
            fix_type,
            float(dropout_percent),
        )
        for key, value, ok in (
            ("position_rate_hz", settings.rate_hz, 0 < settings.rate_hz <= 1000),
            ("position_latency_s", settings.latency_s, 0 <= settings.latency_s <= 1),
            ("position_std_m", settings.position_std_m, 0 < settings.position_std_m <= 10),
            ("position_dropout_percent", settings.dropout_percent, 0 <= settings.dropout_percent < 100),
        ):
            if not (math.isfinite(value) and ok):
                raise ConfigError(f"[io] {key}: {value!r} is out of range for {source}")
        return settings


class PositionEmulator:
    """Fixes of one emulated source from the truths it is shown (module docstring)."""

    def __init__(self, settings: PositionSourceSettings, rng: np.random.Generator) -> None:
        self.settings = settings
        self.rng = rng
        self._period_ns = int(round(1e9 / settings.rate_hz))
        self._next_ns: int | None = None
        self._in_flight: deque[PositionFix] = deque()
        self.sent = 0
        self.dropped = 0
        self._silent_until_ns: int | None = None
        self._stuck: PositionFix | None = None  # the pose a stuck source repeats
        self.stuck = False
        self.fix_type = settings.fix_type

    def set_silent(self, until_ns: int | None) -> None:
        """No fixes from samples before ``until_ns`` (None: clear)."""
        self._silent_until_ns = None if until_ns is None else int(until_ns)

    def set_stuck(self, stuck: bool) -> None:
        """Every fix repeats the last sampled pose (its sample and receive times advance)."""
        self.stuck = bool(stuck)
        self._stuck = None

    def set_fix_type(self, fix_type: int) -> None:
        """The fix type of the fixes from now on (GNSS's GPS_FIX_TYPE), with that fix's accuracy
        (:data:`GNSS_STD_BY_FIX_TYPE_M`; the source's own for its own type)."""
        self.fix_type = int(fix_type)

    def wants(self, t_ns: int) -> bool:
        """Whether a truth at ``t_ns`` would be sampled (so a caller computes it only then)."""
        return self._next_ns is None or t_ns >= self._next_ns

    def observe(self, truth: GroundTruth) -> None:
        """Sample ``truth`` if the source is due (it keeps its own rate on the truths' times)."""
        s = self.settings
        if self._next_ns is not None and truth.t_ns < self._next_ns:
            return
        self._next_ns = (
            truth.t_ns + self._period_ns if self._next_ns is None else self._next_ns + self._period_ns
        )
        if self._next_ns <= truth.t_ns:  # the truths come slower than the rate: at most one a truth
            self._next_ns = truth.t_ns + self._period_ns
        if s.dropout_percent and self.rng.uniform(0.0, 100.0) < s.dropout_percent:
            self.dropped += 1
            return
        if self._silent_until_ns is not None and truth.t_ns < self._silent_until_ns:
            self.dropped += 1
            return
        std = s.position_std_m
        if self.fix_type != s.fix_type:
            std = GNSS_STD_BY_FIX_TYPE_M.get(self.fix_type, std)
        noise = self.rng.normal(0.0, std, 2)
        if s.heading_std_deg is not None:
            heading_std = math.radians(s.heading_std_deg)
            heading = math.remainder(truth.heading_rad + self.rng.normal(0.0, heading_std), 2 * math.pi)
        else:
            heading, heading_std = math.nan, math.nan
        fix = PositionFix(
            truth.t_ns + int(round(s.latency_s * 1e9)),
            s.source,
            truth.t_ns,
            truth.x_m + float(noise[0]),
            truth.y_m + float(noise[1]),
            heading,
            std,
            heading_std,
            self.fix_type,
        )
        if self.stuck:
            if self._stuck is None:
                self._stuck = fix
            fix = replace(self._stuck, t_ns=fix.t_ns, sample_time_ns=fix.sample_time_ns)
        self._in_flight.append(fix)

    @property
    def next_release_ns(self) -> float:
        """The receive time of the oldest fix in flight (inf when none is)."""
        return self._in_flight[0].t_ns if self._in_flight else math.inf

    def due(self, t_ns: int) -> list[PositionFix]:
        """The fixes received by ``t_ns`` (their receive time at or before it), oldest first."""
        out = []
        while self._in_flight and self._in_flight[0].t_ns <= t_ns:
            out.append(self._in_flight.popleft())
        self.sent += len(out)
        return out


def position_keys(settings: PositionSourceSettings, mocap_message: str = "att_pos_mocap") -> dict:
    """The robot side's ``[io]`` keys (:class:`drivers.hardware_io.HardwareOptions`) that describe
    this emulated source, sent as ``mocap_message`` where it is motion capture: what a robot owner
    writes for the real one."""
    keys: dict = {"position": settings.source, "position_latency_s": settings.latency_s}
    if settings.source == "mocap":
        keys.update(
            mocap_std_m=settings.position_std_m,
            mocap_heading_std_deg=settings.heading_std_deg,
            mocap_message=mocap_message,
        )
    else:
        keys["gnss_origin_deg"] = SIM_GNSS_ORIGIN_DEG
    return keys
