"""Exact integration of the plant when its input changes at arbitrary instants.

Between two input changes the input is constant, so x(t + dt) = e^{A dt} x(t) + int_0^dt e^{As} ds B u exactly
(the ZOH identity of eqs. 8-9 with h replaced by dt). The integrator works in modal coordinates when A is
diagonalisable (cost: one complex exponential per mode and step, so that a 40 s experiment takes well under
a millisecond of integration), and falls back to the augmented matrix exponential when it is not
(:func:`held_input_step`, on lanes: the one experiment's and the batch's N the same operations; the exponential by
scipy's expm for one experiment, by :func:`expm_stack` for N).
"""

from __future__ import annotations

import cmath

import numpy as np

from canloop.lanes import dot

from .model import ContinuousPlant, van_loan_matrix


class PlantIntegrator:
    """State x at time t with a held input u; ``advance_to`` integrates exactly, ``set_input`` changes u."""

    def __init__(
        self,
        plant: ContinuousPlant,
        x0: np.ndarray | None = None,
        t0: float = 0.0,
        u0: float = 0.0,
        record: bool = False,
    ):
        A, B, C = plant.state_space
        self.plant = plant
        self._A, self._B, self._C = A, B, C
        self.t = float(t0)
        self.u = float(u0)
        x0 = np.zeros(A.shape[0]) if x0 is None else np.asarray(x0, float)
        lam, V = np.linalg.eig(A)
        self._modal = np.linalg.cond(V) < 1e8 and np.all(np.abs(lam) > 1e-12)
        if self._modal:
            Vinv = np.linalg.inv(V)
            self._lam = [complex(v) for v in lam]
            self._beta = [complex(v) for v in Vinv @ B]
            self._cV = [complex(v) for v in C @ V]
            self._Vinv = Vinv
            self._V = V
            self._z = [complex(v) for v in Vinv @ x0]
        else:
            self._M = van_loan_matrix(A, B)
            self._Cl = [float(v) for v in C]
            self._x = [float(v) for v in x0]  # lanes of one experiment (canloop.lanes)
        # With record=True, every input change is kept as (t, x(t), u) so that the continuous output can be
        # evaluated afterwards at any instants (``outputs``), e.g. for the continuous-time ISE.
        # (modal coordinates z when the integrator is modal, else x: no conversion on the hot path)
        self.segments: list[tuple[float, object, float]] | None = [] if record else None
        if record:
            self.segments.append((self.t, self._state(), self.u))

    @property
    def x(self) -> np.ndarray:
        if self._modal:
            return np.real(self._V @ np.asarray(self._z))
        return np.array(self._x)

    def output(self) -> float:
        """y(t) = C x(t)."""
        if self._modal:
            return sum(c * z for c, z in zip(self._cV, self._z)).real
        return dot(self._Cl, self._x)

    def advance_to(self, t: float) -> None:
        """Integrate exactly from self.t to t with the held input."""
        dt = t - self.t
        if dt <= 0:
            # Instants computed two ways (k h + tau against (k + 1) h) may differ by rounding: treat as equal.
            if dt < -1e-9 * max(1.0, abs(t)):
                raise ValueError(f"cannot integrate backwards: {self.t} -> {t}")
            return
        u = self.u
        if self._modal:
            z = self._z
            for i, lam in enumerate(self._lam):
                e = cmath.exp(lam * dt)
                z[i] = e * z[i] + (e - 1.0) / lam * self._beta[i] * u
        else:
            self._x = held_input_step(_expm(self._M * dt).tolist(), self._x, u)
        self.t = t

    def set_input(self, u: float) -> None:
        self.u = float(u)
        if self.segments is not None:
            self.segments.append((self.t, self._state(), self.u))

    def _state(self):
        return tuple(self._z) if self._modal else tuple(self._x)

    def outputs(self, times: np.ndarray) -> np.ndarray:
        """y at the given instants (sorted, within the recorded history), exactly, from the recorded segments."""
        if self.segments is None:
            raise RuntimeError("PlantIntegrator(record=True) is needed for outputs()")
        times = np.asarray(times, float)
        starts = np.array([s[0] for s in self.segments])
        idx = np.searchsorted(starts, times, side="right") - 1
        if np.any(idx < 0) or (times.size and times[-1] > self.t + 1e-9):
            raise ValueError("outputs() asked outside the integrated interval")
        dt = times - starts[idx]
        X0 = np.array([s[1] for s in self.segments])[idx]  # z (modal) or x at each segment's start
        U = np.array([s[2] for s in self.segments])[idx]
        if self._modal:
            lam = np.asarray(self._lam)
            Z0 = X0
            E = np.exp(np.outer(dt, lam))
            Z = E * Z0 + (E - 1.0) / lam * np.asarray(self._beta) * U[:, None]
            return np.real(Z @ np.asarray(self._cV))
        if not times.size:
            return np.empty(0)
        out = np.empty(times.size)
        for i, (d, x0, u) in enumerate(zip(dt, X0, U)):
            out[i] = dot(self._Cl, held_input_step(_expm(self._M * d).tolist(), list(x0), u))
        return out

    def apply_at(self, t: float, u: float) -> None:
        """Integrate to t, then hold u from t on (the actuator's zero-order hold)."""
        self.advance_to(t)
        self.set_input(u)


