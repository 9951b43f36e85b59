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
* The receive socket buffer is enlarged (default 4 MiB; SO_RCVBUFFORCE where permitted, else SO_RCVBUF, which
  net.core.rmem_max caps) so that a briefly busy reader does not lose frames: python-can's default buffer holds
  about 166 frames on udp_multicast (4 MiB about 6500); a stock kernel's rmem_max (212 992 B) keeps 278 CAN frames on
  SocketCAN and 555 with SO_RCVBUF, 4 MiB forced more than 6000 (measured on vcan0 in the test guest).
  Overflowing frames are dropped by the kernel without a word, on both buses.
* Receive timestamps on udp_multicast are the receiver's kernel wall clock (SO_TIMESTAMPNS), like SocketCAN.
* ``socketcan``: opened on the configured interface; a missing interface is an InputError naming it and
  pointing to scripts/vcan.sh.
* ``virtual``: python-can's in-process bus (tests, in-process runs), never receiving its own frames.

What SocketCAN does differently from the fallback bus, and how :func:`open_bus` makes them agree (each found on
vcan0 in the test guest of scripts/vcan-vm.sh, tests/test_socketcan.py):

* **Own frames**: SocketCAN loops every frame back to the host's other sockets (CAN_RAW_LOOPBACK, how the nodes
  of one host hear each other) but not to the sending socket (``receive_own_messages`` False); udp_multicast
  hands every socket its own datagrams back, which :class:`HostLocalUdpMulticastBus` drops. Same result.
* **Direction**: python-can's SocketCAN marks every frame created on this host (all of vcan0's) ``is_rx`` False
  (MSG_DONTROUTE); canloop's buses mark what they receive ``is_rx`` True on both.
* **Receive filters**: ``can_filters`` are applied by the kernel on SocketCAN (a filtered-out frame never wakes
  the reader), and on udp_multicast by a classic BPF socket filter (:func:`kernel_filter_program`, read from the
  datagram's bytes as :func:`frame_identity` reads them) and by python-can after each datagram; the same filters
  pass the same frames. The kernel filter matters to the loop (issue 26): without it, the actuator (SCHED_FIFO 80)
  was woken by every Measurement frame and ran its receive path before the controller got the frame.
  The loop's nodes open the bus with :meth:`canloop.busconf.codec.FrameCodec.receive_filters` (the frames the DBC
  names them a receiver of); the recorder and ``canloop dump`` take everything.
* **Error frames**: python-can's SocketCAN subscribes every socket to all error classes (CAN_RAW_ERR_FILTER); on
  a real interface that is bus errors and controller state changes. ``error_frames=False`` (the nodes, which
  can do nothing with them) turns that off in the kernel, and drops them on udp_multicast; the recorder and
  ``canloop dump`` keep them (``candump`` shows them only with ``-e``).
* **CAN FD**: vcan0 carries FD frames (MTU 72); a classic SocketCAN socket never receives them, udp_multicast
  delivers them to everyone. canloop's control network is classic CAN: its buses are classic on both (FD frames
  dropped and counted on udp_multicast, kept from the socket by the kernel on SocketCAN; ``candump`` sees them).
* **Send buffer**: a real interface's transmit queue (txqueuelen 10 on can0 by default) can be full: python-can
  raises CanOperationError (ENOBUFS); vcan delivers at once and never fills (6000 frames in a burst, measured).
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
_SOCKETCAN_BUS_CLASS: list[type] = []
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # Linux; needs CAP_NET_ADMIN, exceeds net.core.rmem_max


