"""The DBC and the frame codec: layouts, AUTOSAR E2E profile 2, rejections, freshness, quantisation."""

from __future__ import annotations

import math
import re
import struct
import subprocess
import sys

import can
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from canloop.busconf.codec import (
    DBC_PATH,
    FrameCodec,
    FrameRejected,
    Heartbeat,
    Receiver,
    SequenceGuard,
    quantiser,
)
from canloop.errors import InputError
from canloop.busconf.messages import Control, Measurement


def crc8_autosar(data: bytes) -> int:
    """Independent CRC-8/AUTOSAR (poly 0x2F, init 0xFF, xorout 0xFF, no reflection), bit by bit."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def test_crc8_reference_check_value():
    assert crc8_autosar(b"123456789") == 0xDF  # the CRC catalogue's check value for CRC-8/AUTOSAR


@pytest.fixture()
def codec():
    return FrameCodec()


def test_dbc_messages_transmitters_and_priorities(codec):
    m, c = codec.spec("Measurement"), codec.spec("Control")
    assert (m.sender, c.sender) == ("Sensor", "Controller")
    assert codec.spec("ActuatorHeartbeat").sender == "Actuator"
    for name in codec.messages:
        spec = codec.spec(name)
        assert spec.dlc == 8 and not spec.is_extended
    # lower id wins arbitration: interference above the loop, control above measurement, heartbeats last
    assert codec.spec("Interference").frame_id < c.frame_id < m.frame_id
    assert all(codec.spec(f"{n}Heartbeat").frame_id > m.frame_id for n in ("Sensor", "Controller", "Actuator"))
    assert m.signals == ("k", "y") and c.signals == ("k", "u")
    assert m.seq_signal == "k" and m.seq_modulus == 65536
    assert len(set(m.e2e_data_ids) | set(c.e2e_data_ids)) == 32  # no data ID shared between the two


def test_measurement_bytes_by_hand(codec):
    """k = 5 -> bytes 2..3 = 05 00; y = 1.5 = 0x3FC00000 -> bytes 4..7 = 00 00 C0 3F; counter 0 in byte 1;
    byte 0 = CRC-8/AUTOSAR(bytes 1..7 + data ID[0])."""
    msg = codec.encode_payload(Measurement(k=5, y=1.5))
    data = bytes(msg.data)
    assert msg.arbitration_id == 0x110 and not msg.is_extended_id and msg.dlc == 8
    assert data[1:] == bytes.fromhex("00 0500 0000C03F")
    data_id = codec.spec("Measurement").e2e_data_ids[0]
    assert data[0] == crc8_autosar(data[1:] + bytes([data_id]))


def test_counter_advances_per_message_and_changes_data_id(codec):
    frames = [codec.encode_payload(Measurement(k=k, y=0.0)) for k in range(18)]
    counters = [f.data[1] & 0x0F for f in frames]
    assert counters == [k % 16 for k in range(18)]
    ctrl = codec.encode_payload(Control(k=0, u=0.0))
    assert ctrl.data[1] & 0x0F == 0  # Control has its own counter
    ids = codec.spec("Measurement").e2e_data_ids
    for f in frames:
        d = bytes(f.data)
        assert d[0] == crc8_autosar(d[1:] + bytes([ids[d[1] & 0x0F]]))


def test_round_trip_dataclasses(codec):
    rx = Receiver(codec)
    for k, value in [(0, 0.1), (1, -2.5), (2, 1e-3)]:
        got = rx.receive(codec.encode_payload(Measurement(k=k, y=value)))
        assert got == Measurement(k=k, y=struct.unpack("<f", struct.pack("<f", value))[0])
        got = rx.receive(codec.encode_payload(Control(k=k, u=value)))
        assert got == Control(k=k, u=struct.unpack("<f", struct.pack("<f", value))[0])
    hb = rx.receive(codec.encode_payload(Heartbeat("Sensor", "Operational", 7, rejected=70000)))
    assert hb == Heartbeat("Sensor", "Operational", 7, rejected=65535)  # saturated


def _with_crc(codec, name, payload: bytearray) -> can.Message:
    """Forge a frame with a *valid* CRC over arbitrary bytes (to reach the checks behind the CRC)."""
    ids = codec.spec(name).e2e_data_ids
    payload[0] = crc8_autosar(bytes(payload[1:]) + bytes([ids[payload[1] & 0x0F]]))
    return can.Message(arbitration_id=codec.spec(name).frame_id, is_extended_id=False, data=bytes(payload))


def _reason(codec, msg):
    with pytest.raises(FrameRejected) as err:
        codec.decode(msg)
    return err.value.reason


def test_rejections(codec):
    good = codec.encode_payload(Measurement(k=3, y=0.5))
    data = bytes(good.data)
    assert _reason(codec, can.Message(arbitration_id=0x123, is_extended_id=False, data=data)) == "unknown_id"
    assert _reason(codec, can.Message(arbitration_id=0x110, is_extended_id=True, data=data)) == "unknown_id"
    assert _reason(codec, can.Message(arbitration_id=0x110, is_extended_id=False, data=data[:7])) == "bad_dlc"
    assert _reason(codec, can.Message(arbitration_id=0x110, is_extended_id=False, is_remote_frame=True,
                                      dlc=8)) == "malformed"
    assert _reason(codec, can.Message(arbitration_id=0x110, is_extended_id=False, is_fd=True,
                                      data=data)) == "malformed"
    # the measurement's payload under the control identifier: other data IDs -> CRC fails
    assert _reason(codec, can.Message(arbitration_id=0x100, is_extended_id=False, data=data)) == "crc_mismatch"
    # every single-bit corruption is caught
    for bit in range(64):
        bad = bytearray(data)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert _reason(codec, can.Message(arbitration_id=0x110, is_extended_id=False, data=bytes(bad))) \
            == "crc_mismatch", bit
    # behind a valid CRC: reserved bits, NaN, a state outside the value table
    reserved = bytearray(data)
    reserved[1] |= 0x80
    assert _reason(codec, _with_crc(codec, "Measurement", reserved)) == "malformed"
    nan = bytearray(data)
    nan[4:8] = struct.pack("<f", math.nan)
    assert _reason(codec, _with_crc(codec, "Measurement", nan)) == "malformed"
    inf = bytearray(data)
    inf[4:8] = struct.pack("<f", math.inf)
    assert _reason(codec, _with_crc(codec, "Measurement", inf)) == "malformed"
    hb = bytearray(codec.encode("SensorHeartbeat", {"state": "Operational", "count": 1, "rejected": 0}).data)
    hb[2] = 3  # not BootUp(0)/Stopped(4)/Operational(5)/PreOperational(127)
    assert _reason(codec, _with_crc(codec, "SensorHeartbeat", hb)) == "malformed"
    assert codec.decode(good).signals == {"k": 3, "y": 0.5}


def test_encode_refuses_what_a_receiver_would_reject(codec):
    with pytest.raises(ValueError):
        codec.encode("Measurement", {"k": 1, "y": math.nan})
    with pytest.raises(ValueError):
        codec.encode("Measurement", {"k": 1, "y": 1e39})  # beyond float32
    with pytest.raises(ValueError):
        codec.encode("Measurement", {"k": 1, "y": 0.0, "crc": 0})
    with pytest.raises(ValueError):
        codec.encode("Measurement", {"k": 1})
    with pytest.raises(ValueError):
        codec.encode("NoSuchMessage", {})
    assert codec.decode(codec.encode("Measurement", {"k": 70000, "y": 0.0})).seq == 70000 % 65536


# The DBC's messages by identifier and their E2E data IDs, read from the DBC text here (not through the codec), and
# each message's layout as busconf/canloop.dbc declares it: the oracle the fuzzed decoder is held to.
_DBC_IDS = {0x001: "Interference", 0x100: "Control", 0x110: "Measurement", 0x118: "Substitute", 0x120: "Actuated",
            0x701: "SensorHeartbeat", 0x702: "ControllerHeartbeat", 0x703: "ActuatorHeartbeat",
            0x704: "MonitorHeartbeat"}
_DATA_IDS = {int(frame_id): [int(v, 16) for v in ids.split()] for frame_id, ids in
             re.findall(r'BA_ "E2EDataIDs" BO_ (\d+) "([^"]+)";', DBC_PATH.read_text())}
_HEARTBEAT_STATES = (0, 4, 5, 127)  # BootUp, Stopped, Operational, PreOperational


def expected_decode(can_id: int, extended: bool, data: bytes):
    """What decoding this frame must give, worked out from the DBC layout by hand: a rejection reason, or the
    signals (raw values; the floats as IEEE single precision)."""
    name = None if extended else _DBC_IDS.get(can_id)
    if name is None:
        return "unknown_id"
    if len(data) != 8:
        return "bad_dlc"
    if name == "Interference":  # unprotected: seq bytes 0-3, fill bytes 4-7
        return {"seq": int.from_bytes(data[0:4], "little"), "fill": int.from_bytes(data[4:8], "little")}
    if data[0] != crc8_autosar(data[1:] + bytes([_DATA_IDS[can_id][data[1] & 0x0F]])):
        return "crc_mismatch"
    if name == "Actuated":  # written bits 12-15, k bytes 2-3, delay_s bytes 4-7 (unsigned, 1 us per bit)
        return {"written": data[1] >> 4, "k": int.from_bytes(data[2:4], "little"),
                "delay_s": int.from_bytes(data[4:8], "little") * 1e-06}
    if data[1] & 0xF0:  # bits 12-15 are reserved (Actuated's written bits)
        return "malformed"
    if name in ("Control", "Measurement"):  # k bytes 2-3, u/y float32 bytes 4-7
        value = struct.unpack("<f", data[4:8])[0]
        if not math.isfinite(value):
            return "malformed"
        return {"k": int.from_bytes(data[2:4], "little"), "u" if name == "Control" else "y": value}
    if name == "Substitute":  # k bytes 2-3, u and u_next signed 16 bits at 0.001, bytes 4-5 and 6-7
        return {"k": int.from_bytes(data[2:4], "little"),
                "u": int.from_bytes(data[4:6], "little", signed=True) * 0.001,
                "u_next": int.from_bytes(data[6:8], "little", signed=True) * 0.001}
    # heartbeats: state byte 2 (value table), count bytes 3-4, rejected bytes 5-6, byte 7 reserved
    if data[7] or data[2] not in _HEARTBEAT_STATES:
        return "malformed"
    return {"state": data[2], "count": int.from_bytes(data[3:5], "little"),
            "rejected": int.from_bytes(data[5:7], "little")}


@settings(max_examples=400, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8), st.booleans(), st.booleans(), st.booleans())
def test_fuzz_decode_agrees_with_the_dbc_worked_out_by_hand(can_id, data, extended, flip_to_known, valid_crc):
    """Every frame decodes exactly as the DBC says or is rejected for the reason the DBC gives; with a valid CRC
    forged over random bytes (``valid_crc``) the checks behind the CRC are reached too."""
    codec = _SHARED
    if flip_to_known:
        can_id = sorted(_DBC_IDS)[can_id % len(_DBC_IDS)]
        extended = False
    if valid_crc and can_id in _DATA_IDS and len(data) == 8:
        fixed = bytearray(data)
        fixed[0] = crc8_autosar(bytes(fixed[1:]) + bytes([_DATA_IDS[can_id][fixed[1] & 0x0F]]))
        data = bytes(fixed)
    expected = expected_decode(can_id, extended, data)
    msg = can.Message(arbitration_id=can_id, is_extended_id=extended, data=data)
    try:
        decoded = codec.decode(msg)
    except FrameRejected as err:
        assert err.reason == expected, (hex(can_id), data.hex(), err)
        return
    assert decoded.name == _DBC_IDS[can_id] and decoded.signals == expected, (hex(can_id), data.hex())


def test_the_fuzz_oracle_reaches_every_outcome():
    """The hand-worked oracle is not vacuous: each outcome occurs for frames built to reach it."""
    good = bytes(FrameCodec().encode_payload(Measurement(k=7, y=0.5)).data)
    assert expected_decode(0x110, False, good) == {"k": 7, "y": 0.5}
    assert expected_decode(0x110, True, good) == "unknown_id"
    assert expected_decode(0x110, False, good[:7]) == "bad_dlc"
    assert expected_decode(0x100, False, good) == "crc_mismatch"
    reserved = bytearray(good)
    reserved[1] |= 0x10
    reserved[0] = crc8_autosar(bytes(reserved[1:]) + bytes([_DATA_IDS[0x110][reserved[1] & 0x0F]]))
    assert expected_decode(0x110, False, bytes(reserved)) == "malformed"


_SHARED = FrameCodec()


# ------------------------------------------------------------------------------------------------- freshness
def _frames(codec, ks, name="Control"):
    return [codec.encode(name, {"k": k, "u": 0.25}) for k in ks]


def _check_all(guard, codec, frames):
    out = []
    for f in frames:
        try:
            out.append(guard.check(codec.decode(f)))
        except FrameRejected as err:
            out.append(err.reason)
    return out


def test_guard_duplicate_stale_and_gaps():
    codec = FrameCodec()
    live = _frames(codec, [10, 11, 12, 15, 16])
    guard = SequenceGuard()
    assert _check_all(guard, codec, live) == [10, 11, 12, 15, 16]
    assert guard.lost["Control"] == 2  # 13 and 14 never came
    # replays of recorded frames: all older than the live stream
    assert _check_all(guard, codec, live) == ["stale", "stale", "stale", "stale", "duplicate"]
    assert guard.last("Control") == 16


def test_guard_repeated_counter():
    codec = FrameCodec()
    guard = SequenceGuard()
    a = codec.encode("Control", {"k": 1, "u": 0.0}, counter=4)
    b = codec.encode("Control", {"k": 2, "u": 0.0}, counter=4)  # new k, counter did not move
    assert _check_all(guard, codec, [a, b]) == [1, "repeated_counter"]


def test_guard_window_and_resync():
    codec = FrameCodec()
    guard = SequenceGuard(max_gap=15, resync_frames=2)
    first = _frames(codec, [100])
    assert _check_all(guard, codec, first) == [100]
    assert _check_all(guard, codec, _frames(codec, [115])) == [115]  # a gap of 15 is inside the window
    assert _check_all(guard, codec, _frames(codec, [200, 300])) == ["out_of_window", "out_of_window"]
    assert _check_all(guard, codec, _frames(codec, [301])) == [301]  # 300, 301: an unbroken run of 2 -> resync
    assert _check_all(guard, codec, _frames(codec, [302])) == [302]


def test_guard_unwraps_sixteen_bits():
    codec = FrameCodec()
    guard = SequenceGuard()
    assert _check_all(guard, codec, _frames(codec, [65534, 65535, 65536, 65537])) == [65534, 65535, 65536, 65537]
    assert _check_all(guard, codec, _frames(codec, [65535])) == ["stale"]


def test_guard_prime_rejects_replay_after_receiver_restart():
    codec = FrameCodec()
    recorded = _frames(codec, [40, 41])
    guard = SequenceGuard()
    guard.prime("Control", 45)  # restarted actuator: its clock says sample 45 is current
    assert _check_all(guard, codec, recorded) == ["stale", "stale"]
    assert _check_all(guard, codec, _frames(codec, [46])) == [46]


def test_receiver_counts_and_ignores_others():
    codec = FrameCodec()
    rx = Receiver(codec, messages=("Control",))
    assert rx.receive(codec.encode_payload(Measurement(k=1, y=0.0))) is None  # for the controller, not us
    c = codec.encode_payload(Control(k=1, u=2.0))
    assert rx.receive(c) == Control(1, 2.0)
    for msg in (c, can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(8))):
        with pytest.raises(FrameRejected):
            rx.receive(msg)
    assert rx.rejected == {"duplicate": 1, "crc_mismatch": 1} and rx.rejected_total == 2
    assert rx.accepted == {"Control": 1}


# ------------------------------------------------------------------------------------------------- quantiser
@settings(max_examples=300, deadline=None)
@given(st.floats(-3e38, 3e38, allow_nan=False))
def test_quantiser_equals_real_frame(value):
    q = quantiser("Measurement", "y")
    frame = _SHARED.encode("Measurement", {"k": 0, "y": value})
    assert q(value) == _SHARED.decode(frame).signals["y"]


def test_quantiser_known_values():
    q = quantiser("Control", "u")
    assert q(0.1) == 0.10000000149011612  # nearest float32 to 0.1
    assert q(1.0) == 1.0
    with pytest.raises(ValueError):
        q(math.inf)
    assert quantiser("Measurement", "k")(65537) == 1
    assert quantiser("SensorHeartbeat", "rejected")(12.4) == 12
    with pytest.raises(ValueError):
        quantiser("SensorHeartbeat", "rejected")(70000)


# ------------------------------------------------------------------------------------------------- cantools CLI
def test_cantools_decode_reads_candump_lines():
    codec = FrameCodec()
    msg = codec.encode_payload(Measurement(k=5, y=1.5))
    line = f"(1700000000.123456) vcan0 {msg.arbitration_id:03X}#{bytes(msg.data).hex().upper()}\n"
    out = subprocess.run([sys.executable, "-m", "cantools", "decode", str(DBC_PATH)], input=line,
                         capture_output=True, text=True, timeout=60, check=True).stdout
    assert "Measurement(" in out and "k: 5" in out and "y: 1.5" in out


def test_bad_dbc_is_one_input_error(tmp_path):
    bad = tmp_path / "bad.dbc"
    bad.write_text(DBC_PATH.read_text().replace(
        '"0x20 0x21 0x22 0x23 0x24 0x25 0x26 0x27 0x28 0x29 0x2A 0x2B 0x2C 0x2D 0x2E 0x2F"', '"0x20 0x21"'))
    with pytest.raises(InputError, match=r"bad\.dbc: message Control: attribute E2EDataIDs"):
        FrameCodec(bad)
    garbage = tmp_path / "garbage.dbc"
    garbage.write_text("BO_ this is not a dbc\n")
    with pytest.raises(InputError, match="garbage.dbc"):
        FrameCodec(garbage)
    with pytest.raises(InputError, match="not found"):
        FrameCodec(tmp_path / "missing.dbc")


# -- the plain-packing path (issue 26) against cantools' own -------------------------------------------------------

def _cantools_only() -> FrameCodec:
    """A codec that encodes and decodes every message through cantools and crccheck (the plain layouts off)."""
    codec = FrameCodec()
    for comp in codec._by_name.values():
        comp.plain = None
    return codec


def test_the_plain_layout_covers_the_loops_frames_and_only_plain_ones():
    plain = {name for name, comp in FrameCodec()._by_name.items() if comp.plain is not None}
    # Measurement and Control are the loop's critical path; scaled (Actuated, Substitute) and value-table
    # (heartbeats' state) messages stay with cantools
    assert {"Measurement", "Control"} <= plain
    assert not plain & {"Actuated", "Substitute", "SensorHeartbeat", "ControllerHeartbeat"}


_floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(width=32),
                    st.sampled_from([0.0, -0.0, 5e-324, -1.4e-45, 3.4028234663852886e38, 3.4028235677973366e38,
                                     -3.4028236e38, 1e39]))


@settings(max_examples=400, deadline=None)
@given(message=st.sampled_from(["Measurement", "Control"]), k=st.integers(-5, 200_000),
       value=_floats, counter=st.integers(0, 40))
def test_plain_encode_gives_cantools_bytes_or_its_error(message, k, value, counter):
    field = "y" if message == "Measurement" else "u"
    results = []
    for codec in (FrameCodec(), _cantools_only()):
        try:
            results.append(bytes(codec.encode(message, {"k": k, field: value}, counter=counter).data))
        except ValueError:
            results.append("ValueError")
    assert results[0] == results[1]


@settings(max_examples=400, deadline=None)
@given(message=st.sampled_from(["Measurement", "Control", "Interference"]), payload=st.binary(min_size=8, max_size=8),
       fix_crc=st.booleans())
def test_plain_decode_gives_cantools_values_or_its_rejection(message, payload, fix_crc):
    ref = _cantools_only()
    spec = ref.spec(message)
    data = bytearray(payload)
    if fix_crc and spec.e2e_data_ids is not None:  # a valid CRC, so the checks after it are reached too
        from cantools.autosar.end_to_end import apply_profile2_crc

        data = apply_profile2_crc(bytes(data), ref._by_name[message].message)
    msg = can.Message(arbitration_id=spec.frame_id, is_extended_id=spec.is_extended, dlc=8, data=bytes(data))
    results = []
    for codec in (FrameCodec(), ref):
        try:
            d = codec.decode(msg)
            results.append((d.name, {n: (type(v), v if v == v else "nan") for n, v in d.signals.items()},
                            d.counter, d.seq))
        except FrameRejected as err:
            results.append(err.reason)
    assert results[0] == results[1]


def test_plain_crc_table_matches_the_independent_crc():
    from canloop.busconf.codec import _crc8, _crc8_autosar_table

    table, init, xor = _crc8_autosar_table()
    for data in (b"123456789", b"", b"\x00" * 8, bytes(range(256))):
        assert _crc8(data, table, init, xor) == crc8_autosar(data)


# ------------------------------------------------------------------------------------------------- the DBC's facts
def test_the_shipped_facts_are_what_cantools_reads_of_the_shipped_dbc():
    """``canloop.dbc.facts.json`` (what the virtual-time engines read of the DBC without cantools) holds the
    shipped DBC's SHA-256 and every message's spec and signals as cantools reads them now. After an edit of the
    DBC: ``python -c "from canloop.busconf.codec import write_facts; write_facts()"``."""
    import json

    from canloop.busconf.codec import FACTS_PATH, DbcFacts, dbc_sha256

    doc = json.loads(FACTS_PATH.read_text())
    assert doc["dbc_sha256"] == dbc_sha256(DBC_PATH)
    read = FrameCodec().facts
    assert doc["messages"] == json.loads(json.dumps(read.to_json()))
    back = DbcFacts.from_json(doc["messages"], "shipped")
    assert all(back.spec(m) == read.spec(m) for m in read.messages)


def _cantools_quantised(ref: FrameCodec, message: str, signal: str, value: float):
    """The frame's rounding by cantools' own conversion (raw = conversion.numeric_scaled_to_raw, back by scale and
    offset), or the ValueError's class when the frame cannot carry it."""
    sig = ref._by_name[message].message.get_signal_by_name(signal)
    if sig.is_float:
        fmt = "<f" if sig.length == 32 else "<d"
        if not math.isfinite(value) or not sig.minimum <= value <= sig.maximum:
            return ValueError
        try:
            return struct.unpack(fmt, struct.pack(fmt, value))[0]
        except OverflowError:
            return ValueError
    if signal == ref.spec(message).seq_signal:
        return int(round(value)) % ref.spec(message).seq_modulus
    if not math.isfinite(value):
        return ValueError
    try:
        physical = sig.conversion.numeric_scaled_to_raw(value) * sig.scale + sig.offset
    except OverflowError:  # a raw value beyond any integer: the frame cannot carry it
        return ValueError
    return physical if sig.minimum <= physical <= sig.maximum else ValueError


