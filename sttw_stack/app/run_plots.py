"""Figures of closed-loop runs: states against their references (the paper's Figs. 6-7)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from sttw_stack.app.run import RunOutcome
from sttw_stack.core.fileio import atomic_write
from sttw_stack.core.msgs import PathState, SourceHealth, topic_of
from sttw_stack.telemetry import Topics


def plot_run(result: RunOutcome, path: str | Path) -> None:
    """Steer, roll, yaw rate, wheel speeds (and mu under the rear tyre on tiles) against time.

    With estimates: the estimate on each state's panel; where they carry a covariance, its
    +-2 sigma band on roll and yaw rate; where they carry friction, mu_hat (+-2 std) against
    the mu under the rear tyre (its own panel), and each friction change the estimator detected
    (its ``/health`` record) as a dash-dotted line over every panel. A full run (its telemetry has the
    supervisor's :class:`~sttw_stack.core.msgs.PhaseState`) gets its phases shaded over every panel and a top
    view of the rear contact's path, coloured by phase. A drift circle placed in the world (its
    :class:`~sttw_stack.core.msgs.PathState`) gets a top view of the path against the wanted circle and
    the loop's centre error over time; a figure-8 (both) the phases' top view with both wanted circles
    and each circle's centre error over time.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truths = result.sink.messages(Topics.TRUTH)
    refs = result.sink.messages(Topics.REFERENCE)
    applied = result.sink.messages(Topics.APPLIED)
    t = np.array([m.t_ns for m in truths]) / 1e9
    t_ref = np.array([m.t_ns for m in refs]) / 1e9
    t_cmd = np.array([m.t_ns for m in applied]) / 1e9
    panels = [
        ("steer (deg)", np.degrees([m.steer_rad for m in truths]), np.degrees([r.steer_rad for r in refs])),
        ("roll (deg)", np.degrees([m.roll_rad for m in truths]), np.degrees([r.roll_rad for r in refs])),
        ("yaw rate (rad/s)", [m.yaw_rate_rad_s for m in truths], [r.yaw_rate_rad_s for r in refs]),
        ("front wheel (rad/s)", [m.front_wheel_rad_s for m in truths], [r.front_wheel_rad_s for r in refs]),
        ("rear wheel (rad/s)", [m.rear_wheel_rad_s for m in truths], [r.rear_wheel_rad_s for r in refs]),
    ]
    estimates = [e for e in result.sink.messages(Topics.ESTIMATE) if e.valid]
    t_est = np.array([e.t_ns for e in estimates]) / 1e9
    friction = [e for e in estimates if np.isfinite(e.friction_coefficient)]
    varying_mu = len({round(m.mu_rear, 9) for m in truths}) > 1
    rows = len(panels) + (1 if varying_mu or friction else 0)
    phase_spans = _phase_spans(result.sink.messages(Topics.PHASE))
    path_states = result.sink.messages(topic_of(PathState))
    if phase_spans or path_states:
        fig = plt.figure(figsize=(15, 1.9 * rows))
        grid = fig.add_gridspec(rows, 3)
        axes = [fig.add_subplot(grid[0, :2])]
        axes += [fig.add_subplot(grid[i, :2], sharex=axes[0]) for i in range(1, rows)]
        if phase_spans and path_states:  # the figure-8: its phases' path against both circles
            top = fig.add_subplot(grid[: rows - 2, 2])
            _wanted_circles(top, path_states)  # (before the phases' path: that one frames the view)
            _plot_phases(axes, top, phase_spans, truths)
            _centre_errors(fig.add_subplot(grid[rows - 2 :, 2]), path_states, result.summary)
        elif phase_spans:
            _plot_phases(axes, fig.add_subplot(grid[:, 2]), phase_spans, truths)
        else:
            top = fig.add_subplot(grid[: rows - 2, 2])
            _plot_path(
                top, fig.add_subplot(grid[rows - 2 :, 2]), path_states, truths, estimates, result.summary
            )
    else:
        fig, axes = plt.subplots(rows, 1, figsize=(10, 1.9 * rows), sharex=True)
    for ax, (label, actual, ref) in zip(axes, panels):
        ax.plot(t, actual, color="C0", lw=1.2, label="MuJoCo")
        if len(refs):
            ax.plot(t_ref, ref, "--", color="C3", lw=1.0, label="reference (ADESA/NDESA, shifted)")
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3)
    if estimates:
        _plot_estimates(axes, t_est, estimates)
    if len(applied):
        axes[4].plot(
            t_cmd, [m.rear_wheel_rad_s for m in applied], color="C2", lw=0.6, alpha=0.6, label="commanded"
        )
    # The user's targets (the schedule); the references above are shifted by the offset-free
    # integrator so that the robot ends up at these.
    if len(t):
        target_steer, target_yaw = result.schedule(t - t[0])
        axes[0].plot(t, np.degrees(target_steer), ":", color="k", lw=1.0, label="target")
        axes[2].plot(t, target_yaw, ":", color="k", lw=1.0, label="target")
        axes[2].legend(fontsize=7, loc="best")
    axes[0].legend(fontsize=7, loc="best")
    axes[4].legend(fontsize=7, loc="best")
    if varying_mu or friction:
        axes[-1].step(
            t, [m.mu_rear for m in truths], where="post", color="C4", lw=0.8, label="under the rear tyre"
        )
        axes[-1].axhline(
            result.summary.get("controller_mu", np.nan),
            color="grey",
            ls=":",
            lw=0.8,
            label="controller prior",
        )
        if friction:
            t_mu = np.array([e.t_ns for e in friction]) / 1e9
            mu = np.array([e.friction_coefficient for e in friction])
            std = np.array([e.friction_std for e in friction])
            axes[-1].plot(t_mu, mu, color="C1", lw=1.0, label="mu_hat")
            axes[-1].fill_between(
                t_mu, mu - 2 * std, mu + 2 * std, color="C1", alpha=0.25, lw=0, label="+-2 std"
            )
            axes[-1].legend(fontsize=7, loc="best")
        axes[-1].set_ylabel("mu under\nrear tyre", fontsize=8)
        axes[-1].grid(alpha=0.3)
    _plot_friction_changes(
        axes, [m for m in result.sink.messages(topic_of(SourceHealth)) if m.is_friction_change]
    )
    axes[-1].set_xlabel("time (s)")
    s = result.summary
    status = "survived" if s["survived"] else s["stop_reason"]
    if "stopped" in s:
        status += ", stopped at rest upright" if s["stopped"] else ", did not stop"
    history = result.sink.history_s
    if history is not None and s["duration_s"] > history:
        # the run's record holds its last [telemetry] memory_history_s; the log has the whole run
        status += f" (its last {history:g} s of {s['duration_s']:.0f} s; `sttw log plot` draws all)"
    fig.suptitle(
        f"{result.name} (seed {s['seed']}): {status}; MPC solve p50 {s['mpc']['solve_ms_p50']:.2f} ms, "
        f"p99 {s['mpc']['solve_ms_p99']:.2f} ms",
        fontsize=10,
    )
    fig.tight_layout()
    with atomic_write(path, "wb") as handle:
        fig.savefig(handle, format="png", dpi=120)
    plt.close(fig)


