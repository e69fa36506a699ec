"""Where a steady drift's wall time goes, per 20 ms control period, part by part.

Wraps the methods named in :data:`PARTS` with ``time.perf_counter`` timers (exclusive: a part's
time excludes the wrapped parts it calls), counts only what runs inside ``ControlLoop.run``
(not the MPC build, the pre-arm checks or the summary) and prints each part's ms per period,
its share and its calls per period, then the wrapped run's realtime factor (the timers cost
~1 us a call, a few per cent of the run: compare shares, not absolute times, with an unwrapped run).

Run: PYTHONPATH=. MUJOCO_GL=egl python benchmarks/attribute_frames.py [--io frames|sim]
[--estimator ekf|sensors] [--seconds 5] [--friction-std-max 0.02] [--full-solves]

``--friction-std-max`` hands the EKF's friction estimate to the controller once its standard
deviation is within it (``[estimator] friction_std_max``, as the adapting scenarios do; the
steady-drift scenario never hands it): mu then changes a little every period. ``--full-solves``
turns the warm DARE and the equilibrium's continuation off (``WARM_DARE`` / ``CONTINUATION``
False: the full solves every period, as before them; docs/mpc.md, "Per-period work").
"""

from __future__ import annotations

import argparse
import importlib
import time
from collections import defaultdict
from dataclasses import replace

#: (module, class, method, the part's name); a name may collect several methods
PARTS: tuple[tuple[str, str, str, str], ...] = (
    ("sttw_stack.loop.control_loop", "ControlLoop", "step", "loop: step itself"),
    ("sttw_stack.loop.control_loop", "ControlLoop", "publish", "telemetry: publish to the sinks"),
    ("sttw_stack.loop.failsafe", "FailsafeLadder", "observe", "failsafe ladder"),
    ("estimators.ekf.filter", "EkfEstimator", "update", "estimator"),
    ("estimators.sensor_direct", "SensorDirectEstimator", "update", "estimator"),
    ("sttw_stack.control.loop_controller", "MPCController", "step", "controller: rest"),
    ("sttw_stack.control.mpc.controller", "DriftMPC", "step", "MPC: solve and its call"),
    ("sttw_stack.control.mpc.controller", "DriftMPC", "riccati", "MPC: terminal Riccati (DARE)"),
    ("sttw_stack.control.mpc.reference", "ReferenceGenerator", "reference", "references (NDESA)"),
    ("sim_bridge.plant.sim_io", "PlantIO", "write", "direct plant: write (rest)"),
    ("sim_bridge.bike.frames_io", "FramesIO", "_observe", "truth: read and record"),
    ("drivers.hardware_io", "HardwareIO", "read", "stack: HardwareIO.read (rest)"),
    ("drivers.hardware_io", "HardwareIO", "write", "stack: HardwareIO.write (rest)"),
    ("drivers.odrive.axis", "OdriveAxes", "receive", "stack: CAN decode"),
    ("drivers.odrive.axis", "OdriveAxes", "command", "stack: CAN encode"),
    ("drivers.mavlink.imu", "MavlinkDecoder", "feed", "MAVLink parse (pymavlink, both sides)"),
    ("drivers.mavlink.imu", "MavlinkEncoder", "pack", "MAVLink pack (pymavlink)"),
    ("can.interfaces.virtual", "VirtualBus", "send", "python-can virtual send (both sides)"),
    ("sim_bridge.bike.virtual_bike", "VirtualBike", "advance_to", "bike: step loop (rest)"),
    ("sim_bridge.plant.mujoco_plant", "Plant", "step_physics", "physics: MuJoCo steps + tyre"),
    ("sim_bridge.plant.mujoco_plant", "Plant", "hold_physics", "physics: MuJoCo steps + tyre"),
    ("sim_bridge.bike.virtual_bike", "VirtualBike", "_receive_can", "bike: CAN receive + nodes"),
    ("sim_bridge.bike.odrive_node", "EmulatedOdrive", "torque_nm", "bike: node torques"),
    ("sim_bridge.bike.odrive_node", "EmulatedOdrive", "poll", "bike: node polls (+ CAN encode)"),
    ("sim_bridge.plant.mujoco_plant", "Plant", "imu_sample", "bike: IMU evaluation (scratch MjData)"),
    ("sim_bridge.plant.mujoco_plant", "Plant", "attitude_sample", "bike: attitude sample"),
    (
        "sim_bridge.bike.virtual_bike",
        "VirtualBike",
        "_sample_imu",
        "bike: flight controller sample (+ noise, encode)",
    ),
    (
        "sim_bridge.bike.flight_controller",
        "EmulatedFlightController",
        "exchange",
        "bike: flight controller exchange",
    ),
)


