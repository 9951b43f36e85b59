"""Sampling-to-actuation delay sequences (section 4, Table 1, figures 2-4).

A spec names a sequence; ``parse_delay(spec).values(n, seed, h)`` gives tau_0 .. tau_{n-1} in seconds, seeded and
reproducible to the bit (numpy PCG64 seeded from (seed, name)). The injected tau_k is the *total* sampling-to-
actuation delay the actuator waits for, measured from the sampling instant t_k; when computation and bus access
take longer than tau_k, the frame is applied on arrival (an overrun), so the actual delay is
max(tau_k, natural delay). ``ref`` injects nothing: the actual delay is then the computation delays and the MAC
access only, the paper's reference row.

Shapes (figures 2-4) and statistics (Table 1, defined in :mod:`canloop.paper`):

- ``rd75``, ``rd100``: uniform on [0, 0.75 h] and [0, h] (figure 2); mean and std follow from the interval
  (0.375 h = 124 ms, 0.217 h = 0.071 s; 0.5 h = 165 ms, 0.289 h = 0.095 s), matching Table 1.
- ``norm``: normal centred on h/2 (figure 4) with Table 1's std, truncated to [0, h) by redrawing.
- ``gam``: gamma distribution truncated to [0, h) (by redrawing), shape and scale solved so that the truncated
  moments are Table 1's mean and std (59 ms, 0.06 s: shape about 0.9, mostly in [0, h/2] as the paper says).
- ``invgam``: h minus a (truncated) gamma variable whose moments give Table 1's 251 ms and 0.04 s ("inverted inside the
  interval [0, h]", concentrated in the upper part), truncated to [0, h).
- ``const:SECONDS``: the same delay every sample; may be h or more (integer plus fractional part).
- ``file:PATH`` or ``file:PATH#COLUMN``: a measured trace, one value per line, or a CSV column (by header name);
  seconds. A trace shorter than the run is repeated from its start (said in ``describe``).
- ``FAMILY:MEAN,STD`` (``uniform``, ``normal``, ``gamma``, ``invgamma``; seconds): a family of
  :mod:`canloop.config.distributions` truncated to [0, h) with exactly that mean and std (the sweeps' delay axis);
  a mean outside [0, h) or a std the family cannot reach with that mean is an :class:`InputError`.

The paper's distribution parameters are not published beyond Table 1, so the moments of Table 1 are the spec.
Statistics are scaled with h (the paper's values are at h = 330 ms).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from canloop import paper
from canloop.errors import InputError
from canloop.config.distributions import (FAMILIES, check_statistics, family_spec, seeded_rng, seeded_rngs,
                                          solve_truncated_gamma)

SPEC_HELP = ("ref, rd75, rd100, norm, gam, invgam, const:SECONDS, file:PATH[#COLUMN] or FAMILY:MEAN,STD "
             f"(seconds; FAMILY one of {', '.join(FAMILIES)})")


def _rng(name: str, seed: int) -> np.random.Generator:
    return seeded_rng(name, seed)


def _truncated(draw, n: int, low: float, high: float) -> np.ndarray:
    """Draw n values in [low, high) by redrawing the ones outside (a truncated distribution)."""
    out = np.asarray(draw(n), float)
    bad = (out < low) | (out >= high)
    for _ in range(1000):
        if not bad.any():
            return out
        out[bad] = draw(int(bad.sum()))
        bad = (out < low) | (out >= high)
    raise RuntimeError("truncated draw did not converge")  # pragma: no cover - probability ~0


def _truncated_gamma_parameters(mean_s: float, std_s: float, upper_s: float) -> tuple[float, float]:
    """Gamma (shape, scale) whose truncation to [0, upper) has the given mean and std (Table 1's, for ``gam``
    and ``invgam``): :func:`canloop.config.distributions.solve_truncated_gamma`, the sweep families' solver."""
    return solve_truncated_gamma(float(mean_s), float(std_s), float(upper_s))[0]


