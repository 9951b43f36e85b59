"""The paper's table with the compensators beside models 1 and 2 (issue 11), measured by Monte-Carlo, and beside
each run the analytic expected cost of the controller it converged to (:func:`canloop.sim.cost.analytic_cost`).

For every delay sequence and seed, each loop (:data:`LOOPS`: model 1, model 2, buffered, measured) runs the
paper's adaptive experiment (:func:`canloop.sim.loop.simulate`); its ISE is the answer. The run's final design
(the R, S, T its last estimate designs: :meth:`AdaptiveController.design_theta`, then eqs. 22-23) is then
frozen and its expected ISE computed exactly as a jump-linear system over the delay distribution the plant
sees (the sequence's own, never below the loop's own delay, or max(d, tau) under the buffer:
:func:`canloop.sim.cost.held_distribution`),
from rest under the same reference and window. The difference, adaptive ISE minus E[ISE] of the converged
controller, is what adaptation itself costs (positive) or gains (negative): the learning transient and the
estimate's wandering with the delays, against a controller that had known its final design from t = 0.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from canloop import paper
from canloop.config.compensators import REGISTRY
from canloop.config.experiment import ExperimentConfig
from canloop.sim.tables import mean_ci

#: the loops of the comparison: name -> the configuration changes that make it
LOOPS = {entry.label(model): {"model": model, "compensator": name}
         for name, entry in REGISTRY.items() for model in entry.table_models}


@dataclass(frozen=True)
class LoopRun:
    ise: float
    diverged: bool
    expected_ise: float | None  # E[ISE] of the converged controller, frozen; None: not mean-square stable
    buffer_late: int
    delay_mean_s: float


@functools.lru_cache(maxsize=16)
def _distribution(spec: str, h: float):
    from canloop.sim.cost import delay_distribution

    return delay_distribution(spec, h)


def run_with_cost(cfg: ExperimentConfig, cost: bool = True) -> LoopRun:
    """One adaptive run on the event engine, and (``cost``) the analytic E[ISE] of the controller its final estimate
    designs."""
    return _with_costs([_event_run(cfg)], cost)[0]


def _event_run(cfg: ExperimentConfig) -> tuple:
    from canloop.sim.loop import simulate

    tr = simulate(cfg)
    return cfg, float(tr.ise), tr.y_true, tr.design_theta, tr.events, tr.tau_actual


def _with_costs(runs: list[tuple], cost: bool) -> list[LoopRun]:
    """The :class:`LoopRun` of each run, (cfg, ISE, y, the model its last design solved for, events, actual
    delays) from either engine, with (``cost``) the analytic E[ISE] of each converged controller, frozen: those of
    all the runs together (:func:`canloop.sim.cost.frozen_expected_ises`)."""
    from canloop.config.experiment import diverged
    from canloop.config.setup import LoopSetup, natural_delay_s
    from canloop.nodes.design import DesignRefused, pole_placement
    from canloop.sim.cost import frozen_expected_ises, held_distribution

    lost = [diverged(y_true, cfg.reference) for cfg, _, y_true, *_ in runs]  # as Trace.summary says it
    requests, asked = [], []
    for i, (cfg, _, _, design_theta, _, _) in enumerate(runs):
        if not cost or lost[i]:
            continue
        try:
            rst = pole_placement(design_theta, cfg.design_spec(), cfg.plant.order)
        except DesignRefused:
            continue
        # the delay the plant sees: the sequence's, never below the loop's own (computation and two frames: the
        # reference row's 1.9 ms), held to d under the buffer
        hold = LoopSetup(cfg).buffer_s if cfg.compensation.entry.holds else None
        floor = hold if hold is not None else natural_delay_s(cfg)
        requests.append((rst, held_distribution(_distribution(cfg.delay, cfg.h), floor), cfg))
        asked.append(i)
    expected: list[float | None] = [None] * len(runs)
    for i, value in zip(asked, frozen_expected_ises(requests)):
        expected[i] = value
    return [LoopRun(ise, lost[i], expected[i], int(events.get("actuator.buffer_late", 0)), float(np.nanmean(tau)))
            for i, (_, ise, _, _, events, tau) in enumerate(runs)]


def run_block_with_cost(configs: list[ExperimentConfig], cost: bool = True) -> list[LoopRun]:
    """:func:`run_with_cost` of each of ``configs``, in order: on the batch engine where it covers them
    (:mod:`canloop.sim.batch`; the rows it sends back, and the others, on the event engine), with one BLAS thread
    (:func:`canloop.blas.one_blas_thread`: the cost's and the LQG's small matrices)."""
    from canloop.blas import one_blas_thread
    from canloop.sim.batch import covers, simulate_batch

    runs: list[tuple | None] = [None] * len(configs)
    with one_blas_thread():
        covered = [i for i, c in enumerate(configs) if covers(c)]
        for i, tr in zip(covered, simulate_batch([configs[i] for i in covered])):
            if tr is not None:  # the model its last design solved for (the estimate, or E[B(tau)] when measured)
                runs[i] = (tr.config, tr.ise_sampled, tr.y_true, tr.design_theta, tr.events, tr.tau_actual)
        for i, cfg in enumerate(configs):
            if runs[i] is None:
                runs[i] = _event_run(cfg)
        return _with_costs(runs, cost)  # type: ignore[arg-type]


def compensator_table(seeds: int = 30, base: ExperimentConfig | None = None, delays=paper.DELAY_NAMES,
                      loops=tuple(LOOPS), cost: bool = True, workers=None) -> dict:
    """Per delay and loop: the ISE over seeds (mean, 95 % interval), the analytic E[ISE] of each run's converged
    controller (mean, interval) and the adaptation's own cost (their paired difference: mean, interval)."""
    base = base or ExperimentConfig()
    configs, keys = [], []
    for d in delays:
        for name in loops:
            for s in range(1 if d == "ref" else seeds):
                configs.append(base.with_(delay=d, seed=s, **LOOPS[name]))
                keys.append((d, name))
    results = _runs(configs, cost, workers)
    by: dict[tuple[str, str], list[LoopRun]] = {}
    for key, res in zip(keys, results):
        by.setdefault(key, []).append(res)
    rows = []
    for d in delays:
        row = {"delay": d, "loops": {}}
        for name in loops:
            rs = by[(d, name)]
            ises = [r.ise for r in rs]
            entry = {
                "runs": len(rs),
                "ise": _interval(ises),
                "diverged": sum(r.diverged for r in rs),
                "delay_mean_ms": 1e3 * float(np.mean([r.delay_mean_s for r in rs])),
                "buffer_late_per_run": float(np.mean([r.buffer_late for r in rs])),
            }
            if cost:
                costed = [r for r in rs if r.expected_ise is not None]
                entry["expected_ise_converged"] = _interval([r.expected_ise for r in costed]) if costed else None
                entry["adaptation"] = (_interval([r.ise - r.expected_ise for r in costed]) if costed else None)
                entry["not_mean_square_stable"] = len(rs) - len(costed)
            row["loops"][name] = entry
        rows.append(row)
    return {"seeds": seeds, "loops": list(loops), "cost": cost, "reference": base.reference.spec,
            "ise_definition": base.ise_definition, "rows": rows}


