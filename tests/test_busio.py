"""open_bus: host confinement (hop limit 0, read from the socket), own-frame filtering, loopback exchange, the
candump -L line format against python-can's own writer/reader, and `canloop dump | cantools decode`."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from harness import start_canloop

from canloop.busconf.codec import DBC_PATH, FrameCodec
from canloop.busconf.config import BusConfig, load_bus_config
from canloop.busconf.busio import _socket_of, format_candump_line, open_bus, opened_buses
from canloop.errors import InputError
from canloop.busconf.messages import Control, Measurement

ROOT = Path(__file__).resolve().parents[1]
# a port of our own, so that other agents' or the nodes' traffic on 43113 never reaches these tests
PORT = 41000 + os.getpid() % 9000


def _udp(group: str | None = None, port: int = PORT) -> BusConfig:
    spec = "udp_multicast" + (f":{group}" if group else "") + f",port={port}"
    return load_bus_config(spec, environ={})


def _hops_from_socket(bus) -> int:
    """Read the multicast hop limit straight from the bus's kernel socket (a dup of its file descriptor)."""
    with socket.socket(fileno=os.dup(bus.fileno())) as sock:
        if sock.family == socket.AF_INET6:
            return sock.getsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS)
        return sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL)


def test_python_cans_own_default_would_leave_the_host():
    """Why the rule exists: python-can's udp_multicast defaults to hop limit 1 (the LAN)."""
    from can.interfaces.udp_multicast import UdpMulticastBus

    raw = UdpMulticastBus(port=PORT + 1)
    try:
        assert _hops_from_socket(raw) == 1
    finally:
        raw.shutdown()


@pytest.mark.parametrize("group", [None, "239.74.163.2"])  # python-can's IPv6 default group, and IPv4
def test_every_bus_opened_has_hop_limit_zero(group):
    buses = [open_bus(_udp(group)) for _ in range(3)]
    try:
        assert all(_hops_from_socket(b) == 0 for b in buses)
        assert all(_hops_from_socket(b) == 0 for b in opened_buses() if b.__class__.__name__.endswith("MulticastBus"))
    finally:
        for b in buses:
            b.shutdown()


def test_open_bus_refuses_nonzero_hop_limit():
    cfg = _udp()
    with pytest.raises(InputError, match="hop_limit"):
        open_bus(cfg, hop_limit=1)
    forged = BusConfig("udp_multicast", cfg.channel, {"port": PORT, "hop_limit": 2}, 500_000, {})
    with pytest.raises(InputError, match="hop_limit"):
        open_bus(forged)
    with pytest.raises(ValueError, match="receive_own_messages"):
        open_bus(cfg, receive_own_messages=True)


def test_two_udp_buses_exchange_and_never_see_their_own_frames():
    a, b = open_bus(_udp()), open_bus(_udp())
    try:
        codec = FrameCodec()
        sent = codec.encode_payload(Measurement(k=1, y=0.5))
        a.send(sent)
        got = b.recv(2.0)
        assert got is not None and got.arbitration_id == sent.arbitration_id and bytes(got.data) == bytes(sent.data)
        assert got.channel == _udp().channel and got.is_rx
        assert a.recv(0.2) is None  # python-can would hand a its own frame back; we drop it
        assert a.own_frames_dropped == 1
        b.send(codec.encode_payload(Control(k=1, u=2.0)))
        back = a.recv(2.0)
        assert back is not None and back.arbitration_id == 0x100
        assert b.recv(0.2) is None
    finally:
        a.shutdown()
        b.shutdown()


def test_udp_frames_from_another_process():
    bus = open_bus(_udp())
    try:
        code = (
            "from canloop.busconf.config import load_bus_config; from canloop.busconf.busio import open_bus;"
            "from canloop.busconf.codec import FrameCodec; from canloop.busconf.messages import Measurement;"
            f"b = open_bus(load_bus_config('udp_multicast,port={PORT}', environ={{}})); c = FrameCodec();"
            "[b.send(c.encode_payload(Measurement(k=k, y=k / 4))) for k in range(3)]; b.shutdown()"
        )
        subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
        codec = FrameCodec()
        got = [codec.to_payload(codec.decode(bus.recv(2.0))) for _ in range(3)]
        assert got == [Measurement(k=k, y=k / 4) for k in range(3)]
    finally:
        bus.shutdown()


def test_virtual_bus_in_process():
    cfg = load_bus_config(f"virtual:test{os.getpid()}", environ={})
    a, b = open_bus(cfg), open_bus(cfg)
    try:
        a.send(can.Message(arbitration_id=0x110, is_extended_id=False, data=b"\x01"))
        assert b.recv(1.0).data == b"\x01"
        assert a.recv(0.05) is None
    finally:
        a.shutdown()
        b.shutdown()


