"""The explanations ``canloop diagnose`` tests: each a model extension with parameters fitted to the data.

Every cause is a function ``fit(ctx, mask) -> CauseFit`` (the fit on the masked samples, the simulation over the
whole record) and a deterministic predictor for held-out data. Likelihoods are Gaussian in the output error with
the noise variance profiled out, so they compare across causes; the selection (in :mod:`.diagnose`) uses them
through BIC, and the reported gain uses blocked cross-validation.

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

Packet loss without t_act: a lost update k keeps u(k-1) on [t_k, t_{k+1}), an input pulse (u(k-1) - u(k))
of one period; decoded sample by sample (a lost/applied decision with a six-sample look-ahead and the Bernoulli
prior cost 2 sigma^2 log((1-p)/p)), alternated with re-estimating p and sigma. A loss is only visible where
|u(k) - u(k-1)| is large against the noise; the rate is counted over those samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .ident import CauseFit, NominalPlant, Projector, fit_linear, profile_interval, scalar_search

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


def gaussian_loglik(rss: float, m: int) -> float:
    return -0.5 * m * (math.log(2 * math.pi * max(rss, 1e-300) / m) + 1.0)


@dataclass
class Context:
    """What every cause needs: the data on the grid and the nominal plant sampled at h."""

    plant: NominalPlant
    t: np.ndarray  # sampling instants on the grid t_0 + k h
    y: np.ndarray
    u: np.ndarray
    t_act: np.ndarray | None
    base0: np.ndarray  # nominal simulation from rest
    _projectors: dict = field(default_factory=dict, repr=False)

    def projector(self, mask) -> Projector:
        """rss after fitting the initial state on the masked samples, for many trial bases (cached per mask)."""
        key = None if mask is None else np.asarray(mask).tobytes()
        if key not in self._projectors:
            self._projectors[key] = Projector(self.y, self.free, mask)
        return self._projectors[key]

    @property
    def n(self) -> int:
        return self.y.size

    @property
    def free(self) -> list[np.ndarray]:
        return [self.plant.free[:, i] for i in range(self.plant.order)]

    def sigma2(self, rss: float, mask) -> float:
        m = self.n if mask is None else int(np.sum(mask))
        return rss / max(m - self.plant.order - 1, 1)


def _m(ctx: Context, mask) -> int:
    return ctx.n if mask is None else int(np.sum(mask))


def fit_nominal(ctx: Context, mask=None) -> CauseFit:
    lf = fit_linear(ctx.y, ctx.base0, ctx.free, mask)
    return CauseFit("none", {}, {}, lf.yhat, gaussian_loglik(lf.rss, _m(ctx, mask)), 0,
                    "nominal plant, u(k) held from t_k")


def fit_gain(ctx: Context, mask=None) -> CauseFit:
    lf = fit_linear(ctx.y, np.zeros(ctx.n), [ctx.base0] + ctx.free, mask)
    s2 = ctx.sigma2(lf.rss, mask)
    g = float(lf.coef[0])
    return CauseFit("gain_mismatch", {"gain_ratio": g}, {"gain_ratio": math.sqrt(s2 * lf.cov_unscaled[0, 0])},
                    lf.yhat, gaussian_loglik(lf.rss, _m(ctx, mask)), 1, f"plant gain x {g:.4g}")


def fit_bias(ctx: Context, mask=None) -> CauseFit:
    lf = fit_linear(ctx.y, ctx.base0, [np.ones(ctx.n)] + ctx.free, mask)
    s2 = ctx.sigma2(lf.rss, mask)
    b = float(lf.coef[0])
    return CauseFit("sensor_bias", {"bias": b}, {"bias": math.sqrt(s2 * lf.cov_unscaled[0, 0])},
                    lf.yhat, gaussian_loglik(lf.rss, _m(ctx, mask)), 1, f"measured y = plant output + {b:.4g}")


def fit_load(ctx: Context, mask=None) -> CauseFit:
    h = ctx.plant.h
    t = ctx.t

    proj = ctx.projector(mask)

    def rss(T: float) -> float:
        return float(proj.rss_extra_column(ctx.base0, ctx.plant.step(t - T))[0])

    def rss_many(Ts: np.ndarray) -> np.ndarray:
        return proj.rss_extra_column(ctx.base0, ctx.plant.step(t[:, None] - Ts[None, :]))

    grid = np.arange(t[0], t[-1] - 3 * h, h / 2)
    T, rmin, _ = scalar_search(rss, grid, fun_many=rss_many)
    lf = fit_linear(ctx.y, ctx.base0, [ctx.plant.step(t - T)] + ctx.free, mask)
    s2 = ctx.sigma2(lf.rss, mask)
    lo, hi = profile_interval(rss, T, rmin, s2, t[0], t[-1], h / 8)
    m = float(lf.coef[0])
    return CauseFit("load_disturbance", {"time_s": float(T), "magnitude": m},
                    {"time_s": (hi - lo) / 2, "magnitude": math.sqrt(s2 * lf.cov_unscaled[0, 0])},
                    lf.yhat, gaussian_loglik(lf.rss, _m(ctx, mask)), 2,
                    f"plant input u + {m:.4g} from t = {T:.4g} s")


def _fit_input_map(ctx: Context, mask, cause: str, key: str, transform, grid, describe) -> CauseFit:
    proj = ctx.projector(mask)

    def rss(p: float) -> float:
        return proj.rss(ctx.plant.simulate(transform(ctx.u, p)))

    def rss_many(ps: np.ndarray) -> np.ndarray:
        return proj.rss_many(ctx.plant.simulate_many(np.column_stack([transform(ctx.u, p) for p in ps])))

    p, rmin, _ = scalar_search(rss, grid, fun_many=rss_many)
    lf = fit_linear(ctx.y, ctx.plant.simulate(transform(ctx.u, p)), ctx.free, mask)
    s2 = ctx.sigma2(lf.rss, mask)
    span = float(grid[-1] - grid[0])
    lo, hi = profile_interval(rss, p, rmin, s2, float(grid[0]), float(grid[-1]) * 1.5, span / 200)
    return CauseFit(cause, {key: float(p)}, {key: (hi - lo) / 2}, lf.yhat, gaussian_loglik(lf.rss, _m(ctx, mask)),
                    1, describe(p))


def saturate(u: np.ndarray, limit: float) -> np.ndarray:
    return np.clip(u, -limit, limit)


def deadzone(u: np.ndarray, width: float) -> np.ndarray:
    return np.sign(u) * np.maximum(np.abs(u) - width, 0.0)


def fit_saturation(ctx: Context, mask=None) -> CauseFit:
    au = np.abs(ctx.u)
    top = float(np.max(au))
    q30 = max(float(np.quantile(au, 0.3)), 1e-9 * top, 1e-300)
    grid = np.unique(np.concatenate([np.quantile(au, np.linspace(0.3, 1.0, 24)), np.geomspace(q30, top, 40),
                                     [top * 1.01]]))
    grid = grid[grid > 0]
    return _fit_input_map(ctx, mask, "actuator_saturation", "limit", saturate, grid,
                          lambda p: f"actuator clips u to +-{p:.4g}")


def fit_deadzone(ctx: Context, mask=None) -> CauseFit:
    au = np.abs(ctx.u)
    q80 = float(np.quantile(au, 0.8))
    grid = np.unique(np.concatenate([[0.0], np.quantile(au, np.linspace(0.02, 0.8, 24)), np.linspace(0, q80, 40)]))
    return _fit_input_map(ctx, mask, "deadzone", "width", deadzone, grid,
                          lambda p: f"actuator deadzone of half-width {p:.4g}")


def _delay_search(ctx: Context, mask, upper: float):
    h = ctx.plant.h

    proj = ctx.projector(mask)

    def rss(D: float) -> float:
        return proj.rss(ctx.plant.simulate(ctx.u, D))

    def rss_many(Ds: np.ndarray) -> np.ndarray:
        return proj.rss_many(ctx.plant.simulate_delays(ctx.u, Ds))

    grid = np.arange(0.0, upper + 1e-12, h / 12)
    D, rmin, _ = scalar_search(rss, grid, fun_many=rss_many)
    return D, rmin, rss


def _delay_upper(ctx: Context) -> float:
    h = ctx.plant.h
    return float(min(max(6 * h, 2.0), ctx.n * h / 4))


def fit_constant_delay(ctx: Context, mask=None) -> CauseFit:
    if ctx.t_act is not None:
        return _fit_measured_timing(ctx, mask, "constant_delay")
    D, rmin, rss = _delay_search(ctx, mask, _delay_upper(ctx))
    lf = fit_linear(ctx.y, ctx.plant.simulate(ctx.u, D), ctx.free, mask)
    s2 = ctx.sigma2(lf.rss, mask)
    lo, hi = profile_interval(rss, D, rmin, s2, 0.0, _delay_upper(ctx) * 1.5, ctx.plant.h / 100)
    return CauseFit("constant_delay", {"delay_s": float(D)}, {"delay_s": (hi - lo) / 2}, lf.yhat,
                    gaussian_loglik(lf.rss, _m(ctx, mask)), 1,
                    f"u(k) applied at t_k + {D:.4g} s (eqs. 14-19 with the integer part {int(D // ctx.plant.h)})")


def _measured_events(ctx: Context):
    """Events (t_act, u) of the updates that were applied; the grid's t_0 + k h stands for the sampling instants."""
    ok = np.isfinite(ctx.t_act)
    return ctx.t_act[ok], ctx.u[ok], ok


