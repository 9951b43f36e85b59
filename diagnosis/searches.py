"""Fitting a model: one cause's parameters searched with the others held, several by coordinate descent,
and the held-out prediction.

One cause's parameter is searched with the others held (:func:`search`: the delay by output error on a grid of
h/12, the limit and the width on quantiles of |u|, the load's time on a grid of h/2, the fractional delay's mean
by the variance-components likelihood, the lost updates by :mod:`.losses`); a model of several causes is fitted by
cycling over them (:func:`fit_model`, coordinate descent started from each cause's own fit).
:func:`heldout_prediction` fits the causes on a mask and predicts the whole record.

Contract: every search returns a new :class:`~.model.Model` (models are immutable by convention); the
``search_*`` functions also return what the profile intervals need (:mod:`.intervals`): the residual sum of
squares as a function of the parameter, its minimiser and its minimum.

May import: numpy, :mod:`.model`, :mod:`.fitting`, :mod:`.losses`, :mod:`.causes`. Imported by: the intervals, the
selection.
"""

from __future__ import annotations

import math

import numpy as np

from .causes import SIGNAL_PATH, TIMING_CAUSES
from .fitting import Projector, fit_linear, profile_interval, scalar_search
from .losses import decode_with, search_loss
from .model import Context, Evaluation, Model, Timing, actuator_maps, design, evaluate, hold, mask_key, plant_input


class _Rss:
    """rss of the model for many trial plant outputs (a varied delay, limit or width), the model's other linear
    columns fitted (one SVD for the whole grid)."""

    def __init__(self, ctx: Context, model: Model, mask):
        base, cols, names = design(ctx, model, np.zeros(ctx.n))
        self.gain = "gain_mismatch" in model
        fixed = cols[1:] if self.gain else cols
        self.proj = Projector(ctx.y, fixed, mask)
        self.zero = np.zeros(ctx.n)

    def __call__(self, sims: np.ndarray) -> np.ndarray:
        sims = sims if sims.ndim == 2 else sims[:, None]
        if self.gain:
            return self.proj.rss_extra_column(self.zero, sims)
        return self.proj.rss_many(sims)


def profile(fun, best: float, fmin: float, threshold: float, lower: float, upper: float, step: float,
             bisections: int = 12) -> tuple[float, float]:
    return profile_interval(fun, best, fmin, threshold, lower, upper, step, bisections=bisections)


def delay_upper(ctx: Context) -> float:
    h = ctx.plant.h
    return float(min(max(6 * h, 2.0), ctx.n * h / 4))


def search_delay(ctx: Context, model: Model, cause: str, mask, upper: float) -> tuple[Model, dict]:
    """Output-error search of the delay on a grid of h/12, refined by golden section."""
    h = ctx.plant.h
    w = plant_input(ctx, model)
    rss = _Rss(ctx, model, mask)

    def many(Ds):
        return rss(ctx.plant.simulate_delays(w, np.asarray(Ds, float)))

    grid = np.arange(0.0, upper + 1e-12, h / 12)
    D, rmin, _ = scalar_search(lambda D: float(many([D])[0]), grid, fun_many=many)
    return model.with_(cause, delay_s=float(D)), {"rss": lambda D: float(many([D])[0]), "best": D, "rmin": rmin}


def _input_map_grid(ctx: Context, model: Model, cause: str) -> tuple[np.ndarray, np.ndarray]:
    """(the input the map acts on, the grid of its parameter)."""
    u = ctx.u if cause == "actuator_saturation" else actuator_maps(model, ctx.u, skip="deadzone")
    au = np.abs(u)
    top = float(np.max(au)) if au.size else 0.0
    if cause == "actuator_saturation":
        # down to the 5 % quantile of |u|: a controller winding up against the limit records |u| far above it
        q05 = max(float(np.quantile(au, 0.05)), 1e-9 * top, 1e-300)
        grid = np.unique(np.concatenate([np.quantile(au, np.linspace(0.05, 1.0, 40)), np.geomspace(q05, top, 60),
                                         [top * 1.01]]))
        return u, grid[grid > 0]
    q80 = float(np.quantile(au, 0.8))
    return u, np.unique(np.concatenate([[0.0], np.quantile(au, np.linspace(0.02, 0.8, 24)),
                                        np.linspace(0, q80, 40)]))


