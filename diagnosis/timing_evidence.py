"""Which distribution the per-sample delay has, without t_act: lost updates or a delay varying in the period.

A varying delay and lost updates both make the input switch late. :func:`delay_evidence` decodes, in time order,
each visible update's likelihood over delays on a grid of [0, h] (tau = h: lost or a full period late);
:func:`mixing_comparison` compares the log marginal likelihood of a two-point distribution on {0, h}
(``packet_loss``) with a Beta distribution on [0, h] (``fractional_delay``), each maximised over its parameters.

Contract: :func:`mixing_comparison` returns ``samples`` (the visible updates) and, with at least 5 of them,
``loglik_two_point``, ``loglik_beta`` and ``beta_shape``; the selection's margin decides between them.

May import: numpy, scipy, :mod:`.model`. Imported by: the selection.
"""

from __future__ import annotations

import numpy as np
from scipy import special

from .model import Context, Evaluation, Model, evaluate, plant_input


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
        return np.diff(special.betainc(a, b, edges))  # the Beta distribution's cdf

    best = optimize.minimize(lambda x: -ll(beta_pi(x)), x0=[0.0, 0.0], method="Nelder-Mead",
                             options={"xatol": 1e-3, "fatol": 1e-3, "maxiter": 200})
    return {"samples": int(logL.shape[0]), "loglik_two_point": ll_loss, "loglik_beta": float(-best.fun),
            "beta_shape": [float(v) for v in np.exp(best.x)]}
