"""Pole placement with integral action by the Diophantine equation (section 3.2, eqs. 22-23), for any order.

Polynomials are coefficient arrays in q^-1, constant term first: ``[p_0, p_1, ...]`` = p_0 + p_1 q^-1 + ...

With A = 1 - a_1 q^-1 - ... - a_n q^-n and B = b_1 q^-1 + ... + b_nb q^-nb (the identified model), the controller
R u = T r - S y solves

    A R + B S = Am Ao                                                            (the Diophantine equation)
    R = (1 - q^-1) R'   (integral action),   T = Am(1) / B(1) * Ao

deg R' = nb - 1, deg S = n, so Am Ao has degree n + nb. For the paper's plant (n = 2) and model 1 (nb = 2) this
is eq. 22: R = (1 - q^-1)(1 + r_11 q^-1), so u(k) = -(r_11 - 1) u(k-1) + r_11 u(k-2) - s_0 y(k) - s_1 y(k-1)
- s_2 y(k-2) + P_s/(b_11 + b_12) Ao r(k). For model 2 (nb = 3) eq. 23: R = (1 - q^-1)(1 + r_22 q^-1 + r_32 q^-2).

Where the poles go (:meth:`DesignSpec.closed_loop`):

- Am, the dominant closed-loop pair: the discretisation (poles e^{s h}) of s^2 + 2 z_m w_m s + w_m^2, w_m = 1.8
  rad/s, z_m = 0.7 (section 3.2); or the continuous-time poles ``am_poles``.
- Ao, the observer: the pair of w_o = 3.6 rad/s, z_o = 0.7 (section 3.2), or the poles ``ao_poles``; then every
  further pole the degree n + nb needs at p_x (``extra_pole``). For the paper's plant model 1 needs none and model
  2 one: its Diophantine has degree 5 while Am Ao has degree 4, and the paper does not say where the fifth
  closed-loop pole goes. We put it at p_x = 0 (the origin) by default and treat it as part of the observer (it
  appears in T too, so the reference response is B Am(1) / (B(1) Am) for both models); `canloop table
  --sensitivity` shows the alternative p_x = e^{-w_o h}. When the degree leaves room for one observer pole only
  (a first-order plant's model 2), it is the real pole e^{-w_o h}, the observer's bandwidth; when it leaves none
  (a first-order plant's model 1, degree 2), Ao = 1.

:class:`Designer` is the controller's design part: pole placement on every new estimate, keeping the last good
R, S, T when the design is refused (``design_refused`` in its ``events``).
"""

from __future__ import annotations

import functools
import math
from collections import Counter
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from canloop import paper
from canloop.lanes import all_finite, compensated_total, is_finite, maximum, stack, total, unstack



def discrete_second_order(w_rad_s: float, zeta: float, h: float) -> np.ndarray:
    """[1, c_1, c_2]: the monic polynomial in q^-1 whose roots are e^{s h}, s^2 + 2 zeta w s + w^2 = 0."""
    if zeta < 1.0:
        sigma, wd = zeta * w_rad_s, w_rad_s * math.sqrt(1.0 - zeta * zeta)
        return np.array([1.0, -2.0 * math.exp(-sigma * h) * math.cos(wd * h), math.exp(-2.0 * sigma * h)])
    r = np.roots([1.0, 2.0 * zeta * w_rad_s, w_rad_s**2])
    return np.real(np.poly(np.exp(r * h)))


def discrete_poles(poles_s, h: float) -> np.ndarray:
    """The monic polynomial in q^-1 whose roots are e^{s h} for the continuous-time poles ``poles_s`` (complex
    ones in conjugate pairs), real coefficients."""
    out = np.array([1.0])
    for s in poles_s:
        out = np.convolve(out, [1.0, -np.exp(complex(s) * h)])
    return np.real(out)


@dataclass(frozen=True)
class DesignChoice:
    """The loop's design choices, without h (a loop file's ``[design]``): the dominant pair (w_m, z_m) and the
    observer pair (w_o, z_o) of section 3.2, or explicit continuous-time poles as (re, im) pairs, Am's and the
    observer's; the poles beyond them go to ``extra_pole`` (:class:`DesignSpec`)."""

    wm_rad_s: float = paper.WM_RAD_S
    zeta_m: float = paper.ZM
    wo_rad_s: float = paper.WO_RAD_S
    zeta_o: float = paper.ZO
    am_poles: tuple[tuple[float, float], ...] | None = None
    ao_poles: tuple[tuple[float, float], ...] | None = None

    def spec(self, h: float, extra_pole: float = 0.0) -> "DesignSpec":
        def poles(pairs):
            return None if pairs is None else tuple(complex(re, im) for re, im in pairs)

        return DesignSpec(h=h, wm=self.wm_rad_s, zm=self.zeta_m, wo=self.wo_rad_s, zo=self.zeta_o,
                          extra_pole=extra_pole, am_poles=poles(self.am_poles), ao_poles=poles(self.ao_poles))


