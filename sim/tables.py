"""The paper's two tables (both labelled "Table 1"), over many seeds, with 95 % intervals; and the sensitivity
of the result to the paper's unstated choices.

Runs are independent, so they go through the sweeps' engine (:mod:`canloop.sim.engine`: processes forked on
the machine's cores, ``workers`` of them, or a Dask cluster, ``scheduler``); every run is seeded, so the
result does not depend on how the work was split or where it ran.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import special

from canloop import paper
from canloop.progress import ProgressFn, no_progress
from canloop.config.experiment import ExperimentConfig, NodeTiming, Reference, improvement_pct
from canloop.nodes.identification import RLSSettings
from canloop.plant.model import discrete_parameters


@dataclass(frozen=True)
class RunResult:
    ise: float
    tau_mean_s: float
    tau_std_s: float
    theta: tuple[float, ...]
    pe_rms: float  # one-step prediction error in the ISE window
    b_sum: float


def _run_result(row: dict, order: int) -> RunResult:
    """A sweep row as a table's result; ``order``: the plant's n (theta = [a_1..a_n, b_1..], eq. 20/21 order)."""
    theta = row["theta"]
    return RunResult(ise=row["ise"], tau_mean_s=row["tau_mean_s"], tau_std_s=row["tau_std_s"], theta=tuple(theta),
                     pe_rms=row["pe_rms"], b_sum=float(np.sum(theta[order:])))


def run_one(cfg: ExperimentConfig) -> RunResult:
    """One experiment, as a sweep computes its row (:func:`canloop.sim.sweep.run_experiment`)."""
    from canloop.sim.sweep import run_experiment

    return _run_result(run_experiment(cfg), cfg.plant.order)


def run_many(configs: list[ExperimentConfig], workers: int | None = None, scheduler: str | None = None,
             progress: ProgressFn = no_progress, label: str = "experiments") -> list[RunResult]:
    """The experiments on the sweeps' engine (``workers`` processes on this machine, or
    ``scheduler``: :func:`canloop.sim.engine.open_engine`), in
    order; ``progress(label, done, total)`` after each (:mod:`canloop.progress`)."""
    from canloop.sim.engine import run_configs

    total, done = len(configs), [0]
    progress(label, 0, total)

    def step(n: int) -> None:
        done[0] += n
        progress(label, done[0], total)

    rows = run_configs(configs, workers=workers, scheduler=scheduler, progress=step)
    return [_run_result(row, cfg.plant.order) for row, cfg in zip(rows, configs)]


def mean_ci(values: list[float]) -> tuple[float, float, float]:
    """Mean and its 95 % Student-t interval (the quantile by ``scipy.special.stdtrit``, which
    ``scipy.stats.t.ppf`` calls: the same number, without importing scipy.stats, most of a second)."""
    v = np.asarray(values, float)
    m = float(v.mean())
    if v.size < 2:
        return m, m, m
    half = float(special.stdtrit(v.size - 1, 0.975) * v.std(ddof=1) / math.sqrt(v.size))
    return m, m - half, m + half


def improvement_ci(ise1: list[float], ise2: list[float], ise_ref: float, n_boot: int = 2000) -> tuple[float, float, float]:
    """Improvement of the seed means, with a paired bootstrap 95 % interval over seeds (fixed resampling seed)."""
    a, b = np.asarray(ise1), np.asarray(ise2)
    point = improvement_pct(float(a.mean()), float(b.mean()), ise_ref)
    if a.size < 2:
        return point, point, point
    rng = np.random.default_rng(12345)
    idx = rng.integers(0, a.size, (n_boot, a.size))
    # every resample's mean at once: numpy reduces each row of the stack as it reduces that row alone (the same
    # pairwise sum), so the numbers are the ones a mean per resample gave, in a tenth of the time
    boot = [improvement_pct(float(ma), float(mb), ise_ref) for ma, mb in zip(a[idx].mean(axis=1), b[idx].mean(axis=1))]
    lo, hi = np.nanpercentile(boot, [2.5, 97.5])
    return point, float(lo), float(hi)


def _interval(m_lo_hi: tuple[float, float, float]) -> dict:
    m, lo, hi = m_lo_hi
    return {"mean": m, "ci95": [lo, hi]}


def paper_table(seeds: int = 30, base: ExperimentConfig | None = None, delays=paper.DELAY_NAMES, workers=None,
                scheduler: str | None = None, progress: ProgressFn = no_progress) -> dict:
    """Both tables: per delay, the actual delay statistics, ISE of model 1 and 2, improvement, identification."""
    base = base or ExperimentConfig()
    configs, keys = [], []
    for d in delays:
        for model in (1, 2):
            for s in range(1 if d == "ref" else seeds):
                configs.append(base.with_(model=model, delay=d, seed=s))
                keys.append((d, model))
    results = run_many(configs, workers, scheduler, progress, "paper's tables")
    by: dict[tuple[str, int], list[RunResult]] = {}
    for key, res in zip(keys, results):
        by.setdefault(key, []).append(res)
    ise_ref = float(np.mean([r.ise for r in by[("ref", 1)]])) if ("ref", 1) in by else float("nan")
    n = base.plant.order
    exact_a = discrete_parameters(base.plant, base.h, 0.0, n)[:n]
    exact_bsum = float(discrete_parameters(base.plant, base.h, 0.0, n)[n:].sum())
    rows = []
    for d in delays:
        r1, r2 = by[(d, 1)], by[(d, 2)]
        tau_means = [r.tau_mean_s for r in r1 + r2]
        tau_stds = [r.tau_std_s for r in r1 + r2]
        imp = improvement_ci([r.ise for r in r1], [r.ise for r in r2], ise_ref) if d != "ref" else (0.0, 0.0, 0.0)
        pub = paper.PUBLISHED[d]
        ident = {}
        for model, rs in ((1, r1), (2, r2)):
            th = np.array([r.theta for r in rs])
            ident[f"model{model}"] = {
                "prediction_error_rms": _interval(mean_ci([r.pe_rms for r in rs])),
                "a_bias": [float(v) for v in th[:, :n].mean(axis=0) - exact_a],
                "b_sum_bias": float(np.mean([r.b_sum for r in rs]) - exact_bsum),
                "theta_mean": [float(v) for v in th.mean(axis=0)],
            }
        rows.append(
            {
                "delay": d,
                "runs_per_model": len(r1),
                "mean_ms": 1000.0 * float(np.mean(tau_means)),
                "std_s": float(np.mean(tau_stds)),
                "mean_ms_ci95": [1000.0 * v for v in mean_ci(tau_means)[1:]],
                "std_s_ci95": list(mean_ci(tau_stds)[1:]),
                "ise_model1": float(np.mean([r.ise for r in r1])),
                "ise_model2": float(np.mean([r.ise for r in r2])),
                "ise_model1_ci95": list(mean_ci([r.ise for r in r1])[1:]),
                "ise_model2_ci95": list(mean_ci([r.ise for r in r2])[1:]),
                "improvement_pct": imp[0],
                "improvement_pct_ci95": [imp[1], imp[2]],
                "identification": ident,
                "paper": {
                    "mean_ms": pub.mean_ms,
                    "std_s": pub.std_s,
                    "ise_model1": pub.ise_model1,
                    "ise_model2": pub.ise_model2,
                    "improvement_pct": pub.improvement_pct,
                },
            }
        )
    return {
        "seeds": seeds,
        "ise_definition": base.ise_definition,
        "h_s": base.h,
        "ise_window_s": list(base.ise_window_s),
        "plant_order": base.plant.order,
        "reference": {"kind": base.reference.kind, "amplitude": base.reference.amplitude},
        "rows": rows,
    }


def sensitivity_variants(base: ExperimentConfig) -> list[tuple[str, ExperimentConfig]]:
    """The paper's unstated choices, one changed at a time from the defaults."""
    observer_pole = math.exp(-paper.WO_RAD_S * base.h)  # the observer's real pole, if the fifth went there
    generic = (1.0, -0.25, 0.1, 0.1, 0.1)
    return [
        ("defaults", base),
        ("ISE of the continuous error", base.with_(ise_definition="continuous")),
        ("reference 0 -> 1 -> 0 (step)", base.with_(reference=Reference("step"))),
        ("reference 0 -> 2 -> 0 (step, same edge height)", base.with_(reference=Reference("step", amplitude=2.0))),
        ("RLS P(0) = 1 I", base.with_(rls=RLSSettings(p0=1.0))),
        ("RLS P(0) = 1000 I", base.with_(rls=RLSSettings(p0=1000.0))),
        ("RLS theta(0) generic (1, -0.25, 0.1, ...)", base.with_(rls=RLSSettings(theta0=generic))),
        (f"model 2 fifth pole at e^(-w_o h) = {observer_pole:.3f}", base.with_(extra_pole=observer_pole)),
        ("controller computation 10 ms", base.with_(timing=NodeTiming(controller_s=0.010))),
        ("controller computation 50 ms", base.with_(timing=NodeTiming(controller_s=0.050))),
        ("bus 125 kbit/s", base.with_(bitrate_bps=125_000)),
        ("bus 1 Mbit/s", base.with_(bitrate_bps=1_000_000)),
    ]