def _udp_bus_class() -> type:
    """:class:`HostLocalUdpMulticastBus`, defined on first use (it subclasses python-can's UdpMulticastBus)."""
    if _UDP_BUS_CLASS:
        return _UDP_BUS_CLASS[0]
    import copy

    from can.interfaces.udp_multicast import UdpMulticastBus

    class HostLocalUdpMulticastBus(UdpMulticastBus):
        """python-can's udp_multicast, hop limit 0, without its own frames coming back."""

        def __init__(self, channel: str, port: int, hop_limit: int = 0, error_frames: bool = True,
                     **kwargs: Any) -> None:
            if hop_limit != 0:
                raise ValueError(f"hop_limit must be 0 (got {hop_limit}): the fallback bus stays on this host")
            super().__init__(channel=channel, port=port, hop_limit=0, **kwargs)
            self._own_tag = f"canloop/{os.getpid()}/{uuid.uuid4().hex[:12]}"
            self._channel_name = channel
            self._error_frames = bool(error_frames)
            self.own_frames_dropped = 0
            self.foreign_datagrams_dropped = 0
            self.filtered_before_unpacking = 0  # this host's datagrams not passing the bus's filters
            self.error_frames_dropped = 0
            self.fd_frames_dropped = 0
            self.kernel_filter: list[tuple[int, int, int, int]] | None = None  # attach_kernel_filter's program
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
            if msg.is_fd:  # a classic CAN socket on SocketCAN never receives FD frames
                self.fd_frames_dropped += 1
                return None, False
            if msg.is_error_frame and not self._error_frames:  # as CAN_RAW_ERR_FILTER 0 on SocketCAN
                self.error_frames_dropped += 1
                return None, False
            msg.channel = self._channel_name
            msg.is_rx = True
            return msg, filtered

    _UDP_BUS_CLASS.append(HostLocalUdpMulticastBus)
    return HostLocalUdpMulticastBus


def _socketcan_bus_class() -> type:
    """:class:`CanloopSocketcanBus`, defined on first use (it subclasses python-can's SocketcanBus)."""
    if _SOCKETCAN_BUS_CLASS:
        return _SOCKETCAN_BUS_CLASS[0]
    from can.interfaces.socketcan import SocketcanBus

    class CanloopSocketcanBus(SocketcanBus):
        """python-can's SocketCAN, marking what it receives as received (python-can marks every frame created on
        this host, all of vcan0's, ``is_rx`` False)."""

        def _recv_internal(self, timeout):  # type: ignore[override]
            msg, filtered = super()._recv_internal(timeout)
            if msg is not None:
                msg.is_rx = True
            return msg, filtered

    _SOCKETCAN_BUS_CLASS.append(CanloopSocketcanBus)
    return CanloopSocketcanBus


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

    state = {"local": _local_addresses(), "refreshed": time.monotonic(), "seen_local": set()}
    recv = mc.recv
    bus_ref = weakref.ref(bus)  # no reference cycle bus -> socket wrapper -> bus

    def recv_from_this_host(timeout=None):
        result = recv(timeout)
        if not result:
            return result
        sender = result[1][0] if isinstance(result[1], tuple) else str(result[1])
        # a sender already found local (the address parse costs more than the rest of the receive path)
        if sender in state["seen_local"] or is_local_sender(sender, state["local"]):
            state["seen_local"].add(sender)
            owner = bus_ref()
            # with the kernel filter attached the bytes were judged already (attach_kernel_filter)
            if (owner is not None and owner.filters and getattr(owner, "kernel_filter", None) is None
                    and not passes_filters(result[0], owner.filters)):
                owner.filtered_before_unpacking += 1
                return None  # not this node's: dropped before python-can unpacks it (BusABC.recv waits on)
            return result
        if time.monotonic() - state["refreshed"] > 1.0:  # the host's addresses may have changed (DHCP, SLAAC)
            state["local"], state["refreshed"] = _local_addresses(), time.monotonic()
            state["seen_local"] = set()  # an address that was this host's may not be any more
            if is_local_sender(sender, state["local"]):
                return result
        owner = bus_ref()
        if owner is not None:
            owner.foreign_datagrams_dropped += 1
        return None  # BusABC.recv keeps waiting for the rest of its timeout

    mc.recv = recv_from_this_host


# python-can's udp_multicast datagram (can.interfaces.udp_multicast.utils.pack_message, msgpack): a map whose first
# entries are "timestamp" (a float64) and "arbitration_id", then "is_extended_id"; the byte offsets of this layout
_ID_KEY = b"\xae" + b"arbitration_id"
_EXT_KEY = b"\xae" + b"is_extended_id"
_ID_AT = 1 + 10 + 9  # fixmap header, "timestamp" key, float64 value


