"""The extended model and its evaluation: the core every search, interval and the selection build on.

An extended model (:class:`Model`) holds any set of the causes, composed along the signal path of
:mod:`canloop.plant.effects`::

    u(k) --[packet loss: hold the last u]--> saturation --> deadzone --> x gain --> (+ load step)
         --> plant, u applied at t_k + delay (eqs. 12-19; or at the measured t_act) --> (+ sensor bias) --> y

Its nonlinear parameters (the delay, the limit, the width, the load's time, the lost updates) are held in the
model; its linear ones (the gain ratio, the load's magnitude, the bias, and the initial state x(t_0), which every
model fits) are fitted by least squares at every evaluation (:func:`evaluate`). Likelihoods are Gaussian in the
output error with the noise variance profiled out (the variance-components likelihood when the model holds a
fractional delay, :mod:`.variance_components`, plus the Bernoulli prior of the decoded losses), so that models of
any set of causes compare by BIC.

Contract: :class:`Context` is the record on the grid with the nominal plant; :func:`evaluate` of a
:class:`Model` on (the masked samples of) it returns an :class:`Evaluation` (the fit, its log likelihood, its
number of parameters beyond the nominal model). Nothing here searches a parameter (:mod:`.searches`).

May import: numpy, :mod:`.causes`, :mod:`.fitting`, :mod:`.nominal`, :mod:`.variance_components`. Imported by:
the searches, the decoder, the intervals, the delay evidence, the selection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .causes import DELAY_CAUSES, N_PARAMS, SIGNAL_PATH, TIMING_CAUSES
from .fitting import LinearFit, fit_linear
from .nominal import NominalPlant
from .variance_components import delay_jacobian, random_effects_loglik, sigma_bound


def gaussian_loglik(rss: float, m: int) -> float:
    return -0.5 * m * (math.log(2 * math.pi * max(rss, 1e-300) / m) + 1.0)


@dataclass
class Context:
    """What every cause needs: the data on the grid and the nominal plant sampled at h."""

    plant: NominalPlant
    t: np.ndarray  # sampling instants on the grid t_0 + k h
    y: np.ndarray
    u: np.ndarray
    t_act: np.ndarray | None  # measured actuation instants on the grid's time base (NaN: never applied)
    base0: np.ndarray  # nominal simulation from rest
    # with t_act: each sample's jitter, the recorded sampling instant minus its grid instant (t_act is then
    # t + delay, the delay measured from the recorded instant)
    jitter: np.ndarray | None = None
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def n(self) -> int:
        return self.y.size

    @property
    def free(self) -> list[np.ndarray]:
        return [self.plant.free[:, i] for i in range(self.plant.order)]

    @property
    def measured_timing(self) -> bool:
        return self.t_act is not None

    @property
    def t_read(self) -> np.ndarray:
        """The instants the outputs were read at (the grid, moved by the sampling jitter when it is known)."""
        return self.t if self.jitter is None else self.t + self.jitter


def sample_count(ctx: Context, mask) -> int:
    return ctx.n if mask is None else int(np.sum(mask))


class Model:
    """A set of causes with their nonlinear parameters (cause -> {name: value}); immutable by convention."""

    def __init__(self, params: dict | None = None):
        self.params = {c: dict(v) for c, v in (params or {}).items()}

    @property
    def causes(self) -> tuple[str, ...]:
        return tuple(c for c in SIGNAL_PATH if c in self.params)

    def __contains__(self, cause: str) -> bool:
        return cause in self.params

    def with_(self, cause: str, **values) -> "Model":
        new = Model(self.params)
        new.params.setdefault(cause, {}).update(values)
        return new

    def without(self, cause: str) -> "Model":
        return Model({c: v for c, v in self.params.items() if c != cause})

    def get(self, cause: str, key: str, default=None):
        return self.params.get(cause, {}).get(key, default)

    def key(self, drop: str | None = None) -> tuple:
        """A hashable value equal for two models of the same parameters (arrays by their bytes), ``drop``'s
        left out: what a search's result depends on, for :func:`.searches.search`'s memo."""
        return tuple(sorted((c, tuple(sorted((k, _value_key(v)) for k, v in p.items())))
                            for c, p in self.params.items() if c != drop))

    @property
    def delay_s(self) -> float:
        for c in DELAY_CAUSES:
            if c in self.params:
                return float(self.params[c].get("delay_s", 0.0))
        return 0.0


def _value_key(v):
    if isinstance(v, np.ndarray):
        return (v.dtype.str, v.shape, v.tobytes())
    return v


def mask_key(mask) -> bytes | None:
    """A hashable value of a sample mask (None: every sample)."""
    return None if mask is None else np.asarray(mask, bool).tobytes()


def hold(w: np.ndarray, lost: np.ndarray) -> np.ndarray:
    """The actuator's input when the updates in ``lost`` never arrive: the last applied value is held (0 before
    the first). ``w`` is one input (n) or one per column (n x G). Always a new array, never ``w`` itself: the loss
    decoders write into what it returns (``w`` can be the record's own u, which a write would change for every
    later fit)."""
    if not np.any(lost):
        return w.copy()
    src = np.maximum.accumulate(np.where(lost, -1, np.arange(lost.size)))
    out = w[np.maximum(src, 0)]
    out[src < 0] = 0.0
    return out


def saturate(u: np.ndarray, limit: float) -> np.ndarray:
    return np.clip(u, -limit, limit)


def deadzone(u: np.ndarray, width: float) -> np.ndarray:
    return np.sign(u) * np.maximum(np.abs(u) - width, 0.0)


def actuator_maps(model: Model, w: np.ndarray, skip: str | None = None, limit=None, width=None) -> np.ndarray:
    """The actuator's static maps (saturation, then deadzone) of the model, except ``skip``; ``limit`` or
    ``width`` (arrays, one per column of the result) replace the model's."""
    limit = model.get("actuator_saturation", "limit") if limit is None else limit
    if limit is not None and skip != "actuator_saturation":
        w = saturate(w, limit)
    width = model.get("deadzone", "width") if width is None else width
    if width is not None and skip != "deadzone":
        w = deadzone(w, width)
    return w


