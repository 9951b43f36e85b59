"""``canloop diagnose``: what the nominal simulation gets wrong in measured data, why, and what fixing it gains.

The seed paper's method made a tool: the paper found that the classical model (model 1, eqs. 7-11) misses the
variable sampling-to-actuation delay, named it, extended the model with a fractional dead time (model 2,
eqs. 12-19) and measured the gain (ISE, Table 1). Here, for any record:

1. Nominal simulation: the nominal plant (eq. 1 or ``--plant``) driven by the recorded u(k), held from t_k, the
   initial state fitted. Residual diagnostics (:mod:`.diagnose_evidence`): NRMSE fit, autocorrelation,
   cross-correlation with u (Ljung's bound), residual after large input changes, and where in time it is wrong.
2. Explanations (:mod:`.diagnose_causes`), each a model extension with fitted parameters. They are compared by
   BIC, -2 log L + k log N with the Gaussian output-error likelihood (the variance-components likelihood for the
   fractional delay), never by the in-sample fit: an extension is named only when its BIC is lower than the
   nominal model's by more than ``BIC_MARGIN`` (10, "very strong" on Kass and Raftery's scale), so that data
   the nominal model explains to within its noise comes back ``none``. Quantization is established by the data's
   structure (every value on one lattice, values repeated) and named when q^2/12 is at least 10 % of the
   residual variance. A varying delay and lost updates both make the input switch late; when both lead, the
   per-sample delay likelihoods decide (:func:`.diagnose_causes.mixing_comparison`): lost updates give delays of
   0 or a full period (a two-point distribution), a fractional delay a continuous one (a Beta distribution on
   [0, h], which needs a log-likelihood ``MIXING_MARGIN`` above the two-point one).
3. The gain, on held-out data: 5-fold blocked cross-validation (contiguous fifths; parameters and initial state
   fitted on four, the fifth predicted), the simulation fit and the one-step prediction error (the ARX predictor
   of eqs. 20-21 around each model) of the nominal against the extended model. For the delay causes also the
   control gain as the paper measured it: the loop simulated (:func:`canloop.sim.loop.simulate`) with the controller
   built on model 1 and on model 2, on the nominal plant with the diagnosed delay, ISE of each (mean of 5 seeds).

When t_act is present it is used: the delays and lost updates are then measured, not inferred, and the delay /
loss explanations simulate the plant with the actual actuation instants.
"""

from __future__ import annotations

HELP = "find where the nominal model is wrong in measured data (CSV or MCAP), name the cause, measure the gain"

BIC_MARGIN = 10.0
MIXING_MARGIN = 2.0  # log-likelihood advantage a continuous delay distribution needs over "0 or a full period"
FOLDS = 5


def add_arguments(parser) -> None:
    parser.add_argument("data", help="CSV with header t,y,u[,r,t_act] (any order) or an MCAP recording")
    parser.add_argument("--plant", metavar="NUM/DEN", help="nominal plant in s, e.g. '1.5/1,0.5,1.5' (default eq. 1)")
    parser.add_argument("--h", type=float, metavar="S", help="sampling period of the nominal model (default: from t)")
    parser.add_argument("--json", action="store_true", help="one JSON document on stdout")
    parser.add_argument("--plots", metavar="DIR", help="write PNG figures (outputs, residual diagnostics) to DIR")
    parser.add_argument("--ignore-t-act", action="store_true", help="do not use the t_act column even if present")
    parser.add_argument("--no-control-gain", action="store_true", help="skip the closed-loop ISE comparison")


def run(args) -> int:
    import json
    import math

    from canloop.errors import InputError
    from canloop.plant import ContinuousPlant, paper_plant

    from .diagnose_data import read_measured

    if args.h is not None and not (math.isfinite(args.h) and args.h > 0):
        raise InputError(f"--h {args.h!r}: must be a number of seconds > 0")
    plant = ContinuousPlant.parse(args.plant) if args.plant else paper_plant()
    record = read_measured(args.data)
    if args.ignore_t_act:
        record.t_act = None
    report, arrays = diagnose(record, plant, args.h, control_gain=not args.no_control_gain)
    if args.plots:
        from .diagnose_plots import write_plots

        report["plots"] = write_plots(args.plots, report, arrays)
    if args.json:
        print(json.dumps(report, indent=1, allow_nan=False, default=_jsonable))
    else:
        print(render(report))
    return 0