def frame_identity(datagram: bytes) -> tuple[int, bool] | None:
    """(arbitration id, extended) of a udp_multicast datagram, read from its bytes without unpacking it, or None
    when the datagram is not laid out as python-can packs it (then the caller unpacks it as usual)."""
    if len(datagram) < _ID_AT + 15 + 1 + 15 + 1 or datagram[_ID_AT:_ID_AT + 15] != _ID_KEY:
        return None
    at = _ID_AT + 15
    tag = datagram[at]
    if tag < 0x80:  # positive fixint
        frame_id, at = tag, at + 1
    elif tag in (0xCC, 0xCD, 0xCE):  # uint8, uint16, uint32
        width = {0xCC: 1, 0xCD: 2, 0xCE: 4}[tag]
        frame_id, at = int.from_bytes(datagram[at + 1:at + 1 + width], "big"), at + 1 + width
    else:
        return None
    if datagram[at:at + 15] != _EXT_KEY or len(datagram) <= at + 15 or datagram[at + 15] not in (0xC2, 0xC3):
        return None
    return frame_id, datagram[at + 15] == 0xC3


#: classic BPF (linux/filter.h): the instruction classes and modes the kernel filter uses
_BPF_LD, _BPF_LDX, _BPF_ST, _BPF_ALU, _BPF_JMP, _BPF_RET = 0x00, 0x01, 0x02, 0x04, 0x05, 0x06
_BPF_W, _BPF_H, _BPF_B, _BPF_IMM, _BPF_ABS, _BPF_MEM, _BPF_K = 0x00, 0x08, 0x10, 0x00, 0x20, 0x60, 0x00
_BPF_AND, _BPF_XOR, _BPF_JA, _BPF_JEQ, _BPF_JGE = 0x50, 0xA0, 0x00, 0x10, 0x30
_UDP_HEADER = 8  # a UDP socket's filter sees the datagram from its UDP header on
_KEEP, _DROP = 0xFFFFFFFF, 0
SO_ATTACH_FILTER = getattr(socket, "SO_ATTACH_FILTER", 26)