@dataclass(frozen=True)
class DesignSpec:
    h: float = paper.H_S
    wm: float = paper.WM_RAD_S
    zm: float = paper.ZM
    wo: float = paper.WO_RAD_S
    zo: float = paper.ZO
    extra_pole: float = 0.0  # p_x: where the closed-loop poles beyond Am and Ao go (model 2's fifth for n = 2)
    max_condition: float = 1e9  # Sylvester matrix condition number beyond which A and B share a factor
    # explicit continuous-time poles (complex in conjugate pairs) in place of (wm, zm) and (wo, zo): None, the pairs
    am_poles: tuple[complex, ...] | None = None
    ao_poles: tuple[complex, ...] | None = None

    @cached_property
    def Am(self) -> np.ndarray:
        if self.am_poles is not None:
            return discrete_poles(self.am_poles, self.h)
        return discrete_second_order(self.wm, self.zm, self.h)

    @cached_property
    def Am_sum(self) -> float:
        """Am(1), the closed-loop polynomial's static gain (P_s of eqs. 22-23)."""
        return float(self.Am.sum())

    @cached_property
    def Ao(self) -> np.ndarray:
        """The observer's own poles: ``ao_poles`` or the pair (wo, zo) (before any p_x: :meth:`observer`)."""
        if self.ao_poles is not None:
            return discrete_poles(self.ao_poles, self.h)
        return discrete_second_order(self.wo, self.zo, self.h)

    @cached_property
    def _by_degree(self) -> dict:
        """(n_a, nb) -> (observer, closed loop, observer as floats, closed loop as floats), filled on first use: a
        dict in the instance, cheaper per sample than an lru_cache that hashes the whole spec at every call."""
        return {}

    def _polynomials(self, nb: int, n_a: int = 2) -> tuple:
        got = self._by_degree.get((n_a, nb))
        if got is None:
            room = n_a + nb - (len(self.Am) - 1)  # the observer's degree: what the Diophantine needs beyond Am
            Ao = self.Ao
            if room < len(Ao) - 1:
                if self.ao_poles is not None or room < 0:
                    raise DesignRefused(
                        f"the closed loop of a plant of order {n_a} with {nb} numerator coefficients has degree "
                        f"{n_a + nb}: Am ({len(self.Am) - 1} poles) and the observer ({len(Ao) - 1}) do not fit")
                # the default pair does not fit: one real pole at the observer's bandwidth, or none
                Ao = np.array([1.0, -math.exp(-self.wo * self.h)]) if room == 1 else np.array([1.0])
            for _ in range(room - (len(Ao) - 1)):
                Ao = np.convolve(Ao, [1.0, -self.extra_pole])
            Ac = np.convolve(self.Am, Ao)
            got = self._by_degree[(n_a, nb)] = (Ao, Ac, [float(v) for v in Ao], [float(v) for v in Ac])
        return got

    def observer(self, nb: int, n_a: int = 2) -> np.ndarray:
        """Ao, times (1 - p_x q^-1) for each closed-loop pole beyond deg Am + deg Ao (one for model 2 of n = 2)."""
        return self._polynomials(nb, n_a)[0]

    def closed_loop(self, nb: int, n_a: int = 2) -> np.ndarray:
        """Am Ao (1 - p_x q^-1)^(n_a + nb - 4): the right-hand side of the Diophantine equation."""
        return self._polynomials(nb, n_a)[1]


@dataclass(frozen=True)
class RST:
    """R u(k) = T r(k) - S y(k); coefficient tuples in q^-1, constant term first."""

    R: tuple[float, ...]  # monic, contains (1 - q^-1)
    S: tuple[float, ...]
    T: tuple[float, ...]
    condition: float


class DesignRefused(ValueError):
    """The model admits no well-posed design (A and B nearly share a factor, or B(1) is nearly zero)."""


@functools.lru_cache(maxsize=16)
def _sylvester_pattern(len_ai: int, len_b: int, n_r: int, n_s: int) -> np.ndarray:
    """Indices into [A(1 - q^-1) coefficients, B coefficients, 0] that form the Sylvester matrix."""
    n = n_r + n_s
    zero = len_ai + len_b
    idx = np.full((n, n), zero, dtype=np.intp)
    for j in range(1, n + 1):
        for i in range(1, n_r + 1):
            if 0 <= j - i < len_ai:
                idx[j - 1, i - 1] = j - i
        for i in range(n_s):
            if 0 <= j - i < len_b:
                idx[j - 1, n_r + i] = len_ai + j - i
    return idx