def sensitivity_table(seeds: int = 10, base: ExperimentConfig | None = None, delays=("rd100", "invgam"), workers=None,
                      scheduler: str | None = None, progress: ProgressFn = no_progress) -> dict:
    base = base or ExperimentConfig()
    variants = sensitivity_variants(base)
    configs, keys = [], []
    for vi, (_, cfg) in enumerate(variants):
        for d in ("ref",) + tuple(delays):
            for model in (1, 2):
                for s in range(1 if d == "ref" else seeds):
                    configs.append(cfg.with_(model=model, delay=d, seed=s))
                    keys.append((vi, d, model))
    results = run_many(configs, workers, scheduler, progress, "sensitivity")
    by: dict = {}
    for key, res in zip(keys, results):
        by.setdefault(key, []).append(res.ise)
    out = []
    for vi, (name, _) in enumerate(variants):
        ref1 = float(np.mean(by[(vi, "ref", 1)]))
        row = {"variant": name, "ise_ref_model1": ref1, "ise_ref_model2": float(np.mean(by[(vi, "ref", 2)])), "delays": {}}
        for d in delays:
            i1, i2 = by[(vi, d, 1)], by[(vi, d, 2)]
            row["delays"][d] = {
                "ise_model1": float(np.mean(i1)),
                "ise_model2": float(np.mean(i2)),
                "improvement_pct": improvement_pct(float(np.mean(i1)), float(np.mean(i2)), ref1),
                "model2_better": bool(np.mean(i2) < np.mean(i1)),
            }
        out.append(row)
    return {"seeds": seeds, "delays": list(delays), "variants": out}