def test_no_other_module_opens_a_bus():
    """open_bus is the only place: no can.Bus(...) / interface class constructor anywhere else in the project."""
    pattern = re.compile(r"can\.(interface\.)?Bus\(|UdpMulticastBus\(|SocketcanBus\(|VirtualBus\(")
    offenders = []
    folders = ("canloop", "plant", "busconf", "recording", "nodes", "sim", "realtime", "analysis", "faults", "cli",
               "scripts", "benchmarks")
    for folder in folders:
        for path in (ROOT / folder).rglob("*.py"):
            if path.name == "busio.py" and path.parent.name == "busconf":
                continue
            if pattern.search(path.read_text(errors="replace")):
                offenders.append(str(path.relative_to(ROOT)))
    assert offenders == []


def test_socketcan_missing_interface_is_input_error():
    cfg = load_bus_config("socketcan:vcan97", environ={})
    with pytest.raises(InputError, match="no network interface 'vcan97'.*scripts/vcan.sh"):
        open_bus(cfg)


@pytest.mark.socketcan
@pytest.mark.skipif(not Path("/sys/class/net/vcan0").exists(), reason="no vcan0 here (create it with scripts/vcan.sh)")
def test_socketcan_vcan0_exchange():
    cfg = load_bus_config("socketcan:vcan0", environ={})
    a, b = open_bus(cfg), open_bus(cfg)
    try:
        sent = FrameCodec().encode_payload(Control(k=3, u=1.0))
        a.send(sent)
        got = b.recv(1.0)
        assert got is not None and bytes(got.data) == bytes(sent.data)
        assert a.recv(0.05) is None
    finally:
        a.shutdown()
        b.shutdown()


# ---------------------------------------------------- SocketCAN and the fallback bus behave alike (issue 14)
VCAN0 = Path("/sys/class/net/vcan0")
BUS_KINDS = [
    pytest.param("udp_multicast", id="udp_multicast"),
    pytest.param("socketcan", id="socketcan", marks=[
        pytest.mark.socketcan,
        pytest.mark.skipif(not VCAN0.exists(), reason="no vcan0 here (scripts/vcan.sh, or scripts/vcan-vm.sh)")]),
]


def _config(kind: str) -> BusConfig:
    return _udp(port=PORT + 7) if kind == "udp_multicast" else load_bus_config("socketcan:vcan0", environ={})


def _drain(bus, wait_s: float = 0.3) -> list:
    out = []
    while (msg := bus.recv(wait_s)) is not None:
        out.append(msg)
        wait_s = 0.05
    return out


@pytest.mark.parametrize("kind", BUS_KINDS)
def test_own_frames_filters_error_and_fd_frames_alike_on_both_buses(kind):
    """What a node's bus receives is the same on SocketCAN (kernel filters, CAN_RAW_ERR_FILTER, classic socket)
    and on udp_multicast (canloop's drops): only the frames the DBC names the node a receiver of, no error frames,
    no CAN FD frames, never its own; a monitor's bus (the recorder's) gets everything classic, error frames too."""
    codec = FrameCodec()
    cfg = _config(kind)
    sender = open_bus(cfg)
    actuator = open_bus(cfg, can_filters=codec.receive_filters("Actuator"), error_frames=False)
    monitor = open_bus(cfg)
    try:
        _drain(actuator, 0.05), _drain(monitor, 0.05)
        frames = [
            codec.encode_payload(Measurement(k=1, y=0.5)),
            codec.encode_payload(Control(k=1, u=2.0)),
            codec.encode("Interference", {"seq": 1, "fill": 0}),
            can.Message(arbitration_id=0x100, is_extended_id=True, data=bytes(8)),  # 29-bit, same number as Control
            can.Message(arbitration_id=0x80, is_extended_id=False, is_error_frame=True, data=bytes(8), dlc=8),
        ]
        for msg in frames:
            sender.send(msg)
        fd = can.Bus(interface="socketcan", channel="vcan0", fd=True) if kind == "socketcan" else sender
        try:
            fd.send(can.Message(arbitration_id=0x100, is_fd=True, is_extended_id=False, data=bytes(12)))
        finally:
            if fd is not sender:
                fd.shutdown()
        at_actuator = _drain(actuator)
        at_monitor = _drain(monitor)
        assert _drain(sender, 0.1) == []  # no own frames back
    finally:
        for bus in (sender, actuator, monitor):
            bus.shutdown()
    assert [(m.arbitration_id, m.is_extended_id) for m in at_actuator] == [(0x100, False)]
    assert at_actuator[0].is_rx and at_actuator[0].channel == cfg.channel
    assert [(m.arbitration_id, m.is_extended_id, m.is_error_frame) for m in at_monitor] == [
        (0x110, False, False), (0x100, False, False), (0x001, False, False), (0x100, True, False),
        (0x80, False, True)]  # the error frame is kept by the monitor, the FD frame by nobody


