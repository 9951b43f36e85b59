"""The one place canloop opens a python-can bus: :func:`open_bus`.

Every node process, the recorder, ``canloop dump`` and the replay go through :func:`open_bus`, so the rules of
the control network hold everywhere:

* ``udp_multicast`` (the multi-process fallback where there is no SocketCAN) is opened with ``hop_limit`` 0
  and nothing else: IPV6_MULTICAST_HOPS / IP_MULTICAST_TTL is 0, so no frame leaves the host. The value is read
  back from the socket after opening (:func:`multicast_hops`); a bus that does not read 0 is shut down.
* python-can's udp_multicast hands every bus its own frames back. :class:`HostLocalUdpMulticastBus` tags what it
  sends (``Message.channel``, which python-can's msgpack transport carries) with a per-bus token and drops frames
  carrying its own token, so a bus behaves like SocketCAN (no own frames unless asked). Received frames get the
  bus's channel as ``channel``, as SocketCAN does.
* The receive socket buffer is enlarged (default 4 MiB, capped by net.core.rmem_max) so that a briefly busy
  reader does not lose frames (python-can's default buffer holds about 166; 4 MiB about 6500).
* Receive timestamps on udp_multicast are the receiver's kernel wall clock (SO_TIMESTAMPNS), like SocketCAN.
* ``socketcan``: opened on the configured interface; a missing interface is an InputError naming it and
  pointing to scripts/vcan.sh.
* ``virtual``: python-can's in-process bus (tests, in-process runs), never receiving its own frames.
"""

from __future__ import annotations

import ipaddress
import os
import socket
import time
import uuid
import weakref
from pathlib import Path
from typing import Any

from canloop.busconf.config import SYS_CLASS_NET, BusConfig, load_bus_config
from canloop.errors import InputError

DEFAULT_RECEIVE_BUFFER_BYTES = 4 << 20  # capped by net.core.rmem_max

_OPENED: weakref.WeakSet = weakref.WeakSet()
_UDP_BUS_CLASS: list[type] = []  # filled on first use, so importing this module does not import python-can


def _udp_bus_class() -> type:
    """:class:`HostLocalUdpMulticastBus`, defined on first use (it subclasses python-can's UdpMulticastBus)."""
    if _UDP_BUS_CLASS:
        return _UDP_BUS_CLASS[0]
    import copy

    from can.interfaces.udp_multicast import UdpMulticastBus

    class HostLocalUdpMulticastBus(UdpMulticastBus):
        """python-can's udp_multicast, hop limit 0, without its own frames coming back."""

        def __init__(self, channel: str, port: int, hop_limit: int = 0, **kwargs: Any) -> None:
            if hop_limit != 0:
                raise ValueError(f"hop_limit must be 0 (got {hop_limit}): the fallback bus stays on this host")
            super().__init__(channel=channel, port=port, hop_limit=0, **kwargs)
            self._own_tag = f"canloop/{os.getpid()}/{uuid.uuid4().hex[:12]}"
            self._channel_name = channel
            self.own_frames_dropped = 0
            self.foreign_datagrams_dropped = 0
            _confine_receive_side(self)

        def send(self, msg, timeout=None):  # type: ignore[override]
            tagged = copy.copy(msg)
            tagged.channel = self._own_tag
            super().send(tagged, timeout)

        def _recv_internal(self, timeout):  # type: ignore[override]
            msg, filtered = super()._recv_internal(timeout)
            if msg is None:
                return None, False
            if msg.channel == self._own_tag:
                self.own_frames_dropped += 1
                return None, False  # BusABC.recv keeps waiting for the rest of the timeout
            msg.channel = self._channel_name
            msg.is_rx = True
            return msg, filtered

    _UDP_BUS_CLASS.append(HostLocalUdpMulticastBus)
    return HostLocalUdpMulticastBus


def _local_addresses() -> frozenset[str]:
    """This host's own IP addresses (IPv6 from /proc/net/if_inet6, IPv4 by SIOCGIFADDR on every interface)."""
    import fcntl
    import struct

    found = {"::1", "127.0.0.1"}
    try:
        for line in Path("/proc/net/if_inet6").read_text().splitlines():
            hexaddr = line.split()[0]
            found.add(str(ipaddress.IPv6Address(bytes.fromhex(hexaddr))))
    except (OSError, ValueError, IndexError):
        pass
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        for _index, name in socket.if_nameindex():
            try:
                req = struct.pack("256s", name.encode()[:15])
                found.add(socket.inet_ntoa(fcntl.ioctl(probe.fileno(), 0x8915, req)[20:24]))  # SIOCGIFADDR
            except OSError:
                continue
    return frozenset(found)