def _linalg_kernels():
    """numpy's own LAPACK kernels for the singular values and the solve, without np.linalg's per-call wrapper
    (type checks, errstate) that costs more than the 5x5 arithmetic: the same functions np.linalg.svd
    (compute_uv=False) and np.linalg.solve call, with the same signature, so the same bits. The public functions
    where numpy does not have them."""
    try:
        from numpy.linalg import _umath_linalg

        svd, solve1 = _umath_linalg.svd, _umath_linalg.solve1
    except (ImportError, AttributeError):  # pragma: no cover - another numpy's layout
        return (lambda M: np.linalg.svd(M, compute_uv=False)), (lambda M, b: np.linalg.solve(M, b[..., None])[..., 0])
    return (lambda M: svd(M, signature="d->d")), (lambda M, b: solve1(M, b, signature="dd->d"))


_singular_values, _solve = _linalg_kernels()


def _system(A, B, Ac):
    """The Sylvester system of A (1 - q^-1) R' + B S = Ac on lanes (:mod:`canloop.lanes`): A, B
    coefficient lanes (B[0] = 0), Ac floats. Returns (M, rhs, n_r): M (n, n) and rhs (n,) for one experiment's
    floats, (N, n, n) and (N, n) for lanes of N; n_r = nb - 1 unknowns r'_1.. before s_0..s_na."""
    ai = [x - y for x, y in zip(list(A) + [0.0], [0.0] + list(A))]  # A (1 - q^-1)
    nb, na = len(B) - 1, len(A) - 1
    n_r, n_s = nb - 1, na + 1  # unknowns r'_1..r'_{nb-1}, s_0..s_na
    n = n_r + n_s  # = na + nb, the degree of the closed-loop polynomial
    ac = [float(v) for v in Ac[: n + 1]] + [0.0] * max(0, n + 1 - len(Ac))
    # Row j - 1 holds the coefficient of q^-j. Column i of the R' block is A(1 - q^-1) shifted by i (i >= 1),
    # column i of the S block is B shifted by i (i >= 0): the Sylvester matrix, gathered from the coefficients
    # through an index pattern that depends only on the degrees.
    values, pattern = stack(ai + list(B) + [0.0]), _sylvester_pattern(len(ai), len(B), n_r, n_s)
    M = values[pattern] if values.ndim == 1 else values[:, pattern]
    rhs = stack([ac[j] - (ai[j] if j < len(ai) else 0.0) for j in range(1, n + 1)])
    return M, rhs, n_r


def _polynomials_of(x, n_r: int):
    """(R = (1 - q^-1) R', S) from the Sylvester solution x = [r'_1.., s_0..] on lanes, R' = [1, r'_1 ..]."""
    Rp = [1.0] + x[:n_r]
    return [p - q for p, q in zip(Rp + [0.0], [0.0] + Rp)], x[n_r:]


def static_gain(theta, n_a: int):
    """B(1) = b_1 + .. + b_nb of theta = [a_1..a_n, b_1..b_nb] (:func:`canloop.lanes.compensated_total`) and
    whether there is a static gain to design for (theta finite, B(1) not nearly zero), on lanes."""
    b = theta[n_a:]
    b_sum = compensated_total(b)
    ok = (all_finite(theta) & is_finite(b_sum) & (abs(b_sum) >= 1e-6 * maximum(1.0, total(map(abs, b))))
          & (abs(b_sum) >= 1e-9))
    return b_sum, ok


def diophantine(A, B, Ac, max_condition: float = 1e12) -> tuple[tuple[float, ...], tuple[float, ...], float]:
    """Solve A (1 - q^-1) R' + B S = Ac for monic R' (deg nb - 1) and S (deg na), B[0] = 0.

    Returns (R = (1 - q^-1) R', S, cond) where cond is the Sylvester matrix's 2-norm condition number; raises
    DesignRefused when it exceeds max_condition (a near-common factor of A (1 - q^-1) and B).
    """
    Mn, rhs, n_r = _system([float(v) for v in A], [float(v) for v in B], Ac)
    sv = _singular_values(Mn)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    if not math.isfinite(cond) or cond > max_condition:
        raise DesignRefused(f"Sylvester matrix condition {cond:.3g}: A and B (nearly) share a factor")
    R, S = _polynomials_of(_solve(Mn, rhs).tolist(), n_r)
    return tuple(R), tuple(S), cond


