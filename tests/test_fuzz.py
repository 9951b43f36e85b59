"""Fuzzing (hypothesis, bounded so the suite stays fast) of what reads bytes a user or a bus hands canloop:
the frame decoder and receive path, the CSV readers (delay traces, diagnose's measured data) and the MCAP
reader behind ``canloop replay``. The rule everywhere: a result, or the one documented error type
(:class:`FrameRejected` for frames, :class:`InputError` for files), never anything else; and what matters behind
it: a rejected frame is counted once and never reaches the plant (the real actuator node writes only the values of
Control frames it accepted, in sample order), and a damaged recording yields only values the recording held."""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from canloop.busconf.codec import FrameRejected, Receiver, default_codec
from canloop.errors import InputError
from canloop.busconf.messages import Control, Measurement
from harness import ActuatorNode

FAST = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FILES = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

codec = default_codec()
SPECS = {name: codec.spec(name) for name in codec.messages}
KNOWN_IDS = sorted({s.frame_id for s in SPECS.values()})


@st.composite
def can_messages(draw):
    extended = draw(st.booleans())
    if draw(st.booleans()):
        ident = draw(st.sampled_from(KNOWN_IDS))  # mostly the DBC's identifiers: the interesting ones
    else:
        ident = draw(st.integers(0, (1 << 29) - 1 if extended else 0x7FF))
    data = draw(st.binary(min_size=0, max_size=8))
    dlc = draw(st.one_of(st.just(len(data)), st.integers(0, 15)))
    kind = draw(st.sampled_from(["data", "data", "data", "remote", "error", "fd"]))
    return can.Message(arbitration_id=ident, is_extended_id=extended, dlc=dlc, data=data,
                       is_remote_frame=kind == "remote", is_error_frame=kind == "error", is_fd=kind == "fd",
                       check=False)


float32 = st.floats(width=32, allow_nan=False, allow_infinity=False)


def actuator_node():
    """The real actuator node (tests/harness.py), sharing this module's codec."""
    node = ActuatorNode(codec=codec)
    return node.driver, node.clock, node.plant


@FAST
@given(st.lists(can_messages(), min_size=1, max_size=20))
def test_decoder_and_receiver_reject_count_and_apply_nothing_bad(messages):
    """Whatever arrives: a frame the decoder rejects is rejected by the receive path for the same reason and
    counted once; the actuator node writes to the plant exactly the u of the Control frames its receiver accepted,
    in their order, and nothing else."""
    receiver = Receiver(messages=("Control", "Measurement"))
    raised = 0
    for msg in messages:
        try:
            decoded = codec.decode(msg)
        except FrameRejected as err:
            decode_reason = err.reason
            assert err.reason in ("unknown_id", "bad_dlc", "crc_mismatch", "malformed")
        else:
            decode_reason = None
            spec = SPECS[decoded.name]
            assert msg.arbitration_id == spec.frame_id and len(msg.data) == spec.dlc
            for value in decoded.signals.values():
                assert math.isfinite(value)
        before = receiver.rejected_total
        try:
            receiver.receive(msg)
        except FrameRejected as err:
            raised += 1
            assert decode_reason is None or err.reason == decode_reason
            assert receiver.rejected_total == before + 1 and receiver.rejected[err.reason] >= 1
        else:
            assert decode_reason is None  # what the decoder rejects never gets through the receive path
    assert receiver.rejected_total == raised

    node, clock, plant = actuator_node()
    accepted = []
    for i, msg in enumerate(messages):
        clock.t = max(clock.t, 0.001 * i)
        before = node.receiver.accepted["Control"]
        node.handle_frame(msg)
        if node.receiver.accepted["Control"] > before:
            accepted.append((node.actuator.last_scheduled_k, codec.decode(msg).signals["u"]))
        while node.pending:  # actuate what is due (the driver's run loop does this at each due instant)
            node.actuate_due()
    assert node.receiver.rejected_total == sum(node.rejected.values())
    assert set(plant.writes) <= set(accepted)  # only values of accepted Control frames reach the plant
    assert [k for k, _ in plant.writes] == sorted({k for k, _ in plant.writes})  # in strict sample order


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 65535), float32, st.integers(0, 15), st.data())
def test_a_valid_control_frame_among_fuzz_is_the_only_value_applied(k, u, counter, data):
    """A valid Control frame hidden in fuzzed traffic: the actuator node writes its u, once, and nothing else."""
    junk = data.draw(st.lists(can_messages(), max_size=10))
    junk = [m for m in junk if not _decodes_as_control(m)]
    good = codec.encode("Control", {"k": k, "u": u}, counter=counter)
    node, clock, plant = actuator_node()
    position = data.draw(st.integers(0, len(junk)))
    for msg in junk[:position] + [good] + junk[position:]:
        node.handle_frame(msg)
        while node.pending:
            node.actuate_due()
    assert plant.writes == [(k, u)]
    assert node.receiver.rejected_total == sum(
        1 for m in junk if _rejected(m)), "every junk frame the decoder refuses is counted"


