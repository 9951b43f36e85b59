"""canloop table: the paper's tables over many seeds, beside the published values; --sensitivity."""

from __future__ import annotations

from ._common import (add_loop_argument, add_reading_arguments, loop_experiment_fields, plots_dir, positive_int,
                      print_json)

HELP = "reproduce the paper's tables (delay statistics; ISE and improvement) over N seeds, with 95-percent intervals"


def add_arguments(p) -> None:
    p.add_argument("--seeds", type=positive_int, default=30, help="seeds per delay sequence (default 30)")
    add_loop_argument(p)
    add_reading_arguments(p)
    p.add_argument("--sensitivity", action="store_true", help="also vary the paper's unstated choices one at a time")
    p.add_argument("--sensitivity-seeds", type=positive_int, default=10, help="seeds per run in --sensitivity")
    p.add_argument("--workers", type=positive_int, help="processes on this machine (default: all cores, or this "
                   "process when the work is under 0.7 s of CPU; 1: this process)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on this Dask cluster; 'local': a local "
                   "Dask cluster (as canloop sweep does)")
    p.add_argument("--compensators", action="store_true",
                   help="instead of the paper's tables, the comparison of models 1 and 2 with the buffered, "
                        "measured and lqg compensators, each run's ISE beside the analytic E[ISE] of the controller "
                        "it converged to (canloop cost); with --json the paper's rows are in the document too")
    p.add_argument("--no-cost", action="store_true", help="with --compensators: the ISE only, no analytic cost")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plots", metavar="DIR", help="write figures like the paper's 2-7 as PNG into DIR")


def _fmt_ci(lo_hi) -> str:
    return f"[{lo_hi[0]:.2f}, {lo_hi[1]:.2f}]"


def run(args) -> int:
    from canloop.progress import TerminalProgress
    from canloop.config.experiment import ExperimentConfig
    from canloop.sim.tables import paper_table, sensitivity_table

    base = ExperimentConfig(**loop_experiment_fields(args))
    out = plots_dir(args.plots)  # after the inputs are checked: a mistake leaves no empty folder behind
    with TerminalProgress() as progress:  # on stderr, and only when it is a terminal
        if args.compensators and not args.json:  # only the compensators' table is printed
            doc = {"seeds": args.seeds}
        else:
            doc = paper_table(args.seeds, base, workers=args.workers, scheduler=args.scheduler, progress=progress)
        if args.sensitivity:
            doc["sensitivity"] = sensitivity_table(args.sensitivity_seeds, base, workers=args.workers,
                                                   scheduler=args.scheduler, progress=progress)
    if args.compensators:
        from canloop.sim.comparison import compensator_table

        doc["compensators"] = compensator_table(args.seeds, base, cost=not args.no_cost, workers=args.workers)
    if out is not None:
        from canloop.analysis.figures import plot_paper_figures

        doc["plots"] = [str(p) for p in plot_paper_figures(out, base)]
    if args.json:
        print_json(doc)
        return 0
    print(render_tables(doc))
    for p in doc.get("plots", []):
        print(f"wrote {p}")
    return 0


def render_tables(doc: dict) -> str:
    """The tables ``doc`` holds as text: the paper's two (when ``rows`` is there), the compensators' comparison,
    the sensitivity, each once."""
    lines = []
    if "rows" in doc:
        lines += _paper_tables(doc)
    if doc.get("compensators"):
        from canloop.sim.comparison import render

        lines += ["", render(doc["compensators"])] if lines else [render(doc["compensators"])]
    sensitivity = _sensitivity_lines(doc)
    lines += sensitivity if lines else sensitivity[1:]
    return "\n".join(lines)


def _paper_tables(doc: dict) -> list[str]:
    lines = []
    lines.append(f"Delay statistics (actual sampling-to-actuation delay; paper's first Table 1), {doc['seeds']} seeds")
    lines.append(f"{'delay':8} {'mean ms':>8} {'paper':>6}   {'std ms':>6} {'paper':>6}")
    for r in doc["rows"]:
        p = r["paper"]
        pm = f"{p['mean_ms']:6.0f}" if p["mean_ms"] is not None else "     -"
        ps = f"{p['std_s'] * 1e3:6.0f}" if p["std_s"] is not None else "     -"  # Table 1 gives 2 decimals of s
        lines.append(f"{r['delay']:8} {r['mean_ms']:8.1f} {pm}   {r['std_s'] * 1e3:6.1f} {ps}")
    lines.append("")
    h_ms = doc.get("h_s", 0.33) * 1e3
    a, b = doc.get("ise_window_s", (13.0, 38.0))
    window = f"{a:g}-{b:g} s"
    lines.append(f"ISE, h = {h_ms:g} ms ({doc['ise_definition']} error, {window}; paper's second Table 1), "
                 "mean [95 % CI]")
    lines.append(
        f"{'delay':8} {'ISE mod. 1':>22} {'paper':>6} {'ISE mod. 2':>22} {'paper':>6} {'imp. %':>24} {'paper':>6}"
    )
    for r in doc["rows"]:
        p = r["paper"]
        lines.append(
            f"{r['delay']:8} {r['ise_model1']:7.3f} {_fmt_ci(r['ise_model1_ci95']):>14} {p['ise_model1']:6.2f} "
            f"{r['ise_model2']:7.3f} {_fmt_ci(r['ise_model2_ci95']):>14} {p['ise_model2']:6.2f} "
            f"{r['improvement_pct']:7.1f} {_fmt_ci(r['improvement_pct_ci95']):>16} {p['improvement_pct']:6.1f}"
        )
    lines.append("")
    n = doc.get("plant_order", 2)
    names = ", ".join(f"a{i}" for i in range(1, n + 1))
    width = 9 * n
    lines.append(f"Identification (window {window}): one-step prediction error RMS; bias of {names} and B(1) vs "
                 "eq. 10")
    lines.append(
        f"{'delay':8} {'PE mod. 1':>10} {'PE mod. 2':>10} {'a bias mod. 1':>{width}} {'a bias mod. 2':>{width}} "
        f"{'B(1) bias 1':>12} {'B(1) bias 2':>12}"
    )
    for r in doc["rows"]:
        i1, i2 = r["identification"]["model1"], r["identification"]["model2"]
        a1 = " ".join(f"{v:+8.4f}" for v in i1["a_bias"])
        a2 = " ".join(f"{v:+8.4f}" for v in i2["a_bias"])
        lines.append(
            f"{r['delay']:8} {i1['prediction_error_rms']['mean']:10.4f} {i2['prediction_error_rms']['mean']:10.4f} "
            f"{a1:>{width}} {a2:>{width}} {i1['b_sum_bias']:+12.4f} {i2['b_sum_bias']:+12.4f}"
        )
    return lines


def _sensitivity_lines(doc: dict) -> list[str]:
    lines = []
    sens = doc.get("sensitivity")
    if sens:
        lines.append("")
        lines.append(f"Sensitivity to the paper's unstated choices ({sens['seeds']} seeds; improvement % of model 2)")
        head = f"{'variant':46} {'ref 1':>6} {'ref 2':>6}"
        for d in sens["delays"]:
            head += f" {d + ' 1':>9} {d + ' 2':>9} {'imp %':>7}"
        lines.append(head)
        for v in sens["variants"]:
            line = f"{v['variant'][:46]:46} {v['ise_ref_model1']:6.2f} {v['ise_ref_model2']:6.2f}"
            for d in sens["delays"]:
                e = v["delays"][d]
                line += f" {e['ise_model1']:9.3f} {e['ise_model2']:9.3f} {e['improvement_pct']:7.1f}"
            lines.append(line)
    return lines