def _plot_friction_changes(axes, records: list) -> None:
    """A dash-dotted line at each detected friction change over every panel; the last panel's legend
    names it with the jump (the record's detail, e.g. "mu 0.303 -> 0.197")."""
    for i, record in enumerate(records):
        t = record.t_ns / 1e9
        jump = record.detail.split(": ", 1)[1].split(" (", 1)[0] if ": " in record.detail else ""
        for ax in axes:
            ax.axvline(t, color="C6", ls="-.", lw=1.0, alpha=0.8)
        axes[-1].plot(
            [],
            [],
            color="C6",
            ls="-.",
            lw=1.0,
            label=f"friction change detected at {t:.3f} s{': ' + jump if jump else ''}" if i < 3 else None,
        )
    if records:
        axes[-1].legend(fontsize=7, loc="best")


#: Shading colour of each full-run phase (sttw_stack.control.full_run.supervisor.PHASES).
_PHASE_COLOURS = {
    "upright": "C0",
    "entry": "C1",
    "drift": "C3",
    "exit": "C2",
    "braking": "C4",
    "stopped": "C7",
}


def _phase_spans(states: list) -> list[tuple[str, float, float]]:
    """(phase, start s, end s) of each stretch of one phase in the supervisor's PhaseState messages."""
    spans: list[tuple[str, float, float]] = []
    for msg in states:
        t = msg.t_ns / 1e9
        if spans and spans[-1][0] == msg.phase:
            spans[-1] = (msg.phase, spans[-1][1], t)
        else:
            if spans:
                spans[-1] = (spans[-1][0], spans[-1][1], t)
            spans.append((msg.phase, t, t))
    return spans


