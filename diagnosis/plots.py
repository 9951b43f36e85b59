"""``canloop diagnose --plots DIR`` / ``--html FILE``: the figures of a diagnosis.

- ``diagnose_outputs``: the measured output against the nominal and the extended model's simulation, and the
  recorded input.
- ``diagnose_residuals``: the nominal residual against time (with its +-3 robust standard deviations), against the
  input's changes, its autocorrelation and its cross-correlation with u (lags in samples, integer ticks) with their
  99 % bounds.

Every panel has both axes labelled with their units. :func:`figures` builds them (matplotlib, Agg); the callers
write them as PNG files (:func:`write_plots`) or embed them in the HTML report (:mod:`.report`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def figures(report: dict, arrays: dict) -> list[tuple[str, object]]:
    """[(name, matplotlib Figure)] of a diagnosis (the caller closes them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    t, y = arrays["t"], arrays["y"]
    names = report.get("extended", {}).get("causes") or []
    label = " + ".join(names) if names else "none"
    out = []

    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    ax[0].plot(t, y, ".", ms=3, color="k", label="measured y")
    ax[0].plot(t, arrays["nominal"], label=f"nominal model (fit {report['nominal']['fit_pct']:.1f} %)")
    if names:
        ax[0].plot(t, arrays["extended"], label=f"extended: {label} (fit {report['extended']['fit_pct']:.1f} %)")
    ax[0].set_ylabel("output y")
    ax[0].set_xlabel("time t (s)")
    ax[0].legend(loc="best", fontsize=8)
    ax[1].step(t, arrays["u"], where="post", lw=0.8)
    ax[1].set_ylabel("recorded control value u")
    ax[1].set_xlabel("time t (s)")
    fig.suptitle(f"{Path(str(report['source'])).name}: cause {label}")
    fig.tight_layout()
    out.append(("diagnose_outputs", fig))

    ev = report["nominal"]["residual"]
    e = arrays["residual"]
    fig, ax = plt.subplots(2, 2, figsize=(11, 7))
    a = ax[0, 0]
    a.plot(t, e, lw=0.8)
    a.axhline(3 * ev["robust_std"], ls="--", c="r", lw=0.6, label="+-3 robust std")
    a.axhline(-3 * ev["robust_std"], ls="--", c="r", lw=0.6)
    a.set_title("nominal residual against time")
    a.set_xlabel("time t (s)")
    a.set_ylabel("residual e = y - y_nominal")
    a.legend(loc="best", fontsize=8)
    a = ax[0, 1]
    du = np.abs(np.diff(np.concatenate([[arrays["u"][0]], arrays["u"]])))
    a.plot(du[:-1], np.abs(e[1:]), ".", ms=3)
    a.set_title("residual against the input's changes")
    a.set_xlabel("|u(k-1) - u(k-2)|")
    a.set_ylabel("|e(k)|")
    for a, key, title, ylabel in ((ax[1, 0], "autocorrelation", "autocorrelation of e (Ljung-Box p = {p:.2g})",
                                   "autocorrelation rho_e(lag)"),
                                  (ax[1, 1], "cross_correlation_u", "cross-correlation of e(k) and u(k - lag)",
                                   "cross-correlation rho_eu(lag)")):
        c = ev[key]
        a.stem(c["lags"], c["rho"], basefmt=" ")
        a.axhline(c["bound_99"], ls="--", c="r", lw=0.8, label="99 % bound")
        a.axhline(-c["bound_99"], ls="--", c="r", lw=0.8)
        a.axhline(0.0, c="k", lw=0.5)
        a.set_title(title.format(p=c.get("p_white", float("nan"))))
        a.set_xlabel("lag (samples)")
        a.set_ylabel(ylabel)
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
        a.legend(loc="best", fontsize=8)
    fig.tight_layout()
    out.append(("diagnose_residuals", fig))
    return out


def write_plots(directory: str, report: dict, arrays: dict) -> list[str]:
    import matplotlib.pyplot as plt

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, fig in figures(report, arrays):
        path = out / f"{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(str(path))
    return written
