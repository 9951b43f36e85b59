"""``canloop diagnose``: what the nominal simulation gets wrong in measured data, why, and what fixing it gains.

The seed paper's method made a tool: the paper found that the classical model (model 1, eqs. 7-11) misses the
variable sampling-to-actuation delay, named it, extended the model with a fractional dead time (model 2,
eqs. 12-19) and measured the gain (ISE, Table 1). Here, for any record:

1. Nominal simulation: the nominal plant (eq. 1 or ``--plant``) driven by the recorded u(k), held from t_k, the
   initial state fitted. Residual diagnostics (:mod:`.residuals`): NRMSE fit, autocorrelation,
   cross-correlation with u (Ljung's bound), residual after large input changes, and where in time it is wrong.
2. Explanations (:mod:`.model`, :mod:`.searches`, :mod:`.losses`), model extensions with fitted parameters,
   composed along the signal path
   so that one extended model holds several causes. They are compared by BIC, -2 log L + k log N with the
   Gaussian output-error likelihood (the variance-components likelihood for the fractional delay), never by the
   in-sample fit: a cause is *detectable* when adding it lowers the BIC by more than ``BIC_MARGIN`` (10, "very
   strong" on Kass and Raftery's scale). Quantization is established by the data's structure (every value on one
   lattice). A varying delay and lost updates both make the input switch late; when both lead, the per-sample
   delay likelihoods decide (:func:`.timing_evidence.mixing_comparison`): lost updates give delays of 0 or a full
   period (a two-point distribution), a fractional delay a continuous one (a Beta distribution on [0, h], which
   needs a log-likelihood ``MIXING_MARGIN`` above the two-point one; the two-point one needs the Beta's second
   parameter not to pay BIC's price by that margin, and when neither holds the fits' BIC order the two:
   :func:`.selection.mixing_supports`).
3. The gain, on held-out data: 5-fold cross-validation over blocks of ``FOLD_BLOCK`` samples taken in turn (the
   causes' parameters fitted on four folds, the fifth predicted; the initial state, a nuisance of every model,
   fitted on the whole record), the simulation fit and the one-step prediction error (the ARX predictor of
   eqs. 20-21 around each model). For every cause also what it does to the loop (:mod:`.control_gain`): the
   record's closed-loop experiment (a recording's own; for a CSV the loop's over the record's duration), nominal,
   simulated (:func:`canloop.sim.loop.simulate`) with and without the cause at its estimate, added to the nominal
   loop and removed from the explanation, each with the range its estimate's 95 % interval gives.
4. Practical significance: a detectable cause is *named* only when it matters, its held-out fit gain at least
   ``FIT_GAIN_MIN`` points or its ISE change at least ``ISE_CHANGE_MIN`` % across that range (the bound nearest no
   change; quantization also when q^2/12 is at least 10 % of the residual variance); detectable but negligible, it
   is reported under ``minor``. A cause judged by its ISE change must be detectable beyond the minor effects
   better supported than it. Causes are
   added greedily, best supported first, up to ``MAX_CAUSES``; then one made redundant by the others is dropped
   and one is swapped for a better supported one (:meth:`.selection.Selection.refine`). ``causes`` lists them in
   order of their gain
   (the held-out fit the model loses without each); ``cause`` is the first. A cause named for its ISE change
   must not predict held-out data worse than the model without it by ``FIT_GAIN_MIN`` points
   (:func:`.selection.controls`).
   A fractional delay fitted at its largest standard deviation (:func:`.variance_components.at_sigma_bound`: delays
   of 0 or h) is no candidate beside the causes named so far; one varying by at most ``STEADY_DELAY_STD`` h is
   named ``constant_delay`` (with t_act by its measured spread, without by its estimate).
5. The estimates and their intervals come from the model that also holds the minor effects (``estimated_with``):
   a detectable effect left out biases the others.

When t_act is present it is used: the delays and lost updates are then measured, not inferred, and the delay /
loss explanations simulate the plant with the actual actuation instants. A canloop recording's samples are read
at their recorded instants (the sampling jitter of a node process, :class:`.nominal.NominalPlant`).
"""