def _decodes_as_control(msg) -> bool:
    try:
        return codec.decode(msg).name == "Control"
    except FrameRejected:
        return False


def _rejected(msg) -> bool:
    try:
        codec.decode(msg)
    except FrameRejected:
        return True
    return False


@FAST
@given(st.integers(0, 10**6), float32, st.integers(0, 15), st.sampled_from([Control, Measurement]))
def test_round_trip_of_every_valid_frame(k, value, counter, kind):
    msg = codec.encode(kind.__name__, {"k": k, ("u" if kind is Control else "y"): value}, counter=counter)
    decoded = codec.decode(msg)
    assert decoded.seq == k % 65536 and decoded.counter == counter
    assert decoded.signals["u" if kind is Control else "y"] == value


@FAST
@given(st.integers(0, 65535), float32, st.integers(0, 15), st.integers(0, 7), st.integers(1, 255))
def test_any_one_corrupted_byte_is_rejected(k, u, counter, where, flip):
    """CRC-8/AUTOSAR detects every error burst of at most 8 bits: one corrupted byte never gets through."""
    msg = codec.encode("Control", {"k": k, "u": u}, counter=counter)
    data = bytearray(msg.data)
    data[where] ^= flip
    bad = can.Message(arbitration_id=msg.arbitration_id, dlc=8, data=bytes(data), is_extended_id=False)
    with pytest.raises(FrameRejected) as err:
        codec.decode(bad)
    assert err.value.reason == "crc_mismatch"


@FAST
@given(st.lists(st.integers(0, 65535), min_size=2, max_size=30))
def test_guard_never_accepts_an_index_twice_or_backwards(ks):
    """Whatever order and repetition of (validly protected) frames arrives, the accepted indices strictly rise."""
    receiver = Receiver(messages=("Control",))
    accepted = []
    for i, k in enumerate(ks):
        msg = codec.encode("Control", {"k": k, "u": 0.5}, counter=i % 16)
        try:
            c = receiver.receive(msg)
        except FrameRejected:
            continue
        accepted.append(c.k)
    assert all(b > a for a, b in zip(accepted, accepted[1:]))


# --- CSV readers -------------------------------------------------------------------------------------------------

csv_cells = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-5, 5).map(str),
    st.sampled_from(["", " ", "y", "t", "u", "r", "t_act", "nan", "1e400", "-0", "0x10", "1,5", '"', "#"]),
    st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=6),
)
csv_text = st.lists(st.lists(csv_cells, min_size=1, max_size=5).map(",".join), max_size=12).map("\n".join)


def _write(text: str | bytes, suffix: str) -> Path:
    fd, name = tempfile.mkstemp(suffix=suffix)
    with os.fdopen(fd, "wb") as f:
        f.write(text.encode("utf-8", "surrogatepass") if isinstance(text, str) else text)
    return Path(name)


@FILES
@given(st.one_of(csv_text, st.lists(st.floats(0, 2), min_size=1, max_size=20).map(
    lambda v: "\n".join(map(repr, v)))))
def test_delay_file_reader(text):
    from canloop.config.delays import parse_delay

    path = _write(text, ".csv")
    try:
        seq = parse_delay(f"file:{path}")
    except InputError as err:
        assert str(path) in str(err) and "\n" not in str(err)
    else:
        values = seq.values(50)
        assert values.size == 50 and all(math.isfinite(v) and v >= 0 for v in values)
    finally:
        path.unlink()


@st.composite
def measured_csv(draw):
    """Mostly well-formed t,y,u[,r,t_act] files with a few cells or lines broken."""
    columns = draw(st.permutations(["t", "y", "u"] + draw(st.sampled_from([[], ["r"], ["t_act"], ["r", "t_act"]]))))
    n = draw(st.integers(0, 80))
    h = 0.33
    rows = [",".join(columns)]
    for k in range(n):
        values = {"t": k * h, "y": math.sin(k / 5), "u": math.cos(k / 7), "r": 1.0, "t_act": k * h + 0.1}
        rows.append(",".join(repr(values[c]) for c in columns))
    for _ in range(draw(st.integers(0, 3))):
        if len(rows) > 1:
            i = draw(st.integers(0, len(rows) - 1))
            rows[i] = draw(csv_cells) if draw(st.booleans()) else rows[i].replace(",", ",,", 1)
    return "\n".join(rows)


