"""The explanations ``canloop diagnose`` tests: model extensions with parameters fitted to the data, alone or
several at once.

An extended model (:class:`Model`) holds any set of the causes, composed along the signal path of
:mod:`canloop.plant.effects`::

    u(k) --[packet loss: hold the last u]--> saturation --> deadzone --> x gain --> (+ load step)
         --> plant, u applied at t_k + delay (eqs. 12-19; or at the measured t_act) --> (+ sensor bias) --> y

Its nonlinear parameters (the delay, the limit, the width, the load's time, the lost updates) are held in the
model; its linear ones (the gain ratio, the load's magnitude, the bias, and the initial state x(t_0), which every
model fits) are fitted by least squares at every evaluation (:func:`evaluate`). One cause's parameter is searched
with the others held (:func:`search`); a model of several causes is fitted by cycling over them
(:func:`fit_model`, coordinate descent started from each cause's own fit). Likelihoods are Gaussian in the
output error with the noise variance profiled out (the variance-components likelihood when the model holds a
fractional delay, plus the Bernoulli prior of the decoded losses), so that models of any set of causes compare by
BIC. Every estimate carries a 95 % interval (:func:`intervals`): the profile likelihood (a drop of
chi2_1(0.95) / 2 = 1.92 in log likelihood) for a nonlinear parameter, Student's t for a linear one, Wilson's
interval for a rate, the t and chi-square intervals of a sample for delays read from t_act. A profile is taken
with the other causes' parameters held at their estimates (conditional, not re-maximised); every interval is
widened to the joint linearised one, with several causes, and to its Newey-West version for a residual that is
not white (:func:`joint_standard_errors`; not the varying delay's mean, whose model holds that structure).

Quantization is not a model extension: it is established by the data's structure (:func:`quantization_finding`).

Fractional delay without t_act: what is identifiable
----------------------------------------------------
With tau_k varying inside a period, the input switches from u(k-1) to u(k) at t_k + tau_k (eqs. 12-17). The
output at t_i is y_i = sum_j (u_j - u_{j-1}) S(t_i - t_j - tau_j) + v_i (S the step response). Linearised around
the mean delay tau_bar:

    y_i = ybar_i(tau_bar) + sum_{j < i} J_ij (tau_j - tau_bar) + v_i,   J_ij = -(u_j - u_{j-1}) g(t_i - t_j - tau_bar)

(g = S' the impulse response). Two things follow. (1) The mean delay moves the deterministic part ybar: it is
identified like a constant dead time, from the timing of the response to every input change. (2) The sample-to-
sample variation enters only through the random term, whose covariance sigma^2 J J^T grows with the input's
changes (u_j - u_{j-1})^2: after large input changes the residual is larger than the noise, after small ones it
is not. With tau_j independent, the residual is N(0, sigma_v^2 I + sigma^2 J J^T), a variance-components model
whose likelihood we maximise over (sigma_v, sigma) after fitting tau_bar; sigma = 0 is the constant-delay model,
so the comparison is nested. Individual tau_k are not identifiable unless |u_k - u_{k-1}| is large against the
noise (one equation per unknown), which is why model 2's extra coefficient (eq. 19, b_23) per window or a per-
sample Gamma_2/Gamma_3 mixture is ill-posed in the quiet parts of a record; the mean and the standard deviation
of the delay are. In closed loop, row i of J uses u up to t_{i-1} only, so the batch Gaussian likelihood equals
the product of the one-step conditionals (the regressors are predetermined), and the model stays valid with the
controller in the loop. What the data cannot tell is the *shape* of the delay distribution beyond its first two
moments; the standard deviation is the one of tau_k restricted to the samples where the input changed.

Packet loss without t_act: a lost update k keeps the last applied input on [t_k, t_{k+1}), an input pulse of one
period; decoded by a beam search over the lost/applied sequences (:func:`_decode_beam`, the objective the residual
sum of squares / 2 sigma^2 plus the Bernoulli prior's log((1-p)/p) per loss), alternated with re-estimating p,
sigma and the other causes' linear parameters, the best pass's decisions then taken again by blocks of neighbours
on the whole residual (:func:`_reconsider`). A loss is only visible where the input's change is large against the
noise; the rate is counted over those samples.
"""


from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from .ident import LinearFit, NominalPlant, Projector, fit_linear, profile_interval, scalar_search

CAUSES = (
    "fractional_delay",
    "constant_delay",
    "actuator_saturation",
    "deadzone",
    "quantization",
    "gain_mismatch",
    "packet_loss",
    "load_disturbance",
    "sensor_bias",
)
DELAY_CAUSES = ("fractional_delay", "constant_delay")
TIMING_CAUSES = ("fractional_delay", "constant_delay", "packet_loss")
# the order along the signal path (descriptions, and the order the coordinate descent cycles in)
SIGNAL_PATH = ("packet_loss", "actuator_saturation", "deadzone", "gain_mismatch", "load_disturbance",
               "fractional_delay", "constant_delay", "sensor_bias", "quantization")
# a constant delay is a fractional delay without variation (nested): one record has one of them. Without t_act a
# varying delay and lost updates both make the input switch late; which of the two the record holds is decided by
# the distribution of its per-sample delays (mixing_comparison), not by holding both
EXCLUSIVE = (frozenset(DELAY_CAUSES),)
EXCLUSIVE_BLIND = (frozenset(DELAY_CAUSES), frozenset({"fractional_delay", "packet_loss"}))
N_PARAMS = {"fractional_delay": 2, "constant_delay": 1, "actuator_saturation": 1, "deadzone": 1,
            "quantization": 1, "gain_mismatch": 1, "packet_loss": 1, "load_disturbance": 2, "sensor_bias": 1}
LEVEL = 0.95
CHI2_1 = float(stats.chi2.ppf(LEVEL, 1))  # 3.84: the profile-likelihood drop (in -2 log L) of a 95 % interval
Z = float(stats.norm.ppf(0.5 + LEVEL / 2))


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


def _m(ctx: Context, mask) -> int:
    return ctx.n if mask is None else int(np.sum(mask))


# -- the extended model --------------------------------------------------------------------------------------------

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

    @property
    def delay_s(self) -> float:
        for c in DELAY_CAUSES:
            if c in self.params:
                return float(self.params[c].get("delay_s", 0.0))
        return 0.0


def hold(w: np.ndarray, lost: np.ndarray) -> np.ndarray:
    """The actuator's input when the updates in ``lost`` never arrive: the last applied value is held (0 before
    the first). ``w`` is one input (n) or one per column (n x G)."""
    if not np.any(lost):
        return w
    src = np.maximum.accumulate(np.where(lost, -1, np.arange(lost.size)))
    out = w[np.maximum(src, 0)]
    out[src < 0] = 0.0
    return out


def saturate(u: np.ndarray, limit: float) -> np.ndarray:
    return np.clip(u, -limit, limit)