from __future__ import annotations

HELP = "find where the nominal model is wrong in measured data (CSV or MCAP), name the cause, measure the gain"


def add_arguments(parser) -> None:
    from canloop.argtypes import positive_int

    parser.add_argument("data", help="CSV with header t,y,u[,r,t_act] (any order) or an MCAP recording")
    parser.add_argument("--plant", metavar="NUM/DEN",
                        help="nominal plant in s, any order, e.g. '1.5/1,0.5,1.5' (default eq. 1); a leading minus: "
                        "--plant=-1,1.5/1,1,1.5")
    parser.add_argument("--loop", metavar="FILE.toml",
                        help="the loop the data were made with: its plant is the nominal model and its design the "
                        "control gain's (default: a recording's own loop, else the paper's or --plant)")
    parser.add_argument("--network-loop", metavar="LOOP",
                        help="of a network recording (canloop network --record), diagnose this loop")
    parser.add_argument("--h", type=float, metavar="S", help="sampling period of the nominal model (default: from t)")
    parser.add_argument("--json", action="store_true", help="one JSON document on stdout")
    parser.add_argument("--plots", metavar="DIR", help="write PNG figures (outputs, residual diagnostics) to DIR")
    parser.add_argument("--html", metavar="FILE", help="write the diagnosis as one self-contained HTML report")
    parser.add_argument("--ignore-t-act", action="store_true", help="do not use the t_act column even if present")
    parser.add_argument("--no-control-gain", action="store_true",
                        help="skip the ISE changes (the record's experiment simulated with and without each cause): "
                        "every cause is then judged on the fit alone")
    parser.add_argument("--workers", type=positive_int, metavar="N",
                        help="processes that share a record's independent fits (default: this machine's cores; 1: "
                        "this process alone); the report is the same for any N")


def run(args) -> int:
    import json
    import math

    from canloop.errors import InputError
    from canloop.plant import ContinuousPlant, paper_plant

    from .data import read_measured

    if args.h is not None and not (math.isfinite(args.h) and args.h > 0):
        raise InputError(f"--h {args.h!r}: must be a number of seconds > 0")
    if args.plant and args.loop:
        raise InputError("--plant and --loop: give one (a loop file holds its plant)")
    plant = ContinuousPlant.parse(args.plant) if args.plant else paper_plant()
    loop = None
    if args.loop:
        from canloop.config.loop import read_loop

        given = read_loop(args.loop)
        plant, loop = given.plant, _loop_fields(given)
    html_path = None
    if args.html:
        from canloop.files import writable_target

        html_path = writable_target(args.html)
    record = read_measured(args.data, args.network_loop)
    if args.ignore_t_act:
        record.t_act = None
    if record.config is not None:  # a canloop recording carries its loop: the nominal model is its plant
        from canloop.config.experiment import ExperimentConfig
        from canloop.config.loop import Loop, check_recording

        check_recording({"config": record.config}, args.loop, args.data)
        if not args.plant:
            recorded = Loop.of(ExperimentConfig.from_json(record.config, f"{args.data}: metadata config"))
            plant, loop = recorded.plant, _loop_fields(recorded)
    from canloop.forks import available_cores

    workers = args.workers if args.workers is not None else available_cores()
    report, arrays = diagnose(record, plant, args.h, control_gain=not args.no_control_gain, loop=loop,
                              workers=workers)
    if args.plots:
        from .plots import write_plots

        report["plots"] = write_plots(args.plots, report, arrays)
    if html_path is not None:
        from .report import write_html

        report["html"] = write_html(html_path, report, arrays)
    if args.json:
        print(json.dumps(report, indent=1, allow_nan=False, default=_jsonable))
    else:
        from .render import render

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


