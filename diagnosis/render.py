"""The diagnosis in words: the text ``canloop diagnose`` prints without ``--json``.

Contract: :func:`render` reads the report dict of :func:`.diagnose.diagnose` only (never the data), one line per
finding, estimates with their 95 % intervals.

May import: :mod:`.residuals` (the level a residual is called not white at). Imported by: :mod:`.diagnose`.
"""

from __future__ import annotations

from .residuals import WHITE_P


def nominal_model_text() -> str:
    return "nominal plant, u(k) held from t_k"



#: the estimates that are delays: printed in ms, as every command prints delays (the JSON keeps seconds)
DELAY_ESTIMATES = {"delay_s": "delay", "mean_s": "mean", "std_s": "std"}


def estimate_text(key: str, value, lo_hi=None) -> str:
    """One estimate as a person reads it: ``gain_ratio = 0.9828 [0.9473, 1.018]``, a delay in ms with its unit
    (``mean = 176.6 ms [160.4, 192.7]``); ``lo_hi`` its 95 % interval, or None."""
    def num(v):
        return "-" if v is None else format(v * scale, ".4g")

    name, scale, unit = (DELAY_ESTIMATES[key], 1e3, " ms") if key in DELAY_ESTIMATES else (key, 1.0, "")
    interval = f" [{num(lo_hi[0])}, {num(lo_hi[1])}]" if lo_hi is not None and None not in lo_hi else ""
    return f"{name} = {num(value)}{unit}{interval}"


def _fmt_est(est: dict, iv: dict) -> str:
    return ", ".join(estimate_text(k, v, iv.get(k)) for k, v in est.items())


def render(rep: dict) -> str:
    inp, nom, ev = rep["input"], rep["nominal"], rep["nominal"]["residual"]
    sig = rep["selection"]["significance"]
    lines = [
        f"canloop diagnose {rep['source']}: {inp['samples']} samples, h = {inp['h_s'] * 1e3:.4g} ms, "
        f"{inp['duration_s']:.1f} s, {'closed' if inp['closed_loop'] else 'open (no reference)'} loop, "
        + ("t_act used" if inp["t_act_used"] else "no t_act (delays inferred from y and u)"),
        "",
        f"Nominal simulation ({nom['model']}): fit {nom['fit_pct']:.1f} %, residual RMS {ev['rms']:.4g}",
    ]
    ac, cc, vi = ev["autocorrelation"], ev["cross_correlation_u"], ev["vs_input_changes"]
    lines.append(f"  residual autocorrelation: {ac['outside']}/{len(ac['lags'])} lags beyond the 99 % bound "
                 f"+-{ac['bound_99']:.3f}; Ljung-Box p = {ac['p_white']:.2g}"
                 + (" (not white)" if ac["p_white"] < WHITE_P else " (white)"))
    lines.append(f"  cross-correlation with u: {cc['outside']}/{len(cc['lags'])} lags beyond the 99 % bound "
                 f"+-{cc['bound_99']:.3f}")
    if vi["ratio"] is not None:
        lines.append(f"  residual RMS after large input changes / after small ones: {vi['ratio']:.2f}")
    if ev["where"]:
        where = "; ".join(f"{w['from_s']:.1f}-{w['to_s']:.1f} s (|e| up to {w['max_abs_residual']:.3g})"
                          for w in ev["where"][:3])
        lines.append(f"  wrong most at: {where}")
    lines.append("")
    if rep["cause"] == "none":
        lines.append("Cause: none - the nominal model explains the data to within its noise"
                     + (", or what it misses is negligible (minor, below)" if rep["minor"] else ""))
    else:
        if len(rep["causes"]) == 1:
            r = rep["causes"][0]
            lines.append(f"Cause: {r['cause']}: {_fmt_est(r['estimate'], r['interval'])} (95 % intervals; held-out "
                         f"gain {r['gain']:+.2f} fit points)")
        else:
            lines.append("Causes, in order of their held-out gain (estimates with 95 % intervals):")
            for r in rep["causes"]:
                lines.append(f"  {r['cause']:20s} {_fmt_est(r['estimate'], r['interval'])}  "
                             f"(gain {r['gain']:+.2f} fit points)")
    for r in rep["minor"]:
        lines.append(f"  minor: {r['cause']:13s} {_fmt_est(r['estimate'], r['interval'])}: {r['why']}")
    alt = rep.get("alternative")
    if alt:
        lines.append(f"  as well explained by: {' + '.join(alt['causes'])} ("
                     + "; ".join(f"{c}: {_fmt_est(alt['estimates'][c], alt['intervals'][c])}" for c in alt["causes"])
                     + f"; held-out fit {alt['heldout_fit_pct']:.2f} %): {alt['why']}")
    lines.extend(_loop_ise_lines(rep))
    lines.append(f"Extended model: {rep['extended']['model']}")
    if rep["extended"].get("estimated_with"):
        lines.append(f"  estimates from the model that also holds the minor {' and '.join(rep['extended']['estimated_with'])}"
                     " (detectable: leaving it out would bias them)")
    for note in rep["extended"]["notes"]:
        lines.append(f"  {note}")
    lines.append("")
    lines.append(f"Ranking, each cause alone (delta BIC = BIC nominal - BIC extension; detectable above "
                 f"{rep['selection']['margin']:g}; named when the held-out fit gains >= {sig['fit_gain_min_points']:g} "
                 f"point or the ISE changes by >= {sig['ise_change_min_pct']:g} %):")
    for r in rep["ranking"]:
        dbic = r["delta_bic"]
        tag = "structural" if r["structural"] else (f"{dbic:9.1f}" if dbic is not None else "      n/a")
        if r.get("at_sigma_bound"):
            tag += " (std at its bound sqrt(mean (h - mean)): delays of 0 or h, no candidate alone)"
        hold = f", held-out fit {r['heldout_fit_pct']:.1f} %" if r.get("heldout_fit_pct") is not None else ""
        lines.append(f"  {r['cause']:20s} {tag:>10s}  fit {r['fit_pct']:.1f} %{hold}  "
                     f"({_fmt_est(r['estimate'], r['interval'])})")
    for c, why in rep["excluded"].items():
        lines.append(f"  {c:20s} {why}")
    g = rep["gain"]["prediction"]
    lines.append("")
    lines.append(f"Gain on held-out data ({g['method']}):")
    lines.append(f"  simulation fit   nominal {g['nominal']['fit_pct']:.2f} %  "
                 f"extended {g['extended']['fit_pct']:.2f} %"
                 f"  ({g['fit_pct_gain']:+.2f} points)")
    lines.append(f"  one-step RMS     nominal {g['nominal']['one_step_rms']:.4g}  extended "
                 f"{g['extended']['one_step_rms']:.4g}  (x {g['one_step_rms_ratio']:.3f})")
    for c, o in (rep["gain"].get("over_single") or {}).items():
        lines.append(f"  over {c} alone: its held-out fit {o['single_heldout_fit_pct']:.2f} %, the extended model "
                     f"{o['fit_pct_gain']:+.2f} points")
    for note in rep["notes"]:
        lines.append(f"note: {note}")
    if rep.get("plots"):
        lines.append(f"plots: {', '.join(rep['plots'])}")
    if rep.get("html"):
        lines.append(f"report: {rep['html']}")
    return "\n".join(lines)