def search_map(ctx: Context, model: Model, cause: str, mask) -> tuple[Model, dict]:
    key = "limit" if cause == "actuator_saturation" else "width"
    _, grid = _input_map_grid(ctx, model, cause)
    timing = Timing(ctx, model)
    rss = _Rss(ctx, model, mask)

    lost = model.get("packet_loss", "lost") if "packet_loss" in model and not ctx.measured_timing else None

    def inputs(ps) -> np.ndarray:
        ps = np.asarray(ps, float)[None, :]
        W = actuator_maps(model, ctx.u[:, None], **{key: ps})
        return hold(W, lost) if lost is not None else W

    def many(ps):
        return rss(timing.simulate(inputs(ps)))

    p, rmin, _ = scalar_search(lambda p: float(many([p])[0]), grid, fun_many=many)
    return model.with_(cause, **{key: float(p)}), {"rss": lambda p: float(many([p])[0]), "best": p, "rmin": rmin,
                                                   "grid": grid}


def load_start(ctx: Context) -> float:
    """The earliest load-step time searched. A step is told from a sensor bias by the level before it, and that
    level is not known while the fitted initial state's free response has not decayed: the search starts two
    time constants of the plant's slowest mode after the record's start (the free response down to e^-2, 14 %),
    and at least 3 + n samples in (three, and the n initial-state coefficients of a plant of order n)."""
    lam = np.linalg.eigvals(ctx.plant.A)
    slowest = float(np.min(np.abs(lam.real))) if lam.size else 0.0
    settle = 2.0 / slowest if slowest > 0 else 0.0
    h = ctx.plant.h
    return float(ctx.t[0] + min(max((3 + ctx.plant.order) * h, settle), 0.25 * (ctx.t[-1] - ctx.t[0])))


def search_load(ctx: Context, model: Model, mask) -> tuple[Model, dict]:
    h, t = ctx.plant.h, ctx.t
    probe = model.without("load_disturbance")
    sim = Timing(ctx, probe).simulate(plant_input(ctx, probe))
    base, cols, _ = design(ctx, probe, sim)
    proj = Projector(ctx.y, cols, mask)

    t_read = ctx.t_read

    def many(Ts):
        Ts = np.asarray(Ts, float)
        return proj.rss_extra_column(base, ctx.plant.step(t_read[:, None] - Ts[None, :]))

    grid = np.arange(load_start(ctx), t[-1] - 3 * h, h / 2)
    if "load_steps" not in ctx._cache:
        ctx._cache["load_steps"] = ctx.plant.step(t_read[:, None] - grid[None, :])
    steps = ctx._cache["load_steps"]
    T, rmin, _ = scalar_search(lambda T: float(many([T])[0]), grid,
                               fun_many=lambda Ts: proj.rss_extra_column(base, steps))
    return model.with_("load_disturbance", time_s=float(T)), {"rss": lambda T: float(many([T])[0]), "best": T,
                                                               "rmin": rmin}


def _search_fractional(ctx: Context, model: Model, mask, heldout: bool) -> tuple[Model, dict]:
    """The mean delay by maximum likelihood under the variance-components model (GLS: the samples after large
    input changes, where the varying delay shows most, weigh less than in the output-error fit). For held-out
    prediction (``heldout``) only the deterministic part matters: the output-error search of the mean."""
    h = ctx.plant.h
    upper = h * (1 - 1e-9)
    start = model.get("fractional_delay", "delay_s")
    probe, info = search_delay(ctx, model.with_("fractional_delay"), "fractional_delay", mask, upper)
    if heldout:
        return probe, info
    D0 = probe.delay_s if start is None else start
    cache: dict[float, Evaluation] = {}

    def negll(D: float) -> float:
        D = float(D)
        if D not in cache:
            cache[D] = evaluate(ctx, model.with_("fractional_delay", delay_s=D), mask)
        return -cache[D].loglik

    # around the start (or the output-error mean), and at the period's quarters: beside another cause the output
    # error's mean can lie far from the likelihood's (beside a saturation, a mean of 0.41 h by the likelihood read
    # at 0.06 h by output error), and a grid only around it did not reach the likelihood's maximum
    grid = np.unique(np.clip(np.concatenate([D0 + np.linspace(-0.2, 0.2, 7) * h, [probe.delay_s],
                                             np.array([0.25, 0.5, 0.75]) * h]), 0.0, upper))
    D, nll, _ = scalar_search(negll, grid, refine=6)
    return model.with_("fractional_delay", delay_s=float(D)), {"negll": negll, "best": D, "nll": nll,
                                                                "eval": cache[D]}