def _loop_fields(loop) -> dict:
    """What the control gain takes of a loop: every field but the plant (the nominal model's) and h (the
    record's)."""
    return {k: v for k, v in loop.fields().items() if k not in ("plant", "h")}


def diagnose(record, plant, h_override=None, control_gain: bool = True, loop: dict | None = None,
             workers: int = 1):
    """The whole diagnosis of a :class:`~.data.MeasuredRecord`; returns (report dict, arrays). ``loop``: the
    ExperimentConfig fields of the loop the record was made with (:meth:`canloop.config.loop.Loop.fields`; its
    plant is ``plant``), which the control gain simulates; None: the paper's design and experiment. ``workers``:
    the processes that share the selection's independent fits (:func:`canloop.forks.fork_map`, processes forked
    from this one: call it with 1, the default, from a program that runs threads); the report is the same for any.

    Runs with one BLAS thread (:func:`canloop.blas.one_blas_thread`): its matrices are at most a few hundred rows
    square, and BLAS threads competing for busy cores made it several times slower (a 182 x 182 ``eigh`` 12 ms
    with two threads against 2.7 ms with one, on two cores with another process running)."""
    from canloop.blas import one_blas_thread

    with one_blas_thread():
        return _diagnose(record, plant, h_override, control_gain, loop, workers)


def _diagnose(record, plant, h_override, control_gain, loop=None, workers=1):
    import math
    import time

    from .fitting import nrmse_fit_pct
    from .model import Model, evaluate
    from .residuals import residual_evidence
    from .selection import Selection

    started = time.perf_counter()
    notes = list(getattr(record, "notes", []) or [])
    ctx, jitter = _on_the_grid(record, plant, h_override, notes)
    h, t_grid, t_act, y, n = ctx.plant.h, ctx.t, ctx.t_act, ctx.y, ctx.n
    nominal = evaluate(ctx, Model())
    e_nom = y - nominal.yhat
    evidence = residual_evidence(t_grid, e_nom, record.u)
    fit_nom = nrmse_fit_pct(y, nominal.yhat)
    candidates, excluded = _candidates(ctx)
    experiment = _experiment(record, ctx, plant, loop, notes) if control_gain else None
    sel = Selection(ctx, plant, nominal, candidates, control_gain, loop, experiment, workers)
    ranking = sel.rank_alone()
    named, current, minor = sel.select()
    named, current, steady_iv = _steady_delay(sel, named, current, minor, notes)
    final = current
    causes, nuisance, est_all, full = _named_causes(sel, named, final, minor, steady_iv)
    yhat_ext = _with_quantization(sel, final, full, named, causes, minor)
    _loop_ise(sel, causes, minor, est_all, nuisance)
    held_ext = full["yhat"]
    cause = causes[0]["cause"] if causes else "none"
    for r in ranking:
        key = frozenset([r["cause"]])
        if key in sel.heldout_cache:
            r["heldout_fit_pct"] = sel.heldout_cache[key]["fit_pct"]
    gain = _gain(sel, named, final, full, est_all, notes)
    alternative = _alternative(sel, named, final)
    report = _report(record, sel, ctx, jitter, plant, causes, minor, nuisance, final, fit_nom, evidence, yhat_ext,
                     full, gain, excluded, notes)
    report["alternative"] = alternative
    report["elapsed_s"] = time.perf_counter() - started
    arrays = {"t": t_grid, "y": y, "u": record.u, "nominal": nominal.yhat, "extended": yhat_ext,
              "heldout_extended": held_ext, "residual": e_nom}
    return _clean(report), arrays


def _experiment(record, ctx, plant, loop, notes):
    """The record's closed-loop experiment made nominal (:func:`.control_gain.experiment_of`), or None with a
    note saying why there is none."""
    from canloop.errors import InputError

    from .control_gain import experiment_of

    try:
        return experiment_of(record, plant, ctx.plant.h, loop, float(ctx.t[0]),
                             ctx.t_act if ctx.measured_timing else None, ctx.t)
    except (InputError, ValueError) as err:
        notes.append(f"no ISE change: the record's experiment cannot be simulated ({err})")
        return None