@dataclass(frozen=True)
class DelaySequence:
    name: str
    spec: str
    kind: str  # "ref" | "random" | "const" | "file" | "family"
    const_s: float = 0.0
    trace: tuple[float, ...] = ()
    mean_s: float = 0.0  # a family's statistics (kind "family")
    std_s: float = 0.0

    def values(self, n: int, seed: int = 0, h: float = paper.H_S) -> np.ndarray:
        """tau_0 .. tau_{n-1} in seconds."""
        if self.kind == "ref":
            return np.zeros(n)
        if self.kind == "const":
            return np.full(n, self.const_s)
        if self.kind == "file":
            reps = math.ceil(n / len(self.trace))
            return np.tile(np.asarray(self.trace), reps)[:n]
        return self._draw(_rng(self.name, seed), n, h)

    def values_of_seeds(self, n: int, seeds, h: float = paper.H_S) -> np.ndarray:
        """(len(seeds), n): row i is :meth:`values` (n, seeds[i], h), to the bit, for many seeds at once (a
        sweep's block): each seed's stream from :func:`canloop.config.distributions.seeded_rngs`, a family's
        quantiles of every row's uniforms in one call (its quantile functions are elementwise: the same bits), a
        sequence without a draw (ref, const, file) computed once."""
        seeds = list(seeds)
        if self.kind in ("ref", "const", "file"):
            return np.tile(self.values(n, 0, h), (len(seeds), 1))
        rngs = seeded_rngs(self.name, seeds)
        if not rngs:
            return np.empty((0, n))
        if self.kind == "family":
            uniforms = np.stack([rng.random(n) for rng in rngs])
            return FAMILIES[self.name].draw(uniforms, self.mean_s, self.std_s, h)
        return np.stack([self._draw(rng, n, h) for rng in rngs])

    def _draw(self, rng: np.random.Generator, n: int, h: float) -> np.ndarray:
        """tau_0 .. tau_{n-1} of a random sequence (a family's or a named one) from its seeded stream ``rng``."""
        if self.kind == "family":
            return FAMILIES[self.name].draw(rng.random(n), self.mean_s, self.std_s, h)
        scale = h / paper.H_S
        if self.name == "rd75":
            return rng.uniform(0.0, 0.75 * h, n)
        if self.name == "rd100":
            return rng.uniform(0.0, h, n)
        pub = paper.PUBLISHED[self.name]
        mean_s, std_s = pub.mean_ms / 1000.0 * scale, pub.std_s * scale
        if self.name == "norm":
            return _truncated(lambda m: rng.normal(mean_s, std_s, m), n, 0.0, h)
        if self.name == "gam":
            shape, theta = _truncated_gamma_parameters(mean_s, std_s, h)
            return _truncated(lambda m: rng.gamma(shape, theta, m), n, 0.0, h)
        if self.name == "invgam":
            shape, theta = _truncated_gamma_parameters(h - mean_s, std_s, h)
            return _truncated(lambda m: h - rng.gamma(shape, theta, m), n, 0.0, h)
        raise AssertionError(self.name)  # pragma: no cover

    def check(self, h: float) -> None:
        """Raise :class:`InputError` when the sequence cannot be drawn at sampling period h (a family's mean
        outside [0, h) or a std it cannot reach there)."""
        if self.kind == "family":
            check_statistics(self.name, self.mean_s, self.std_s, h)
            if self.std_s > 0.0:
                FAMILIES[self.name].parameters(self.mean_s, self.std_s, h)

    def nominal_statistics(self, h: float = paper.H_S) -> tuple[float, float]:
        """The (mean, std) in seconds the sequence is defined by (not a drawn run's): a family's, Table 1's for
        norm/gam/invgam (scaled with h), the interval's for rd75/rd100, a trace's own; ref is (0, 0)."""
        if self.kind == "family":
            return self.mean_s, self.std_s
        if self.kind == "const":
            return self.const_s, 0.0
        if self.kind == "file":
            return float(np.mean(self.trace)), float(np.std(self.trace))
        if self.kind == "ref":
            return 0.0, 0.0
        if self.name in ("rd75", "rd100"):
            width = (0.75 if self.name == "rd75" else 1.0) * h
            return width / 2, width / math.sqrt(12.0)
        pub = paper.PUBLISHED[self.name]
        scale = h / paper.H_S  # as values() scales them
        return pub.mean_ms / 1000.0 * scale, pub.std_s * scale
    def support(self, h: float = paper.H_S) -> tuple[float, float]:
        """The interval the sequence's values lie in, seconds (for histograms whose bins must end at its bounds):
        [0, 0.75 h] for rd75, [0, h] for the other random ones (truncated to [0, h)), the value for const and ref,
        the trace's range for a file."""
        if self.kind == "ref":
            return 0.0, 0.0
        if self.kind == "const":
            return self.const_s, self.const_s
        if self.kind == "file":
            return float(min(self.trace)), float(max(self.trace))
        return 0.0, (0.75 * h if self.name == "rd75" else h)

    def describe(self, n: int) -> str:
        if self.kind == "file" and len(self.trace) < n:
            return f"{self.spec} ({len(self.trace)} values, repeated to {n})"
        return self.spec