@pytest.mark.parametrize("kind", BUS_KINDS)
def test_a_reader_that_does_not_read_keeps_a_burst_of_1000_frames(kind):
    """The receive buffer: a stock kernel's SO_RCVBUF keeps 278 CAN frames; canloop's buses keep a burst of 1000
    (SO_RCVBUFFORCE where permitted, as here: root)."""
    codec = FrameCodec()
    cfg = _config(kind)
    sender, reader = open_bus(cfg), open_bus(cfg)
    try:
        _drain(reader, 0.05)
        for i in range(1000):
            sender.send(codec.encode("Interference", {"seq": i, "fill": 0}))
        got = [codec.decode(m).signals["seq"] for m in _drain(reader, 1.0)]
    finally:
        sender.shutdown()
        reader.shutdown()
    assert got == list(range(1000))


@pytest.mark.socketcan
@pytest.mark.skipif(not VCAN0.exists(), reason="no vcan0 here (scripts/vcan.sh, or scripts/vcan-vm.sh)")
def test_socketcan_receivers_share_the_kernels_timestamp():
    """On SocketCAN every receiver gets the frame's one kernel timestamp (a recording and candump agree to the
    microsecond); on udp_multicast each socket stamps its own copy."""
    cfg = load_bus_config("socketcan:vcan0", environ={})
    a, b, c = open_bus(cfg), open_bus(cfg), open_bus(cfg)
    try:
        a.send(FrameCodec().encode_payload(Control(k=3, u=1.0)))
        got_b, got_c = b.recv(1.0), c.recv(1.0)
    finally:
        for bus in (a, b, c):
            bus.shutdown()
    assert got_b.timestamp == got_c.timestamp and abs(got_b.timestamp - time.time()) < 5.0


# ------------------------------------------------------------------------------------------------ candump -L
def _sample_messages():
    codec = FrameCodec()
    return [
        codec.encode_payload(Measurement(k=1, y=0.5), timestamp=1700000000.123456),
        codec.encode_payload(Control(k=1, u=-3.25), timestamp=1700000000.5),
        can.Message(timestamp=1700000001.000001, arbitration_id=0x1ABCDE0, is_extended_id=True, data=b"\xde\xad"),
        can.Message(timestamp=1700000002.0, arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=0),
        can.Message(timestamp=1700000003.25, arbitration_id=0x7FF, is_extended_id=False, data=b""),
    ]


def test_line_format_equals_python_cans_writer(tmp_path):
    from can.io.canutils import CanutilsLogWriter

    path = tmp_path / "ref.log"
    writer = CanutilsLogWriter(path, channel="vcan0")
    for msg in _sample_messages():
        writer.on_message_received(msg)
    writer.stop()
    theirs = [re.sub(r" [RT]$", "", line) for line in path.read_text().splitlines()]
    ours = [format_candump_line(m, "vcan0") for m in _sample_messages()]
    assert ours == theirs
    assert ours[0].startswith("(1700000000.123456) vcan0 110#")  # the candump -L shape


def test_lines_parse_back_with_python_cans_reader(tmp_path):
    from can.io.canutils import CanutilsLogReader

    path = tmp_path / "ours.log"
    path.write_text("".join(format_candump_line(m, "udpmc0") + "\n" for m in _sample_messages()))
    back = list(CanutilsLogReader(path))
    for orig, parsed in zip(_sample_messages(), back, strict=True):
        assert parsed.arbitration_id == orig.arbitration_id
        assert parsed.is_extended_id == orig.is_extended_id
        assert parsed.is_remote_frame == orig.is_remote_frame
        assert bytes(parsed.data) == bytes(orig.data)
        assert parsed.timestamp == pytest.approx(orig.timestamp, abs=1e-6)
        assert parsed.channel == "udpmc0"


def test_canloop_dump_pipes_into_cantools_decode():
    """`canloop dump --count 3` on udp_multicast, frames from this process, output into `cantools decode`."""
    sender = open_bus(_udp())
    dump = start_canloop("dump", "--bus", f"udp_multicast,port={PORT}", "--count", "3", "--duration", "30")
    try:
        assert "listening" in dump.stderr.readline()  # the bus is open: nothing sent from now on is missed
        codec = FrameCodec()
        for k in range(3):
            sender.send(codec.encode_payload(Measurement(k=k, y=1.5 + k)))
            time.sleep(0.01)
        out, _ = dump.communicate(timeout=30)
    finally:
        sender.shutdown()
        if dump.poll() is None:
            dump.kill()
    lines = out.splitlines()
    assert len(lines) == 3
    assert all(re.fullmatch(r"\(\d+\.\d{6}\) udpmc0 110#[0-9A-F]{16}", line) for line in lines)
    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", str(DBC_PATH)], input=out,
                             capture_output=True, text=True, timeout=60, check=True).stdout
    assert [int(k) for k in re.findall(r"k: (\d+)", decoded)] == [0, 1, 2]
    assert [float(y) for y in re.findall(r"y: ([\d.]+)", decoded)] == [1.5, 2.5, 3.5]