def _loop_ise(sel, causes, minor, est_all, nuisance) -> None:
    """Every named and minor cause's ISE change (``loop_ise``: both directions with their intervals,
    :meth:`.control_gain.LoopExperiment.cause_report`; ``ise_change_pct`` the larger), beside the full
    explanation: the named causes and the minor ones the estimates were made with, at their estimates (a cause
    the explanation cannot hold with it, a constant delay beside a varying one, left out of ``beside``)."""
    from .causes import EXCLUSIVE

    exp = sel.experiment
    full = {r["cause"]: r["estimate"] for r in causes}
    full.update({c: est_all[c] for c in nuisance if c in est_all})
    entries = list(causes) + list(minor.values())
    if exp is None:
        for entry in entries:
            entry["loop_ise"] = {"available": False, "reason": "not computed (--no-control-gain)"}
        return
    requests = []
    for entry in entries:
        c = entry["cause"]
        beside = {d: e for d, e in full.items()
                  if d != c and not any({c, d} <= ex for ex in EXCLUSIVE)}
        requests.append((c, entry["estimate"], entry.get("interval") or {}, beside))
    for entry, rep in zip(entries, exp.cause_reports(requests)):
        entry["loop_ise"] = rep
        entry["ise_change_pct"] = rep.get("change_pct") if rep["available"] else None
        entry["ise_rule_pct"] = rep.get("rule_pct") if rep["available"] else None


def _alternative(sel, named, final):
    """Without t_act, the other explanation of inputs that switch late by varying amounts, when the record does
    not tell the two apart: a varying delay against a constant delay with lost updates (delays of d or d + h). Its
    fit when :func:`.selection.undecided` says the record cannot choose between them (by the rule's own
    thresholds, alike on both counts; or its two criteria, the BIC and the held-out fit, pointing opposite ways, so
    that neither would be swapped for the other, the varying delay having the lower BIC), else None: {causes,
    delta_bic (its BIC - the named set's), heldout_fit_pct, estimates, intervals, why}."""
    from .intervals import estimates, intervals
    from .selection import BIC_MARGIN, FIT_GAIN_MIN, undecided

    fit = _alternative_fit(sel, named, final)
    if fit is None:
        return None
    alt, ev, d, held, held_named = fit
    how = undecided(d, held, held_named, "fractional_delay" in alt)
    if how is None:
        return None
    if how == "alike":
        why = (f"the record does not tell them apart: BIC {d:+.1f} against the named causes (not detectably worse, "
               f"margin {BIC_MARGIN:g}), held-out fit {held - held_named:+.2f} points (within {FIT_GAIN_MIN:g})")
    else:
        better, worse = ("lower", "worse") if d < 0 else ("higher", "better")
        why = (f"the record does not decide between them: a {better} BIC ({d:+.1f}) but a held-out fit "
               f"{abs(held - held_named):.2f} points {worse} than the named causes' (the swap rule's thresholds, "
               f"{FIT_GAIN_MIN:g} point), so neither is better on both counts")
    return {"causes": alt, "delta_bic": d, "heldout_fit_pct": held,
            "estimates": estimates(sel.ctx, ev), "intervals": intervals(sel.ctx, ev),
            "why": why + "; without t_act a varying delay and a constant delay with lost updates both make the input "
                         "switch late"}


def _alternative_fit(sel, named, final):
    """The other explanation of late switching fitted beside the named set (:func:`_alternative`): (its causes,
    its fit, its BIC - the named set's, its held-out fit, the named set's), or None when there is none to fit."""
    from .selection import MAX_CAUSES, other_late_switching

    other = other_late_switching(named, final.model) if sel.t_act is None else None
    if other is None:
        return None
    alt, _, start = other
    if len(alt) > MAX_CAUSES or not sel.allowed(alt) or not all(c in sel.candidates for c in alt):
        return None
    ev = sel.fit_set(alt, start=start if start is not None and set(start.causes) == set(alt) else None)
    return alt, ev, sel.bic(ev) - sel.bic(final), sel.heldout(alt)["fit_pct"], sel.heldout(named)["fit_pct"]