def is_local_sender(address: str, local: frozenset[str]) -> bool:
    """Whether a datagram's source address is one of this host's (zone suffixes such as %eth0 ignored)."""
    host = address.split("%", 1)[0]
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return False
    if ip.is_loopback:
        return True
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return str(ip) in local


def _confine_receive_side(bus: Any) -> None:
    """Keep the LAN out of the fallback bus (hop limit 0 keeps our frames in; this keeps theirs out).

    python-can binds its udp_multicast socket to the wildcard address, which takes any unicast datagram sent to
    this host's addresses on the port as a CAN frame. We replace the socket by one with the same options bound to
    the multicast group itself (only datagrams sent to the group are delivered, no listener on a host address),
    and drop any datagram whose sender is not this host (a multicast from another machine on the same group),
    counted in ``foreign_datagrams_dropped``.
    """
    import struct

    mc = bus._multicast
    family = socket.AF_INET if mc.ip_version == 4 else socket.AF_INET6
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        if mc.ip_version == 4:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("@I", 0))
        else:
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, struct.pack("@I", 0))
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if hasattr(socket, "SO_REUSEPORT"):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        if mc.timestamp_nanosecond:
            sock.setsockopt(socket.SOL_SOCKET, 35, 1)  # SO_TIMESTAMPNS, as python-can sets it
        sock.bind((mc.group, mc.port))
        group = socket.inet_pton(family, mc.group)
        if mc.ip_version == 4:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, group + struct.pack("@I", socket.INADDR_ANY))
        else:
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP, group + struct.pack("@I", 0))
    except OSError:
        sock.close()
        raise
    old, mc._socket = mc._socket, sock
    old.close()

    state = {"local": _local_addresses(), "refreshed": time.monotonic()}
    recv = mc.recv
    bus_ref = weakref.ref(bus)  # no reference cycle bus -> socket wrapper -> bus

    def recv_from_this_host(timeout=None):
        result = recv(timeout)
        if not result:
            return result
        sender = result[1][0] if isinstance(result[1], tuple) else str(result[1])
        if is_local_sender(sender, state["local"]):
            return result
        if time.monotonic() - state["refreshed"] > 1.0:  # the host's addresses may have changed (DHCP, SLAAC)
            state["local"], state["refreshed"] = _local_addresses(), time.monotonic()
            if is_local_sender(sender, state["local"]):
                return result
        owner = bus_ref()
        if owner is not None:
            owner.foreign_datagrams_dropped += 1
        return None  # BusABC.recv keeps waiting for the rest of its timeout

    mc.recv = recv_from_this_host


def _socket_of(bus: Any) -> socket.socket:
    """A socket object on a duplicate of the bus's file descriptor (same kernel socket, same options)."""
    return socket.socket(fileno=os.dup(bus.fileno()))


def multicast_hops(bus: Any) -> int:
    """IPV6_MULTICAST_HOPS (IPv6 group) or IP_MULTICAST_TTL (IPv4 group) of a udp_multicast bus's socket."""
    with _socket_of(bus) as sock:
        if sock.family == socket.AF_INET6:
            return sock.getsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS)
        return sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL)


def opened_buses() -> list[Any]:
    """The buses :func:`open_bus` opened in this process that are still alive (for confinement checks)."""
    return [bus for bus in list(_OPENED) if not getattr(bus, "_is_shutdown", False)]