class BatchIntegrator:
    """:class:`PlantIntegrator` for N copies of one plant, each with its own instant and held input: the same
    coordinates (modal when :class:`PlantIntegrator` would be), the same exact step, the same order of
    operations, over a leading batch dimension (one numpy call per step for all N).

    ``advance_to(t, rows)`` integrates the rows ``rows`` (a boolean mask; all by default) to their instants
    ``t`` (N,); as :meth:`PlantIntegrator.advance_to`, a row whose instant is not after its own does not move.
    """

    def __init__(self, plant: ContinuousPlant, n_rows: int):
        reference = PlantIntegrator(plant)  # the scalar integrator's choice of coordinates and its constants
        self._modal = reference._modal
        self._A, self._B, self._C = reference._A, reference._B, reference._C
        self.t = np.zeros(n_rows)
        self.u = np.zeros(n_rows)
        if self._modal:
            # complex arithmetic on real and imaginary parts, in CPython's formulas (a product: (ac - bd,
            # ad + bc); a quotient: Smith's, with the branch CPython's _Py_c_quot takes for each mode), so that a
            # row gets PlantIntegrator's bits whatever numpy's complex loops fuse
            lam = np.array(reference._lam)
            self._lam = lam
            self._lr, self._li = lam.real.copy(), lam.imag.copy()
            beta, cV = np.array(reference._beta), np.array(reference._cV)
            self._br, self._bi = beta.real.copy(), beta.imag.copy()
            self._cr, self._ci = cV.real.copy(), cV.imag.copy()
            self._real_first = np.abs(self._lr) >= np.abs(self._li)
            with np.errstate(divide="ignore", invalid="ignore"):
                self._ratio = np.where(self._real_first, self._li / self._lr, self._lr / self._li)
                self._denom = np.where(self._real_first, self._lr + self._li * self._ratio,
                                       self._lr * self._ratio + self._li)
            # True / False when every mode takes the same branch, None when they differ
            self._branch = bool(self._real_first[0]) if np.unique(self._real_first).size == 1 else None
            self._zr = np.zeros((n_rows, lam.size))
            self._zi = np.zeros((n_rows, lam.size))
        else:
            self._M, self._Cl = reference._M, reference._Cl
            self._x = np.zeros((n_rows, self._A.shape[0]))

    def advance_to(self, t: np.ndarray, rows: np.ndarray | None = None) -> None:
        dt = t - self.t
        move = dt > 0 if rows is None else rows & (dt > 0)
        every = bool(move.all())  # then no row is gathered or scattered: the same values, fewer copies
        if not every and not move.any():
            return
        d, u = (dt, self.u) if every else (dt[move], self.u[move])
        if self._modal:
            e = np.exp((self._lr[None, :] * d[:, None]) + 1j * (self._li[None, :] * d[:, None]))
            er, ei = e.real, e.imag
            zr, zi = (self._zr, self._zi) if every else (self._zr[move], self._zi[move])
            # z = e z + (e - 1) / lam * beta * u, as PlantIntegrator.advance_to evaluates it
            ar, ai = er - 1.0, ei
            ratio, denom = self._ratio, self._denom
            if self._branch is True:  # every mode takes the same branch of Smith's quotient: only it is computed
                qr, qi = (ar + ai * ratio) / denom, (ai - ar * ratio) / denom
            elif self._branch is False:
                qr, qi = (ar * ratio + ai) / denom, (ai * ratio - ar) / denom
            else:
                qr = np.where(self._real_first, (ar + ai * ratio) / denom, (ar * ratio + ai) / denom)
                qi = np.where(self._real_first, (ai - ar * ratio) / denom, (ai * ratio - ar) / denom)
            pr = qr * self._br - qi * self._bi
            pi = qr * self._bi + qi * self._br
            uu = u[:, None]
            new_r = (er * zr - ei * zi) + (pr * uu - pi * 0.0)
            new_i = (er * zi + ei * zr) + (pr * 0.0 + pi * uu)
            if every:
                self._zr, self._zi = new_r, new_i
            else:
                self._zr[move], self._zi[move] = new_r, new_i
        else:
            E = expm_stack(self._M[None, :, :] * d[:, None, None]).transpose(1, 2, 0)  # lanes of the moving rows
            x = self._x if every else self._x[move]
            new_x = np.stack(held_input_step(E, list(x.T), u), axis=1)
            if every:
                self._x = new_x
            else:
                self._x[move] = new_x
        if every:
            self.t = t.copy()
        else:
            self.t[move] = t[move]

    def set_input(self, u: np.ndarray, rows: np.ndarray) -> None:
        self.u[rows] = u[rows]

    def output(self) -> np.ndarray:
        """y = C x of every row."""
        if self._modal:  # sum(c z).real from 0, left to right: the real parts c_r z_r - c_i z_i
            acc = 0.0 + (self._cr[0] * self._zr[:, 0] - self._ci[0] * self._zi[:, 0])
            for i in range(1, self._cr.size):
                acc = acc + (self._cr[i] * self._zr[:, i] - self._ci[i] * self._zi[:, i])
            return acc
        return dot(self._Cl, list(self._x.T))


