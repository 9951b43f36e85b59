"""Quantization: established by the data's structure, not by a model extension.

Contract: :func:`lattice` finds (step, offset) when every measured value lies on one lattice (to 0.1 % of a
step), else None; :func:`quantization_finding` gives its step with an interval, and the share of the residual
variance its rounding error q^2/12 accounts for (named at :data:`QUANTIZATION_SHARE` or more).

May import: numpy. Imported by: the selection.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # annotations only: .model imports this module
    from .model import Context


def lattice(y: np.ndarray) -> tuple[float, float] | None:
    """(step, offset) when every y lies on offset + n step, else None. A step finer than 1e-5 of the values' size
    is the resolution of the number format they were carried in (float32: 6e-8), not a quantiser's."""
    vals = np.unique(y)
    if vals.size < 3:
        return None
    d = np.diff(vals)
    scale = max(float(np.max(np.abs(vals))), 1e-300)
    d = d[d > 1e-9 * scale]
    if d.size == 0:
        return None
    dmin = float(np.min(d))
    for div in (1, 2, 3, 4, 5):
        q = dmin / div
        if q < 1e-5 * scale:
            break
        x = vals - vals[0]
        for _ in range(3):  # refine the step by least squares on the integer indices
            idx = np.round(x / q)
            q = float(np.sum(idx * x) / max(np.sum(idx * idx), 1))
        idx = np.round(x / q)
        # within 0.1 % of a step (float32 transport of the values is ~1e-7 relative): by chance this has
        # probability about 0.002^(values - 2)
        if np.max(np.abs(x - idx * q)) < 1e-3 * q:
            offset = float(np.mean(vals - idx * q))
            offset = offset - q * round(offset / q)
            return q, offset
    return None


def quantize(y: np.ndarray, step: float, offset: float) -> np.ndarray:
    return offset + step * np.round((y - offset) / step)

QUANTIZATION_SHARE = 0.1  # q^2/12 at least this share of the residual variance: named (see diagnose.py)


def quantization_finding(ctx: Context, residual_variance: float) -> dict | None:
    """The lattice of the measured values, if there is one: its step (with an interval from the lattice fit's
    resolution), offset, and the share of the residual variance its rounding error q^2/12 accounts for."""
    found = lattice(ctx.y)
    if found is None:
        return None
    q, off = found
    idx = np.round((ctx.y - off) / q)
    span = max(float(np.max(idx) - np.min(idx)), 1.0)
    # every value is within 1e-3 q of the lattice (lattice()), so the step is known to 2e-3 q / span
    res = 2e-3 * abs(q) / span
    share = (q * q / 12) / max(residual_variance, 1e-300)
    return {"step": float(q), "offset": float(off), "share": float(share), "distinct": int(np.unique(ctx.y).size),
            "interval": [float(q - res), float(q + res)]}
