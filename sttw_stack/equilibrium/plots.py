"""Matplotlib figures of equilibrium sweeps (drawn off-screen, written atomically)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sttw_stack.core.fileio import atomic_write
from sttw_stack.equilibrium.sweeps import Branch, Comparison
from sttw_stack.equilibrium.types import ERROR_QUANTITIES


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only; never needs a display
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | Path) -> None:
    with atomic_write(path, "wb") as handle:
        fig.savefig(handle, format=Path(path).suffix.lstrip(".") or "png", dpi=130, bbox_inches="tight")


def plot_curves(branches: list[Branch], path: str | Path) -> None:
    """The paper's Fig. 4: rear slip angle, roll and rear wheel speed against yaw rate."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.4))
    steers = sorted({b.steer_deg for b in branches})
    colours = dict(zip(steers, plt.cm.viridis(np.linspace(0.0, 0.85, len(steers)))))
    panels = [
        ("rear_slip_angle_rad", "rear slip angle $\\delta_r$ (deg)", np.degrees),
        ("roll_rad", "roll $\\varphi$ (deg)", np.degrees),
        ("rear_wheel_rad_s", "rear wheel $\\omega_r$ (rad/s)", lambda v: v),
    ]
    for ax, (name, label, convert) in zip(axes, panels):
        for br in branches:
            style = "-" if br.branch == "counter-steer" else "--"
            tag = "CS" if br.branch == "counter-steer" else "PS"
            ax.plot(
                br.yaw_rates,
                convert(br.values(name)),
                style,
                color=colours[br.steer_deg],
                label=f"{tag} {br.steer_deg:g} deg",
            )
        ax.set_xlabel("yaw rate $\\dot\\psi$ (rad/s)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].axhline(90.0, color="grey", lw=0.8, ls=":")
    axes[0].annotate(
        "90 deg: pure rolling",
        (axes[0].get_xlim()[0], 90.0),
        fontsize=8,
        color="grey",
        xytext=(4, 3),
        textcoords="offset points",
    )
    axes[0].legend(fontsize=8, ncol=2)
    fig.suptitle(
        "Steady-state drifting equilibria (NDESA, right turns; left turns mirror). "
        "CS: counter-steer, PS: positive steer"
    )
    _save(fig, path)
    plt.close(fig)


def plot_comparison(comparison: Comparison, path: str | Path) -> None:
    """Fig. 5(d)-style bars: mean ADESA error per quantity and steer angle, with the timings."""
    plt = _pyplot()
    fig, (ax, ax_t) = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw={"width_ratios": [2, 1]})
    names = list(ERROR_QUANTITIES)
    width = 0.8 / len(comparison.steer_deg)
    x = np.arange(len(names))
    for i, s in enumerate(comparison.steer_deg):
        means = [np.nanmean(comparison.errors_pct[n][i]) for n in names]
        maxes = [np.nanmax(comparison.errors_pct[n][i]) for n in names]
        bars = ax.bar(x + i * width, means, width, label=f"CS {s:g} deg")
        ax.scatter(x + i * width, maxes, marker="_", s=200, color=bars.patches[0].get_facecolor())
    ax.set_xticks(x + 0.4 - width / 2, ["roll (RAE)", "front wheel (FVE)", "rear wheel (RVE)"])
    ax.set_ylabel("ADESA vs NDESA relative error (%)\nbars: mean, ticks: max")
    ax.axhline(6.0, color="grey", ls=":", lw=0.8)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    times = [comparison.ndesa_solve_s, comparison.adesa_solve_s, comparison.adesa_batched_point_s]
    ax_t.bar(["NDESA", "ADESA", "ADESA\nbatched"], times, color=["C3", "C0", "C2"])
    ax_t.set_yscale("log")
    ax_t.set_ylabel("time per solve (s, median)")
    for i, t in enumerate(times):
        ax_t.annotate(
            f"{t * 1e6:.3g} us", (i, t), ha="center", xytext=(0, 3), textcoords="offset points", fontsize=8
        )
    ax_t.grid(axis="y", alpha=0.3)
    fig.suptitle(
        "ADESA against NDESA (model vs model; the MuJoCo comparison is `sttw sim compare-equilibria`)"
    )
    _save(fig, path)
    plt.close(fig)
