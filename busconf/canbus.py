"""CAN timing for the virtual-time simulation: frame times from the real frame format, and arbitration.

This is what makes the paper's reference row "computing delays and MAC access only" (section 4): a frame's
time on the wire and the wait for the bus, with the paper's TrueTime CAN network replaced by the classic
CAN 2.0 frame format.

Frame format (ISO 11898-1 classic data frame), bits from SOF to the end of EOF, n = data bytes (dlc <= 8)::

    11-bit id: SOF 1, id 11, RTR 1, IDE 1, r0 1, DLC 4, data 8n, CRC 15     -> stuffed region g + 8n, g = 34
               CRC delimiter 1, ACK slot 1, ACK delimiter 1, EOF 7          -> 10 bits, never stuffed
               total without stuffing 44 + 8n (108 for n = 8)
    29-bit id: SOF 1, base id 11, SRR 1, IDE 1, id ext 18, RTR 1, r1 1, r0 1, DLC 4, data 8n, CRC 15
                                                                            -> g + 8n, g = 54
               + the same 10 bits: total without stuffing 64 + 8n (128 for n = 8)
    interframe space (intermission) 3 bits before the next frame may start.

Stuffing (a complementary bit after five equal bits, SOF through CRC):

* ``nominal``: no stuff bits (the lower bound);
* ``worst``: floor((g + 8n - 1) / 4) stuff bits, the worst case of Davis, Burns, Bril, Lukkien, "Controller Area
  Network (CAN) schedulability analysis: refuted, revisited and revised" (2007), eq. 1:
  C = (g + 8n + 13 + floor((g + 8n - 1)/4)) tau_bit, where 13 = 10 fixed bits + 3 IFS. 11-bit, 8 bytes:
  135 bits; 29-bit, 8 bytes: 160 bits (IFS included);
* ``exact``: the frame's actual bits (id, dlc, data and its CRC-15) are built and stuffed (a per-bit loop: for
  checks and single frames, not the simulation's hot path).

The simulation's default is ``worst`` (the conservative bound schedulability analysis uses); a frame is
*received* at the end of its EOF (``Transmission.end_s``) and the bus is free for the next arbitration 3 bits
later.

Arbitration (:class:`CanBusModel`): non-preemptive. When the bus goes idle, every frame that is ready competes
and the lowest identifier wins (a tie in identifier: the earlier ready, then the earlier submitted); a frame
that becomes ready while another is on the wire waits for the end of that frame and its interframe space.
Periodic interfering traffic (:class:`PeriodicSource`: id, period, offset, dlc, jitter; period 0 = a babbling
node that always has a frame ready) competes the same way. Each frame costs O(log n) heap operations; no per-bit
loop unless ``stuffing="exact"``.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import random
from collections import Counter, deque
from collections.abc import Iterable, Sequence
from typing import Any

IFS_BITS = 3
FIXED_TAIL_BITS = 10  # CRC delimiter, ACK slot, ACK delimiter, 7 EOF
STUFF_REGION_HEADER_BITS = {False: 34, True: 54}  # g of Davis et al.: SOF..CRC without the data
STUFFING_MODES = ("nominal", "worst", "exact")
CRC15_POLY = 0x4599


def _check_dlc(dlc: int) -> None:
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN dlc must be 0..8, got {dlc}")


def crc15(bits: Iterable[int]) -> int:
    """CAN's CRC-15 (polynomial 0x4599, initial 0) of a bit sequence, MSB first, as ISO 11898-1 defines it."""
    crc = 0
    for bit in bits:
        feedback = ((crc >> 14) & 1) ^ bit
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= CRC15_POLY
    return crc


def _bits(value: int, width: int) -> list[int]:
    return [(value >> i) & 1 for i in range(width - 1, -1, -1)]