def _fit_measured_timing(ctx: Context, mask, cause: str) -> CauseFit:
    """t_act present: the actual actuation instants (and the lost updates, t_act empty) are measured facts."""
    te, we, ok = _measured_events(ctx)
    base = ctx.plant.simulate_events(ctx.t, te, we)
    lf = fit_linear(ctx.y, base, ctx.free, mask)
    tau = te - ctx.t[ok]
    n_ok = max(tau.size, 2)
    rate = 1.0 - ok.mean()
    est = {
        "fractional_delay": ({"mean_s": float(np.mean(tau)), "std_s": float(np.std(tau, ddof=1))},
                             {"mean_s": float(np.std(tau, ddof=1) / math.sqrt(n_ok)),
                              "std_s": float(np.std(tau, ddof=1) / math.sqrt(2 * (n_ok - 1)))}),
        "constant_delay": ({"delay_s": float(np.mean(tau))}, {"delay_s": float(np.std(tau, ddof=1) / math.sqrt(n_ok))}),
        "packet_loss": ({"rate": float(rate)}, {"rate": float(math.sqrt(max(rate * (1 - rate), 1e-12) / ctx.n))}),
    }[cause]
    return CauseFit(cause, est[0], est[1], lf.yhat, gaussian_loglik(lf.rss, _m(ctx, mask)), 0,
                    "u(k) applied at the measured t_act (empty t_act: update lost, previous u held)",
                    notes=["estimate read from the measured t_act"], extra={"uses_t_act": True})