def _expm(M: np.ndarray) -> np.ndarray:
    """e^M of one matrix: scipy's expm (Pade of an order chosen for M's norm: 15-30 us for a 4 x 4, where
    :func:`expm_stack` of one matrix takes 90 us; on a stack of N the other way round)."""
    from scipy import linalg  # here, not at the top: the sensor, actuator and recorder processes never need it

    return linalg.expm(M)


def held_input_step(E, x, u):
    """x(t + dt) = e^(A dt) x(t) + Gamma(dt) u, the input held over dt, from E = e^(M dt) of :func:`canloop.plant.model.van_loan_matrix`, on
    lanes (:mod:`canloop.lanes`): E (n + 1) x (n + 1) nested lanes, x n lanes, u a lane."""
    n = len(x)
    return [dot(E[i][:n], x) + E[i][n] * u for i in range(n)]


#: Taylor terms of :func:`expm_stack` (after scaling to a 1-norm of at most 1/2: truncation below 1e-22)
EXPM_TERMS = 18


def expm_stack(X: np.ndarray) -> np.ndarray:
    """e^X for a stack of small matrices X (m, k, k): scaling and squaring around a Taylor polynomial in Horner
    form, each matrix scaled by its own power of two (its result does not depend on the others in the stack).
    Van Loan's augmented exponential (:func:`canloop.plant.model.van_loan_matrix`) of the non-modal plant's step
    and of the LQG's Gamma(tau) for N rows at once (a matrix's bits do not depend on the stack): about 2-4 us a
    matrix on a stack, where scipy's expm (Pade, the one experiment's :func:`_expm`) costs about 40 us a matrix on
    a stack but 15-30 us for one matrix alone, against this one's 90 us. Both are exact to rounding (relative
    1e-16); they differ in the last bits."""
    m, k, _ = X.shape
    norm = np.abs(X).sum(axis=1).max(axis=1)  # the 1-norm of each matrix
    with np.errstate(divide="ignore"):
        squarings = np.where(norm > 0.5, np.ceil(np.log2(norm / 0.5)), 0.0).astype(int)
    Y = X / np.ldexp(1.0, squarings)[:, None, None]
    eye = np.eye(k)
    E = eye + Y / EXPM_TERMS
    for j in range(EXPM_TERMS - 1, 0, -1):
        E = eye + (Y @ E) / j
    for level in range(int(squarings.max()) if m else 0):
        again = squarings > level
        E[again] = E[again] @ E[again]
    return E
