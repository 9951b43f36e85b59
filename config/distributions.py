"""Delay families by their statistics: a distribution truncated to [0, h) whose mean and std are given.

The paper gives its delay sequences only as Table 1's mean and std and the shape of figures 2-4
(:mod:`canloop.config.delays`). A sweep asks the same question for any (mean, std): each family here is solved for
the parameters whose *truncated* distribution on [0, h) has exactly that mean and std (as ``gam`` and ``invgam``
are solved for Table 1), or says that the family cannot reach it.

=========  ==============================================  =========================================
family     distribution, truncated to [0, h)               reachable (mean m, std s), m in [0, h)
=========  ==============================================  =========================================
uniform    uniform on [m - sqrt(3) s, m + sqrt(3) s]        s <= min(m, h - m) / sqrt(3)
normal     normal N(mu, sigma^2) truncated to [0, h)        s below the truncated exponentials' curve
                                                            (the limit sigma -> inf), about m at small m
gamma      gamma(shape, scale) truncated to [0, h)          s below the power law x^(shape-1) on [0, h)
invgamma   h - X, X the gamma family with mean h - m        the gamma region mirrored about h/2
=========  ==============================================  =========================================

std = 0 is every family's limit: the constant delay m. Draws are by inverse transform of one stream of uniform
numbers per (family, seed), so two cells of a map with the same seed see the same uniforms mapped through
different quantile functions (common random numbers: the difference between neighbouring cells is the
distribution's, not the draw's). Reproducible to the bit: numpy PCG64 seeded from (seed, family name).

Spec strings (:func:`canloop.config.delays.parse_delay`): ``FAMILY:MEAN,STD`` in seconds, e.g. ``normal:0.165,0.04``.
"""

from __future__ import annotations

import functools
import math
import zlib
from dataclasses import dataclass

import numpy as np

from canloop.errors import InputError

SQRT3 = math.sqrt(3.0)
_RELATIVE_TOL = 1e-7  # the solved distribution's moments must be this close to the asked ones


def seeded_rng(name: str, seed: int) -> np.random.Generator:
    """The stream of sequence ``name`` for ``seed`` (the one seeding rule of every delay sequence)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(name.encode())]))


def seeded_rngs(name: str, seeds) -> list[np.random.Generator]:
    """:func:`seeded_rng` of each seed, the same streams to the bit, for many seeds at once (a sweep's block).

    numpy's SeedSequence hashes each entropy in Python-level steps (15 us a seed, 10 times the draw of a 40 s
    run); here the hashing of every seed's entropy ``[seed, crc32(name)]`` is done by numpy's uint32 arithmetic
    over all seeds at once, as :class:`numpy.random.SeedSequence` does it for one (its ``mix_entropy`` and
    ``generate_state``: Melissa O'Neill's seed_seq, pool of 4 words), and each PCG64 is seeded from its 4 words by
    numpy itself (1.3 us). A seed of 2**32 or more (more than one entropy word) takes numpy's SeedSequence.
    tests/test_delays.py holds every stream equal to :func:`seeded_rng`'s."""
    seeds = [int(seed) for seed in seeds]
    small = np.array([0 <= seed < 2**32 for seed in seeds], bool)
    words = _seed_words(np.array([seed if ok else 0 for seed, ok in zip(seeds, small)], np.uint32),
                        zlib.crc32(name.encode()))
    return [np.random.Generator(np.random.PCG64(_Words(words[i]))) if small[i] else seeded_rng(name, seed)
            for i, seed in enumerate(seeds)]


_U32 = 0xFFFFFFFF