def _on_the_grid(record, plant, h_override, notes):
    """The record's Context on the grid t_0 + k h (h from t, or --h), each y read at its recorded instant; and the
    largest sampling jitter. Notes what it changed."""
    import numpy as np

    from canloop.errors import InputError

    from .model import Context
    from .nominal import NominalPlant
    from .selection import STEADY_DELAY_STD

    h = record.h
    if h_override is not None:
        if abs(h_override - record.h) > 0.25 * record.h:
            raise InputError(f"--h {h_override!r} s contradicts the sampling of {record.source} "
                             f"(t spaced {record.h:.6g} s apart)")
        if abs(h_override - record.h) > 1e-6 * record.h:
            notes.append(f"nominal model sampled at --h {h_override:g} s (t is spaced {record.h:.6g} s)")
        h = float(h_override)
    n = record.n
    grid = getattr(record, "grid", None)
    t_grid = grid if grid is not None and h == record.h else record.t[0] + np.arange(n) * h
    jitter = float(np.max(np.abs(record.t - t_grid)))
    t_act = None
    if record.t_act is not None:
        t_act = t_grid + (record.t_act - record.t)  # the measured delays, on the grid
    # every model reads y at the instant it was taken (a node process samples late under load)
    nominal_plant = NominalPlant(plant, h, n, jitter=record.t - t_grid)
    if jitter > STEADY_DELAY_STD * h:
        notes.append(f"sampling jitter up to {jitter * 1e3:.3g} ms ({100 * jitter / h:.2g} % of h): each y is "
                     "modelled at the instant it was read" + ("" if nominal_plant.jitter is not None else
                                                              " only where t_act is measured (this plant's C B != 0)"))
    ctx = Context(nominal_plant, t_grid, record.y, record.u, t_act, nominal_plant.simulate(record.u),
                  jitter=nominal_plant.jitter if nominal_plant.jitter is not None or t_act is None
                  else record.t - t_grid)
    return ctx, jitter


def _candidates(ctx):
    """The causes to search (quantization is found by the data's structure) and those the record cannot show,
    each with why: the ones a measured t_act excludes, and a sensor bias where a constant offset of y is one of the
    plant's own initial-state responses (:func:`offset_is_initial_state`)."""
    import numpy as np

    from .causes import CAUSES
    from .selection import STEADY_DELAY_STD

    t_act, t_grid, h = ctx.t_act, ctx.t, ctx.plant.h
    candidates = [c for c in CAUSES if c != "quantization"]
    excluded = {}
    if t_act is not None:
        tau = (t_act - t_grid)[np.isfinite(t_act)]
        lost = int(np.sum(~np.isfinite(t_act)))
        kind = "fractional_delay" if tau.size > 1 and np.std(tau) > STEADY_DELAY_STD * h else "constant_delay"
        other = "constant_delay" if kind == "fractional_delay" else "fractional_delay"
        excluded[other] = (f"excluded by the measured t_act (delay std {np.std(tau) * 1e3:.3g} ms "
                           f"{'>' if kind == 'fractional_delay' else '<='} 1 % of h)")
        if not lost:
            excluded["packet_loss"] = "excluded by the measured t_act (no update lost)"
    if offset_is_initial_state(ctx.plant.free):
        excluded["sensor_bias"] = ("not identifiable on this plant: a constant offset of y is where its "
                                   "integrator started (a pole at s = 0), which every model fits as the record's "
                                   "initial state; a bias would show only against a known start")
    return [c for c in candidates if c not in excluded], excluded


