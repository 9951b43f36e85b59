"""CAN frame times and arbitration (canloop.busconf.canbus), against numbers worked out by hand and a brute-force model."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canloop.busconf.canbus import (
    CanBusModel,
    PeriodicSource,
    count_stuff_bits,
    crc15,
    frame_bitstream,
    frame_bits,
    frame_time_s,
    worst_case_stuff_bits,
)


def test_nominal_frame_bits_by_hand():
    """11-bit id, 8 bytes: SOF 1 + id 11 + RTR 1 + IDE 1 + r0 1 + DLC 4 + data 64 + CRC 15 + CRC delim 1
    + ACK 2 + EOF 7 = 108 bits; with the 3-bit interframe space 111 (the brief's "111 + 3" counts IFS twice).
    29-bit id adds SRR 1 + 18 id bits + r1 1 = 20 bits: 128, and 131 with IFS. dlc 0: 44 and 64."""
    assert frame_bits(8, False, "nominal") == 108
    assert frame_bits(8, False, "nominal", include_ifs=True) == 111
    assert frame_bits(8, True, "nominal") == 128
    assert frame_bits(8, True, "nominal", include_ifs=True) == 131
    assert frame_bits(0, False, "nominal") == 44
    assert frame_bits(0, True, "nominal") == 64


def test_worst_case_frame_bits_davis():
    """Davis et al. 2007 eq. 1, C = g + 8n + 13 + floor((g + 8n - 1)/4) with IFS: the paper's 135 bits for an
    11-bit 8-byte frame (34 + 64 + 13 + floor(97/4) = 111 + 24) and 160 for a 29-bit one (131 + floor(117/4) = 29);
    dlc 0, 11-bit: 34 + 13 + floor(33/4) = 47 + 8 = 55."""
    assert worst_case_stuff_bits(8, False) == 24
    assert worst_case_stuff_bits(8, True) == 29
    assert frame_bits(8, False, "worst", include_ifs=True) == 135
    assert frame_bits(8, True, "worst", include_ifs=True) == 160
    assert frame_bits(0, False, "worst", include_ifs=True) == 55


def test_frame_time_seconds():
    # 135 bits at 500 kbit/s = 270 us; nominal 111 bits at 125 kbit/s = 888 us
    assert frame_time_s(500_000, 8) == pytest.approx(270e-6, rel=1e-12)
    assert frame_time_s(125_000, 8, stuffing="nominal") == pytest.approx(888e-6, rel=1e-12)
    assert frame_time_s(1_000_000, 8, include_ifs=False) == pytest.approx(132e-6, rel=1e-12)
    with pytest.raises(ValueError):
        frame_time_s(0, 8)
    with pytest.raises(ValueError):
        frame_bits(9)
    with pytest.raises(ValueError):
        frame_bits(8, stuffing="average")


def test_crc15_check_value():
    """CRC-15/CAN of ASCII "123456789" is 0x059E (the CRC catalogue's check value for width 15, poly 0x4599)."""
    bits = [(byte >> i) & 1 for byte in b"123456789" for i in range(7, -1, -1)]
    assert crc15(bits) == 0x059E


@pytest.mark.parametrize(
    "pattern, stuffed",
    [
        ("0" * 34, 6),        # a stuff bit after every 5th zero: 5, 10, ..., 30
        ("00000", 1),
        ("0000", 0),
        ("000001111", 2),     # the stuffed 1 starts the next run: 1 + 1111 = five ones -> another stuff bit
        ("1111100000", 2),    # 11111 [0] 0000 -> five zeros counting the stuff bit -> [1] 0
        ("0101010101", 0),
        ("0000011110", 2),    # 00000 [1] 1111 -> [0], then 0: the stuff bits are part of the next run
    ],
)
def test_stuff_bits_by_hand(pattern, stuffed):
    bits = [int(c) for c in pattern]
    assert count_stuff_bits(bits) == stuffed


def test_exact_frame_id0_dlc0_by_hand():
    """id 0x000, dlc 0: SOF..DLC is 19 dominant bits, CRC-15 of zeros is 0 -> 34 zeros -> 6 stuff bits;
    44 + 6 = 50 bits (53 with IFS)."""
    bits = frame_bitstream(0, b"")
    assert bits == [0] * 34
    assert frame_bits(0, stuffing="exact", can_id=0, data=b"") == 50
    assert frame_bits(0, stuffing="exact", can_id=0, data=b"", include_ifs=True) == 53


def _stuff_constructively(bits):
    """Independent stuffer: build the transmitted bit string, inserting the complement after 5 equal bits."""
    out = []
    for bit in bits:
        out.append(bit)
        if len(out) >= 5 and len(set(out[-5:])) == 1:
            out.append(1 - bit)
    return out


def _destuff(bits):
    out, i = [], 0
    while i < len(bits):
        out.append(bits[i])
        if len(out) >= 5 and len(set(bits[max(0, i - 4): i + 1])) == 1 and i + 1 < len(bits):
            i += 1  # skip the stuff bit
        i += 1
    return out


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8), st.booleans())
def test_exact_stuffing_matches_constructive_and_bound(can_id, data, extended):
    if extended:
        can_id |= can_id << 18
    bits = frame_bitstream(can_id, data, extended)
    assert len(bits) == (54 if extended else 34) + 8 * len(data)
    line = _stuff_constructively(bits)
    assert all(len(set(line[i:i + 6])) == 2 for i in range(len(line) - 5))  # never six equal bits on the wire
    assert count_stuff_bits(bits) == len(line) - len(bits)
    assert count_stuff_bits(bits) <= worst_case_stuff_bits(len(data), extended)