def _plot_phases(axes, top, spans: list[tuple[str, float, float]], truths: list) -> None:
    """Phases shaded behind the state panels; the top view of the path (paper world: X up the page
    would flip handedness, so X right and Y down, as seen from above with z down)."""
    for ax in axes:
        for phase, t0, t1 in spans:
            ax.axvspan(t0, t1, color=_PHASE_COLOURS.get(phase, "grey"), alpha=0.12, lw=0)
    for phase, t0, t1 in spans:
        axes[0].text(
            0.5 * (t0 + t1),
            1.02,
            phase,
            transform=axes[0].get_xaxis_transform(),
            ha="center",
            fontsize=7,
            color=_PHASE_COLOURS.get(phase, "grey"),
        )
    t = np.array([m.t_ns for m in truths]) / 1e9
    x = np.array([m.x_m for m in truths])
    y = np.array([m.y_m for m in truths])
    for phase, t0, t1 in spans:
        sel = (t >= t0) & (t <= t1)
        top.plot(x[sel], y[sel], color=_PHASE_COLOURS.get(phase, "grey"), lw=1.2, label=phase)
    if len(x):
        top.plot(x[0], y[0], "o", color="k", ms=4, label="start (rest)")
        top.plot(x[-1], y[-1], "s", color="k", ms=4, label="end")
    _top_view(top, "top view of the rear contact's path")


def _top_view(top, title: str) -> None:
    """A top view's frame: equal axes, the paper world seen from above (X right, Y down: z is down)."""
    top.set_aspect("equal", adjustable="datalim")
    top.invert_yaxis()  # paper world: Y to the right of X, seen from above
    top.set_xlabel("X (m)")
    top.set_ylabel("Y (m)")
    top.set_title(title, fontsize=9)
    top.grid(alpha=0.3)
    top.legend(fontsize=7, loc="best")


def _plot_path(top, error_axes, states: list, truths: list, estimates: list, summary: dict) -> None:
    """The drift circle from above (the paper's world, X right and Y down as seen from above with z
    down): the wanted circle, the rear contact's path (truth; the estimate's where it has a pose), the
    loop's centre estimate; and below, the centre error over time with the settling."""
    _wanted_circles(top, states)
    if truths:
        top.plot([m.x_m for m in truths], [m.y_m for m in truths], color="C0", lw=0.8, label="path (truth)")
    posed = [e for e in estimates if np.isfinite(e.x_m)]
    if posed:
        top.plot([e.x_m for e in posed], [e.y_m for e in posed], color="C1", lw=0.6, label="path (estimate)")
    centre_x, centre_y = [m.centre_x_m for m in states], [m.centre_y_m for m in states]
    top.plot(centre_x, centre_y, color="C3", lw=0.8, label="centre (loop)")
    top.plot(states[0].centre_x_m, states[0].centre_y_m, "o", color="C3", ms=4, label="centre at the start")
    _top_view(top, "the drift circle from above")
    t = np.array([m.t_ns for m in states]) / 1e9
    error_axes.plot(t, [m.centre_error_m for m in states], color="C3", lw=0.8, label="centre error (loop)")
    path = summary.get("path") or {}
    if path.get("settle_s") is not None and len(t):
        error_axes.axvline(t[0] + path["settle_s"], color="grey", ls=":", lw=0.8, label="settled (lap fit)")
    _error_frame(error_axes)


