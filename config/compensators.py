"""The compensator registry: each compensator of the varying delay registered once, with everything that depends on
which one a run uses (python-can's ``MESSAGE_WRITERS`` is the model: one dict, no name tests elsewhere).

An entry (:class:`CompensatorEntry`) says what it is (:class:`canloop.nodes.compensation.Compensator`: source,
assumptions, frames per sample), checks the experiment it is configured in (:meth:`~CompensatorEntry.check`),
prepares what its nodes need before a runtime's clock starts (:meth:`~CompensatorEntry.prepare`), builds the
controller and the actuator of both runtimes, names the loop in tables and run directories, says when the
actuator holds u(k) to a fixed instant (:meth:`~CompensatorEntry.hold_s`: what the plant then sees), and turns a
recorded estimate into the model the design solved for (:meth:`~CompensatorEntry.design_model`).

``none`` (:class:`PaperLoop`) is the paper's models 1 and 2; ``buffered`` (:class:`Buffered`) and ``measured``
(:class:`Measured`) are described in :mod:`canloop.nodes.compensation`. A new compensator is one subclass and one
entry in :data:`REGISTRY`; the command line's ``--compensator`` choices, the sweep's axis and the tables read the
registry.
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from canloop.errors import InputError
from canloop.nodes.actuator import Actuator
from canloop.nodes.compensation import COMPENSATORS, BufferedActuator, Compensator, MeasuredDelayController
from canloop.nodes.controller import AdaptiveController

if TYPE_CHECKING:  # pragma: no cover
    from .experiment import ExperimentConfig
    from .setup import LoopSetup


class CompensatorEntry:
    """The paper's loop: model 1 or 2, the actuator applies u(k) at t_k + tau_k. The other entries override."""

    name = "none"
    #: the actuator holds u(k) to a fixed instant t_k + d (:meth:`hold_s`)
    holds = False
    #: the models the compensators' table runs it with (``canloop table --compensators``)
    table_models: tuple[int, ...] = (2,)
    #: the batch engine (:mod:`canloop.sim.batch`) models its nodes; else its rows run on the event engine
    batch_engine = False
    #: which of the batch engine's controllers runs its rows: ``rst`` (models 1 and 2), ``measured``, ``lqg``
    batch_controller = "rst"

    @property
    def info(self) -> Compensator:
        """What it is: source, assumptions, frames per sample, whether the actuator reports each write."""
        return COMPENSATORS[self.name]

    def check(self, cfg: "ExperimentConfig") -> None:
        """An InputError when ``cfg`` asks this compensator for something it cannot do."""
        if cfg.compensation.buffer_s is not None:
            raise InputError(f"buffer {cfg.compensation.buffer_s!r} s: only the buffered compensator holds u(k) to "
                             "t_k + d")

    def label(self, model: int) -> str:
        """What tables and reports call the loop: ``model 1``, ``model 2``, ``buffered``, ``measured``."""
        return f"model {model}"

    def tag(self, model: int) -> str:
        """The loop in a run directory's name: ``m1``, ``m2``, or the compensator's name."""
        return f"m{model}"

    def prepare(self, setup: "LoopSetup") -> None:
        """What the nodes need, computed before a runtime's clock starts (an InputError for a delay it cannot
        take)."""

    def hold_s(self, setup: "LoopSetup") -> float | None:
        """The fixed instant t_k + d the actuator holds every u(k) to (the plant then sees max(d, tau_k)), or None."""
        return None

    def controller(self, setup: "LoopSetup") -> AdaptiveController:
        return AdaptiveController(setup.cfg.controller_settings(), setup.cfg.reference)

    def actuator(self, setup: "LoopSetup", **kwargs: Any) -> Actuator:
        return Actuator(setup.taus, setup.h, **kwargs)

    def design_model(self, cfg: "ExperimentConfig", theta: list[float], samples: list[dict]) -> list[float]:
        """The model the design solves for, from a recorded final estimate ``theta`` and the recording's samples
        (eq. 20/21 order): the estimate itself."""
        return theta

    def theta_names(self, order: int, size: int) -> list[str]:
        """The names of the estimate's ``size`` entries for a plant of this order: a1..an, b1..b_nb (eq. 20/21)."""
        return [f"a{i}" for i in range(1, order + 1)] + [f"b{j}" for j in range(1, size - order + 1)]

    def theta_meaning(self, model: int) -> str:
        """Where the estimate's model is, for a person reading it."""
        return f"eq. {20 if model == 1 else 21}"

    #: what the design solved for, when it is not the estimate itself (None: the estimate)
    design_meaning: str | None = None