def _runs(configs: list[ExperimentConfig], cost: bool, workers: int | None) -> list[LoopRun]:
    """:func:`run_block_with_cost` over ``workers`` processes (default: all cores): the batch engine's rows split
    in one block per process, the event engine's in one block per (delay, loop), so that a block shares its caches
    (the LQG's design, the frozen costs). The processes are forked from this one where the platform can
    (:func:`canloop.sim.engine.can_fork`: they start with its imports, as a sweep's); a daemonic worker, which may
    not start processes, computes them itself."""
    import multiprocessing
    import os
    from concurrent.futures import ProcessPoolExecutor

    from canloop.sim.batch import covers
    from canloop.sim.engine import can_fork, daemonic

    workers = workers or os.cpu_count() or 1
    if workers == 1 or len(configs) < 8 or daemonic():
        return run_block_with_cost(configs, cost)
    covered = [i for i, c in enumerate(configs) if covers(c)]
    event: dict[tuple, list[int]] = {}
    for i, c in enumerate(configs):
        if not covers(c):
            event.setdefault((c.delay, c.compensator, c.model), []).append(i)
    blocks = [b for b in [covered[j::workers] for j in range(workers)] + list(event.values()) if b]
    out: list[LoopRun | None] = [None] * len(configs)
    context = multiprocessing.get_context("fork") if can_fork() else None
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        for block, runs in zip(blocks, pool.map(functools.partial(run_block_with_cost, cost=cost),
                                                [[configs[i] for i in b] for b in blocks])):
            for i, run in zip(block, runs):
                out[i] = run
    return out  # type: ignore[return-value]


def _interval(values) -> dict:
    m, lo, hi = mean_ci(list(values))
    return {"mean": m, "ci95": [lo, hi]}


def render(doc: dict) -> str:
    """The comparison as text: per delay, each loop's ISE [95 % CI] and (with the cost) E[ISE] of its converged
    controller and the adaptation's cost."""
    lines = [f"Compensators beside models 1 and 2 ({doc['seeds']} seeds; reference {doc['reference']}, "
             f"{doc['ise_definition']} ISE 13-38 s; mean [95 % CI])"]
    head = f"{'delay':8} {'loop':9} {'ISE (adaptive)':>24}"
    if doc["cost"]:
        head += f" {'E[ISE] converged, frozen':>26} {'adaptation':>24}"
    lines.append(head)
    for row in doc["rows"]:
        for name in doc["loops"]:
            e = row["loops"][name]
            line = f"{row['delay']:8} {name:9} {_fmt(e['ise'])}"
            if doc["cost"]:
                line += f"   {_fmt(e['expected_ise_converged'])} {_fmt(e['adaptation'], '+.3f')}"
            notes = []
            if e["diverged"]:
                notes.append(f"{e['diverged']} diverged")
            if e["buffer_late_per_run"]:
                notes.append(f"{e['buffer_late_per_run']:.1f} late frames per run")
            if doc["cost"] and e["not_mean_square_stable"]:
                notes.append(f"{e['not_mean_square_stable']} converged controllers not mean-square stable")
            lines.append(line + (f"  ({'; '.join(notes)})" if notes else ""))
    return "\n".join(lines)


def _fmt(interval: dict | None, spec: str = ".3f") -> str:
    if interval is None:
        return f"{'-':>24}"
    m, (lo, hi) = interval["mean"], interval["ci95"]
    if not all(math.isfinite(v) for v in (m, lo, hi)):
        return f"{format(m, spec):>24}"
    return f"{format(m, spec):>8} [{format(lo, spec)}, {format(hi, spec)}]".rjust(24)