def _read_trace(path_spec: str, spec: str) -> tuple[float, ...]:
    path_s, _, column = path_spec.partition("#")
    path = Path(path_s)
    try:
        text = path.read_text()
    except OSError as err:
        raise InputError(f"delay {spec!r}: cannot read {path_s}: {err.strerror}") from None
    except UnicodeDecodeError as err:
        raise InputError(
            f"delay {spec!r}: {path_s} is not a text file (byte {err.start} is not UTF-8); "
            "expected one delay in seconds per line, or a CSV"
        ) from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InputError(f"delay {spec!r}: {path_s} holds no values")
    rows = list(csv.reader(lines))
    first = [c.strip() for c in rows[0]]
    try:
        [float(c) for c in first]
        header = None
    except ValueError:
        header = first
        rows = rows[1:]
    if header is None:
        if column:
            raise InputError(f"delay {spec!r}: {path_s} has no header, so no column {column!r}")
        col = 0
        if rows and len(rows[0]) != 1:
            raise InputError(f"delay {spec!r}: {path_s} has {len(rows[0])} columns and no header; use one value per line")
    else:
        if not column:
            if len(header) != 1:
                raise InputError(f"delay {spec!r}: {path_s} has columns {header}; name one as file:{path_s}#COLUMN")
            column = header[0]
        if column not in header:
            raise InputError(f"delay {spec!r}: {path_s} has no column {column!r} (columns: {', '.join(header)})")
        col = header.index(column)
    values = []
    for i, row in enumerate(rows):
        line_no = i + (2 if header else 1)
        try:
            v = float(row[col])
        except (ValueError, IndexError):
            raise InputError(f"delay {spec!r}: {path_s} line {line_no}: {','.join(row)!r} is not a number") from None
        if not math.isfinite(v) or v < 0:
            raise InputError(f"delay {spec!r}: {path_s} line {line_no}: {v} is not a finite delay >= 0 s")
        values.append(v)
    if not values:
        raise InputError(f"delay {spec!r}: {path_s} holds no values")
    return tuple(values)


def parse_delay(spec: str, h: float | None = paper.H_S) -> DelaySequence:
    """Parse a delay spec; a bad spec raises InputError naming it and listing what is accepted. A family's
    statistics are checked at sampling period ``h`` (None: not checked)."""
    s = spec.strip()
    family, sep, stats_text = s.partition(":")
    if sep and family in FAMILIES:
        parts = stats_text.split(",")
        try:
            mean_s, std_s = (float(v) for v in parts) if len(parts) == 2 else (math.nan, math.nan)
        except ValueError:
            mean_s = std_s = math.nan
        if not (math.isfinite(mean_s) and math.isfinite(std_s)):
            raise InputError(f"delay {spec!r}: {family}:MEAN,STD needs two numbers in seconds, e.g. "
                             f"{family_spec(family, 0.165, 0.04)}")
        seq = DelaySequence(family, s, "family", mean_s=mean_s, std_s=std_s)
        if h is not None:
            try:
                seq.check(h)
            except InputError as err:  # Unreachable stays Unreachable (a sweep may skip the cell)
                raise type(err)(f"delay {spec!r}: {err}") from None
        return seq
    if s == "ref":
        return DelaySequence("ref", s, "ref")
    if s in ("rd75", "rd100", "norm", "gam", "invgam"):
        return DelaySequence(s, s, "random")
    if s.startswith("const:"):
        try:
            v = float(s[6:])
        except ValueError:
            v = float("nan")
        if not math.isfinite(v) or v < 0:
            raise InputError(f"delay {spec!r}: const:SECONDS needs a finite number >= 0, e.g. const:0.165")
        return DelaySequence("const", s, "const", const_s=v)
    if s.startswith("file:") and len(s) > 5:
        return DelaySequence("file", s, "file", trace=_read_trace(s[5:], spec))
    raise InputError(f"delay {spec!r}: unknown; use {SPEC_HELP}")