def search(ctx: Context, model: Model, cause: str, mask=None, heldout: bool = False) -> Model:
    """The model with ``cause``'s parameters fitted, the other causes' held. ``heldout``: only the deterministic
    part is needed (the fractional delay's mean by output error, not by the variance-components likelihood).

    Memoised on the record (``ctx._cache``): a search is a function of the model's parameters, the mask and
    ``heldout``, and the coordinate descents of the selection's fits ask the same one again (a cycle that has
    converged repeats the last; every fit of a set holding a cause starts from that cause's own fit). The decoder
    of lost updates (blind) sets every parameter of ``packet_loss``, so its search is keyed without them."""
    key = ("search", cause, model.key(drop=cause if cause == "packet_loss" and not ctx.measured_timing else None), mask_key(mask), heldout)
    memo = ctx._cache.get(key)
    if memo is None:
        memo = ctx._cache[key] = _search(ctx, model, cause, mask, heldout)
    return memo


def _search(ctx: Context, model: Model, cause: str, mask, heldout: bool) -> Model:
    if cause in ("gain_mismatch", "sensor_bias"):
        return model.with_(cause)  # linear: fitted at every evaluation
    if ctx.measured_timing and cause in TIMING_CAUSES:
        return model.with_(cause)  # measured: nothing to fit
    if cause == "constant_delay":
        return search_delay(ctx, model, cause, mask, delay_upper(ctx))[0]
    if cause == "fractional_delay":
        return _search_fractional(ctx, model, mask, heldout)[0]
    if cause in ("actuator_saturation", "deadzone"):
        return search_map(ctx, model, cause, mask)[0]
    if cause == "load_disturbance":
        return search_load(ctx, model, mask)[0]
    if cause == "packet_loss":
        return search_loss(ctx, model, mask)
    raise ValueError(cause)


def fit_model(ctx: Context, causes, mask=None, start: Model | None = None, heldout: bool = False,
              rounds: int = 4, tol: float = 0.05) -> Evaluation:
    """The model holding ``causes``, fitted on the masked samples: each cause not in ``start`` searched given
    the others, then cycles over all of them (coordinate descent; one cause: one search) until the log
    likelihood gains less than ``tol`` in a cycle, ``rounds`` at most (parameters that trade with each other, a
    delay and a limit, converge along their ridge in a few)."""
    causes = [c for c in SIGNAL_PATH if c in causes]
    model = Model({c: start.params[c] for c in causes if start is not None and c in start})
    for c in causes:
        if c not in model:
            model = search(ctx, model, c, mask, heldout)
    if len(causes) > 1:
        # the cycles move the fractional delay's mean by output error (cheap); the variance-components search
        # refines it once the other causes have settled
        ll = -math.inf
        for _ in range(rounds):
            for c in causes:
                model = search(ctx, model, c, mask, heldout=True if c == "fractional_delay" else heldout)
            ev = evaluate(ctx, model, mask, re=False)
            if ev.loglik < ll + tol:
                break
            ll = ev.loglik
        if "fractional_delay" in causes and not heldout:
            model = search(ctx, model, "fractional_delay", mask)
        return evaluate(ctx, model, mask, re=not heldout)
    if start is not None and causes and causes[0] in start:
        model = search(ctx, model, causes[0], mask, heldout)
    return evaluate(ctx, model, mask, re=not heldout)


def heldout_prediction(ctx: Context, causes, mask: np.ndarray, start: Model | None = None) -> np.ndarray:
    """The model's output over the whole record with the causes' parameters (nonlinear and linear) fitted on
    ``mask`` only and the initial state, a nuisance every model has, fitted on the whole record. A fractional
    delay predicts with its mean (the tau_k are not identifiable one by one); lost updates, which are, are
    decoded from the whole record with the rate and noise variance fitted on ``mask`` (:func:`decode_with`)."""
    if not causes:
        return fit_linear(ctx.y, ctx.base0, ctx.free).yhat
    ev = fit_model(ctx, causes, mask, start=start, heldout=True, rounds=1)
    model = ev.model
    if "packet_loss" in model and not ctx.measured_timing:
        model = decode_with(ctx, model)
    sim = Timing(ctx, model).simulate(plant_input(ctx, model))
    base, cols, names = design(ctx, model, sim)
    k = len(names)
    fixed = base + (np.column_stack(cols[:k]) @ ev.lf.coef[:k] if k else 0.0)
    return fit_linear(ctx.y, fixed, ctx.free).yhat
