"""The controller node: identification (eqs. 20-21) then pole placement (eqs. 22-23), at every measurement.

``AdaptiveController.on_measurement(m)`` takes the measurement of sample k and returns the control value u(k)
to send, or ``None`` when the measurement must not be used (a duplicate or out-of-order sample). Order within a
sample, as in an indirect self-tuning regulator: update theta with y(k) and phi(k), redesign R, S, T from the new
theta, compute u(k) = [T r(k) - S y(k) - (R - 1) u(k)] (R monic).

Numerical guards (each counted in ``events``):

- the design is refused when A and B nearly share a factor (singular Sylvester matrix) or B(1) is nearly zero;
  the last good R, S, T are kept (``design_refused``);
- covariance wind-up: bounded-trace forgetting in the identifier (``canloop.nodes.identification``);
- a control signal beyond ``u_limit`` is clipped, and the clipped value is what enters the controller's own past
  (R's u(k-i)) and the regressor, so neither the integrator in R nor the identifier winds up (``saturated``);
- B(1) of the estimate is kept within [B0(1) / ``gain_band``, B0(1) ``gain_band``], B0 the initial (nominal)
  estimate's, by projection in the metric of P (:meth:`RecursiveLeastSquares.project_gain`; ``gain_projected``).
  The true B(1) is A(1) times the static gain whatever the delay (eqs. 18-21), so the band keeps the sign of the
  loop gain and its size to a factor; 2.5 is the tightest round factor no fault-free run reaches (README).

Sequence supervision (by the sample index k): a k not above the last one is rejected (``duplicate`` or
``out_of_order``); a gap of missing samples is counted (``missing``), the actuator is assumed to have held the last
u through it, and the identifier is not updated until its regressor holds only samples that happened. The
control law still needs y(k-1), y(k-2) of the missed samples: they are filled with the identified model's
one-step predictions under the held u (eq. 19/20/21 with the current theta), an observer's estimate of what the
plant did, corrected by the measurement that ends the gap (``gap_fill = "smooth"``: :meth:`_smooth_gap`).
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


from .actuator import WatchdogSettings
from .design import DesignRefused, DesignSpec, RST, pole_placement
from .identification import N_A, RLSSettings, RecursiveLeastSquares, n_b
from canloop.busconf.messages import SUBSTITUTE_LIMIT, WRITTEN_BITS, Actuated, Control, Measurement, Substitute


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
    def __init__(self, settings: ControllerSettings, reference: Callable[[float], float]):
        self.settings = settings
        self.model = settings.model
        self.h = settings.design.h
        self.reference = reference
        self.n_a = n_a = int(settings.order)
        self.rls = RecursiveLeastSquares(settings.model, settings.rls, order=n_a)
        nb = n_b(settings.model, n_a)
        self._nb = nb
        depth = max(n_a, nb) + 3
        self._y = [0.0] * depth  # y(k-1), y(k-2), ...
        self._u = [0.0] * depth  # u(k-1), u(k-2), ...
        self._r = [0.0] * depth  # r(k-1), ...
        self._valid = depth  # past samples known to have happened (plant at rest before k = 0)
        # acknowledged inputs (module docstring): _ok[i] says _u[i] is known to be what the plant got, _hold[i]
        # that _u[i] is the held value of a sample the controller sent nothing for; _sent: k -> u(k) sent and
        # not acknowledged yet; _presumed_lost: k -> u(k) sent, never acknowledged, taken as not applied
        self._acks = settings.acknowledged
        self._ok = [True] * depth
        self._hold = [False] * depth
        self._sent: dict[int, float] = {}
        self._presumed_lost: dict[int, float] = {}
        self._head = -1  # the sample _u[0] belongs to (the plant at rest before k = 0)
        self._last_acknowledged = -1
        # the first input presumed lost after the actuator's watchdog would have tripped (None: in control); while
        # set, the past references are the measured outputs (module docstring: the return is a reference step)
        self._tripped_at: int | None = None
        self._substitutes: dict[int, tuple[float, float]] = {}  # k -> (u, u_next) of the Substitute after Control(k)
        self._predicted_run = 0  # samples in a row whose u came from a predicted y (on_timeout)
        band = settings.gain_band
        b_nominal = math.fsum(self.rls.settings.initial_theta(settings.model, n_a)[n_a:])
        self._gain_bounds = None
        if band is not None and b_nominal > 0:
            self._gain_bounds = (b_nominal / band, b_nominal * band)
        elif band is not None and b_nominal < 0:
            self._gain_bounds = (b_nominal * band, b_nominal / band)
        self.last_k: int | None = None
        self.rst: RST | None = None
        self.events: Counter[str] = Counter()
        self.last_error = float("nan")
        self._resuming = False
        self._listen = 0  # measurements a restarted node observes before it controls (resume)
        try:
            self.rst = pole_placement(self.rls.theta, settings.design, n_a)
        except DesignRefused:
            self.rst = None

    @property
    def theta(self) -> np.ndarray:
        return self.rls.theta

    def resume(self, theta=None) -> None:
        """Start mid-run (a restarted node): see the module docstring. ``theta``: the estimate to resume from."""
        if theta is not None:
            self.rls.theta = [float(v) for v in theta]
            try:
                self.rst = pole_placement(self.design_theta(), self.settings.design, self.n_a)
            except DesignRefused:
                self.events["design_refused"] += 1
        self._valid = 0
        self._resuming = True
        wd = self.settings.watchdog
        # the actuator's watchdog writes a value this node knows: observe the plant's motion first (module docstring)
        self._listen = self.n_a if wd is not None and wd.action in ("safe", "substitute") else 0
        self.events["resumed"] += 1

    def _held_after_restart(self, y: float, r: float) -> float:
        """What the plant holds when this restarted node starts: the watchdog's safe value, the substitution value
        (the same rule as :meth:`substitution`, under the estimate resumed from), or, when the watchdog holds a
        value this node cannot know, the steady state of output y, u = y A(1) / B(1)."""
        wd = self.settings.watchdog
        if wd is not None and wd.action == "safe":
            return wd.safe_value
        if wd is not None and wd.action == "substitute":
            u = self._static_input(r)
            return 0.0 if u is None else self._clip_fallback(u)
        u = self._static_input(y)
        return 0.0 if u is None else u

    def _static_input(self, level: float) -> float | None:
        """The input that holds the output at ``level`` under the estimate: level A(1) / B(1) (the static gain of
        eq. 18-21); None when B(1) is (nearly) zero or the estimate is not finite."""
        theta = self.design_theta()
        n_a = self.n_a
        a_sum = 1.0
        for a in theta[:n_a]:  # A(1) = 1 - a_1 - ... - a_n, in the order the paper's n = 2 wrote it
            a_sum -= a
        b_sum = math.fsum(theta[n_a:])
        if not (math.isfinite(a_sum) and math.isfinite(b_sum) and abs(b_sum) > 1e-9):
            return None
        return level * a_sum / b_sum

    def _steady_history(self, y: float, r: float) -> None:
        """Fill the past with the steady state of output y and the input the plant holds (_held_after_restart)."""
        u_ss = self._held_after_restart(y, r)
        depth = len(self._y)
        self._y, self._u, self._r = [y] * depth, [u_ss] * depth, [r] * depth
        self._ok, self._hold = [True] * depth, [False] * depth

    def _reenter(self, y: float, r: float) -> None:
        """Bumpless re-entry after an outage (module docstring): the past outputs and references are the present
        ones, the past inputs the value the plant holds."""
        depth = len(self._y)
        self._y, self._r = [y] * depth, [r] * depth
        self._u = [self._u[0]] * depth
        self._ok = [self._ok[0]] * depth
        self._hold = [True] * depth
        self.events["reentered"] += 1

    def on_timeout(self, k: int) -> Control | None:
        """No measurement of sample k came by its deadline (``measurement_timeout_s`` after t_k): u(k) from the
        model's one-step prediction of y(k), so the plant is not left on u(k-1) for a whole period (module
        docstring). Not at the start, not after a restart, and not for more than ``reentry_gap - 1`` samples in a
        row (beyond that it is an outage: re-entry). The identifier is not fed the prediction."""
        if (self.last_k is None or k != self.last_k + 1 or self._resuming
                or self._predicted_run >= self.settings.reentry_gap - 1):
            return None
        y_hat = self._predicted_output()
        if not math.isfinite(y_hat):
            return None
        self.events["measurement_predicted"] += 1
        self._valid = 0
        run = self._predicted_run + 1
        c = self.on_measurement(Measurement(k, y_hat))
        self._predicted_run = run
        self._valid = 0  # the predicted y(k) is no measurement: no regressor holds it (conditional updating)
        return c

    def on_measurement(self, m: Measurement) -> Control | None:
        k, y = m.k, float(m.y)
        if self._predicted_run and self.last_k is not None and k > self.last_k:
            if k == self.last_k + 1 and self.settings.gap_fill == "smooth" and math.isfinite(y):
                self._smooth_gap(self._predicted_run, y)  # the predicted outputs, corrected by this measurement
            self._predicted_run = 0
        elif self._predicted_run and self.last_k is not None and k == self.last_k:
            self.events["late_after_prediction"] += 1
            return None
        if self._resuming and math.isfinite(y):
            self._resuming = False
            self._steady_history(y, float(self.reference(self.settings.t0 + k * self.h)))
        if self.last_k is None:
            self._head = k - 1  # the past before the first measurement: the plant at rest (or resume's steady state)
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
                    self._push(self._predicted_output(), self._u[0], self._r[0], self._ok[0], hold=True)
                if self.settings.gap_fill == "smooth" and math.isfinite(y):
                    self._smooth_gap(gap, y)
                self._valid = 0
                if gap >= self.settings.reentry_gap and math.isfinite(y):
                    self._reenter(y, float(self.reference(self.settings.t0 + k * self.h)))
        if not math.isfinite(y):
            self.events["non_finite_measurement"] += 1
            return None
        self.last_k = k
        if self._acks:
            self._presume_lost_before(k - 1)
        if self._listen:  # a restarted node observes n samples before it controls (module docstring)
            self._listen -= 1
            self.events["restart_observed"] += 1
            self._push(y, self._u[0], float(self.reference(self.settings.t0 + k * self.h)), False, hold=True)
            self._valid += 1
            return None

        # Identification: phi(k) = [y(k-1), y(k-2), u(k-1), ...] (eq. 20/21), only over samples that happened
        # and, with acknowledged inputs, only over inputs the plant is known to have got (conditional updating).
        if self._valid >= max(self.n_a, self._nb) and all(self._ok[:self._nb]):
            self.last_error = self._identify(k, y)
        else:
            if self._valid >= max(self.n_a, self._nb):
                self.events["identification_paused"] += 1
            self.last_error = float("nan")

        # Design: solve the Diophantine equation for the new estimate (eqs. 22-23).
        try:
            self.rst = pole_placement(self.design_theta(), self.settings.design, self.n_a)
        except DesignRefused:
            self.events["design_refused"] += 1

        r = float(self.reference(self.settings.t0 + k * self.h))
        u = self._control_law(y, r)
        limit = self.settings.u_limit
        if limit is not None and abs(u) > limit:
            u = math.copysign(limit, u)
            self.events["saturated"] += 1
        self.last_r = r
        # off control (the watchdog wrote what the plant holds), the reference is taken to have followed the output,
        # so that the return is the designed reference response from y to r (module docstring)
        self._push(y, u, y if self._tripped_at is not None else r, not self._acks)
        if self._acks:
            self._sent[k] = u
        self._valid += 1
        return Control(k, u)

    def substitution(self, c: Control) -> Substitute | None:
        """What to send after ``c`` when the actuator's watchdog action is ``substitute``, else None (module
        docstring): ``u`` = r(k) A(1) / B(1) under the estimate u(k) was designed for, the input that holds the output
        at the reference (the static gain of eq. 18-21; B(1) is kept away from 0 by the gain band), written at the
        watchdog's trip; ``u_next`` = u(k+1|k), the control law (eq. 22/23) on the model's one-step prediction of
        y(k+1) (eq. 19-21), written if Control(k+1) is missed. Both clipped to ``u_limit`` and the frame's range."""
        wd = self.settings.watchdog
        if wd is None or wd.action != "substitute" or c is None:
            return None
        u = self._static_input(self.last_r)
        if u is None:
            return None
        u = self._clip_fallback(u)
        r_next = float(self.reference(self.settings.t0 + (c.k + 1) * self.h))
        u_next = self._clip_fallback(self._control_law(self._predicted_output(), r_next))
        if not (math.isfinite(u) and math.isfinite(u_next)):
            return None
        self._substitutes[c.k] = (u, u_next)
        keep = min(c.k - len(self._u), self._last_acknowledged)  # the last acknowledged one's for the inference
        for old in [k for k in self._substitutes if k < keep]:
            del self._substitutes[old]
        return Substitute(c.k, u, u_next)

    def _clip_fallback(self, u: float) -> float:
        limit = min(SUBSTITUTE_LIMIT, self.settings.u_limit or math.inf)
        return math.copysign(limit, u) if abs(u) > limit else u

    # -- acknowledged inputs (module docstring) ---------------------------------------------------------------
    def on_actuated(self, report: Actuated) -> None:
        """The actuator wrote u(report.k) to the plant, and of u(k-1) .. u(k-4) those ``report.written`` has a
        bit for (its ``Actuated`` frame; bit i: u(k-1-i)), so a lost acknowledgement is made good by the next.
        Without acknowledged inputs (``settings.acknowledged`` off, the paper's loop) the report is ignored."""
        if not self._acks:
            return
        k = report.k
        self._settle(k, True)
        for i in range(WRITTEN_BITS):
            j = k - 1 - i
            if j >= 0:
                self._settle(j, bool(report.written >> i & 1))

    def _settle(self, k: int, written: bool) -> None:
        """What the plant got in sample k is now known: u(k) (written) or the value held before (not written)."""
        if k in self._sent:
            u = self._sent.pop(k)
        elif k in self._presumed_lost:
            u = self._presumed_lost.pop(k)
            if written:  # taken as lost, applied after all (its acknowledgement was lost or late)
                self.events["acknowledged_late"] += 1
        else:
            return  # known already, not sent by this node (a restarted node's predecessor), or no longer held
        if written:
            self._last_acknowledged = max(self._last_acknowledged, k)
            if self._tripped_at is not None and k > self._tripped_at:
                self._tripped_at = None  # an input written after the trip: back in control
        i = self._index(k)
        if i is not None:
            if not written:
                u = self._u[i + 1] if i + 1 < len(self._u) else self._u[i]
                self.events["input_not_written"] += 1
            self._u[i], self._ok[i] = u, True
            self._refill_holds(i)

    def _index(self, k: int) -> int | None:
        """Where u(k) is in the past inputs (_u[0] is u(_head)), or None when it is no longer held."""
        i = self._head - k
        return i if 0 <= i < len(self._u) else None

    def _presume_lost_before(self, j: int) -> None:
        """u(i), i < j, sent and not acknowledged by now: the actuator did not write it (its frame or the
        acknowledgement was lost); the plant held the value before it. Acknowledgements come one frame after the
        write, within the period when the delay is, so by the measurement of i + 2 a missing one means lost."""
        wd = self.settings.watchdog
        trips_after = None if wd is None else math.ceil(wd.periods + wd.margin)
        for i in sorted(k for k in self._sent if k < j):
            self._presumed_lost[i] = self._sent.pop(i)
            self.events["input_unacknowledged"] += 1
            tripped = trips_after is not None and i - self._last_acknowledged >= trips_after
            if tripped and self._tripped_at is None:
                self._tripped_at = i  # the actuator's watchdog has taken over: the plant is off this node's control
                self.events["off_control"] += 1
            at = self._index(i)
            if at is None:
                continue
            if tripped and wd.action == "safe":
                self._u[at] = wd.safe_value  # the watchdog has tripped: the actuator wrote its safe value
            elif tripped and self._last_acknowledged in self._substitutes:
                # the watchdog has tripped and written the substitute the last acknowledged input came with
                self._u[at] = self._substitutes[self._last_acknowledged][0]
            elif i - 1 in self._substitutes and self._last_acknowledged >= i - 1 and i - 1 not in self._presumed_lost:
                # Control(i) missed after a written u(i-1): the actuator bridged it with u(i|i-1) (if its
                # Substitute came; unknown, so never identified on)
                self._u[at] = self._substitutes[i - 1][1]
            else:
                self._u[at] = self._u[at + 1] if at + 1 < len(self._u) else self._u[at]
            self._ok[at] = False
            self._refill_holds(at)
        for i in [k for k in self._presumed_lost if k < j - len(self._u)]:
            del self._presumed_lost[i]

    def _refill_holds(self, i: int) -> None:
        """The held values after _u[i] (samples the controller sent nothing for) are what _u[i] is."""
        for h in range(i - 1, -1, -1):
            if not self._hold[h]:
                break
            self._u[h], self._ok[h] = self._u[h + 1], self._ok[h + 1]

    def _identify(self, k: int, y: float) -> float:
        """One identifier step with y(k) and phi(k) (eq. 20/21), then the projection of B(1) into its band; the
        a-priori prediction error. A compensator's controller (:mod:`canloop.nodes.compensation`) overrides this
        and :meth:`design_theta`."""
        err = self.rls.update(self.rls.regressor(self._y, self._u), y)
        if self._gain_bounds is not None and self.rls.project_gain(*self._gain_bounds):
            self.events["gain_projected"] += 1
        return err

    def design_theta(self) -> list[float]:
        """The model the design solves for, [a_1..a_n, b_1, ..] in eq. 20/21 order: the estimate itself."""
        return self.rls.theta_list()

    def _control_law(self, y: float, r: float) -> float:
        """R u(k) = T r(k) - S y(k): eq. 22 (model 1) or eq. 23 (model 2) with R monic."""
        rst = self.rst
        if rst is None:
            return self._u[0]
        u = 0.0
        T, S, R = rst.T, rst.S, rst.R
        u += T[0] * r - S[0] * y
        for i in range(1, len(T)):
            u += T[i] * self._r[i - 1]
        for i in range(1, len(S)):
            u -= S[i] * self._y[i - 1]
        for i in range(1, len(R)):
            u -= R[i] * self._u[i - 1]
        return u

    def _smooth_gap(self, gap: int, y: float) -> None:
        """Correct the predicted outputs of the ``gap`` missing samples with the measurement y(k) that ends the
        gap: the prediction of y(k) misses it by e; a change d of the last filled output moves that prediction by
        a_1 d (eq. 19-21), so d = e / a_1 makes the filled past consistent with y(k) under the model, and the
        earlier filled outputs share the correction in proportion (i / gap)."""
        a1 = self.rls.theta_list()[0]
        e = y - self._predicted_output()
        if not (math.isfinite(e) and abs(a1) > 0.1):
            return
        d = e / a1
        for i in range(min(gap, len(self._y))):  # _y[0] is the last missing sample
            self._y[i] += d * (gap - i) / gap

    def _predicted_output(self) -> float:
        """phi^T theta over the history held now: the model's estimate of a sample that was not measured."""
        y_hat = self.rls.predict(self.rls.regressor(self._y, self._u))
        return y_hat if math.isfinite(y_hat) else self._y[0]

    def _push(self, y: float, u: float, r: float, ok: bool = True, hold: bool = False) -> None:
        self._y.insert(0, y)
        self._y.pop()
        self._u.insert(0, u)
        self._u.pop()
        self._r.insert(0, r)
        self._r.pop()
        self._ok.insert(0, ok)
        self._ok.pop()
        self._hold.insert(0, hold)
        self._hold.pop()
        self._head += 1
