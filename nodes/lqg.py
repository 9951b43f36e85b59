"""The controller node of the ``lqg`` compensator: the Kalman filter and LQ state feedback of
:mod:`canloop.nodes.lqg_design`, designed for the loop's delay distribution, with the same public face as
:class:`canloop.nodes.controller.AdaptiveController` (what both runtimes call).

Sample k, on Measurement k (top to bottom):

1. The filter's prediction x^(k|k-1) = Phi x^(k-1|k-1) + Gamma_2 u(k-1) + Gamma_3 u(k-2), with Gamma(tau_(k-1)) of
   the delay the actuator reported for sample k-1 (``Actuated``, :meth:`on_actuated`) when it has come, E[Gamma]
   over the design's distribution when it has not (``delay_unreported``; in virtual time a report comes before
   the next measurement unless tau_(k-1) is within about a millisecond of h). For a gap of missed samples the
   actuator held the last u: x^ is predicted through it with Gamma_1 = Gamma_2 + Gamma_3 (``missing``).
2. x^(k|k) = x^(k|k-1) + K (y(k) - C x^(k|k-1)); the innovation is ``last_error``.
3. u(k) = u_r r - L [x^(k|k) - x_r r; u(k-1) - u_r r; z(k)] + M (y(k) - C x^(k|k)), clipped to ``u_limit`` (``saturated``: the clipped
   value is the u(k-1) of the next sample, so nothing winds up), sent as Control k.
4. z(k+1) = z(k) + h (r(k) - y(k)).

The node knows the plant (its nominal model: the design's), not the delays sample by sample. It estimates no
parameters: ``theta`` is constant, the nominal model's ARX parameters at the distribution's mean delay (eq. 18, in
model 2's order, so the tools that read a recording's theta see the model the design used). Supervision: a
duplicate or out-of-order measurement is rejected (``duplicate``, ``out_of_order``) and a non-finite one skipped;
there is no measurement timeout (:meth:`on_timeout` returns None), no substitution value (:meth:`substitution`
returns None) and no acknowledgement ledger. :meth:`resume` (a restarted node) starts from the steady state of the
first measurement it gets, with z chosen so that its first u equals the steady-state input (bumpless).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Sequence

import numpy as np

from canloop.busconf.messages import Actuated, Control, Measurement
from canloop.plant.model import ContinuousPlant, fractional_delay_matrices

from .control_law import ControlLaw
from .controller import ControllerSettings
from .lqg_design import LQGDesign


class LQGController:
    """The LQG controller node (module docstring). ``design``: :func:`canloop.nodes.lqg_design.design_lqg`;
    ``plant``: the nominal plant (for Gamma(tau) of reported delays); ``theta``: what :attr:`theta` reports."""

    def __init__(self, settings: ControllerSettings, reference: Callable[[float], float], design: LQGDesign,
                 plant: ContinuousPlant, theta: Sequence[float]):
        self.settings = settings
        self.reference = reference
        self.design = design
        self.plant = plant
        self.h = design.h
        self.events: Counter[str] = Counter()
        self.law = ControlLaw(settings.u_limit, self.events)
        self._theta = np.asarray(theta, float)
        self.last_k: int | None = None
        self.last_error = float("nan")
        self.last_r = 0.0
        # k -> (Gamma_2, Gamma_3) of the delay reported for sample k, the last few samples
        self.delays: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        nx = design.nx
        self.x_filtered = np.zeros(nx)  # x^(k|k) of the last sample (the plant at rest before the first)
        self.u1 = 0.0  # u(k-1) of the last sample: the u the last sample sent
        self.u2 = 0.0  # the one before
        self.z = 0.0  # z(k+1) after the last sample
        self._resuming = False

    # -- the public face the runtimes use -------------------------------------------------------------------
    @property
    def theta(self) -> np.ndarray:
        return self._theta.copy()

    def design_theta(self) -> list[float]:
        return [float(v) for v in self._theta]

    @property
    def rst(self):
        return None

    def on_actuated(self, report: Actuated) -> None:
        """u(report.k) was written at t_k + delay_s: Gamma_2, Gamma_3 of that delay for the next prediction."""
        tau = float(report.delay_s)
        if not self.design.reported:
            return  # a design whose filter is never told a delay (canloop cost's lqg-unreported)
        if not (math.isfinite(tau) and 0.0 <= tau < self.h):
            self.events["delay_report_outside_period"] += 1
            return
        # Gamma(tau) now, while the node waits for the next measurement: three matrix exponentials that would
        # otherwise sit between Measurement k+1 and Control k+1
        _, gammas, _ = fractional_delay_matrices(self.plant, self.h, tau)
        self.delays[report.k] = (gammas[0], gammas[1])
        for j in [j for j in self.delays if j < report.k - 4]:
            del self.delays[j]

    def on_timeout(self, k: int) -> Control | None:
        return None

    def substitution(self, c: Control):
        return None

    def resume(self, theta=None) -> None:
        """A restarted node: the past is unknown; start from the steady state of the next measurement."""
        self._resuming = True
        self.events["resumed"] += 1

    def on_measurement(self, m: Measurement) -> Control | None:
        k, y = int(m.k), float(m.y)
        d = self.design
        if self.last_k is not None and k == self.last_k:
            self.events["duplicate"] += 1
            return None
        if self.last_k is not None and k < self.last_k:
            self.events["out_of_order"] += 1
            return None
        if not math.isfinite(y):
            self.events["non_finite_measurement"] += 1
            return None
        r = float(self.reference(self.settings.t0 + k * self.h))
        if self._resuming:
            self._start_steady(y, r)
            x_pred = self.x_filtered
        elif self.last_k is None:
            x_pred = np.zeros(d.nx)  # the plant at rest before the first sample
        else:
            x_pred = self._predict(k)
        self.last_error = y - float(d.C @ x_pred)
        x_hat = x_pred + d.K * self.last_error
        L, nx = d.L, d.nx
        u = (d.u_ref * r - float(L[:nx] @ (x_hat - d.x_ref * r)) - float(L[nx]) * (self.u1 - d.u_ref * r)
             - float(L[nx + 1]) * self.z + d.M * (y - float(d.C @ x_hat)))
        u = self.law.limit(u)
        self.z += self.h * (r - y)
        self.x_filtered, self.u2, self.u1 = x_hat, self.u1, u
        self.last_k, self.last_r = k, r
        return Control(k, u)

    # -- the filter's steps ---------------------------------------------------------------------------------
    def _gamma(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """(Gamma_2, Gamma_3) for sample j: of its reported delay, or the design's mean (module docstring)."""
        gammas = self.delays.get(j) if self.design.reported else None
        if gammas is None:
            if self.design.reported:
                self.events["delay_unreported"] += 1
            return self.design.EG2, self.design.EG3
        return gammas

    def _predict(self, k: int) -> np.ndarray:
        """x^(k|k-1) from the last sample's x^(j|j), through any samples missed since (the input held)."""
        d = self.design
        j = self.last_k
        G2, G3 = self._gamma(j)
        x = d.Phi @ self.x_filtered + G2 * self.u1 + G3 * self.u2
        gap = k - j - 1
        if gap > 0:
            self.events["missing"] += gap
            G1 = d.G2[0] + d.G3[0]
            for i in range(gap):  # no measurement, no u: the actuator held u1
                r = float(self.reference(self.settings.t0 + (j + 1 + i) * self.h))
                self.z += self.h * (r - float(d.C @ x))
                x = d.Phi @ x + G1 * self.u1
            self.u2 = self.u1
        return x

    def _start_steady(self, y: float, r: float) -> None:
        """The restarted node's past: the steady state of output y, and z so that the first u is its input."""
        d = self.design
        nx = d.nx
        self._resuming = False
        self.x_filtered = d.x_ref * y
        self.u1 = self.u2 = d.u_ref * y
        # u = u_r r - Lx (x - x_r r) - Lu (u1 - u_r r) - Lz z = u1 at x = x_r y
        rest = d.u_ref * r - float(d.L[:nx] @ (self.x_filtered - d.x_ref * r)) - float(d.L[nx]) * (self.u1 - d.u_ref * r)
        self.z = (rest - self.u1) / float(d.L[nx + 1])


