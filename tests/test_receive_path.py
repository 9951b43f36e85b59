"""Issue 9: a node drops a frame that is not its own from the datagram's bytes, before python-can unpacks it, by
the same rule python-can applies after unpacking (``BusABC._matches_filters``)."""

from __future__ import annotations

import random
import socket

import can
from can.interfaces.udp_multicast.utils import pack_message
from hypothesis import given, settings
from hypothesis import strategies as st

from canloop.busconf.busio import frame_identity, open_bus, passes_filters
from canloop.busconf.codec import FrameCodec
from canloop.busconf.config import load_bus_config
from canloop.busconf.messages import Control
from canloop.faults.processes import _free_port

_filter = st.fixed_dictionaries({"can_id": st.integers(0, 0x1FFFFFFF), "can_mask": st.integers(0, 0x1FFFFFFF)},
                                optional={"extended": st.booleans()})


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0x1FFFFFFF), st.booleans(), st.floats(0, 1e9), st.binary(max_size=8),
       st.lists(_filter, min_size=1, max_size=4))
def test_the_bytes_say_what_python_can_would_filter(frame_id, extended, timestamp, data, filters):
    if not extended:
        frame_id &= 0x7FF
    msg = can.Message(arbitration_id=frame_id, is_extended_id=extended, timestamp=timestamp, data=data)
    datagram = pack_message(msg)
    assert frame_identity(datagram) == (frame_id, extended)
    bus = can.Bus(interface="virtual", channel="receive-path-oracle", can_filters=filters)  # python-can's rule
    try:
        assert passes_filters(datagram, filters) == bus._matches_filters(msg)
    finally:
        bus.shutdown()


def test_a_datagram_laid_out_otherwise_is_left_to_python_can():
    assert frame_identity(b"") is None and frame_identity(b"\x80" * 64) is None
    assert passes_filters(b"not msgpack at all", [{"can_id": 1, "can_mask": 0x7FF}])


def test_a_node_drops_a_flood_before_unpacking_and_still_gets_its_own_frames():
    codec = FrameCodec()
    cfg = load_bus_config(f"udp_multicast:ff15::6361:6e6c:b:3,port={_free_port()}")
    rx = open_bus(cfg, can_filters=codec.receive_filters("Actuator"), error_frames=False)
    _flood_then_control(rx, open_bus(cfg), codec)
    # the kernel filter (issue 26) dropped the flood: the node's Python never saw it
    assert rx.kernel_filter is not None and rx.filtered_before_unpacking == 0


def _flood_then_control(rx, tx, codec) -> None:
    """50 frames the actuator does not consume, then a Control frame: rx gets the Control frame; both closed."""
    try:
        for _ in range(50):
            tx.send(can.Message(arbitration_id=0x001, data=bytes(8), is_extended_id=False))
        control = codec.encode_payload(Control(7, 0.5))
        tx.send(control)
        got = rx.recv(5.0)
        assert got is not None and got.arbitration_id == control.arbitration_id
    finally:
        rx.shutdown()
        tx.shutdown()


def test_without_the_kernel_filter_python_drops_the_flood_before_unpacking():
    codec = FrameCodec()
    cfg = load_bus_config(f"udp_multicast:ff15::6361:6e6c:b:3,port={_free_port()}")
    rx = open_bus(cfg, can_filters=codec.receive_filters("Actuator"), error_frames=False)
    rx._multicast._socket.setsockopt(socket.SOL_SOCKET, 27, 0)  # SO_DETACH_FILTER
    rx.kernel_filter = None
    _flood_then_control(rx, open_bus(cfg), codec)
    assert rx.filtered_before_unpacking == 50


def test_the_kernel_filter_keeps_what_python_can_keeps():
    """Frames of every identifier width msgpack gives (fixint, uint8, uint16, uint32), both formats, through
    real sockets with the kernel filter of random can_filters: received exactly when python-can's rule passes
    them (a virtual bus with the same filters is the oracle), none dropped by Python after the kernel."""
    rng = random.Random(26)
    ids = [0, 1, 0x7F, 0x80, 0xFF, 0x100, 0x110, 0x7FF, 0x800, 0xFFFF, 0x10000, 0x1FFFFFFF]
    ids += [rng.randrange(0x800) for _ in range(40)] + [rng.randrange(0x20000000) for _ in range(20)]
    frames = [(i, ext) for i in ids for ext in (False, True) if ext or i <= 0x7FF]
    filter_sets = [FrameCodec().receive_filters("Controller"),
                   [{"can_id": 0x100, "can_mask": 0x700}, {"can_id": 0x1234, "can_mask": 0xFFFF, "extended": True}],
                   [{"can_id": rng.randrange(0x800), "can_mask": rng.randrange(0x800), "extended": False}
                    for _ in range(3)]]
    for filters in filter_sets:
        cfg = load_bus_config(f"udp_multicast:ff15::6361:6e6c:b:4,port={_free_port()}")
        rx = open_bus(cfg, can_filters=filters, error_frames=False)
        tx = open_bus(cfg)
        oracle = can.Bus(interface="virtual", channel="kernel-filter-oracle", can_filters=filters)
        try:
            assert rx.kernel_filter is not None
            sent = [can.Message(arbitration_id=i, is_extended_id=ext, data=bytes([n % 256]) * 8)
                    for n, (i, ext) in enumerate(frames)]
            for msg in sent:
                tx.send(msg)
            got = []
            while (msg := rx.recv(0.5)) is not None:
                got.append((msg.arbitration_id, msg.is_extended_id, bytes(msg.data)))
            want = [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent if oracle._matches_filters(m)]
            assert got == want and want
            assert rx.filtered_before_unpacking == 0
        finally:
            oracle.shutdown()
            rx.shutdown()
            tx.shutdown()



def test_a_bus_without_python_cans_socket_is_left_to_python_can():
    """Another python-can that keeps its socket elsewhere: the kernel filter is not attached, nothing raises."""
    from types import SimpleNamespace

    from canloop.busconf.busio import attach_kernel_filter

    filters = [{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}]
    for bus in (SimpleNamespace(), SimpleNamespace(_multicast=SimpleNamespace())):
        assert attach_kernel_filter(bus, filters) is False
        assert not hasattr(bus, "kernel_filter")
