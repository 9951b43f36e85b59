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
from canloop.lanes import dot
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
        self.delays: dict[int, tuple[list[float], list[float]]] = {}
        nx = design.nx
        # the design on lanes of one experiment (canloop.lanes): plain floats
        self._Phi, self._C = design.Phi.tolist(), design.C.tolist()
        self._K, self._L, self._x_ref = design.K.tolist(), design.L.tolist(), design.x_ref.tolist()
        self._M, self._u_ref = float(design.M), float(design.u_ref)
        self._EG = (design.EG2.tolist(), design.EG3.tolist())
        self._G1 = (design.G2[0] + design.G3[0]).tolist()  # Gamma_1 = Gamma_2 + Gamma_3 of a held input
        self.x_filtered = [0.0] * nx  # x^(k|k) of the last sample (the plant at rest before the first)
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
        self.delays[report.k] = (gammas[0].tolist(), gammas[1].tolist())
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
            x_pred = [0.0] * d.nx  # the plant at rest before the first sample
        else:
            x_pred = self._predict(k)
        x_hat, u, self.last_error = lqg_update(self._C, self._K, self._L, self._M, self._x_ref, self._u_ref, x_pred,
                                               self.u1, self.z, y, r)
        u = self.law.limit(u)
        self.z += self.h * (r - y)
        self.x_filtered, self.u2, self.u1 = x_hat, self.u1, u
        self.last_k, self.last_r = k, r
        return Control(k, u)

    # -- the filter's steps ---------------------------------------------------------------------------------
    def _gamma(self, j: int) -> tuple[list[float], list[float]]:
        """(Gamma_2, Gamma_3) for sample j: of its reported delay, or the design's mean (module docstring)."""
        gammas = self.delays.get(j) if self.design.reported else None
        if gammas is None:
            if self.design.reported:
                self.events["delay_unreported"] += 1
            return self._EG
        return gammas

    def _predict(self, k: int) -> list[float]:
        """x^(k|k-1) from the last sample's x^(j|j), through any samples missed since (the input held)."""
        j = self.last_k
        G2, G3 = self._gamma(j)
        x = lqg_predict(self._Phi, self.x_filtered, G2, G3, self.u1, self.u2)
        gap = k - j - 1
        if gap > 0:
            self.events["missing"] += gap
            for i in range(gap):  # no measurement, no u: the actuator held u1
                r = float(self.reference(self.settings.t0 + (j + 1 + i) * self.h))
                self.z += self.h * (r - dot(self._C, x))
                x = [dot(row, x) + g * self.u1 for row, g in zip(self._Phi, self._G1)]
            self.u2 = self.u1
        return x

    def _start_steady(self, y: float, r: float) -> None:
        """The restarted node's past: the steady state of output y, and z so that the first u is its input."""
        nx, L = self.design.nx, self._L
        self._resuming = False
        self.x_filtered = [v * y for v in self._x_ref]
        self.u1 = self.u2 = self._u_ref * y
        # u = u_r r - Lx (x - x_r r) - Lu (u1 - u_r r) - Lz z = u1 at x = x_r y
        rest = (self._u_ref * r - dot(L[:nx], [x - v * r for x, v in zip(self.x_filtered, self._x_ref)])
                - L[nx] * (self.u1 - self._u_ref * r))
        self.z = (rest - self.u1) / L[nx + 1]


# -- the maths, on lanes: one experiment's floats or N experiments' arrays (canloop.lanes) -----------------------------

def lqg_predict(Phi, x, G2, G3, u1, u2):
    """Step 1: x^(k|k-1) = Phi x^(k-1|k-1) + Gamma_2 u(k-1) + Gamma_3 u(k-2) on lanes: Phi (n x n floats, the
    plant's), x, G2, G3 n lanes each, u1, u2 lanes."""
    return [dot(row, x) + g2 * u1 + g3 * u2 for row, g2, g3 in zip(Phi, G2, G3)]


def lqg_update(C, K, L, M, x_ref, u_ref, x_pred, u1, z, y, r):
    """Steps 2-3 on lanes: the filter's update x^(k|k) = x^(k|k-1) + K (y - C x^(k|k-1)) and the control law
    u = u_r r - L [x^ - x_r r; u(k-1) - u_r r; z] + M (y - C x^) before the u limit. C (n floats, the plant's);
    K, x_ref n lanes, L n + 2 lanes, M, u_ref lanes (each design's); x_pred n lanes; u1, z, y, r lanes. Returns
    (x^(k|k), u, the innovation)."""
    err = y - dot(C, x_pred)
    x_hat = [x + g * err for x, g in zip(x_pred, K)]
    nx = len(x_hat)
    u = (u_ref * r - dot(L[:nx], [x - v * r for x, v in zip(x_hat, x_ref)]) - L[nx] * (u1 - u_ref * r)
         - L[nx + 1] * z + M * (y - dot(C, x_hat)))
    return x_hat, u, err


def delay_gammas(plant: ContinuousPlant, h: float, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gamma_2(tau) and Gamma_3(tau) (eqs. 16-17) of m delays within the period (m,), each (m, n), for the batch
    engine: Van Loan's augmented exponentials of A, B over h - tau and tau by
    :func:`canloop.plant.integrator.expm_stack`. Equal to what the node computes per report
    (:func:`canloop.plant.model.fractional_delay_matrices`, scipy's expm: 3 times faster for one delay, 10 times
    slower a delay on a stack) to rounding, not to the bit."""
    from canloop.plant.integrator import expm_stack
    from canloop.plant.model import van_loan_matrix

    A, B, _ = plant.state_space
    nx = A.shape[0]
    Mx = van_loan_matrix(A, B)
    E_rest = expm_stack(Mx[None, :, :] * (h - tau)[:, None, None])  # eq. 16: zoh(A, B, h - tau)
    E_tau = expm_stack(Mx[None, :, :] * tau[:, None, None])
    G2 = E_rest[:, :nx, nx]
    G3 = (E_rest[:, :nx, :nx] @ E_tau[:, :nx, nx, None])[:, :, 0]  # eq. 17
    return G2, G3