@settings(max_examples=200, deadline=None)
@given(st.sampled_from([(m, s) for m in ("Measurement", "Control", "Actuated", "Substitute", "SensorHeartbeat")
                        for s in FrameCodec().spec(m).signals]),
       st.one_of(st.floats(allow_nan=False), st.floats(-40.0, 40.0), st.integers(-70000, 70000).map(float),
                 st.integers(0, 4_300_000_000).map(lambda i: i * 1e-6)))
@example(("Actuated", "delay_s"), 1.797693134862316e302)  # finite, but its raw value over 1e-6 is not
def test_the_facts_quantiser_rounds_as_cantools_conversions(message_signal, value):
    """Every payload signal of the loop's frames (floats, the sequence index, the reported delay's micro-seconds,
    the substitute's milli-units, a heartbeat's counts): the same value, bit for bit, or a refusal where cantools
    refuses (a raw value cantools cannot round, beyond any integer, is a ValueError here: the frame cannot carry
    it, as a value outside the DBC range)."""
    from canloop.busconf.codec import default_facts

    message, signal = message_signal
    assume(math.isfinite(value) or signal != _SHARED.spec(message).seq_signal)  # an index is a number
    expected = _cantools_quantised(_SHARED, message, signal, value)
    try:
        got = default_facts().quantiser(message, signal)(value)
    except ValueError:
        got = ValueError
    assert got == expected and type(got) is type(expected), (message, signal, value)
    if isinstance(got, float) and got == 0.0:
        assert math.copysign(1.0, got) == math.copysign(1.0, expected)


