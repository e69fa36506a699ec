"""``sttw bike``: the virtual bike as its own process, speaking CAN (udp_multicast, on loopback) and
MAVLink (UDP).

The stack runs unchanged in another process (``sttw run virtual-bike --arm``), exactly as it
would against the robot: ODrive CAN Simple frames on a python-can ``udp_multicast`` bus kept
on this host (hop limit 0, group joined on 127.0.0.1) and MAVLink 2 from the emulated flight
controller to a UDP port on 127.0.0.1.

Real time (default): the bike's physics follows the wall clock. ``--lockstep``: until it is
released the bike still runs in real time (the stack needs frames to arm); then it advances
one control period once it has that period's commands (a steer and a rear setpoint), and
after each period sends a period marker (MAVLink NAMED_VALUE_INT "sttw_step"), so the
stack's clock follows the frames and a run is deterministic. If no commands come for
``--command-timeout`` seconds it advances anyway, so the emulated ODrive watchdogs see a
dead stack. Ctrl-C / SIGTERM end the bike; its events (release, faults, watchdog) are
printed as they happen.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from dataclasses import fields, replace

from sim_bridge.bike.fault_flags import add_fault_argument, with_fault_flags
from sttw_stack.app.cli import CliError, add_params_argument, finite_float, params_from_args
from sttw_stack.loop.scheduling import check_priority, realtime_priority

#: Where the emulated flight controller sends by default (the stack's `udpin:127.0.0.1:14550`).
DEFAULT_MAVLINK = "udpout:127.0.0.1:14550"
#: The group and port of the shipped virtual-bike configuration.
DEFAULT_GROUP = "239.74.163.2"


class _Stop:
    """Set by SIGTERM/SIGINT: the main loop ends at its next turn."""

    requested = False


def _print_events(bike, printed: int) -> int:
    events = bike.events
    for t_ns, source, text in events[printed:]:
        print(f"bike t={t_ns / 1e9:8.3f} s [{source}] {text}", file=sys.stderr, flush=True)
    return len(events)


def run_bike(args: argparse.Namespace) -> int:
    from drivers.can_link import CanBusOptions, open_can_link
    from drivers.hardware_io import HardwareOptions
    from drivers.mavlink.imu import IMU_COUNTS, PymavlinkTransport
    from sim_bridge.bike.virtual_bike import VirtualBike
    from sttw_stack.app.config import load_config
    from sttw_stack.app.plugins import run_facts

    if args.duration is not None and not args.duration > 0:
        raise CliError(f"--duration: expected a positive number of seconds, got {args.duration:g}")
    if not args.mavlink.startswith(("udpout:127.", "udpout:localhost:")):
        raise CliError(
            "--mavlink: expected udpout:127.0.0.1:PORT (the bike sends only to this host), got "
            f"{args.mavlink!r}"
        )
    if args.imus is not None and args.imus not in IMU_COUNTS:
        raise CliError(f"--imus: expected 1, 2 or 3 (IMUs on the flight controller), got {args.imus}")
    if args.realtime_priority is not None:
        try:
            check_priority(args.realtime_priority, "--realtime-priority")
        except ValueError as exc:
            raise CliError(str(exc)) from None
    config = load_config(args.config)
    if args.params is not None:
        config = config.replace(vehicle=params_from_args(args))
    if args.seed is not None:
        config = config.with_overrides(run__seed=args.seed)
    config = with_fault_flags(config, args.fault)
    if (
        args.bus_voltage is not None
    ):  # the bike's own [io] key; the stack's HardwareIO would refuse it in the file
        config = config.replace(
            io=replace(config.io, options={**config.io.options, "bus_voltage_v": args.bus_voltage})
        )
    if args.imus is not None:  # [io] imus: read by both ends (the bike emulates, the stack expects)
        config = config.replace(io=replace(config.io, options={**config.io.options, "imus": args.imus}))
    io = dict(config.io.options)
    channel = args.can_channel or io.get("can_channel", DEFAULT_GROUP)
    port = args.can_port or int(io.get("can_port", 43113))
    can_link = open_can_link(CanBusOptions("udp_multicast", channel, port=port))
    try:
        transport = PymavlinkTransport(args.mavlink)
    except BaseException:
        can_link.shutdown()
        raise
    period_ns = int(round(config.controller_mpc.dt_s * 1e9))
    hardware_keys = tuple(f.name for f in fields(HardwareOptions)) + ("backend",)
    try:
        # The bike tags its own frames and drops them on receipt; it gets the raw bus.
        bike = VirtualBike.from_config(
            config.io.options,
            run_facts(config),
            can_link.bus,
            transport,
            ignore_io_keys=hardware_keys,
            stand=args.stand,
        )
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: setattr(_Stop, "requested", True))
        mode = "lock-step" if args.lockstep else "real time"
        held = {"drift": "in its drift", "upright": "upright at rest (launch stand)"}.get(bike.start_pose, "")
        where = (
            "on a stand (frame fixed, wheels free)"
            if args.stand
            else f"held {held} until the steer and rear axes are armed and commanded"
        )
        pace = _lockstep if args.lockstep else _real_time
        priority = config.run.realtime_priority if args.realtime_priority is None else args.realtime_priority
        # the emulated hardware keeps its pace as hardware would: its own cores, here a real-time priority
        with realtime_priority(priority) as scheduling:
            print(
                f"bike: {mode}, CAN udp_multicast {channel}:{port} (loopback), MAVLink {args.mavlink}; "
                f"{where}; scheduler {scheduling}",
                file=sys.stderr,
                flush=True,
            )
            printed = pace(bike, period_ns, args)
    finally:
        transport.close()
        can_link.shutdown()
    _print_events(bike, printed)
    print(
        f"bike: stopped at t = {bike.t_ns / 1e9:.3f} s; CAN frames sent {bike.frames_sent}, "
        f"received {bike.frames_received}, bad {bike.bad_frames}, dropped {bike.frames_dropped}",
        file=sys.stderr,
        flush=True,
    )
    return 0


def _ended(bike, start_ns: int, args: argparse.Namespace) -> bool:
    return _Stop.requested or (args.duration is not None and bike.t_ns - start_ns >= args.duration * 1e9)


def _real_time(bike, period_ns: int, args: argparse.Namespace) -> int:
    """Physics follows the wall clock, 1 ms at a time; returns how many events were printed."""
    start = bike.t_ns
    wall0 = time.monotonic_ns()
    printed = 0
    while not _ended(bike, start, args):
        bike.advance_to(start + time.monotonic_ns() - wall0)
        printed = _print_events(bike, printed)
        time.sleep(0.0005)
    return printed


def _lockstep(bike, period_ns: int, args: argparse.Namespace) -> int:
    """Real time until released; then one period per period of commands, each followed by a marker.

    Returns how many events were printed."""
    start = bike.t_ns
    wall0 = time.monotonic_ns()
    printed = 0
    index = 0
    next_marker = start
    while not _ended(bike, start, args):
        if not bike.released:
            target = start + time.monotonic_ns() - wall0
            while next_marker <= target and not bike.released:  # a marker every period, in real time
                bike.advance_to(next_marker)
                bike.mark_period(index)
                index += 1
                next_marker += period_ns
            time.sleep(0.0005)
        else:
            seen = dict(bike.setpoints_received)
            waited = time.monotonic()
            while not _Stop.requested and not all(
                bike.setpoints_received[a] > seen[a] for a in ("steer", "rear")
            ):
                if time.monotonic() - waited > args.command_timeout:
                    break  # a dead or stalled stack: advance anyway (the watchdogs must see it)
                time.sleep(0.0002)
                bike.receive()
            bike.advance_to(bike.t_ns + period_ns)
            bike.mark_period(index)
            index += 1
        printed = _print_events(bike, printed)
    return printed


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``bike`` command."""
    parser = subparsers.add_parser(
        "bike",
        help="the virtual bike as its own process (emulated ODrives on CAN, a flight controller on MAVLink)",
        description=__doc__.split("\n\n", 1)[1].replace("``", "'"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--config",
        default="virtual-bike",
        metavar="NAME|FILE.toml",
        help="run configuration: [vehicle], [targets] (the start drift), [run] seed, and the [io] "
        "floor, axes, imu and faults tables (default: the shipped virtual-bike)",
    )
    parser.add_argument(
        "--lockstep",
        action="store_true",
        help="advance one control period per period of commands (deterministic; see above)",
    )
    parser.add_argument(
        "--stand",
        action="store_true",
        help="on a bring-up stand: the frame fixed upright, the wheels off the floor and free "
        "(for sign checks and a first arm)",
    )
    parser.add_argument(
        "--duration",
        type=finite_float("--duration"),
        default=None,
        metavar="S",
        help="stop after S seconds of bike time (default: run until Ctrl-C)",
    )
    parser.add_argument(
        "--can-channel",
        default=None,
        metavar="GROUP",
        help=f"IPv4 multicast group of the CAN bus (default: [io] can_channel or {DEFAULT_GROUP})",
    )
    parser.add_argument(
        "--can-port",
        type=int,
        default=None,
        metavar="PORT",
        help="UDP port of the CAN bus (default: [io] can_port or 43113)",
    )
    parser.add_argument(
        "--mavlink",
        default=DEFAULT_MAVLINK,
        metavar="URL",
        help=f"where the flight controller sends, a pymavlink udpout string (default {DEFAULT_MAVLINK})",
    )
    parser.add_argument(
        "--seed", type=int, default=None, help="override [run] seed (start perturbation, noise, faults)"
    )
    parser.add_argument(
        "--command-timeout",
        type=finite_float("--command-timeout"),
        default=0.5,
        metavar="S",
        help="lock-step: advance anyway after S seconds without commands (default 0.5)",
    )
    parser.add_argument(
        "--realtime-priority",
        type=int,
        default=None,
        metavar="N",
        help="run the bike under SCHED_FIFO at priority N (1-99; 0: the normal scheduler; default: "
        "the config's [run] realtime_priority), so that a busy computer cannot slow the "
        "emulated hardware; needs root or CAP_SYS_NICE",
    )
    parser.add_argument(
        "--bus-voltage",
        type=finite_float("--bus-voltage"),
        default=None,
        metavar="V",
        help="the DC bus voltage every emulated ODrive reports (default 24; [io] bus_voltage_v): "
        "below [safety] min_bus_voltage_v the stack refuses to arm",
    )
    parser.add_argument(
        "--imus",
        type=int,
        default=None,
        metavar="N",
        help="IMUs on the emulated flight controller, 1, 2 or 3, each its own HIGHRES_IMU stream "
        "(default: [io] imus or 2; the stack's [io] imus should say the same)",
    )
    add_fault_argument(parser)
    add_params_argument(parser)
    parser.set_defaults(func=run_bike)