def kernel_filter_program(filters: list[dict[str, Any]]) -> list[tuple[int, int, int, int]]:
    """A classic BPF program (``(code, jt, jf, k)`` instructions) that keeps a udp_multicast datagram when its
    frame passes python-can ``can_filters`` (:func:`passes_filters`'s rule, on :func:`frame_identity`'s layout:
    the identifier's msgpack tag after the "arbitration_id" key, then the "is_extended_id" key and its boolean)
    and drops it otherwise. A datagram it cannot read that way is kept (python-can then unpacks and filters it),
    so a layout it does not know costs only the wake-up it would have saved."""
    prog: list[tuple[int, int, int, int]] = []

    def ins(code: int, k: int = 0, jt: int = 0, jf: int = 0) -> None:
        prog.append((code, jt, jf, k))

    def keep_unless_byte(at: int, value: int) -> None:  # A = datagram[at]; keep the datagram when it is not value
        ins(_BPF_LD | _BPF_B | _BPF_ABS, _UDP_HEADER + at)
        ins(_BPF_JMP | _BPF_JEQ | _BPF_K, value, 1, 0)
        ins(_BPF_RET | _BPF_K, _KEEP)

    keep_unless_byte(_ID_AT, _ID_KEY[0])
    for i in range(1, len(_ID_KEY), 4):  # the key's text, a word (or what is left of it) at a time
        chunk = _ID_KEY[i:i + 4]
        ins({4: _BPF_W, 2: _BPF_H, 1: _BPF_B}.get(len(chunk), _BPF_H) | _BPF_LD | _BPF_ABS, _UDP_HEADER + _ID_AT + i)
        if len(chunk) == 3:  # a half word, then the last byte
            ins(_BPF_JMP | _BPF_JEQ | _BPF_K, int.from_bytes(chunk[:2], "big"), 1, 0)
            ins(_BPF_RET | _BPF_K, _KEEP)
            keep_unless_byte(_ID_AT + i + 2, chunk[2])
            continue
        ins(_BPF_JMP | _BPF_JEQ | _BPF_K, int.from_bytes(chunk, "big"), 1, 0)
        ins(_BPF_RET | _BPF_K, _KEEP)
    tag_at = _ID_AT + len(_ID_KEY)
    # one branch per identifier width (positive fixint, uint8, uint16, uint32), each complete to its return, so
    # that every jump is short
    widths = ((None, 0), (0xCC, 1), (0xCD, 2), (0xCE, 4))
    branches = []
    for tag, width in widths:
        prog_saved, prog[:] = list(prog), []
        if tag is None:
            ins(_BPF_LD | _BPF_B | _BPF_ABS, _UDP_HEADER + tag_at)  # the fixint is the identifier
        else:
            ins({1: _BPF_B, 2: _BPF_H, 4: _BPF_W}[width] | _BPF_LD | _BPF_ABS, _UDP_HEADER + tag_at + 1)
        ins(_BPF_ST, 0)  # M[0] = identifier
        ext_at = tag_at + 1 + width
        keep_unless_byte(ext_at, _EXT_KEY[0])
        ins(_BPF_LD | _BPF_B | _BPF_ABS, _UDP_HEADER + ext_at + len(_EXT_KEY))
        ins(_BPF_JMP | _BPF_JEQ | _BPF_K, 0xC3, 4, 0)  # true: to A = 1
        ins(_BPF_JMP | _BPF_JEQ | _BPF_K, 0xC2, 1, 0)  # false: to A = 0
        ins(_BPF_RET | _BPF_K, _KEEP)  # neither: not python-can's layout
        ins(_BPF_LD | _BPF_IMM, 0)  # A = 0
        ins(_BPF_JMP | _BPF_JA, 1)  # over A = 1
        ins(_BPF_LD | _BPF_IMM, 1)  # A = 1
        ins(_BPF_ST, 1)  # M[1] = extended
        for f in filters:
            if "extended" in f:
                ins(_BPF_LD | _BPF_MEM, 1)
                ins(_BPF_JMP | _BPF_JEQ | _BPF_K, int(bool(f["extended"])), 0, 5)  # other format: next filter
            ins(_BPF_LD | _BPF_MEM, 0)
            ins(_BPF_ALU | _BPF_XOR | _BPF_K, int(f["can_id"]) & 0xFFFFFFFF)
            ins(_BPF_ALU | _BPF_AND | _BPF_K, int(f["can_mask"]) & 0xFFFFFFFF)
            ins(_BPF_JMP | _BPF_JEQ | _BPF_K, 0, 0, 1)
            ins(_BPF_RET | _BPF_K, _KEEP)
        ins(_BPF_RET | _BPF_K, _DROP)  # no filter passes it
        body, prog[:] = list(prog), prog_saved
        branches.append((tag, body))
    # dispatch on the tag: A = tag; fixint (< 0x80) first, then the three uint tags, else keep
    fix_body = branches[0][1]
    ins(_BPF_LD | _BPF_B | _BPF_ABS, _UDP_HEADER + tag_at)
    ins(_BPF_JMP | _BPF_JGE | _BPF_K, 0x80, len(fix_body), 0)
    prog.extend(fix_body)
    for n, (tag, body) in enumerate(branches[1:]):
        ins(_BPF_JMP | _BPF_JEQ | _BPF_K, tag, 0, len(body))
        prog.extend(body)
    ins(_BPF_RET | _BPF_K, _KEEP)
    for code, jt, jf, _k in prog:
        if jt > 255 or jf > 255:
            raise ValueError("kernel filter program: a jump too long (too many filters)")
    return prog


def attach_kernel_filter(bus: Any, filters: list[dict[str, Any]]) -> bool:
    """Attach :func:`kernel_filter_program` to a udp_multicast bus's socket (SO_ATTACH_FILTER); False when the
    kernel refuses it, or the bus has no socket where python-can keeps it (python-can's own filtering then does
    the work alone)."""
    import ctypes
    import struct

    prog = kernel_filter_program(filters)
    code = b"".join(struct.pack("HBBI", c, jt, jf, k) for c, jt, jf, k in prog)
    buffer = ctypes.create_string_buffer(code, len(code))
    fprog = struct.pack("HL", len(prog), ctypes.addressof(buffer))
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)  # python-can's own; absent in another version
    if sock is None:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)
    except OSError:
        return False
    bus.kernel_filter = prog
    return True


def passes_filters(datagram: bytes, filters: list[dict[str, Any]]) -> bool:
    """Whether a datagram's frame passes python-can ``can_filters`` (the rule of ``BusABC._matches_filters``),
    judged from its bytes; True when they cannot be read (python-can then unpacks and filters it)."""
    identity = frame_identity(bytes(datagram[:_ID_AT + 40]))
    if identity is None:
        return True
    frame_id, extended = identity
    for f in filters:
        if "extended" in f and f["extended"] != extended:
            continue
        if (frame_id ^ f["can_id"]) & f["can_mask"] == 0:
            return True
    return False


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


