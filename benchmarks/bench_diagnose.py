"""Benchmark of ``canloop diagnose`` on random hidden-effect cases (prints figures, asserts nothing).

Each case: one cause drawn at random (or none), a random size from ``diagnose_cases.RANGES``, closed or open
loop at random, measurement noise std in [0.005, 0.02], 60 s at h = 0.33 s, no t_act (blind). Prints the
confusion matrix (true cause x named cause), the estimate errors against ``diagnose_cases.tolerance``, the
false-alarm rate (a cause named on data without one) and the wall time per diagnosis (control-gain loop
simulations excluded; they are reported separately on one delay case). Then, with the worker pool closed, the
quiet single-process time: ``--quiet`` of the same cases diagnosed one after the other in this process, and one
fractional-delay case with the control gain (the default of ``canloop diagnose``).

    .venv/bin/python benchmarks/bench_diagnose.py [--cases 200] [--seed 0] [--jobs 2] [--quiet 20]
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np


def _record(case, name: str):
    from canloop.analysis.diagnose_data import MeasuredRecord

    return MeasuredRecord(name, case.t, case.y, case.u, case.r, None, float(np.median(np.diff(case.t))), "csv")


def one(seed: int) -> dict:
    from canloop.analysis.diagnose import diagnose
    from canloop.analysis.diagnose_cases import draw_case, tolerance
    from canloop.plant import paper_plant

    case = draw_case(seed)
    rec = _record(case, f"case{seed}")
    t0 = time.perf_counter()
    rep, _ = diagnose(rec, paper_plant(), control_gain=False)
    elapsed = time.perf_counter() - t0
    errors = {}
    if rep["cause"] == case.cause:
        for key, true in case.truth.items():
            err = abs(rep["estimate"][key] - true)
            errors[key] = (err, tolerance(case.cause, key, case.truth, 0.33))
    return {"seed": seed, "true": case.cause, "loop": case.loop, "named": rep["cause"], "errors": errors,
            "elapsed": elapsed, "truth": case.truth, "estimate": rep["estimate"]}


def main() -> None:
    from canloop.analysis.diagnose_cases import CAUSES_ALL

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--quiet", type=int, default=20, help="cases timed again one at a time in this process")
    args = ap.parse_args()
    seeds = [args.seed * 100_000 + 1000 + i for i in range(args.cases)]
    from canloop.progress import TerminalProgress

    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.jobs) as pool, TerminalProgress() as progress:  # stderr, terminals only
        results = []
        for result in pool.map(one, seeds, chunksize=4):
            results.append(result)
            progress("diagnosis cases", len(results), len(seeds))
    wall = time.perf_counter() - t0

    names = list(CAUSES_ALL)
    idx = {c: i for i, c in enumerate(names)}
    conf = np.zeros((len(names), len(names)), int)
    for r in results:
        conf[idx[r["true"]], idx[r["named"]]] += 1
    short = {c: c[:8] for c in names}
    print(f"{len(results)} cases, blind (no t_act), 60 s records, noise std 0.005-0.02\n")
    print("confusion matrix (rows: hidden cause, columns: named cause)")
    print(" " * 20 + "".join(f"{short[c]:>9s}" for c in names) + "   correct")
    for c in names:
        row = conf[idx[c]]
        tot = row.sum()
        acc = f"{100 * row[idx[c]] / tot:5.1f} %" if tot else "   - "
        print(f"{c:20s}" + "".join(f"{v:9d}" for v in row) + f"   {acc} of {tot}")
    correct = int(np.trace(conf))
    print(f"\noverall correct cause: {correct}/{len(results)} = {100 * correct / len(results):.1f} %")
    nn = conf[idx["none"]].sum()
    fa = nn - conf[idx["none"], idx["none"]]
    print(f"false-alarm rate (a cause named on no-effect data): {fa}/{nn}"
          + (f" = {100 * fa / nn:.1f} %" if nn else ""))
    missed = sum(conf[idx[c], idx["none"]] for c in names if c != "none")
    print(f"missed effects (named none): {missed}/{len(results) - nn}")

    print("\nestimate errors (correctly named cases): median |error|, max |error|, within tolerance")
    per: dict[tuple[str, str], list] = {}
    for r in results:
        for key, (err, tol) in r["errors"].items():
            per.setdefault((r["true"], key), []).append((err, tol))
    for (cause, key), vals in sorted(per.items()):
        e = np.array([v[0] for v in vals])
        ok = sum(v[0] <= v[1] for v in vals)
        print(f"  {cause:20s} {key:11s} median {np.median(e):.4g}  max {np.max(e):.4g}  within {ok}/{len(vals)}")

    el = np.array([r["elapsed"] for r in results])
    print(f"\ntime per diagnosis (60 s record, {args.jobs} worker processes on a shared machine): median "
          f"{np.median(el):.2f} s, 90th percentile {np.quantile(el, 0.9):.2f} s, max {np.max(el):.2f} s; "
          f"total wall {wall:.1f} s")
    if args.quiet:
        quiet_times(seeds[:args.quiet])
    wrong = [r for r in results if r["true"] != r["named"]]
    if wrong:
        print("\nmisdiagnosed cases (seed: loop, hidden -> named, truth):")
        for r in wrong[:30]:
            truth = {k: round(v, 4) for k, v in r["truth"].items()}
            print(f"  {r['seed']}: {r['loop']}, {r['true']} -> {r['named']} {truth}")


def quiet_times(seeds: list[int]) -> None:
    """Single-process figures: the pool is closed, one diagnosis at a time (others may still share the host)."""
    from canloop.analysis.diagnose import diagnose
    from canloop.analysis.diagnose_cases import draw_case
    from canloop.plant import paper_plant

    records = [_record(draw_case(s), f"case{s}") for s in seeds]
    diagnose(records[0], paper_plant(), control_gain=False)  # first call pays for lazy imports
    el = []
    for rec in records:
        t0 = time.perf_counter()
        diagnose(rec, paper_plant(), control_gain=False)
        el.append(time.perf_counter() - t0)
    el = np.array(el)
    print(f"single process, one at a time ({len(el)} of the cases): median {np.median(el):.3f} s, "
          f"90th percentile {np.quantile(el, 0.9):.3f} s, max {np.max(el):.3f} s")
    case = draw_case(13, "fractional_delay", "closed")
    t0 = time.perf_counter()
    rep, _ = diagnose(_record(case, "fd13"), paper_plant(), control_gain=True)
    print(f"with the control gain (10 loop simulations), closed-loop fractional delay: "
          f"{time.perf_counter() - t0:.3f} s (named {rep['cause']})")


if __name__ == "__main__":
    main()
