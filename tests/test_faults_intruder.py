"""The intruder against the actuator's receive path: in-process on python-can's virtual bus, and as a separate OS
process over udp_multicast (hop limit 0). Every intruder frame must be rejected and none applied; every frame of
the legitimate controller must still be accepted. The actuator is the real node driver (ActuatorDriver), not a
copy of its receive path; bus faults (loss, duplicates, reordering, corruption) are injected on python-can's bus
between the controller and it, the same checks tests/test_faults.py makes on the virtual-time bus model."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from canloop.busconf.codec import FrameCodec, FrameRejected, Receiver
from canloop.busconf.config import load_bus_config
from canloop.busconf.busio import format_candump_line, open_bus
from canloop.faults.intruder import forged_frame, frames, main as intruder_main
from canloop.busconf.messages import Control
from harness import ActuatorNode

ROOT = Path(__file__).resolve().parents[1]
PORT = 42000 + (os.getpid() * 7) % 8000  # our own port: other tests' and runs' traffic never reaches us


def ActuatorSide() -> ActuatorNode:
    """The actuator's receive path as the node process has it: the real ActuatorDriver (Receiver with E2E and
    freshness checks, then the Actuator, then the plant's input; tests/harness.py), one frame at a time."""
    return ActuatorNode()


def _legit_u(k: int) -> float:
    return float(0.125 * (k % 7) - 0.25)  # exactly representable in float32, never 10


def test_forged_frames_fail_only_the_crc():
    """A forged frame is the valid one except byte 0, and its CRC differs for every counter value."""
    codec = FrameCodec()
    for counter in range(16):
        valid = codec.encode("Control", {"k": 100 + counter, "u": 10.0}, counter=counter)
        forged = forged_frame(codec, 100 + counter, counter, 10.0)
        assert bytes(forged.data)[1:] == bytes(valid.data)[1:] and forged.data[0] != valid.data[0]
        with pytest.raises(FrameRejected) as err:
            codec.decode(forged)
        assert err.value.reason == "crc_mismatch"


@pytest.mark.parametrize("mode", ["random", "forged", "replay"])
def test_virtual_bus_intruder_in_process(mode):
    """Controller, intruder and actuator on one virtual channel: the intruder's frames interleaved with the loop's."""
    channel = f"intruder-{mode}-{os.getpid()}"
    cfg = load_bus_config(f"virtual:{channel}", environ={})
    controller_bus, intruder_bus, actuator_bus = open_bus(cfg), open_bus(cfg), open_bus(cfg)
    try:
        codec = FrameCodec()
        side = ActuatorSide()
        sent_legit = [codec.encode_payload(Control(k, _legit_u(k))) for k in range(60)]
        heard: list = []  # what the intruder has recorded so far: only frames already on the bus
        stream = frames(mode, FrameCodec(), seed=3, recorded=heard, last_heard=sent_legit[0])
        for k, msg in enumerate(sent_legit):
            controller_bus.send(msg)
            heard.append(msg)
            for _ in range(3):  # three intruder frames after each legitimate one
                intruder_bus.send(next(stream))
            while (got := actuator_bus.recv(0.0)) is not None:
                side.take(got)
        assert side.receiver.accepted["Control"] == 60
        assert side.receiver.rejected_total == 180
        assert side.applied == [_legit_u(k) for k in range(60)]
        if mode == "forged":
            assert dict(side.receiver.rejected) == {"crc_mismatch": 180}
        if mode == "replay":
            assert set(side.receiver.rejected) <= {"stale", "duplicate"}
    finally:
        for bus in (controller_bus, intruder_bus, actuator_bus):
            bus.shutdown()


def test_bus_faults_on_python_can_meet_the_real_actuator_node():
    """Loss, duplicates, reordering and corruption of Control frames on python-can's virtual bus, at frames chosen
    here, received by the real actuator node: what it applies, rejects and counts is worked out by hand."""
    channel = f"busfaults-{os.getpid()}"
    cfg = load_bus_config(f"virtual:{channel}", environ={})
    controller_bus, actuator_bus = open_bus(cfg), open_bus(cfg)
    codec = FrameCodec()
    frames = [codec.encode_payload(Control(k, _legit_u(k))) for k in range(40)]
    lost, duplicated, corrupted, swapped = {5, 17, 18}, {3, 22}, {9, 30}, {12, 26}  # swapped: k + 1 sent before k
    on_the_wire = []
    for k, msg in enumerate(frames):
        if k in lost or k - 1 in swapped:
            continue
        if k in swapped:
            on_the_wire += [frames[k + 1], msg]
        elif k in corrupted:
            bad = bytearray(msg.data)
            bad[5] ^= 0x40  # one bit of u: the E2E CRC must catch it
            on_the_wire.append(can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=bytes(bad)))
        else:
            on_the_wire += [msg, msg] if k in duplicated else [msg]
    node = ActuatorSide()
    try:
        for msg in on_the_wire:
            controller_bus.send(msg)
            while (got := actuator_bus.recv(0.0)) is not None:
                node.take(got)
    finally:
        controller_bus.shutdown()
        actuator_bus.shutdown()
    # applied: every sample whose frame came intact and in order, once, in sample order; never a damaged value
    arrived = [k for k in range(40) if k not in lost | corrupted | swapped]
    assert node.plant.writes == [(k, _legit_u(k)) for k in arrived]
    # rejected and counted: the second copies, the corrupted frames, the overtaken (older) frames
    assert dict(node.receiver.rejected) == {"duplicate": 2, "crc_mismatch": 2, "stale": 2}
    # sequence supervision: the samples whose frame never arrived usable (3 lost, 2 corrupted, 2 overtaken)
    assert node.events["missing"] == 7 and node.receiver.guard.lost["Control"] == 7


