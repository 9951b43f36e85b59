"""The nominal plant on the sample grid and off it: the output-error simulation every model of the diagnosis
builds on.

The nominal simulation drives the nominal plant (eq. 1, or ``--plant``, any strictly proper plant of any order)
with the recorded control values, each u(k) held from its sampling instant t_k (what model 1, eqs. 7-11,
assumes). Every extension changes one thing on the way from u to y (the order of :mod:`canloop.plant.effects`)
and is simulated exactly:

- on the sample grid, a held input delayed by tau = d h + tau' is the ARX model of eqs. 14-19 with the integer
  part d shifting Gamma_2, Gamma_3 (:func:`canloop.plant.discrete_parameters`), run as one product with the all-pole filter's Toeplitz matrix (``scipy.signal.lfilter``'s result);
- an input change at an arbitrary instant (measured t_act, a load step between samples) uses the continuous step
  response, in closed form from the modes of A (or by the matrix exponential when A has none).

The unknown initial state x(t_0) enters every model linearly (the free response C Phi^k x_0, :attr:`NominalPlant.free`)
and is fitted with the other linear parameters (:mod:`.fitting`), so that a record that does not start at rest is
not mistaken for a cause.

Closed loop: with white measurement noise v, the output error of the true model is v(k), and the simulated output
at t_k depends on u(0..k-1) only, which depend on v(0..k-1): residual and regressors are uncorrelated, so the
output-error fit stays consistent with the controller in the loop (it would not be with process noise).

May import: numpy, scipy, :mod:`canloop.plant`. Imported by: every model of the diagnosis.
"""

from __future__ import annotations

import copy
import math

import numpy as np

from canloop.plant import ContinuousPlant, zoh
from canloop.plant.model import van_loan_matrix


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
        self._ar_cache: dict[int, np.ndarray] = {}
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
        response, :meth:`step`: without a matrix exponential when A has modes). B has exactly order + d + 1
        terms (Gamma_2 gives q^-(d+1) ..
        q^-(d+n), Gamma_3 one more), so the product truncated there is exact; same numbers as
        :func:`canloop.plant.discrete_parameters` to rounding."""
        n_b = self.order + d + 1
        kh = np.arange(n_b + 1) * self.h
        p = self.step(kh - tau) - self.step(kh - self.h - tau)
        alpha = np.concatenate([[1.0], -self.a])
        return np.convolve(alpha, p)[1:n_b + 1]

    def _all_pole(self, w: np.ndarray) -> np.ndarray:
        """w / A(q^-1) from rest along axis 0 (the recursion z(k) = w(k) + a_1 z(k-1) + ...), as one product with
        the lower-triangular Toeplitz matrix of 1 / A(q^-1)'s impulse response (cached per length). It is what
        ``scipy.signal.lfilter`` computes, without importing scipy.signal (most of a second at start-up)."""
        n = w.shape[0]
        M = self._ar_cache.get(n)
        if M is None:
            g = np.zeros(n)
            g[0] = 1.0
            for k in range(1, n):
                m = min(len(self.a), k)
                g[k] = float(self.a[:m] @ g[k - 1::-1][:m])
            lag = np.arange(n)[:, None] - np.arange(n)[None, :]
            M = np.where(lag >= 0, g[np.maximum(lag, 0)], 0.0)
            self._ar_cache[n] = M
        return M @ w

    @staticmethod
    def _delayed_sum(b: np.ndarray, z: np.ndarray) -> np.ndarray:
        """sum_k b_k z(t - k), k = 1, 2, ... (z = 0 before t_0): the numerator B(q^-1) applied along axis 0."""
        y = np.zeros_like(z)
        n = z.shape[0]
        for k, bk in enumerate(b, start=1):
            if k >= n:
                break
            y[k:] += bk * z[:n - k]
        return y

    def _filter(self, b: np.ndarray, w: np.ndarray) -> np.ndarray:
        """B(q^-1) / A(q^-1) w from rest along axis 0 (B = b_1 q^-1 + b_2 q^-2 + ...)."""
        return self._delayed_sum(b, self._all_pole(w))

    def simulate(self, w: np.ndarray, tau: float = 0.0) -> np.ndarray:
        """Output at t_0..t_{n-1} from rest, plant input w(k) held from t_k + tau (w = 0 before t_0 + tau)."""
        b = self.b(tau)
        y = self._filter(b, np.asarray(w, float))
        if self._rate is None:
            return y
        return self._read(y, self._rate.simulate(w, tau), self._rate.simulate(self._jittered(w), tau))

    def simulate_many(self, W: np.ndarray, tau: float = 0.0) -> np.ndarray:
        """:meth:`simulate` of each column of W (n x G) in one call, all with the same delay tau."""
        b = self.b(tau)
        Y = self._filter(b, np.asarray(W, float))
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
        z = self._all_pole(np.asarray(w, float))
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
        """e^{A t_i} for each instant of the 1-D array t (len(t) x n x n), by the matrix exponential of a stack
        (:func:`canloop.plant.integrator.expm_stack`)."""
        from canloop.plant.integrator import expm_stack

        return expm_stack(np.asarray(t, float)[:, None, None] * self.A[None, :, :])

    def _exact(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(S(t), g(t)) = (C int_0^t e^{As} ds B, C e^{At} B) at the instants t >= 0 (any shape), for any A:
        Van Loan's augmented matrix exponential (:func:`canloop.plant.zoh`), one per distinct instant, as a stack
        (:func:`canloop.plant.integrator.expm_stack`: 2-4 us a matrix, where scipy's expm loops over the stack at
        about 40 us; equal to rounding)."""
        from canloop.plant.integrator import expm_stack

        t = np.asarray(t, float)
        distinct, inverse = np.unique(t.ravel(), return_inverse=True)
        n = self.order
        M = van_loan_matrix(self.A, self.B)
        S, g = np.empty(distinct.size), np.empty(distinct.size)
        for i0 in range(0, distinct.size, 4096):  # blocks keep the stack of exponentials small
            E = expm_stack(distinct[i0:i0 + 4096, None, None] * M[None, :, :])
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