#: draws and bins of a delay spec's distribution (a histogram with bins of h/GRID_BINS; the draw's
#: sampling error per bin is below 0.3 % of its probability at 200 000 draws for bins holding 1 %)
GRID_BINS = 66
DRAWS = 200_000


@dataclass(frozen=True)
class DelayDistribution:
    """Delay values tau_i in [0, h) (seconds) with probabilities p_i summing to 1."""

    values_s: tuple[float, ...]
    probabilities: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.values_s) != len(self.probabilities) or not self.values_s:
            raise InputError("delay distribution: values and probabilities must be non-empty and of equal length")
        p = np.asarray(self.probabilities, float)
        if np.any(p < 0) or not math.isclose(float(p.sum()), 1.0, rel_tol=0, abs_tol=1e-9):
            raise InputError(f"delay distribution: probabilities must be >= 0 and sum to 1 (sum {p.sum():.6g})")

    @property
    def mean_s(self) -> float:
        return float(np.dot(self.values_s, self.probabilities))

    @property
    def std_s(self) -> float:
        v, p = np.asarray(self.values_s), np.asarray(self.probabilities)
        return float(math.sqrt(max(0.0, float(np.dot(p, (v - self.mean_s) ** 2)))))


def delay_distribution(spec: str, h: float, bins: int = GRID_BINS, draws: int = DRAWS,
                       seed: int = 0) -> DelayDistribution:
    """The distribution of a delay spec (``rd100``, ``const:0.1``, ``file:...``, ...) on a grid of ``bins`` cells
    of [0, h): drawn from the spec's own generator, so it is the distribution the simulation draws from. A
    constant is one point. Mass outside [0, h) is an InputError (this model holds delays shorter than h)."""
    values = np.asarray(parse_delay(spec).values(draws, seed, h), float)
    if values.size == 0 or not np.all(np.isfinite(values)):
        raise InputError(f"delay {spec!r}: its draws are not finite numbers")
    outside = float(np.mean((values < 0) | (values >= h)))
    if outside > 0:
        raise InputError(f"delay {spec!r}: {outside:.1%} of its mass is outside [0, h = {h:g} s); the analytic "
                         "cost holds delays shorter than a period")
    if np.ptp(values) == 0:
        return DelayDistribution((float(values[0]),), (1.0,))
    edges = np.linspace(0.0, h, bins + 1)
    counts, _ = np.histogram(values, bins=edges)
    # each cell's point is the mean of the draws in it (the grid keeps the distribution's mean exactly)
    index = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, bins - 1)
    sums = np.bincount(index, weights=values, minlength=bins)
    keep = counts > 0
    points = sums[keep] / counts[keep]
    return DelayDistribution(tuple(float(v) for v in points), tuple(float(c) / values.size for c in counts[keep]))


def held_distribution(delays: DelayDistribution, hold_s: float) -> DelayDistribution:
    """The delay the plant sees under the buffered compensator, max(d, tau) (:mod:`canloop.nodes.compensation`):
    every value below d moves to d, its probability with it."""
    if not (math.isfinite(hold_s) and hold_s >= 0):
        raise InputError(f"buffer {hold_s!r} s: must be a finite number >= 0")
    merged: dict[float, float] = {}
    for v, p in zip(delays.values_s, delays.probabilities):
        key = max(float(hold_s), float(v))
        merged[key] = merged.get(key, 0.0) + float(p)
    values = sorted(merged)
    return DelayDistribution(tuple(values), tuple(merged[v] for v in values))