def plant_input(ctx: Context, model: Model) -> np.ndarray:
    """The plant's input before the gain: the recorded u through the model's actuator (losses held, maps).
    Holding a lost update and a static map commute, so the maps may be applied first."""
    w = actuator_maps(model, ctx.u)
    if "packet_loss" in model and not ctx.measured_timing:
        lost = model.get("packet_loss", "lost")
        if lost is not None:
            w = hold(w, lost)
    return w


class Timing:
    """How the model applies the plant input: held from t_k + delay on the grid (eqs. 14-19), or switched at
    measured instants (t_act present and a timing cause in the model)."""

    def __init__(self, ctx: Context, model: Model):
        self.plant = ctx.plant
        self.delay_s = model.delay_s
        self.events = None
        if ctx.measured_timing and any(c in model for c in TIMING_CAUSES):
            key = ("events", "packet_loss" in model, any(c in model for c in DELAY_CAUSES))
            if key not in ctx._cache:
                ctx._cache[key] = _event_matrix(ctx, *key[1:])
            self.events = ctx._cache[key]

    def simulate(self, w: np.ndarray) -> np.ndarray:
        """Plant output from rest for the input w (n) or for each column of w (n x G)."""
        if self.events is None:
            if w.ndim == 1:
                return self.plant.simulate(w, self.delay_s)
            return self.plant.simulate_many(w, self.delay_s)
        S, idx = self.events
        wk = w[idx]
        dw = np.diff(np.concatenate([np.zeros((1,) + wk.shape[1:]), wk]), axis=0)
        return S @ dw


def _event_matrix(ctx: Context, hold_lost: bool, delays: bool):
    """Step-response matrix of the measured actuation events: y = S @ diff(w[idx]). With the loss cause, a lost
    update is held over (no event); without it, it is taken as applied (at t_k + the median measured delay when
    the model holds the delays, else at t_k). With a delay cause, applied updates switch at t_act; without
    one, at t_k. Outputs and events at the recorded instants (``ctx.jitter``)."""
    ok = np.isfinite(ctx.t_act)
    tau = ctx.t_act - ctx.t
    med = float(np.median(tau[ok])) if ok.any() else 0.0
    te = np.where(ok, ctx.t_act, ctx.t + med) if delays else ctx.t.copy()
    keep = ok if hold_lost else np.ones(ctx.n, bool)
    # on the recorded instants: y(k) was read at t_k + jitter_k and u(j) applied at t_act_j + jitter_j (a node
    # process sampling late moves both its reading and the delay's origin)
    jit = ctx.jitter if ctx.jitter is not None else np.zeros(ctx.n)
    te = te + jit
    k_idx = np.flatnonzero(keep)
    order = np.argsort(te[k_idx], kind="stable")
    idx = k_idx[order]
    S = ctx.plant.step((ctx.t + jit)[:, None] - te[idx][None, :])
    return S, idx


