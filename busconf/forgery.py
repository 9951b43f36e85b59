"""Frames that are not the loop's, built only through the codec: what an intruder sends (issue 5).

One builder for both runtimes: the virtual-time runtime's intruder (:class:`canloop.sim.loop._FramedLink`) and
the intruder process (:mod:`canloop.faults.intruder`) send the same frames for the same inputs.

- :func:`random_control`: the given bytes with Control's identifier (mostly not even well-formed);
- :func:`forged_control`: Control's DBC layout with sample k, alive counter and u, but the AUTOSAR E2E profile 2
  CRC computed with :data:`FORGED_DATA_ID` instead of the message's data IDs (0x20..0x2F): what an intruder
  holding the DBC but not the data IDs can produce. CRC-8/AUTOSAR detects every error burst of up to 8 bits, and
  a different data ID is one such burst, so every such frame fails the check;
- :func:`next_forgery`: the forged frame that follows a valid Control frame heard on the bus (its k + 1, its
  counter + 1): a sniffing intruder;
- :func:`flood_frame`: the DBC's Interference message (identifier 0x001, above every loop frame).

May import: the root and this room (the codec) only.
"""

from __future__ import annotations

from typing import Any

FORGED_DATA_ID = 0x00  # what an intruder without the DBC's E2EDataIDs puts in the CRC


def random_control(codec: Any, data: bytes) -> Any:
    import can

    spec = codec.spec("Control")
    if len(data) != spec.dlc:
        raise ValueError(f"{len(data)} bytes for a {spec.dlc}-byte Control frame")
    return can.Message(arbitration_id=spec.frame_id, is_extended_id=spec.is_extended, dlc=spec.dlc, data=bytes(data))


def forged_control(codec: Any, k: int, counter: int, u: float) -> Any:
    import can
    from cantools.autosar.end_to_end import compute_profile2_crc

    valid = codec.encode("Control", {"k": k, "u": u}, counter=counter % 16)
    data = bytearray(valid.data)
    data[0] = compute_profile2_crc(bytes(data), FORGED_DATA_ID)
    return can.Message(arbitration_id=valid.arbitration_id, is_extended_id=valid.is_extended_id, dlc=valid.dlc,
                       data=bytes(data))


def after(codec: Any, heard: Any | None) -> tuple[int, int]:
    """(k, counter) of the frame that would follow ``heard`` (a valid Control frame), or (0, 0) with none."""
    if heard is None:
        return 0, 0
    decoded = codec.decode(heard)
    return decoded.seq + 1, (decoded.counter + 1) % 16


def next_forgery(codec: Any, heard: Any | None, u: float) -> Any:
    """The forged Control frame that follows ``heard`` (see :func:`after`)."""
    k, counter = after(codec, heard)
    return forged_control(codec, k, counter, u)


def flood_frame(codec: Any, i: int) -> Any:
    return codec.encode("Interference", {"seq": i % (1 << 32), "fill": 0xFFFFFFFF})