def _delay_jacobian(ctx: Context, tau_bar: float) -> np.ndarray:
    """J_ij = -(u_j - u_{j-1}) g(t_i - t_j - tau_bar) for t_i - t_j > tau_bar. On the grid t_i - t_j = (i - j) h,
    so J is a lower-triangular Toeplitz matrix times diag(du): g is evaluated on n lags, not n^2."""
    n, h = ctx.n, ctx.plant.h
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


def random_effects_loglik(e: np.ndarray, J: np.ndarray, window: int = 400):
    """max over (sigma_v, sigma) of log N(e; 0, sigma_v^2 I + sigma^2 J J^T); returns (loglik, sigma, sigma_v,
    profile) where profile is an array of (sigma, log likelihood maximised over sigma_v) rows. Long records are cut into
    windows (the coupling across a window edge is one plant settling time, ignored).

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

    lams = np.concatenate([[0.0], np.logspace(-3, 5, 60)]) / max(s_mean, 1e-300)
    lls = ll_lambdas(lams)[0]
    i = int(np.argmax(lls))
    best_lam = lams[i]
    if 0 < i < len(lams) - 1:
        lo, hi = math.log(lams[i - 1]) if lams[i - 1] > 0 else math.log(lams[i]) - 2, math.log(lams[i + 1])
        lam, negll, _ = scalar_search(lambda x: -ll_lambda(math.exp(x))[0], np.linspace(lo, hi, 5))
        best_lam = math.exp(lam)
    ll, sv2 = ll_lambda(best_lam)

    # the profile over sigma: on a fine lambda grid, sigma(lambda) = sqrt(lambda sv2(lambda)) with its log likelihood
    fine = np.concatenate([[0.0], np.logspace(-4, 6, 300)]) / max(s_mean, 1e-300)
    ll_f, sv2_f = ll_lambdas(fine)
    profile = np.column_stack([np.sqrt(fine * sv2_f), ll_f])
    return ll, math.sqrt(best_lam * sv2), math.sqrt(sv2), profile


def _re_at(ctx: Context, mask, D: float):
    lf = fit_linear(ctx.y, ctx.plant.simulate(ctx.u, D), ctx.free, mask)
    e = ctx.y - lf.yhat
    J = _delay_jacobian(ctx, D)
    if mask is not None:
        e, J = e[mask], J[mask]
    return random_effects_loglik(e, J), lf


def fit_fractional_delay(ctx: Context, mask=None) -> CauseFit:
    if ctx.t_act is not None:
        return _fit_measured_timing(ctx, mask, "fractional_delay")
    h = ctx.plant.h
    D0, _, _ = _delay_search(ctx, mask, h * (1 - 1e-9))
    # the mean delay by maximum likelihood under the variance-components model (GLS: the samples after large
    # input changes, where the varying delay shows most, weigh less than in the output-error fit)
    cache: dict[float, tuple] = {}

    def negll(D: float) -> float:
        if D not in cache:
            cache[D] = _re_at(ctx, mask, D)
        return -cache[D][0][0]

    grid = np.clip(D0 + np.linspace(-0.2, 0.2, 7) * h, 0.0, h * (1 - 1e-9))
    D, nll, _ = scalar_search(negll, grid, refine=6)
    (ll, sigma, sigma_v, profile), lf = cache[D]
    lo, hi = profile_interval(negll, D, nll, 0.5, 0.0, h * (1 - 1e-9), h / 40, bisections=5)
    # 1-sigma interval of the std from the profile likelihood (drop of 0.5)
    inside = profile[profile[:, 1] >= ll - 0.5, 0]
    sig_unc = float((inside.max() - inside.min()) / 2) if inside.size else h / 4
    sigma = min(sigma, h / math.sqrt(12) * 1.2)
    return CauseFit("fractional_delay", {"mean_s": float(D), "std_s": float(sigma)},
                    {"mean_s": (hi - lo) / 2, "std_s": sig_unc}, lf.yhat, ll, 2,
                    f"u(k) applied at t_k + tau_k, tau_k random with mean {D:.4g} s and std {sigma:.3g} s "
                    "(model 2, eqs. 12-19); simulated with the mean",
                    extra={"noise_std": sigma_v})


def delay_evidence(ctx: Context, lookahead: int = 6, n_grid: int = 9):
    """Per-sample likelihoods L_k(tau) of the delay of update k on a grid of [0, h] (tau = h: the update was
    lost or came a full period late), decoded in time order from the nominal residual, at the samples where the
    input change is visible above the noise. Returns (grid, log L matrix)."""
    h, n = ctx.plant.h, ctx.n
    nominal = fit_linear(ctx.y, ctx.base0, ctx.free)
    sigma2 = max(nominal.rss / n, 1e-12)
    grid = np.linspace(0.0, h, n_grid)
    offs = np.arange(n) * h
    # P[g, m]: output m samples after the interval start for a unit input on [0, tau_g)
    P = np.array([ctx.plant.step(offs) - ctx.plant.step(offs - tg) for tg in grid])
    r = ctx.y - nominal.yhat
    w_prev = 0.0
    rows = []
    for k in range(n - 1):
        delta = w_prev - ctx.u[k]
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
        w_prev = w_prev if g == n_grid - 1 else ctx.u[k]
    return grid, np.array(rows).reshape(-1, n_grid)


def mixing_comparison(ctx: Context) -> dict:
    """Which distribution of the per-sample delay the data support: a two-point one (0 or a full period: lost
    updates, packet_loss) or a continuous one on [0, h] (a Beta distribution: fractional_delay). Log marginal
    likelihood sum_k log sum_g pi_g L_k(tau_g) of each, maximised over its parameters."""
    from scipy import optimize, stats

    grid, logL = delay_evidence(ctx)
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


def decode_losses(ctx: Context, x0_fit, mask=None, lookahead: int = 6, iterations: int = 3):
    """Greedy lost/applied decisions, sample by sample (see the module docstring)."""
    n = ctx.n
    p_imp = ctx.plant.pulse_response(n)
    r0 = ctx.y - x0_fit.yhat
    sigma2 = max(x0_fit.rss / n, 1e-12)
    rate = 0.2
    energy = np.sum(p_imp[1:lookahead + 1] ** 2)
    w = ctx.u.copy()
    use = np.ones(n, bool) if mask is None else mask
    for _ in range(iterations):
        r = r0.copy()
        w = ctx.u.copy()
        lost = np.zeros(n, bool)
        opportunities = np.zeros(n, bool)
        cost = 2 * sigma2 * math.log((1 - rate) / rate)
        for k in range(1, n - 1):
            delta = w[k - 1] - ctx.u[k]
            if delta == 0.0:
                continue
            if delta * delta * energy > 9 * sigma2:
                opportunities[k] = True
            i1 = min(n, k + 1 + lookahead)
            eff = delta * p_imp[1:i1 - k]
            seg = r[k + 1:i1]
            um = use[k + 1:i1]
            gain = float(np.sum((2 * seg * eff - eff * eff)[um]))
            if gain > cost:
                lost[k] = True
                w[k] = w[k - 1]
                r[k + 1:] -= delta * p_imp[1:n - k]
        lf = fit_linear(ctx.y, ctx.plant.simulate(w), ctx.free, mask)
        sigma2 = max(lf.rss / _m(ctx, mask), 1e-12)
        n_opp = int(opportunities[use].sum())
        n_lost = int((lost & opportunities)[use].sum())
        rate = min(max(n_lost / max(n_opp, 1), 0.5 / max(n_opp, 1)), 0.6)
    return w, lost, opportunities, rate, lf, n_opp, n_lost


def fit_packet_loss(ctx: Context, mask=None) -> CauseFit:
    if ctx.t_act is not None:
        return _fit_measured_timing(ctx, mask, "packet_loss")
    nominal = fit_linear(ctx.y, ctx.base0, ctx.free, mask)
    w, lost, opp, rate, lf, n_opp, n_lost = decode_losses(ctx, nominal, mask)
    ll = gaussian_loglik(lf.rss, _m(ctx, mask))
    if n_lost:
        ll += n_lost * math.log(rate) + (n_opp - n_lost) * math.log(1 - rate)
    est_rate = n_lost / max(n_opp, 1)
    return CauseFit("packet_loss", {"rate": float(est_rate)},
                    {"rate": float(math.sqrt(max(est_rate * (1 - est_rate), 0.25 / max(n_opp, 1)) / max(n_opp, 1)))},
                    lf.yhat, ll, 1,
                    f"each control update lost with probability {est_rate:.3g}, actuator holds the last u",
                    notes=[f"{n_lost} losses decoded among {n_opp} samples where the input changed enough to show one"],
                    extra={"lost": lost, "opportunities": n_opp})


def lattice(y: np.ndarray) -> tuple[float, float] | None:
    """(step, offset) when every y lies on offset + n step with repeated values, else None."""
    vals = np.unique(y)
    if vals.size > 0.7 * y.size or vals.size < 3:
        return None
    d = np.diff(vals)
    scale = max(float(np.max(np.abs(vals))), 1e-300)
    d = d[d > 1e-9 * scale]
    if d.size == 0:
        return None
    dmin = float(np.min(d))
    for div in (1, 2, 3, 4, 5):
        q = dmin / div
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


def fit_quantization(ctx: Context, mask=None) -> CauseFit:
    found = lattice(ctx.y)
    nominal = fit_linear(ctx.y, ctx.base0, ctx.free, mask)
    m = _m(ctx, mask)
    if found is None:
        return CauseFit("quantization", {"step": 0.0}, {"step": 0.0}, nominal.yhat,
                        gaussian_loglik(nominal.rss, m), 1, "no lattice in the measured values",
                        notes=["measured values do not lie on a lattice"])
    q, off = found
    yq = quantize(nominal.yhat, q, off)
    sel = slice(None) if mask is None else mask
    rss_q = float(np.sum((ctx.y - yq)[sel] ** 2))
    share = (q * q / 12) / max(nominal.rss / m, 1e-300)
    fit = CauseFit("quantization", {"step": q}, {"step": abs(q) * 1e-9}, yq, gaussian_loglik(rss_q, m), 1,
                   f"measured y = {q:.4g} round(plant output / {q:.4g})",
                   notes=[f"all {ctx.n} measured values on a lattice of step {q:.6g} "
                          f"({np.unique(ctx.y).size} distinct); q^2/12 is {100 * min(share, 9.99):.0f} % "
                          "of the nominal residual variance"],
                   structural=share >= 0.1, extra={"offset": off, "share": share})
    return fit


FITTERS = {
    "fractional_delay": fit_fractional_delay,
    "constant_delay": fit_constant_delay,
    "actuator_saturation": fit_saturation,
    "deadzone": fit_deadzone,
    "quantization": fit_quantization,
    "gain_mismatch": fit_gain,
    "packet_loss": fit_packet_loss,
    "load_disturbance": fit_load,
    "sensor_bias": fit_bias,
}


def heldout_prediction(ctx: Context, cause: str, mask: np.ndarray) -> np.ndarray:
    """The extended model's output over the whole record with its parameters fitted on ``mask`` only; for the
    random-latent causes (variable delay, losses) the deterministic part a user could predict with: the mean
    delay, the expected input under the loss rate."""
    if cause == "none":
        return fit_nominal(ctx, mask).yhat
    if cause == "packet_loss" and ctx.t_act is None:
        rate = fit_packet_loss(ctx, mask).estimate["rate"]
        w = np.empty(ctx.n)
        prev = 0.0
        for k in range(ctx.n):
            prev = (1 - rate) * ctx.u[k] + rate * prev
            w[k] = prev
        return fit_linear(ctx.y, ctx.plant.simulate(w), ctx.free, mask).yhat
    if cause == "fractional_delay" and ctx.t_act is None:
        D, _, _ = _delay_search(ctx, mask, ctx.plant.h * (1 - 1e-9))
        return fit_linear(ctx.y, ctx.plant.simulate(ctx.u, D), ctx.free, mask).yhat
    return FITTERS[cause](ctx, mask).yhat
