"""Figures of a sweep's summary (:func:`canloop.analysis.sweep_summary.summarise`), as PNG (matplotlib, Agg).

- ``improvement_A_vs_B.png``, one per pair of models: heatmaps of the improvement of model B over model A (the
  paper's (ISE_A - ISE_B) / (ISE_A - ISE_ref), %) over (delay mean, delay std), one panel per delay family
  (columns) and context (rows: the reference and the other axes). A cell whose 95 % interval includes 0 is
  hatched; the paper's six points (Table 1's mean and std) are marked on every panel.
- ``ise_vs_mean_CONTEXT.png``, one per context: the ISE against the delay mean per model, with its 95 %
  interval, one panel per family, one line per (model, std).
"""

from __future__ import annotations

import math
import re
from collections import defaultdict
from pathlib import Path

import numpy as np

from canloop import paper


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.]+", "_", text).strip("_") or "all"


def _grid_cells(doc: dict) -> dict:
    """(context, family) -> cells of a family grid (the named sequences and traces have no grid)."""
    ctx_cols = doc["context_columns"]
    out: dict = defaultdict(list)
    for cell in doc["cells"]:
        if cell["delay"].startswith(cell["family"] + ":") and cell["family"] not in ("const", "file"):
            out[(tuple(cell[c] for c in ctx_cols), cell["family"])].append(cell)
    return out


def _context_title(ctx_cols, context) -> str:
    return ", ".join(f"{c} {v}" for c, v in zip(ctx_cols, context))


def _edges(values: list[float]) -> np.ndarray:
    v = np.asarray(sorted(values), float)
    if v.size == 1:
        return np.array([v[0] - 0.01, v[0] + 0.01])
    mid = (v[:-1] + v[1:]) / 2
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])


def plot_improvement_maps(doc: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm

    grids = _grid_cells(doc)
    if not grids:
        return []
    ctx_cols = doc["context_columns"]
    contexts = sorted({c for c, _ in grids}, key=str)
    families = [f for f in ("uniform", "normal", "gamma", "invgamma") if any(f == g for _, g in grids)]
    written = []
    for pair in doc["pairs"]:
        a, b = pair.split("-")
        values = [c["pairs"][pair]["improvement_pct"] for cells in grids.values() for c in cells if pair in c["pairs"]]
        finite = [v for v in values if math.isfinite(v)]
        if not finite:
            continue
        lim = max(5.0, float(np.percentile(np.abs(finite), 95)))
        norm = TwoSlopeNorm(vmin=-lim, vcenter=0.0, vmax=lim)
        fig, axes = plt.subplots(len(contexts), len(families), figsize=(4.6 * len(families), 3.9 * len(contexts)),
                                 squeeze=False, constrained_layout=True)
        mesh = None
        for r, context in enumerate(contexts):
            for k, family in enumerate(families):
                ax = axes[r][k]
                cells = grids.get((context, family), [])
                means = sorted({c["mean_s"] for c in cells})
                stds = sorted({c["std_s"] for c in cells})
                if not cells:
                    ax.set_axis_off()
                    continue
                z = np.full((len(stds), len(means)), np.nan)
                zero = np.zeros_like(z, bool)
                for c in cells:
                    p = c["pairs"].get(pair)
                    if p is None:
                        continue
                    i, j = stds.index(c["std_s"]), means.index(c["mean_s"])
                    z[i, j] = p["improvement_pct"]
                    zero[i, j] = p["interval_includes_zero"]
                xe, ye = _edges(means), _edges(stds)
                mesh = ax.pcolormesh(xe, ye, np.clip(z, -lim, lim), cmap="RdBu", norm=norm, shading="flat")
                for i, s in enumerate(stds):
                    for j, m in enumerate(means):
                        if not math.isfinite(z[i, j]):
                            continue
                        if zero[i, j]:
                            ax.add_patch(plt.Rectangle((xe[j], ye[i]), xe[j + 1] - xe[j], ye[i + 1] - ye[i],
                                                       fill=False, hatch="///", edgecolor="0.4", linewidth=0))
                        ax.text(m, s, f"{z[i, j]:+.0f}", ha="center", va="center", fontsize=6.5,
                                color="k" if abs(z[i, j]) < 0.6 * lim else "w")
                for name in paper.DELAY_NAMES:
                    pub = paper.PUBLISHED[name]
                    if pub.mean_ms is None:
                        continue
                    ax.plot(pub.mean_ms / 1000.0, pub.std_s, marker="*", color="k", markersize=9,
                            markerfacecolor="gold", linestyle="none")
                    ax.annotate(name, (pub.mean_ms / 1000.0, pub.std_s), textcoords="offset points", xytext=(4, 4),
                                fontsize=7)
                ax.set_xlim(xe[0], xe[-1])
                ax.set_ylim(ye[0], max(ye[-1], 0.1))
                ax.set_xlabel("delay mean (s)")
                ax.set_ylabel("delay std (s)")
                ax.set_title(f"{family}; {_context_title(ctx_cols, context)}", fontsize=9)
        if mesh is not None:
            fig.colorbar(mesh, ax=axes, shrink=0.8, label=f"improvement of model {b} over model {a} (%)")
        fig.suptitle(f"(ISE{a} - ISE{b}) / (ISE{a} - ISEref): blue = model {b} better; hatched: 95 % interval "
                     "includes 0; stars: the paper's six points", fontsize=10)
        path = out / f"improvement_{a}_vs_{b}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def plot_ise_against_mean(doc: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grids = _grid_cells(doc)
    ctx_cols = doc["context_columns"]
    written = []
    for context in sorted({c for c, _ in grids}, key=str):
        families = [f for f in ("uniform", "normal", "gamma", "invgamma") if (context, f) in grids]
        fig, axes = plt.subplots(1, len(families), figsize=(4.8 * len(families), 3.8), squeeze=False,
                                 constrained_layout=True)
        for k, family in enumerate(families):
            ax = axes[0][k]
            cells = grids[(context, family)]
            stds = sorted({c["std_s"] for c in cells})
            shades = np.linspace(0.35, 1.0, len(stds))
            for mi, model in enumerate(str(m) for m in doc["models"]):
                for s, shade in zip(stds, shades):
                    pts = sorted((c["mean_s"], c["models"][model]) for c in cells
                                 if c["std_s"] == s and model in c["models"])
                    if not pts:
                        continue
                    x = np.array([p[0] for p in pts])
                    y = np.array([p[1]["ise_mean"] for p in pts])
                    err = np.array([[y_ - p[1]["ise_ci95"][0], p[1]["ise_ci95"][1] - y_] for y_, p in zip(y, pts)]).T
                    color = plt.cm.tab10(mi)
                    ax.errorbar(x + 0.002 * mi, y, yerr=err, color=color, alpha=float(shade), marker="o",
                                markersize=3, capsize=2, linewidth=1,
                                label=f"model {model}, std {s:g} s")
            ax.set_xlabel("delay mean (s)")
            ax.set_ylabel("ISE (mean, 95 % CI)")
            ax.set_title(family, fontsize=9)
            ax.legend(fontsize=6, ncol=2)
        fig.suptitle(f"ISE against the delay mean; {_context_title(ctx_cols, context)}", fontsize=10)
        path = out / f"ise_vs_mean_{_slug(_context_title(ctx_cols, context))}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def plot_sweep(doc: dict, out: Path) -> list[Path]:
    """Every figure of the summary into ``out``; the paths written."""
    return plot_improvement_maps(doc, out) + plot_ise_against_mean(doc, out)
