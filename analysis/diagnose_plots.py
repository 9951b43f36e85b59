"""``canloop diagnose --plots DIR``: measured against nominal against extended output, and the residual
diagnostics (residual against time, against the input's changes, autocorrelation and cross-correlation with
their 99 % bounds)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_plots(directory: str, report: dict, arrays: dict) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    t, y = arrays["t"], arrays["y"]
    written = []

    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    ax[0].plot(t, y, ".", ms=3, color="k", label="measured y")
    ax[0].plot(t, arrays["nominal"], label=f"nominal (fit {report['nominal']['fit_pct']:.1f} %)")
    if report["cause"] != "none":
        ax[0].plot(t, arrays["extended"], label=f"extended: {report['cause']} (fit {report['extended']['fit_pct']:.1f} %)")
    ax[0].set_ylabel("y")
    ax[0].legend(loc="best", fontsize=8)
    ax[1].step(t, arrays["u"], where="post", lw=0.8)
    ax[1].set_ylabel("u (recorded)")
    ax[1].set_xlabel("t (s)")
    fig.suptitle(f"{report['source']}: cause {report['cause']}")
    fig.tight_layout()
    path = out / "diagnose_outputs.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(str(path))

    ev = report["nominal"]["residual"]
    e = arrays["residual"]
    fig, ax = plt.subplots(2, 2, figsize=(11, 7))
    ax[0, 0].plot(t, e, lw=0.8)
    ax[0, 0].axhline(3 * ev["robust_std"], ls="--", c="r", lw=0.6)
    ax[0, 0].axhline(-3 * ev["robust_std"], ls="--", c="r", lw=0.6)
    ax[0, 0].set_title("nominal residual against time (+-3 robust std)")
    du = np.abs(np.diff(np.concatenate([[arrays["u"][0]], arrays["u"]])))
    ax[0, 1].plot(du[:-1], np.abs(e[1:]), ".", ms=3)
    ax[0, 1].set_xlabel("|u(k-1) - u(k-2)|")
    ax[0, 1].set_ylabel("|e(k)|")
    ax[0, 1].set_title("residual against the input's changes")
    ac = ev["autocorrelation"]
    ax[1, 0].stem(ac["lags"], ac["rho"])
    ax[1, 0].axhline(ac["bound_99"], ls="--", c="r")
    ax[1, 0].axhline(-ac["bound_99"], ls="--", c="r")
    ax[1, 0].set_title(f"autocorrelation of e (Ljung-Box p = {ac['p_white']:.2g})")
    cc = ev["cross_correlation_u"]
    ax[1, 1].stem(cc["lags"], cc["rho"])
    ax[1, 1].axhline(cc["bound_99"], ls="--", c="r")
    ax[1, 1].axhline(-cc["bound_99"], ls="--", c="r")
    ax[1, 1].set_title("cross-correlation e(k), u(k - lag) (Ljung's bound)")
    fig.tight_layout()
    path = out / "diagnose_residuals.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(str(path))
    return written