def _direction_text(d: dict) -> str:
    if d.get("diverges") or d["change_pct"] in (None, float("inf")):
        return f"ISE {d['ise_without']:.4g} -> diverges"
    lo, hi = d["interval_pct"]
    hi_text = "diverges" if hi is None or hi == float("inf") else f"{hi:+.3g}"
    se = f", seeds' se {d['seed_se_pct']:.2g}" if d.get("seed_se_pct") is not None else ""
    return (f"ISE {d['ise_without']:.4g} -> {d['ise_with']:.4g} ({d['change_pct']:+.3g} % [{lo:+.3g}, {hi_text}], "
            f"{d['seeds']} seed{'s' if d['seeds'] > 1 else ''}{se})")


def _loop_ise_lines(rep: dict) -> list[str]:
    """What every named and minor cause does to the loop: both directions with their intervals."""
    entries = [r for r in rep["causes"] + rep["minor"] if r.get("loop_ise") is not None]
    if not entries:
        return []
    li = rep.get("loop_ise") or {}
    lines = [f"What each cause does to the loop (the ISE with it against without, the 95 % range from its estimate's "
             f"interval; {li.get('experiment', 'the record experiment')}):"]
    for r in entries:
        e = r["loop_ise"]
        if not e.get("available"):
            lines.append(f"  {r['cause']:20s} not computed: {e['reason']}")
            continue
        beside = " + ".join(e["beside"]) or "nothing"
        lines.append(f"  {r['cause']:20s} added to the nominal loop: {_direction_text(e['adding'])}")
        lines.append(f"  {'':20s} removed from the explanation (beside {beside}): {_direction_text(e['removing'])}")
    return lines