def frame_bitstream(can_id: int, data: bytes, extended: bool = False) -> list[int]:
    """The unstuffed bits of a data frame from SOF through the CRC sequence (the stuffed region)."""
    _check_dlc(len(data))
    if extended:
        if not 0 <= can_id < (1 << 29):
            raise ValueError(f"29-bit id out of range: 0x{can_id:X}")
        head = [0] + _bits(can_id >> 18, 11) + [1, 1] + _bits(can_id & 0x3FFFF, 18) + [0, 0, 0]
    else:
        if not 0 <= can_id < (1 << 11):
            raise ValueError(f"11-bit id out of range: 0x{can_id:X}")
        head = [0] + _bits(can_id, 11) + [0, 0, 0]
    body = head + _bits(len(data), 4)
    for byte in data:
        body += _bits(byte, 8)
    return body + _bits(crc15(body), 15)


def count_stuff_bits(bits: Sequence[int]) -> int:
    """Stuff bits a transmitter inserts: after 5 equal bits one complement, which itself starts the next run."""
    stuffed = 0
    run_bit = -1
    run = 0
    for bit in bits:
        if bit == run_bit:
            run += 1
        else:
            run_bit, run = bit, 1
        if run == 5:
            stuffed += 1
            run_bit, run = 1 - bit, 1
    return stuffed


def worst_case_stuff_bits(dlc: int, extended: bool = False) -> int:
    """floor((g + 8n - 1) / 4) of Davis et al. (2007), eq. 1."""
    _check_dlc(dlc)
    return (STUFF_REGION_HEADER_BITS[extended] + 8 * dlc - 1) // 4


def frame_bits(dlc: int, extended: bool = False, stuffing: str = "worst", *, can_id: int | None = None,
               data: bytes | None = None, include_ifs: bool = False) -> int:
    """Bits of a classic CAN data frame (SOF .. EOF, plus 3 IFS bits if ``include_ifs``)."""
    _check_dlc(dlc)
    base = STUFF_REGION_HEADER_BITS[extended] + 8 * dlc + FIXED_TAIL_BITS
    if stuffing == "nominal":
        stuff = 0
    elif stuffing == "worst":
        stuff = worst_case_stuff_bits(dlc, extended)
    elif stuffing == "exact":
        if can_id is None or data is None or len(data) != dlc:
            raise ValueError("stuffing='exact' needs can_id and data of length dlc")
        stuff = count_stuff_bits(frame_bitstream(can_id, data, extended))
    else:
        raise ValueError(f"stuffing must be one of {STUFFING_MODES}, got {stuffing!r}")
    return base + stuff + (IFS_BITS if include_ifs else 0)


def frame_time_s(bitrate_bps: float, dlc: int, extended: bool = False, stuffing: str = "worst", *,
                 can_id: int | None = None, data: bytes | None = None, include_ifs: bool = True) -> float:
    """Seconds a frame occupies the bus: :func:`frame_bits` / bit rate (by default with the 3-bit IFS)."""
    if not bitrate_bps > 0:
        raise ValueError(f"bit rate must be positive, got {bitrate_bps}")
    return frame_bits(dlc, extended, stuffing, can_id=can_id, data=data, include_ifs=include_ifs) / bitrate_bps


@dataclasses.dataclass(frozen=True)
class PeriodicSource:
    """Interfering traffic of another node: a frame of ``can_id`` released at offset_s + i period_s + U(0, jitter_s).

    ``period_s = 0`` is a babbling node: from ``offset_s`` on it always has a frame ready (flood at the maximum
    rate its priority allows). Releases stop after ``stop_s``.
    """

    can_id: int
    period_s: float
    offset_s: float = 0.0
    dlc: int = 8
    jitter_s: float = 0.0
    extended: bool = False
    stop_s: float = math.inf
    name: str | None = None

    def __post_init__(self) -> None:
        _check_dlc(self.dlc)
        if self.period_s < 0 or self.jitter_s < 0 or self.offset_s < 0:
            raise ValueError(f"period, offset and jitter must be >= 0: {self}")
        if self.jitter_s and self.period_s == 0:
            raise ValueError("a babbling source (period 0) has no jitter")