def deadzone(u: np.ndarray, width: float) -> np.ndarray:
    return np.sign(u) * np.maximum(np.abs(u) - width, 0.0)


def _maps(model: Model, w: np.ndarray, skip: str | None = None, limit=None, width=None) -> np.ndarray:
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
    w = _maps(model, ctx.u)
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


def _effective_du(ctx: Context, model: Model, w: np.ndarray, lf: LinearFit, names) -> np.ndarray:
    g = float(lf.coef[names.index(("gain_mismatch", "gain_ratio"))]) if "gain_mismatch" in model else 1.0
    return g * np.diff(np.concatenate([[0.0], w]))


def evaluate(ctx: Context, model: Model, mask=None, re: bool = True) -> Evaluation:
    """Simulate the model, fit its linear parameters on the masked samples, and its log likelihood there."""
    w = plant_input(ctx, model)
    sim = Timing(ctx, model).simulate(w)
    base, cols, names = design(ctx, model, sim)
    lf = fit_linear(ctx.y, base, cols, mask)
    m = _m(ctx, mask)
    ll = gaussian_loglik(lf.rss, m)
    rel = None
    if re and "fractional_delay" in model and not ctx.measured_timing:
        e = ctx.y - lf.yhat
        J = _delay_jacobian(ctx, model.delay_s, _effective_du(ctx, model, w, lf, names))
        if mask is not None:
            e, J = e[mask], J[mask]
        # a delay in [0, h) with the mean tau_bar cannot vary more than sigma_bound: a larger sigma would be the
        # variance components absorbing some other misfit after the input's changes
        rel = random_effects_loglik(e, J, sigma_max=sigma_bound(model.delay_s, ctx.plant.h))
        ll = rel[0]
    loss = None
    if "packet_loss" in model and not ctx.measured_timing:
        n_lost, n_opp = model.get("packet_loss", "n_lost", 0), model.get("packet_loss", "n_opp", 0)
        rate = model.get("packet_loss", "prior_rate", 0.0)
        if n_lost and 0 < rate < 1:
            ll += n_lost * math.log(rate) + (n_opp - n_lost) * math.log(1 - rate)
        loss = {"n_lost": n_lost, "n_opp": n_opp}
    return Evaluation(model, lf, names, ll, n_params(ctx, model), mask, rel, loss)


# -- searching one cause's parameter with the others held ----------------------------------------------------------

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


def _profile(fun, best: float, fmin: float, threshold: float, lower: float, upper: float, step: float,
             bisections: int = 12) -> tuple[float, float]:
    return profile_interval(fun, best, fmin, threshold, lower, upper, step, bisections=bisections)


def delay_upper(ctx: Context) -> float:
    h = ctx.plant.h
    return float(min(max(6 * h, 2.0), ctx.n * h / 4))


def _search_delay(ctx: Context, model: Model, cause: str, mask, upper: float) -> tuple[Model, dict]:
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
    u = ctx.u if cause == "actuator_saturation" else _maps(model, ctx.u, skip="deadzone")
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


def _search_map(ctx: Context, model: Model, cause: str, mask) -> tuple[Model, dict]:
    key = "limit" if cause == "actuator_saturation" else "width"
    _, grid = _input_map_grid(ctx, model, cause)
    timing = Timing(ctx, model)
    rss = _Rss(ctx, model, mask)

    lost = model.get("packet_loss", "lost") if "packet_loss" in model and not ctx.measured_timing else None

    def inputs(ps) -> np.ndarray:
        ps = np.asarray(ps, float)[None, :]
        W = _maps(model, ctx.u[:, None], **{key: ps})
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


def _search_load(ctx: Context, model: Model, mask) -> tuple[Model, dict]:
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
    probe, info = _search_delay(ctx, model.with_("fractional_delay"), "fractional_delay", mask, upper)
    if heldout:
        return probe, info
    D0 = probe.delay_s if start is None else start
    cache: dict[float, Evaluation] = {}

    def negll(D: float) -> float:
        D = float(D)
        if D not in cache:
            cache[D] = evaluate(ctx, model.with_("fractional_delay", delay_s=D), mask)
        return -cache[D].loglik

    grid = np.unique(np.clip(np.concatenate([D0 + np.linspace(-0.2, 0.2, 7) * h, [probe.delay_s]]), 0.0, upper))
    D, nll, _ = scalar_search(negll, grid, refine=6)
    return model.with_("fractional_delay", delay_s=float(D)), {"negll": negll, "best": D, "nll": nll,
                                                                "eval": cache[D]}


def _loss_setup(ctx: Context, model: Model, mask, lookahead: int):
    rest = model.without("packet_loss")
    ev0 = evaluate(ctx, rest, mask, re=False)
    w = plant_input(ctx, rest)
    du_scale = ev0.coef("gain_mismatch", "gain_ratio") if "gain_mismatch" in rest else 1.0
    pulse = np.zeros(ctx.n)
    pulse[0] = 1.0
    p_imp = du_scale * Timing(ctx, rest).simulate(pulse)
    return ev0, w, p_imp, float(np.sum(p_imp[1:lookahead + 1] ** 2))


def _residual_given_losses(ctx: Context, model: Model, w: np.ndarray, ev: Evaluation, lookahead: int):
    """The decoder's starting residual and pulse response with the linear parameters (initial state, gain, bias,
    load magnitude) of ``ev``, a fit that holds the decoded losses: y minus the model's output without losses,
    and the gain's input pulse. The fit without any loss (:func:`_loss_setup`) takes its initial state and gain
    from a misfit that lost updates make large (in closed loop the controller's input departs far from what the
    plant got), and decoded against that residual the losses stay hidden."""
    rest = model.without("packet_loss")
    timing = Timing(ctx, rest)
    base, cols, _ = design(ctx, rest, timing.simulate(w))
    r0 = ctx.y - (base + np.column_stack(cols) @ ev.lf.coef)
    pulse = np.zeros(ctx.n)
    pulse[0] = 1.0
    p_imp = (ev.coef("gain_mismatch", "gain_ratio") if "gain_mismatch" in rest else 1.0) * timing.simulate(pulse)
    return r0, p_imp, float(np.sum(p_imp[1:lookahead + 1] ** 2))


def equation_error_variance(ctx: Context, ev: Evaluation, mask=None) -> float:
    """An upper bound on the measurement noise's variance that a model's misfit does not inflate by its
    accumulation: the mean square of the ARX one-step prediction error around the model (eqs. 20-21, measured
    past outputs), divided by the noise's gain through it, 1 + sum a_i^2 (white noise v(k) enters that error as
    v(k) - sum a_i v(k - i)). The output error's mean square (the model simulated from the record's start) holds
    every earlier misfit the plant still rings with; the one-step error holds each misfit once."""
    from .ident import one_step_prediction

    a = np.asarray(ctx.plant.a, float)
    e1 = (ctx.y - one_step_prediction(a, ctx.y, ev.yhat))[ctx.plant.order:]
    if mask is not None:
        e1 = e1[mask[ctx.plant.order:]]
    return float(np.mean(e1 ** 2)) / (1.0 + float(np.sum(a ** 2))) if e1.size else math.inf


