"""References for the drift MPC: steady drift and equilibrium transitions (paper Sec. IV).

A :class:`Reference` is what one MPC solve tracks: stage references (x_k^ss, u_k^ss) for
k = 0..N-1 over the horizon, and the terminal target x^ss_target (the paper's eq. 35).

A transition is a :class:`Schedule`: waypoints of the target steer delta(t) and yaw rate
psidot(t), interpolated in time. :class:`ReferenceGenerator` turns the schedule into the
equilibrium trajectory over the horizon with one batched ADESA call (the paper's Fig. 3:
ADESA is cheap enough to run at every control step), then corrects it with NDESA so the
reference is an exact equilibrium of the model wherever the schedule holds still (ADESA's
roll is a few percent off, which would otherwise leave a steady-state offset).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import ControlReference
from sttw_stack.core.params import VehicleParams
from sttw_stack.equilibrium import Equilibrium, adesa, ndesa
from sttw_stack.equilibrium.numerical import NdesaContinuation, prepare_ndesa
from sttw_stack.model.drift import param_vector

Interpolation = Literal["linear", "smoothstep"]
StageMethod = Literal["adesa", "ndesa", "adesa+ndesa"]
#: How far (steer rad, yaw rate rad/s, mu) a held target may be from the last one solved for its
#: equilibrium to be continued from that one's (:class:`~sttw_stack.equilibrium.numerical.NdesaContinuation`)
#: instead of solved by NDESA from ADESA: the friction estimate moves ~2e-4 per period, the
#: target integrator's shifts 1e-3 a step.
CONTINUATION_RADIUS = (0.01, 0.05, 0.01)
#: False: every held target that misses the cache is solved by NDESA from ADESA, bit for bit as
#: before the continuation (docs/mpc.md, "Per-period work").
CONTINUATION = True


class ScheduleError(UserError):
    """A schedule or target that gives no drift equilibrium; the message names it."""


@dataclass(frozen=True)
class Reference:
    """The targets of one MPC solve.

    Attributes:
        t_s: time of stage 0 (s, the schedule's clock).
        x_ref: (N, 5) stage state references x_k^ss, k = 0..N-1, paper's state order.
        u_ref: (N, 2) stage input references u_k^ss = [deltadot, omega_r].
        x_target: (5,) terminal target x^ss_target (an equilibrium: phidot = 0).
        u_target: (2,) the input that holds the terminal target, [0, omega_r].
        mu: friction coefficient the references were computed for (the MPC uses it unless
            told otherwise, so model and references agree).
        revision: changes when the reference stops being a continuation of the previous one
            (a new schedule); the MPC then warm-starts from this reference instead of
            shifting its last solution.
    """

    t_s: float
    x_ref: np.ndarray
    u_ref: np.ndarray
    x_target: np.ndarray
    u_target: np.ndarray
    mu: float
    revision: int = 0

    @property
    def horizon(self) -> int:
        return int(self.x_ref.shape[0])

    @classmethod
    def steady(
        cls, equilibrium: Equilibrium, horizon: int, mu: float, t_s: float = 0.0, revision: int = 0
    ) -> Reference:
        """A constant reference holding one (scalar) equilibrium over a horizon of N stages."""
        return cls.constant(equilibrium.state, equilibrium.input, horizon, mu, t_s, revision)

    @classmethod
    def constant(
        cls, x_ss: np.ndarray, u_ss: np.ndarray, horizon: int, mu: float, t_s: float = 0.0, revision: int = 0
    ) -> Reference:
        """A constant reference holding the state ``x_ss`` (5,) with the input ``u_ss`` (2,)."""
        x = np.asarray(x_ss, dtype=float).reshape(5)
        u = np.asarray(u_ss, dtype=float).reshape(2)
        if not np.all(np.isfinite(x)) or not np.all(np.isfinite(u)):
            raise ScheduleError("equilibrium: not a finite drift equilibrium (no solution for this target)")
        return cls(
            t_s=t_s,
            x_ref=np.broadcast_to(x, (horizon, 5)).copy(),
            u_ref=np.broadcast_to(u, (horizon, 2)).copy(),
            x_target=x.copy(),
            u_target=u.copy(),
            mu=float(mu),
            revision=revision,
        )

    def message(self, t_ns: int) -> ControlReference:
        """The stage-0 reference as a :class:`~sttw_stack.core.msgs.ControlReference` message."""
        x, u = self.x_ref[0], self.u_ref[0]
        return ControlReference(
            t_ns=int(t_ns),
            steer_rad=float(x[0]),
            roll_rad=float(x[1]),
            yaw_rate_rad_s=float(x[3]),
            front_wheel_rad_s=float(x[4]),
            rear_wheel_rad_s=float(u[1]),
            friction_coefficient=float(self.mu),
        )


def _smoothstep(s: np.ndarray) -> np.ndarray:
    return s * s * (3.0 - 2.0 * s)


@dataclass(frozen=True)
class Schedule:
    """Target steer and yaw-rate waypoints, interpolated in time.

    Attributes:
        steer: ((t_s, steer_rad), ...) with strictly increasing t_s; held constant before
            the first and after the last waypoint.
        yaw_rate: ((t_s, yaw_rate_rad_s), ...), same rules.
        interpolation: "linear" (the paper's ramps) or "smoothstep" (C1 ramps: zero rate
            at each waypoint, which spares the MPC the kinks at the ramp ends).
    """

    steer: tuple[tuple[float, float], ...]
    yaw_rate: tuple[tuple[float, float], ...]
    interpolation: Interpolation = "linear"
    _arrays: dict = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.interpolation not in ("linear", "smoothstep"):
            raise ScheduleError(
                f"interpolation: expected 'linear' or 'smoothstep', got {self.interpolation!r}"
            )
        arrays = {}
        for name in ("steer", "yaw_rate"):
            points = tuple((float(t), float(v)) for t, v in getattr(self, name))
            if not points:
                raise ScheduleError(f"{name}: expected at least one (t_s, value) waypoint")
            t = np.array([p[0] for p in points])
            v = np.array([p[1] for p in points])
            if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
                raise ScheduleError(f"{name}: waypoints must be finite numbers")
            if np.any(np.diff(t) <= 0.0):
                raise ScheduleError(f"{name}: waypoint times must increase strictly")
            object.__setattr__(self, name, points)
            arrays[name] = (t, v)
        if np.any(arrays["yaw_rate"][1] == 0.0) or np.any(np.diff(np.sign(arrays["yaw_rate"][1])) != 0):
            raise ScheduleError("yaw_rate: a drift schedule needs a non-zero yaw rate of one sign")
        object.__setattr__(self, "_arrays", arrays)

    def _interp(self, name: str, t_s: np.ndarray) -> np.ndarray:
        t, v = self._arrays[name]
        if t.size == 1:
            return np.full(np.shape(t_s), v[0])
        if self.interpolation == "linear":
            return np.interp(t_s, t, v)
        i = np.clip(np.searchsorted(t, t_s, side="right") - 1, 0, t.size - 2)
        s = np.clip((t_s - t[i]) / (t[i + 1] - t[i]), 0.0, 1.0)
        return v[i] + (v[i + 1] - v[i]) * _smoothstep(s)

    def __call__(self, t_s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(steer_rad, yaw_rate_rad_s) at time(s) ``t_s``."""
        t_s = np.asarray(t_s, dtype=float)
        return self._interp("steer", t_s), self._interp("yaw_rate", t_s)

    def steer_rate(self, t_s: np.ndarray, h: float = 1e-4) -> np.ndarray:
        """d steer / dt (rad/s) at ``t_s`` (central difference of the interpolant)."""
        t_s = np.asarray(t_s, dtype=float)
        return (self._interp("steer", t_s + h) - self._interp("steer", t_s - h)) / (2.0 * h)

    @property
    def end_s(self) -> float:
        """Time after which the schedule holds still."""
        return max(self.steer[-1][0], self.yaw_rate[-1][0])


def steady(steer_rad: float, yaw_rate_rad_s: float) -> Schedule:
    """A schedule holding one target (steer in rad, yaw rate in rad/s) forever."""
    return Schedule(steer=((0.0, steer_rad),), yaw_rate=((0.0, yaw_rate_rad_s),))


def paper_transition_schedule(interpolation: Interpolation = "linear") -> Schedule:
    """The paper's Sec. V-B transition: counter-steer 15 -> 5 deg over 2-7 s, yaw rate 1.5 -> 0.6 rad/s over
    2-20 s.

    A right turn (positive yaw rate) with counter-steer, so the steer is negative.
    """
    return Schedule(
        steer=((2.0, math.radians(-15.0)), (7.0, math.radians(-5.0))),
        yaw_rate=((2.0, 1.5), (20.0, 0.6)),
        interpolation=interpolation,
    )


class ReferenceGenerator:
    """Equilibrium trajectories over the MPC horizon from a :class:`Schedule`.

    ``reference(t_s)`` samples the schedule at t_s + k dt_s, k = 0..N, and solves the
    equilibria there in one batched call:

    - ``stage_method="adesa+ndesa"`` (default): ADESA for the whole horizon (the paper's
      guide), shifted by the NDESA-minus-ADESA difference, which is evaluated exactly at the
      first and last horizon point and interpolated linearly in between. Where the schedule
      holds still the reference is the exact NDESA equilibrium; on a ramp it is ADESA's
      shape with NDESA's accuracy at both ends. Cost ~0.6 ms per call.
    - ``"adesa"``: the paper's plain ADESA trajectory (a few % roll offset).
    - ``"ndesa"``: NDESA at every horizon point (~1 ms for N = 30).

    The terminal target is always NDESA at t_s + N dt_s. u_ref's steer rate is the
    schedule's d steer/dt, so the MPC is not penalised for following a steer ramp.
    Raises :class:`ScheduleError` when a scheduled target has no equilibrium.
    """

    def __init__(
        self,
        schedule: Schedule,
        horizon: int,
        dt_s: float,
        params: VehicleParams | None = None,
        *,
        stage_method: StageMethod = "adesa+ndesa",
    ) -> None:
        if stage_method not in ("adesa", "ndesa", "adesa+ndesa"):
            raise ScheduleError(f"stage_method: expected adesa, ndesa or adesa+ndesa, got {stage_method!r}")
        self.schedule = schedule
        self.horizon = int(horizon)
        self.dt_s = float(dt_s)
        self.params = params or VehicleParams()
        self.stage_method = stage_method
        self.revision = 0
        self._steady_cache: dict[tuple[float, float, float], Reference] = {}
        # built here, with NDESA's functions, not in a control step (40 ms each: a loop's first
        # periods were 50 ms long with them built on first use)
        prepare_ndesa()
        self._continuation: NdesaContinuation | None = NdesaContinuation() if CONTINUATION else None
        self._last_steady: tuple[float, float, float, np.ndarray] | None = None  # (steer, yaw, mu, z)
        #: held targets solved by NDESA / continued from the last one (cache misses)
        self.solves = 0
        self.continued = 0

    def set_schedule(self, schedule: Schedule) -> None:
        """Switch to a new schedule; the next references carry a new revision (MPC re-warm-starts)."""
        self.schedule = schedule
        self.revision += 1
        self._steady_cache.clear()

    def _mu(self, mu: float | None) -> float:
        return self.params.friction_coefficient if mu is None else float(mu)

    def _solve(self, method, steer: np.ndarray, yaw: np.ndarray, mu: float) -> Equilibrium:
        eq = method(steer, yaw, self.params, mu=mu)
        if not np.all(eq.converged):
            bad = int(np.flatnonzero(~np.asarray(eq.converged, dtype=bool).reshape(-1))[0])
            raise ScheduleError(
                f"schedule: no drift equilibrium ({eq.method}) for steer "
                f"{math.degrees(steer.reshape(-1)[bad]):.2f} deg, yaw rate {yaw.reshape(-1)[bad]:.3f} rad/s "
                f"at mu {mu}"
            )
        return eq

    def reference(self, t_s: float, mu: float | None = None) -> Reference:
        """The reference for a solve whose stage 0 is at time ``t_s`` (s), for friction ``mu``."""
        mu_value = self._mu(mu)
        N = self.horizon
        times = t_s + self.dt_s * np.arange(N + 1)
        steer, yaw = self.schedule(times)
        if np.all(steer == steer[0]) and np.all(yaw == yaw[0]):
            # The schedule holds still over the horizon: one NDESA point, cached.
            key = (float(steer[0]), float(yaw[0]), mu_value)
            ref = self._steady_cache.get(key)
            if ref is None:
                ref = self._held(float(steer[0]), float(yaw[0]), mu_value)
                if len(self._steady_cache) > 64:
                    self._steady_cache.clear()
                self._steady_cache[key] = ref
            return Reference(t_s, ref.x_ref, ref.u_ref, ref.x_target, ref.u_target, mu_value, self.revision)
        if self.stage_method == "ndesa":
            eq = self._solve(ndesa, steer, yaw, mu_value)
            x_all, u_all = eq.state.T, eq.input.T
        else:
            eq = self._solve(adesa, steer, yaw, mu_value)
            x_all, u_all = eq.state.T.copy(), eq.input.T.copy()
            if self.stage_method == "adesa+ndesa":
                ends = self._solve(ndesa, steer[[0, N]], yaw[[0, N]], mu_value)
                dx = ends.state.T - x_all[[0, N]]
                du = ends.input.T - u_all[[0, N]]
                w = np.linspace(0.0, 1.0, N + 1)[:, None]
                x_all += (1.0 - w) * dx[0] + w * dx[1]
                u_all += (1.0 - w) * du[0] + w * du[1]
        terminal = self._solve(ndesa, steer[N : N + 1], yaw[N : N + 1], mu_value).at(0)
        u_ref = u_all[:N].copy()
        u_ref[:, 0] = self.schedule.steer_rate(times[:N])
        return Reference(
            t_s=float(t_s),
            x_ref=x_all[:N].copy(),
            u_ref=u_ref,
            x_target=np.asarray(terminal.state, dtype=float),
            u_target=np.asarray(terminal.input, dtype=float),
            mu=mu_value,
            revision=self.revision,
        )

    def _held(self, steer: float, yaw: float, mu: float) -> Reference:
        """The constant reference of a held target: continued from the last held target's root when
        it is within :data:`CONTINUATION_RADIUS` (and the continuation converges), else NDESA."""
        z = None
        last = self._last_steady
        if (
            CONTINUATION
            and last is not None
            and all(abs(a - b) <= r for a, b, r in zip((steer, yaw, mu), last[:3], CONTINUATION_RADIUS))
        ):
            if self._continuation is None:
                self._continuation = NdesaContinuation()
            z = self._continuation(last[3], steer, yaw, param_vector(self.params, mu))
        if z is None:
            eq = self._solve(ndesa, np.array([steer]), np.array([yaw]), mu).at(0)
            z = np.array([eq.roll_rad, eq.front_wheel_rad_s, eq.rear_wheel_rad_s], dtype=float)
            self.solves += 1
        else:
            self.continued += 1
        self._last_steady = (steer, yaw, mu, z)
        return Reference.constant(
            np.array([steer, z[0], 0.0, yaw, z[1]]),
            np.array([0.0, z[2]]),
            self.horizon,
            mu,
            revision=self.revision,
        )

    def steady_reference(self, steer_rad: float, yaw_rate_rad_s: float, mu: float | None = None) -> Reference:
        """A constant NDESA reference for one target (no schedule needed)."""
        mu_value = self._mu(mu)
        eq = self._solve(ndesa, np.array([steer_rad]), np.array([yaw_rate_rad_s]), mu_value).at(0)
        return Reference.steady(eq, self.horizon, mu_value, revision=self.revision)


__all__: Sequence[str] = (
    "Reference",
    "ScheduleError",
    "ReferenceGenerator",
    "Schedule",
    "paper_transition_schedule",
    "steady",
)