#: the constant's least-squares residual on the initial-state responses, relative, below which it is one of them:
#: rounding leaves about 1e-15 on an exact pole at s = 0, and a mode a record could tell from a constant (time
#: constant 1e4 s on a 60 s record: 0.6 % of droop) leaves about 1e-3
OFFSET_IN_STATE_RTOL = 1e-6


def offset_is_initial_state(free) -> bool:
    """Whether a constant output offset lies in the span of the free responses ``free`` (n x order, the nominal
    plant's output from each unit initial state): a plant with a pole at s = 0, whose integrator's initial value
    is such an offset over the whole record."""
    import numpy as np

    ones = np.ones(free.shape[0])
    coef, *_ = np.linalg.lstsq(free, ones, rcond=None)
    return bool(np.linalg.norm(ones - free @ coef) <= OFFSET_IN_STATE_RTOL * np.linalg.norm(ones))


def _steady_delay(sel, named, current, minor, notes):
    """Without t_act, a named fractional delay that hardly varies is the constant delay it then is (the rule of
    the measured t_act). Its mean is still known only as well as the varying delay's evidence says (the delays
    at the few input changes that show it): returns (named, fit, that interval of the mean or None)."""
    from .intervals import estimates, intervals
    from .selection import STEADY_DELAY_STD

    ctx = sel.ctx
    if sel.t_act is not None or "fractional_delay" not in named:
        return named, current, None
    std = estimates(ctx, current)["fractional_delay"]["std_s"]
    if std > STEADY_DELAY_STD * sel.h:
        return named, current, None
    steady_iv = intervals(ctx, current)["fractional_delay"]["mean_s"]
    steady = [("constant_delay" if c == "fractional_delay" else c) for c in named]
    start = current.model.without("fractional_delay").with_("constant_delay", delay_s=current.model.delay_s)
    named, current = steady, sel.fit_set(steady, start=start)
    minor.pop("constant_delay", None)
    notes.append(f"the delay's standard deviation, {std * 1e3:.3g} ms, is at most {100 * STEADY_DELAY_STD:g} % "
                 "of h: named constant_delay (as when t_act is measured)")
    return named, current, steady_iv


def _named_causes(sel, named, final, minor, steady_iv):
    """The named causes in order of their gain (the held-out fit the model loses without each), with estimates
    and intervals from the model that also holds the minor effects (leaving a detectable effect out biases the
    others' estimates: a saturation limit read low by the 8 % a loop's own delay takes off each input step, while
    naming follows practical significance alone). Returns (causes, those minor effects, all estimates, the
    held-out prediction of the named set)."""
    from .intervals import estimates, half_widths, intervals

    ctx = sel.ctx
    nuisance: list[str] = []
    for c in minor:
        if sel.allowed(named + nuisance + [c]):
            nuisance.append(c)
    estimator = final
    if nuisance:
        start = final.model
        for c in nuisance:
            start = start.with_(c, **sel.singles[c].model.params[c])
        estimator = sel.fit_set(named + nuisance, start=start)
    est_all = estimates(ctx, estimator)
    iv_all = intervals(ctx, estimator)
    if steady_iv is not None and "constant_delay" in iv_all:
        lo, hi = iv_all["constant_delay"]["delay_s"]
        iv_all["constant_delay"]["delay_s"] = [min(lo, steady_iv[0]), max(hi, steady_iv[1])]
    for c in nuisance:
        minor[c].update(estimate=est_all[c], interval=iv_all[c], uncertainty=half_widths(iv_all[c]))
    full = sel.heldout(named)
    causes = []
    for c in named:
        rest = [d for d in named if d != c]
        if rest:
            sel.fit_set(rest, start=final.model.without(c))
        causes.append({"cause": c, "estimate": est_all[c], "interval": iv_all[c],
                       "uncertainty": half_widths(iv_all[c]), "gain": full["fit_pct"] - sel.heldout(rest)["fit_pct"]})
    causes.sort(key=lambda r: -r["gain"])
    return causes, nuisance, est_all, full