BEAM = 32


def _decode_pass(ctx: Context, w, p_imp, energy, r0, sigma2, rate, use, reconsider: bool = True):
    """One pass of the decoder: the beam search (:func:`_decode_beam`), then, with ``reconsider``, the block
    decoder (:func:`_reconsider`). An update is a candidate where its change stands out of the noise: the change
    squared times the pulse response's energy over the look-ahead (``energy``) above 9 sigma^2. Returns (lost,
    the visible updates: opportunities)."""
    lost, r = _decode_beam(ctx, w, p_imp, energy, r0, sigma2, rate, use)
    if reconsider:
        return _reconsider(w, p_imp, energy, r, lost, sigma2, 2 * sigma2 * math.log((1 - rate) / rate), use)
    wk = hold(w, lost)
    dw = np.concatenate([[0.0], wk[:-1]]) - w
    opportunities = (dw != 0.0) & (dw * dw * energy > 9 * sigma2)
    opportunities[0] = opportunities[-1] = False
    return lost, opportunities


def _decode_beam(ctx: Context, w, p_imp, energy, r0, sigma2, rate, use, beam: int = BEAM):
    """The lost/applied decisions by a beam search over the record (the M-algorithm of sequence detection on
    channels with memory): the ``beam`` best decision sequences so far are kept, each with its own residual; at
    update k every sequence in which the change k shows (as in :func:`_decode_pass`) branches into "applied" and
    "lost", and sample k + 1, the first the decision moves, is added to each one's objective (residual sum of
    squares / 2 sigma^2 + log((1 - p) / p) per loss) before the best ``beam`` are kept. A loss moves the output
    most three to five samples later, and a run of losses shows only together: the greedy pass must decide each
    update alone from a look-ahead that takes the later updates as applied. With ``beam`` = 2^5, every
    assignment of the last five decisions is kept until the samples that show them are in (the five of the
    block decoder, :func:`_reconsider`). Returns (lost, the residual given them)."""
    n = ctx.n
    prior = math.log((1 - rate) / rate)
    scale = 1.0 / (2 * sigma2)
    R = np.empty((2 * beam, n))  # each sequence's residual
    R[0] = r0
    held = np.empty(2 * beam)  # the input each sequence holds after its last applied update
    held[0] = w[0]
    cost = np.zeros(2 * beam)
    m = 1
    trail = {}  # update k -> (each sequence's parent among the ones before, whether it declared k lost)
    for k in range(1, n - 1):
        delta = held[:m] - w[k]
        b = np.flatnonzero((delta != 0.0) & (delta * delta * energy > 9 * sigma2))
        nb = b.size
        if nb:
            R[m:m + nb] = R[b]
            R[m:m + nb, k + 1:] -= delta[b, None] * p_imp[None, 1:n - k]
            held[m:m + nb] = held[b]
            cost[m:m + nb] = cost[b] + prior
        held[:m] = w[k]
        if nb:
            parent = np.concatenate([np.arange(m), b])
            is_lost = np.arange(m + nb) >= m
            m += nb
        if use[k + 1]:
            cost[:m] += scale * R[:m, k + 1] ** 2
        if nb and m > beam:
            keep = np.argpartition(cost[:m], beam - 1)[:beam]
            R[:beam], held[:beam], cost[:beam] = R[keep], held[keep], cost[keep]
            parent, is_lost, m = parent[keep], is_lost[keep], beam
        if nb:
            trail[k] = (parent, is_lost)
    j = int(np.argmin(cost[:m]))
    r = R[j].copy()
    lost = np.zeros(n, bool)
    for k in sorted(trail, reverse=True):
        parent, is_lost = trail[k]
        lost[k] = is_lost[j]
        j = int(parent[j])
    return lost, r


def _reconsider(w, p_imp, energy, r, lost, sigma2, cost, use, sweeps: int = 4, block_size: int = 5):
    """Iterated conditional modes after the greedy pass, by blocks: the lost/applied decisions of each run of
    ``block_size`` consecutive candidate updates (visible, or decided lost) are taken again together, every
    assignment of them tried with all the other decisions held, on the whole residual rather than a look-ahead
    window, until a sweep changes none. The greedy pass decides update k before it has seen what the later ones
    explain: in closed loop, where the input changes at every sample, losses at k + 1 and k + 2 show partly as
    losses at k and k + 3, and no change of one decision alone undoes that. An assignment is kept only when it
    lowers the objective (residual sum of squares / 2 sigma^2 + the Bernoulli prior's log((1 - p) / p) per
    loss), so the pass's result can only improve. Returns (lost, the visible updates: opportunities)."""
    n = w.size
    lost, r = lost.copy(), r.copy()
    # the output's change for an input change dw held over sample i is dw p_imp[t - i]; cut where the pulse's
    # response has died away (1e-8 of its energy), or at the record's end (an integrating plant's never does)
    tail = np.cumsum(p_imp[::-1] ** 2)[::-1]
    span = min(int(np.searchsorted(-tail, -1e-8 * tail[0])) + 1, n) if tail[0] > 0 else n
    toeplitz: dict[int, np.ndarray] = {}

    def response(rows: int, cols: int) -> np.ndarray:
        """The output's change at sample b0 + t for an input change at b0 + i: [t, i] = p_imp[t - i]."""
        if cols not in toeplitz:
            lags = np.arange(cols + span)[:, None] - np.arange(cols)[None, :]
            toeplitz[cols] = np.where((lags >= 0) & (lags < span), p_imp[np.clip(lags, 0, span - 1)], 0.0)
        return toeplitz[cols][:rows]
    wk = hold(w, lost)
    bits = (np.arange(1 << block_size)[:, None] >> np.arange(block_size)[None, :]) & 1  # assignment x position

    def visible(k) -> bool:
        dw = w[k] - wk[k - 1]
        return dw != 0.0 and dw * dw * energy > 9 * sigma2

    def best_assignment(block):
        """The best lost/applied assignment of the block's decisions, and its change of the objective."""
        b0 = block[0]
        stop = block[-1] + 1
        while stop < n and lost[stop]:
            stop += 1
        codes = bits[:1 << len(block), :len(block)].astype(bool)  # True: lost
        before = np.flatnonzero(~lost[:b0])
        # applied[i, a]: update b0 + i applied under assignment a; the input then holds the last one applied
        applied = np.repeat(~lost[b0:stop, None], codes.shape[0], axis=1)
        applied[np.asarray(block) - b0, :] = ~codes.T
        idx = np.where(applied, np.arange(b0, stop)[:, None], before[-1] if before.size else -1)
        src = np.maximum.accumulate(idx, axis=0)
        held = np.where(src >= 0, w[np.maximum(src, 0)], 0.0)
        dW = held - wk[b0:stop, None]
        i1 = min(n, stop + span)
        dY = response(i1 - b0, stop - b0) @ dW
        seg, um = r[b0:i1, None], use[b0:i1, None]
        drop = np.sum(np.where(um, 2 * seg * dY - dY * dY, 0.0), axis=0)
        extra = codes.sum(axis=1) - lost[block].sum()
        change = (-drop + cost * extra) / (2 * sigma2)
        a = int(np.argmin(change))
        return change[a], codes[a], dY[:, a], held[:, a], (b0, stop, i1)

    for _ in range(sweeps):
        changed = False
        seen = [k for k in range(1, n - 1) if lost[k] or visible(k)]
        for start in range(len(seen)):
            block = seen[start:start + block_size]
            change, code, dy, held, (b0, stop, i1) = best_assignment(block)
            if change < -1e-9:
                lost[block] = code
                wk[b0:stop] = held
                r[b0:i1] -= dy
                changed = True
        if not changed:
            break
    opportunities = np.zeros(n, bool)
    for k in range(1, n - 1):
        opportunities[k] = visible(k)
    return lost, opportunities