@dataclasses.dataclass(slots=True)
class Transmission:
    """One frame on the bus: ready (queued) at ``ready_s``, on the wire from ``start_s``, received at ``end_s``."""

    can_id: int
    dlc: int
    ready_s: float
    start_s: float
    end_s: float
    tag: Any = None
    source: str | None = None  # PeriodicSource name for interference, None for submitted frames

    @property
    def queueing_s(self) -> float:
        return self.start_s - self.ready_s

    @property
    def latency_s(self) -> float:
        return self.end_s - self.ready_s


class CanBusModel:
    """Non-preemptive CAN arbitration in virtual time (rules in the module docstring).

    Two ways to drive it:

    * event-driven: :meth:`submit` frames as they become ready; :meth:`next_event_s` is the next instant the bus
      needs attention (an arbitration decision or the end of a frame on the wire); :meth:`advance_to` (t) makes
      every decision at instants <= t and returns the submitted frames received by t, in order. Submit every frame
      ready at or before t before calling ``advance_to(t)`` (process your own events first on ties);
    * one frame at a time: :meth:`transmit` (ready, id) returns its :class:`Transmission` at once, valid when no
      other submitted frame can become ready before that frame ends (e.g. the paper's loop, whose measurement and
      control frames are causally ordered, with only periodic interference).

    Interference frames are not returned; they are counted in :attr:`frames_by_source` and :attr:`busy_s`.
    Interference is decided lazily (only when a submitted frame needs the bus), in time order, so it costs
    nothing while the loop is idle and the result is the same as deciding it eagerly.
    """

    def __init__(self, bitrate_bps: float, stuffing: str = "worst", sources: Iterable[PeriodicSource] = (),
                 seed: int = 0) -> None:
        if not bitrate_bps > 0:
            raise ValueError(f"bit rate must be positive, got {bitrate_bps}")
        if stuffing not in STUFFING_MODES:
            raise ValueError(f"stuffing must be one of {STUFFING_MODES}, got {stuffing!r}")
        self.bitrate_bps = float(bitrate_bps)
        self.stuffing = stuffing
        self._bit_s = 1.0 / self.bitrate_bps
        self._ifs_s = IFS_BITS * self._bit_s
        self._duration_cache: dict[tuple[int, bool], float] = {}
        self._idle_s = -math.inf  # when the bus is next free for arbitration
        self._seq = 0
        # a frame is (dlc, extended, data, tag, source index or -1 for a submitted frame)
        self._future: list[tuple[float, int, tuple]] = []  # submitted, not yet ready: (ready, seq, frame)
        self._pending: list[tuple[int, float, int, tuple]] = []  # competing: (id, ready, seq, frame)
        self._releases: list[tuple[float, int, int]] = []  # interference: (release time, source index, instance)
        self._sources = tuple(sources)
        self._rngs = [random.Random(f"{seed}/{i}") for i in range(len(self._sources))]
        self._names = [src.name or f"0x{src.can_id:X}" for src in self._sources]
        for index in range(len(self._sources)):
            self._push_release(index, 0, self._sources[index].offset_s)
        self._outstanding = 0  # submitted frames not yet on the wire
        self._delivered: deque[Transmission] = deque()
        self.frames_by_source: Counter[str] = Counter()
        self.busy_s = 0.0

    def duration_s(self, dlc: int, extended: bool = False, can_id: int | None = None,
                   data: bytes | None = None) -> float:
        """Time on the wire, SOF..EOF, without the interframe space."""
        if self.stuffing == "exact" and data is not None:
            return frame_bits(dlc, extended, "exact", can_id=can_id, data=data) * self._bit_s
        key = (dlc, extended)
        cached = self._duration_cache.get(key)
        if cached is None:
            mode = "worst" if self.stuffing == "exact" else self.stuffing  # exact without data: bound it
            cached = self._duration_cache[key] = frame_bits(dlc, extended, mode) * self._bit_s
        return cached

    def _push_release(self, index: int, instance: int, babble_at: float | None = None) -> None:
        src = self._sources[index]
        if src.period_s == 0:
            t = babble_at  # a babbler is re-armed when its frame starts: always one frame competing
        else:
            t = src.offset_s + instance * src.period_s
            if src.jitter_s:
                t += self._rngs[index].uniform(0.0, src.jitter_s)
        if t is not None and t <= src.stop_s:
            heapq.heappush(self._releases, (max(t, src.offset_s), index, instance))

    def submit(self, ready_s: float, can_id: int, dlc: int = 8, tag: Any = None, *, extended: bool = False,
               data: bytes | None = None) -> int:
        """Queue a frame that becomes ready at ``ready_s`` (it competes from then on); returns its number."""
        _check_dlc(dlc)
        self._seq += 1
        self._outstanding += 1
        heapq.heappush(self._future, (ready_s, self._seq, (can_id, dlc, extended, data, tag, -1)))
        return self._seq

    def _next_decision_s(self) -> float:
        if self._pending:
            return self._idle_s
        earliest = math.inf
        if self._future:
            earliest = self._future[0][0]
        if self._releases and self._releases[0][0] < earliest:
            earliest = self._releases[0][0]
        return earliest if earliest == math.inf else max(self._idle_s, earliest)

    def _decide(self, limit_s: float) -> tuple[Transmission, int] | None:
        """Put the next frame on the wire if its arbitration instant is <= limit_s: (transmission, its number)."""
        start = self._next_decision_s()
        if start > limit_s or start == math.inf:
            return None
        pending, future, releases = self._pending, self._future, self._releases
        while future and future[0][0] <= start:
            ready, seq, frame = heapq.heappop(future)
            heapq.heappush(pending, (frame[0], ready, seq, frame))
        while releases and releases[0][0] <= start:
            t, index, instance = heapq.heappop(releases)
            src = self._sources[index]
            self._seq += 1
            heapq.heappush(pending, (src.can_id, t, self._seq, (src.can_id, src.dlc, src.extended, None, None, index)))
            if src.period_s > 0:
                self._push_release(index, instance + 1)
        can_id, ready, seq, (_, dlc, extended, data, tag, index) = heapq.heappop(pending)
        end = start + self.duration_s(dlc, extended, can_id, data)
        self._idle_s = end + self._ifs_s
        self.busy_s += end - start
        if index >= 0:
            self.frames_by_source[self._names[index]] += 1
            if self._sources[index].period_s == 0:
                self._push_release(index, 0, babble_at=start)
            return Transmission(can_id, dlc, ready, start, end, None, self._names[index]), seq
        self._outstanding -= 1
        return Transmission(can_id, dlc, ready, start, end, tag, None), seq

    def next_event_s(self) -> float:
        """The next instant the bus needs attention (a submitted frame ending or competing); inf if none."""
        nxt = self._delivered[0].end_s if self._delivered else math.inf
        if self._outstanding:
            nxt = min(nxt, self._next_decision_s())
        return nxt

    def advance_to(self, t_s: float) -> list[Transmission]:
        """Make every arbitration decision at instants <= t_s; return submitted frames received by t_s, in order."""
        while self._outstanding:
            decided = self._decide(t_s)
            if decided is None:
                break
            if decided[0].source is None:
                self._delivered.append(decided[0])
        done = []
        while self._delivered and self._delivered[0].end_s <= t_s:
            done.append(self._delivered.popleft())
        return done

    def transmit(self, ready_s: float, can_id: int, dlc: int = 8, tag: Any = None, *, extended: bool = False,
                 data: bytes | None = None) -> Transmission:
        """Submit one frame and return its transmission at once (see the class docstring for when this is valid)."""
        if not (self._sources or self._pending or self._future or self._delivered):
            # nothing else can compete (no interference, no frame queued): the frame starts when the bus is free,
            # exactly what the arbitration below decides, without its heap traffic (the loop's common case)
            start = max(ready_s, self._idle_s)
            end = start + self.duration_s(dlc, extended, can_id, data)
            self._idle_s = end + self._ifs_s
            self.busy_s += end - start
            self._seq += 1
            return Transmission(can_id, dlc, ready_s, start, end, tag, None)
        mine = self.submit(ready_s, can_id, dlc, tag, extended=extended, data=data)
        while True:
            tx, seq = self._decide(math.inf)  # type: ignore[misc]  # a submitted frame always gets the bus
            if seq == mine:
                return tx
            if tx.source is None:
                self._delivered.append(tx)