def _with_quantization(sel, final, full, named, causes, minor):
    """Quantization beside the named causes: named (appended to ``causes``) when its rounding error q^2/12 is at
    least QUANTIZATION_SHARE of the noise's variance (sigma_v of the variance components when the model holds a
    fractional delay, whose varying part is not noise), else minor. Returns the extended model's output."""
    from .fitting import nrmse_fit_pct
    from .intervals import half_widths
    from .quantization import QUANTIZATION_SHARE, quantization_finding, quantize
    from .selection import ISE_CHANGE_MIN, controls

    y, yhat_ext = sel.y, final.yhat
    quant = quantization_finding(sel.ctx, final.re[2] ** 2 if final.re is not None else final.lf.rss / sel.n)
    if quant is None:
        return yhat_ext
    q_iv = {"step": quant["interval"]}
    q_gain = nrmse_fit_pct(y, quantize(full["yhat"], quant["step"], quant["offset"])) - full["fit_pct"]
    share_txt = f"q^2/12 is {100 * quant['share']:.3g} % of the residual variance"
    ise = None
    if sel.experiment is not None:  # the one rule of every cause: what it does to the loop
        ise = sel.experiment.rule_change("quantization", {"step": quant["step"]}, q_iv,
                                         {r["cause"]: r["estimate"] for r in causes})
    if quant["share"] >= QUANTIZATION_SHARE or controls(ise, 0.0):
        causes.append({"cause": "quantization", "estimate": {"step": quant["step"]}, "interval": q_iv,
                       "uncertainty": half_widths(q_iv), "gain": q_gain, "residual_variance_share": quant["share"]})
        return quantize(yhat_ext, quant["step"], quant["offset"])
    minor["quantization"] = {"cause": "quantization", "estimate": {"step": quant["step"]}, "interval": q_iv,
                             "uncertainty": half_widths(q_iv), "delta_bic": None, "alongside": list(named),
                             "gain": q_gain, "ise_change_pct": ise, "residual_variance_share": quant["share"],
                             "why": f"all values on a lattice, but negligible: {share_txt} "
                                    f"(< {100 * QUANTIZATION_SHARE:g} %)"
                                    + (f"; ISE change {ise:+.3g} % (|change| < {ISE_CHANGE_MIN:g} %)"
                                       if ise is not None else "")}
    return yhat_ext


def _gain(sel, named, final, full, est_all, notes) -> dict:
    """The gain on held-out data against the nominal model (and over each named cause alone); what each cause
    does to the loop is in its own entry (``loop_ise``)."""
    from .selection import FOLD_BLOCK, FOLDS

    nom_h = sel.heldout([])
    gain = {
        "prediction": {
            "method": f"{FOLDS}-fold cross-validation, blocks of {FOLD_BLOCK} samples in turn (the causes' parameters "
                      "fitted on 4/5, the other 1/5 predicted; the initial state, a nuisance of every model, fitted "
                      "on the whole record)",
            "nominal": {k: v for k, v in nom_h.items() if k != "yhat"},
            "extended": {k: v for k, v in full.items() if k != "yhat"},
            "fit_pct_gain": full["fit_pct"] - nom_h["fit_pct"],
            "one_step_rms_ratio": full["one_step_rms"] / max(nom_h["one_step_rms"], 1e-300),
        },
        "over_single": None,
    }
    if len(named) > 1:
        gain["prediction"]["over_single"] = None
        gain["over_single"] = {c: {"single_heldout_fit_pct": sel.heldout([c])["fit_pct"],
                                   "fit_pct_gain": full["fit_pct"] - sel.heldout([c])["fit_pct"]} for c in named}
    if not sel.control_gain:
        notes.append("ISE changes not computed (--no-control-gain): every cause judged on the fit alone")
    return gain