def _search_loss(ctx: Context, model: Model, mask, lookahead: int = 6, passes: int = 8, tol: float = 0.05) -> Model:
    """The lost/applied decisions (:func:`_decode_beam`) given the other causes, alternated with re-estimating
    the rate, the noise variance and the other causes' linear parameters (the residual the next pass decodes is
    the one given the losses decoded so far: :func:`_residual_given_losses`) while a pass raises the likelihood
    by ``tol`` (the coordinate descent's of :func:`fit_model`; ``passes`` at most), then the best pass once more
    with the block decoder (:func:`_reconsider`). The first pass's noise variance is the smaller of the output
    error's and the equation error's bound (:func:`equation_error_variance`): the output error's is the misfit of
    every loss not yet decoded, and with it as the noise no loss stands out of it."""
    n = ctx.n
    ev0, w, p_imp, energy = _loss_setup(ctx, model, mask, lookahead)
    r0 = ctx.y - ev0.yhat
    sigma2 = max(min(ev0.lf.rss / _m(ctx, mask), equation_error_variance(ctx, ev0, mask)), 1e-12)
    rate = 0.2
    use = np.ones(n, bool) if mask is None else mask

    def decoded(state, reconsider):
        r0, p_imp, energy, sigma2, rate = state
        lost, opportunities = _decode_pass(ctx, w, p_imp, energy, r0, sigma2, rate, use, reconsider=reconsider)
        n_opp = int(opportunities[use].sum())
        n_lost = int((lost & opportunities)[use].sum())
        trial = model.with_("packet_loss", lost=lost, rate=float(n_lost / max(n_opp, 1)), n_lost=n_lost,
                            n_opp=n_opp, prior_rate=rate, sigma2=sigma2)
        return trial, evaluate(ctx, trial, mask, re=False), n_lost, n_opp

    state = (r0, p_imp, energy, sigma2, rate)
    best_state, best_ll = state, -math.inf
    for _ in range(passes):
        trial, ev, n_lost, n_opp = decoded(state, False)
        if ev.loglik < best_ll + tol:
            break
        best_state, best_ll = state, ev.loglik
        rate = min(max(n_lost / max(n_opp, 1), 0.5 / max(n_opp, 1)), 0.6)
        state = (*_residual_given_losses(ctx, model, w, ev, lookahead), max(ev.lf.rss / _m(ctx, mask), 1e-12), rate)
    trial, ev, _, _ = decoded(best_state, True)
    return trial.with_("packet_loss", sigma2=max(ev.lf.rss / _m(ctx, mask), 1e-12))


def decode_with(ctx: Context, model: Model, lookahead: int = 6) -> Model:
    """The lost updates of the whole record decoded with the model's rate and noise variance held (fitted
    elsewhere): for held-out prediction, where which updates were lost is a latent fact of the record to be read
    from its data (as a measured t_act gives it), and the rate a parameter that has to generalise. Decoded twice,
    the second time against the residual given the first pass's losses (:func:`_residual_given_losses`)."""
    ev0, w, p_imp, energy = _loss_setup(ctx, model, None, lookahead)
    n_opp = max(int(model.get("packet_loss", "n_opp", 0)), 1)
    rate = min(max(float(model.get("packet_loss", "rate", 0.0)), 0.5 / n_opp), 0.6)
    sigma2 = float(model.get("packet_loss", "sigma2", max(ev0.lf.rss / ctx.n, 1e-12)))
    r0 = ctx.y - ev0.yhat
    prior = math.log((1 - rate) / rate)
    best, best_cost = None, math.inf
    for _ in range(2):
        lost, _ = _decode_pass(ctx, w, p_imp, energy, r0, sigma2, rate, np.ones(ctx.n, bool))
        ev = evaluate(ctx, model.with_("packet_loss", lost=lost), None, re=False)
        cost = ev.lf.rss / (2 * sigma2) + prior * int(lost.sum())  # the decoder's objective
        if cost < best_cost:
            best, best_cost = lost, cost
        r0, p_imp, energy = _residual_given_losses(ctx, model, w, ev, lookahead)
    return model.with_("packet_loss", lost=best)


def search(ctx: Context, model: Model, cause: str, mask=None, heldout: bool = False) -> Model:
    """The model with ``cause``'s parameters fitted, the other causes' held. ``heldout``: only the deterministic
    part is needed (the fractional delay's mean by output error, not by the variance-components likelihood)."""
    if cause in ("gain_mismatch", "sensor_bias"):
        return model.with_(cause)  # linear: fitted at every evaluation
    if ctx.measured_timing and cause in TIMING_CAUSES:
        return model.with_(cause)  # measured: nothing to fit
    if cause == "constant_delay":
        return _search_delay(ctx, model, cause, mask, delay_upper(ctx))[0]
    if cause == "fractional_delay":
        return _search_fractional(ctx, model, mask, heldout)[0]
    if cause in ("actuator_saturation", "deadzone"):
        return _search_map(ctx, model, cause, mask)[0]
    if cause == "load_disturbance":
        return _search_load(ctx, model, mask)[0]
    if cause == "packet_loss":
        return _search_loss(ctx, model, mask)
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


# -- estimates and their intervals ---------------------------------------------------------------------------------

