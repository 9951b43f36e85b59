"""Frames of canloop's control network, encoded and checked exactly as busconf/canloop.dbc lays them out.

The DBC is the single source of truth for identifiers, byte layouts, transmitters and end-to-end (E2E) protection;
this module only reads it (with cantools) and applies it. Nothing here writes a byte offset by hand.

End-to-end protection (AUTOSAR E2E profile 2, as ``cantools.autosar.end_to_end`` implements it)
    Byte 0 is a CRC-8/AUTOSAR over bytes 1..7 followed by a data ID, byte 1's low nibble a 4-bit alive counter.
    The data ID is ``E2EDataIDs[counter]`` (16 per message), so the same payload under another message's
    identifier, or with another counter, fails the check. cantools reads E2E data IDs only from ARXML (its DBC
    reader has no such notion), so the DBC carries them as the message attribute ``E2EDataIDs`` and this module
    attaches them to each cantools message (``message.autosar.e2e``) before calling cantools'
    ``apply_profile2_crc``/``check_profile2_crc``. The sender fills the counter (+1 mod 16 per frame of that
    message) and the CRC itself: callers never pass ``crc`` or ``counter``.

What :meth:`FrameCodec.decode` rejects (:class:`FrameRejected`, ``reason`` is one of these strings)
    ``unknown_id``    identifier (with its 11/29-bit format) not in the DBC;
    ``bad_dlc``       data length differs from the DBC's (all canloop frames are 8 bytes);
    ``crc_mismatch``  E2E CRC wrong: corrupted bytes, a foreign or forged payload, or a payload of another message;
    ``malformed``     remote/error/CAN FD frame, reserved bits set, a value outside its DBC range or value table,
                      a float that is NaN or infinite.

Freshness (:class:`SequenceGuard`, the receiver side; reasons ``duplicate``, ``stale``, ``repeated_counter``,
``out_of_window``)
    Each protected message names its sequence signal in the DBC attribute ``SequenceSignal`` (``k`` for
    Measurement and Control, ``count`` for heartbeats), carried modulo M = 2**16. For every message the guard
    keeps the last accepted index k_last (unwrapped) and alive counter c_last. For a frame with index k and
    counter c, dk = (k - k_last) mod M and dc = (c - c_last) mod 16:

    * the first frame of a message (no state) is accepted (AUTOSAR's "initial" status); :meth:`SequenceGuard.prime`
      gives a restarted receiver a floor instead (e.g. the sample index its own clock says is current);
    * dk = 0: ``duplicate`` (the same sample again: a duplicated or replayed frame);
    * dk >= M/2: ``stale`` (older than what was applied: a replay or a frame overtaken by a newer one);
    * dc = 0 while dk > 0: ``repeated_counter`` (a new index with a counter that did not move: not what a
      sender that increments per frame produces);
    * dk > max_gap (default 15, AUTOSAR's largest MaxDeltaCounter): ``out_of_window``, unless it is the
      ``resync_frames``-th (default 2) frame of an unbroken run (each +1 in k and +1 in c over the previous
      rejected one): then the guard resynchronises onto it (a sender that came back after a long gap);
    * otherwise accepted; dk - 1 samples were lost in between (counted in ``lost``).

    Replays of recorded frames are always older than the live stream, hence ``stale`` or ``duplicate``; a run of
    consecutive stale frames never resynchronises. A sender restarting must therefore continue its index (the
    sensor derives k from the absolute sampling schedule, the controller echoes the measurement's k), never
    restart it at 0. The 16-bit index is unwrapped: the guard returns the full k.

Mapping to the nodes' dataclasses (canloop.busconf.messages)
    ``encode_payload(Measurement(k, y))`` / ``encode_payload(Control(k, u))`` / ``encode_payload(Heartbeat(...))``
    pick the message by the object's type (the DBC message of the same name; heartbeats by ``node``), and
    ``to_payload(decoded, seq=k_full)`` builds the dataclass back. :class:`Receiver` chains decode, guard and
    ``to_payload`` and counts every rejection by reason.

Plain packing (the node processes' hot path, issue 26)
    cantools encodes and decodes through its generic signal machinery and the E2E CRC through crccheck's
    pure-Python loop: 30 us a frame hot, about 100 us in a node process between samples (cold caches). For a
    message whose cantools encoding is plain bit packing (every signal Intel order, no value table, physical =
    raw, integers and IEEE floats: Measurement and Control), :class:`_PlainLayout` packs and unpacks the same
    bits from the same DBC signal definitions (start bit, length, signedness, float) with one integer, and the
    CRC-8/AUTOSAR comes from a 256-entry table built once from crccheck's own ``Crc8Autosar`` (its public
    ``process``/``value``/``final``) and checked against it on its check string. Same bytes, same decoded values,
    same rejections (``tests/test_codec.py`` holds the two paths equal on random frames); the other messages go
    through cantools as before.

Quantisation without bytes
    :meth:`FrameCodec.quantiser` returns the function that rounds a physical value exactly as the frame does
    (IEEE single precision for ``y`` and ``u``, integer raw values with the DBC's scale/offset otherwise), so the
    virtual-time simulation applies the same rounding as real frames without encoding them.

Facts without cantools
    What the virtual-time engines read of the DBC (the messages' specs, the signals' types, conversions, scales and
    ranges: :class:`DbcFacts`, which the quantisers are made from) is kept beside it in ``canloop.dbc.facts.json``
    with the DBC's SHA-256 (:func:`write_facts`). :func:`default_facts` reads it back when the hash is the DBC's,
    else reads the DBC with cantools, so a simulation without bus faults imports neither cantools nor python-can.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from functools import lru_cache
from pathlib import Path
from typing import Any

from canloop.busconf import DBC_PATH  # the shipped file, found through canloop.shipped
from canloop.busconf.messages import Actuated, Control, Heartbeat, Measurement, Substitute
from canloop.errors import InputError

#: Every reason a frame can be refused, in the order a receiver checks them.
REASONS = (
    "unknown_id",
    "bad_dlc",
    "crc_mismatch",
    "malformed",
    "duplicate",
    "stale",
    "repeated_counter",
    "out_of_window",
)

E2E_PROFILE_2 = "AUTOSAR_P02"
_COUNTER_MODULUS = 16  # profile 2's 4-bit alive counter
_CRC_SIGNAL = "crc"
_COUNTER_SIGNAL = "counter"


class FrameRejected(Exception):
    """A frame that must not be applied. ``reason`` is one of :data:`REASONS`; ``str(err)`` says why."""

    def __init__(self, reason: str, detail: str = "") -> None:
        assert reason in REASONS, reason
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


@dataclasses.dataclass(frozen=True, slots=True)
class Decoded:
    """A frame that passed the DBC and E2E checks. ``signals`` holds physical values, without crc/counter.

    ``seq`` is the sequence signal's raw (wrapped) value, ``None`` for messages without one.
    """

    name: str
    signals: dict[str, float | int]
    counter: int | None
    seq: int | None
    can_id: int
    timestamp: float


@dataclasses.dataclass(frozen=True, slots=True)
class MessageSpec:
    """What the DBC says about one message (read-only facts the sim and the nodes need)."""

    name: str
    frame_id: int
    is_extended: bool
    dlc: int
    sender: str | None
    cycle_time_s: float | None
    e2e_data_ids: tuple[int, ...] | None
    seq_signal: str | None
    seq_modulus: int | None
    signals: tuple[str, ...]  # payload signals (without crc/counter), in DBC order


class _Compiled:
    """Per-message data prepared once at load: cantools message, masks, float signals, value tables."""

    __slots__ = ("spec", "message", "reserved_mask", "float_signals", "choices", "ranges", "plain")

    def __init__(self, spec: MessageSpec, message: Any, reserved_mask: int, float_signals: tuple[str, ...],
                 choices: dict[str, frozenset[int]], ranges: dict[str, tuple[float | None, float | None]],
                 plain: "_PlainLayout | None" = None) -> None:
        self.spec = spec
        self.message = message
        self.reserved_mask = reserved_mask
        self.float_signals = float_signals
        self.choices = choices
        self.ranges = ranges
        self.plain = plain


@lru_cache(maxsize=None)
def _crc8_autosar_table() -> tuple[tuple[int, ...], int, int] | None:
    """(table, initial register, final xor) of CRC-8/AUTOSAR as crccheck's ``Crc8Autosar`` computes it, read through
    its public API (the register after one byte from 0 is table[byte]; init and xor from a fresh instance), or None
    when the table does not reproduce crccheck's CRC of its check string (a reflected variant: cantools' path)."""
    from crccheck.crc import Crc8Autosar

    table = tuple(Crc8Autosar(0).process([i]).value() for i in range(256))
    fresh = Crc8Autosar()
    init, xor = fresh.value(), fresh.final() ^ fresh.value()
    check = b"123456789\x00\xff\x5a"
    if _crc8(check, table, init, xor) != Crc8Autosar.calc(check):
        return None
    return table, init, xor


def _crc8(data: bytes, table: tuple[int, ...], init: int, xor: int) -> int:
    crc = init
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ xor


class _PlainLayout:
    """One message's bits as cantools lays them out, for a message whose encoding is plain bit packing (module
    docstring: Intel order, no value table, no scaling, no multiplexing), read from its cantools signals. The
    range checks are cantools' strict ones (a signal's DBC minimum and maximum, with its 1e-6 allowance)."""

    __slots__ = ("name", "length", "signals", "floats", "ints", "data_ids", "crc")

    def __init__(self, message: Any, data_ids: tuple[int, ...] | None, crc: tuple[tuple[int, ...], int, int]) -> None:
        self.name = message.name
        self.length = message.length
        self.data_ids = data_ids
        self.crc = crc
        floats, ints = [], []
        for sig in message.signals:
            lo = None if sig.minimum is None else sig.minimum - 1e-6
            hi = None if sig.maximum is None else sig.maximum + 1e-6
            if sig.is_float:
                floats.append((sig.name, sig.start, struct.Struct("<f" if sig.length == 32 else "<d"),
                               struct.Struct("<I" if sig.length == 32 else "<Q"), lo, hi))
            else:
                ints.append((sig.name, sig.start, (1 << sig.length) - 1, sig.length if sig.is_signed else 0, lo, hi))
        self.floats, self.ints = tuple(floats), tuple(ints)
        self.signals = frozenset(s.name for s in message.signals)

    @classmethod
    def of(cls, message: Any, data_ids: tuple[int, ...] | None) -> "_PlainLayout | None":
        """The layout, or None when cantools' encoding of ``message`` is more than plain bit packing."""
        if message.is_container or message.length > 8:
            return None
        for sig in message.signals:
            if (sig.byte_order != "little_endian" or sig.choices or sig.scale != 1 or sig.offset != 0
                    or (sig.is_float and sig.length not in (32, 64)) or sig.is_multiplexer
                    or sig.multiplexer_ids is not None):
                return None
        crc = _crc8_autosar_table()
        if data_ids is not None and crc is None:
            return None
        return cls(message, data_ids, crc)

    def pack(self, values: Mapping[str, Any]) -> bytes:
        """The payload of ``values`` (every signal, crc 0 and the counter among them), CRC applied; ValueError as
        cantools' strict encode raises it (a value out of its range, an integer that does not fit)."""
        word = 0
        for name, start, fmt, bits, lo, hi in self.floats:
            v = values[name]
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                raise ValueError(f"{self.name}.{name} = {v!r} outside its DBC range")
            try:
                word |= bits.unpack(fmt.pack(v))[0] << start
            except (OverflowError, struct.error) as err:
                raise ValueError(f"{self.name}.{name} = {v!r}: {err}") from None
        for name, start, mask, signed, lo, hi in self.ints:
            v = values[name]
            if type(v) is not int:
                if not isinstance(v, (int, float)) or isinstance(v, bool):
                    raise ValueError(f"{self.name}.{name} = {v!r} is not a number")
                v = round(v)  # cantools' raw value of an unscaled integer signal
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                raise ValueError(f"{self.name}.{name} = {v!r} outside its DBC range")
            if (v & ~mask if not signed else (v + (1 << (signed - 1))) & ~mask):
                raise ValueError(f"{self.name}.{name} = {v!r} does not fit {mask.bit_length()} bits")
            word |= (v & mask) << start
        data = bytearray(word.to_bytes(self.length, "little"))
        if self.data_ids is not None:
            table, init, xor = self.crc
            data[0] = _crc8(bytes(data[1:]) + bytes((self.data_ids[data[1] & 0x0F],)), table, init, xor)
        return bytes(data)

    def crc_ok(self, data: bytes) -> bool:
        """E2E profile 2's check (cantools' ``check_profile2_crc``): byte 0 against the CRC of bytes 1.. and the
        data ID of the counter in byte 1."""
        table, init, xor = self.crc
        return data[0] == _crc8(data[1:] + bytes((self.data_ids[data[1] & 0x0F],)), table, init, xor)

    def unpack(self, data: bytes) -> dict[str, float | int]:
        """The signals of payload ``data`` as cantools decodes them (scaling on, no value tables)."""
        word = int.from_bytes(data, "little")
        values: dict[str, float | int] = {}
        for name, start, mask, signed, _lo, _hi in self.ints:
            v = (word >> start) & mask
            if signed and v >> (signed - 1):
                v -= 1 << signed
            values[name] = v
        for name, start, fmt, bits, _lo, _hi in self.floats:
            values[name] = fmt.unpack(bits.pack((word >> start) & ((1 << (8 * bits.size)) - 1)))[0]
        return values


