"""A python-can bus opened from configuration, kept on this host when it is a multicast bus.

Any python-can interface works (``socketcan`` on the robot, ``virtual`` in one process,
``udp_multicast`` between processes). Two things python-can's ``udp_multicast`` does that
a stack must not:

- it joins the multicast group on the default-route interface with a hop limit of 1, so
  frames leave the machine. :func:`open_can_link` sets the hop limit (TTL) to 0, sends
  through 127.0.0.1 (``IP_MULTICAST_IF``) and moves the group membership from INADDR_ANY to
  127.0.0.1. Only IPv4 groups are accepted for that reason.
- multicast loopback hands a process its own frames back (``receive_own_messages`` cannot
  turn that off). :class:`CanLink` tags every frame it sends (``msg.channel``, which
  survives the trip) and drops frames carrying its own tag.
"""

from __future__ import annotations

import ipaddress
import socket
import struct
from dataclasses import dataclass
from typing import Any

import can

from sttw_stack.core.errors import UserError

LOOPBACK_V4 = "127.0.0.1"
#: python-can's udp_multicast default port.
DEFAULT_MULTICAST_PORT = 43113


class CanConfigError(UserError):
    """A CAN bus that cannot be opened as configured; the message names the key."""


@dataclass(frozen=True)
class CanBusOptions:
    """Where the CAN bus is.

    Attributes:
        interface: a python-can interface name ("socketcan", "virtual", "udp_multicast", ...).
        channel: the interface's channel ("can0"; a virtual bus name; an IPv4 multicast group
            such as "239.74.163.2" for udp_multicast).
        bitrate: bit/s for interfaces that set it (socketcan takes it from ``ip link``: omit).
        port: UDP port (udp_multicast only).
    """

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int | None = None
    port: int = DEFAULT_MULTICAST_PORT

    def __post_init__(self) -> None:
        if self.interface == "udp_multicast":
            try:
                group = ipaddress.ip_address(self.channel)
            except ValueError:
                group = None
            if not (isinstance(group, ipaddress.IPv4Address) and group.is_multicast):
                raise CanConfigError(
                    f"can_channel: udp_multicast needs an IPv4 multicast group such as "
                    f"239.74.163.2 (kept on loopback), got {self.channel!r}"
                )
        if not 0 < self.port < 65536:
            raise CanConfigError(f"can_port: expected a UDP port 1-65535, got {self.port!r}")


def _keep_on_loopback(bus: Any, group: str) -> None:
    """Hop limit 0, send via 127.0.0.1, membership on 127.0.0.1 only (see the module docstring)."""
    sock: socket.socket = bus._multicast._socket  # python-can keeps the socket here (4.x)
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("@I", 0))
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(LOOPBACK_V4))
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    group_b = socket.inet_aton(group)
    sock.setsockopt(
        socket.IPPROTO_IP, socket.IP_DROP_MEMBERSHIP, group_b + struct.pack("@I", socket.INADDR_ANY)
    )
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, group_b + socket.inet_aton(LOOPBACK_V4))


class CanLink:
    """One end of a CAN bus: ``send``, non-blocking ``drain``, ``recv`` with a timeout, ``shutdown``.

    Args:
        bus: an open python-can bus.
        tag: the ``channel`` tag put on sent frames; received frames carrying it are one's
            own (multicast loopback) and are dropped. None: no tagging (buses that do not
            return own frames).
    """

    def __init__(self, bus: can.BusABC, tag: str | None = None) -> None:
        self.bus = bus
        self.tag = tag
        self.sent = 0
        self.own_dropped = 0

    def send(self, msg: can.Message) -> None:
        if self.tag is not None:
            msg.channel = self.tag
        self.bus.send(msg)
        self.sent += 1

    def recv(self, timeout_s: float | None = 0.0) -> can.Message | None:
        """The next frame from another node, waiting at most ``timeout_s`` (0: do not wait)."""
        while True:
            msg = self.bus.recv(timeout_s)
            if msg is None:
                return None
            if self.tag is not None and msg.channel == self.tag:
                self.own_dropped += 1
                timeout_s = 0.0
                continue
            return msg

    def drain(self, limit: int = 100_000) -> list[can.Message]:
        """Every frame waiting now, oldest first (never blocks)."""
        out = []
        for _ in range(limit):
            msg = self.recv(0.0)
            if msg is None:
                break
            out.append(msg)
        return out

    def shutdown(self) -> None:
        self.bus.shutdown()


def open_can_link(options: CanBusOptions, tag: str | None = None) -> CanLink:
    """Open the bus ``options`` describe; a udp_multicast bus is kept on loopback and tagged.

    Raises :class:`CanConfigError` (one line naming the interface) when python-can cannot
    open it (no such interface, no SocketCAN in this kernel, ...).
    """
    kwargs: dict[str, Any] = {}
    if options.bitrate is not None:
        kwargs["bitrate"] = options.bitrate
    if options.interface == "udp_multicast":
        kwargs.update(port=options.port, hop_limit=0)
    try:
        bus = can.Bus(interface=options.interface, channel=options.channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as exc:
        raise CanConfigError(
            f"can_interface {options.interface!r} channel {options.channel!r}: cannot open the bus ({exc})"
        ) from None
    if options.interface == "udp_multicast":
        _keep_on_loopback(bus, options.channel)
        return CanLink(bus, tag or f"sttw-{id(bus):x}")
    return CanLink(bus, tag)