class PaperLoop(CompensatorEntry):
    """``none``: the paper's loop."""

    table_models = (1, 2)
    batch_engine = True


class Buffered(CompensatorEntry):
    """``buffered``: the actuator holds u(k) to t_k + d; the controller starts from the exact model at tau = d."""

    name = "buffered"
    holds = True
    batch_engine = True

    def check(self, cfg: "ExperimentConfig") -> None:
        d = cfg.compensation.buffer_s
        if d is not None and not (isinstance(d, (int, float)) and math.isfinite(d) and 0.0 <= d < cfg.h):
            raise InputError(f"buffer {d!r} s: the fixed actuation instant t_k + d must lie within the sampling "
                             f"period, 0 <= d < h = {cfg.h:g} s")

    def label(self, model: int) -> str:
        return self.name if model == 2 else f"{self.name}, model {model}"

    def tag(self, model: int) -> str:
        return self.name

    def prepare(self, setup: "LoopSetup") -> None:
        setup.buffer_s  # noqa: B018 - a buffer beyond the period fails here, before a node is built

    def hold_s(self, setup: "LoopSetup") -> float | None:
        from .setup import default_buffer_s

        d = setup.cfg.compensation.buffer_s
        return d if d is not None else default_buffer_s(setup.cfg)

    def controller(self, setup: "LoopSetup") -> AdaptiveController:
        """Model 1 or 2 starting from the nominal plant's exact parameters at the constant delay d (eq. 18)."""
        cfg, settings = setup.cfg, setup.cfg.controller_settings()
        if cfg.rls.theta0 is None:
            from canloop.nodes.identification import n_b
            from canloop.plant.model import discrete_parameters

            theta0 = discrete_parameters(cfg.plant, cfg.h, setup.buffer_s, n_b(cfg.model, cfg.plant.order))
            settings = replace(settings, rls=replace(settings.rls, theta0=tuple(float(v) for v in theta0)))
        return AdaptiveController(settings, cfg.reference)

    def actuator(self, setup: "LoopSetup", **kwargs: Any) -> Actuator:
        return BufferedActuator(setup.taus, setup.h, setup.buffer_s, **kwargs)


class _OwnModel(CompensatorEntry):
    """A compensator whose controller has a model of its own, not model 1 or 2's choice: run with ``model = 2``
    only (``why_model_2`` says why) and named by its name alone."""

    why_model_2 = ""

    def check(self, cfg: "ExperimentConfig") -> None:
        if cfg.model != 2:
            raise InputError(f"compensator {self.name} with model {cfg.model}: {self.why_model_2}; leave the model "
                             "at 2")
        super().check(cfg)

    def label(self, model: int) -> str:
        return self.name

    def tag(self, model: int) -> str:
        return self.name


class Measured(_OwnModel):
    """``measured``: the actuator reports each write; the controller identifies the delay-dependent model."""

    name = "measured"
    batch_engine = True
    batch_controller = "measured"
    why_model_2 = "it has model 2's structure (eq. 21, its numerator a function of the measured delay)"

    def prepare(self, setup: "LoopSetup") -> None:
        from canloop.plant.delay_dependence import measured_parameters

        cfg = setup.cfg
        _delays_within_the_period(setup, "the measured compensator's model (eq. 14 with Gamma_2(tau), "
                                         "Gamma_3(tau)) holds delays shorter than a period")
        # the nominal plant's parameters of the delay-dependent model, computed before a runtime's clock starts
        setup.measured_nominal = measured_parameters(cfg.plant, cfg.h)

    def controller(self, setup: "LoopSetup") -> AdaptiveController:
        cfg = setup.cfg
        return MeasuredDelayController(cfg.controller_settings(), cfg.reference, setup.measured_nominal)

    def design_model(self, cfg: "ExperimentConfig", theta: list[float], samples: list[dict]) -> list[float]:
        """E[B(tau)] over the delays the run reported (each more than a period before the last sample, as the
        controller holds them), in eq. 21 order (:func:`canloop.nodes.compensation.expected_model`)."""
        from canloop.nodes.compensation import delay_moments, expected_model

        last = max(int(s["k"]) for s in samples)
        delays = [round(float(s["actuation_delay_s"]), 6) for s in sorted(samples, key=lambda s: s["k"])
                  if s.get("actuation_delay_s") is not None and int(s["k"]) <= last - 2
                  and 0 <= float(s["actuation_delay_s"]) < cfg.h]
        return expected_model(theta, delay_moments(delays, cfg.h, cfg.rls.forgetting), n_a=cfg.plant.order)

    def theta_names(self, order: int, size: int) -> list[str]:
        """a1..an, b0_1..b0_n, then p(m,j): the numerator's dependence on s_(k-m)^j (eq. 14 with Gamma_2, Gamma_3
        of eqs. 16-17 on a polynomial basis in tau / h)."""
        degree = (size - 2 * order) // order
        return ([f"a{i}" for i in range(1, order + 1)] + [f"b0_{i}" for i in range(1, order + 1)]
                + [f"p{m},{j}" for m in range(1, order + 1) for j in range(1, degree + 1)])

    def theta_meaning(self, model: int) -> str:
        return "the delay-dependent model, eq. 14 with Gamma_2(tau), Gamma_3(tau) of eqs. 16-17"

    design_meaning = "E[B(tau)] over the reported delays, eq. 21 order"