def _report(record, sel, ctx, jitter, plant, causes, minor, nuisance, final, fit_nom, evidence, yhat_ext, full,
            gain, excluded, notes) -> dict:
    """The report dict (the JSON document of ``--json``), elapsed time aside."""
    import math

    from .causes import LEVEL, SIGNAL_PATH, TIMING_CAUSES
    from .control_gain import STOCHASTIC_SEEDS
    from .fitting import nrmse_fit_pct
    from .intervals import describe
    from .intervals import notes as model_notes
    from .quantization import QUANTIZATION_SHARE
    from .render import nominal_model_text
    from .selection import BIC_MARGIN, FIT_GAIN_MIN, ISE_CHANGE_MIN, MAX_CAUSES, SIGNIFICANCE_RULE

    t_act, t_grid = ctx.t_act, ctx.t
    named = [r["cause"] for r in causes if r["cause"] != "quantization"]
    cause = causes[0]["cause"] if causes else "none"
    names = [r["cause"] for r in causes]
    uses_t_act = t_act is not None and any(c in TIMING_CAUSES for c in named)
    first = causes[0] if causes else {"estimate": {}, "uncertainty": {}, "interval": {}}
    model_text = "; ".join(describe(ctx, r["cause"], r["estimate"]) for r in
                           sorted(causes, key=lambda r: SIGNAL_PATH.index(r["cause"])))
    return {
        "source": record.source,
        "input": {
            "kind": record.kind, "samples": ctx.n, "h_s": ctx.plant.h, "duration_s": float(t_grid[-1] - t_grid[0]),
            "max_sampling_jitter_s": jitter, "closed_loop": record.closed_loop_hint,
            "t_act_present": t_act is not None, "t_act_used": t_act is not None,
            "plant": {"num": list(plant.num), "den": list(plant.den)},
            "truncated": bool(getattr(record, "truncated", False)),
        },
        "cause": cause,
        "estimate": first["estimate"],
        "uncertainty": first["uncertainty"],
        "interval": first["interval"],
        "causes": causes,
        "minor": sorted(minor.values(), key=lambda r: -(r["gain"] if r["gain"] is not None else -math.inf)),
        "nominal": {"model": nominal_model_text(), "fit_pct": fit_nom, "residual": evidence},
        "extended": {"cause": cause, "causes": names, "model": model_text or nominal_model_text(),
                     "fit_pct": nrmse_fit_pct(ctx.y, yhat_ext), "heldout_fit_pct": full["fit_pct"],
                     "uses_t_act": uses_t_act, "notes": model_notes(ctx, final),
                     "estimated_with": nuisance},
        "gain": gain,
        "loop_ise": ({"experiment": sel.experiment.describe(), "threshold_pct": ISE_CHANGE_MIN,
                      "stochastic_seeds": STOCHASTIC_SEEDS,
                      "method": "the experiment simulated with the cause at its estimate against without it, "
                                "100 (ISE with - ISE without) / ISE without: added to the nominal loop, and removed "
                                "from the explanation (the named causes and the minor ones the estimates were made "
                                "with); the interval: each parameter at its 95 % interval's ends; a cause drawn at "
                                "random each sample (lost updates, a varying delay): the mean over the seeds, on "
                                "the same draws with and without"}
                     if sel.experiment is not None else None),
        "ranking": sel.ranking,
        "excluded": excluded,
        "delay_distribution": sel.mixing,
        "selection": {"criterion": "BIC (Gaussian output-error likelihood)", "margin": BIC_MARGIN,
                      "delta_bic": "BIC(model without the cause) - BIC(model with it); > margin: detectable",
                      "significance": {"fit_gain_min_points": FIT_GAIN_MIN, "ise_change_min_pct": ISE_CHANGE_MIN,
                                       "quantization_share_min": QUANTIZATION_SHARE,
                                       "rule": SIGNIFICANCE_RULE},
                      "interval_level": LEVEL, "max_causes": MAX_CAUSES},
        "notes": notes + (["t_act present: delays and lost updates read from it"] if t_act is not None else
                          ["no t_act: delays and lost updates inferred from y and u"]),
    }