def _jsonable(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(type(obj))


def _clean(value):
    """Replace non-finite floats (JSON has none) by None, recursively."""
    import math

    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def diagnose(record, plant, h_override=None, control_gain: bool = True):
    """The whole diagnosis of a :class:`~.diagnose_data.MeasuredRecord`; returns (report dict, arrays).

    Runs with one BLAS thread (:func:`.ident.single_threaded_blas`): its matrices are small, and BLAS threads
    competing for busy cores made it several times slower."""
    from .ident import single_threaded_blas

    with single_threaded_blas():
        return _diagnose(record, plant, h_override, control_gain)


def _diagnose(record, plant, h_override, control_gain):
    import math
    import time

    import numpy as np

    from canloop.errors import InputError

    from . import diagnose_causes as dc
    from .diagnose_evidence import residual_evidence
    from .ident import NominalPlant, nrmse_fit_pct, one_step_prediction

    started = time.perf_counter()
    h = record.h
    notes = []
    if h_override is not None:
        if abs(h_override - record.h) > 0.25 * record.h:
            raise InputError(f"--h {h_override!r} s contradicts the sampling of {record.source} "
                             f"(t spaced {record.h:.6g} s apart)")
        if abs(h_override - record.h) > 1e-6 * record.h:
            notes.append(f"nominal model sampled at --h {h_override:g} s (t is spaced {record.h:.6g} s)")
        h = float(h_override)
    n = record.n
    t_grid = record.t[0] + np.arange(n) * h
    jitter = float(np.max(np.abs(record.t - t_grid)))
    t_act = None
    if record.t_act is not None:
        t_act = t_grid + (record.t_act - record.t)  # the measured delays, on the grid
    nominal_plant = NominalPlant(plant, h, n)
    ctx = dc.Context(nominal_plant, t_grid, record.y, record.u, t_act, nominal_plant.simulate(record.u))

    nominal = dc.fit_nominal(ctx)
    e_nom = record.y - nominal.yhat
    evidence = residual_evidence(t_grid, e_nom, record.u)
    fit_nom = nrmse_fit_pct(record.y, nominal.yhat)

    fits = {c: fitter(ctx) for c, fitter in dc.FITTERS.items()}
    excluded = {}
    if t_act is not None:
        tau = (t_act - t_grid)[np.isfinite(t_act)]
        loss = 1.0 - float(np.mean(np.isfinite(t_act)))
        timing = ("packet_loss" if loss >= 0.01 else
                  "fractional_delay" if np.std(tau) > 0.01 * h else "constant_delay")
        for c in ("packet_loss", "fractional_delay", "constant_delay"):
            if c != timing:
                excluded[c] = "excluded by the measured t_act"
                fits.pop(c)
    log_n = math.log(n)
    ranking = []
    for c, f in fits.items():
        dbic = 2 * (f.loglik - nominal.loglik) - f.n_params * log_n
        if c == "quantization" and not f.structural:
            dbic = min(dbic, 0.0) if f.estimate["step"] else -math.inf
        ranking.append({"cause": c, "delta_bic": dbic, "structural": f.structural, "estimate": f.estimate,
                        "uncertainty": f.uncertainty, "fit_pct": nrmse_fit_pct(record.y, f.yhat)})
    ranking.sort(key=lambda r: (not r["structural"], -r["delta_bic"]))
    mixing = None
    top2 = {r["cause"] for r in ranking[:2] if r["delta_bic"] > BIC_MARGIN}
    if t_act is None and top2 == {"fractional_delay", "packet_loss"}:
        # both say "the input switched late"; the per-sample delay distribution tells them apart
        mixing = dc.mixing_comparison(ctx)
        if "loglik_beta" in mixing:
            lossy = mixing["loglik_beta"] - mixing["loglik_two_point"] < MIXING_MARGIN
            mixing["supports"] = "packet_loss" if lossy else "fractional_delay"
            if ranking[0]["cause"] != mixing["supports"]:
                ranking[0], ranking[1] = ranking[1], ranking[0]
    best = ranking[0]
    named = best["cause"] if (best["structural"] or best["delta_bic"] > BIC_MARGIN) else "none"
    extended = fits[named] if named != "none" else nominal

    # held-out gain: 5-fold blocked cross-validation
    fold = np.minimum((np.arange(n) * FOLDS) // n, FOLDS - 1)
    candidates = ["none"] if named == "none" else ["none", named]
    held = {c: np.empty(n) for c in candidates}
    for f_i in range(FOLDS):
        train = fold != f_i
        for c in candidates:
            held[c][~train] = dc.heldout_prediction(ctx, c, train)[~train]
    heldout = {}
    for c in candidates:
        pred1 = one_step_prediction(nominal_plant.a, record.y, held[c])
        skip = nominal_plant.order
        heldout[c] = {
            "fit_pct": nrmse_fit_pct(record.y, held[c]),
            "rms": float(np.sqrt(np.mean((record.y - held[c]) ** 2))),
            "one_step_rms": float(np.sqrt(np.mean((record.y - pred1)[skip:] ** 2))),
        }
    for r in ranking:
        if r["cause"] in heldout:
            r["heldout_fit_pct"] = heldout[r["cause"]]["fit_pct"]

    gain = {
        "prediction": {
            "method": f"{FOLDS}-fold blocked cross-validation (parameters fitted on 4/5, the other 1/5 predicted)",
            "nominal": heldout["none"],
            "extended": heldout[named],
            "fit_pct_gain": heldout[named]["fit_pct"] - heldout["none"]["fit_pct"],
            "one_step_rms_ratio": heldout[named]["one_step_rms"] / max(heldout["none"]["one_step_rms"], 1e-300),
        },
        "control": None,
    }
    if named in ("fractional_delay", "constant_delay") and control_gain:
        gain["control"] = control_gain_ise(plant, h, named, extended, t_act, t_grid)

    uses_t_act = bool(extended.extra.get("uses_t_act")) if named != "none" else False
    report = {
        "source": record.source,
        "input": {
            "kind": record.kind, "samples": n, "h_s": h, "duration_s": float(t_grid[-1] - t_grid[0]),
            "max_sampling_jitter_s": jitter, "closed_loop": record.closed_loop_hint,
            "t_act_present": t_act is not None, "t_act_used": t_act is not None,
            "plant": {"num": list(plant.num), "den": list(plant.den)},
        },
        "cause": named,
        "estimate": extended.estimate if named != "none" else {},
        "uncertainty": extended.uncertainty if named != "none" else {},
        "nominal": {"model": nominal.model, "fit_pct": fit_nom, "residual": evidence},
        "extended": {"cause": named, "model": extended.model, "fit_pct": nrmse_fit_pct(record.y, extended.yhat),
                     "heldout_fit_pct": heldout[named]["fit_pct"], "uses_t_act": uses_t_act,
                     "notes": extended.notes},
        "gain": gain,
        "ranking": ranking,
        "excluded": excluded,
        "delay_distribution": mixing,
        "selection": {"criterion": "BIC (Gaussian output-error likelihood)", "margin": BIC_MARGIN,
                      "delta_bic": "BIC(nominal) - BIC(extension); > margin names the extension"},
        "notes": notes + (["t_act present: delays and lost updates read from it"] if t_act is not None else
                          ["no t_act: delays and lost updates inferred from y and u"]),
        "elapsed_s": time.perf_counter() - started,
    }
    arrays = {"t": t_grid, "y": record.y, "u": record.u, "nominal": nominal.yhat, "extended": extended.yhat,
              "heldout_extended": held[named], "residual": e_nom}
    return _clean(report), arrays


def control_gain_ise(plant, h, cause, fit, t_act, t_grid, seeds: int = 5) -> dict:
    """ISE of the loop with the controller on model 1 and on model 2, on the nominal plant with the diagnosed
    delay (the measured sequence when t_act is present, else a truncated normal with the estimated moments)."""
    import math
    import os
    import tempfile

    import numpy as np

    try:
        from canloop.sim.experiment import ExperimentConfig
        from canloop.sim.loop import simulate
    except ImportError as err:  # pragma: no cover - the core sim is part of canloop
        return {"available": False, "reason": f"canloop.sim.loop not importable ({err})"}
    tmp = None
    if cause == "constant_delay":
        spec = f"const:{fit.estimate['delay_s']!r}"
        what = f"constant delay {fit.estimate['delay_s']:.4g} s"
    else:
        if t_act is not None:
            tau = (t_act - t_grid)[np.isfinite(t_act)]
            what = f"the measured delay sequence ({tau.size} values)"
        else:
            mean, std = fit.estimate["mean_s"], fit.estimate["std_s"]
            rng = np.random.default_rng(0)
            tau = rng.normal(mean, max(std, 1e-9), 4000)
            tau = tau[(tau >= 0) & (tau < h)][:400]
            what = f"a truncated normal with mean {mean:.4g} s, std {std:.3g} s"
        fd, tmp = tempfile.mkstemp(suffix=".txt", prefix="canloop_diag_")
        with os.fdopen(fd, "w") as f:
            f.write("\n".join(repr(float(v)) for v in tau))
        spec = f"file:{tmp}"
    try:
        ises = {1: [], 2: []}
        for model in (1, 2):
            for seed in range(seeds):
                tr = simulate(ExperimentConfig(model=model, delay=spec, seed=seed, h=h, plant=plant))
                ises[model].append(float(tr.ise))
    finally:
        if tmp:
            os.unlink(tmp)
    i1, i2 = float(np.mean(ises[1])), float(np.mean(ises[2]))
    return {
        "available": True,
        "delay": what,
        "ise_nominal_model1": i1,
        "ise_extended_model2": i2,
        "ise_reduction_pct": 100.0 * (i1 - i2) / i1 if i1 and math.isfinite(i1) else None,
        "seeds": seeds,
        "note": "model 2 has one extra numerator coefficient (eq. 19): delays beyond one period are only partly "
                "covered by it" if cause == "constant_delay" and fit.estimate["delay_s"] >= h else None,
    }


def _fmt_est(est: dict, unc: dict) -> str:
    return ", ".join(f"{k} = {v:.4g} +- {unc.get(k, float('nan')):.2g}" for k, v in est.items())


def render(rep: dict) -> str:
    inp, nom, ev = rep["input"], rep["nominal"], rep["nominal"]["residual"]
    lines = [
        f"canloop diagnose {rep['source']}: {inp['samples']} samples, h = {inp['h_s']:.4g} s, "
        f"{inp['duration_s']:.1f} s, {'closed' if inp['closed_loop'] else 'open (no reference)'} loop, "
        + ("t_act used" if inp["t_act_used"] else "no t_act (delays inferred from y and u)"),
        "",
        f"Nominal simulation ({nom['model']}): fit {nom['fit_pct']:.1f} %, residual RMS {ev['rms']:.4g}",
    ]
    ac, cc, vi = ev["autocorrelation"], ev["cross_correlation_u"], ev["vs_input_changes"]
    lines.append(f"  residual autocorrelation: {ac['outside']}/{len(ac['lags'])} lags beyond the 99 % bound "
                 f"+-{ac['bound_99']:.3f}; Ljung-Box p = {ac['p_white']:.2g}"
                 + (" (not white)" if ac["p_white"] < 0.01 else " (white)"))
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
        lines.append("Cause: none - the nominal model explains the data to within its noise")
    else:
        lines.append(f"Cause: {rep['cause']}: {_fmt_est(rep['estimate'], rep['uncertainty'])}")
    lines.append(f"Extended model: {rep['extended']['model']}")
    for note in rep["extended"]["notes"]:
        lines.append(f"  {note}")
    lines.append("")
    lines.append("Ranking (delta BIC = BIC nominal - BIC extension; named above " f"{rep['selection']['margin']:g}):")
    for r in rep["ranking"]:
        dbic = r["delta_bic"]
        tag = "structural" if r["structural"] else (f"{dbic:9.1f}" if dbic is not None else "      n/a")
        hold = f", held-out fit {r['heldout_fit_pct']:.1f} %" if r.get("heldout_fit_pct") is not None else ""
        lines.append(f"  {r['cause']:20s} {tag:>10s}  fit {r['fit_pct']:.1f} %{hold}  "
                     f"({_fmt_est(r['estimate'], r['uncertainty'])})")
    for c, why in rep["excluded"].items():
        lines.append(f"  {c:20s} {why}")
    g = rep["gain"]["prediction"]
    lines.append("")
    lines.append(f"Gain on held-out data ({g['method']}):")
    lines.append(f"  simulation fit   nominal {g['nominal']['fit_pct']:.1f} %  extended {g['extended']['fit_pct']:.1f} %"
                 f"  ({g['fit_pct_gain']:+.1f} points)")
    lines.append(f"  one-step RMS     nominal {g['nominal']['one_step_rms']:.4g}  extended "
                 f"{g['extended']['one_step_rms']:.4g}  (x {g['one_step_rms_ratio']:.3f})")
    c = rep["gain"]["control"]
    if c:
        if c.get("available"):
            lines.append(f"  control (ISE, {c['seeds']} seeds, {c['delay']}): model 1 {c['ise_nominal_model1']:.4g}, "
                         f"model 2 {c['ise_extended_model2']:.4g} ({c['ise_reduction_pct']:+.1f} %)")
            if c.get("note"):
                lines.append(f"    {c['note']}")
        else:
            lines.append(f"  control gain not computed: {c['reason']}")
    for note in rep["notes"]:
        lines.append(f"note: {note}")
    if rep.get("plots"):
        lines.append(f"plots: {', '.join(rep['plots'])}")
    return "\n".join(lines)
