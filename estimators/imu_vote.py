"""Redundant IMUs: check each against the others (and the estimator's model), vote, select one.

A flight controller of the Pixhawk class streams two or three IMUs (HIGHRES_IMU ``id``, kept
apart as :attr:`~sttw_stack.core.msgs.ImuSample.imu_index` by the driver). The estimators fuse
one of them, the *selected* IMU, as PX4's sensors module hands its EKF the voted IMU:
:class:`ImuVoter` sits in front of an estimator, takes a frame and returns it with the samples
of the selected IMU only (and without ATTITUDE while the IMU whose lane it is, index 0, is out).

Per IMU, from its own samples (SI units, FRD):

- *silent*: no sample for ``imu_silent_s`` while another IMU sends (a dropout; a NaN frame, which
  the driver refuses, is a silent IMU too; every IMU silent at once is the estimator's timeout);
- *stuck*: ``imu_stuck_samples`` samples in a row identical in all six values (a live sensor's
  noise never repeats bit for bit);
- *disagreeing*: against each other live IMU, the difference of their samples at the same
  sample time minus its learned offset (the two biases' difference, a slow mean over
  ``imu_offset_time_s`` while both agree), smoothed over ``imu_disagree_time_s``, beyond
  ``imu_disagree_gyro_rad_s`` (any gyro axis) or ``imu_disagree_accel_m_s2`` (any accel axis).

The vote among the IMUs neither silent nor stuck: with three or more, one that disagrees with the
majority of the others is out (majority); with two that disagree, the one the estimator's model
vouches for stays (``consistent``: the estimator's gate accepts the selected IMU's samples; the
other IMU's "recent agreement" is its offset, learned before the disagreement began); without a
model's word nothing is decided (the selected stays, the disagreement is reported). An IMU out
becomes eligible again after ``imu_rejoin_s`` without a fault.

The switch: the selected IMU is kept while it is eligible (no switch back: each switch is a
step the estimator sees). When it leaves, the lowest-index eligible IMU is selected, and its
samples are handed on minus its offset to the IMU before it: the estimator's bias states (gyro
and accelerometer) stay right across the switch, so the estimate, and the MPC's command, see no
step. Each switch is a :class:`Switch` (the estimator turns it into a ``/health`` record) and
:attr:`ImuVoter.timeline` says which IMU was used from when; an IMU leaving or rejoining the vote is a
record too (:meth:`ImuVoter.drain_records`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

from sttw_stack.core.config import check_positive
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import AttitudeSample, ImuSample, SensorFrame

#: The IMU whose lane the flight controller's ATTITUDE is (its primary; PX4's and ArduPilot's
#: selected EKF lane, which the emulated flight controller never moves).
ATTITUDE_IMU = 0


@dataclass(frozen=True)
class ImuVoteOptions:
    """The IMU vote's ``[estimator]`` keys (SI units; module docstring).

    Attributes:
        imu_silent_s: an IMU with no sample this long before the newest sample of another is out (s).
        imu_stuck_samples: this many identical samples in a row: the IMU is stuck (out).
        imu_disagree_gyro_rad_s, imu_disagree_accel_m_s2: the smoothed difference of two IMUs
            (minus their learned offset) beyond which they disagree, per axis (rad/s, m/s^2): far
            above the two sensors' white noise after smoothing (~0.5 mrad/s, ~7 mm/s^2 for the
            ICM-42688-P at 500 Hz), below a fault worth acting on.
        imu_disagree_time_s: the difference's smoothing time (s).
        imu_offset_time_s: the time constant of the learned offset between two IMUs (s).
        imu_rejoin_s: an IMU out (silent, stuck, voted out) is eligible again after this long
            without a fault (s).
        imu_pair_tolerance_s: samples of two IMUs are compared when their sample times are this
            close (s; half the 500 Hz period).
    """

    imu_silent_s: float = 0.015
    imu_stuck_samples: int = 5
    imu_disagree_gyro_rad_s: float = 0.01
    imu_disagree_accel_m_s2: float = 0.5
    imu_disagree_time_s: float = 0.01
    imu_offset_time_s: float = 1.0
    imu_rejoin_s: float = 0.5
    imu_pair_tolerance_s: float = 0.001

    def __post_init__(self) -> None:
        self.check()

    def check(self) -> None:
        """UserError naming the first key out of range."""
        numbers = [f.name for f in fields(ImuVoteOptions) if f.name != "imu_stuck_samples"]
        check_positive(self, ImuVoteOptions, names=numbers)
        n = self.imu_stuck_samples
        if isinstance(n, bool) or not isinstance(n, int) or n < 2:
            raise UserError(f"imu_stuck_samples: expected an integer >= 2, got {n!r}")


@dataclass(frozen=True)
class Switch:
    """The selected IMU changed (or was first chosen, ``before`` None) at ``t_ns`` because ``reason``."""

    t_ns: int
    before: int | None
    after: int | None
    reason: str

    def describe(self) -> str:
        """One line for the ``/health`` record."""
        if self.before is None:
            return f"IMU {self.after} selected ({self.reason})"
        if self.after is None:
            return f"IMU {self.before} left, no IMU to switch to ({self.reason})"
        return f"IMU switch {self.before} -> {self.after} ({self.reason})"

    def as_dict(self) -> dict[str, Any]:
        return {"t_s": self.t_ns / 1e9, "from": self.before, "to": self.after, "reason": self.reason}


def _values(msg: ImuSample) -> tuple[float, ...]:
    return (
        msg.gyro_x_rad_s,
        msg.gyro_y_rad_s,
        msg.gyro_z_rad_s,
        msg.accel_x_m_s2,
        msg.accel_y_m_s2,
        msg.accel_z_m_s2,
    )


class _Imu:
    """What the vote keeps of one IMU."""

    def __init__(self, index: int) -> None:
        self.index = index
        self.last: ImuSample | None = None
        self.period_s = 0.002  # its sample spacing (s; from its sample times once two arrived)
        self.last_values: tuple[float, ...] | None = None
        self.repeats = 0  # identical samples in a row after the first
        self.fault = ""  # why it is out now ("": eligible)
        self.fault_free_since_ns: int | None = None  # out, but without a fault since then


class _Pair:
    """Two IMUs' learned offset (b - a: bias difference) and smoothed residual, six axes each."""

    def __init__(self) -> None:
        self.offset: list[float] | None = None
        self.residual = [0.0] * 6
        self.disagree = False
        self.votes = 0  # votes in a row at which the pair disagreed


