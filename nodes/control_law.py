"""The controller's control law: :class:`ControlLaw`, R u(k) = T r(k) - S y(k) over the controller's past
(eq. 22 for model 1, eq. 23 for model 2, R monic), and the limits on what it sends.

Contract: :meth:`ControlLaw.compute` is u(k) = T r(k) - S y(k) - (R - 1) u(k), the past r, y and u taken from a
:class:`canloop.nodes.history.LoopHistory` (r(k-1), y(k-1), u(k-1) newest), summed in the order T, S, R (the
controller's runs are pinned to the bit); with no design yet it is the last input. :meth:`ControlLaw.limit` clips
to ``u_limit`` (``saturated`` in ``events``): the clipped value is what enters the past, so neither the integrator
in R nor the identifier winds up. :meth:`ControlLaw.clip_fallback` clips a substitute or bridging value to
``u_limit`` and the ``Substitute`` frame's range.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from canloop.busconf.messages import SUBSTITUTE_LIMIT
from canloop.lanes import copysign, select

from .design import RST
from .history import LoopHistory


class ControlLaw:
    """R u = T r - S y with |u| <= ``u_limit`` when set."""

    def __init__(self, u_limit: float | None = None, events: Counter | None = None):
        self.u_limit = u_limit
        self.events: Counter[str] = Counter() if events is None else events

    @staticmethod
    def compute(rst: RST | None, history: LoopHistory, y: float, r: float) -> float:
        """R u(k) = T r(k) - S y(k): eq. 22 (model 1) or eq. 23 (model 2) with R monic; u(k-1) without a design."""
        if rst is None:
            return history.u[0]
        return rst_law(rst.R, rst.S, rst.T, history.y, history.u, history.r, y, r)

    def limit(self, u: float) -> float:
        """u clipped to ``u_limit`` (counted as ``saturated``)."""
        if self.u_limit is None:
            return u
        u, saturated = clip(u, self.u_limit)
        if saturated:
            self.events["saturated"] += 1
        return u

    def clip_fallback(self, u: float) -> float:
        """A substitute or bridging value clipped to ``u_limit`` and the Substitute frame's range."""
        limit = min(SUBSTITUTE_LIMIT, self.u_limit or math.inf)
        return math.copysign(limit, u) if abs(u) > limit else u


# -- the maths, on lanes: one experiment's floats or N experiments' arrays (canloop.lanes) -----------------------------

def rst_law(R, S, T, y_past, u_past, r_past, y, r):
    """u(k) = T r(k) - S y(k) - (R - 1) u(k) (eq. 22 or 23, R monic) on lanes: the coefficients R, S, T and the
    pasts y_past, u_past, r_past (y(k-1), u(k-1), r(k-1) first) sequences of lanes, y and r lanes. The terms are
    added in the order T, S, R (the controller's runs are pinned to the bit)."""
    u = 0.0 + (T[0] * r - S[0] * y)
    for i in range(1, len(T)):
        u = u + T[i] * r_past[i - 1]
    for i in range(1, len(S)):
        u = u - S[i] * y_past[i - 1]
    for i in range(1, len(R)):
        u = u - R[i] * u_past[i - 1]
    return u


def clip(u, u_limit):
    """u clipped to |u| <= ``u_limit`` on lanes (inf: no limit); returns (u, where it was clipped)."""
    saturated = abs(u) > u_limit
    return select(saturated, copysign(u_limit, u), u), saturated


def compute_batch(R, S, T, has_design, y_past, u_past, r_past, y, r):
    """:meth:`ControlLaw.compute` for N experiments: R (N, nR), S (N, nS), T (N, nT) the designs in use,
    ``has_design`` (N,) False where there is none yet (u(k-1) then), y_past/u_past/r_past (N, depth) newest first,
    y, r (N,): :func:`rst_law` on their columns."""
    u = rst_law(R.T, S.T, T.T, y_past.T, u_past.T, r_past.T, y, r)
    return np.where(has_design, u, u_past[:, 0])


def limit_batch(u, u_limit):
    """:meth:`ControlLaw.limit` for N values, ``u_limit`` (N,) with inf where there is none: (u, saturated)."""
    return clip(u, u_limit)