def install() -> tuple[dict[str, float], dict[str, int], dict[str, float]]:
    """Wrap :data:`PARTS` and ``ControlLoop.run``; returns (seconds, calls, {"run": loop seconds}), filled as
    it runs."""
    seconds: dict[str, float] = defaultdict(float)
    calls: dict[str, int] = defaultdict(int)
    loop_time = {"run": 0.0}
    inner: list[float] = []  # the wrapped time of each open part's callees
    active = [False]
    clock = time.perf_counter

    def wrap(orig, label):
        def timed(*args, **kwargs):
            if not active[0]:
                return orig(*args, **kwargs)
            t0 = clock()
            inner.append(0.0)
            try:
                return orig(*args, **kwargs)
            finally:
                dt = clock() - t0
                seconds[label] += dt - inner.pop()
                calls[label] += 1
                if inner:
                    inner[-1] += dt

        return timed

    for module, cls_name, method, label in PARTS:
        cls = getattr(importlib.import_module(module), cls_name)
        setattr(cls, method, wrap(cls.__dict__[method], label))
    loop_cls = importlib.import_module("sttw_stack.loop.control_loop").ControlLoop
    run = loop_cls.run

    def timed_run(self, *args, **kwargs):
        active[0] = True
        t0 = clock()
        try:
            return run(self, *args, **kwargs)
        finally:
            loop_time["run"] += clock() - t0
            active[0] = False

    loop_cls.run = timed_run
    return seconds, calls, loop_time


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--io", choices=("frames", "sim"), default="frames", help="[io] backend (default frames)"
    )
    parser.add_argument("--estimator", choices=("ekf", "sensors"), default="ekf", help="(default ekf)")
    parser.add_argument("--seconds", type=float, default=5.0, help="simulated seconds (default 5)")
    parser.add_argument(
        "--friction-std-max",
        type=float,
        default=None,
        help="hand the estimated mu to the controller within this std (default: never)",
    )
    parser.add_argument(
        "--full-solves",
        action="store_true",
        help="the full DARE and NDESA every period (WARM_DARE, CONTINUATION False)",
    )
    args = parser.parse_args(argv)
    if args.full_solves:
        import sttw_stack.control.mpc.controller as mpc_module
        import sttw_stack.control.mpc.reference as reference_module

        mpc_module.WARM_DARE = reference_module.CONTINUATION = False
    seconds, calls, loop_time = install()
    from sim_bridge.experiments.scenarios import scenario_config
    from sttw_stack.app.run import run

    config = scenario_config("steady-drift", duration_s=args.seconds)
    estimator = replace(config.estimator, name=args.estimator, friction_std_max=args.friction_std_max)
    config = config.replace(io=replace(config.io, name=args.io), estimator=estimator)
    outcome = run(config, confirm_arm=lambda: True)
    periods = outcome.result.steps
    total = sum(seconds.values())
    handed = "" if args.friction_std_max is None else f", mu handed within std {args.friction_std_max}"
    handed += ", full solves" if args.full_solves else ""
    print(
        f"{args.io} + {args.estimator}{handed}, {periods} periods; wrapped run's realtime factor "
        f"{outcome.summary['realtime_factor']:.2f}x; loop {loop_time['run'] / periods * 1e3:.2f} ms per "
        "period"
    )
    print(f"{'part':52s} {'ms/period':>10s} {'share':>7s} {'calls/period':>13s}")
    for label, value in sorted(seconds.items(), key=lambda kv: -kv[1]):
        print(
            f"{label:52s} {value / periods * 1e3:10.3f} {100 * value / total:6.1f}% "
            f"{calls[label] / periods:13.1f}"
        )
    print(f"{'sum (the rest of the loop is outside every part)':52s} {total / periods * 1e3:10.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