class Lqg(_OwnModel):
    """``lqg``: the stochastic-optimal controller for the delay distribution (Nilsson 1998;
    :mod:`canloop.nodes.lqg_design`), the actuator reporting each delay (its filter uses the past ones)."""

    name = "lqg"
    batch_engine = True
    batch_controller = "lqg"
    why_model_2 = "the LQG identifies no model (it is designed for the nominal plant and the delay distribution)"

    def prepare(self, setup: "LoopSetup") -> None:
        _delays_within_the_period(setup, "the LQG's jump-linear model (Gamma_0(tau), Gamma_1(tau)) holds delays "
                                         "shorter than a period")
        setup.lqg_design = lqg_design(setup.cfg)  # before a runtime's clock starts

    def controller(self, setup: "LoopSetup"):
        from canloop.nodes.identification import n_b
        from canloop.nodes.lqg import LQGController
        from canloop.plant.model import discrete_parameters

        cfg, design = setup.cfg, setup.lqg_design
        mean_s = float(design.probabilities @ design.values_s)
        theta = discrete_parameters(cfg.plant, cfg.h, mean_s, n_b(2, cfg.plant.order))
        return LQGController(cfg.controller_settings(), cfg.reference, design, cfg.plant, theta)

    def design_model(self, cfg: "ExperimentConfig", theta: list[float], samples: list[dict]) -> list[float]:
        raise InputError(f"a run of the lqg compensator (it estimates no model); give --controller lqg --delay "
                         f"{cfg.delay} (and --loop for its loop)")

    def theta_meaning(self, model: int) -> str:
        return ("none estimated: the LQG is designed for the delay distribution; shown, the nominal model at the "
                "mean delay, eq. 18")


def lqg_design(cfg: "ExperimentConfig"):
    """The ``lqg`` compensator's design (:func:`canloop.nodes.lqg_design.design_lqg`, default weights and noises)
    for the delay distribution the plant sees: the sequence's on a grid (:func:`canloop.config.delays.
    delay_distribution`), never below the loop's own delay (:func:`canloop.config.setup.natural_delay_s`).
    Designed once per plant, h, delay sequence and loop delay in a process (every seed of a sweep or table shares
    it; its arrays are read-only)."""
    from .setup import natural_delay_s

    return _lqg_design(cfg.plant, float(cfg.h), cfg.delay, float(natural_delay_s(cfg)))


@functools.lru_cache(maxsize=64)
def _lqg_design(plant, h: float, delay: str, floor_s: float):
    from canloop.nodes.lqg_design import design_lqg

    from .delays import delay_distribution, held_distribution

    delays = held_distribution(delay_distribution(delay, h), floor_s)
    design = design_lqg(plant, h, delays.values_s, delays.probabilities, reported=True)
    for value in vars(design).values():
        if isinstance(value, np.ndarray):
            value.flags.writeable = False
    return design


def _delays_within_the_period(setup: "LoopSetup", why: str) -> None:
    """An InputError when some of the sequence's delays are h or more (``why``: the model that needs them below)."""
    if np.any(setup.taus >= setup.h):
        outside = float(np.mean(setup.taus >= setup.h))
        raise InputError(f"delay {setup.cfg.delay!r}: {outside:.1%} of its delays are not within the period "
                         f"[0, h = {setup.h:g} s); {why}")


#: compensator name -> its entry; the one place a compensator's name decides anything
REGISTRY: dict[str, CompensatorEntry] = {entry.name: entry for entry in (PaperLoop(), Buffered(), Measured(),
                                                                         Lqg())}


def compensator(name: str) -> CompensatorEntry:
    """The registry's entry for ``name``, or an InputError listing the names."""
    entry = REGISTRY.get(name)
    if entry is None:
        raise InputError(f"compensator {name!r}: use one of {', '.join(REGISTRY)}")
    return entry


def label(name: str, model: int) -> str:
    """What tables and reports call a loop of this compensator and model (``model 2``, ``buffered``, ...)."""
    return compensator(name).label(model)
