"""Output-error simulation of the nominal plant and its extensions, the machinery of ``canloop diagnose``.

The nominal simulation drives the nominal plant (eq. 1, or ``--plant``) with the recorded control values, each
u(k) held from its sampling instant t_k (what model 1, eqs. 7-11, assumes). Every extension changes one thing on
the way from u to y (the order of :mod:`canloop.plant.effects`) and is simulated exactly:

- on the sample grid, a held input delayed by tau = d h + tau' is the ARX model of eqs. 14-19 with the integer
  part d shifting Gamma_2, Gamma_3 (:func:`canloop.plant.discrete_parameters`), run with ``scipy.signal.lfilter``;
- an input change at an arbitrary instant (measured t_act, a load step between samples) uses the continuous step
  response, in closed form from the modes of A.

The unknown initial state x(t_0) enters every model linearly (the free response C Phi^k x_0) and is fitted with
the other linear parameters, so that a record that does not start at rest is not mistaken for a cause.

Closed loop: with white measurement noise v, the output error of the true model is v(k), and the simulated output
at t_k depends on u(0..k-1) only, which depend on v(0..k-1): residual and regressors are uncorrelated, so the
output-error fit stays consistent with the controller in the loop (it would not be with process noise).
"""

from __future__ import annotations

import contextlib
import copy
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from canloop.plant import ContinuousPlant, zoh


# -- BLAS threads ------------------------------------------------------------------------------------------------

_BLAS_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads64_",
                 "openblas_set_num_threads")
_BLAS_GETTERS = ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads", "openblas_get_num_threads64_",
                 "openblas_get_num_threads")


def _loaded_openblas() -> list[tuple]:
    """(get, set) ctypes functions of every OpenBLAS the process has loaded (numpy and scipy each ship one)."""
    import ctypes
    import os

    try:
        with open("/proc/self/maps") as maps:
            paths = sorted({line.split()[-1] for line in maps if "openblas" in line.rsplit("/", 1)[-1].lower()})
    except OSError:  # not Linux: leave the thread counts alone
        return []
    found = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path, mode=os.RTLD_NOLOAD | os.RTLD_LAZY)
        except OSError:
            continue
        get = next((getattr(lib, n) for n in _BLAS_GETTERS if hasattr(lib, n)), None)
        put = next((getattr(lib, n) for n in _BLAS_SETTERS if hasattr(lib, n)), None)
        if get is not None and put is not None:
            get.restype = ctypes.c_int
            found.append((get, put))
    return found


@contextlib.contextmanager
def single_threaded_blas():
    """Run the block with one BLAS thread, then restore the previous counts.

    Diagnosis works on matrices of a few hundred rows, where OpenBLAS's threads gain little on a quiet machine and
    lose a lot on a busy one: with two cores and another process running, a 182 x 182 ``eigh`` takes 12 ms with
    two threads (they spin waiting for each other) against 2.7 ms with one. The results are the same.
    """
    libs = _loaded_openblas()
    before = [get() for get, _ in libs]
    for _, put in libs:
        put(1)
    try:
        yield
    finally:
        for (_, put), n in zip(libs, before):
            put(n)


