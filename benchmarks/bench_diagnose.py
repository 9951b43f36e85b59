"""Benchmark of ``canloop diagnose`` on random hidden-effect cases (prints figures, asserts nothing).

Four sets, all blind (no t_act), measurement noise std in [0.005, 0.02] unless said, h = 0.33 s:

- ``--cases``: one cause drawn at random (or none), a random size from ``canloop.diagnosis.cases.RANGES``, closed or open
  loop at random, 60 s. Confusion matrix (true cause x named cause), false alarms, estimate errors against
  ``canloop.diagnosis.cases.tolerance``, 95 % interval coverage, the named cause's held-out gain.
- ``--pairs``: two causes (``canloop.diagnosis.cases.PAIRS``, drawn at random) of random sizes, 60 s: both named, each
  estimate within tolerance, coverage, what was named instead.
- ``--minor``: no cause, one negligible effect (``canloop.diagnosis.cases.MINOR_RANGES``: a computation delay of 1-3 ms,
  a gain 1 +- 0.2-0.5 %, a bias of 0.001-0.003, a quantizer finer than the noise) with noise std 0.0005-0.002 so
  that it is detectable: the right answer is ``none``; how often the effect is reported under ``minor``.
- ``--short``: a fractional delay in 40 s of closed loop (two large reference changes): the blind mean within
  0.12 h, and the 95 % interval's coverage of the truth (``--plots DIR`` draws the intervals against the truth).

- ``--loops`` (default first_order_lag,third_order_lag), ``--loop-cases`` (20): single causes drawn as in
  ``--cases`` on each of those shipped loops (its plant, period and design; diagnosed with that loop, as
  ``canloop diagnose --loop loops/NAME.toml`` does).

Singles and pairs also count the spurious extras: records with a cause named that they do not hold (the stated
blind limit, a varying delay read as a constant delay with lost updates or the reverse, not counted). Pairs also
count the records whose pair is reported as the equally good explanation beside the named one (``alternative``).

Every diagnosis runs as the command line's does, with every cause's ISE change (its loop simulations included in
the time). Then the wall and CPU time per diagnosis (on a machine others share, the CPU time is the figure that
does not depend on them), with the worker pool closed the quiet single-process time of ``--quiet`` single-cause
cases, and ``--cli`` (10) 40 s single and pair records timed through ``canloop diagnose FILE.csv --json`` as a
user runs it, a new process each (start-up included), with its fits shared among the machine's cores (the
default) and again with ``--workers 1``, beside the same records' CPU in this process (imports done),
and the start-up by phase (numpy, scipy, canloop's modules, cantools and the DBC, the run) as run here and with
canloop's bytecode cached.

    .venv/bin/python benchmarks/bench_diagnose.py [--cases 200] [--pairs 100] [--minor 40] [--short 30]
        [--loops first_order_lag,third_order_lag] [--loop-cases 20] [--cli 10]
        [--seed 0] [--jobs 2] [--quiet 20] [--plots DIR] [--quick]

--quick: one case of each set and loop, one timed again, one record of each kind through the command, without the
control-gain run (the suite's check that the benchmark runs).
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

H = 0.33


def _record(case, name: str):
    from canloop.diagnosis.data import MeasuredRecord

    return MeasuredRecord(name, case.t, case.y, case.u, case.r, None, float(np.median(np.diff(case.t))), "csv")


def _loop(name: str):
    from pathlib import Path

    from canloop.config.loop import read_loop

    return read_loop(Path(__file__).resolve().parent.parent / "loops" / f"{name}.toml")


def _draw(kind: str, seed: int):
    from canloop.diagnosis import cases

    if kind.startswith("single@"):  # a single cause on another shipped loop
        return cases.draw_case(seed, plant_loop=_loop(kind.partition("@")[2]))
    if kind == "single":
        return cases.draw_case(seed)
    if kind == "pair":
        return cases.draw_pair_case(seed)
    if kind == "minor":
        return cases.draw_minor_case(seed)
    return cases.draw_case(seed, "fractional_delay", "closed", duration_s=40.0)


def one(job: tuple[str, int]) -> dict:
    from canloop.diagnosis.diagnose import diagnose
    from canloop.diagnosis.cases import tolerance
    from canloop.plant import paper_plant

    kind, seed = job
    case = _draw(kind, seed)
    rec = _record(case, f"{kind}{seed}")
    plant, fields = paper_plant(), None
    if kind.startswith("single@"):  # as `canloop diagnose --loop loops/NAME.toml` does
        lp = _loop(kind.partition("@")[2])
        plant, fields = lp.plant, {k: v for k, v in lp.fields().items() if k not in ("plant", "h")}
    t0, c0 = time.perf_counter(), time.process_time()
    rep, _ = diagnose(rec, plant, loop=fields)  # as the command line does: with every cause's ISE change
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    named = [r["cause"] for r in rep["causes"]]
    found = {r["cause"]: r for r in rep["causes"]}
    checks = []  # (cause, key, |error|, tolerance, covered, interval width)
    for c, truth in case.truths.items():
        if c not in found:
            continue
        for key, true in truth.items():
            est = found[c]["estimate"][key]
            lo, hi = found[c]["interval"][key]
            checks.append((c, key, abs(est - true), tolerance(c, key, truth, H), lo <= true <= hi, hi - lo,
                           true, est, lo, hi))
    minor = [m["cause"] for m in rep["minor"]]
    ise = {r["cause"]: r.get("ise_change_pct") for r in rep["causes"] + rep["minor"]}
    return {"kind": kind, "seed": seed, "causes": case.causes, "loop": case.loop, "named": named,
            "cause": rep["cause"], "checks": checks, "elapsed": elapsed, "cpu": cpu, "truths": case.truths,
            "minor_effect": case.minor, "minor": minor, "minor_reports": rep["minor"],
            "gains": {r["cause"]: r["gain"] for r in rep["causes"]}, "ise": ise,
            "alternative": (rep.get("alternative") or {}).get("causes"), "excluded": sorted(rep["excluded"])}


def _estimates_table(results: list[dict], title: str) -> None:
    per: dict[tuple[str, str], list] = {}
    for r in results:
        for c, key, err, tol, cov, width, *_ in r["checks"]:
            per.setdefault((c, key), []).append((err, tol, cov, width))
    print(f"\n{title}: median |error|, max |error|, within tolerance, 95 % interval covers the truth, median width")
    tot_cov = tot = 0
    for (cause, key), vals in sorted(per.items()):
        e = np.array([v[0] for v in vals])
        ok = sum(v[0] <= v[1] for v in vals)
        cov = sum(v[2] for v in vals)
        tot_cov += cov
        tot += len(vals)
        print(f"  {cause:20s} {key:11s} median {np.median(e):.4g}  max {np.max(e):.4g}  within {ok}/{len(vals)}  "
              f"covered {cov}/{len(vals)}  width {np.median([v[3] for v in vals]):.3g}")
    if tot:
        print(f"  all estimates: interval covers the truth in {tot_cov}/{tot} = {100 * tot_cov / tot:.1f} %")


def spurious(r: dict) -> list[str]:
    """The causes named that the record does not hold (a constant delay for a varying one's mean, or a varying
    delay for lost updates, the stated blind limit, is not counted)."""
    hidden = set(r["causes"])
    limit = set()
    if "fractional_delay" in hidden:
        limit |= {"constant_delay", "packet_loss"}
    if "packet_loss" in hidden:
        limit |= {"fractional_delay", "constant_delay"}
    return [c for c in r["named"] if c not in hidden and c not in limit]


def spurious_line(results: list[dict]) -> str:
    extra = [r for r in results if spurious(r)]
    causes: dict[str, int] = {}
    for r in extra:
        for c in spurious(r):
            causes[c] = causes.get(c, 0) + 1
    return (f"spurious extras (a cause named that the record does not hold): {len(extra)} records, "
            f"{sum(causes.values())} causes" + (f" ({', '.join(f'{c} {n}' for c, n in sorted(causes.items()))})"
                                                if causes else ""))


def report_singles(results: list[dict], title: str = "single causes") -> None:
    from canloop.diagnosis.cases import CAUSES_ALL

    names = list(CAUSES_ALL)
    idx = {c: i for i, c in enumerate(names)}
    conf = np.zeros((len(names), len(names)), int)
    for r in results:
        conf[idx[r["causes"][0] if r["causes"] else "none"], idx[r["cause"]]] += 1
    short = {c: c[:8] for c in names}
    print(f"\n== {title}: {len(results)} cases, blind (no t_act), 60 s records, noise std 0.005-0.02")
    print("confusion matrix (rows: hidden cause, columns: named cause, the first of `causes`)")
    print(" " * 20 + "".join(f"{short[c]:>9s}" for c in names) + "   correct")
    for c in names:
        row = conf[idx[c]]
        tot = row.sum()
        acc = f"{100 * row[idx[c]] / tot:5.1f} %" if tot else "   - "
        print(f"{c:20s}" + "".join(f"{v:9d}" for v in row) + f"   {acc} of {tot}")
    correct = int(np.trace(conf))
    print(f"overall correct cause: {correct}/{len(results)} = {100 * correct / len(results):.1f} %")
    unseen = [r for r in results if r["causes"] and r["causes"][0] in r["excluded"]]
    if unseen:
        print(f"  of the misses, reported not identifiable on the record's plant (under excluded): {len(unseen)}")
    nn = conf[idx["none"]].sum()
    fa = nn - conf[idx["none"], idx["none"]]
    print(f"false alarms (a cause named on no-effect data): {fa}/{nn}")
    extra = sum(1 for r in results if r["causes"] and len(r["named"]) > 1)
    print(f"a second cause named besides a single one: {extra}/{len(results) - nn}")
    print(spurious_line(results))
    gains = [r["gains"][r["causes"][0]] for r in results if r["causes"] and r["cause"] == r["causes"][0]
             and r["causes"][0] != "quantization"]
    if gains:
        print(f"held-out fit gain of the named cause (points): min {min(gains):.2f}, 10th percentile "
              f"{np.quantile(gains, 0.1):.2f}, median {np.median(gains):.2f}")
    _estimates_table([r for r in results if r["causes"] and r["cause"] == r["causes"][0]], "estimates")
    wrong = [r for r in results if (r["causes"][0] if r["causes"] else "none") != r["cause"]]
    for r in wrong[:20]:
        truth = {c: {k: round(v, 4) for k, v in t.items()} for c, t in r["truths"].items()}
        said = " (reported not identifiable)" if r["causes"] and r["causes"][0] in r["excluded"] else ""
        print(f"  missed {r['seed']}: {r['loop']}, {r['causes'] or 'none'} -> {r['named'] or 'none'} {truth}{said}")


def report_pairs(results: list[dict]) -> None:
    print(f"\n== pairs: {len(results)} cases, two causes drawn at random, blind, 60 s")
    both = [r for r in results if set(r["named"]) == set(r["causes"])]
    superset = [r for r in results if set(r["causes"]) < set(r["named"])]
    one = [r for r in results if len(set(r["named"]) & set(r["causes"])) == 1 and r not in superset]
    first_ok = sum(1 for r in results if r["cause"] in r["causes"])
    print(spurious_line(results))
    print(f"both named, nothing else: {len(both)}/{len(results)} = {100 * len(both) / len(results):.1f} %; both and a "
          f"third: {len(superset)}; one of the two: {len(one)}; neither: "
          f"{len(results) - len(both) - len(superset) - len(one)}; first named is one of the two: {first_ok}")
    pair = {"fractional_delay", "packet_loss"}
    limit = [r for r in results if set(r["causes"]) == pair and r not in both
             and ((len(r["named"]) == 1 and set(r["named"]) < pair) or set(r["named"]) == {"packet_loss",
                                                                                            "constant_delay"})]
    alt = [r for r in results if r not in both and r.get("alternative")
           and set(r["alternative"]) == set(r["causes"])]
    print(f"  not named, but reported as the equally good explanation beside the named one: {len(alt)}; both named "
          f"or reported so: {len(both) + len(alt)}/{len(results)}")
    print(f"  a varying delay with lost updates, blind (the stated limit: one of the two, or the losses with the "
          f"delay's mean as constant_delay): {len(limit)} of {sum(set(r['causes']) == pair for r in results)}; "
          f"exactly or by that limit: {len(both) + len(limit)}/{len(results)}")
    loops = {lp: [r for r in results if r["loop"] == lp] for lp in ("closed", "open")}
    print("  by loop: " + ", ".join(f"{lp} {sum(set(r['named']) == set(r['causes']) for r in rs)}/{len(rs)}"
                                    for lp, rs in loops.items()))
    per_cause: dict[str, list[int]] = {}
    for r in results:
        for c in r["causes"]:
            per_cause.setdefault(c, [0, 0])
            per_cause[c][1] += 1
            per_cause[c][0] += c in r["named"]
    print("  each cause named when it is one of a pair: " +
          ", ".join(f"{c} {a}/{b}" for c, (a, b) in sorted(per_cause.items())))
    _estimates_table(results, "estimates of the causes named right")
    wrong = [r for r in results if set(r["named"]) != set(r["causes"])]
    if wrong:
        print("  not exactly the pair (seed: loop, hidden -> named, truth):")
    for r in wrong[:40]:
        truth = {c: {k: round(v, 4) for k, v in t.items()} for c, t in r["truths"].items()}
        print(f"    {r['seed']}: {r['loop']}, {'+'.join(r['causes'])} -> {'+'.join(r['named']) or 'none'} {truth}")


def report_minor(results: list[dict]) -> None:
    print(f"\n== none with a minor effect: {len(results)} cases (noise std 0.0005-0.002), the right answer is none")
    fa = [r for r in results if r["named"]]
    print(f"false alarms (a cause named): {len(fa)}/{len(results)}")
    kinds: dict[str, list] = {}
    for r in results:
        kinds.setdefault(r["minor_effect"]["effect"], []).append(r)
    expect = {"computation_delay": ("constant_delay", "fractional_delay"), "gain": ("gain_mismatch",),
              "bias": ("sensor_bias",), "quantization": ("quantization",)}
    for eff, rs in sorted(kinds.items()):
        reported = [r for r in rs if any(m in expect[eff] for m in r["minor"])]
        line = f"  {eff:18s} {len(rs):3d} cases: none {sum(not r['named'] for r in rs)}, the effect under minor " \
               f"{len(reported)}"
        gains = [m["gain"] for r in rs for m in r["minor_reports"] if m["cause"] in expect[eff]]
        if gains:
            line += f" (held-out fit gain max {max(gains):.3f} points)"
        ises = [abs(m["ise_change_pct"]) for r in rs for m in r["minor_reports"]
                if m["cause"] in expect[eff] and m.get("ise_change_pct") is not None]
        if ises:
            line += f"; |ISE change| max {max(ises):.3f} %"
        if eff == "computation_delay" and reported:
            errs = []
            for r in reported:
                m = next(m for m in r["minor_reports"] if m["cause"] in expect[eff])
                key = "delay_s" if m["cause"] == "constant_delay" else "mean_s"
                errs.append(abs(m["estimate"][key] - r["minor_effect"]["delay_s"]))
            line += f"; delay estimate |error| median {np.median(errs) * 1e3:.2f} ms, max {max(errs) * 1e3:.2f} ms"
        print(line)
    for r in fa[:20]:
        print(f"    false alarm {r['seed']}: {r['loop']}, {r['minor_effect']} -> {r['named']}")


def report_short(results: list[dict], plots: str | None) -> None:
    print(f"\n== fractional delay, 40 s closed loop (two large reference changes): {len(results)} cases")
    named = [r for r in results if r["cause"] == "fractional_delay"]
    print(f"named fractional_delay: {len(named)}/{len(results)}; named instead: "
          + ", ".join(sorted({'+'.join(r['named']) or 'none' for r in results if r not in named})))
    rows = [ch for r in named for ch in r["checks"] if ch[1] == "mean_s"]
    if rows:
        within = sum(ch[2] <= 0.12 * H for ch in rows)
        cov = sum(ch[4] for ch in rows)
        print(f"mean within 0.12 h: {within}/{len(rows)}; 95 % interval covers the truth: {cov}/{len(rows)} "
              f"= {100 * cov / len(rows):.0f} %; median width {np.median([ch[5] for ch in rows]) / H:.2f} h, "
              f"median |error| {np.median([ch[2] for ch in rows]) / H:.3f} h")
    if plots and rows:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from pathlib import Path

        Path(plots).mkdir(parents=True, exist_ok=True)
        order = sorted(range(len(rows)), key=lambda i: rows[i][6])
        fig, ax = plt.subplots(figsize=(9, 4.5))
        for j, i in enumerate(order):
            _, _, _, _, cov, _, true, est, lo, hi = rows[i]
            ax.plot([j, j], [lo / H, hi / H], color="tab:blue" if cov else "tab:red", lw=2)
            ax.plot(j, est / H, "o", color="tab:blue" if cov else "tab:red", ms=4)
            ax.plot(j, true / H, "k_", ms=10, mew=2)
        ax.set_xlabel("case (sorted by the true mean delay)")
        ax.set_ylabel("mean delay / h")
        ax.set_title("40 s closed-loop records: blind estimate and 95 % interval (red: misses), truth (black)")
        ax.xaxis.get_major_locator().set_params(integer=True)
        fig.tight_layout()
        path = Path(plots) / "bench_short_delay_intervals.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        print(f"figure: {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=200)
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--minor", type=int, default=40)
    ap.add_argument("--short", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--quiet", type=int, default=20, help="cases timed again one at a time in this process")
    ap.add_argument("--plots", metavar="DIR", help="write the short-record interval figure to DIR")
    ap.add_argument("--quick", action="store_true",
                    help="one case of each set, one timed again, no control-gain run: the suite's check that this runs")
    ap.add_argument("--loops", default="first_order_lag,third_order_lag",
                    help="shipped loops (loops/NAME.toml) the single causes also run on")
    ap.add_argument("--loop-cases", type=int, default=20, help="single-cause cases on each of --loops")
    ap.add_argument("--cli", type=int, default=10,
                    help="40 s single and pair records (this many of each) timed through `canloop diagnose`, start-up "
                         "included")
    args = ap.parse_args()
    if args.quick:
        args.cases = args.pairs = args.minor = args.short = args.quiet = args.loop_cases = args.cli = 1
    base = args.seed * 100_000
    jobs = ([("single", base + 1000 + i) for i in range(args.cases)]
            + [("pair", base + 20_000 + i) for i in range(args.pairs)]
            + [("minor", base + 40_000 + i) for i in range(args.minor)]
            + [("short", base + 60_000 + i) for i in range(args.short)]
            + [(f"single@{name}", base + 80_000 + 1000 * j + i) for j, name in enumerate(filter(None,
                                                                                     args.loops.split(",")))
               for i in range(args.loop_cases)])
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.jobs) as pool:
        results = list(pool.map(one, jobs, chunksize=2))
    wall = time.perf_counter() - t0
    kinds = ["single", "pair", "minor", "short"] + sorted({r["kind"] for r in results if "@" in r["kind"]})
    by = {k: [r for r in results if r["kind"] == k] for k in kinds}
    if by["single"]:
        report_singles(by["single"])
    if by["pair"]:
        report_pairs(by["pair"])
    if by["minor"]:
        report_minor(by["minor"])
    if by["short"]:
        report_short(by["short"], args.plots)
    for k in kinds[4:]:
        report_singles(by[k], f"single causes on {k.partition('@')[2]} (loops/{k.partition('@')[2]}.toml)")
    print(f"\ntime per diagnosis ({args.jobs} worker processes on a shared machine; total wall {wall:.1f} s):")
    for k, rs in by.items():
        if rs:
            el = np.array([r["elapsed"] for r in rs])
            cpu = np.array([r["cpu"] for r in rs])
            print(f"  {k:7s} wall median {np.median(el):.2f} s, 90th percentile {np.quantile(el, 0.9):.2f} s, "
                  f"max {np.max(el):.2f} s; CPU median {np.median(cpu):.2f} s, max {np.max(cpu):.2f} s")
    if args.quiet:
        quiet_times([base + 1000 + i for i in range(args.quiet)], control_gain=not args.quick)
    if args.cli:
        cli_times(base + 90_000, args.cli)


def cli_times(first_seed: int, n: int) -> None:
    """`canloop diagnose FILE.csv --json` as a user runs it (a new process: start-up and imports included), one at
    a time, on 40 s records (the paper's experiment length): n single-cause and n pair records."""
    import os
    import resource
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    from bench_sweep import startup_phases  # benchmarks/ is this script's folder: sys.path[0]
    from canloop.diagnosis import cases
    from canloop.diagnosis.data import read_measured
    from canloop.diagnosis.diagnose import diagnose
    from canloop.plant import paper_plant

    exe = Path(sys.executable).with_name("canloop")
    with tempfile.TemporaryDirectory() as tmp:
        rows = {"single": [], "pair": []}
        alone = {"single": [], "pair": []}  # the same with --workers 1: the command's fits in its one process
        inside = {"single": [], "pair": []}  # the same records' diagnosis in this process, its imports done
        paths = {"single": [], "pair": []}
        for i in range(n):
            for kind, case in (("single", cases.draw_case(first_seed + i, duration_s=40.0)),
                               ("pair", cases.draw_pair_case(first_seed + 500 + i, duration_s=40.0))):
                path = os.path.join(tmp, f"{kind}{i}.csv")
                case.write_csv(path)
                paths[kind].append(path)
                for table, extra in ((rows, []), (alone, ["--workers", "1"])):
                    before = resource.getrusage(resource.RUSAGE_CHILDREN)
                    t0 = time.perf_counter()
                    subprocess.run([str(exe), "diagnose", path, "--json", *extra], check=True,
                                   stdout=subprocess.DEVNULL)
                    wall = time.perf_counter() - t0
                    after = resource.getrusage(resource.RUSAGE_CHILDREN)  # the forked processes' CPU too
                    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
                    table[kind].append((wall, cpu))
                if not inside["single"]:
                    diagnose(read_measured(path), paper_plant())  # this process's lazy imports, paid once
                c0 = time.process_time()
                diagnose(read_measured(path), paper_plant())
                inside[kind].append(time.process_time() - c0)
        phases = [("numpy", "import numpy"), ("scipy (linalg, special)", "import scipy.linalg, scipy.special"),
                  ("canloop's modules", "import canloop.cli.app, canloop.diagnosis.diagnose, "
                                        "canloop.diagnosis.selection, canloop.sim.loop, canloop.sim.batch"),
                  ("the DBC's facts (cantools only when the facts file is not this DBC's)",
                   "from canloop.busconf.codec import default_facts; default_facts()")]
        first = ["diagnose", paths["single"][0], "--json"]
        by_phase = startup_phases(phases, first)
        by_phase_cached = startup_phases(phases, first, cached_bytecode=True)
    from canloop.forks import available_cores

    print(f"\n`canloop diagnose` on 40 s records, a new process each (start-up included), one at a time, its fits "
          f"shared among this machine's {available_cores()} cores (the default):")
    for kind, v in rows.items():
        w, c = np.array([x[0] for x in v]), np.array([x[1] for x in v])
        print(f"  {kind:7s} {len(v)} records: wall median {np.median(w):.2f} s, max {np.max(w):.2f} s; CPU median "
              f"{np.median(c):.2f} s, max {np.max(c):.2f} s; under 1 s wall: {int(np.sum(w < 1.0))}/{len(v)}, CPU: "
              f"{int(np.sum(c < 1.0))}/{len(v)} (the forked processes' CPU counted)")
    for kind, v in alone.items():
        w, c = np.array([x[0] for x in v]), np.array([x[1] for x in v])
        w_all = np.array([x[0] for x in rows[kind]])
        print(f"  {kind:7s} with --workers 1: wall median {np.median(w):.2f} s, max {np.max(w):.2f} s; CPU median "
              f"{np.median(c):.2f} s; under 1 s wall: {int(np.sum(w < 1.0))}/{len(v)}; the default's wall over this, "
              f"median of the records' ratios: {np.median(w_all / w):.2f}; the same records in this process (imports "
              f"done): CPU median {np.median(inside[kind]):.2f} s; the command's CPU minus this process's, median "
              f"{np.median(c - np.array(inside[kind])):.2f} s (its start-up and first call, within the load's noise)")
    print(f"  start-up by phase, the first single record in a new process (s): {by_phase}")
    print(f"  the same with canloop's bytecode cached (as a wheel install has it): {by_phase_cached}")


def quiet_times(seeds: list[int], control_gain: bool = True) -> None:
    """Single-process figures: the pool is closed, one diagnosis at a time (others may still share the host)."""
    from canloop.diagnosis.diagnose import diagnose
    from canloop.diagnosis.cases import draw_case
    from canloop.plant import paper_plant

    records = [_record(draw_case(s), f"case{s}") for s in seeds]
    diagnose(records[0], paper_plant(), control_gain=False)  # first call pays for lazy imports
    el = []
    for rec in records:
        t0 = time.perf_counter()
        diagnose(rec, paper_plant(), control_gain=False)
        el.append(time.perf_counter() - t0)
    el = np.array(el)
    print(f"single process, one at a time ({len(el)} single-cause cases): median {np.median(el):.3f} s, "
          f"90th percentile {np.quantile(el, 0.9):.3f} s, max {np.max(el):.3f} s")
    if not control_gain:
        print("with the control gain: not run (--quick)")
        return
    case = draw_case(13, "fractional_delay", "closed")
    t0 = time.perf_counter()
    rep, _ = diagnose(_record(case, "fd13"), paper_plant(), control_gain=True)
    print(f"with the ISE changes (the loop simulations), closed-loop fractional delay: "
          f"{time.perf_counter() - t0:.3f} s (named {rep['cause']})")


if __name__ == "__main__":
    main()