# ---------------------------------------------------------------------------------------------------- arbitration
BIT = 1 / 500_000
FRAME8 = 132 * BIT  # worst-case 11-bit, 8-byte frame without IFS
IFS = 3 * BIT


def test_idle_bus_starts_at_ready_time():
    bus = CanBusModel(500_000)
    tx = bus.transmit(1.0, 0x110)
    assert tx.start_s == 1.0
    assert tx.end_s == pytest.approx(1.0 + FRAME8, abs=1e-15)


def test_simultaneous_frames_lowest_id_first_then_ifs():
    bus = CanBusModel(500_000)
    bus.submit(0.0, 0x110, tag="measurement")
    bus.submit(0.0, 0x100, tag="control")
    done = bus.advance_to(1.0)
    assert [t.tag for t in done] == ["control", "measurement"]
    assert done[0].start_s == 0.0
    assert done[1].start_s == pytest.approx(FRAME8 + IFS, abs=1e-15)


def test_non_preemptive_blocking_and_priority_among_waiting():
    """A low-priority frame on the wire is not preempted; once it ends, the two frames that arrived meanwhile
    go lowest id first regardless of which arrived first."""
    bus = CanBusModel(500_000)
    bus.submit(0.0, 0x700, tag="heartbeat")
    bus.submit(10e-6, 0x110, tag="measurement")
    bus.submit(20e-6, 0x100, tag="control")
    done = bus.advance_to(1.0)
    assert [t.tag for t in done] == ["heartbeat", "control", "measurement"]
    assert done[1].start_s == pytest.approx(FRAME8 + IFS, abs=1e-15)
    assert done[1].queueing_s == pytest.approx(FRAME8 + IFS - 20e-6, abs=1e-15)
    assert done[2].start_s == pytest.approx(2 * (FRAME8 + IFS), abs=1e-15)


def test_periodic_interference_delays_by_one_frame():
    src = PeriodicSource(can_id=0x050, period_s=0.010, offset_s=0.0, dlc=8)
    bus = CanBusModel(500_000, sources=[src])
    tx = bus.transmit(0.100, 0x110)  # interferer instance 10 is released at 0.100 (float: 10 * 0.010)
    assert tx.start_s == pytest.approx(0.100 + FRAME8 + IFS, abs=1e-12)
    tx2 = bus.transmit(0.105, 0x110)  # between interferer releases: no wait
    assert tx2.start_s == 0.105
    assert bus.frames_by_source["0x50"] == 11  # instances 0..10 were decided (lazily) up to 0.105


def test_lower_priority_interference_blocks_at_most_one_frame():
    """A 'babbling' node with a higher id than the loop's cannot starve it: the loop waits at most one frame."""
    babbler = PeriodicSource(can_id=0x7F0, period_s=0.0, offset_s=0.0, name="babble")
    bus = CanBusModel(500_000, sources=[babbler])
    for ready in (0.0101, 0.5, 1.234567):
        tx = bus.transmit(ready, 0x100)
        assert 0 <= tx.queueing_s <= FRAME8 + IFS + 1e-12
    assert bus.frames_by_source["babble"] > 1000