class NominalPlant:
    """The nominal plant sampled with period h on n samples: ARX forms, free response, step/impulse responses.

    ``jitter`` (seconds per sample, optional): sample k was read at t_k + jitter_k, as a node process that
    sampled late recorded it, instead of at t_k, and its update is applied that much later too (the loop acts on
    a reading once it is taken: the delay runs from the reading). The simulations then add, to first order,
    jitter_k dy/dt(t_k) for the reading and - sum_j jitter_j (w_j - w_(j-1)) g(t - t_j - tau) for the late
    steps, both by the same filters with C A for C (the output's rate, continuous across the input's steps for a
    plant whose relative degree is at least 2, C B = 0); the error left is of the order jitter^2 / 2 times the
    second derivative, under 0.2 % of an input step for a reading 30 ms late on eq. 1's plant. The free response
    is taken at the read instants exactly. With C B != 0 the jitter is not modelled (``jitter`` None).

    Any strictly proper plant of any order n >= 1: with a diagonalisable A (distinct poles, an integrator among
    them) the responses are in closed form from the modes; with a defective or nearly defective A (repeated
    poles: (s + 1)^3, a double integrator) the eigenvectors do not form a basis, and the responses come from
    Van Loan's augmented matrix exponential at each distinct instant (:meth:`_exact`), exact and slower."""

    def __init__(self, plant: ContinuousPlant, h: float, n: int, jitter: np.ndarray | None = None):
        self.plant, self.h, self.n = plant, float(h), int(n)
        A, B, C = plant.state_space
        self.A, self.B, self.C = A, B, C
        self.order = A.shape[0]
        Phi, _ = zoh(A, B, h)
        self.Phi = Phi
        # A(q^-1) of eq. 19: y(k) = a_1 y(k-1) + ... (same for every delay: the delay only moves the zeros)
        self.a = -np.real(np.poly(Phi))[1:]
        free = np.empty((n, self.order))
        M = np.eye(self.order)
        for k in range(n):
            free[k] = C @ M
            M = Phi @ M
        self.free = free  # column m: output from x_0 = e_m with zero input
        self._b_cache: dict[float, np.ndarray] = {}
        lam, V = np.linalg.eig(A)
        self._modal = bool(np.linalg.cond(V) < 1e8)
        if self._modal:
            self._lam = lam
            self._coef = (C @ V) * (np.linalg.solve(V, B))
        self.jitter = None
        self._rate: NominalPlant | None = None
        if (jitter is not None and np.max(np.abs(jitter)) > 1e-9 * self.h
                and abs(float(C @ B)) <= 1e-12 * max(float(np.abs(C) @ np.abs(B)), 1e-300)):
            self.jitter = np.asarray(jitter, float)
            rate = copy.copy(self)
            rate.jitter, rate._rate, rate._b_cache = None, None, {}
            # the rate's step response is C A int_0^t e^{As} ds B = C e^{At} B - C B = g(t)
            rate.C = C @ A
            t_read = np.arange(n) * self.h + self.jitter
            if self._modal:
                rate._coef = (C @ A @ V) * (np.linalg.solve(V, B))
                modes = np.exp(np.outer(t_read, lam))  # n x order
                self.free = np.real((modes * (C @ V)[None, :]) @ np.linalg.inv(V))
            else:
                self.free = np.einsum("j,kjm->km", C, self._transition(t_read))
            self._rate = rate

    def _jittered(self, w: np.ndarray) -> np.ndarray:
        """The input whose steps are those of w times the jitter of the sample each belongs to."""
        j = self.jitter if w.ndim == 1 else self.jitter[:, None]
        return np.cumsum(np.diff(w, axis=0, prepend=np.zeros((1,) + w.shape[1:])) * j, axis=0)

    def _read(self, y: np.ndarray, rate: np.ndarray, rate_late: np.ndarray) -> np.ndarray:
        """Outputs at the read instants, each input step late by its sample's jitter, from the outputs at the
        slots, their rates and the rates for the jittered steps (first order in the jitter)."""
        j = self.jitter if y.ndim == 1 else self.jitter[:, None]
        return y + j * rate - rate_late

    # -- on the grid ---------------------------------------------------------------------------------------------
    def b(self, tau: float) -> np.ndarray:
        """Numerator b_1, b_2, ... of the plant with input delay tau (eqs. 14-19, tau may exceed h)."""
        # delays are resolved to 10 us (far below what any record identifies): repeated searches hit the cache
        key = round(float(tau) * 1e5) / 1e5
        b = self._b_cache.get(key)
        if b is None:
            d = int(math.floor(key / self.h + 1e-12))
            b = self._b_from_step(key, d)
            if len(self._b_cache) > 4096:
                self._b_cache.clear()
            self._b_cache[key] = b
        return b

    def _b_from_step(self, tau: float, d: int) -> np.ndarray:
        """The numerator of eqs. 14-19 from the step response: B(q^-1) = A(q^-1) P(q^-1), P the sampled
        response to a unit input held on [tau, h + tau), p_k = S(k h - tau) - S(k h - h - tau) (S the step
        response, :meth:`step`: without a matrix exponential when A has modes). B has exactly order + d + 1 terms (Gamma_2 gives q^-(d+1) ..
        q^-(d+n), Gamma_3 one more), so the product truncated there is exact; same numbers as
        :func:`canloop.plant.discrete_parameters` to rounding."""
        n_b = self.order + d + 1
        kh = np.arange(n_b + 1) * self.h
        p = self.step(kh - tau) - self.step(kh - self.h - tau)
        alpha = np.concatenate([[1.0], -self.a])
        return np.convolve(alpha, p)[1:n_b + 1]

    def simulate(self, w: np.ndarray, tau: float = 0.0) -> np.ndarray:
        """Output at t_0..t_{n-1} from rest, plant input w(k) held from t_k + tau (w = 0 before t_0 + tau)."""
        b = self.b(tau)
        y = signal.lfilter(np.concatenate([[0.0], b]), np.concatenate([[1.0], -self.a]), w)
        if self._rate is None:
            return y
        return self._read(y, self._rate.simulate(w, tau), self._rate.simulate(self._jittered(w), tau))

    def simulate_many(self, W: np.ndarray, tau: float = 0.0) -> np.ndarray:
        """:meth:`simulate` of each column of W (n x G) in one call, all with the same delay tau."""
        b = self.b(tau)
        Y = signal.lfilter(np.concatenate([[0.0], b]), np.concatenate([[1.0], -self.a]), W, axis=0)
        if self._rate is None:
            return Y
        return self._read(Y, self._rate.simulate_many(W, tau), self._rate.simulate_many(self._jittered(W), tau))

    def simulate_delays(self, w: np.ndarray, taus: np.ndarray) -> np.ndarray:
        """:meth:`simulate` of one input for many delays, n x len(taus): the denominator A(q^-1) does not depend on
        the delay, so with z = w / A(q^-1) the output is sum_k b_k(tau) z(t - k): one filter, one product."""
        taus = np.asarray(taus, float)
        bs = [self.b(float(tau)) for tau in taus]
        nb = max(len(b) for b in bs)
        B = np.zeros((nb, len(bs)))
        for j, b in enumerate(bs):
            B[:len(b), j] = b
        z = signal.lfilter([1.0], np.concatenate([[1.0], -self.a]), w)
        n = len(w)
        Z = np.zeros((n, nb))
        for k in range(nb):  # column k: z delayed by k + 1 samples (b_1 multiplies w(k - 1))
            Z[k + 1:, k] = z[:n - k - 1]
        Y = Z @ B
        if self._rate is None:
            return Y
        return self._read(Y, self._rate.simulate_delays(w, taus), self._rate.simulate_delays(self._jittered(w), taus))

    def pulse_response(self, length: int) -> np.ndarray:
        """Output at t_0.. for a unit input held on [t_0, t_1) only."""
        w = np.zeros(length)
        w[0] = 1.0
        return self.simulate(w)

    # -- off the grid --------------------------------------------------------------------------------------------
    def step(self, t: np.ndarray) -> np.ndarray:
        """Continuous unit-step response S(t) (0 for t <= 0)."""
        t = np.asarray(t, float)
        out = np.zeros_like(t)
        pos = t > 0
        if not np.any(pos):
            return out
        tp = t[pos]
        if self._modal:
            acc = np.zeros(tp.shape, complex)
            for lam, c in zip(self._lam, self._coef):
                if abs(lam) < 1e-12:
                    acc += c * tp
                else:
                    acc += c * np.expm1(lam * tp) / lam
            out[pos] = acc.real
        else:
            out[pos] = self._exact(tp)[0]
        return out

    def impulse(self, t: np.ndarray) -> np.ndarray:
        """Continuous impulse response g(t) = C e^{A t} B (0 for t < 0)."""
        t = np.asarray(t, float)
        out = np.zeros_like(t)
        pos = t >= 0
        if self._modal:
            acc = np.zeros(t[pos].shape, complex)
            for lam, c in zip(self._lam, self._coef):
                acc += c * np.exp(lam * t[pos])
            out[pos] = acc.real
        else:
            out[pos] = self._exact(t[pos])[1]
        return out

    def _transition(self, t: np.ndarray) -> np.ndarray:
        """e^{A t_i} for each instant of the 1-D array t (len(t) x n x n), by the matrix exponential."""
        from scipy import linalg

        return linalg.expm(np.asarray(t, float)[:, None, None] * self.A[None, :, :])

    def _exact(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(S(t), g(t)) = (C int_0^t e^{As} ds B, C e^{At} B) at the instants t >= 0 (any shape), for any A:
        Van Loan's augmented matrix exponential (:func:`canloop.plant.zoh`), one per distinct instant."""
        from scipy import linalg

        t = np.asarray(t, float)
        distinct, inverse = np.unique(t.ravel(), return_inverse=True)
        n = self.order
        M = np.zeros((n + 1, n + 1))
        M[:n, :n], M[:n, n] = self.A, self.B
        S, g = np.empty(distinct.size), np.empty(distinct.size)
        for i0 in range(0, distinct.size, 4096):  # blocks keep the stack of exponentials small
            E = linalg.expm(distinct[i0:i0 + 4096, None, None] * M[None, :, :])
            S[i0:i0 + 4096] = E[:, :n, n] @ self.C
            g[i0:i0 + 4096] = (E[:, :n, :n] @ self.B) @ self.C
        return S[inverse].reshape(t.shape), g[inverse].reshape(t.shape)

    def simulate_events(self, t_out: np.ndarray, t_ev: np.ndarray, w_ev: np.ndarray) -> np.ndarray:
        """Output at t_out from rest, the input switching to w_ev[j] at t_ev[j] (any instants, any order).

        Superposition of step responses: y(t) = sum_j (w_j - w_{j-1}) S(t - t_j), events sorted by time.
        """
        order = np.argsort(t_ev, kind="stable")
        te, we = np.asarray(t_ev, float)[order], np.asarray(w_ev, float)[order]
        dw = np.diff(np.concatenate([[0.0], we]))
        y = np.zeros(len(t_out))
        # blocks keep the (outputs x events) matrix small for long records
        for i0 in range(0, len(t_out), 256):
            to = t_out[i0:i0 + 256]
            sel = te < to[-1]
            if np.any(sel):
                y[i0:i0 + 256] = self.step(to[:, None] - te[None, sel]) @ dw[sel]
        return y


# -- least squares with the initial state ------------------------------------------------------------------------

@dataclass
class LinearFit:
    coef: np.ndarray
    yhat: np.ndarray  # over all samples
    rss: float  # over the fitted samples
    cov_unscaled: np.ndarray  # (X^T X)^-1 on the fitted samples
    dof: int


def fit_linear(y: np.ndarray, base: np.ndarray, cols: list[np.ndarray], mask: np.ndarray | None = None) -> LinearFit:
    """y ~ base + sum c_i cols_i by least squares on the masked samples; prediction on all samples.

    One SVD of the (column-scaled) regressors gives both the minimum-norm solution (numpy's ``lstsq`` cut-off,
    eps max(m, k) times the largest singular value) and the unscaled covariance pinv(X^T X) (pinv's cut-off:
    eigenvalues of X^T X below 1e-15 times the largest dropped)."""
    X = np.column_stack(cols) if cols else np.zeros((len(y), 0))
    m = slice(None) if mask is None else mask
    target = (y - base)[m]
    Xm = X[m]
    if Xm.shape[1]:
        # scale columns for conditioning
        scale = np.sqrt(np.sum(Xm**2, axis=0))
        scale[scale == 0] = 1.0
        Xs = Xm / scale
        try:
            U, sv, Vt = np.linalg.svd(Xs, full_matrices=False)
        except np.linalg.LinAlgError:  # pragma: no cover
            k = X.shape[1]
            return LinearFit(np.full(k, np.nan), np.full(len(y), np.nan), math.nan, np.full((k, k), np.nan), 0)
        smax = float(sv[0]) if sv.size else 0.0
        keep_ls = sv > np.finfo(float).eps * max(Xs.shape) * smax
        inv_ls = np.divide(1.0, sv, out=np.zeros_like(sv), where=keep_ls)
        coef = (Vt.T @ (inv_ls * (U.T @ target))) / scale
        keep_pi = sv**2 > 1e-15 * smax**2
        inv_pi = np.divide(1.0, sv, out=np.zeros_like(sv), where=keep_pi)
        cov = ((Vt.T * inv_pi**2) @ Vt) / np.outer(scale, scale)
    else:
        coef = np.zeros(0)
        cov = np.zeros((0, 0))
    yhat = base + X @ coef
    rss = float(np.sum((y - yhat)[m] ** 2))
    return LinearFit(coef, yhat, rss, cov, int(np.size(target) - X.shape[1]))


class Projector:
    """The residual sum of squares of ``fit_linear(y, base, cols, mask)`` for many bases (and optionally one more
    column each), without refitting: the masked, scaled columns' left singular vectors U (same cut-off as
    ``lstsq``) are computed once; the residual of r is r - U U^T r. For the grid searches, where only the base
    (a simulation with a trial parameter) or one extra column (a trial load-step time) changes."""

    def __init__(self, y: np.ndarray, cols: list[np.ndarray], mask: np.ndarray | None = None):
        self.y = y
        self.mask = slice(None) if mask is None else mask
        X = np.column_stack(cols) if cols else np.zeros((len(y), 0))
        Xm = X[self.mask]
        if Xm.shape[1]:
            scale = np.sqrt(np.sum(Xm**2, axis=0))
            scale[scale == 0] = 1.0
            U, sv, _ = np.linalg.svd(Xm / scale, full_matrices=False)
            self.U = U[:, sv > np.finfo(float).eps * max(Xm.shape) * (float(sv[0]) if sv.size else 0.0)]
        else:
            self.U = np.zeros((Xm.shape[0], 0))

    def _residual(self, R: np.ndarray) -> np.ndarray:
        return R - self.U @ (self.U.T @ R)

    def rss(self, base: np.ndarray) -> float:
        r = self._residual((self.y - base)[self.mask])
        return float(r @ r)

    def rss_many(self, bases: np.ndarray) -> np.ndarray:
        """rss for each column of ``bases`` (n x G)."""
        R = self._residual((self.y[:, None] - bases)[self.mask])
        return np.sum(R * R, axis=0)

    def rss_extra_column(self, base: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """rss with each column of ``extra`` (n x G, or n) fitted too, besides ``cols``."""
        r = self._residual((self.y - base)[self.mask])
        E = np.asarray(extra)[self.mask]
        E = E if E.ndim == 2 else E[:, None]
        raw = np.sum(E * E, axis=0)
        E = self._residual(E)
        cc = np.sum(E * E, axis=0)
        # a column zero on the masked samples, or inside span(cols) to rounding, adds nothing (as in lstsq)
        ok = (raw > 0) & (cc > (np.finfo(float).eps * len(r)) ** 2 * raw)
        rc = E.T @ r
        return float(r @ r) - np.divide(rc * rc, cc, out=np.zeros_like(cc), where=ok)


def scalar_search(fun, grid: np.ndarray, refine: int = 12, fun_many=None) -> tuple[float, float, dict[float, float]]:
    """Minimise a 1-D function of a parameter: grid, then golden-section search around the best grid point.

    ``fun_many``, when given, evaluates the same function on the whole grid at once (array in, array out).
    Returns (argmin, min, all evaluations) so that a profile-likelihood interval can be read off.
    """
    evals: dict[float, float] = {}

    def f(x: float) -> float:
        x = float(x)
        if x not in evals:
            evals[x] = float(fun(x))
        return evals[x]

    grid = np.unique(np.asarray(grid, float))
    if fun_many is not None:
        vals = np.asarray(fun_many(grid), float)
        evals.update(zip(grid.tolist(), vals.tolist()))
    else:
        vals = np.array([f(x) for x in grid])
    i = int(np.argmin(vals))
    lo = grid[max(i - 1, 0)]
    hi = grid[min(i + 1, len(grid) - 1)]
    g = (math.sqrt(5) - 1) / 2
    a, b = lo, hi
    if b > a:
        c, d = b - g * (b - a), a + g * (b - a)
        fc, fd = f(c), f(d)
        for _ in range(refine):
            if fc < fd:
                b, d, fd = d, c, fc
                c = b - g * (b - a)
                fc = f(c)
            else:
                a, c, fc = c, d, fd
                d = a + g * (b - a)
                fd = f(d)
    best = min(evals, key=evals.get)
    return best, evals[best], evals


def profile_interval(fun, best: float, fmin: float, threshold: float, lower: float, upper: float,
                     start_step: float, bisections: int = 20) -> tuple[float, float]:
    """The interval around ``best`` where fun <= fmin + threshold (bisection on both sides)."""
    out = []
    for direction, bound in ((-1.0, lower), (1.0, upper)):
        step = start_step
        inside = best
        outside = None
        for _ in range(40):
            x = best + direction * step
            if (direction < 0 and x <= bound) or (direction > 0 and x >= bound):
                x = bound
                if fun(x) <= fmin + threshold:
                    inside = x
                    outside = None
                    break
                outside = x
                break
            if fun(x) <= fmin + threshold:
                inside = x
                step *= 2
            else:
                outside = x
                break
        if outside is not None:
            for _ in range(bisections):
                mid = 0.5 * (inside + outside)
                if fun(mid) <= fmin + threshold:
                    inside = mid
                else:
                    outside = mid
        out.append(inside)
    return out[0], out[1]


def nrmse_fit_pct(y: np.ndarray, yhat: np.ndarray) -> float:
    """100 (1 - ||y - yhat|| / ||y - mean(y)||): MATLAB's ``compare`` fit."""
    den = float(np.linalg.norm(y - np.mean(y)))
    if den == 0:
        return float("nan")
    return 100.0 * (1.0 - float(np.linalg.norm(y - yhat)) / den)


def one_step_prediction(a: np.ndarray, y: np.ndarray, ysim: np.ndarray) -> np.ndarray:
    """The ARX one-step predictor of eqs. 20-21 around a model's simulated output:

    yhat(k|k-1) = ysim(k) + sum_i a_i (y(k-i) - ysim(k-i)), which is exactly a_1 y(k-1) + ... + B w(k-1) when
    ysim follows y(k) = a_1 y(k-1) + ... + B w, and extends to the nonlinear and time-varying extensions.
    """
    e = y - ysim
    pred = ysim.copy()
    for i, ai in enumerate(a, start=1):
        pred[i:] += ai * e[:-i]
    return pred


@dataclass
class CauseFit:
    """One explanation fitted to the data."""

    cause: str
    estimate: dict[str, float]
    uncertainty: dict[str, float]
    yhat: np.ndarray  # extended-model simulation over the whole record
    loglik: float  # maximised (profile) log likelihood
    n_params: int  # beyond the nominal model (initial state counted in both)
    model: str  # the extended model, in words
    notes: list[str] = field(default_factory=list)
    structural: bool = False  # established by the data's structure (lattice), not by likelihood
    extra: dict = field(default_factory=dict)