@FILES
@given(st.one_of(measured_csv(), csv_text))
def test_diagnose_csv_reader(text):
    from canloop.diagnosis import data as diagnose_data
    path = _write(text, ".csv")
    try:
        record = diagnose_data.read_measured(path)
    except InputError as err:
        assert "\n" not in str(err)
    else:
        import numpy as np

        assert np.all(np.isfinite(record.t)) and np.all(np.diff(record.t) > 0)
    finally:
        path.unlink()


# --- MCAP reader (canloop replay) -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recording_bytes(tmp_path_factory) -> bytes:
    from canloop.config.experiment import ExperimentConfig
    from canloop.recording.mcapfile import record_trace
    from canloop.sim.loop import simulate

    path = tmp_path_factory.mktemp("fuzz") / "good.mcap"
    record_trace(simulate(ExperimentConfig(model=1, delay="rd75", seed=2, duration_s=10.0)), path)
    return path.read_bytes()


_ORIGINAL: dict = {}


def _original_samples(data: bytes) -> dict:
    """The undamaged recording's samples by k (read once)."""
    from canloop.recording.mcapfile import read_recording

    if not _ORIGINAL:
        path = _write(data, ".mcap")
        try:
            _ORIGINAL.update({s["k"]: s for s in read_recording(path).samples})
        finally:
            path.unlink()
    return _ORIGINAL


@st.composite
def mutations(draw, size):
    ops = draw(st.lists(st.tuples(st.sampled_from(["flip", "cut", "insert", "zero"]), st.integers(0, size - 1),
                                  st.integers(1, 255)), min_size=1, max_size=4))
    return ops


def _mutate(data: bytes, ops) -> bytes:
    out = bytearray(data)
    for op, at, value in ops:
        at = min(at, max(len(out) - 1, 0))
        if op == "flip" and out:
            out[at] ^= value
        elif op == "cut":
            del out[at:]
        elif op == "insert":
            out[at:at] = bytes([value]) * (value % 13 + 1)
        elif op == "zero" and out:
            out[at:at + 8] = bytes(len(out[at:at + 8]))
    return bytes(out)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mcap_reader_and_replay_never_crash(recording_bytes, data, capsys):
    from canloop.cli.app import main
    from canloop.recording.mcapfile import read_recording

    ops = data.draw(mutations(len(recording_bytes)))
    path = _write(_mutate(recording_bytes, ops), ".mcap")
    try:
        try:
            rec = read_recording(path)
        except InputError as err:
            assert str(path) in str(err)
        else:
            # what a damaged file yields is the recording's own data, never a value it did not hold
            # (chunks are CRC-checked; reading stops at the first bad record)
            original = _original_samples(recording_bytes)
            for sample in rec.samples:
                assert isinstance(sample["k"], int) and sample["k"] in original
                assert {key: v for key, v in sample.items() if v is not None}.items() <= original[sample["k"]].items()
        code = main(["replay", str(path), "--json"])
        captured = capsys.readouterr()
        assert code in (0, 2), captured.err
        if code == 2:
            assert captured.err.count("\n") == 1
    finally:
        path.unlink()


def test_mcap_mutations_do_reach_the_error_path(recording_bytes, tmp_path):
    """The fuzzer's mutations are not all harmless: a zeroed header is refused, a cut file is partly recovered."""
    from canloop.recording.mcapfile import read_recording

    zeroed = tmp_path / "z.mcap"
    zeroed.write_bytes(_mutate(recording_bytes, [("zero", 0, 1)]))
    with pytest.raises(InputError):
        read_recording(zeroed)
    cut = tmp_path / "c.mcap"
    cut.write_bytes(_mutate(recording_bytes, [("cut", len(recording_bytes) // 2, 1)]))
    rec = read_recording(cut)
    assert rec.recovered["complete"] is False
    # what was recovered is the first part of the recording, value for value
    full = _original_samples(recording_bytes)
    assert 0 < len(rec.samples) < len(full)
    assert [s["k"] for s in rec.samples] == sorted(full)[:len(rec.samples)]
    for sample in rec.samples:
        assert {key: v for key, v in sample.items() if v is not None}.items() <= full[sample["k"]].items()