def open_bus(
    config: BusConfig | None = None,
    *,
    can_filters: list[dict[str, Any]] | None = None,
    receive_buffer_bytes: int = DEFAULT_RECEIVE_BUFFER_BYTES,
    **overrides: Any,
):
    """Open the configured bus (``config`` default: :func:`load_bus_config`) as a ``can.BusABC``.

    ``overrides`` are extra python-can keyword arguments (they win over ``config.options``); ``hop_limit`` other
    than 0 and ``receive_own_messages`` are refused. Raises InputError for a bus that cannot be opened here.
    """
    import can

    config = config or load_bus_config()
    options = {**config.options, **overrides}
    if options.pop("receive_own_messages", False):
        raise ValueError("receive_own_messages is not supported: canloop's nodes never receive their own frames")
    where = f"bus {config.interface}:{config.channel}"
    if config.interface == "udp_multicast":
        hop = options.pop("hop_limit", 0)
        if hop != 0:
            raise InputError(f"{where}: hop_limit {hop!r} refused; canloop opens udp_multicast only with hop_limit 0")
        bus_class = _udp_bus_class()
        try:
            bus = bus_class(channel=config.channel, hop_limit=0, can_filters=can_filters, **options)
        except can.CanError as err:
            raise InputError(f"{where}: cannot open ({err}; cause: {err.__cause__})") from None
        hops = multicast_hops(bus)
        if hops != 0:  # never trust, verify: a bus that would leave the host is not used
            bus.shutdown()
            raise RuntimeError(f"{where}: socket multicast hop limit reads {hops}, not 0; bus closed")
        if receive_buffer_bytes:
            with _socket_of(bus) as sock:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(receive_buffer_bytes))
    elif config.interface == "virtual":
        bus = can.Bus(interface="virtual", channel=config.channel, receive_own_messages=False,
                      can_filters=can_filters, **options)
    elif config.interface == "socketcan":
        if not (SYS_CLASS_NET / config.channel).exists():
            raise InputError(
                f"{where}: no network interface {config.channel!r} (create vcan0 with scripts/vcan.sh, "
                "or choose another bus with --bus)"
            )
        try:
            bus = can.Bus(interface="socketcan", channel=config.channel, receive_own_messages=False,
                          can_filters=can_filters, **options)
        except (can.CanError, OSError) as err:
            raise InputError(f"{where}: cannot open ({err})") from None
    else:
        try:
            bus = can.Bus(interface=config.interface, channel=config.channel, bitrate=config.bitrate,
                          can_filters=can_filters, **options)
        except (can.CanError, OSError, ImportError) as err:
            raise InputError(f"{where}: cannot open ({err})") from None
    _OPENED.add(bus)
    return bus


def receive_buffer_bytes(bus: Any) -> int:
    """SO_RCVBUF of a socket-based bus as the kernel reports it (Linux doubles the requested size)."""
    with _socket_of(bus) as sock:
        return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


def log_channel_name(config: BusConfig) -> str:
    """The channel column of candump-style lines: the interface name on SocketCAN, ``udpmc0`` on udp_multicast
    (an IPv6 group is no interface name for canplayer), the channel name on virtual buses. ``canloop dump`` and
    ``canloop replay --candump`` both name the channel this way (the replay from the recording's bus metadata)."""
    return channel_name_of(config.interface, config.channel)


def channel_name_of(interface: str, channel: Any) -> str:
    """:func:`log_channel_name` from an interface and channel (e.g. a recording's ``bus`` metadata)."""
    if interface == "udp_multicast":
        return "udpmc0"
    name = "".join(ch if ch.isalnum() or ch in "_-." else "_" for ch in str(channel or ""))
    return name or str(interface)


CAN_ERR_FLAG = 0x20000000
CAN_ERR_BUSERROR = 0x00000080
CANFD_BRS = 0x01
CANFD_ESI = 0x02


def format_candump_line(msg: Any, channel: str) -> str:
    """One ``candump -L`` line (without newline): ``(1700000000.123456) vcan0 123#DEADBEEF``.

    The same fields and formatting as python-can's CanutilsLogWriter (timestamp with 6 decimals, 3 hex digits
    for 11-bit ids, 8 for 29-bit, ``R`` for remote frames, ``##F`` for CAN FD, error frames as
    CAN_ERR_FLAG|CAN_ERR_BUSERROR), but without its trailing `` R``/`` T`` direction flag, as candump -L prints.
    """
    ts = msg.timestamp or 0.0
    if msg.is_error_frame:
        return f"({ts:f}) {channel} {CAN_ERR_FLAG | CAN_ERR_BUSERROR:08X}#"
    head = f"({ts:f}) {channel} {msg.arbitration_id:08X}#" if msg.is_extended_id else \
        f"({ts:f}) {channel} {msg.arbitration_id:03X}#"
    if msg.is_remote_frame:
        return head + "R"
    if msg.is_fd:
        flags = (CANFD_BRS if msg.bitrate_switch else 0) | (CANFD_ESI if msg.error_state_indicator else 0)
        return f"{head}#{flags:X}{bytes(msg.data).hex().upper()}"
    return head + bytes(msg.data).hex().upper()
