"""The controller's aligned past: :class:`LoopHistory`, one object instead of five lists kept in step by hand.

Sample by sample it holds, newest first, y(k-1), y(k-2), ...; u(k-1), ...; r(k-1), ...; whether each u is known
to be what the plant got (``ok``: acknowledged, or not asked for); and whether each u is the held value of a sample
the controller sent nothing for (``hold``). ``head`` is the sample ``u[0]`` belongs to, so :meth:`index` finds
u(k) by its sample index. ``known`` counts the newest samples known to have happened (a regressor over them is
made of measurements); :meth:`forget` sets it to 0 after a gap, a prediction or a restart.

Contract: every mutation goes through a method (:meth:`push`, :meth:`hold_last`, :meth:`set_input`,
:meth:`fill_steady`, :meth:`reenter`, :meth:`correct_outputs`), each of which keeps the five in step; the read
views (:attr:`y`, :attr:`u`, :attr:`r`, :attr:`ok`, :attr:`hold`) are tuples. The arithmetic is the controller's
as it was (the same operations in the same order), so its runs are unchanged to the bit.
"""

from __future__ import annotations


class LoopHistory:
    """The aligned past of y, u, r, ok ("u known applied") and hold ("u held"), ``depth`` samples deep, the plant
    at rest (zeros, known, sent) before the first sample."""

    def __init__(self, depth: int):
        self._y = [0.0] * depth  # y(k-1), y(k-2), ...
        self._u = [0.0] * depth  # u(k-1), u(k-2), ...
        self._r = [0.0] * depth  # r(k-1), ...
        self._ok = [True] * depth
        self._hold = [False] * depth
        self._head = -1  # the sample _u[0] belongs to (the plant at rest before k = 0)
        self._known = depth  # past samples known to have happened (plant at rest before k = 0)

    # -- reading ----------------------------------------------------------------------------------------------
    @property
    def depth(self) -> int:
        return len(self._y)

    @property
    def y(self) -> tuple[float, ...]:
        return tuple(self._y)

    @property
    def u(self) -> tuple[float, ...]:
        return tuple(self._u)

    @property
    def r(self) -> tuple[float, ...]:
        return tuple(self._r)

    @property
    def ok(self) -> tuple[bool, ...]:
        return tuple(self._ok)

    @property
    def hold(self) -> tuple[bool, ...]:
        return tuple(self._hold)

    @property
    def head(self) -> int:
        """The sample the newest entry belongs to."""
        return self._head

    @property
    def known(self) -> int:
        """How many of the newest samples are known to have happened (measured, not filled or predicted)."""
        return self._known

    def index(self, k: int) -> int | None:
        """Where sample k is (``u[index(k)]`` is u(k)), or None when it is no longer held."""
        i = self._head - k
        return i if 0 <= i < len(self._u) else None

    def held_before(self, i: int) -> float:
        """The input before entry i (what the plant holds when u[i] was not written); u[i] at the oldest entry."""
        return self._u[i + 1] if i + 1 < len(self._u) else self._u[i]

    def applied(self, n: int) -> bool:
        """Whether the newest n inputs are all known to be what the plant got."""
        return all(self._ok[:n])

    # -- writing ----------------------------------------------------------------------------------------------
    def start(self, k: int) -> None:
        """The first measurement is of sample k: the past held now is that of the samples before it."""
        self._head = k - 1

    def push(self, y: float, u: float, r: float, ok: bool = True, hold: bool = False) -> None:
        """Sample head + 1: its y, the u sent for it, its r, whether u is known applied, whether u is a held one."""
        self._y.insert(0, y)
        self._y.pop()
        self._u.insert(0, u)
        self._u.pop()
        self._r.insert(0, r)
        self._r.pop()
        self._ok.insert(0, ok)
        self._ok.pop()
        self._hold.insert(0, hold)
        self._hold.pop()
        self._head += 1

    def hold_last(self, y: float) -> None:
        """A sample the controller sent nothing for: output y (filled), the actuator held the last u (and r)."""
        self.push(y, self._u[0], self._r[0], self._ok[0], hold=True)

    def count(self) -> None:
        """The sample just pushed happened (its y was measured)."""
        self._known += 1

    def forget(self) -> None:
        """No past sample is known to have happened (after a gap, a predicted y or a restart)."""
        self._known = 0

    def set_input(self, i: int, u: float, ok: bool) -> None:
        """Entry i's input is u (``ok``: known to be what the plant got); the held entries after it follow it."""
        self._u[i], self._ok[i] = u, ok
        self.refill_holds(i)

    def refill_holds(self, i: int) -> None:
        """The held values after entry i (samples the controller sent nothing for) are what entry i is."""
        for h in range(i - 1, -1, -1):
            if not self._hold[h]:
                break
            self._u[h], self._ok[h] = self._u[h + 1], self._ok[h + 1]

    def fill_steady(self, y: float, u: float, r: float) -> None:
        """The whole past is the steady state: output y, input u (known applied, not held), reference r."""
        depth = len(self._y)
        self._y, self._u, self._r = [y] * depth, [u] * depth, [r] * depth
        self._ok, self._hold = [True] * depth, [False] * depth

    def reenter(self, y: float, r: float) -> None:
        """Bumpless re-entry after an outage: the past outputs and references are the present ones, the past inputs
        the value the plant holds (the newest), all held."""
        depth = len(self._y)
        self._y, self._r = [y] * depth, [r] * depth
        self._u = [self._u[0]] * depth
        self._ok = [self._ok[0]] * depth
        self._hold = [True] * depth

    def correct_outputs(self, gap: int, d: float) -> None:
        """Move the ``gap`` newest (filled) outputs by d, the newest by all of it, the earlier ones in proportion
        (i / gap)."""
        for i in range(min(gap, len(self._y))):  # _y[0] is the last missing sample
            self._y[i] += d * (gap - i) / gap