def wilson(k: int, n: int) -> tuple[float, float]:
    """Wilson's score interval of a binomial proportion k / n at LEVEL."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + Z * Z / n
    mid = (p + Z * Z / (2 * n)) / den
    half = Z * math.sqrt(p * (1 - p) / n + Z * Z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def _measured_delays(ctx: Context) -> np.ndarray:
    ok = np.isfinite(ctx.t_act)
    return (ctx.t_act - ctx.t)[ok]


def estimates(ctx: Context, ev: Evaluation) -> dict[str, dict[str, float]]:
    """cause -> {parameter: estimate} of an evaluated model."""
    out = {}
    model = ev.model
    for c in model.causes:
        if c == "gain_mismatch":
            out[c] = {"gain_ratio": ev.coef(c, "gain_ratio")}
        elif c == "sensor_bias":
            out[c] = {"bias": ev.coef(c, "bias")}
        elif c == "load_disturbance":
            out[c] = {"time_s": float(model.get(c, "time_s")), "magnitude": ev.coef(c, "magnitude")}
        elif c == "actuator_saturation":
            out[c] = {"limit": float(model.get(c, "limit"))}
        elif c == "deadzone":
            out[c] = {"width": float(model.get(c, "width"))}
        elif ctx.measured_timing and c in TIMING_CAUSES:
            tau = _measured_delays(ctx)
            if c == "packet_loss":
                out[c] = {"rate": float(1.0 - np.mean(np.isfinite(ctx.t_act)))}
            elif c == "constant_delay":
                out[c] = {"delay_s": float(np.mean(tau))}
            else:
                out[c] = {"mean_s": float(np.mean(tau)), "std_s": float(np.std(tau, ddof=1))}
        elif c == "constant_delay":
            out[c] = {"delay_s": float(model.delay_s)}
        elif c == "fractional_delay":
            out[c] = {"mean_s": float(model.delay_s), "std_s": float(ev.re[1] if ev.re is not None else 0.0)}
        elif c == "packet_loss":
            out[c] = {"rate": float(model.get(c, "rate", 0.0))}
    return out


def _linear_interval(ev: Evaluation, cause: str, key: str) -> tuple[float, float]:
    i = ev.names.index((cause, key))
    dof = max(ev.lf.dof, 1)
    s2 = ev.lf.rss / dof
    half = float(stats.t.ppf(0.5 + LEVEL / 2, dof)) * math.sqrt(max(s2 * ev.lf.cov_unscaled[i, i], 0.0))
    c = float(ev.lf.coef[i])
    return c - half, c + half


def intervals(ctx: Context, ev: Evaluation) -> dict[str, dict[str, list[float]]]:
    """cause -> {parameter: [low, high]}, 95 % (see the module docstring)."""
    out: dict[str, dict[str, list[float]]] = {}
    model, mask = ev.model, ev.mask
    m = _m(ctx, mask)
    h = ctx.plant.h
    est = estimates(ctx, ev)

    def oe_profile(rss_fun, best, rmin, lower, upper, step):
        # -2 log L = m log(rss) + const: the drop CHI2_1 is rss <= rmin exp(CHI2_1 / m)
        lo, hi = _profile(lambda p: m * math.log(max(rss_fun(p), 1e-300)), best, m * math.log(max(rmin, 1e-300)),
                          CHI2_1, lower, upper, step)
        return [float(lo), float(hi)]

    for c in model.causes:
        if c in ("gain_mismatch", "sensor_bias"):
            key = "gain_ratio" if c == "gain_mismatch" else "bias"
            out[c] = {key: list(_linear_interval(ev, c, key))}
        elif ctx.measured_timing and c in TIMING_CAUSES:
            tau = _measured_delays(ctx)
            nt = max(tau.size, 2)
            if c == "packet_loss":
                lost = int(np.sum(~np.isfinite(ctx.t_act)))
                out[c] = {"rate": list(wilson(lost, ctx.n))}
            else:
                s = float(np.std(tau, ddof=1)) if tau.size > 1 else 0.0
                half = float(stats.t.ppf(0.5 + LEVEL / 2, nt - 1)) * s / math.sqrt(nt)
                mean = float(np.mean(tau))
                if c == "constant_delay":
                    out[c] = {"delay_s": [mean - half, mean + half]}
                else:
                    lo_q, hi_q = stats.chi2.ppf([0.5 + LEVEL / 2, 0.5 - LEVEL / 2], nt - 1)
                    out[c] = {"mean_s": [mean - half, mean + half],
                              "std_s": [s * math.sqrt((nt - 1) / lo_q), s * math.sqrt((nt - 1) / hi_q)]}
        elif c == "constant_delay":
            _, info = _search_delay(ctx, model, c, mask, delay_upper(ctx))
            D = model.delay_s
            out[c] = {"delay_s": oe_profile(info["rss"], D, info["rss"](D), 0.0, delay_upper(ctx) * 1.5, h / 100)}
        elif c in ("actuator_saturation", "deadzone"):
            key = "limit" if c == "actuator_saturation" else "width"
            _, info = _search_map(ctx, model, c, mask)
            p = float(model.get(c, key))
            grid = info["grid"]
            span = float(grid[-1] - grid[0]) or max(abs(p), 1e-6)
            out[c] = {key: oe_profile(info["rss"], p, info["rss"](p), float(grid[0]), float(grid[-1]) * 1.5,
                                      span / 200)}
        elif c == "load_disturbance":
            _, info = _search_load(ctx, model, mask)
            T = float(model.get(c, "time_s"))
            out[c] = {"time_s": oe_profile(info["rss"], T, info["rss"](T), load_start(ctx), float(ctx.t[-1]), h / 8),
                      "magnitude": list(_linear_interval(ev, c, "magnitude"))}
        elif c == "fractional_delay":
            D = model.delay_s
            cache: dict[float, float] = {}

            def negll(x: float) -> float:
                x = float(x)
                if x not in cache:
                    cache[x] = -evaluate(ctx, model.with_(c, delay_s=x), mask).loglik
                return cache[x]

            lo, hi = _profile(negll, D, negll(D), CHI2_1 / 2, 0.0, h * (1 - 1e-9), h / 40, bisections=6)
            if ev.re is not None:
                # the mean of tau_k is read from the few input changes that show it: with tau_j random, change j
                # tells tau_j to within sigma_v^2 / w_j (w_j = |J_j|^2, the energy of its delay column), so it
                # reads the mean with the variance sigma^2 + sigma_v^2 / w_j. The fit weighs the changes by w_j
                # (a big change counts more), so the mean it finds has the variance
                # sum a_j^2 (sigma^2 + sigma_v^2 / w_j), a_j = w_j / sum w; Student's t on the effective number
                # of changes (sigma is estimated from them). The interval is the wider of this one and the
                # profile likelihood's, which takes the tau_j at the changes as the mean's only evidence
                sigma, sigma_v = ev.re[1], ev.re[2]
                w_in = plant_input(ctx, model)
                J = _delay_jacobian(ctx, D, _effective_du(ctx, model, w_in, ev.lf, ev.names))
                if mask is not None:
                    J = J[mask]
                wj = np.sum(J * J, axis=0)
                wj = wj[wj > 0]
                if wj.size and sigma > 0:
                    a = wj / np.sum(wj)
                    var = float(np.sum(a * a * (sigma * sigma + sigma_v * sigma_v / wj)))
                    n_eff = 1.0 / float(np.sum(a * a))
                    half = float(stats.t.ppf(0.5 + LEVEL / 2, max(n_eff - 1, 1))) * math.sqrt(var)
                    lo, hi = min(lo, max(D - half, 0.0)), max(hi, min(D + half, h))
            std_iv = [0.0, sigma_bound(D, h)]
            if ev.re is not None:
                prof = ev.re[3]
                inside = prof[prof[:, 1] >= ev.re[0] - CHI2_1 / 2, 0]
                if inside.size:
                    std_iv = [float(inside.min()), float(inside.max())]
            std_iv = [min(std_iv[0], est[c]["std_s"]), max(std_iv[1], est[c]["std_s"])]
            out[c] = {"mean_s": [float(lo), float(hi)], "std_s": std_iv}
        elif c == "packet_loss":
            n_lost, n_opp = int(model.get(c, "n_lost", 0)), int(model.get(c, "n_opp", 0))
            out[c] = {"rate": list(wilson(n_lost, n_opp))}
    # several causes: their parameters trade with each other (a gain and a limit, a bias and a load), which a
    # profile with the others held does not see; widen each interval to the joint linearised one. And with any
    # number of causes, to the one whose covariance allows for a residual that is not white (a misfit the model
    # leaves, the timing jitter of a real loop): Newey and West's. Not the varying delay's mean: its interval
    # comes from the variance-components model, which holds the residual's structure after the input's changes
    # that the sandwich would count a second time
    joint = joint_standard_errors(ctx, ev)
    for (c, key), (value, se, se_hac, dof) in joint.items():
        if c != "fractional_delay":
            se = max(se, se_hac)
        elif len(model.causes) == 1:
            continue
        half = float(stats.t.ppf(0.5 + LEVEL / 2, max(dof, 1))) * se
        lo, hi = out[c][key]
        out[c][key] = [min(lo, value - half), max(hi, value + half)]
    return out


# nonlinear parameters in the joint linearisation: (cause, key, finite-difference step as a fraction of h or of
# the value)
_NONLINEAR = (("constant_delay", "delay_s"), ("fractional_delay", "delay_s"), ("actuator_saturation", "limit"),
              ("deadzone", "width"), ("load_disturbance", "time_s"))


def joint_standard_errors(ctx: Context, ev: Evaluation) -> dict[tuple[str, str], tuple[float, float, float, int]]:
    """(cause, key) -> (estimate, standard error, its heteroscedasticity and autocorrelation consistent version,
    degrees of freedom) from the Gauss-Newton covariance s^2 (G^T G)^-1 of all the model's parameters at once
    and from Newey and West's (1987) sandwich around it: G holds the output's derivative with respect to each
    nonlinear parameter (central differences, the linear coefficients held) and the linear columns (effects and
    initial state). Blind-timing latents (lost updates) and measured timings are not parameters here."""
    model, mask = ev.model, ev.mask
    h = ctx.plant.h
    sel = slice(None) if mask is None else mask

    def output(mdl: Model) -> np.ndarray:
        sim = Timing(ctx, mdl).simulate(plant_input(ctx, mdl))
        base, cols, _ = design(ctx, mdl, sim)
        return base + np.column_stack(cols) @ ev.lf.coef

    cols, keys = [], []
    for c, key in _NONLINEAR:
        if c not in model or (ctx.measured_timing and c in TIMING_CAUSES):
            continue
        value = float(model.get(c, key))
        step = h / 50 if key in ("delay_s", "time_s") else max(abs(value) * 0.01, 1e-6)
        lo = max(value - step, 0.0) if key != "time_s" else value - step
        hi = value + step
        cols.append((output(model.with_(c, **{key: hi})) - output(model.with_(c, **{key: lo}))) / (hi - lo))
        keys.append((c, "mean_s" if c == "fractional_delay" else key, value))
    sim = Timing(ctx, model).simulate(plant_input(ctx, model))
    _, lin_cols, names = design(ctx, model, sim)
    for i, (c, key) in enumerate(names):
        keys.append((c, key, float(ev.lf.coef[i])))
    G = np.column_stack(cols + lin_cols)[sel]
    dof = G.shape[0] - G.shape[1]
    s2 = ev.lf.rss / max(dof, 1)
    inv = np.linalg.pinv(G.T @ G)
    cov = s2 * inv
    # Newey-West: the sandwich inv (sum over lags l <= L of w_l sum_t g_t e_t g_(t-l)^T e_(t-l), both ways) inv,
    # Bartlett weights w_l = 1 - l / (L + 1), their rule of thumb L = floor(4 (m / 100)^(2/9)), scaled by
    # m / dof like s^2
    e = (ctx.y - ev.yhat)[sel]
    score = G * e[:, None]
    m = score.shape[0]
    lags = int(math.floor(4 * (m / 100) ** (2 / 9)))
    meat = score.T @ score
    for lag in range(1, min(lags, m - 1) + 1):
        gamma = score[lag:].T @ score[:-lag]
        meat += (1 - lag / (lags + 1)) * (gamma + gamma.T)
    cov_hac = inv @ meat @ inv * (m / max(dof, 1))
    return {(c, key): (value, math.sqrt(max(cov[i, i], 0.0)), math.sqrt(max(cov_hac[i, i], 0.0)), dof)
            for i, (c, key, value) in enumerate(keys)}


def half_widths(iv: dict[str, list[float]]) -> dict[str, float]:
    """The 'uncertainty' of the JSON report: a standard error read off the 95 % interval (half-width / 1.96)."""
    return {k: (hi - lo) / (2 * Z) for k, (lo, hi) in iv.items()}


def describe(ctx: Context, cause: str, est: dict[str, float]) -> str:
    """The extension in words."""
    h = ctx.plant.h
    if ctx.measured_timing and cause in TIMING_CAUSES:
        return {"packet_loss": "lost updates (empty t_act): the actuator holds the last u",
                "constant_delay": "u(k) applied at the measured t_act",
                "fractional_delay": "u(k) applied at the measured t_act"}[cause]
    if cause == "fractional_delay":
        return (f"u(k) applied at t_k + tau_k, tau_k random with mean {est['mean_s']:.4g} s and std "
                f"{est['std_s']:.3g} s (model 2, eqs. 12-19); simulated with the mean")
    if cause == "constant_delay":
        D = est["delay_s"]
        return f"u(k) applied at t_k + {D:.4g} s (eqs. 14-19 with the integer part {int(D // h)})"
    return {
        "actuator_saturation": lambda: f"actuator clips u to +-{est['limit']:.4g}",
        "deadzone": lambda: f"actuator deadzone of half-width {est['width']:.4g}",
        "gain_mismatch": lambda: f"plant gain x {est['gain_ratio']:.4g}",
        "packet_loss": lambda: (f"each control update lost with probability {est['rate']:.3g}, actuator holds the "
                                "last u"),
        "load_disturbance": lambda: f"plant input u + {est['magnitude']:.4g} from t = {est['time_s']:.4g} s",
        "sensor_bias": lambda: f"measured y = plant output + {est['bias']:.4g}",
        "quantization": lambda: f"measured y = {est['step']:.4g} round(plant output / {est['step']:.4g})",
    }[cause]()


def notes(ctx: Context, ev: Evaluation) -> list[str]:
    out = []
    for c in ev.model.causes:
        if ctx.measured_timing and c in TIMING_CAUSES:
            out.append(f"{c}: estimate read from the measured t_act")
        elif c == "packet_loss":
            out.append(f"packet_loss: {ev.loss['n_lost']} losses decoded among {ev.loss['n_opp']} samples where "
                       "the input changed enough to show one")
    return out


# -- held-out prediction -------------------------------------------------------------------------------------------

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


# -- fractional delay: the variance-components likelihood ---------------------------------------------------------

def _delay_jacobian(ctx: Context, tau_bar: float, du: np.ndarray | None = None) -> np.ndarray:
    """J_ij = -(u_j - u_{j-1}) g(t_i - t_j - tau_bar) for t_i - t_j > tau_bar. On the grid t_i - t_j = (i - j) h,
    so J is a lower-triangular Toeplitz matrix times diag(du): g is evaluated on n lags, not n^2. ``du``: the
    plant input's changes (default: the recorded u's)."""
    n, h = ctx.n, ctx.plant.h
    if du is None:
        du = np.diff(np.concatenate([[0.0], ctx.u]))
    lag = np.arange(n) * h - tau_bar
    g = ctx.plant.impulse(lag) * (lag > 0)
    diff = np.subtract.outer(np.arange(n), np.arange(n))
    return -np.where(diff >= 0, g[np.maximum(diff, 0)], 0.0) * du[None, :]


def _spectrum(Jw: np.ndarray, ew: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues s of Jw Jw^T (>= 0) and the squared coordinates (Q^T e)^2 of e in its eigenvectors.

    Only the columns of Jw that are not zero (the samples where the input changed) count: with r of them, the
    thin SVD of the n x r block gives the r eigenvalues that can be non-zero, and the other n - r eigenvalues are
    0 with the rest of e's energy, lumped into one entry (every function of the spectrum used here weighs those
    entries alike). Open-loop staircases change the input at a few samples in ten; closed-loop inputs change at
    every sample, and the n x n eigen-decomposition is used."""
    nz = np.flatnonzero(np.any(Jw != 0.0, axis=0))
    rows = Jw.shape[0]
    if nz.size < 0.6 * rows:
        if nz.size == 0:
            return np.zeros(1), np.array([float(ew @ ew)])
        U, sv, _ = np.linalg.svd(Jw[:, nz], full_matrices=False)
        c = U.T @ ew
        rest = ew - U @ c
        return np.concatenate([sv**2, [0.0]]), np.concatenate([c**2, [float(rest @ rest)]])
    s, Q = np.linalg.eigh(Jw @ Jw.T)
    return np.maximum(s, 0.0), (Q.T @ ew) ** 2


