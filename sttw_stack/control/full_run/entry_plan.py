"""The drift entry planned once as an optimal control problem on the project's drift model, cached.

From the state at which the entry begins (the rolling pre-entry turn, as the supervisor
measures it) to the target drift equilibrium (NDESA), one multiple-shooting OCP over a fixed
horizon T = N dt_s:

    min  sum_{k=0}^{N-1} ||x_k - x*||^2_Q + ||u_k - u*||^2_R + ||u_k - u_{k-1}||^2_S
    s.t. x_0 = x_start (rounded, see below), x_{k+1} = F(x_k, u_k; p) (RK4, input held),
         x_N = x* (terminal equality: the plan ends exactly in the equilibrium),
         x_min <= x_k <= x_max, u_min <= u_k <= u_max   (the MPC's bounds, MPCConfig)

with u_{-1} = u* for the rear wheel (the input-change term S smooths the rear wheel's spin-up
and the steer rate, which the MPC's cost does not weigh). The dynamics are the MPC's own RK4
(:func:`sttw_stack.model.discrete.rk4_function`), so the plan is a trajectory of the same
model the MPC tracks it with; the rear tyre SLIDES throughout (the model's assumption), which
is what an entry that breaks the rear loose needs.

Solver: ipopt on the SX graph, not compiled. A solve takes well under a second (measured in
docs/full_run.md) and happens once per (vehicle, target, start state, settings): the RESULT is
cached on disk as an ``.npz`` (:func:`plan_cache_dir`), keyed by the sha256 of the model's
parameter vector, the target equilibrium, the rounded start state, the settings and the code
version (this module's source and CasADi's version), so a compiled solver (gcc, ~minutes per
formulation) would buy nothing a cache hit does not. The start state is rounded to
``start_round`` before the solve (and the plan starts from the rounded state) so that runs
that begin their entry in nearly the same state share one plan; the tracking MPC closes the
loop from the measured state anyway.

The exit (:func:`plan_exit`) is the same machinery the other way round: from the drift
equilibrium to the lowest-slip state the sliding model describes. The model's rear tyre always
slides (|f| = mu N_r, direction undefined at zero slip), so the plan cannot end in rolling; it
minimises the rear contact's slip speed s = |v_r + omega_r r e_x| (the model's own kinematics)
with a floor |s| >= ``slip_floor_m_s`` at every stage (so the Coulomb direction stays defined),
roll and yaw rate toward upright, and ends with a terminal cost on slip, roll and roll rate:

    min  sum_k w_s |s_k|^2 + w_phi phi_k^2 + w_psi psidot_k^2 + w_d deltadot_k^2 + ||u_k - u_{k-1}||^2_S
         + W_s |s_N|^2 + W_phi (phi_N^2 + phidot_N^2)
    s.t. x_0 = x*, x_{k+1} = F(x_k, u_k; p), |s_k|^2 >= floor^2, the MPC's bounds

Its handover time (:attr:`ExitPlan.handover_s`) is the first planned stage at the floor: from
there the model's rear tyre is effectively rolling and the balance LQR, whose model is the
rolling bicycle, takes over. Both plans are cached the same way (files ``entry_<key>.npz`` and
``exit_<key>.npz`` in :func:`plan_cache_dir`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import tempfile
import time
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from sttw_stack.control.mpc.controller import (
    Q_DIAG_DEFAULT,
    R_DIAG_DEFAULT,
    S_DIAG_DEFAULT,
    U_MAX_DEFAULT,
    U_MIN_DEFAULT,
    X_MAX_DEFAULT,
    X_MIN_DEFAULT,
)
from sttw_stack.core.errors import UserError
from sttw_stack.core.params import VehicleParams
from sttw_stack.equilibrium import Equilibrium
from sttw_stack.model.compiled import cache_dir
from sttw_stack.model.discrete import rk4_function
from sttw_stack.model.drift import drift_functions, param_vector, rear_slip_velocity

log = logging.getLogger(__name__)

NX, NU = 5, 2
#: The entry paths the supervisor knows (``[controller] entry_plan``).
ENTRY_PLANS: tuple[str, ...] = ("ocp", "blend")
#: The exit paths the supervisor knows (``[controller] exit_plan``).
EXIT_PLANS: tuple[str, ...] = ("ocp", "ramp")
#: ipopt statuses that count as solved.
SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


class EntryPlanError(UserError):
    """Bad entry-plan settings, or an OCP ipopt could not solve; the message says which."""


def _check_settings(cfg, what: str, vectors: tuple[tuple[str, int], ...]) -> None:
    """Validate (and normalise to float tuples) an OCP's settings: ``vectors`` plus the shared
    bounds, horizon and interval. Raises :class:`EntryPlanError` naming ``what`` and the field."""
    for name, n in vectors + (("x_min", NX), ("x_max", NX), ("u_min", NU), ("u_max", NU)):
        value = tuple(float(v) for v in getattr(cfg, name))
        if len(value) != n or not all(math.isfinite(v) for v in value):
            raise EntryPlanError(f"{what} {name}: expected {n} finite numbers, got {getattr(cfg, name)!r}")
        object.__setattr__(cfg, name, value)
    if not (cfg.dt_s > 0 and cfg.horizon_s > 0 and math.isfinite(cfg.horizon_s)):
        raise EntryPlanError(
            f"{what} horizon_s/dt_s: expected positive seconds, got {cfg.horizon_s!r}/{cfg.dt_s!r}"
        )
    if abs(cfg.horizon_s / cfg.dt_s - round(cfg.horizon_s / cfg.dt_s)) > 1e-9:
        raise EntryPlanError(
            f"{what} horizon_s: expected a whole number of dt_s ({cfg.dt_s:g} s), got {cfg.horizon_s:g}"
        )
    if any(lo >= hi for lo, hi in zip(cfg.x_min + cfg.u_min, cfg.x_max + cfg.u_max)):
        raise EntryPlanError(
            f"{what} x_min/x_max/u_min/u_max: every lower bound must be below its upper bound"
        )


@dataclass(frozen=True)
class EntryPlanConfig:
    """Settings of the entry OCP (SI units, radians; the paper's state order).

    Attributes:
        horizon_s: T, the planned entry's duration (s); a whole number of ``dt_s``.
        dt_s: shooting interval (s); the MPC tracks the plan interpolated at its own interval.
        q_diag: Q on x - x* (5,): a tracking cost, so the plan gets into the drift early.
        r_diag: R on u - u* (2,).
        s_diag: S on u_k - u_{k-1} (2,): input changes (steer acceleration, rear spin-up).
        x_min, x_max, u_min, u_max: bounds (the MPC's, :class:`~sttw_stack.control.mpc.controller.MPCConfig`).
        start_round: the start state is rounded to this many decimals (rad, rad/s) before the solve.
        max_iter: ipopt iterations.
        tol: ipopt tolerance.
    """

    horizon_s: float = 0.8
    dt_s: float = 0.04
    q_diag: tuple[float, ...] = Q_DIAG_DEFAULT
    r_diag: tuple[float, ...] = R_DIAG_DEFAULT
    s_diag: tuple[float, ...] = S_DIAG_DEFAULT
    x_min: tuple[float, ...] = X_MIN_DEFAULT
    x_max: tuple[float, ...] = X_MAX_DEFAULT
    u_min: tuple[float, ...] = U_MIN_DEFAULT
    u_max: tuple[float, ...] = U_MAX_DEFAULT
    start_round: int = 2
    max_iter: int = 500
    tol: float = 1e-8

    def __post_init__(self) -> None:
        _check_settings(self, "entry plan", (("q_diag", NX), ("r_diag", NU), ("s_diag", NU)))

    @property
    def steps(self) -> int:
        """N, the number of shooting intervals."""
        return int(round(self.horizon_s / self.dt_s))

    @classmethod
    def from_mpc(cls, mpc_config, **overrides) -> EntryPlanConfig:
        """Defaults with the MPC's bounds and stage weights (an MPCConfig), then ``overrides``."""
        base = dict(
            q_diag=mpc_config.q_diag,
            r_diag=mpc_config.r_diag,
            x_min=mpc_config.x_min,
            x_max=mpc_config.x_max,
            u_min=mpc_config.u_min,
            u_max=mpc_config.u_max,
        )
        base.update(overrides)
        return cls(**base)


@dataclass(frozen=True)
class EntryPlan:
    """A planned entry.

    Attributes:
        t_s: (N + 1,) times from the entry's start (s).
        x: (N + 1, 5) planned states; x[0] the rounded start state, x[N] the equilibrium.
        u: (N, 2) planned inputs [steer rate (rad/s), rear wheel speed (rad/s)], held over each interval.
        x_target, u_target: the equilibrium (5,), its input (2,).
        solve_time_s: the ipopt solve's wall time (s); 0 for a plan read from the cache.
        cached: True when the plan came from the disk cache.
        key: the cache key (hex).
        cost: the objective at the solution.
    """

    t_s: np.ndarray
    x: np.ndarray
    u: np.ndarray
    x_target: np.ndarray
    u_target: np.ndarray
    solve_time_s: float
    cached: bool
    key: str
    cost: float

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def sample(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x (n, 5), u (n, 2)) at times ``t_s`` from the entry's start: states linearly interpolated,
        inputs held per interval (as planned); after the plan's end, the equilibrium."""
        t = np.asarray(t_s, dtype=float).ravel()
        x = np.column_stack([np.interp(t, self.t_s, self.x[:, i]) for i in range(NX)])
        idx = np.clip(np.searchsorted(self.t_s, t, side="right") - 1, 0, len(self.u) - 1)
        u = self.u[idx].copy()
        after = t >= self.t_s[-1]
        x[after] = self.x_target
        u[after] = self.u_target
        return x, u


@dataclass(frozen=True)
class ExitPlanConfig:
    """Settings of the exit OCP (SI units, radians; the cost of the module docstring).

    Attributes:
        horizon_s, dt_s: the planned exit's duration and shooting interval (s).
        slip_floor_m_s: the smallest rear-contact slip speed the plan may reach (m/s): below a few
            cm/s the Coulomb force direction of the sliding model is ill-conditioned (a 2 cm/s
            floor did not converge in 1000 ipopt iterations, docs/full_run.md).
        slip_weight, roll_weight, yaw_weight, steer_rate_weight: stage weights w_s (on |s|^2,
            s in m/s), w_phi, w_psi, w_d.
        s_diag: S on u_k - u_{k-1} (steer acceleration, rear wheel speed changes).
        terminal_slip_weight, terminal_roll_weight: W_s, W_phi.
        x_min, x_max, u_min, u_max: bounds (the MPC's).
        handover_margin: the plan's handover is its first stage with |s| <= margin x floor.
        max_iter, tol: ipopt's.
    """

    horizon_s: float = 1.2
    dt_s: float = 0.04
    slip_floor_m_s: float = 0.05
    slip_weight: float = 20.0
    roll_weight: float = 5.0
    yaw_weight: float = 2.0
    steer_rate_weight: float = 0.1
    s_diag: tuple[float, ...] = (0.0, 0.0)
    terminal_slip_weight: float = 500.0
    terminal_roll_weight: float = 200.0
    x_min: tuple[float, ...] = X_MIN_DEFAULT
    x_max: tuple[float, ...] = X_MAX_DEFAULT
    u_min: tuple[float, ...] = U_MIN_DEFAULT
    u_max: tuple[float, ...] = U_MAX_DEFAULT
    handover_margin: float = 1.1
    max_iter: int = 1000
    tol: float = 1e-6  # 1e-8 hit the iteration limit at -10 deg / 1.2 rad/s

    def __post_init__(self) -> None:
        _check_settings(self, "exit plan", (("s_diag", NU),))
        for name in (
            "slip_weight",
            "roll_weight",
            "yaw_weight",
            "steer_rate_weight",
            "terminal_slip_weight",
            "terminal_roll_weight",
        ):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise EntryPlanError(f"exit plan {name}: expected a weight >= 0, got {getattr(self, name)!r}")
        if not 0.005 <= self.slip_floor_m_s <= 0.5:
            raise EntryPlanError(
                f"exit plan slip_floor_m_s: expected a slip speed in [0.005, 0.5] m/s, "
                f"got {self.slip_floor_m_s!r}"
            )
        if not self.handover_margin >= 1.0:
            raise EntryPlanError(
                f"exit plan handover_margin: expected a factor >= 1, got {self.handover_margin!r}"
            )

    @property
    def steps(self) -> int:
        """N, the number of shooting intervals."""
        return int(round(self.horizon_s / self.dt_s))

    @classmethod
    def from_mpc(cls, mpc_config, **overrides) -> ExitPlanConfig:
        """Defaults with the MPC's bounds (an MPCConfig), then ``overrides``."""
        base = dict(
            x_min=mpc_config.x_min, x_max=mpc_config.x_max, u_min=mpc_config.u_min, u_max=mpc_config.u_max
        )
        base.update(overrides)
        return cls(**base)


@dataclass(frozen=True)
class ExitPlan(EntryPlan):
    """A planned exit: an :class:`EntryPlan` whose x[0] is the drift equilibrium and whose
    ``x_target`` / ``u_target`` are its own last state and input (held after its end).

    Attributes:
        slip_m_s: (N + 1,) the planned rear-contact slip speed |s_k| (m/s; stage N with u_{N-1}).
        handover_s: the first planned time with |s| <= handover_margin x floor (s from the exit's
            start; the plan's end if it never gets there).
        slip_floor_m_s: the floor it was planned with (m/s).
        handover_margin: the margin it was planned with: the handover is at |s| <= margin x floor.
    """

    slip_m_s: np.ndarray
    handover_s: float
    slip_floor_m_s: float
    handover_margin: float


def plan_cache_dir() -> Path:
    """Where plans are cached: ``<sttw cache>/entry_plans`` (``$STTW_CACHE_DIR`` or ``~/.cache/sttw``)."""
    path = cache_dir() / "entry_plans"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _code_version() -> str:
    return hashlib.sha256(Path(__file__).read_bytes()).hexdigest()[:16] + "/" + ca.__version__


def _key(params: VehicleParams, target: Equilibrium, config, mu: float | None, **extra) -> str:
    """sha256 over the parameter vector (mu included), the target, ``extra``, the settings, the code
    version."""
    blob = json.dumps(
        {
            "p": np.round(param_vector(params, mu), 12).tolist(),
            "x_target": np.round(np.asarray(target.state, dtype=float), 9).tolist(),
            "u_target": np.round(np.asarray(target.input, dtype=float), 9).tolist(),
            **extra,
            "config": asdict(config),
            "code": _code_version(),
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def plan_key(
    params: VehicleParams,
    target: Equilibrium,
    x_start: np.ndarray,
    config: EntryPlanConfig,
    mu: float | None = None,
) -> str:
    """The entry's cache key: sha256 over the parameter vector, the target, the rounded start, settings, code
    version."""
    return _key(
        params,
        target,
        config,
        mu,
        x_start=np.round(np.asarray(x_start, dtype=float), config.start_round).tolist(),
    )


def exit_plan_key(
    params: VehicleParams, target: Equilibrium, config: ExitPlanConfig, mu: float | None = None
) -> str:
    """The exit's cache key: sha256 over the parameter vector, the target (its start), settings, code
    version."""
    return _key(params, target, config, mu, kind="exit")


def _load(path: Path) -> dict[str, np.ndarray] | None:
    """The arrays of a cached plan, None when there is none (or it is unreadable: solved again)."""
    if not path.exists():
        return None
    try:
        with np.load(path) as data:
            return {name: np.asarray(data[name]) for name in data.files}
    except (OSError, ValueError, KeyError) as exc:  # a damaged file: solve again and overwrite it
        log.warning("plan cache %s unreadable (%s): solving again", path, exc)
        return None


def _store(path: Path, **arrays: np.ndarray) -> None:
    """Write to a temporary file, then rename: a reader never sees half a plan."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz")
    os.close(fd)
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def _run_ipopt(opti: ca.Opti, cfg) -> tuple[ca.OptiSol, float, str]:
    """Solve ``opti`` with ipopt (quiet, ``cfg.max_iter`` / ``cfg.tol``): (solution, wall time s, status)."""
    opti.solver(
        "ipopt",
        {"print_time": False, "error_on_fail": False},
        {"print_level": 0, "sb": "yes", "max_iter": cfg.max_iter, "tol": cfg.tol},
    )
    t0 = time.perf_counter()
    sol = opti.solve_limited()
    return sol, time.perf_counter() - t0, str(opti.stats().get("return_status", "unknown"))


def _shooting(opti: ca.Opti, cfg, p: np.ndarray, x0: np.ndarray) -> tuple[ca.MX, ca.MX]:
    """The shared multiple-shooting skeleton: X (5, N + 1), U (2, N), x_0 = x0, the RK4 dynamics,
    the input bounds on every interval and the state bounds after the start."""
    N, F = cfg.steps, rk4_function(cfg.dt_s, 1)
    X, U = opti.variable(NX, N + 1), opti.variable(NU, N)
    opti.subject_to(X[:, 0] == x0)
    for k in range(N):
        opti.subject_to(X[:, k + 1] == F(X[:, k], U[:, k], p))
        opti.subject_to(opti.bounded(np.array(cfg.u_min), U[:, k], np.array(cfg.u_max)))
        opti.subject_to(opti.bounded(np.array(cfg.x_min), X[:, k + 1], np.array(cfg.x_max)))
    return X, U


def _input_change_cost(U, u_first: ca.DM, S: ca.DM):
    """sum_k ||u_k - u_{k-1}||^2_S with u_{-1} = ``u_first``."""
    cost, prev = 0, u_first
    for k in range(U.shape[1]):
        d = U[:, k] - prev
        cost += ca.bilin(S, d, d)
        prev = U[:, k]
    return cost


def _solve(
    p: np.ndarray, x_start: np.ndarray, x_t: np.ndarray, u_t: np.ndarray, cfg: EntryPlanConfig
) -> tuple[np.ndarray, np.ndarray, float, float, str]:
    """The entry OCP of the module docstring with ipopt. Returns (x, u, cost, wall time, status)."""
    N = cfg.steps
    opti = ca.Opti()
    X, U = _shooting(opti, cfg, p, x_start)
    Q, R, S = (ca.DM(np.diag(d)) for d in (cfg.q_diag, cfg.r_diag, cfg.s_diag))
    u_first = ca.DM(u_t)
    u_first[0] = 0.0
    cost = _input_change_cost(U, u_first, S)
    for k in range(N):
        dx, du = X[:, k] - x_t, U[:, k] - u_t
        cost += ca.bilin(Q, dx, dx) + ca.bilin(R, du, du)
    opti.subject_to(X[:, N] == x_t)
    opti.minimize(cost)
    # Initial guess: the straight blend of the start into the equilibrium (the old entry's warm start).
    s = np.linspace(0.0, 1.0, N + 1)
    opti.set_initial(X, (x_start[:, None] + (x_t - x_start)[:, None] * s[None, :]))
    u0 = np.tile(u_t[:, None], (1, N))
    u0[0] = (x_t[0] - x_start[0]) / cfg.horizon_s
    opti.set_initial(U, u0)
    sol, wall, status = _run_ipopt(opti, cfg)
    return (
        np.asarray(sol.value(X)).T.reshape(N + 1, NX),
        np.asarray(sol.value(U)).T.reshape(N, NU),
        float(sol.value(cost)),
        wall,
        status,
    )


@lru_cache(maxsize=1)
def rear_slip_function() -> ca.Function:
    """s(x, u, p) -> (2,): the rear contact's slip velocity in the body frame (m/s),
    :func:`~sttw_stack.model.drift.rear_slip_velocity` as a Function."""
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    p = ca.SX.sym("p", drift_functions().kinematics.sx_in(2).numel())
    return ca.Function("rear_slip", [x, u, p], [rear_slip_velocity(x, u, p)], ["x", "u", "p"], ["s"])


def rear_slip_speed(
    params: VehicleParams, x: np.ndarray, rear_wheel_rad_s: float, mu: float | None = None
) -> float:
    """|s| (m/s): the rear contact's slip speed at state ``x`` (5,) with the rear wheel at
    ``rear_wheel_rad_s`` (paper sign), by the drift model's kinematics (0 when rolling)."""
    s = rear_slip_function()(
        np.asarray(x, dtype=float), np.array([0.0, rear_wheel_rad_s]), param_vector(params, mu)
    )
    return float(np.linalg.norm(np.asarray(s).ravel()))


def _solve_exit(
    p: np.ndarray, x_t: np.ndarray, u_t: np.ndarray, cfg: ExitPlanConfig
) -> tuple[np.ndarray, np.ndarray, float, float, str]:
    """The exit OCP of the module docstring with ipopt. Returns (x, u, cost, wall time, status)."""
    N, slip = cfg.steps, rear_slip_function()
    opti = ca.Opti()
    X, U = _shooting(opti, cfg, p, x_t)
    cost = _input_change_cost(U, ca.DM(u_t), ca.DM(np.diag(cfg.s_diag)))
    floor2 = cfg.slip_floor_m_s**2
    for k in range(N + 1):
        s = slip(X[:, k], U[:, min(k, N - 1)], p)  # stage N: the last input held
        opti.subject_to(ca.sumsqr(s) >= floor2)
        if k < N:
            cost += (
                cfg.slip_weight * ca.sumsqr(s)
                + cfg.roll_weight * X[1, k] ** 2
                + cfg.yaw_weight * X[3, k] ** 2
                + cfg.steer_rate_weight * U[0, k] ** 2
            )
        else:
            cost += cfg.terminal_slip_weight * ca.sumsqr(s) + cfg.terminal_roll_weight * (
                X[1, k] ** 2 + X[2, k] ** 2
            )
    opti.minimize(cost)
    # Initial guess: the drift held (feasible for the floor: its slip is ~1 m/s).
    opti.set_initial(X, np.tile(x_t[:, None], (1, N + 1)))
    opti.set_initial(U, np.tile(u_t[:, None], (1, N)))
    sol, wall, status = _run_ipopt(opti, cfg)
    return (
        np.asarray(sol.value(X)).T.reshape(N + 1, NX),
        np.asarray(sol.value(U)).T.reshape(N, NU),
        float(sol.value(cost)),
        wall,
        status,
    )


def _target_arrays(target: Equilibrium) -> tuple[np.ndarray, np.ndarray]:
    x_t = np.asarray(target.state, dtype=float).reshape(NX)
    u_t = np.asarray(target.input, dtype=float).reshape(NU)
    return x_t, u_t


def plan_entry(
    params: VehicleParams,
    target: Equilibrium,
    x_start: np.ndarray,
    config: EntryPlanConfig | None = None,
    *,
    mu: float | None = None,
    use_cache: bool = True,
) -> EntryPlan:
    """The entry plan from ``x_start`` (5,) to ``target`` (an NDESA :class:`Equilibrium`), from the
    disk cache when it holds one for the same key (:func:`plan_key`), else solved and stored.

    ``mu`` replaces the vehicle's friction in the model (None: the vehicle's). Raises
    :class:`EntryPlanError` for a non-finite start or target, or when ipopt does not converge
    (the message has its status); a failed solve is never cached.
    """
    cfg = config or EntryPlanConfig()
    x_start = np.asarray(x_start, dtype=float).reshape(NX)
    x_t, u_t = _target_arrays(target)
    if not (np.all(np.isfinite(x_start)) and np.all(np.isfinite(x_t)) and np.all(np.isfinite(u_t))):
        raise EntryPlanError(
            f"entry plan: expected a finite start state and target, got {x_start!r} -> {x_t!r}"
        )
    key = plan_key(params, target, x_start, cfg, mu)
    path = plan_cache_dir() / f"entry_{key}.npz"
    t_s = np.arange(cfg.steps + 1) * cfg.dt_s
    data = _load(path) if use_cache else None
    if data is not None:
        return EntryPlan(t_s, data["x"], data["u"], x_t, u_t, 0.0, True, key, float(data["cost"]))
    x0 = np.round(x_start, cfg.start_round)
    x, u, cost, wall, status = _solve(param_vector(params, mu), x0, x_t, u_t, cfg)
    if not (status in SOLVED and np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
        raise EntryPlanError(
            f"entry plan: ipopt did not solve the entry OCP from {np.round(x0, 3).tolist()} to "
            f"{np.round(x_t, 3).tolist()} ({status})"
        )
    if use_cache:
        _store(path, x=x, u=u, cost=cost)
    log.info("entry plan solved in %.3f s (%s), cached as %s", wall, status, path.name)
    return EntryPlan(t_s, x, u, x_t, u_t, wall, False, key, cost)


def plan_exit(
    params: VehicleParams,
    target: Equilibrium,
    config: ExitPlanConfig | None = None,
    *,
    mu: float | None = None,
    use_cache: bool = True,
) -> ExitPlan:
    """The exit plan from the drift equilibrium ``target`` to the model's lowest-slip state (the
    module docstring), from the disk cache when it holds one (:func:`exit_plan_key`: per target,
    vehicle, mu, settings and code), else solved (seconds to a minute: do it before the run) and stored.

    Raises :class:`EntryPlanError` for a non-finite target or when ipopt does not converge (its
    status in the message); a failed solve is never cached.
    """
    cfg = config or ExitPlanConfig()
    x_t, u_t = _target_arrays(target)
    if not (np.all(np.isfinite(x_t)) and np.all(np.isfinite(u_t))):
        raise EntryPlanError(f"exit plan: expected a finite drift equilibrium, got {x_t!r}, {u_t!r}")
    key = exit_plan_key(params, target, cfg, mu)
    path = plan_cache_dir() / f"exit_{key}.npz"
    data = _load(path) if use_cache else None
    if data is not None:
        x, u, cost, wall, cached = data["x"], data["u"], float(data["cost"]), 0.0, True
    else:
        x, u, cost, wall, status = _solve_exit(param_vector(params, mu), x_t, u_t, cfg)
        if not (status in SOLVED and np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
            raise EntryPlanError(
                f"exit plan: ipopt did not solve the exit OCP from {np.round(x_t, 3).tolist()} "
                f"with a {cfg.slip_floor_m_s:g} m/s slip floor ({status})"
            )
        if use_cache:
            _store(path, x=x, u=u, cost=cost)
        cached = False
        log.info("exit plan solved in %.3f s (%s), cached as %s", wall, status, path.name)
    p = param_vector(params, mu)
    slip_fn = rear_slip_function()
    n = len(u)
    slip = np.array(
        [float(np.linalg.norm(np.asarray(slip_fn(x[k], u[min(k, n - 1)], p)).ravel())) for k in range(n + 1)]
    )
    t_s = np.arange(n + 1) * cfg.dt_s
    at_floor = np.flatnonzero(slip <= cfg.handover_margin * cfg.slip_floor_m_s)
    handover = float(t_s[at_floor[0]]) if at_floor.size else float(t_s[-1])
    return ExitPlan(
        t_s,
        x,
        u,
        x[-1].copy(),
        u[-1].copy(),
        wall,
        cached,
        key,
        cost,
        slip,
        handover,
        cfg.slip_floor_m_s,
        cfg.handover_margin,
    )
