"""The exported candump log names the channel as ``canloop dump`` names it on the same bus."""

from __future__ import annotations

import can

from canloop.analysis.replay import export_candump
from canloop.busconf.busio import log_channel_name
from canloop.busconf.config import load_bus_config
from canloop.recording.mcapfile import Recorder, read_recording


def _recording(tmp_path, bus: dict):
    path = tmp_path / "r.mcap"
    with Recorder(path, {"bus": bus}, t0_ns=10**18) as rec:
        # the channel python-can stamps on a udp_multicast frame is its group, which is no interface name
        rec.frame(can.Message(arbitration_id=0x110, is_extended_id=False, data=bytes(8), channel=bus["channel"]),
                  5e-9)
    return read_recording(path)


def test_udp_multicast_recording_exports_udpmc0_like_the_live_dump(tmp_path):
    config = load_bus_config("udp_multicast", environ={})
    rec = _recording(tmp_path, {"interface": "udp_multicast", "channel": config.channel})
    out = tmp_path / "c.log"
    doc = export_candump(rec, out)
    assert doc["channel"] == log_channel_name(config) == "udpmc0"
    assert out.read_text().split()[1] == "udpmc0"  # not vcan0, as before


def test_socketcan_recording_keeps_its_interface_and_an_explicit_channel_wins(tmp_path):
    rec = _recording(tmp_path, {"interface": "socketcan", "channel": "vcan3"})
    out = tmp_path / "c.log"
    assert export_candump(rec, out)["channel"] == "vcan3" and out.read_text().split()[1] == "vcan3"
    assert export_candump(rec, out, "can0")["channel"] == "can0" and out.read_text().split()[1] == "can0"