def _targets(states: list) -> list[tuple[float, float, float]]:
    """The distinct wanted circles (x, y, radius) the loop aimed at, in order (the figure-8's two)."""
    return list(dict.fromkeys((m.target_x_m, m.target_y_m, m.target_radius_m) for m in states))


def _wanted_circles(top, states: list) -> None:
    """Every wanted circle of the loop's states, dashed, with its centre."""
    angle = np.linspace(0.0, 2 * np.pi, 200)
    targets = _targets(states)
    for k, (cx, cy, r) in enumerate(targets):
        label = "wanted circle" if len(targets) == 1 else f"wanted circle {'AB'[k] if k < 2 else k}"
        top.plot(cx + r * np.cos(angle), cy + r * np.sin(angle), "--", color="k", lw=1.0, label=label)
        top.plot(cx, cy, "+", color="k", ms=8)


def _centre_errors(error_axes, states: list, summary: dict) -> None:
    """The figure-8's centre error over time (the loop's), one colour per circle, with each circle's
    lap-fit RMS from the summary."""
    circles = (summary.get("path") or {}).get("circles") or []
    for k, target in enumerate(_targets(states)):
        own = [m for m in states if (m.target_x_m, m.target_y_m, m.target_radius_m) == target]
        rms = circles[k]["centre_error_rms_m"] if k < len(circles) else math.nan
        error_axes.plot(
            np.array([m.t_ns for m in own]) / 1e9,
            [m.centre_error_m for m in own],
            ".",
            ms=1.5,
            color=f"C{3 + k}",
            label=f"circle {'AB'[k] if k < 2 else k} (lap fits {rms:.3f} m RMS)",
        )
    _error_frame(error_axes)


def _error_frame(error_axes) -> None:
    """The centre-error panel's labels, grid and legend."""
    error_axes.set_xlabel("time (s)")
    error_axes.set_ylabel("centre error (m)", fontsize=8)
    error_axes.grid(alpha=0.3)
    error_axes.legend(fontsize=7, loc="best")


#: (panel, state name, scale to the panel's unit) for the estimate's overlay; roll and yaw rate get the band.
_ESTIMATE_PANELS = (
    (0, "steer_rad", np.degrees),
    (1, "roll_rad", np.degrees),
    (2, "yaw_rate_rad_s", None),
    (3, "front_wheel_rad_s", None),
    (4, "rear_wheel_rad_s", None),
)
#: The covariance's index of each banded state (x = [delta, phi, phidot, psidot, omega_f]).
_BANDED = {"roll_rad": 1, "yaw_rate_rad_s": 3}


def _plot_estimates(axes, t_est: np.ndarray, estimates: list) -> None:
    """The estimate on the state panels; +-2 sigma from its covariance on roll and yaw rate."""
    with_cov = [len(e.covariance) == 25 for e in estimates]
    for panel, name, scale in _ESTIMATE_PANELS:
        value = np.array([getattr(e, name) for e in estimates], dtype=float)
        convert = scale or (lambda v: v)
        axes[panel].plot(t_est, convert(value), color="C1", lw=0.8, alpha=0.9, label="estimate")
        if name in _BANDED and any(with_cov):
            i = _BANDED[name]
            sigma = np.array(
                [
                    math.sqrt(max(e.covariance[6 * i], 0.0)) if ok else np.nan
                    for e, ok in zip(estimates, with_cov)
                ]
            )
            axes[panel].fill_between(
                t_est,
                convert(value - 2 * sigma),
                convert(value + 2 * sigma),
                color="C1",
                alpha=0.25,
                lw=0,
                label="estimate +-2 sigma",
            )
        axes[panel].legend(fontsize=7, loc="best")