def test_dump_decode_marks_rejections(capsys):
    from canloop.cli.commands import dump

    channel = f"dumptest{os.getpid()}"
    cfg = load_bus_config(f"virtual:{channel}", environ={})
    tx = open_bus(cfg)
    import argparse
    import threading

    codec = FrameCodec()
    good = codec.encode_payload(Control(k=4, u=0.5))
    frames = [good, good, can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(8))]

    def send_later():
        time.sleep(0.3)
        for f in frames:
            tx.send(f)

    thread = threading.Thread(target=send_later)
    thread.start()
    args = argparse.Namespace(bus=f"virtual:{channel}", bitrate=None, bus_config=None, count=3, duration=10.0,
                              decode=True, channel_name=None, json=False)
    try:
        assert dump.run(args) == 0
    finally:
        thread.join()
        tx.shutdown()
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].endswith(":: Control k=4 u=0.5 ok")
    assert lines[1].endswith(":: rejected: duplicate: Control 4 again")
    assert ":: rejected: crc_mismatch" in lines[2]
    assert lines[0].startswith("(") and f" {channel} 100#" in lines[0]


def test_dump_json_is_one_object_per_frame_decoded_through_the_dbc(capsys):
    import argparse
    import json
    import threading

    from canloop.busconf.codec import Heartbeat
    from canloop.cli.commands import dump

    channel = f"dumpjson{os.getpid()}"
    tx = open_bus(load_bus_config(f"virtual:{channel}", environ={}))
    codec = FrameCodec()
    measurement = codec.encode_payload(Measurement(k=4, y=0.5))
    heartbeat = codec.encode_payload(Heartbeat("Actuator", "Operational", 7, rejected=2))
    foreign = can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\x01\x02")
    frames = [measurement, heartbeat, measurement, foreign]

    def send_later():
        time.sleep(0.3)
        for f in frames:
            tx.send(f)

    thread = threading.Thread(target=send_later)
    thread.start()
    args = argparse.Namespace(bus=f"virtual:{channel}", bitrate=None, bus_config=None, count=4, duration=10.0,
                              decode=False, channel_name=None, json=True)
    try:
        assert dump.run(args) == 0
    finally:
        thread.join()
        tx.shutdown()
    docs = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(docs) == 4
    m, hb, again, unknown = docs
    assert (m["id"], m["id_hex"], m["extended"], m["dlc"], m["channel"]) == (0x110, "0x110", False, 8, channel)
    assert m["data"] == bytes(measurement.data).hex().upper()
    assert (m["message"], m["signals"], m["verdict"]) == ("Measurement", {"k": 4, "y": 0.5}, "ok")
    assert m["counter"] == measurement.data[1] & 0x0F  # the E2E alive counter, byte 1's low nibble
    assert (hb["message"], hb["signals"]) == ("ActuatorHeartbeat", {"state": "Operational", "count": 7, "rejected": 2})
    assert (again["verdict"], again["reason"]) == ("rejected", "duplicate")  # the freshness check, as --decode
    assert again["signals"] == {"k": 4, "y": 0.5}  # still decoded: an observer sees what it was
    assert (unknown["message"], unknown["signals"], unknown["reason"]) == (None, None, "unknown_id")
    assert unknown["id_hex"] == "0x7FF" and unknown["dlc"] == 2


def test_udp_bus_listens_on_its_group_only_and_drops_foreign_senders():
    """No listening socket on a host address: the socket is bound to the multicast group; a datagram from an
    address that is not this host's is dropped and counted."""
    from canloop.busconf.busio import _local_addresses, is_local_sender

    bus = open_bus(_udp())
    try:
        with _socket_of(bus) as sock:
            bound = sock.getsockname()[0]
        assert bound == _udp().channel  # the group, not '::' or a host address
    finally:
        bus.shutdown()
    local = _local_addresses()
    assert "::1" in local and "127.0.0.1" in local
    assert is_local_sender("::1", local) and is_local_sender("127.0.0.5", local)
    assert not is_local_sender("2001:db8::7", local)  # documentation prefix: never this host
    assert not is_local_sender("192.0.2.1", local)
    assert not is_local_sender("not-an-address", local)