def pole_placement(theta, spec: DesignSpec, n_a: int = 2) -> RST:
    """The RST controller of eq. 22 (model 1) or eq. 23 (model 2) for the estimate theta = [a_1..a_n, b_1..b_nb]
    (eq. 20/21 order), n = ``n_a``."""
    th = [float(v) for v in theta]
    b = th[n_a:]
    b_sum, ok = static_gain(th, n_a)
    if not ok:
        raise DesignRefused(f"B(1) = {b_sum:.3g} is (nearly) zero: no static gain to design for")
    A = [1.0] + [-v for v in th[:n_a]]
    _, _, observer, closed_loop = spec._polynomials(len(b), n_a)
    R, S, cond = diophantine(A, [0.0] + b, closed_loop, spec.max_condition)
    gain = spec.Am_sum / b_sum
    return RST(R, S, tuple(gain * v for v in observer), cond)


class Designer:
    """The controller's design: R, S, T for each new model (:func:`pole_placement`), the last good ones kept when
    the design is refused (a near-common factor of A and B, or B(1) near zero: ``design_refused``)."""

    def __init__(self, spec: DesignSpec, n_a: int = 2, events: Counter | None = None):
        self.spec = spec
        self.n_a = int(n_a)
        self.events: Counter[str] = Counter() if events is None else events
        self.rst: RST | None = None

    def initial(self, theta) -> RST | None:
        """The design for the initial model, None (not counted) when it is refused."""
        try:
            self.rst = pole_placement(theta, self.spec, self.n_a)
        except DesignRefused:
            self.rst = None
        return self.rst

    def redesign(self, theta) -> RST | None:
        """The design for the model ``theta``; when refused, the last good one (counted)."""
        try:
            self.rst = pole_placement(theta, self.spec, self.n_a)
        except DesignRefused:
            self.events["design_refused"] += 1
        return self.rst


# -- the same lane functions over a stack of N experiments (canloop.lanes), the N systems in one LAPACK call -----------

def pole_placement_batch(theta: np.ndarray, spec: DesignSpec, n_a: int = 2, b_sum: np.ndarray | None = None):
    """:func:`pole_placement` for N estimates at once, theta (N, n_a + nb): the same lane functions
    (:func:`static_gain`, the Sylvester system, R from its solution, T) on lanes of N, the N systems solved by one
    call of numpy's LAPACK solve on the stack (the kernel :func:`diophantine` calls, so a row gives the scalar
    design's bits), the same refusals.

    Returns (R (N, nb + 1), S (N, n_a + 1), T (N, len Ao), ok (N,)): rows where ``ok`` is False are refused (their
    R, S, T are NaN; the caller keeps the last good ones, as :class:`Designer` does).

    The condition number: the scalar path takes the singular values of every matrix (3.7 us each); here a bound
    decides most rows (cond_2 <= ||M||_F^n / |det M|, det from LU), and only rows the bound cannot clear get their
    singular values, so every row's decision is the scalar one's.

    ``b_sum``: B(1) of each row as :func:`static_gain` gives it, when the caller has it already (the gain band's
    projection sums the same b of the same theta)."""
    theta = np.asarray(theta, float)
    th = unstack(theta)
    nb = theta.shape[1] - n_a
    _, _, observer, closed_loop = spec._polynomials(nb, n_a)
    with np.errstate(invalid="ignore", over="ignore"):
        b_sum_own, ok = static_gain(th, n_a)
    b_sum = b_sum_own if b_sum is None else b_sum
    ok = np.array(ok, bool)
    A = [1.0] + [-v for v in th[:n_a]]
    M, rhs, n_r = _system(A, [0.0] + th[n_a:], closed_loop)
    n = M.shape[-1]
    if not ok.all():
        M[~ok] = np.eye(n)  # refused already: a harmless system in their place (a singular one stops the stack)
    det = np.linalg.det(M)
    frob = np.sqrt(np.einsum("nij,nij->n", M, M))
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        bound = frob ** n / np.abs(det)
    # half the threshold: the determinant's own rounding (relative cond * eps) cannot carry a cleared row over it
    clear = ok & np.isfinite(bound) & (bound <= 0.5 * spec.max_condition)
    unclear = ok & ~clear
    if unclear.any():
        sv = np.linalg.svd(M[unclear], compute_uv=False)
        with np.errstate(divide="ignore", invalid="ignore"):
            cond = np.where(sv[:, -1] > 0, sv[:, 0] / sv[:, -1], np.inf)
        good = np.isfinite(cond) & (cond <= spec.max_condition)
        idx = np.flatnonzero(unclear)
        ok[idx[~good]] = False
        M[idx[~good]] = np.eye(n)
    x = _solve(M, rhs)  # numpy's stacked LAPACK gesv, the kernel diophantine calls (one right-hand side)
    R, S = _polynomials_of(unstack(x), n_r)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        gain = spec.Am_sum / b_sum
        T = [gain * v for v in observer]
    R, S, T = stack(R), stack(S), stack(T)
    if not ok.all():
        R[~ok], S[~ok], T[~ok] = np.nan, np.nan, np.nan
    return R, S, T, ok
