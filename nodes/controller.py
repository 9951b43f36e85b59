"""The controller node: identification (eqs. 20-21) then pole placement (eqs. 22-23), at every measurement.

``AdaptiveController.on_measurement(m)`` takes the measurement of sample k and returns the control value u(k)
to send, or ``None`` when the measurement must not be used (a duplicate or out-of-order sample). Order within a
sample, as in an indirect self-tuning regulator: update theta with y(k) and phi(k), redesign R, S, T from the new
theta, compute u(k) = [T r(k) - S y(k) - (R - 1) u(k)] (R monic).

``AdaptiveController`` is the public face; it composes its parts, each readable and tested on its own, and decides
only the order of the steps and which part answers (this docstring says what the whole does):

- ``history``, :class:`canloop.nodes.history.LoopHistory`: the aligned past of y, u, r, "u known applied" and
  "u held", with gap filling, steady-state fill and bumpless re-entry;
- ``estimator``, :class:`canloop.nodes.estimator.Estimator`: the RLS, the B(1) gain band, the regressor from the
  history and the one-step prediction (a compensator's estimator in :mod:`canloop.nodes.compensation`);
- ``designer``, :class:`canloop.nodes.design.Designer`: pole placement, the last good R, S, T kept on refusal;
- ``law``, :class:`canloop.nodes.control_law.ControlLaw`: R u = T r - S y over the history, and the u limits;
- ``ledger``, ``restart``, ``prediction``, :mod:`canloop.nodes.supervision`: the acknowledgement ledger (sent,
  presumed lost, last acknowledged, off-control trip, substitutes kept for inference), the restart state and the
  run of predicted samples.

All count into the one ``events``.

Numerical guards (each counted in ``events``):

- the design is refused when A and B nearly share a factor (singular Sylvester matrix) or B(1) is nearly zero;
  the last good R, S, T are kept (``design_refused``);
- covariance wind-up: bounded-trace forgetting in the identifier (``canloop.nodes.identification``);
- a control signal beyond ``u_limit`` is clipped, and the clipped value is what enters the controller's own past
  (R's u(k-i)) and the regressor, so neither the integrator in R nor the identifier winds up (``saturated``);
- B(1) of the estimate is kept within [B0(1) / ``gain_band``, B0(1) ``gain_band``], B0 the initial (nominal)
  estimate's, by projection in the metric of P (:meth:`RecursiveLeastSquares.project_gain`, :meth:`Estimator.identify`;
  ``gain_projected``).
  The true B(1) is A(1) times the static gain whatever the delay (eqs. 18-21), so the band keeps the sign of the
  loop gain and its size to a factor; 2.5 is the tightest round factor no fault-free run reaches (README).

Sequence supervision (by the sample index k): a k not above the last one is rejected (``duplicate`` or
``out_of_order``); a gap of missing samples is counted (``missing``), the actuator is assumed to have held the last
u through it, and the identifier is not updated until its regressor holds only samples that happened. The
control law still needs y(k-1), y(k-2) of the missed samples: they are filled with the identified model's
one-step predictions under the held u (eq. 19/20/21 with the current theta), an observer's estimate of what the
plant did, corrected by the measurement that ends the gap (``gap_fill = "smooth"``:
:meth:`LoopHistory.correct_outputs`).
(Filling them with the last measured y instead makes the first u after a gap of a few samples during a transient
jump by an order of magnitude: the S polynomial then differentiates a step that never happened.) A gap of
``reentry_gap`` (3) samples or more is an outage: the controller re-enters bumplessly (``reentered``), its past
outputs and references the present ones and its past inputs the value the plant holds.

Acknowledged inputs (``acknowledged``, :attr:`canloop.config.experiment.ExperimentConfig.acknowledge`; issue 9).
Without them the controller cannot see a lost *control* frame, so after one it believes u(k) was applied while
the plant held u(k-1). With them the actuator reports every write (``Actuated(k, delay, written)``, bit i of
``written``: u(k-1-i) was written too) and the controller's past inputs are what the plant got: u(k) once
acknowledged; the value held before it when a later acknowledgement says it was not written
(``input_not_written``) or when none has come by the measurement of k + 2 (``input_unacknowledged``; the
watchdog's safe value instead once the actuator's watchdog, ``watchdog``, would have tripped). The identifier is
updated only when every input of its regressor is known (conditional updating; ``identification_paused``), and
the control law's integrator never winds up on values that did not reach the plant. Every acknowledgement arrives
before the next measurement when nothing is lost, so the loop is then the paper's, to the bit.

Off control (with acknowledged inputs and the actuator's ``watchdog`` known): once the inputs have gone
unacknowledged for as long as the actuator's watchdog takes to trip, the plant is on the watchdog's value, not on
this node's (``off_control``). While it is, the past references the control law keeps are the measured outputs, as
if the reference had followed the plant; when the inputs are written again the return is a reference step from
y to r, which the design answers with its reference response (eq. 22/23: T = t0 Ao, the closed loop's Am),
instead of the regulator's response to an initial state, which for model 1's biased estimate was the slow,
ringing one that cost the runs issue 9 measured (README). Without a fault it never acts.

Substitution value (:meth:`AdaptiveController.substitution`, watchdog action ``substitute``): after every Control
frame the controller sends ``Substitute(k, u, u_next)``: u = r(k) A(1) / B(1), the input that holds the output at
the reference under its estimate, which the actuator writes when its watchdog trips (AUTOSAR COM's substitution
value on a reception timeout, computed by the controller), where ``hold`` keeps a u(k) of a transient; and
u_next = u(k+1|k), the control law on the model's prediction of y(k+1), which the actuator writes in place of a
missed Control(k+1) (packetized predictive control, one step). An input the controller presumes lost after a
written one is then taken to be that u(k+1|k).

Restart (:meth:`AdaptiveController.resume`, for a controller node started again mid-run): a new object would
assume the plant at rest before its first sample and feed the identifier a regressor of zeros that never
happened. ``resume(theta)`` instead marks the past unknown: the identifier waits for a regressor of measured
samples, and on the first measurement the control law's past is the steady state of the current output
(y(k-i) = y(k), r(k-i) = r(k), and u(k-i) what the plant holds: the watchdog's safe value or the substitute the
resumed estimate gives, else y(k) A(1)/B(1)), so the first u does not jump. When the watchdog writes a value the
node knows (``safe``, ``substitute``) it first observes n measurements (the plant's order) without controlling
(``restart_observed``), so that its past outputs are measured ones: a plant still moving from the outage otherwise
reads as a step (model 1, seed 26: u = +10 in the first sample). ``theta`` is the estimate to resume from (the
last recorded one), or None to re-initialise from the initial estimate.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from canloop.busconf.messages import Actuated, Control, Measurement, Substitute

from .actuator import WatchdogSettings
from .control_law import ControlLaw
from .design import DesignSpec, Designer, RST
from .estimator import Estimator
from .history import LoopHistory
from .identification import N_A, RLSSettings, RecursiveLeastSquares
from .supervision import InputLedger, PredictionRun, RestartState


@dataclass
class ControllerSettings:
    model: int = 2
    order: int = N_A  # n, the plant's order: model 1 identifies n + n coefficients, model 2 n + n + 1
    rls: RLSSettings = field(default_factory=RLSSettings)
    design: DesignSpec = field(default_factory=DesignSpec)
    u_limit: float | None = None  # |u| <= u_limit when set
    t0: float = 0.0  # the sampling instant of sample 0 (t_k = t0 + k h)
    # the actuator acknowledges every write (Actuated): the past inputs are what the plant got (module docstring)
    acknowledged: bool = False
    # a gap of this many measurements or more is an outage: the controller re-enters bumplessly (module docstring)
    reentry_gap: int = 3
    # how the outputs of missing samples are filled for the control law: "smooth" (predicted, then corrected by
    # the measurement after the gap) or "predict" (the model's one-step predictions only)
    gap_fill: str = "smooth"
    # when the measurement of sample k has not come this long after t_k, u(k) is computed from the predicted y(k)
    # (on_timeout); None: the controller waits (the paper's)
    measurement_timeout_s: float | None = None
    # B(1) of the estimate is kept within [B0(1) / gain_band, B0(1) gain_band], B0 the initial estimate's (the
    # nominal plant's): the sign of the loop gain and its size to a factor (module docstring); None: off
    gain_band: float | None = 2.5
    # the actuator's watchdog (the same settings the actuator has): with action "safe", an input presumed lost
    # that long after the last acknowledged one is the safe value the actuator then writes; with "substitute" the
    # controller sends a substitution value after every Control frame (:meth:`AdaptiveController.substitution`),
    # and an input presumed lost that long after is the one sent with the last acknowledged input
    watchdog: WatchdogSettings | None = None


class AdaptiveController:
    """The controller node's public face, composing its parts (module docstring): ``history``
    (:class:`LoopHistory`), ``estimator`` (:class:`Estimator`), ``designer`` (:class:`Designer`), ``law``
    (:class:`ControlLaw`), ``ledger`` (:class:`InputLedger`), ``restart`` (:class:`RestartState`) and
    ``prediction`` (:class:`PredictionRun`); all count into the one ``events``."""

    def __init__(self, settings: ControllerSettings, reference: Callable[[float], float],
                 estimator: Estimator | None = None):
        """``estimator``: a compensator's own (:class:`canloop.nodes.compensation.MeasuredDelayEstimator`); None:
        RLS on model 1 or 2 with the gain band (:class:`Estimator`). Its ``events`` are the controller's."""
        self.settings = settings
        self.model = settings.model
        self.h = settings.design.h
        self.reference = reference
        self.n_a = n_a = int(settings.order)
        self.estimator = estimator or Estimator(settings.model, settings.rls, n_a, settings.gain_band)
        self.events: Counter[str] = self.estimator.events
        self.history = LoopHistory(max(n_a, self.estimator.n_b) + 3)
        self.designer = Designer(settings.design, n_a, self.events)
        self.law = ControlLaw(settings.u_limit, self.events)
        self.ledger = InputLedger(settings.watchdog, self.events)
        self.restart = RestartState()
        self.prediction = PredictionRun()
        self._acks = settings.acknowledged
        self.last_k: int | None = None
        self.last_error = float("nan")
        self.designer.initial(self.estimator.design_model())

    @property
    def rls(self) -> RecursiveLeastSquares:
        """The estimator's recursive least squares."""
        return self.estimator.rls

    @property
    def rst(self) -> RST | None:
        """The R, S, T in use: the last good design."""
        return self.designer.rst

    @property
    def theta(self) -> np.ndarray:
        return self.estimator.theta

    def design_theta(self) -> list[float]:
        """The model the design solves for, [a_1..a_n, b_1, ..] in eq. 20/21 order (:meth:`Estimator.design_model`)."""
        return self.estimator.design_model()

    def _t(self, k: int) -> float:
        return self.settings.t0 + k * self.h

    def resume(self, theta=None) -> None:
        """Start mid-run (a restarted node): see the module docstring. ``theta``: the estimate to resume from."""
        self.estimator.restart()
        if theta is not None:
            self.estimator.set_theta(theta)
            self.designer.redesign(self.design_theta())
        self.history.forget()
        wd = self.settings.watchdog
        # the actuator's watchdog writes a value this node knows: observe the plant's motion first (module docstring)
        self.restart.resume(self.n_a if wd is not None and wd.action in ("safe", "substitute") else 0)
        self.events["resumed"] += 1

    def _held_after_restart(self, y: float, r: float) -> float:
        """What the plant holds when this restarted node starts: the watchdog's safe value, the substitution value
        (the same rule as :meth:`substitution`, under the estimate resumed from), or, when the watchdog holds a
        value this node cannot know, the steady state of output y, u = y A(1) / B(1)."""
        wd = self.settings.watchdog
        if wd is not None and wd.action == "safe":
            return wd.safe_value
        if wd is not None and wd.action == "substitute":
            u = self.estimator.static_input(r)
            return 0.0 if u is None else self.law.clip_fallback(u)
        u = self.estimator.static_input(y)
        return 0.0 if u is None else u

    def on_timeout(self, k: int) -> Control | None:
        """No measurement of sample k came by its deadline (``measurement_timeout_s`` after t_k): u(k) from the
        model's one-step prediction of y(k), so the plant is not left on u(k-1) for a whole period (module
        docstring). Not at the start, not after a restart, and not for more than ``reentry_gap - 1`` samples in a
        row (beyond that it is an outage: re-entry). The identifier is not fed the prediction."""
        if (self.last_k is None or k != self.last_k + 1 or self.restart.resuming
                or not self.prediction.allows(self.settings.reentry_gap - 1)):
            return None
        y_hat = self.estimator.predict(self.history)
        if not math.isfinite(y_hat):
            return None
        self.events["measurement_predicted"] += 1
        self.history.forget()
        run = self.prediction.length + 1
        c = self.on_measurement(Measurement(k, y_hat))
        self.prediction.extend(run)
        self.history.forget()  # the predicted y(k) is no measurement: no regressor holds it (conditional updating)
        return c

    def on_measurement(self, m: Measurement) -> Control | None:
        k, y = m.k, float(m.y)
        history, estimator = self.history, self.estimator
        if self.prediction.length and self.last_k is not None and k > self.last_k:
            if k == self.last_k + 1 and self.settings.gap_fill == "smooth" and math.isfinite(y):
                self._smooth_gap(self.prediction.length, y)  # the predicted outputs, corrected by this measurement
            self.prediction.end()
        elif self.prediction.length and self.last_k is not None and k == self.last_k:
            self.events["late_after_prediction"] += 1
            return None
        if self.restart.resuming and math.isfinite(y):
            self.restart.started()
            r = float(self.reference(self._t(k)))
            history.fill_steady(y, self._held_after_restart(y, r), r)
        if self.last_k is None:
            history.start(k)  # the past before the first measurement: the plant at rest (or resume's steady state)
        else:
            if k == self.last_k:
                self.events["duplicate"] += 1
                return None
            if k < self.last_k:
                self.events["out_of_order"] += 1
                return None
            gap = k - self.last_k - 1
            if gap > 0:
                self.events["missing"] += gap
                for _ in range(gap):  # no measurement, no u: the actuator held the last value
                    history.hold_last(estimator.predict(history))
                if self.settings.gap_fill == "smooth" and math.isfinite(y):
                    self._smooth_gap(gap, y)
                history.forget()
                if gap >= self.settings.reentry_gap and math.isfinite(y):
                    history.reenter(y, float(self.reference(self._t(k))))
                    self.events["reentered"] += 1
        if not math.isfinite(y):
            self.events["non_finite_measurement"] += 1
            return None
        self.last_k = k
        if self._acks:
            self.ledger.presume_lost_before(k - 1, history)
        if self.restart.observe():  # a restarted node observes n samples before it controls (module docstring)
            self.events["restart_observed"] += 1
            history.push(y, history.u[0], float(self.reference(self._t(k))), False, hold=True)
            history.count()
            return None

        # Identification: phi(k) = [y(k-1), y(k-2), u(k-1), ...] (eq. 20/21), only over samples that happened
        # and, with acknowledged inputs, only over inputs the plant is known to have got (conditional updating).
        spans = history.known >= estimator.samples_needed
        if spans and history.applied(estimator.inputs_needed):
            self.last_error = estimator.identify(k, y, history)
        else:
            if spans:
                self.events["identification_paused"] += 1
            self.last_error = float("nan")

        # Design: solve the Diophantine equation for the new estimate (eqs. 22-23).
        rst = self.designer.redesign(self.design_theta())

        r = float(self.reference(self._t(k)))
        u = self.law.limit(self.law.compute(rst, history, y, r))
        self.last_r = r
        # off control (the watchdog wrote what the plant holds), the reference is taken to have followed the output,
        # so that the return is the designed reference response from y to r (module docstring)
        history.push(y, u, y if self.ledger.off_control else r, not self._acks)
        if self._acks:
            self.ledger.sent(k, u)
        history.count()
        return Control(k, u)

    def prepare_next(self) -> None:
        """Compute ahead what the next measurement's identification needs that is already known (the RLS gain for
        the regressor the history holds: :meth:`Estimator.prepare`). The node processes call it after the Control
        frame is sent, so that this work is off the next sample's critical path; it changes no result."""
        self.estimator.prepare(self.history)

    def substitution(self, c: Control) -> Substitute | None:
        """What to send after ``c`` when the actuator's watchdog action is ``substitute``, else None (module
        docstring): ``u`` = r(k) A(1) / B(1) under the estimate u(k) was designed for, the input that holds the output
        at the reference (the static gain of eq. 18-21; B(1) is kept away from 0 by the gain band), written at the
        watchdog's trip; ``u_next`` = u(k+1|k), the control law (eq. 22/23) on the model's one-step prediction of
        y(k+1) (eq. 19-21), written if Control(k+1) is missed. Both clipped to ``u_limit`` and the frame's range."""
        wd = self.settings.watchdog
        if wd is None or wd.action != "substitute" or c is None:
            return None
        u = self.estimator.static_input(self.last_r)
        if u is None:
            return None
        u = self.law.clip_fallback(u)
        r_next = float(self.reference(self._t(c.k + 1)))
        y_next = self.estimator.predict(self.history)
        u_next = self.law.clip_fallback(self.law.compute(self.rst, self.history, y_next, r_next))
        if not (math.isfinite(u) and math.isfinite(u_next)):
            return None
        self.ledger.keep_substitute(c.k, u, u_next, self.history.depth)
        return Substitute(c.k, u, u_next)

    def on_actuated(self, report: Actuated) -> None:
        """The actuator wrote u(report.k) to the plant, and of u(k-1) .. u(k-4) those ``report.written`` has a
        bit for (its ``Actuated`` frame; bit i: u(k-1-i)), so a lost acknowledgement is made good by the next
        (:meth:`InputLedger.on_actuated`). Without acknowledged inputs (``settings.acknowledged`` off, the paper's
        loop) the report is ignored."""
        if self._acks:
            self.ledger.on_actuated(report, self.history)

    def _smooth_gap(self, gap: int, y: float) -> None:
        """Correct the predicted outputs of the ``gap`` missing samples with the measurement y(k) that ends the
        gap: the prediction of y(k) misses it by e; a change d of the last filled output moves that prediction by
        a_1 d (eq. 19-21), so d = e / a_1 makes the filled past consistent with y(k) under the model, and the
        earlier filled outputs share the correction in proportion (i / gap)."""
        a1 = self.estimator.theta_list()[0]
        e = y - self.estimator.predict(self.history)
        if not (math.isfinite(e) and abs(a1) > 0.1):
            return
        self.history.correct_outputs(gap, e / a1)
