"""``sttw sim compare-equilibria``: the paper's Fig. 5 -- MuJoCo's steady drifts against NDESA and ADESA.

For each (counter-steer, yaw rate) target the steady-drift scenario runs with the MPC in
the loop; MuJoCo's mean state over the last seconds is the "true" equilibrium ("MS" in the
paper). Each solver is then evaluated at MuJoCo's measured mean steer and yaw rate and its
roll and wheel speeds are compared with MuJoCo's (RAE, FVE, RVE), on the project's model
(with the front wheel's gyroscope) and on the paper's. Solve times are measured in the same
process, side by side.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim_bridge.experiments.scenarios import run_scenario
from sttw_stack.app.summary import ERROR_KEYS
from sttw_stack.core.fileio import atomic_write
from sttw_stack.core.params import DEFAULT_PARAMS, MODEL_VARIANTS, VehicleParams
from sttw_stack.equilibrium import adesa, ndesa
from sttw_stack.equilibrium.types import ERROR_QUANTITIES


@dataclass
class EquilibriumComparison:
    """Per target: MuJoCo's steady state, each solver's prediction there, and the errors."""

    rows: list[dict]
    solve_time_s: dict[str, float]  # median per scalar solve, "ndesa" / "adesa"

    def summary(self) -> dict:
        """JSON-ready: rows, mean and max errors per model/solver/quantity, solve times."""
        stats: dict = {}
        for model in MODEL_VARIANTS:
            for solver in ("ndesa", "adesa"):
                for q in ERROR_QUANTITIES:
                    values = [r["error_pct"][model][solver][q] for r in self.rows if r["survived"]]
                    stats.setdefault(model, {}).setdefault(solver, {})[q] = {
                        "mean": float(np.nanmean(values)) if values else float("nan"),
                        "max": float(np.nanmax(values)) if values else float("nan"),
                    }
        return {
            "rows": self.rows,
            "error_pct": stats,
            "solve_time_s": self.solve_time_s,
            "all_survived": all(r["survived"] for r in self.rows),
        }


def compare_equilibria(
    steer_deg: tuple[float, ...] = (15.0,),
    yaw_rates: tuple[float, ...] = (0.6, 0.8, 1.0, 1.2, 1.5),
    duration_s: float = 12.0,
    params: VehicleParams | None = None,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> EquilibriumComparison:
    """Run a steady drift at every counter-steer magnitude x yaw rate and compare (see module doc)."""
    params = params or DEFAULT_PARAMS
    rows = []
    for s in steer_deg:
        for w in yaw_rates:
            if progress:
                progress(f"steady drift at counter-steer {s:g} deg, {w:g} rad/s ...")
            result = run_scenario(
                "steady-drift",
                duration_s=duration_s,
                seed=seed,
                steer_rad=-math.radians(s),
                yaw_rate_rad_s=w,
                params=params,
            )
            summary = result.summary
            row = {
                "target_steer_deg": s,
                "target_yaw_rate_rad_s": w,
                "survived": summary["survived"],
                "mujoco": summary["steady_state"],
                "error_pct": {},
                "predicted": {},
            }
            for model, key in ERROR_KEYS.items():
                row["error_pct"][model] = summary[key] or {
                    label: {q: float("nan") for q in ERROR_QUANTITIES} for label in ("ndesa", "adesa")
                }
                row["predicted"][model] = {
                    label: {a: float(getattr(eq, a)) for a in ERROR_QUANTITIES.values()}
                    for label, eq in result.predictions.get(model, {}).items()
                }
            rows.append(row)
    times = {}
    targets = [(-math.radians(s), w) for s in steer_deg for w in yaw_rates]
    for label, solver in (("ndesa", ndesa), ("adesa", adesa)):
        solver(*targets[0], params)
        samples = []
        for _ in range(5):
            t0 = time.perf_counter()
            for d, w in targets:
                solver(d, w, params)
            samples.append((time.perf_counter() - t0) / len(targets))
        times[label] = statistics.median(samples)
    return EquilibriumComparison(rows, times)


def plot_comparison(comparison: EquilibriumComparison, path: str | Path) -> None:
    """Fig. 5: (a)-(c) MuJoCo vs NDESA/ADESA against yaw rate; (d) mean errors and solve times."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in comparison.rows if r["survived"]]
    fig, axes = plt.subplots(1, 4, figsize=(17, 4))
    panels = [
        ("rear_wheel_rad_s", "rear wheel (rad/s)", 1.0),
        ("roll_rad", "roll (deg)", 180 / math.pi),
        ("front_wheel_rad_s", "front wheel (rad/s)", 1.0),
    ]
    markers = "osD^v<>"
    for ax, (attr, label, scale) in zip(axes[:3], panels):
        for i, s in enumerate(sorted({r["target_steer_deg"] for r in rows})):
            sel = [r for r in rows if r["target_steer_deg"] == s]
            w = [r["mujoco"]["yaw_rate_rad_s"] for r in sel]
            ax.plot(
                w,
                [r["mujoco"][attr] * scale for r in sel],
                "k-",
                marker=markers[i % len(markers)],
                label=f"MuJoCo (MS), CS {s:g} deg",
            )
            for model, style in (("extended", "-"), ("paper", ":")):
                for solver, colour in (("ndesa", "C3"), ("adesa", "C0")):
                    ax.plot(
                        w,
                        [r["predicted"][model][solver][attr] * scale for r in sel],
                        style,
                        color=colour,
                        marker=markers[i % len(markers)],
                        markersize=3,
                        label=f"{solver.upper()} ({model} model)",
                    )
        ax.set_xlabel("measured yaw rate (rad/s)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    handles, labels_ = axes[0].get_legend_handles_labels()
    unique = dict(zip(labels_, handles))  # one entry per label (the steer angles repeat the solver lines)
    axes[0].legend(unique.values(), unique.keys(), fontsize=7)
    summary = comparison.summary()["error_pct"]
    labels = [f"{solver.upper()}\n{model}" for model in MODEL_VARIANTS for solver in ("ndesa", "adesa")]
    x = np.arange(len(labels))
    for i, (q, name) in enumerate((("roll", "RAE"), ("rear_wheel", "RVE"), ("front_wheel", "FVE"))):
        vals = [
            summary[model][solver][q]["mean"] for model in MODEL_VARIANTS for solver in ("ndesa", "adesa")
        ]
        axes[3].bar(x + (i - 1) * 0.25, vals, 0.25, label=name)
    axes[3].set_xticks(x, labels, fontsize=8)
    axes[3].set_ylabel("mean error vs MuJoCo (%)")
    axes[3].legend(fontsize=8)
    times = comparison.solve_time_s
    axes[3].set_title(
        f"T: NDESA {times['ndesa'] * 1e6:.0f} us, ADESA {times['adesa'] * 1e6:.0f} us per solve", fontsize=9
    )
    axes[3].grid(axis="y", alpha=0.3)
    fig.suptitle("Drifting equilibria: MuJoCo steady states (MPC in the loop) against NDESA and ADESA")
    fig.tight_layout()
    with atomic_write(path, "wb") as handle:
        fig.savefig(handle, format="png", dpi=120)
    plt.close(fig)
