"""TEMPORARY bus model for the simulation until canloop.canbus lands (frame time, no interference)."""
import struct

MEASUREMENT_ID = 0x101
CONTROL_ID = 0x100


def quantise_float32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


class Bus:
    def __init__(self, bitrate_bps, interference=()):
        self.frame_s = 135 / bitrate_bps
        self.free = 0.0

    def transmit(self, t_ready, can_id):
        start = max(t_ready, self.free)
        self.free = start + self.frame_s
        return self.free