def test_facts_not_made_from_this_dbc_are_read_from_the_dbc(tmp_path, monkeypatch):
    """A facts file whose hash is not the DBC's (the DBC edited, the file not written again) is not used."""
    import json

    from canloop.busconf import codec as codec_mod

    stale = json.loads(codec_mod.FACTS_PATH.read_text())
    stale["dbc_sha256"] = "0" * 64
    stale["messages"]["Control"]["spec"]["dlc"] = 3
    path = tmp_path / "facts.json"
    path.write_text(json.dumps(stale))
    monkeypatch.setattr(codec_mod, "FACTS_PATH", path)
    codec_mod.default_facts.cache_clear()
    try:
        assert codec_mod.default_facts().spec("Control").dlc == 8
    finally:
        codec_mod.default_facts.cache_clear()


def test_a_diagnosis_and_a_simulation_run_without_cantools(tmp_path):
    """What they read of the DBC comes from the facts: cantools and python-can are not imported (a frame is
    encoded only where the run has bus faults)."""
    from canloop.diagnosis.cases import draw_case

    path = tmp_path / "rec.csv"
    draw_case(31990, "gain_mismatch", "closed", duration_s=20.0).write_csv(path)
    code = ("import sys; from canloop.cli.app import main; "
            f"assert main(['diagnose', {str(path)!r}, '--json']) == 0; "
            "assert main(['sim', '--delay', 'ref', '--duration', '8']) == 0; "
            "bad = sorted({m.split('.')[0] for m in sys.modules} & {'cantools', 'can'}); "
            "assert not bad, bad")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
