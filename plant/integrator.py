"""Exact integration of the plant when its input changes at arbitrary instants.

Between two input changes the input is constant, so x(t + dt) = e^{A dt} x(t) + int_0^dt e^{As} ds B u exactly
(the ZOH identity of eqs. 8-9 with h replaced by dt). The integrator works in modal coordinates when A is
diagonalisable (cost: one complex exponential per mode and step, so that a 40 s experiment takes well under
a millisecond of integration), and falls back to the augmented matrix exponential when it is not.
"""

from __future__ import annotations

import cmath

import numpy as np

from .model import ContinuousPlant, zoh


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
            self._x = x0.copy()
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
        return self._x.copy()

    def output(self) -> float:
        """y(t) = C x(t)."""
        if self._modal:
            return sum(c * z for c, z in zip(self._cV, self._z)).real
        return float(self._C @ self._x)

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
            Phi, Gamma = zoh(self._A, self._B, dt)
            self._x = Phi @ self._x + Gamma * u
        self.t = t

    def set_input(self, u: float) -> None:
        self.u = float(u)
        if self.segments is not None:
            self.segments.append((self.t, self._state(), self.u))

    def _state(self):
        return tuple(self._z) if self._modal else self._x.copy()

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
        out = np.empty(times.size)
        for i, (d, x0, u) in enumerate(zip(dt, X0, U)):
            Phi, Gamma = zoh(self._A, self._B, d)
            out[i] = self._C @ (Phi @ x0 + Gamma * u)
        return out

    def apply_at(self, t: float, u: float) -> None:
        """Integrate to t, then hold u from t on (the actuator's zero-order hold)."""
        self.advance_to(t)
        self.set_input(u)