def _enlarge_receive_buffer(bus: Any, size: int) -> None:
    """SO_RCVBUFFORCE where permitted (root, CAP_NET_ADMIN), else SO_RCVBUF (capped by net.core.rmem_max)."""
    with _socket_of(bus) as sock:
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, int(size))
        except OSError:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(size))


def open_bus(
    config: BusConfig | None = None,
    *,
    can_filters: list[dict[str, Any]] | None = None,
    receive_buffer_bytes: int = DEFAULT_RECEIVE_BUFFER_BYTES,
    error_frames: bool = True,
    **overrides: Any,
):
    """Open the configured bus (``config`` default: :func:`load_bus_config`) as a ``can.BusABC``.

    ``can_filters`` (python-can's): only matching frames are received (in the kernel on SocketCAN).
    ``error_frames`` False: no error frames are received (the nodes; see the module docstring). The bus is
    classic CAN on every interface (no FD frames are received).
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
            bus = bus_class(channel=config.channel, hop_limit=0, can_filters=can_filters, error_frames=error_frames,
                            **options)
        except can.CanError as err:
            raise InputError(f"{where}: cannot open ({err}; cause: {err.__cause__})") from None
        hops = multicast_hops(bus)
        if hops != 0:  # never trust, verify: a bus that would leave the host is not used
            bus.shutdown()
            raise RuntimeError(f"{where}: socket multicast hop limit reads {hops}, not 0; bus closed")
        if receive_buffer_bytes:
            _enlarge_receive_buffer(bus, receive_buffer_bytes)
        if can_filters:  # in the kernel too, as on SocketCAN (module docstring)
            attach_kernel_filter(bus, can_filters)
    elif config.interface == "virtual":
        bus = can.Bus(interface="virtual", channel=config.channel, receive_own_messages=False,
                      can_filters=can_filters, **options)
    elif config.interface == "socketcan":
        if not (SYS_CLASS_NET / config.channel).exists():
            raise InputError(
                f"{where}: no network interface {config.channel!r} (create vcan0 with scripts/vcan.sh, "
                "or choose another bus with --bus)"
            )
        if options.pop("fd", False):
            raise InputError(f"{where}: fd refused; canloop's control network is classic CAN")
        try:
            bus = _socketcan_bus_class()(channel=config.channel, receive_own_messages=False, fd=False,
                                         ignore_rx_error_frames=not error_frames, can_filters=can_filters, **options)
        except (can.CanError, OSError) as err:
            raise InputError(f"{where}: cannot open ({err})") from None
        if receive_buffer_bytes:
            _enlarge_receive_buffer(bus, receive_buffer_bytes)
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


#: the frames that say a canloop loop is running on a bus (sent every sampling period by the sensor and the
#: controller, every second of experiment time by each node's heartbeat)
LOOP_MESSAGES = ("Measurement", "Control", "SensorHeartbeat", "ControllerHeartbeat", "ActuatorHeartbeat")
#: how long ``canloop run`` listens before it starts (it stops at the first frame): a run at a third of real time
#: or faster sends a Measurement frame at least every second (h / speed); a slower one may go unheard (its run
#: directory, when under the same runs folder, is still found)
BUSY_LISTEN_S = 1.0


def loop_frames_heard(config: BusConfig, window_s: float = BUSY_LISTEN_S,
                      messages: tuple[str, ...] = LOOP_MESSAGES) -> dict[str, int]:
    """Listen on the bus up to ``window_s`` seconds for another loop's frames: {message name: frames heard},
    returned at the first one (empty when the bus is quiet). Only valid frames of ``messages`` count (the E2E
    check passes), so background traffic and intruder junk do not make a bus busy."""
    from canloop.busconf.codec import FrameCodec, FrameRejected

    codec = FrameCodec()
    filters = []
    for name in messages:
        spec = codec.spec(name)
        filters.append({"can_id": spec.frame_id, "can_mask": 0x1FFFFFFF if spec.is_extended else 0x7FF,
                        "extended": spec.is_extended})
    heard: dict[str, int] = {}
    bus = open_bus(config, can_filters=filters, error_frames=False, receive_buffer_bytes=0)
    try:
        deadline = time.monotonic() + window_s
        while not heard and (left := deadline - time.monotonic()) > 0:
            msg = bus.recv(left)
            if msg is None:
                continue
            try:
                name = codec.decode(msg).name
            except FrameRejected:
                continue
            heard[name] = heard.get(name, 0) + 1
    finally:
        bus.shutdown()
    return heard