# -- the same maths over a stack of N experiments (a leading batch dimension: canloop.sim.batch) ----------------

def _dot(a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """sum_i a[..., i] x[..., i] left to right (numpy's dot of one row may fuse or reorder: the results agree to
    rounding, not always to the bit)."""
    acc = a[..., 0] * x[..., 0]
    for i in range(1, x.shape[-1]):
        acc = acc + a[..., i] * x[..., i]
    return acc


def lqg_step_batch(Phi: np.ndarray, C: np.ndarray, K: np.ndarray, L: np.ndarray, M: np.ndarray, x_ref: np.ndarray,
                   u_ref: np.ndarray, x_filtered: np.ndarray, u1: np.ndarray, u2: np.ndarray, z: np.ndarray,
                   G2: np.ndarray | None, G3: np.ndarray | None, y: np.ndarray, r: np.ndarray):
    """Steps 1-3 of :meth:`LQGController.on_measurement` (module docstring) for N experiments: the prediction
    x^(k|k-1) = Phi x^(k-1|k-1) + Gamma_2 u(k-1) + Gamma_3 u(k-2) with each row's Gamma (N, n) of its reported
    delay (``G2`` None: the first sample, the plant at rest, x^ = 0), the filter's update, and the control law
    before the u limit. Phi (n, n) and C (n,) are the rows' common plant's; K (N, n), L (N, n + 2), M (N,),
    x_ref (N, n), u_ref (N,) each row's design. Returns (x^(k|k), u, the innovation)."""
    nx = Phi.shape[0]
    if G2 is None:
        x_pred = np.zeros_like(x_filtered)
    else:
        x_pred = np.stack([_dot(Phi[i][None, :], x_filtered) for i in range(nx)], axis=1)
        x_pred = x_pred + G2 * u1[:, None] + G3 * u2[:, None]
    err = y - _dot(C[None, :], x_pred)
    x_hat = x_pred + K * err[:, None]
    u = (u_ref * r - _dot(L[:, :nx], x_hat - x_ref * r[:, None]) - L[:, nx] * (u1 - u_ref * r)
         - L[:, nx + 1] * z + M * (y - _dot(C[None, :], x_hat)))
    return x_hat, u, err
