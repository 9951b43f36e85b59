"""Which distribution the per-sample delay has, without t_act: lost updates or a delay varying in the period.

A varying delay and lost updates both make the input switch late. :func:`delay_evidence` decodes, in time order,
each visible update's likelihood over delays on a grid of [0, h] (tau = h: lost or a full period late);
:func:`mixing_comparison` compares the log marginal likelihood of a two-point distribution on {0, h}
(``packet_loss``) with a Beta distribution on [0, h] (``fractional_delay``), each maximised over its parameters.

Contract: :func:`mixing_comparison` returns ``samples`` (the visible updates) and, with at least 5 of them,
``loglik_two_point``, ``loglik_beta`` and ``beta_shape``; the selection's margin decides between them.

May import: numpy, scipy.special, :mod:`.model`. Imported by: the selection. Not scipy.optimize: importing it costs
about 0.2 s of CPU, a fifth of a diagnosis's start-up, for one small Nelder-Mead search (:func:`nelder_mead`, scipy's
own steps, the same result to the bit).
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

    x_best, f_best = nelder_mead(lambda x: -ll(beta_pi(x)), [0.0, 0.0], xatol=1e-3, fatol=1e-3, maxiter=200)
    return {"samples": int(logL.shape[0]), "loglik_two_point": ll_loss, "loglik_beta": float(-f_best),
            "beta_shape": [float(v) for v in np.exp(x_best)]}


def nelder_mead(func, x0, xatol: float, fatol: float, maxiter: int) -> tuple[np.ndarray, float]:
    """The minimum (x, f(x)) Nelder and Mead's simplex search finds from ``x0``: the steps, constants and stopping
    rule of ``scipy.optimize.minimize(func, x0, method="Nelder-Mead", options={"xatol", "fatol", "maxiter"})``
    without bounds or adaptive constants (scipy 1.17's ``_minimize_neldermead``, in the same order of operations,
    so the same result to the bit: tests/test_diagnose_losses.py compares them). Written out because importing
    scipy.optimize costs more than the search (module docstring)."""
    rho, chi, psi, sigma = 1.0, 2.0, 0.5, 0.5  # reflection, expansion, contraction, shrink
    x0 = np.asarray(np.atleast_1d(x0).flatten(), dtype=float)
    n = len(x0)
    sim = np.empty((n + 1, n))
    sim[0] = x0
    for k in range(n):  # scipy's initial simplex: 5 % along each axis, 0.00025 where x0 is 0
        y = np.array(x0, copy=True)
        y[k] = (1 + 0.05) * y[k] if y[k] != 0 else 0.00025
        sim[k + 1] = y
    fsim = np.array([float(func(np.copy(sim[k]))) for k in range(n + 1)])
    for _ in range(2):  # scipy sorts twice before its first step (the order of ties can differ once)
        ind = np.argsort(fsim)
        sim, fsim = np.take(sim, ind, 0), np.take(fsim, ind, 0)
    iterations = 1
    while iterations < maxiter:
        if np.max(np.ravel(np.abs(sim[1:] - sim[0]))) <= xatol and np.max(np.abs(fsim[0] - fsim[1:])) <= fatol:
            break
        xbar = np.add.reduce(sim[:-1], 0) / n
        xr = (1 + rho) * xbar - rho * sim[-1]
        fxr = float(func(np.copy(xr)))
        if fxr < fsim[0]:
            xe = (1 + rho * chi) * xbar - rho * chi * sim[-1]
            fxe = float(func(np.copy(xe)))
            sim[-1], fsim[-1] = (xe, fxe) if fxe < fxr else (xr, fxr)
        elif fxr < fsim[-2]:
            sim[-1], fsim[-1] = xr, fxr
        else:
            shrink = False
            if fxr < fsim[-1]:  # outside contraction
                xc = (1 + psi * rho) * xbar - psi * rho * sim[-1]
                fxc = float(func(np.copy(xc)))
                if fxc <= fxr:
                    sim[-1], fsim[-1] = xc, fxc
                else:
                    shrink = True
            else:  # inside contraction
                xcc = (1 - psi) * xbar + psi * sim[-1]
                fxcc = float(func(np.copy(xcc)))
                if fxcc < fsim[-1]:
                    sim[-1], fsim[-1] = xcc, fxcc
                else:
                    shrink = True
            if shrink:
                for j in range(1, n + 1):
                    sim[j] = sim[0] + sigma * (sim[j] - sim[0])
                    fsim[j] = float(func(np.copy(sim[j])))
        iterations += 1
        ind = np.argsort(fsim)
        sim, fsim = np.take(sim, ind, 0), np.take(fsim, ind, 0)
    return sim[0], float(fsim[0])