def random_effects_loglik(e: np.ndarray, J: np.ndarray, window: int = 400, sigma_max: float = math.inf):
    """max over (sigma_v, sigma <= sigma_max) of log N(e; 0, sigma_v^2 I + sigma^2 J J^T); returns (loglik, sigma,
    sigma_v, profile, loglik at sigma_max) where profile is an array of (sigma, log likelihood maximised over
    sigma_v) rows. Long records are cut into windows (the coupling across a window edge is one plant settling
    time, ignored).

    With J J^T = Q diag(s) Q^T and lambda = sigma^2 / sigma_v^2, the likelihood is a function of lambda alone once
    sigma_v^2 is profiled out: sigma_v^2 = sum (Q^T e)^2 / (1 + lambda s) / m."""
    n = e.size
    parts = []
    for i0 in range(0, n, window):
        i1 = min(n, i0 + window)
        if i1 - i0 < 10:
            continue
        parts.append(_spectrum(J[i0:i1, :], e[i0:i1]))
    s_all = np.concatenate([p[0] for p in parts])
    e2 = np.concatenate([p[1] for p in parts])
    m = sum(min(n, i0 + window) - i0 for i0 in range(0, n, window) if min(n, i0 + window) - i0 >= 10)
    s_mean = float(np.sum(s_all)) / m

    def ll_lambdas(lams: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = 1.0 + lams[:, None] * s_all[None, :]
        sv2 = np.sum(e2 / d, axis=1) / m
        return -0.5 * (m * np.log(2 * math.pi * sv2) + np.sum(np.log(d), axis=1) + m), sv2

    def ll_lambda(lam: float) -> tuple[float, float]:
        ll, sv2 = ll_lambdas(np.array([lam]))
        return float(ll[0]), float(sv2[0])

    # the profile over sigma: on a fine lambda grid, sigma(lambda) = sqrt(lambda sv2(lambda)) with its log
    # likelihood; the maximum among the sigmas a delay can have (<= sigma_max), refined between grid neighbours
    fine = np.concatenate([[0.0], np.logspace(-4, 6, 300)]) / max(s_mean, 1e-300)
    ll_f, sv2_f = ll_lambdas(fine)
    sig_f = np.sqrt(fine * sv2_f)
    allowed = sig_f <= sigma_max
    allowed[0] = True
    i = int(np.argmax(np.where(allowed, ll_f, -np.inf)))
    best_lam = fine[i]
    if 0 < i < len(fine) - 1 and allowed[i + 1]:
        lo, hi = math.log(fine[i - 1]) if fine[i - 1] > 0 else math.log(fine[i]) - 2, math.log(fine[i + 1])
        lam, _, _ = scalar_search(lambda x: -ll_lambda(math.exp(x))[0], np.linspace(lo, hi, 5))
        best_lam = math.exp(lam)
    ll, sv2 = ll_lambda(best_lam)
    profile = np.column_stack([sig_f, ll_f])[allowed]
    # the log likelihood at sigma = sigma_max exactly (sigma grows with lambda): between the last allowed grid
    # point and the first one beyond, by bisection in log lambda
    ll_bound = -math.inf
    beyond = np.flatnonzero(~allowed)
    if math.isfinite(sigma_max) and beyond.size:
        j = int(beyond[0])
        lo, hi = math.log(fine[j - 1]) if fine[j - 1] > 0 else math.log(fine[j]) - 20, math.log(fine[j])
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            sv2_mid = ll_lambda(math.exp(mid))[1]
            lo, hi = (mid, hi) if math.sqrt(math.exp(mid) * sv2_mid) <= sigma_max else (lo, mid)
        ll_bound = ll_lambda(math.exp(lo))[0]
    return ll, math.sqrt(best_lam * sv2), math.sqrt(sv2), profile, ll_bound


def at_sigma_bound(ev: Evaluation) -> bool:
    """True when a fitted fractional delay's standard deviation cannot be told from the largest one a delay in
    [0, h] with its mean can have (:func:`sigma_bound`, reached only by the two-point distribution on 0 and h):
    the bound lies inside the 95 % profile interval (log likelihood there within chi2_1(0.95) / 2 of the
    maximum). Such a fit does not show a delay varying inside the period: the updates applied at once or a full
    period late are lost updates, or the variance components took up misfit another cause leaves after the
    input's changes."""
    if ev.re is None or len(ev.re) < 5:
        return False
    return bool(ev.re[4] >= ev.re[0] - CHI2_1 / 2)


def sigma_bound(mean_s: float, h: float) -> float:
    """The largest standard deviation a delay in [0, h] with this mean can have (Bhatia and Davis, 2000:
    var <= (mean - 0) (h - mean), reached by the two-point distribution on 0 and h)."""
    m = min(max(mean_s, 0.0), h)
    return math.sqrt(m * (h - m))


def delay_evidence(ctx: Context, base: Evaluation | None = None, lookahead: int = 6, n_grid: int = 9):
    """Per-sample likelihoods L_k(tau) of the delay of update k on a grid of [0, h] (tau = h: the update was
    lost or came a full period late), decoded in time order from the residual of ``base`` (a model of the other
    causes; default the nominal one), at the samples where the input change is visible above the noise.
    Returns (grid, log L matrix)."""
    h, n = ctx.plant.h, ctx.n
    if base is None:
        base = evaluate(ctx, Model(), re=False)
    sigma2 = max(base.lf.rss / n, 1e-12)
    w = plant_input(ctx, base.model)
    if "gain_mismatch" in base.model:
        w = w * base.coef("gain_mismatch", "gain_ratio")
    grid = np.linspace(0.0, h, n_grid)
    offs = np.arange(n) * h
    # P[g, m]: output m samples after the interval start for a unit input on [0, tau_g)
    P = np.array([ctx.plant.step(offs) - ctx.plant.step(offs - tg) for tg in grid])
    r = ctx.y - base.yhat
    w_prev = 0.0
    rows = []
    for k in range(n - 1):
        delta = w_prev - w[k]
        i1 = min(n, k + 1 + lookahead)
        eff = delta * P[:, 1:i1 - k]
        seg = r[k + 1:i1]
        if delta * delta * float(np.sum(P[-1, 1:i1 - k] ** 2)) > 9 * sigma2 and i1 - k > 2:
            # sigma2 inflated by the misfit itself: the nominal residual's variance (conservative)
            logl = -np.sum((seg[None, :] - eff) ** 2, axis=1) / (2 * sigma2)
            rows.append(logl - logl.max())
            g = int(np.argmax(logl))
        else:
            g = 0
        r[k + 1:] -= delta * P[g, 1:n - k]
        w_prev = w_prev if g == n_grid - 1 else w[k]
    return grid, np.array(rows).reshape(-1, n_grid)


def mixing_comparison(ctx: Context, base: Evaluation | None = None) -> dict:
    """Which distribution of the per-sample delay the data support: a two-point one (0 or a full period: lost
    updates, packet_loss) or a continuous one on [0, h] (a Beta distribution: fractional_delay). Log marginal
    likelihood sum_k log sum_g pi_g L_k(tau_g) of each, maximised over its parameters; the delays decoded from
    the residual of ``base`` (the other causes)."""
    from scipy import optimize

    grid, logL = delay_evidence(ctx, base)
    if logL.shape[0] < 5:
        return {"samples": int(logL.shape[0])}
    L = np.exp(logL)
    ng = grid.size

    def ll(pi: np.ndarray) -> float:
        return float(np.sum(np.log(np.maximum(L @ pi, 1e-300))))

    def two_point(p: float) -> np.ndarray:
        pi = np.zeros(ng)
        pi[0], pi[-1] = 1 - p, p
        return pi

    ps = np.linspace(0.005, 0.7, 80)
    ll_loss = max(ll(two_point(p)) for p in ps)
    edges = np.concatenate([[0.0], (np.arange(ng - 1) + 0.5) / (ng - 1), [1.0]])

    def beta_pi(x):
        a, b = np.exp(x)
        return np.diff(stats.beta.cdf(edges, a, b))

    best = optimize.minimize(lambda x: -ll(beta_pi(x)), x0=[0.0, 0.0], method="Nelder-Mead",
                             options={"xatol": 1e-3, "fatol": 1e-3, "maxiter": 200})
    return {"samples": int(logL.shape[0]), "loglik_two_point": ll_loss, "loglik_beta": float(-best.fun),
            "beta_shape": [float(v) for v in np.exp(best.x)]}


def lattice(y: np.ndarray) -> tuple[float, float] | None:
    """(step, offset) when every y lies on offset + n step, else None. A step finer than 1e-5 of the values' size
    is the resolution of the number format they were carried in (float32: 6e-8), not a quantiser's."""
    vals = np.unique(y)
    if vals.size < 3:
        return None
    d = np.diff(vals)
    scale = max(float(np.max(np.abs(vals))), 1e-300)
    d = d[d > 1e-9 * scale]
    if d.size == 0:
        return None
    dmin = float(np.min(d))
    for div in (1, 2, 3, 4, 5):
        q = dmin / div
        if q < 1e-5 * scale:
            break
        x = vals - vals[0]
        for _ in range(3):  # refine the step by least squares on the integer indices
            idx = np.round(x / q)
            q = float(np.sum(idx * x) / max(np.sum(idx * idx), 1))
        idx = np.round(x / q)
        # within 0.1 % of a step (float32 transport of the values is ~1e-7 relative): by chance this has
        # probability about 0.002^(values - 2)
        if np.max(np.abs(x - idx * q)) < 1e-3 * q:
            offset = float(np.mean(vals - idx * q))
            offset = offset - q * round(offset / q)
            return q, offset
    return None


def quantize(y: np.ndarray, step: float, offset: float) -> np.ndarray:
    return offset + step * np.round((y - offset) / step)


QUANTIZATION_SHARE = 0.1  # q^2/12 at least this share of the residual variance: named (see diagnose.py)


def quantization_finding(ctx: Context, residual_variance: float) -> dict | None:
    """The lattice of the measured values, if there is one: its step (with an interval from the lattice fit's
    resolution), offset, and the share of the residual variance its rounding error q^2/12 accounts for."""
    found = lattice(ctx.y)
    if found is None:
        return None
    q, off = found
    idx = np.round((ctx.y - off) / q)
    span = max(float(np.max(idx) - np.min(idx)), 1.0)
    # every value is within 1e-3 q of the lattice (lattice()), so the step is known to 2e-3 q / span
    res = 2e-3 * abs(q) / span
    share = (q * q / 12) / max(residual_variance, 1e-300)
    return {"step": float(q), "offset": float(off), "share": float(share), "distinct": int(np.unique(ctx.y).size),
            "interval": [float(q - res), float(q + res)]}