def design(ctx: Context, model: Model, sim: np.ndarray):
    """(base, columns, names of the effect columns): y = base + columns @ coef, the initial state last."""
    base = sim
    cols, names = [], []
    if "gain_mismatch" in model:
        cols.append(sim)
        names.append(("gain_mismatch", "gain_ratio"))
        base = np.zeros(ctx.n)
    if "load_disturbance" in model:
        cols.append(ctx.plant.step(ctx.t_read - model.get("load_disturbance", "time_s")))
        names.append(("load_disturbance", "magnitude"))
    if "sensor_bias" in model:
        cols.append(np.ones(ctx.n))
        names.append(("sensor_bias", "bias"))
    return base, cols + ctx.free, names


@dataclass
class Evaluation:
    """A model evaluated on (the masked samples of) a record."""

    model: Model
    lf: LinearFit
    names: list  # (cause, key) of the first len(names) linear coefficients
    loglik: float
    n_params: int
    mask: np.ndarray | None
    re: tuple | None = None  # fractional delay: (loglik, sigma, sigma_v, profile)
    loss: dict | None = None  # blind packet loss: n_lost, n_opp

    @property
    def yhat(self) -> np.ndarray:
        return self.lf.yhat

    @property
    def causes(self) -> tuple[str, ...]:
        return self.model.causes

    def coef(self, cause: str, key: str) -> float:
        return float(self.lf.coef[self.names.index((cause, key))])


def n_params(ctx: Context, model: Model) -> int:
    return sum(0 if (ctx.measured_timing and c in TIMING_CAUSES) else N_PARAMS[c] for c in model.causes)


def effective_du(ctx: Context, model: Model, w: np.ndarray, lf: LinearFit, names) -> np.ndarray:
    g = float(lf.coef[names.index(("gain_mismatch", "gain_ratio"))]) if "gain_mismatch" in model else 1.0
    return g * np.diff(np.concatenate([[0.0], w]))


def evaluate(ctx: Context, model: Model, mask=None, re: bool = True) -> Evaluation:
    """Simulate the model, fit its linear parameters on the masked samples, and its log likelihood there."""
    w = plant_input(ctx, model)
    sim = Timing(ctx, model).simulate(w)
    base, cols, names = design(ctx, model, sim)
    lf = fit_linear(ctx.y, base, cols, mask)
    m = sample_count(ctx, mask)
    ll = gaussian_loglik(lf.rss, m)
    rel = None
    if re and "fractional_delay" in model and not ctx.measured_timing:
        e = ctx.y - lf.yhat
        J = delay_jacobian(ctx, model.delay_s, effective_du(ctx, model, w, lf, names))
        X = np.column_stack(cols) if cols else np.zeros((ctx.n, 0))
        if mask is not None:
            e, J, X = e[mask], J[mask], X[mask]
        # a delay in [0, h) with the mean tau_bar cannot vary more than sigma_bound: a larger sigma would be the
        # variance components absorbing some other misfit after the input's changes. The linear coefficients are
        # fitted again with the covariance (generalised least squares) at each sigma
        rel = random_effects_loglik(e, J, X, sigma_max=sigma_bound(model.delay_s, ctx.plant.h))
        ll = rel[0]
    loss = None
    if "packet_loss" in model and not ctx.measured_timing:
        n_lost, n_opp = model.get("packet_loss", "n_lost", 0), model.get("packet_loss", "n_opp", 0)
        rate = model.get("packet_loss", "prior_rate", 0.0)
        if n_lost and 0 < rate < 1:
            ll += n_lost * math.log(rate) + (n_opp - n_lost) * math.log(1 - rate)
        loss = {"n_lost": n_lost, "n_opp": n_opp}
    return Evaluation(model, lf, names, ll, n_params(ctx, model), mask, rel, loss)
