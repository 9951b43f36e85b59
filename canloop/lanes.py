"""Lanes: the node maths written once for one experiment and for N.

A *lane* is one number of the maths carried for every experiment at once: a Python float when a node object
computes for its one experiment (the event engine, the node processes), a 1-D numpy array of N values when the
batch engine (:mod:`canloop.sim.batch`) computes N experiments in lockstep. The maths of the nodes
(:func:`canloop.nodes.identification.rls_gain`, :func:`~canloop.nodes.identification.rls_correct`,
:func:`~canloop.nodes.identification.gain_band`, :func:`canloop.nodes.control_law.rst_law`,
:func:`~canloop.nodes.control_law.clip`, the measured compensator's regressor, moments and expected model) is
written on lanes with ``+ - * /``, comparisons and the functions below, which act on both, so one source line
computes one experiment's float and N experiments' arrays with the same operations in the same order: a row of
the batch is the scalar result to the bit, by construction.

Contract: :func:`dot` and :func:`total` add left to right (``((t_0 + t_1) + t_2) ...``) on every Python version
(the built-in ``sum`` of floats is compensated from Python 3.12 on, and starts from the integer 0);
:func:`select` is ``a if cond else b`` on one experiment and ``numpy.where`` on N; :func:`compensated_total`
is Neumaier's sum, ``math.fsum``'s correctly rounded result but for ties of the last bit.

Why lanes and not a batch of one: on a batch of one, numpy's per-call overhead (about 1 us a call, some 60 calls
a sample) costs more than the arithmetic of a 5-parameter RLS; on Python floats the same lines run at the
interpreter's speed, and on N lanes each line is one numpy call over N contiguous values.
"""

from __future__ import annotations

import math
from functools import reduce
from operator import add, mul
from typing import Any, Iterable, Sequence

import numpy as np

Lane = Any  # a float (one experiment) or a numpy array of N (N experiments)


def dot(a: Iterable[Lane], b: Iterable[Lane]) -> Lane:
    """a_0 b_0 + a_1 b_1 + ..., added left to right."""
    return reduce(add, map(mul, a, b))


def total(terms: Iterable[Lane]) -> Lane:
    """t_0 + t_1 + ..., added left to right."""
    return reduce(add, terms)


def select(cond: Lane, a: Lane, b: Lane) -> Lane:
    """``a`` where ``cond`` holds, else ``b``: lane by lane."""
    if isinstance(cond, np.ndarray):
        return np.where(cond, a, b)
    return a if cond else b


def any_lane(cond: Lane) -> bool:
    """Whether ``cond`` holds in some lane."""
    return bool(cond.any()) if isinstance(cond, np.ndarray) else bool(cond)


def maximum(a: Lane, b: Lane) -> Lane:
    """The larger of a and b, lane by lane (for finite values)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.maximum(a, b)
    return max(a, b)


def copysign(magnitude: Lane, sign: Lane) -> Lane:
    """|magnitude| with the sign of ``sign``: a float for floats."""
    if isinstance(magnitude, np.ndarray) or isinstance(sign, np.ndarray):
        return np.copysign(magnitude, sign)
    return math.copysign(magnitude, sign)


def is_finite(value: Lane) -> Lane:
    """Whether each lane is finite."""
    if isinstance(value, np.ndarray):
        return np.isfinite(value)
    return math.isfinite(value)


def all_finite(values: Sequence[Lane]) -> Lane:
    """Whether every one of ``values`` (all floats, or all arrays) is finite, lane by lane."""
    if not isinstance(values[0], np.ndarray):
        return all(map(math.isfinite, values))
    ok = np.isfinite(values[0])
    for v in values[1:]:
        ok &= np.isfinite(v)
    return ok


def compensated_total(values: Sequence[Lane]) -> Lane:
    """values_0 + values_1 + ... with Neumaier's compensation (the correctly rounded sum but for last-bit ties);
    ``values`` all floats or all arrays. A primitive, like ``select``: the same operations, written once for
    floats (the interpreter's branch) and once for arrays (numpy's ``where``)."""
    s, c = values[0], 0.0
    if isinstance(s, np.ndarray):
        for v in values[1:]:
            t = s + v
            c = c + np.where(np.abs(s) >= np.abs(v), (s - t) + v, (v - t) + s)
            s = t
        return s + c
    for v in values[1:]:
        t = s + v
        c = c + (((s - t) + v) if abs(s) >= abs(v) else ((v - t) + s))
        s = t
    return s + c


def stack(values: Sequence[Lane]) -> np.ndarray:
    """The lanes ``values`` as the last axis of one array: shape (len,) for one experiment's floats, (N, len) for
    lanes of N (a float among them stands for all N)."""
    arrays = [v for v in values if type(v) is np.ndarray]
    if not arrays:
        return np.array(values, float)
    n = arrays[0].shape[0]
    out = np.empty((n, len(values)))
    for j, v in enumerate(values):
        out[:, j] = v
    return out


def unstack(a: np.ndarray) -> list[Lane]:
    """The inverse of :func:`stack`: the last axis of ``a`` as lanes (floats for a 1-D array, contiguous (N,)
    arrays for (N, len))."""
    return a.tolist() if a.ndim == 1 else list(np.ascontiguousarray(a.T))