class ImuVoter:
    """Selects one of the IMUs in a frame (module docstring). ``vote(frame, consistent)`` -> the frame
    the estimator fuses; the records of its decisions (:meth:`drain_records`) and :attr:`timeline`."""

    def __init__(self, options: ImuVoteOptions | None = None) -> None:
        self.options = options or ImuVoteOptions()
        o = self.options
        self._silent_ns = int(round(o.imu_silent_s * 1e9))
        self._rejoin_ns = int(round(o.imu_rejoin_s * 1e9))
        self._pair_ns = int(round(o.imu_pair_tolerance_s * 1e9))
        self._limits = (o.imu_disagree_gyro_rad_s,) * 3 + (o.imu_disagree_accel_m_s2,) * 3
        self.reset()

    def reset(self) -> None:
        """Forget everything: the first IMU heard is selected again."""
        self._imus: dict[int, _Imu] = {}
        self._pairs: dict[tuple[int, int], _Pair] = {}
        self.selected: int | None = None
        self._basis: int | None = None  # the IMU the correction maps onto the estimator's first one
        #: the correction subtracted from the selected IMU's samples (six values: gyro, accel):
        #: its offset to the IMU the estimator started on, summed over the switches
        self.correction = [0.0] * 6
        self._pending: list[tuple[int, bool, str]] = []
        #: every selection (the first and each switch), oldest first
        self.timeline: list[Switch] = []
        self._now_ns = 0

    # -- what the estimators ask --------------------------------------------------------------

    @property
    def imus(self) -> tuple[int, ...]:
        """The IMU indices heard so far."""
        return tuple(sorted(self._imus))

    def eligible(self, index: int) -> bool:
        """IMU ``index`` was heard and is not out."""
        imu = self._imus.get(index)
        return imu is not None and not imu.fault

    @property
    def attitude_trusted(self) -> bool:
        """ATTITUDE may be fused: its lane's IMU (:data:`ATTITUDE_IMU`) is eligible, or there is only one
        IMU (the single-IMU stack as it always was: ATTITUDE is its own source then)."""
        return len(self._imus) <= 1 or self.eligible(ATTITUDE_IMU)

    def faults(self) -> dict[int, str]:
        """Why each IMU that is out is out."""
        return {i: imu.fault for i, imu in self._imus.items() if imu.fault}

    def drain_records(self) -> list[tuple[int, bool, str]]:
        """(t_ns, ok, one line) of every selection and every IMU that left or rejoined the vote since
        the last call, oldest first (ok False: an IMU left, or no IMU is left to select)."""
        out, self._pending = self._pending, []
        return out

    # -- the vote -------------------------------------------------------------------------------

    def vote(self, frame: SensorFrame, consistent: bool | None = None) -> SensorFrame:
        """``frame`` as the estimator should see it: the selected IMU's samples (corrected by
        :attr:`correction`), the other IMUs' dropped, ATTITUDE dropped while not
        :attr:`attitude_trusted`; everything else as it came.

        ``consistent``: whether the estimator's model agreed with the selected IMU's samples in the
        previous frame (its gate accepted them all; None: the estimator has no model), the arbiter
        between two IMUs that disagree, asked once the disagreement has lasted two votes (so that
        the previous frame held it). A frame from a single IMU passes through untouched.
        """
        self._now_ns = frame.t_ns
        imu_samples = [m for m in frame.messages if isinstance(m, ImuSample)]
        for msg in imu_samples:
            self._take(msg)
        self._check_silence(frame.t_ns)
        self._decide(consistent)
        self._select(frame.t_ns)
        if len(self._imus) <= 1:
            return frame  # one IMU: the stack as it always was (its faults are the failsafe's)
        keep = []
        for m in frame.messages:
            if isinstance(m, ImuSample):
                if m.imu_index == self.selected:
                    keep.append(self._corrected(m))
            elif isinstance(m, AttitudeSample):
                if self.attitude_trusted:
                    keep.append(m)
            else:
                keep.append(m)
        return SensorFrame(frame.t_ns, tuple(keep))

    def _corrected(self, m: ImuSample) -> ImuSample:
        c = self.correction
        if not any(c):
            return m
        v = _values(m)
        return ImuSample(
            m.t_ns,
            m.sample_time_ns,
            m.device_id,
            v[0] - c[0],
            v[1] - c[1],
            v[2] - c[2],
            v[3] - c[3],
            v[4] - c[4],
            v[5] - c[5],
            m.imu_index,
        )

    def _take(self, msg: ImuSample) -> None:
        imu = self._imus.get(msg.imu_index)
        if imu is None:
            imu = self._imus[msg.imu_index] = _Imu(msg.imu_index)
        values = _values(msg)
        if not math.isfinite(sum(values)):  # (any NaN or inf: one check, not six)
            return  # (the driver refuses these; a back-end that passes them on: not a sample)
        if imu.last is not None and msg.sample_time_ns > imu.last.sample_time_ns:
            imu.period_s = min(0.1, (msg.sample_time_ns - imu.last.sample_time_ns) / 1e9)
        imu.repeats = imu.repeats + 1 if values == imu.last_values else 0
        imu.last, imu.last_values = msg, values
        if imu.repeats + 1 >= self.options.imu_stuck_samples:
            self._out(imu, f"stuck: {imu.repeats + 1} identical samples", msg.t_ns)
        elif imu.fault.startswith("stuck"):
            imu.fault_free_since_ns = imu.fault_free_since_ns or msg.t_ns
        for other in self._imus.values():
            if other is imu or other.last is None or other.fault.startswith(("stuck", "silent")):
                continue
            if abs(other.last.sample_time_ns - msg.sample_time_ns) <= self._pair_ns:
                self._compare(other, imu) if other.index < imu.index else self._compare(imu, other)

    def _compare(self, a: _Imu, b: _Imu) -> None:
        """Update the pair (a, b) (a's index lower) with their latest samples (plain floats: six values
        per sample at the IMUs' rate, where list and numpy overheads were most of the cost)."""
        if a.fault.startswith(("stuck", "silent")) or b.fault.startswith(("stuck", "silent")):
            return
        pair = self._pairs.get((a.index, b.index))
        if pair is None:
            pair = self._pairs[(a.index, b.index)] = _Pair()
        va, vb = a.last_values, b.last_values
        if pair.offset is None:
            pair.offset = [vb[k] - va[k] for k in range(6)]
            return
        o = self.options
        dt_s = b.period_s  # one compared sample
        alpha = min(1.0, dt_s / o.imu_disagree_time_s)
        keep = 1.0 - alpha
        residual, offset, limits = pair.residual, pair.offset, self._limits
        disagree = False
        for k in range(6):
            r = keep * residual[k] + alpha * (vb[k] - va[k] - offset[k])
            residual[k] = r
            disagree = disagree or abs(r) > limits[k]
        pair.disagree = disagree
        if not disagree:
            # the offset learns only from agreeing samples: a fault's first samples barely move it
            beta = min(1.0, dt_s / o.imu_offset_time_s)
            for k in range(6):
                offset[k] = (1.0 - beta) * offset[k] + beta * (vb[k] - va[k])

    def _out(self, imu: _Imu, reason: str, t_ns: int) -> None:
        if not imu.fault:
            imu.fault = reason
            if len(self._imus) > 1:  # one IMU is no vote: its faults are the failsafe's
                self._pending.append((t_ns, False, f"IMU {imu.index} out of the vote: {reason}"))
        imu.fault_free_since_ns = None
        if reason.startswith(("stuck", "silent")):
            # its comparisons start afresh when it is back (its offset, the biases' difference, stays)
            for key, pair in self._pairs.items():
                if imu.index in key:
                    pair.residual, pair.disagree = [0.0] * 6, False

    def _check_silence(self, t_ns: int) -> None:
        # against the newest IMU sample, not the frame's time: a frame without any IMU sample (a late
        # link, every IMU silent) is the estimator's timeout, not a reason to switch
        heard = [imu.last.t_ns for imu in self._imus.values() if imu.last is not None]
        newest = max(heard, default=t_ns)
        for imu in self._imus.values():
            age = newest - (imu.last.t_ns if imu.last is not None else newest)
            if age > self._silent_ns:
                self._out(imu, f"silent for {age / 1e9:.3f} s", t_ns)
            elif imu.fault.startswith("silent") and imu.fault_free_since_ns is None:
                imu.fault_free_since_ns = imu.last.t_ns

    def _decide(self, consistent: bool | None) -> None:
        """Vote out the IMUs that disagree (module docstring) and let IMUs without a fault rejoin."""
        live = [i for i, imu in self._imus.items() if not imu.fault.startswith(("stuck", "silent"))]
        for pair in self._pairs.values():
            pair.votes = pair.votes + 1 if pair.disagree else 0
        disagree = {
            key for key, pair in self._pairs.items() if pair.disagree and key[0] in live and key[1] in live
        }
        # the model's word is on the previous frame: it speaks of the disagreement once it has seen it
        judged = {key for key in disagree if self._pairs[key].votes >= 2}
        t = self._now_ns
        # the vote is among the eligible: one already out is not voted on again (nor against)
        voters = [i for i in live if not self._imus[i].fault]
        if len(voters) >= 3:
            for i in voters:
                against = [j for j in voters if j != i and ((min(i, j), max(i, j)) in disagree)]
                if 2 * len(against) > len(voters) - 1:
                    self._out(self._imus[i], "disagrees with the other IMUs (majority vote)", t)
        elif (
            len(voters) == 2
            and (min(voters), max(voters)) in judged
            and self.selected in voters
            and consistent is not None
        ):
            other = voters[0] if voters[1] == self.selected else voters[1]
            loser = other if consistent else self.selected
            winner = self.selected if consistent else other
            self._out(self._imus[loser], f"disagrees with IMU {winner}, which the model agrees with", t)
        for i, imu in self._imus.items():
            if not imu.fault:
                continue
            voted = imu.fault.startswith("disagrees")
            if voted and not any(i in key for key in disagree):
                imu.fault_free_since_ns = imu.fault_free_since_ns or t
            elif voted:
                imu.fault_free_since_ns = None
            if imu.fault_free_since_ns is not None and t - imu.fault_free_since_ns >= self._rejoin_ns:
                if len(self._imus) > 1:
                    self._pending.append(
                        (
                            t,
                            True,
                            f"IMU {i} back in the vote ({self.options.imu_rejoin_s:g} s without a fault)",
                        )
                    )
                imu.fault, imu.fault_free_since_ns = "", None

    def _select(self, t_ns: int) -> None:
        before = self.selected
        if before is not None and (self.eligible(before) or len(self._imus) == 1):
            return  # (one IMU: nothing to switch to; the frame passes through as it came)
        candidates = [i for i in sorted(self._imus) if self.eligible(i)]
        after = candidates[0] if candidates else None
        if after == before:
            return
        if before is None and after is None:
            return
        basis = self._basis
        if basis is not None and after is not None and after != basis:
            pair = self._pairs.get((min(basis, after), max(basis, after)))
            if pair is not None and pair.offset is not None:
                sign = 1.0 if after > basis else -1.0  # the offset is (higher - lower)
                self.correction = [
                    c + sign * off for c, off in zip(self.correction, pair.offset, strict=True)
                ]
        if after is not None:
            self._basis = after
        reason = "first IMU heard" if before is None else self._imus[before].fault
        switch = Switch(t_ns, before, after, reason)
        self.selected = after
        if before is not None:  # the first selection is the timeline's, not a switch
            self._pending.append((t_ns, after is not None, switch.describe()))
        self.timeline.append(switch)
