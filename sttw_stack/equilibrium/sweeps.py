"""Equilibrium sweeps: the paper's Fig. 4 curves and its Fig. 5(d)-style solver comparison.

Curves are traced with continuation: along each branch (one steer magnitude, counter- or
positive-steer) yaw rates are solved from the highest down, each warm-started from its
neighbour, so the positive-steer branch is followed to where it really ends rather than
to where ADESA's warm start stops helping.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, field

import numpy as np

from sttw_stack.core.params import VehicleParams
from sttw_stack.equilibrium.analytical import adesa
from sttw_stack.equilibrium.numerical import ndesa
from sttw_stack.equilibrium.stability import equilibrium_eigenvalues
from sttw_stack.equilibrium.types import ERROR_QUANTITIES, Equilibrium

BRANCHES = ("counter-steer", "positive-steer")
#: The quantities the paper compares (Fig. 5: RAE, FVE, RVE).


@dataclass
class Branch:
    """One equilibrium curve: a steer magnitude on one branch, over positive yaw rates."""

    branch: str  # "counter-steer" (delta < 0 for psidot > 0) or "positive-steer"
    steer_deg: float  # magnitude
    yaw_rates: np.ndarray  # rad/s, ascending
    equilibria: list[Equilibrium] = field(default_factory=list)  # one per yaw rate (NaN where none)

    def values(self, name: str) -> np.ndarray:
        """Attribute ``name`` along the curve (NaN where no equilibrium exists)."""
        return np.array([getattr(eq, name) for eq in self.equilibria], dtype=float)


#: Continuation seeds a branch at the converged point nearest this yaw rate (rad/s), inside
#: the range where ADESA's warm start is reliable, and marches outward from it.
SEED_YAW_RATE = 1.5
#: A continuation step whose solution jumps further than this has left its branch (a fold:
#: the branch ends and a different root takes over); per 0.05 rad/s of yaw rate.
MAX_ROLL_JUMP_RAD = 0.05
MAX_WHEEL_JUMP_FRACTION = 0.25


def _jumped(eq: Equilibrium, prev: Equilibrium, dw: float) -> bool:
    scale = max(abs(dw) / 0.05, 1.0)
    if abs(eq.roll_rad - prev.roll_rad) > MAX_ROLL_JUMP_RAD * scale:
        return True
    return any(
        abs(getattr(eq, a) - getattr(prev, a)) > MAX_WHEEL_JUMP_FRACTION * scale * abs(getattr(prev, a))
        for a in ("front_wheel_rad_s", "rear_wheel_rad_s")
    )


def trace_branch(
    branch: str, steer_deg: float, yaw_rates: np.ndarray, params: VehicleParams | None = None
) -> Branch:
    """NDESA along one branch by continuation in yaw rate, with eigenvalues at every point.

    The branch is seeded at the converged point nearest :data:`SEED_YAW_RATE` and followed
    outward in both directions, each point warm-started from its neighbour; it ends where a
    point fails or the solution jumps (:func:`_jumped`). Points off the branch are NaN.
    """
    if branch not in BRANCHES:
        raise ValueError(f"branch: expected one of {BRANCHES}, got {branch!r}")
    yaw_rates = np.sort(np.asarray(yaw_rates, dtype=float))
    steer = (-1.0 if branch == "counter-steer" else 1.0) * np.radians(steer_deg)
    first = ndesa(np.full(yaw_rates.shape, steer), yaw_rates, params)
    solved: list[Equilibrium | None] = [None] * yaw_rates.size
    candidates = np.flatnonzero(np.asarray(first.converged))
    if candidates.size:
        seed = int(candidates[np.argmin(np.abs(yaw_rates[candidates] - SEED_YAW_RATE))])
        solved[seed] = first.at(seed)
        for direction in (-1, 1):
            prev, i = solved[seed], seed + direction
            while 0 <= i < yaw_rates.size:
                eq = ndesa(steer, yaw_rates[i], params, initial_guess=prev)
                if not eq.converged or _jumped(eq, prev, yaw_rates[i] - prev.yaw_rate_rad_s):
                    break
                solved[i] = prev = eq
                i += direction
    equilibria = []
    for w, eq in zip(yaw_rates, solved):
        if eq is None:
            eq = _off_branch(steer, w)
        else:
            eq = eq.with_eigenvalues(equilibrium_eigenvalues(eq, params))
        equilibria.append(eq)
    return Branch(branch, float(steer_deg), yaw_rates, equilibria)


def _off_branch(steer: float, yaw_rate: float) -> Equilibrium:
    """The NaN point of a curve where the branch does not exist."""
    nan = float("nan")
    return Equilibrium(steer, nan, yaw_rate, nan, nan, nan, False, nan, 0, "ndesa")


def equilibrium_curves(
    steer_deg: tuple[float, ...] = (5.0, 10.0, 15.0),
    yaw_rates: np.ndarray | None = None,
    params: VehicleParams | None = None,
) -> list[Branch]:
    """Fig. 4: every steer magnitude on both branches (default yaw rates 0.2-3.0 rad/s)."""
    if yaw_rates is None:
        yaw_rates = np.round(np.arange(0.2, 3.0001, 0.05), 6)
    return [trace_branch(b, s, yaw_rates, params) for b in BRANCHES for s in steer_deg]


@dataclass
class Comparison:
    """ADESA against NDESA over a counter-steer grid (the paper's Fig. 5(d), model vs model)."""

    steer_deg: np.ndarray  # (S,) magnitudes
    yaw_rates: np.ndarray  # (W,)
    errors_pct: dict[str, np.ndarray]  # name -> (S, W) |ADESA / NDESA - 1| * 100
    ndesa_solve_s: float  # median wall time of one scalar NDESA solve
    adesa_solve_s: float  # median wall time of one scalar ADESA solve
    adesa_batched_point_s: float  # median wall time per point of a batched (numpy) ADESA call
    adesa_batched_c_point_s: float  # the same through the CasADi-generated C (NaN without a compiler)
    batch_size: int
    converged: np.ndarray  # (S, W) both solvers converged

    def summary(self) -> dict:
        """JSON-ready: mean/max error per quantity and steer, and the timings with their ratios."""
        per_steer = {}
        for i, s in enumerate(self.steer_deg):
            per_steer[f"{s:g}"] = {
                name: {"mean": float(np.nanmean(err[i])), "max": float(np.nanmax(err[i]))}
                for name, err in self.errors_pct.items()
            }
        return {
            "steer_deg": [float(s) for s in self.steer_deg],
            "yaw_rates_rad_s": [float(w) for w in self.yaw_rates],
            "error_pct": per_steer,
            "error_pct_mean": {name: float(np.nanmean(err)) for name, err in self.errors_pct.items()},
            "error_pct_max": {name: float(np.nanmax(err)) for name, err in self.errors_pct.items()},
            "all_converged": bool(self.converged.all()),
            "ndesa_solve_s": self.ndesa_solve_s,
            "adesa_solve_s": self.adesa_solve_s,
            "adesa_batched_point_s": self.adesa_batched_point_s,
            "adesa_batch_size": self.batch_size,
            "adesa_batched_c_point_s": self.adesa_batched_c_point_s,
            # NDESA's scalar solve over each ADESA figure (a figure, not a goal)
            "ratio_adesa": self.ndesa_solve_s / self.adesa_solve_s,
            "ratio_adesa_batched": self.ndesa_solve_s / self.adesa_batched_point_s,
            "ratio_adesa_batched_c": self.ndesa_solve_s / self.adesa_batched_c_point_s,
        }


def _median_time(func, repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        func()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def compare_solvers(
    steer_deg: tuple[float, ...] = (5.0, 10.0, 15.0),
    yaw_rates: np.ndarray | None = None,
    params: VehicleParams | None = None,
    repeats: int = 21,
    batch_size: int = 100_000,
) -> Comparison:
    """Errors of ADESA against NDESA over counter-steer targets, and both solvers' speed.

    Times are medians of ``repeats`` rounds measured in this process, side by side and
    interleaved: in each round, NDESA and ADESA one scalar solve at a time over the grid,
    then ADESA batched over ``batch_size`` points (the grid tiled) in numpy and through the
    CasADi-generated C (:func:`~sttw_stack.equilibrium.export.compiled_adesa_batch`, compiled
    once and cached; NaN without a C compiler). They are wall-clock measurements, not assertions.
    """
    if yaw_rates is None:
        yaw_rates = np.linspace(0.6, 1.5, 10)
    steer_mag = np.asarray(steer_deg, dtype=float)
    yaw_rates = np.asarray(yaw_rates, dtype=float)
    W, S = np.meshgrid(yaw_rates, steer_mag)
    steer = -np.sign(W) * np.radians(S)
    nd = ndesa(steer, W, params)
    ad = adesa(steer, W, params)
    with np.errstate(invalid="ignore"):
        errors = {
            k: np.abs(getattr(ad, a) / getattr(nd, a) - 1.0) * 100.0 for k, a in ERROR_QUANTITIES.items()
        }
    targets = list(zip(steer.ravel().tolist(), W.ravel().tolist()))
    reps = max(1, batch_size // steer.size)
    big_steer, big_w = np.tile(steer.ravel(), reps), np.tile(W.ravel(), reps)
    n = big_steer.size
    from sttw_stack.equilibrium.export import compiled_adesa_batch
    from sttw_stack.model.drift import param_vector

    solve_c, p = compiled_adesa_batch(), param_vector(params)
    ndesa(*targets[0], params)  # build and warm the solvers before timing
    adesa(big_steer, big_w, params)
    # The timings are interleaved, round by round, so that a change in the machine's load
    # (it is shared) falls on every solver alike and leaves the ratios alone. Within a round
    # each solver runs three times and its median is kept, so that every figure is taken warm
    # (the first run after another solver finds the caches full of that one's data, and a
    # batched call fresh result memory to fault in).
    runs = {
        "ndesa": (lambda: [ndesa(d, w, params) for d, w in targets], len(targets)),
        "adesa": (lambda: [adesa(d, w, params) for d, w in targets], len(targets)),
        "batched": (lambda: adesa(big_steer, big_w, params), n),
    }
    if solve_c is not None:
        runs["batched_c"] = (lambda: solve_c(big_steer, big_w, p, 1e-12), n)
    samples: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, (run, count) in runs.items():
            samples[name].append(_median_time(run, 3) / count)
    medians = {name: statistics.median(values) for name, values in samples.items()}
    return Comparison(
        steer_deg=steer_mag,
        yaw_rates=yaw_rates,
        errors_pct=errors,
        ndesa_solve_s=medians["ndesa"],
        adesa_solve_s=medians["adesa"],
        adesa_batched_point_s=medians["batched"],
        adesa_batched_c_point_s=medians.get("batched_c", float("nan")),
        batch_size=int(n),
        converged=np.asarray(nd.converged) & np.asarray(ad.converged),
    )