def test_intruder_command_replays_a_candump_log_on_a_virtual_bus(tmp_path, capsys):
    channel = f"intruder-cli-{os.getpid()}"
    codec = FrameCodec()
    legit = [codec.encode_payload(Control(k, _legit_u(k))) for k in range(12)]
    log = tmp_path / "loop.log"
    log.write_text("".join(format_candump_line(m, "vcan0") + "\n" for m in legit))
    cfg = load_bus_config(f"virtual:{channel}", environ={})
    actuator_bus = open_bus(cfg)
    try:
        side = ActuatorSide()
        for msg in legit:
            side.take(msg)  # the actuator has seen the live stream up to k = 11
        code = intruder_main(["--mode", "replay", "--from", str(log), "--bus", f"virtual:{channel}",
                              "--count", "24", "--rate", "0", "--json"])
        summary = json.loads(capsys.readouterr().out)
        assert code == 0 and summary["sent"] == 24 and summary["mode"] == "replay"
        while (got := actuator_bus.recv(0.0)) is not None:
            side.take(got)
        # 24 replays of the 12 logged frames: k = 11 is a duplicate (twice), the rest stale
        assert dict(side.receiver.rejected) == {"stale": 22, "duplicate": 2}
        assert len(side.applied) == 12
    finally:
        actuator_bus.shutdown()


def test_intruder_command_bad_input(tmp_path, capsys):
    assert intruder_main(["--mode", "replay", "--from", str(tmp_path / "none.log"), "--bus", "virtual:x",
                          "--count", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "none.log" in err
    (tmp_path / "junk.log").write_text("this is not a candump line\n")
    assert intruder_main(["--mode", "replay", "--from", str(tmp_path / "junk.log"), "--bus", "virtual:x",
                          "--count", "1"]) == 2
    assert "junk.log" in capsys.readouterr().err
    assert intruder_main(["--mode", "random", "--bus", "virtual:x", "--count", "0"]) == 2
    assert "--count" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        intruder_main(["--mode", "nuke", "--count", "1"])
    assert exit_.value.code == 2


@pytest.mark.processes
@pytest.mark.parametrize("mode, reasons", [("forged", {"crc_mismatch"}), ("replay", {"stale", "duplicate"})])
def test_intruder_process_over_udp_multicast(mode, reasons):
    """The intruder as its own OS process on udp_multicast (hop limit 0, read back from its socket): it listens to
    the loop first, then attacks while the controller keeps sending; the actuator side rejects all it sends."""
    spec = f"udp_multicast,port={PORT + (mode == 'replay')}"
    cfg = load_bus_config(spec, environ={})
    controller_bus, actuator_bus = open_bus(cfg), open_bus(cfg)
    codec = FrameCodec()
    side = ActuatorSide()
    count = 40
    proc = subprocess.Popen(
        [sys.executable, "-m", "canloop.faults.intruder", "--mode", mode, "--bus", spec, "--listen", "1.5",
         "--count", str(count), "--rate", "100", "--json"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        k = 0
        next_send = time.monotonic()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if time.monotonic() >= next_send:
                controller_bus.send(codec.encode_payload(Control(k, _legit_u(k))))
                k += 1
                next_send += 0.02
            got = actuator_bus.recv(0.005)
            if got is not None:
                side.take(got)
            if proc.poll() is not None:
                break
        out, err = proc.communicate(timeout=10)
        end = time.monotonic() + 0.3
        while time.monotonic() < end:  # the last frames still in the socket
            got = actuator_bus.recv(0.02)
            if got is not None:
                side.take(got)
    finally:
        if proc.poll() is None:
            proc.kill()
        controller_bus.shutdown()
        actuator_bus.shutdown()
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert summary["multicast_hops"] == 0 and summary["sent"] == count
    assert summary["heard_control_frames"] > 10
    assert set(side.receiver.rejected) <= reasons
    assert side.receiver.rejected_total == count
    assert side.receiver.accepted["Control"] == k
    assert side.applied == [_legit_u(i) for i in range(k)]


def _non_loopback_ipv6() -> str | None:
    """A global-scope IPv6 address of this host on an interface other than lo (from /proc/net/if_inet6)."""
    try:
        lines = Path("/proc/net/if_inet6").read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        hexaddr, _idx, _plen, scope, _flags, name = line.split()
        if name != "lo" and scope == "00":
            return ":".join(hexaddr[i:i + 4] for i in range(0, 32, 4))
    return None


def test_a_datagram_to_the_hosts_lan_address_is_not_a_frame():
    """An intruder on the LAN must not reach the fallback bus: hop limit 0 keeps our frames in, and the receive
    side must keep theirs out. (The datagram below is sent to this host's own address: it never leaves it.)"""
    import socket

    from can.interfaces.udp_multicast.utils import pack_message

    address = _non_loopback_ipv6()
    if address is None:
        pytest.skip("this host has no global IPv6 address outside lo")
    bus = open_bus(load_bus_config(f"udp_multicast,port={PORT + 5}", environ={}))
    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as sock:
            sock.sendto(pack_message(FrameCodec().encode_payload(Control(1, 0.5))), (address, PORT + 5))
        assert bus.recv(0.5) is None
    finally:
        bus.shutdown()
