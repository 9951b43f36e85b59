"""Issue 9: a node drops a frame that is not its own from the datagram's bytes, before python-can unpacks it, by
the same rule python-can applies after unpacking (``BusABC._matches_filters``)."""

from __future__ import annotations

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
    tx = open_bus(cfg)
    try:
        for _ in range(50):
            tx.send(can.Message(arbitration_id=0x001, data=bytes(8), is_extended_id=False))
        control = codec.encode_payload(Control(7, 0.5))
        tx.send(control)
        got = rx.recv(5.0)
        assert got is not None and got.arbitration_id == control.arbitration_id
        assert rx.filtered_before_unpacking == 50
    finally:
        rx.shutdown()
        tx.shutdown()