def test_high_priority_babbler_starves_until_it_stops():
    babbler = PeriodicSource(can_id=0x001, period_s=0.0, offset_s=1.0, stop_s=2.0, name="babble")
    bus = CanBusModel(500_000, sources=[babbler])
    assert bus.transmit(0.5, 0x100).start_s == 0.5  # before the babbler starts
    tx = bus.transmit(1.5, 0x100)
    # the babbler's last frame was queued (ready) at or before stop_s and still goes out: at most two more frames
    assert 2.0 <= tx.start_s <= 2.0 + 2 * (FRAME8 + IFS) + 1e-9
    # it babbled back to back: (2.0 - 1.0) / (frame + IFS) frames, +-1
    assert abs(bus.frames_by_source["babble"] - 1.0 / (FRAME8 + IFS)) <= 2


def test_jitter_is_seeded():
    src = PeriodicSource(can_id=0x050, period_s=0.001, jitter_s=0.0005)
    runs = []
    for seed in (1, 1, 2):
        bus = CanBusModel(500_000, sources=[src], seed=seed)
        runs.append([bus.transmit(0.0003 + 0.01 * i, 0x110).start_s for i in range(50)])
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


def _brute_force(frames, bitrate, sources_frames):
    """Reference model: at each idle instant scan every frame (O(n^2)); frames = [(ready, id, seq)]."""
    everything = [(r, i, s, True) for r, i, s in frames] + [(r, i, s, False) for r, i, s in sources_frames]
    left = sorted(everything)
    t_idle = -math.inf
    out = {}
    frame = 132 / bitrate
    while left:
        t = max(t_idle, min(r for r, *_ in left))
        ready = [f for f in left if f[0] <= t]
        win = min(ready, key=lambda f: (f[1], f[0], f[2]))
        left.remove(win)
        if win[3]:
            out[win[2]] = (t, t + frame)
        t_idle = t + frame + 3 / bitrate
    return out


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 0.01), st.integers(0x100, 0x120)), min_size=1, max_size=25),
       st.integers(0, 3))
def test_event_driven_matches_brute_force(frames, n_sources):
    bitrate = 500_000
    sources = [PeriodicSource(can_id=0x0F0 + 0x40 * j, period_s=0.0013 * (j + 1), offset_s=0.0002 * j)
               for j in range(n_sources)]
    src_frames = []
    seq = 10_000
    for src in sources:
        t = src.offset_s
        i = 0
        while t < 0.05:
            seq += 1
            src_frames.append((t, src.can_id, seq))
            i += 1
            t = src.offset_s + i * src.period_s
    bus = CanBusModel(bitrate, sources=sources)
    numbered = [(ready, can_id, k) for k, (ready, can_id) in enumerate(frames)]
    # event-driven: submit in ready order, interleaved with advance_to like a simulation does
    results = {}
    for ready, can_id, k in sorted(numbered):
        for tx in bus.advance_to(ready - 1e-12):
            results[tx.tag] = (tx.start_s, tx.end_s)
        bus.submit(ready, can_id, tag=k)
    for tx in bus.advance_to(math.inf):
        results[tx.tag] = (tx.start_s, tx.end_s)
    expected = _brute_force(numbered, bitrate, src_frames)
    assert results.keys() == expected.keys()
    for k in expected:
        assert results[k] == pytest.approx(expected[k], abs=1e-12)


def test_next_event_and_advance_protocol():
    bus = CanBusModel(500_000)
    assert bus.next_event_s() == math.inf
    bus.submit(0.2, 0x110, tag="m")
    assert bus.next_event_s() == 0.2          # an arbitration is due at 0.2
    assert bus.advance_to(0.1) == []
    assert bus.advance_to(0.2) == []          # on the wire, not received yet
    assert bus.next_event_s() == pytest.approx(0.2 + FRAME8)
    (tx,) = bus.advance_to(0.2 + FRAME8)
    assert tx.tag == "m" and bus.next_event_s() == math.inf


def test_random_schedule_is_deterministic():
    rnd = random.Random(5)
    frames = [(rnd.uniform(0, 0.01), rnd.choice([0x100, 0x110, 0x701])) for _ in range(200)]
    outs = []
    for _ in range(2):
        bus = CanBusModel(250_000, stuffing="nominal", sources=[PeriodicSource(0x080, 0.0007, jitter_s=0.0002)])
        outs.append([bus.transmit(r, i).end_s for r, i in sorted(frames)])
    assert outs[0] == outs[1]