def _seed_words(seeds: np.ndarray, word: int) -> np.ndarray:
    """``SeedSequence([seed, word]).generate_state(4, np.uint64)`` of each seed (one uint32 word each), (N, 4)."""
    init_a, mult_a, init_b, mult_b = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
    mix_l, mix_r = np.uint32(0xCA01F9DD), np.uint32(0x4973F715)
    const = [init_a]  # the hash constant runs the same for every seed: a Python int, kept to 32 bits

    def hashmix(value: np.ndarray) -> np.ndarray:
        value = value ^ np.uint32(const[0])
        const[0] = (const[0] * mult_a) & _U32
        value = value * np.uint32(const[0])
        return value ^ (value >> np.uint32(16))

    def mix(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        result = mix_l * x - mix_r * y
        return result ^ (result >> np.uint32(16))

    zero = np.zeros_like(seeds)
    entropy = [seeds, np.full_like(seeds, word)]
    pool = [hashmix(entropy[i] if i < len(entropy) else zero) for i in range(4)]  # mix_entropy
    for src in range(4):
        for dst in range(4):
            if src != dst:
                pool[dst] = mix(pool[dst], hashmix(pool[src]))
    state = np.empty((seeds.size, 8), np.uint32)  # generate_state(4, uint64): 8 words, cycling over the pool
    hash_b = init_b
    for i in range(8):
        value = pool[i % 4] ^ np.uint32(hash_b)
        hash_b = (hash_b * mult_b) & _U32
        value = value * np.uint32(hash_b)
        state[:, i] = value ^ (value >> np.uint32(16))
    return state.astype("<u4").view("<u8").astype(np.uint64)


class _Words(np.random.bit_generator.ISeedSequence):
    """A seed sequence whose state is already generated (a row of :func:`_seed_words`): what PCG64 asks of it,
    ``generate_state(4, np.uint64)``, and nothing else."""

    __slots__ = ("words",)

    def __init__(self, words: np.ndarray) -> None:
        self.words = words

    def generate_state(self, n_words, dtype=np.uint32):
        if n_words != self.words.size or (dtype is not np.uint64 and np.dtype(dtype) != np.uint64):
            raise ValueError("this seed sequence holds 4 words of 64 bits (PCG64's state)")
        return self.words


class Unreachable(InputError):
    """The family cannot have this (mean, std) on [0, h)."""


# -- gamma truncated to [0, upper) ---------------------------------------------------------------------------

def truncated_gamma_moments(shape: float, scale: float, upper_s: float) -> tuple[float, float]:
    """Mean and std of gamma(shape, scale) truncated to [0, upper): E[X^j | X < u] through P(shape + j, u/scale)."""
    from scipy import special

    x = upper_s / scale
    mass = special.gammainc(shape, x)
    m1 = special.gammainc(shape + 1, x) * shape * scale / mass
    m2 = special.gammainc(shape + 2, x) * shape * (shape + 1) * scale**2 / mass
    return float(m1), math.sqrt(max(float(m2 - m1 * m1), 0.0))


@functools.lru_cache(maxsize=4096)
def solve_truncated_gamma(mean_s: float, std_s: float, upper_s: float) -> tuple[tuple[float, float], bool]:
    """Gamma (shape, scale) whose truncation to [0, upper) has the given mean and std, and whether it does.

    Starts from the method of moments and corrects for the truncation (which matters for ``gam``: its long tail
    passes h, so the untruncated moments would give statistics 3 % low). Returns the start and False when the
    root finder does not reach the moments (the family cannot have them).
    """
    from scipy import optimize

    def residual(log_params):
        m1, sd = truncated_gamma_moments(*np.exp(log_params), upper_s)
        return np.array([m1 / mean_s - 1.0, sd / std_s - 1.0])

    start = np.log([(mean_s / std_s) ** 2, std_s**2 / mean_s])
    with np.errstate(all="ignore"):
        sol = optimize.root(residual, start, tol=1e-12)
        ok = bool(sol.success) and bool(np.all(np.isfinite(sol.x)))
        if ok:
            ok = bool(np.max(np.abs(residual(sol.x))) < _RELATIVE_TOL)
    shape, scale = np.exp(sol.x) if ok else np.exp(start)
    return (float(shape), float(scale)), ok


# -- normal truncated to [0, upper) --------------------------------------------------------------------------

def truncated_normal_moments(mu: float, sigma: float, upper_s: float) -> tuple[float, float]:
    """Mean and std of N(mu, sigma^2) truncated to [0, upper), in closed form.

    With alpha = -mu / sigma, beta = (upper - mu) / sigma and Z = Phi(beta) - Phi(alpha):
    mean = mu + sigma (phi(alpha) - phi(beta)) / Z,
    var = sigma^2 [1 + (alpha phi(alpha) - beta phi(beta)) / Z - ((phi(alpha) - phi(beta)) / Z)^2].
    Z and the ratios are taken in log space on the side of the tail the interval is in, so an interval far in a
    tail (the truncated exponentials' limit) keeps its digits (scipy's truncnorm.stats gives the same numbers
    about 100 times slower, which the root finder would pay at every step).
    """
    from scipy import special

    alpha, beta = -mu / sigma, (upper_s - mu) / sigma
    if alpha > 0.0:  # the interval is in the upper tail: survival functions, mirrored
        log_z = special.log_ndtr(-alpha) + math.log1p(-math.exp(special.log_ndtr(-beta) - special.log_ndtr(-alpha)))
    else:
        log_z = special.log_ndtr(beta) + math.log1p(-math.exp(special.log_ndtr(alpha) - special.log_ndtr(beta)))
    log_phi = lambda x: -0.5 * x * x - 0.5 * math.log(2.0 * math.pi)  # noqa: E731
    ra, rb = math.exp(log_phi(alpha) - log_z), math.exp(log_phi(beta) - log_z)
    mean = mu + sigma * (ra - rb)
    var = sigma * sigma * (1.0 + alpha * ra - beta * rb - (ra - rb) ** 2)
    return float(mean), math.sqrt(max(float(var), 0.0))


@functools.lru_cache(maxsize=4096)
def solve_truncated_normal(mean_s: float, std_s: float, upper_s: float) -> tuple[tuple[float, float], bool]:
    """(mu, sigma) of the normal whose truncation to [0, upper) has the given mean and std, and whether it does."""
    from scipy import optimize

    def residual(p):
        mu, sigma = p[0] * upper_s, math.exp(min(p[1], 50.0)) * upper_s
        try:
            m, s = truncated_normal_moments(mu, sigma, upper_s)
        except (OverflowError, ValueError, ZeroDivisionError):  # a step far outside: no mass left in [0, h)
            return np.array([1e3, 1e3])
        return np.array([(m - mean_s) / upper_s, s / std_s - 1.0])

    best = None
    # the untruncated guess first; then far-off centres (the truncated exponentials' side of the region)
    for mu0, sigma0 in ((mean_s, std_s), (mean_s, 2 * std_s), (-upper_s, upper_s), (2 * upper_s, upper_s)):
        with np.errstate(all="ignore"):
            try:
                sol = optimize.root(residual, [mu0 / upper_s, math.log(sigma0 / upper_s)], tol=1e-13)
            except (ValueError, FloatingPointError):  # pragma: no cover - scipy's own domain errors
                continue
            if not np.all(np.isfinite(sol.x)):
                continue
            err = float(np.max(np.abs(residual(sol.x))))
        if best is None or err < best[1]:
            best = (sol.x, err)
        if err < _RELATIVE_TOL * 1e-2:
            break
    if best is None or best[1] >= _RELATIVE_TOL:
        return (mean_s, std_s), False
    return (float(best[0][0] * upper_s), float(math.exp(best[0][1]) * upper_s)), True


def truncated_normal_quantile(u, a: float, b: float, loc: float, scale: float) -> np.ndarray:
    """``scipy.stats.truncnorm.ppf(u, a, b, loc=loc, scale=scale)`` with scipy.special alone: scipy's own
    algorithm (``truncnorm_gen._ppf`` and ``rv_continuous.ppf`` of scipy 1.17), the same special functions on the
    same arrays in the same order, so the same numbers. Importing scipy.stats costs 0.5-1 s, more than the whole
    compute of a 10 000-experiment sweep's normal rows; tests/test_distributions.py holds the two equal.

    The standardised quantile x of q in (0, 1) solves Phi(x) = Phi(a) + q (Phi(b) - Phi(a)), taken in log space
    from the tail nearer the interval (``ndtri_exp``): for a < 0 from the left, else mirrored from the right with
    1 - q. q = 0 and 1 give the bounds a and b; anything else NaN. Returns x * scale + loc, u's shape."""
    from scipy import special

    u = np.asarray(u, float)
    out = np.full(u.shape, np.nan)
    out[u == 0] = a * scale + loc
    out[u == 1] = b * scale + loc
    inside = (0 < u) & (u < 1)
    if not inside.any():
        return out
    q = u[inside]
    q, a_, b_ = np.broadcast_arrays(q, np.asarray(a, float), np.asarray(b, float))
    left = a_ < 0
    x = np.empty_like(q)
    if left.any():
        ql, al, bl = q[left], a_[left], b_[left]
        x[left] = special.ndtri_exp(_log_sum(special.log_ndtr(al), np.log(ql) + _log_gauss_mass(al, bl)))
    right = ~left
    if right.any():
        qr, ar, br = q[right], a_[right], b_[right]
        x[right] = -special.ndtri_exp(_log_sum(special.log_ndtr(-br), np.log1p(-qr) + _log_gauss_mass(ar, br)))
    out[inside] = x * scale + loc
    return out


def _log_sum(log_p, log_q):
    """log(p + q) from log p and log q (scipy.stats' ``_log_sum``)."""
    from scipy import special

    return special.logsumexp([log_p, log_q], axis=0)


def _log_gauss_mass(a, b):
    """log(Phi(b) - Phi(a)), elementwise, from the left tail (mirrored when a > 0), central intervals by log1p
    (scipy.stats' ``_log_gauss_mass``)."""
    from scipy import special

    left, right = b <= 0, a > 0
    central = ~(left | right)
    out = np.full_like(a, fill_value=np.nan, dtype=np.complex128)

    def mass_left(lo, hi):  # log(Phi(hi) - Phi(lo)): logsumexp with -exp(x) = exp(x + pi i)
        return special.logsumexp([special.log_ndtr(hi), special.log_ndtr(lo) + np.pi * 1j], axis=0)

    if a[left].size:
        out[left] = mass_left(a[left], b[left])
    if a[right].size:
        out[right] = mass_left(-b[right], -a[right])
    if a[central].size:
        out[central] = special.log1p(-special.ndtr(a[central]) - special.ndtr(-b[central]))
    return np.real(out)


# -- the families --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DelayFamily:
    """A family: ``solve(mean, std, h)`` gives its parameters (or raises :class:`Unreachable`), ``quantile``
    maps uniform numbers in [0, 1) to delays in [0, h)."""

    name: str
    describe: str
    reach: str  # what it can reach, for the error message

    def parameters(self, mean_s: float, std_s: float, h: float) -> tuple[float, float]:
        check_statistics(self.name, mean_s, std_s, h)
        params, ok = self._solve(mean_s, std_s, h)
        if not ok:
            raise Unreachable(f"{self.name} with mean {mean_s:g} s cannot have std {std_s:g} s on [0, h = {h:g} s) "
                              f"({self.reach})")
        return params

    def draw(self, u: np.ndarray, mean_s: float, std_s: float, h: float) -> np.ndarray:
        """Delays from uniforms u in [0, 1): the truncated distribution's quantiles (std 0: the constant mean)."""
        if std_s == 0.0:
            return np.full(u.shape, float(mean_s))
        values = self._quantile(u, self.parameters(mean_s, std_s, h), h)
        return np.clip(values, 0.0, math.nextafter(h, 0.0))

    # each family overrides these two
    def _solve(self, mean_s, std_s, h):  # pragma: no cover - abstract
        raise NotImplementedError

    def _quantile(self, u, params, h):  # pragma: no cover - abstract
        raise NotImplementedError


class _Uniform(DelayFamily):
    def _solve(self, mean_s, std_s, h):
        lo, hi = mean_s - SQRT3 * std_s, mean_s + SQRT3 * std_s
        tol = 1e-12 * h
        return (max(lo, 0.0), min(hi, h)), lo >= -tol and hi <= h + tol

    def _quantile(self, u, params, h):
        lo, hi = params
        return lo + (hi - lo) * u


class _Normal(DelayFamily):
    def _solve(self, mean_s, std_s, h):
        return solve_truncated_normal(float(mean_s), float(std_s), float(h))

    def _quantile(self, u, params, h):
        mu, sigma = params
        return truncated_normal_quantile(u, -mu / sigma, (h - mu) / sigma, mu, sigma)


class _Gamma(DelayFamily):
    def _solve(self, mean_s, std_s, h):
        return solve_truncated_gamma(float(mean_s), float(std_s), float(h))

    def _quantile(self, u, params, h):
        from scipy import special

        shape, scale = params
        return scale * special.gammaincinv(shape, u * special.gammainc(shape, h / scale))


class _InvertedGamma(DelayFamily):
    def _solve(self, mean_s, std_s, h):
        if mean_s == 0.0:
            return (0.0, 0.0), False
        return solve_truncated_gamma(float(h - mean_s), float(std_s), float(h))

    def _quantile(self, u, params, h):
        return h - _Gamma._quantile(self, u, params, h)


FAMILIES: dict[str, DelayFamily] = {
    f.name: f
    for f in (
        _Uniform("uniform", "uniform on [m - sqrt(3) s, m + sqrt(3) s]", "needs std <= min(mean, h - mean) / sqrt(3)"),
        _Normal("normal", "normal truncated to [0, h)", "at small means the std can reach about the mean"),
        _Gamma("gamma", "gamma truncated to [0, h)", "the std is bounded by the power law's x^(k-1) on [0, h)"),
        _InvertedGamma("invgamma", "h minus a truncated gamma variable", "the gamma region mirrored about h/2"),
    )
}


def check_statistics(family: str, mean_s: float, std_s: float, h: float) -> None:
    """A mean in [0, h) and a std >= 0 (what every family needs before solving)."""
    if not (math.isfinite(mean_s) and 0.0 <= mean_s < h):
        raise InputError(f"{family} mean {mean_s!r} s: must be in [0, h) = [0, {h:g}) s")
    if not (math.isfinite(std_s) and std_s >= 0.0):
        raise InputError(f"{family} std {std_s!r} s: must be a number >= 0")
    if std_s > 0.0 and mean_s == 0.0:
        raise Unreachable(f"{family} with mean 0 s cannot have std {std_s:g} s (every delay would be 0)")


def family_spec(family: str, mean_s: float, std_s: float) -> str:
    """The delay spec of a family's cell; its numbers read back to the same floats (``repr``)."""
    return f"{family}:{float(mean_s)!r},{float(std_s)!r}"