def _attribute(owner: Any, name: str) -> Any:
    attrs = getattr(owner.dbc, "attributes", None) if owner.dbc is not None else None
    if not attrs or name not in attrs:
        return None
    return attrs[name].value


def _signal_mask(signal: Any, where: str) -> int:
    if signal.byte_order != "little_endian":
        raise InputError(f"{where}: signal {signal.name} is big-endian; canloop's DBC uses Intel byte order only")
    return ((1 << signal.length) - 1) << signal.start


class FrameCodec:
    """Encodes and decodes canloop's frames from the DBC, loaded once.

    One codec per transmitting node: it holds the per-message alive counters. Decoding is stateless (the
    stateful freshness check is :class:`SequenceGuard`).
    """

    def __init__(self, dbc_path: str | Path = DBC_PATH) -> None:
        import cantools
        from cantools.database.can.formats.arxml.end_to_end_properties import AutosarEnd2EndProperties
        from cantools.database.can.formats.arxml.message_specifics import AutosarMessageSpecifics

        self.dbc_path = Path(dbc_path)
        try:
            db = cantools.database.load_file(str(self.dbc_path), database_format="dbc", strict=True)
        except FileNotFoundError:
            raise InputError(f"{self.dbc_path}: DBC file not found") from None
        except Exception as err:  # cantools raises many types for a bad file; all are the user's input
            first = str(err).splitlines()[0] if str(err) else type(err).__name__
            raise InputError(f"{self.dbc_path}: not a valid DBC file ({first})") from None
        self.db = db
        self._by_name: dict[str, _Compiled] = {}
        self._by_id: dict[tuple[int, bool], _Compiled] = {}
        for message in db.messages:
            where = f"{self.dbc_path}: message {message.name}"
            profile = _attribute(message, "E2EProfile") or ""
            data_ids: tuple[int, ...] | None = None
            names = [s.name for s in message.signals]
            if profile:
                if profile != E2E_PROFILE_2:
                    raise InputError(f"{where}: E2EProfile {profile!r} is not supported (accepted: {E2E_PROFILE_2})")
                data_ids = self._parse_data_ids(_attribute(message, "E2EDataIDs"), where)
                crc = message.get_signal_by_name(_CRC_SIGNAL) if _CRC_SIGNAL in names else None
                ctr = message.get_signal_by_name(_COUNTER_SIGNAL) if _COUNTER_SIGNAL in names else None
                # cantools' profile-2 functions assume the CRC in byte 0 and the counter in byte 1's low nibble.
                if crc is None or (crc.start, crc.length, crc.byte_order) != (0, 8, "little_endian"):
                    raise InputError(f"{where}: profile 2 needs signal 'crc' at bit 0, 8 bits, Intel order")
                if ctr is None or (ctr.start, ctr.length, ctr.byte_order) != (8, 4, "little_endian"):
                    raise InputError(f"{where}: profile 2 needs signal 'counter' at bit 8, 4 bits, Intel order")
                e2e = AutosarEnd2EndProperties()
                e2e.category = "Profile2"
                e2e.data_ids = list(data_ids)
                e2e.payload_length = message.length
                specifics = AutosarMessageSpecifics()
                specifics.e2e = e2e
                message.autosar = specifics
            seq_signal = _attribute(message, "SequenceSignal") or None
            seq_modulus = None
            if seq_signal is not None:
                if seq_signal not in names:
                    raise InputError(f"{where}: SequenceSignal {seq_signal!r} is not a signal of the message")
                sig = message.get_signal_by_name(seq_signal)
                if sig.is_float or sig.is_signed or sig.scale != 1 or sig.offset != 0:
                    raise InputError(f"{where}: SequenceSignal {seq_signal!r} must be an unsigned raw integer")
                seq_modulus = 1 << sig.length
            used = 0
            for sig in message.signals:
                used |= _signal_mask(sig, where)
            reserved = ((1 << (8 * message.length)) - 1) & ~used
            payload_signals = tuple(n for n in names if not (data_ids and n in (_CRC_SIGNAL, _COUNTER_SIGNAL)))
            cycle = _attribute(message, "GenMsgCycleTime")
            spec = MessageSpec(
                name=message.name,
                frame_id=message.frame_id,
                is_extended=message.is_extended_frame,
                dlc=message.length,
                sender=message.senders[0] if message.senders else None,
                cycle_time_s=(cycle / 1000.0) if cycle else None,
                e2e_data_ids=data_ids,
                seq_signal=seq_signal,
                seq_modulus=seq_modulus,
                signals=payload_signals,
            )
            compiled = _Compiled(
                spec,
                message,
                reserved,
                tuple(s.name for s in message.signals if s.is_float),
                {s.name: frozenset(int(v) for v in s.choices) for s in message.signals if s.choices},
                {s.name: (s.minimum, s.maximum) for s in message.signals},
                _PlainLayout.of(message, data_ids),
            )
            self._by_name[message.name] = compiled
            self._by_id[(message.frame_id, message.is_extended_frame)] = compiled
        self._counters: dict[str, int] = {name: 0 for name in self._by_name}
        self.facts = DbcFacts({name: (comp.spec, {sig.name: SignalFacts.of(sig) for sig in comp.message.signals})
                               for name, comp in self._by_name.items()}, str(self.dbc_path), self)

    @staticmethod
    def _parse_data_ids(text: Any, where: str) -> tuple[int, ...]:
        try:
            ids = tuple(int(tok, 0) for tok in str(text or "").replace(",", " ").split())
        except ValueError:
            ids = ()
        if len(ids) != _COUNTER_MODULUS or not all(0 <= i <= 0xFF for i in ids):
            raise InputError(
                f"{where}: attribute E2EDataIDs must hold 16 data IDs 0..255 (one per counter value), got {text!r}"
            )
        return ids

    # -- facts --------------------------------------------------------------------------------------------------
    @property
    def messages(self) -> tuple[str, ...]:
        return tuple(self._by_name)

    def spec(self, name: str) -> MessageSpec:
        return self._compiled(name).spec

    def _compiled(self, name: str) -> _Compiled:
        try:
            return self._by_name[name]
        except KeyError:
            raise ValueError(f"no message {name!r} in {self.dbc_path} (known: {', '.join(self._by_name)})") from None

    def received_by(self, dbc_node: str) -> tuple[str, ...]:
        """The messages with a signal the DBC lists ``dbc_node`` (e.g. ``"Actuator"``) as a receiver of."""
        return tuple(name for name, comp in self._by_name.items()
                     if any(dbc_node in sig.receivers for sig in comp.message.signals))

    def receive_filters(self, dbc_node: str) -> list[dict[str, Any]]:
        """python-can ``can_filters`` that pass exactly the frames of :meth:`received_by` (identifier and 11/29-bit
        format). On SocketCAN the kernel applies them, so a node never wakes up for a frame it does not consume
        (a flood of Interference frames reaches the recorder only); on udp_multicast python-can applies the same
        filters after reading each datagram. A ValueError for a node the DBC does not know."""
        known = [node.name for node in self.db.nodes]
        if dbc_node not in known:
            raise ValueError(f"no node {dbc_node!r} in {self.dbc_path} (known: {', '.join(known)})")
        filters = []
        for name in self.received_by(dbc_node):
            spec = self.spec(name)
            filters.append({"can_id": spec.frame_id, "can_mask": 0x1FFFFFFF if spec.is_extended else 0x7FF,
                            "extended": spec.is_extended})
        return filters

    def value_table(self, name: str, signal: str) -> dict[int, str]:
        """The DBC value table (VAL_) of a signal, raw value -> name."""
        sig = self._compiled(name).message.get_signal_by_name(signal)
        return {int(k): str(v) for k, v in (sig.choices or {}).items()}

    # -- encoding -----------------------------------------------------------------------------------------------
    def encode(self, name: str, signals: Mapping[str, Any], *, timestamp: float = 0.0, counter: int | None = None):
        """Encode one frame as a ``can.Message``. The alive counter and CRC are filled here.

        The sequence signal is wrapped modulo its range (k mod 65536). ``counter`` overrides the alive counter
        (for tests and fault injection) without advancing the codec's own. Raises ``ValueError`` for a signal
        that is missing, unknown, out of range or not finite (nothing is sent that a receiver would reject).
        """
        import can

        comp = self._compiled(name)
        spec = comp.spec
        values = dict(signals)
        if spec.e2e_data_ids is not None:
            if _CRC_SIGNAL in values or _COUNTER_SIGNAL in values:
                raise ValueError(f"{name}: crc and counter are filled by the codec, do not pass them")
            if counter is None:
                counter = self._counters[name]
                self._counters[name] = (counter + 1) % _COUNTER_MODULUS
            values[_CRC_SIGNAL] = 0
            values[_COUNTER_SIGNAL] = counter % _COUNTER_MODULUS
        missing = set(comp.ranges) - set(values)
        unknown = set(values) - set(comp.ranges)
        if missing or unknown:
            raise ValueError(f"{name}: missing signals {sorted(missing)}, unknown signals {sorted(unknown)}")
        if spec.seq_signal is not None:
            values[spec.seq_signal] = int(values[spec.seq_signal]) % spec.seq_modulus
        for sig in comp.float_signals:
            if not math.isfinite(values[sig]):
                raise ValueError(f"{name}.{sig} = {values[sig]!r} is not finite")
        plain = comp.plain
        if plain is not None:  # the same bytes as cantools' path below (module docstring: plain packing)
            try:
                data = plain.pack(values)
            except ValueError as err:
                raise ValueError(f"{name}: cannot encode {values}: {err}") from None
        else:
            try:
                data = comp.message.encode(values, scaling=True, padding=False, strict=True)
            except Exception as err:  # cantools EncodeError / struct.error / OverflowError
                raise ValueError(f"{name}: cannot encode {values}: {err}") from None
            if spec.e2e_data_ids is not None:
                from cantools.autosar.end_to_end import apply_profile2_crc

                data = apply_profile2_crc(data, comp.message)
        return can.Message(
            timestamp=timestamp,
            arbitration_id=spec.frame_id,
            is_extended_id=spec.is_extended,
            dlc=spec.dlc,
            data=bytes(data),
            is_rx=False,
        )

    def encode_payload(self, obj: Any, *, timestamp: float = 0.0, counter: int | None = None):
        """Encode a node dataclass: ``Measurement(k, y)``, ``Control(k, u)`` or :class:`Heartbeat`.

        The message is the DBC message named like the object's class (``f"{node}Heartbeat"`` for heartbeats);
        the dataclass fields are the DBC signals.
        """
        fields = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
        if isinstance(obj, Heartbeat):
            name = f"{fields.pop('node')}Heartbeat"
            fields["rejected"] = min(int(fields["rejected"]), 0xFFFF)  # saturating counter
        else:
            name = type(obj).__name__
        return self.encode(name, fields, timestamp=timestamp, counter=counter)

    # -- decoding -----------------------------------------------------------------------------------------------
    def decode(self, msg: Any) -> Decoded:
        """Check and decode one received ``can.Message``; raise :class:`FrameRejected` if it must not be applied."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_fd:
            kind = "error" if msg.is_error_frame else "remote" if msg.is_remote_frame else "CAN FD"
            raise FrameRejected("malformed", f"{kind} frame id 0x{msg.arbitration_id:X} on a classic CAN network")
        comp = self._by_id.get((msg.arbitration_id, bool(msg.is_extended_id)))
        if comp is None:
            width = 8 if msg.is_extended_id else 3
            raise FrameRejected("unknown_id", f"id 0x{msg.arbitration_id:0{width}X} is not in the DBC")
        spec = comp.spec
        data = bytes(msg.data)
        if len(data) != spec.dlc or msg.dlc != spec.dlc:
            raise FrameRejected("bad_dlc", f"{spec.name}: dlc {msg.dlc}, {len(data)} data bytes, DBC says {spec.dlc}")
        counter = None
        plain = comp.plain
        if spec.e2e_data_ids is not None:
            if plain is not None:
                crc_ok = plain.crc_ok(data)
            else:
                from cantools.autosar.end_to_end import check_profile2_crc

                crc_ok = check_profile2_crc(data, comp.message)
            if not crc_ok:
                raise FrameRejected("crc_mismatch", f"{spec.name}: E2E CRC/data-ID check failed")
            counter = data[1] & 0x0F
        if int.from_bytes(data, "little") & comp.reserved_mask:
            raise FrameRejected("malformed", f"{spec.name}: reserved bits set")
        if plain is not None:  # the values cantools' decode gives (module docstring: plain packing)
            values = plain.unpack(data)
        else:
            try:
                values = comp.message.decode(data, decode_choices=False, scaling=True)
            except Exception as err:
                raise FrameRejected("malformed", f"{spec.name}: {err}") from None
        for sig in comp.float_signals:
            if not math.isfinite(values[sig]):
                raise FrameRejected("malformed", f"{spec.name}.{sig} is {values[sig]}")
        for sig, allowed in comp.choices.items():
            if int(values[sig]) not in allowed:
                raise FrameRejected("malformed", f"{spec.name}.{sig} = {values[sig]} is not in its value table")
        for sig in comp.float_signals:
            lo, hi = comp.ranges[sig]
            if (lo is not None and values[sig] < lo) or (hi is not None and values[sig] > hi):
                raise FrameRejected("malformed", f"{spec.name}.{sig} = {values[sig]} outside [{lo}, {hi}]")
        if counter is not None:
            del values[_CRC_SIGNAL], values[_COUNTER_SIGNAL]
        seq = int(values[spec.seq_signal]) if spec.seq_signal is not None else None
        return Decoded(spec.name, values, counter, seq, msg.arbitration_id, float(msg.timestamp or 0.0))

    def to_payload(self, decoded: Decoded, seq: int | None = None) -> Any:
        """The node dataclass for a decoded frame (``seq`` = unwrapped sequence index, default the raw one).

        Measurement -> ``Measurement(k, y)``, Control -> ``Control(k, u)``, Actuated -> ``Actuated(k, delay_s)``,
        Substitute -> ``Substitute(k, u, u_next)``,
        heartbeats -> :class:`Heartbeat`;
        any other message is returned as the :class:`Decoded` itself.
        """
        s = decoded.signals
        k = decoded.seq if seq is None else seq
        if decoded.name == "Measurement":
            return Measurement(k=k, y=float(s["y"]))
        if decoded.name == "Control":
            return Control(k=k, u=float(s["u"]))
        if decoded.name == "Substitute":
            return Substitute(k=k, u=float(s["u"]), u_next=float(s["u_next"]))
        if decoded.name == "Actuated":
            return Actuated(k=k, delay_s=float(s["delay_s"]), written=int(s.get("written", 0)))
        if decoded.name.endswith("Heartbeat"):
            table = self.value_table(decoded.name, "state")
            return Heartbeat(
                node=decoded.name[: -len("Heartbeat")],
                state=table.get(int(s["state"]), str(s["state"])),
                count=k,
                rejected=int(s["rejected"]),
            )
        return decoded

    # -- quantisation -------------------------------------------------------------------------------------------
    def quantiser(self, message: str, signal: str) -> Callable[[float], float]:
        """:meth:`DbcFacts.quantiser` of this DBC (see the module docstring)."""
        return self.facts.quantiser(message, signal)


@dataclasses.dataclass(frozen=True, slots=True)
class SignalFacts:
    """What a signal's quantisation reads of the DBC: its type, its conversion (cantools' ``conversion`` class:
    identity, linear, or a value table), scale, offset and range."""

    is_float: bool
    length: int
    conversion: str  # "identity" | "linear" | "other" (rounded through cantools: see DbcFacts.quantiser)
    scale: float
    offset: float
    minimum: float | None
    maximum: float | None

    @classmethod
    def of(cls, sig: Any) -> "SignalFacts":
        kind = {"IdentityConversion": "identity", "LinearConversion": "linear"}.get(type(sig.conversion).__name__,
                                                                                    "other")
        return cls(bool(sig.is_float), int(sig.length), kind, sig.scale, sig.offset, sig.minimum, sig.maximum)


#: the facts of the shipped DBC, read once with cantools and kept beside it with the DBC's SHA-256
#: (:func:`default_facts`; ``tests/test_codec.py`` holds it equal to what cantools reads)
FACTS_PATH = DBC_PATH.with_name("canloop.dbc.facts.json")


class DbcFacts:
    """The messages' specs and the signals' quantisation facts of a DBC: what the virtual-time engines read of it
    (frame lengths and identifiers, the frames' rounding of y, u and the reported delay) without encoding a
    frame. Made by :class:`FrameCodec` from cantools' reading, or read back from JSON (:func:`default_facts`)."""

    def __init__(self, messages: dict[str, tuple[MessageSpec, dict[str, SignalFacts]]], source: str,
                 codec: "FrameCodec | None" = None) -> None:
        self._messages, self.source = messages, source
        self._codec = codec  # the DBC's codec, for a signal with a value table (None: the shipped DBC's)

    @property
    def messages(self) -> tuple[str, ...]:
        return tuple(self._messages)

    def _entry(self, name: str) -> tuple[MessageSpec, dict[str, SignalFacts]]:
        try:
            return self._messages[name]
        except KeyError:
            raise ValueError(f"no message {name!r} in {self.source} (known: {', '.join(self._messages)})") from None

    def spec(self, name: str) -> MessageSpec:
        return self._entry(name)[0]

    def signal(self, message: str, signal: str) -> SignalFacts:
        sigs = self._entry(message)[1]
        if signal not in sigs:
            raise ValueError(f"no signal {signal!r} in message {message!r} of {self.source}")
        return sigs[signal]

    def to_json(self) -> dict:
        return {name: {"spec": dataclasses.asdict(spec), "signals": {k: dataclasses.asdict(v) for k, v in sigs.items()}}
                for name, (spec, sigs) in self._messages.items()}

    @classmethod
    def from_json(cls, doc: dict, source: str) -> "DbcFacts":
        def spec_of(d: dict) -> MessageSpec:
            ids = d["e2e_data_ids"]
            return MessageSpec(**{**d, "e2e_data_ids": tuple(ids) if ids is not None else None,
                                  "signals": tuple(d["signals"])})

        return cls({name: (spec_of(m["spec"]), {k: SignalFacts(**v) for k, v in m["signals"].items()})
                    for name, m in doc.items()}, source)

    def quantiser(self, message: str, signal: str) -> Callable[[float], float]:
        """The function rounding a physical value exactly as the frame carries it (see the module docstring).

        Float signals: IEEE single (or double) precision, ``ValueError`` if not finite or outside the DBC range.
        Integer signals: raw = round((v - offset) / scale) as cantools' identity and linear conversions round
        (Python's round, half to even), back to physical; the sequence signal wraps modulo its range, others raise
        ``ValueError`` outside the DBC range. A signal with another conversion (a value table) is rounded by
        cantools itself, through the DBC's own codec."""
        spec = self.spec(message)
        sig = self.signal(message, signal)
        lo, hi = sig.minimum, sig.maximum
        where = f"{message}.{signal}"

        if sig.is_float:
            fmt = struct.Struct("<f" if sig.length == 32 else "<d")
            pack, unpack = fmt.pack, fmt.unpack

            def quantise_float(value: float) -> float:
                if not math.isfinite(value) or (lo is not None and value < lo) or (hi is not None and value > hi):
                    raise ValueError(f"{where} = {value!r} cannot be carried (finite, within [{lo}, {hi}])")
                try:
                    return unpack(pack(value))[0]
                except OverflowError:  # within the DBC range but rounds beyond the largest single-precision float
                    raise ValueError(f"{where} = {value!r} overflows single precision") from None

            return quantise_float

        if signal == spec.seq_signal:
            modulus = spec.seq_modulus

            def quantise_seq(value: float) -> float:
                return int(round(value)) % modulus

            return quantise_seq

        scale, offset = sig.scale, sig.offset
        if sig.conversion == "identity":
            def to_raw(value: float) -> int:
                return round(value)
        elif sig.conversion == "linear":
            def to_raw(value: float) -> int:
                return round((value - offset) / scale)
        else:
            codec = self._codec or default_codec()
            to_raw = codec._compiled(message).message.get_signal_by_name(signal).conversion.numeric_scaled_to_raw

        def quantise_int(value: float) -> float:
            if not math.isfinite(value):
                raise ValueError(f"{where} = {value!r} is not finite")
            try:
                physical = to_raw(value) * scale + offset
            except OverflowError:  # finite, but its raw value is not (a huge value over a small scale)
                raise ValueError(f"{where} = {value!r} outside [{lo}, {hi}]") from None
            if (lo is not None and physical < lo) or (hi is not None and physical > hi):
                raise ValueError(f"{where} = {value!r} outside [{lo}, {hi}]")
            return physical

        return quantise_int


@lru_cache(maxsize=None)
def default_codec() -> FrameCodec:
    """A shared codec for stateless uses (decode, quantiser, specs). Transmitters create their own."""
    return FrameCodec()


def dbc_sha256(path: str | Path = DBC_PATH) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@lru_cache(maxsize=None)
def default_facts() -> DbcFacts:
    """The shipped DBC's :class:`DbcFacts`: from ``canloop.dbc.facts.json`` when it was made from this DBC (its
    SHA-256), else read with cantools (:func:`default_codec`). Reading them back spares a command that only
    simulates (``canloop sim``, ``table``, ``sweep``, ``diagnose``) cantools' and python-can's imports and the
    DBC's parse: about 0.12 s of its start-up."""
    import json

    try:
        doc = json.loads(FACTS_PATH.read_text())
        if doc.get("dbc_sha256") == dbc_sha256():
            return DbcFacts.from_json(doc["messages"], str(DBC_PATH))
    except (OSError, ValueError, KeyError, TypeError):
        pass  # absent or not this DBC's: read the DBC itself
    return default_codec().facts


def write_facts(path: str | Path = FACTS_PATH) -> None:
    """Write the shipped DBC's facts, as cantools reads them, beside it (run after editing the DBC:
    ``python -c "from canloop.busconf.codec import write_facts; write_facts()"``)."""
    import json

    doc = {"dbc_sha256": dbc_sha256(), "messages": FrameCodec().facts.to_json()}
    Path(path).write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")


def quantiser(message: str, signal: str) -> Callable[[float], float]:
    """:meth:`DbcFacts.quantiser` of the shipped DBC."""
    return default_facts().quantiser(message, signal)


class SequenceGuard:
    """Receiver-side freshness check (the rule is in the module docstring): rejects replayed and stale frames."""

    def __init__(self, max_gap: int = 15, resync_frames: int = 2) -> None:
        if max_gap < 1 or resync_frames < 1:
            raise ValueError("max_gap and resync_frames must be >= 1")
        self.max_gap = max_gap
        self.resync_frames = resync_frames
        self._last: dict[str, tuple[int, int | None]] = {}  # name -> (unwrapped seq, counter or None)
        self._candidate: dict[str, tuple[int, int | None, int]] = {}  # name -> (raw seq, counter, run length)
        self.lost: Counter[str] = Counter()

    def prime(self, name: str, seq: int, counter: int | None = None) -> None:
        """Start a message's state at index ``seq`` (frames at or before it are then duplicate/stale)."""
        self._last[name] = (seq, counter)
        self._candidate.pop(name, None)

    def reset(self, name: str | None = None) -> None:
        """Forget a message's state (or all): its next frame is accepted as initial."""
        if name is None:
            self._last.clear()
            self._candidate.clear()
        else:
            self._last.pop(name, None)
            self._candidate.pop(name, None)

    def last(self, name: str) -> int | None:
        """The last accepted (unwrapped) index of a message, or None."""
        state = self._last.get(name)
        return None if state is None else state[0]

    def check(self, decoded: Decoded, modulus: int = 1 << 16) -> int:
        """Accept a decoded frame and return its unwrapped sequence index, or raise :class:`FrameRejected`."""
        name, raw, c = decoded.name, decoded.seq, decoded.counter
        if raw is None:
            raise ValueError(f"{name} has no sequence signal; freshness cannot be checked")
        state = self._last.get(name)
        if state is None:
            self._last[name] = (raw, c)
            return raw
        last_full, last_c = state
        dk = (raw - last_full) % modulus
        if dk == 0:
            raise FrameRejected("duplicate", f"{name} {raw} again")
        if dk >= modulus // 2:
            raise FrameRejected("stale", f"{name} {raw} is older than the last accepted {last_full % modulus}")
        if c is not None and last_c is not None and (c - last_c) % _COUNTER_MODULUS == 0:
            raise FrameRejected("repeated_counter", f"{name} {raw}: alive counter {c} did not advance")
        if dk > self.max_gap:
            cand = self._candidate.get(name)
            run = 1
            if cand is not None and (raw - cand[0]) % modulus == 1 and (
                c is None or cand[1] is None or (c - cand[1]) % _COUNTER_MODULUS == 1
            ):
                run = cand[2] + 1
            if run < self.resync_frames:
                self._candidate[name] = (raw, c, run)
                raise FrameRejected("out_of_window", f"{name} {raw} jumps {dk} ahead (max {self.max_gap})")
        self._candidate.pop(name, None)
        full = last_full + dk
        self.lost[name] += dk - 1
        self._last[name] = (full, c)
        return full


class Receiver:
    """A node's receive path: decode, freshness, dataclass; every rejection counted by reason.

    ``messages`` are the messages this node consumes (e.g. ``("Control",)`` for the actuator); a valid frame
    of any other DBC message returns ``None`` (traffic for someone else, not an error).
    """

    def __init__(self, codec: FrameCodec | None = None, messages: Iterable[str] | None = None,
                 guard: SequenceGuard | None = None) -> None:
        self.codec = codec or default_codec()
        self.messages = None if messages is None else frozenset(messages)
        if self.messages is not None:
            for name in self.messages:
                self.codec.spec(name)  # ValueError for a name that is not in the DBC
        self.guard = guard or SequenceGuard()
        self.rejected: Counter[str] = Counter()
        self.accepted: Counter[str] = Counter()

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def receive(self, msg: Any) -> Any:
        """The dataclass carried by ``msg``, ``None`` if not for this node; raises :class:`FrameRejected`."""
        try:
            decoded = self.codec.decode(msg)
            if self.messages is not None and decoded.name not in self.messages:
                return None
            seq = self.guard.check(decoded) if decoded.seq is not None else None
        except FrameRejected as err:
            self.rejected[err.reason] += 1
            raise
        self.accepted[decoded.name] += 1
        return self.codec.to_payload(decoded, seq=seq)
