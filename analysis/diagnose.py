"""``canloop diagnose``: what the nominal simulation gets wrong in measured data, why, and what fixing it gains.

The seed paper's method made a tool: the paper found that the classical model (model 1, eqs. 7-11) misses the
variable sampling-to-actuation delay, named it, extended the model with a fractional dead time (model 2,
eqs. 12-19) and measured the gain (ISE, Table 1). Here, for any record:

1. Nominal simulation: the nominal plant (eq. 1 or ``--plant``) driven by the recorded u(k), held from t_k, the
   initial state fitted. Residual diagnostics (:mod:`.diagnose_evidence`): NRMSE fit, autocorrelation,
   cross-correlation with u (Ljung's bound), residual after large input changes, and where in time it is wrong.
2. Explanations (:mod:`.diagnose_causes`), model extensions with fitted parameters, composed along the signal path
   so that one extended model holds several causes. They are compared by BIC, -2 log L + k log N with the
   Gaussian output-error likelihood (the variance-components likelihood for the fractional delay), never by the
   in-sample fit: a cause is *detectable* when adding it lowers the BIC by more than ``BIC_MARGIN`` (10, "very
   strong" on Kass and Raftery's scale). Quantization is established by the data's structure (every value on one
   lattice). A varying delay and lost updates both make the input switch late; when both lead, the per-sample
   delay likelihoods decide (:func:`.diagnose_causes.mixing_comparison`): lost updates give delays of 0 or a full
   period (a two-point distribution), a fractional delay a continuous one (a Beta distribution on [0, h], which
   needs a log-likelihood ``MIXING_MARGIN`` above the two-point one).
3. The gain, on held-out data: 5-fold cross-validation over blocks of ``FOLD_BLOCK`` samples taken in turn (the
   causes' parameters fitted on four folds, the fifth predicted; the initial state, a nuisance of every model,
   fitted on the whole record), the simulation fit and the one-step prediction error (the ARX predictor of
   eqs. 20-21 around each model). For the delay causes also the control gain as the paper measured it: the loop
   simulated (:func:`canloop.sim.loop.simulate`) with the controller built on model 1 and on model 2, on the nominal
   plant with the diagnosed delay, ISE of each (mean of 5 seeds).
4. Practical significance: a detectable cause is *named* only when it matters, its held-out fit gain at least
   ``FIT_GAIN_MIN`` points or, for a delay, its ISE change at least ``ISE_CHANGE_MIN`` % (quantization: q^2/12 at
   least 10 % of the residual variance); detectable but negligible, it is reported under ``minor``. Causes are
   added greedily, best supported first, up to ``MAX_CAUSES``; then one made redundant by the others is dropped
   and one is swapped for a better supported one (:func:`_refine`). ``causes`` lists them in order of their gain
   (the held-out fit the model loses without each); ``cause`` is the first. A delay named for its ISE change
   must not predict held-out data worse than the model without it by ``FIT_GAIN_MIN`` points (:func:`controls`).
   A fractional delay fitted at its largest standard deviation (:func:`.diagnose_causes.at_sigma_bound`: delays
   of 0 or h) is no candidate beside the causes named so far; one varying by at most ``STEADY_DELAY_STD`` h is
   named ``constant_delay`` (with t_act by its measured spread, without by its estimate).
5. The estimates and their intervals come from the model that also holds the minor effects (``estimated_with``):
   a detectable effect left out biases the others.

When t_act is present it is used: the delays and lost updates are then measured, not inferred, and the delay /
loss explanations simulate the plant with the actual actuation instants. A canloop recording's samples are read
at their recorded instants (the sampling jitter of a node process, :class:`.ident.NominalPlant`).
"""

from __future__ import annotations

HELP = "find where the nominal model is wrong in measured data (CSV or MCAP), name the cause, measure the gain"

BIC_MARGIN = 10.0
MIXING_MARGIN = 1.0  # log-likelihood advantage a continuous delay distribution needs over "0 or a full period"
# a delay whose standard deviation is at most this fraction of h is named constant_delay (measured or estimated)
STEADY_DELAY_STD = 0.01
FOLDS = 5
# cross-validation folds are blocks of 5 samples taken in turn: every fold spans the record (an effect that shows
# in one part of it, a load step, a limit reached once, is seen by every fit), and neighbouring samples, whose
# errors a wrong model correlates, are held out together
FOLD_BLOCK = 5
MAX_CAUSES = 3
# practical significance (README, "Diagnosing measured data"): a detectable cause is named only when modelling it
# removes model error worth at least 1 % of the output's variation on held-out data, or, for a delay, changes
# the loop's ISE by at least 1 %
FIT_GAIN_MIN = 1.0  # NRMSE fit points, held out
ISE_CHANGE_MIN = 1.0  # percent of the ISE, model 2 against model 1 on the diagnosed delay
SIGNIFICANCE_RULE = ("named when delta BIC > margin (detectable) and the held-out simulation fit gains at least "
                     "fit_gain_min_points, or, for a delay cause, the ISE changes by at least ise_change_min_pct; "
                     "quantization when q^2/12 is at least quantization_share_min of the residual variance; "
                     "detectable but below: minor")


def add_arguments(parser) -> None:
    parser.add_argument("data", help="CSV with header t,y,u[,r,t_act] (any order) or an MCAP recording")
    parser.add_argument("--plant", metavar="NUM/DEN", help="nominal plant in s, any order, e.g. '1.5/1,0.5,1.5' (default eq. 1); a leading minus: "
                        "--plant=-1,1.5/1,1,1.5")
    parser.add_argument("--h", type=float, metavar="S", help="sampling period of the nominal model (default: from t)")
    parser.add_argument("--json", action="store_true", help="one JSON document on stdout")
    parser.add_argument("--plots", metavar="DIR", help="write PNG figures (outputs, residual diagnostics) to DIR")
    parser.add_argument("--html", metavar="FILE", help="write the diagnosis as one self-contained HTML report")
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
    html_path = None
    if args.html:
        from pathlib import Path

        from .replay import _atomic_target

        html_path = _atomic_target(Path(args.html))
    record = read_measured(args.data)
    if args.ignore_t_act:
        record.t_act = None
    report, arrays = diagnose(record, plant, args.h, control_gain=not args.no_control_gain)
    if args.plots:
        from .diagnose_plots import write_plots

        report["plots"] = write_plots(args.plots, report, arrays)
    if html_path is not None:
        from .diagnose_report import write_html

        report["html"] = write_html(html_path, report, arrays)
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
    notes = list(getattr(record, "notes", []) or [])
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
    ctx = dc.Context(nominal_plant, t_grid, record.y, record.u, t_act, nominal_plant.simulate(record.u),
                     jitter=nominal_plant.jitter if nominal_plant.jitter is not None or t_act is None
                     else record.t - t_grid)
    y = record.y

    nominal = dc.evaluate(ctx, dc.Model())
    e_nom = y - nominal.yhat
    evidence = residual_evidence(t_grid, e_nom, record.u)
    fit_nom = nrmse_fit_pct(y, nominal.yhat)
    log_n = math.log(n)

    def delta_bic(ev, ref) -> float:
        return 2 * (ev.loglik - ref.loglik) - (ev.n_params - ref.n_params) * log_n

    # -- candidates -------------------------------------------------------------------------------------------
    candidates = [c for c in dc.CAUSES if c != "quantization"]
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
    candidates = [c for c in candidates if c not in excluded]
    singles = {c: dc.fit_model(ctx, (c,)) for c in candidates}
    fits_by_set = {frozenset(): nominal, **{frozenset([c]): ev for c, ev in singles.items()}}

    # -- held-out gain: 5-fold cross-validation over blocks of FOLD_BLOCK samples taken in turn ------------------
    fold = (np.arange(n) // FOLD_BLOCK) % FOLDS
    heldout_cache: dict = {}

    def heldout(causes) -> dict:
        key = frozenset(causes)
        if key not in heldout_cache:
            start = fits_by_set[key].model
            pred = np.empty(n)
            for f_i in range(FOLDS):
                test = fold == f_i
                pred[test] = dc.heldout_prediction(ctx, tuple(key), ~test, start)[test]
            pred1 = one_step_prediction(nominal_plant.a, y, pred)
            skip = nominal_plant.order
            heldout_cache[key] = {
                "fit_pct": nrmse_fit_pct(y, pred),
                "rms": float(np.sqrt(np.mean((y - pred) ** 2))),
                "one_step_rms": float(np.sqrt(np.mean((y - pred1)[skip:] ** 2))),
                "yhat": pred,
            }
        return heldout_cache[key]

    def fit_set(causes, start=None, given=None):
        """The model of a set of causes, fitted from each cause's own fit, from ``start`` and from ``given`` (a
        model of some of them: the others searched given it), the best kept: coordinate descent can stop in a
        poor local optimum (a cause's own fit can hold another's effect: a delay fitted alone takes up a
        saturation's, and started there the pair does not find the loop's own small delay beside the limit)."""
        key = frozenset(causes)
        if key not in fits_by_set:
            own = dc.Model({c: singles[c].model.params[c] for c in causes})
            evs = [dc.fit_model(ctx, list(causes), start=own)]
            if start is not None and set(start.causes) == set(causes):
                evs.append(dc.fit_model(ctx, list(causes), start=start))
            if given is not None and given.causes and set(given.causes) < set(causes):
                evs.append(dc.fit_model(ctx, list(causes), start=given))
            fits_by_set[key] = max(evs, key=lambda ev: ev.loglik)
        return fits_by_set[key]

    control_cache: dict = {}

    def control_of(cause, ev) -> dict | None:
        if cause not in dc.DELAY_CAUSES or not control_gain:
            return None
        key = frozenset(ev.causes)
        if key not in control_cache:
            control_cache[key] = control_gain_ise(plant, h, cause, dc.estimates(ctx, ev)[cause], t_act, t_grid)
        return control_cache[key]

    # -- stage 1: each cause alone against the nominal model -----------------------------------------------------
    quant0 = dc.quantization_finding(ctx, nominal.lf.rss / n)
    ranking = []
    for c, ev in singles.items():
        est = dc.estimates(ctx, ev)[c]
        iv = dc.intervals(ctx, ev)[c]
        ranking.append({"cause": c, "delta_bic": delta_bic(ev, nominal), "structural": False, "estimate": est,
                        "interval": iv, "uncertainty": dc.half_widths(iv), "fit_pct": nrmse_fit_pct(y, ev.yhat),
                        "at_sigma_bound": c == "fractional_delay" and t_act is None and dc.at_sigma_bound(ev)})
    if quant0 is not None:
        ranking.append({"cause": "quantization", "delta_bic": None,
                        "structural": quant0["share"] >= dc.QUANTIZATION_SHARE, "estimate": {"step": quant0["step"]},
                        "interval": {"step": quant0["interval"]},
                        "uncertainty": dc.half_widths({"step": quant0["interval"]}),
                        "fit_pct": nrmse_fit_pct(y, dc.quantize(nominal.yhat, quant0["step"], quant0["offset"]))})
    # a fractional delay whose delays would be 0 or a full period is no candidate alone: after the others
    ranking.sort(key=lambda r: (not r["structural"], bool(r.get("at_sigma_bound")),
                                -(r["delta_bic"] if r["delta_bic"] is not None else -math.inf)))
    dbic0 = {r["cause"]: r["delta_bic"] for r in ranking if r["delta_bic"] is not None}
    exclusive = dc.EXCLUSIVE if t_act is not None else dc.EXCLUSIVE_BLIND
    mixing = None

    def timing_verdict(rest: list[str]) -> dict:
        """Without t_act, which of a fractional delay and lost updates explains the record beside the causes
        ``rest``: the per-sample delay distribution (decoded from the residual of ``rest``) decides.
        ``supports``: the one chosen (absent when the record has too few visible changes to tell)."""
        pair = ("fractional_delay", "packet_loss")
        verdict = {"alongside": list(rest), **dc.mixing_comparison(ctx, fit_set(rest) if rest else None)}
        if "loglik_beta" not in verdict:
            return verdict
        lossy = verdict["loglik_beta"] - verdict["loglik_two_point"] < MIXING_MARGIN
        return {**verdict, "supports": pair[1] if lossy else pair[0]}

    def decide_mixing(pool, score, base):
        """Without t_act, a fractional delay and packet loss the two best supported candidates: the loser of
        :func:`timing_verdict` is judged after the other."""
        nonlocal mixing
        pair = ("fractional_delay", "packet_loss")
        top2 = sorted(pool, key=lambda c: -score[c])[:2]
        if t_act is not None or set(top2) != set(pair) or not all(score[c] > BIC_MARGIN for c in pair):
            return None
        mixing = timing_verdict(list(base.causes))
        if "supports" not in mixing:
            return None
        return pair[0] if mixing["supports"] == pair[1] else pair[1]

    # -- greedy forward selection: statistically detectable, then practically significant -----------------------
    def forward(named, current):
        """Add causes while one is detectable and matters; returns the set, its fit, and the causes detectable
        but negligible alongside it (minor)."""
        named = list(named)
        while True:
            minor: dict[str, dict] = {}
            pool = [c for c in candidates if c not in named
                    and not any(ex <= frozenset(named + [c]) for ex in exclusive)]
            if not pool or len(named) >= MAX_CAUSES:
                return named, current, minor
            if named:
                fits = {c: fit_set(named + [c], start=current.model.with_(c, **singles[c].model.params[c]),
                                   given=current.model) for c in pool}
                score = {c: delta_bic(fits[c], current) for c in pool}
            else:
                fits = singles
                score = {c: dbic0[c] for c in pool}
            if "fractional_delay" in pool and dc.at_sigma_bound(fits["fractional_delay"]):
                # its delays would be 0 or a full period: no delay varying inside the period beside the causes
                # named so far (beside another one that takes up the misfit it may be one)
                pool.remove("fractional_delay")
                if not pool:
                    return named, current, minor
            loser = decide_mixing(pool, score, current)
            if loser is not None:
                # the supported one is judged first; the other only if that one turns out negligible
                winner = mixing["supports"]
                score[winner], score[loser] = max(score[winner], score[loser]), min(score[winner], score[loser])
                if not named:  # the ranking shows the supported one first
                    i, j = (next(i for i, r in enumerate(ranking) if r["cause"] == c)
                            for c in (mixing["supports"], loser))
                    if i > j:
                        ranking[i], ranking[j] = ranking[j], ranking[i]
            pick = None
            base = list(named)  # the named causes and the minor ones found so far at this stage
            for c in sorted(pool, key=lambda c: -score[c]):
                if score[c] <= BIC_MARGIN:
                    break
                gain_fit = heldout(named + [c])["fit_pct"] - heldout(named)["fit_pct"]
                if gain_fit >= FIT_GAIN_MIN:
                    pick = c
                    break
                with_c, d = fits[c], score[c]
                ise = None
                if c in dc.DELAY_CAUSES and len(base) > len(named):
                    # a delay named for its control gain must be detectable beyond the negligible effects better
                    # supported than it: a varying delay's likelihood can absorb their deviation after the input's
                    # changes, and its ISE change would then be the other effect's
                    if not any(ex <= frozenset(base + [c]) for ex in exclusive):
                        with_c = fit_set(base + [c], start=fit_set(base).model.with_(c, **singles[c].model.params[c]),
                                         given=fit_set(base).model)
                        d = delta_bic(with_c, fit_set(base))
                    if d > BIC_MARGIN and not any(ex <= frozenset(base + [c]) for ex in exclusive):
                        ctl = control_of(c, with_c)
                        ise = ctl.get("ise_reduction_pct") if ctl and ctl.get("available") else None
                    else:
                        continue
                else:
                    ctl = control_of(c, with_c)
                    ise = ctl.get("ise_reduction_pct") if ctl and ctl.get("available") else None
                if controls(ise, gain_fit):
                    pick = c
                    break
                minor[c] = _minor_entry(ctx, with_c, c, base, d, gain_fit, ise)
                base.append(c)
            if pick is None:
                return named, current, minor
            named.append(pick)
            current = fits[pick]

    named, current = [], nominal
    visited = set()
    for _ in range(4):
        named, current, minor = forward(named, current)
        visited.add(frozenset(named))
        refined, refined_fit = _refine(ctx, named, current, exclusive,
                                       plausible=sorted((c for c in candidates if (dbic0.get(c) or -math.inf)
                                                         > BIC_MARGIN), key=lambda c: -dbic0[c]),
                                       fit_set=fit_set, heldout=heldout, control_of=control_of, delta_bic=delta_bic,
                                       timing_verdict=timing_verdict)
        if frozenset(refined) in visited:  # unchanged, or back to a set already selected: stop there
            break
        named, current = refined, refined_fit

    for a, b in (dc.DELAY_CAUSES, dc.DELAY_CAUSES[::-1]):  # nested: one delay is reported, the better supported
        if a in minor and b in minor and (minor[a]["delta_bic"] or 0) < (minor[b]["delta_bic"] or 0):
            del minor[a]

    steady_iv = None
    if t_act is None and "fractional_delay" in named:
        # a delay that hardly varies is the constant delay it then is: the rule of the measured t_act (above).
        # Its mean is still known only as well as the varying delay's evidence says (the delays at the few input
        # changes that show it): the interval keeps that one
        std = dc.estimates(ctx, current)["fractional_delay"]["std_s"]
        if std <= STEADY_DELAY_STD * h:
            steady_iv = dc.intervals(ctx, current)["fractional_delay"]["mean_s"]
            steady = [("constant_delay" if c == "fractional_delay" else c) for c in named]
            start = current.model.without("fractional_delay").with_("constant_delay", delay_s=current.model.delay_s)
            named, current = steady, fit_set(steady, start=start)
            minor.pop("constant_delay", None)
            notes.append(f"the delay's standard deviation, {std * 1e3:.3g} ms, is at most {100 * STEADY_DELAY_STD:g} % "
                         "of h: named constant_delay (as when t_act is measured)")

    # -- the extended model, its causes in order of their gain --------------------------------------------------
    final = current
    # the estimates come from the model that also holds the effects detectable beside the named ones (minor):
    # leaving a detectable effect out biases the others' estimates (a saturation limit read low by the 8 % a
    # loop's own delay takes off each input step), while naming follows practical significance alone
    nuisance: list[str] = []
    for c in minor:
        if not any(ex <= frozenset(named + nuisance + [c]) for ex in exclusive):
            nuisance.append(c)
    estimator = final
    if nuisance:
        start = final.model
        for c in nuisance:
            start = start.with_(c, **singles[c].model.params[c])
        estimator = fit_set(named + nuisance, start=start)
    est_all = dc.estimates(ctx, estimator)
    iv_all = dc.intervals(ctx, estimator)
    if steady_iv is not None and "constant_delay" in iv_all:
        lo, hi = iv_all["constant_delay"]["delay_s"]
        iv_all["constant_delay"]["delay_s"] = [min(lo, steady_iv[0]), max(hi, steady_iv[1])]
    for c in nuisance:
        minor[c].update(estimate=est_all[c], interval=iv_all[c], uncertainty=dc.half_widths(iv_all[c]))
    full = heldout(named)
    causes = []
    for c in named:
        rest = [d for d in named if d != c]
        if rest:
            fit_set(rest, start=final.model.without(c))
        causes.append({"cause": c, "estimate": est_all[c], "interval": iv_all[c],
                       "uncertainty": dc.half_widths(iv_all[c]), "gain": full["fit_pct"] - heldout(rest)["fit_pct"]})
    causes.sort(key=lambda r: -r["gain"])
    yhat_ext = final.yhat
    held_ext = full["yhat"]
    # the residual variance the rounding error is compared with: the noise's (sigma_v of the variance components
    # when the model holds a fractional delay, whose varying part is not noise)
    quant = dc.quantization_finding(ctx, final.re[2] ** 2 if final.re is not None else final.lf.rss / n)
    if quant is not None:
        q_iv = {"step": quant["interval"]}
        q_gain = nrmse_fit_pct(y, dc.quantize(held_ext, quant["step"], quant["offset"])) - full["fit_pct"]
        share_txt = f"q^2/12 is {100 * quant['share']:.3g} % of the residual variance"
        if quant["share"] >= dc.QUANTIZATION_SHARE:
            causes.append({"cause": "quantization", "estimate": {"step": quant["step"]}, "interval": q_iv,
                           "uncertainty": dc.half_widths(q_iv), "gain": q_gain,
                           "residual_variance_share": quant["share"]})
            yhat_ext = dc.quantize(yhat_ext, quant["step"], quant["offset"])
        else:
            minor["quantization"] = {"cause": "quantization", "estimate": {"step": quant["step"]}, "interval": q_iv,
                                     "uncertainty": dc.half_widths(q_iv), "delta_bic": None, "alongside": list(named),
                                     "gain": q_gain, "ise_change_pct": None, "residual_variance_share": quant["share"],
                                     "why": f"all values on a lattice, but negligible: {share_txt} "
                                            f"(< {100 * dc.QUANTIZATION_SHARE:g} %)"}
    cause = causes[0]["cause"] if causes else "none"
    names = [r["cause"] for r in causes]

    for r in ranking:
        key = frozenset([r["cause"]])
        if key in heldout_cache:
            r["heldout_fit_pct"] = heldout_cache[key]["fit_pct"]

    nom_h = heldout([])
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
        "control": None,
    }
    if len(named) > 1:
        gain["prediction"]["over_single"] = None
        gain["over_single"] = {c: {"single_heldout_fit_pct": heldout([c])["fit_pct"],
                                   "fit_pct_gain": full["fit_pct"] - heldout([c])["fit_pct"]} for c in named}
    delay_named = [c for c in named if c in dc.DELAY_CAUSES]
    if delay_named and control_gain:
        gain["control"] = control_of(delay_named[0], final) if len(named) == 1 else control_gain_ise(
            plant, h, delay_named[0], est_all[delay_named[0]], t_act, t_grid)
    elif delay_named:
        notes.append("control gain not computed (--no-control-gain)")

    uses_t_act = t_act is not None and any(c in dc.TIMING_CAUSES for c in named)
    first = causes[0] if causes else {"estimate": {}, "uncertainty": {}, "interval": {}}
    model_text = "; ".join(dc.describe(ctx, r["cause"], r["estimate"]) for r in
                           sorted(causes, key=lambda r: dc.SIGNAL_PATH.index(r["cause"])))
    report = {
        "source": record.source,
        "input": {
            "kind": record.kind, "samples": n, "h_s": h, "duration_s": float(t_grid[-1] - t_grid[0]),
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
                     "fit_pct": nrmse_fit_pct(y, yhat_ext), "heldout_fit_pct": full["fit_pct"],
                     "uses_t_act": uses_t_act, "notes": dc.notes(ctx, final),
                     "estimated_with": nuisance},
        "gain": gain,
        "ranking": ranking,
        "excluded": excluded,
        "delay_distribution": mixing,
        "selection": {"criterion": "BIC (Gaussian output-error likelihood)", "margin": BIC_MARGIN,
                      "delta_bic": "BIC(model without the cause) - BIC(model with it); > margin: detectable",
                      "significance": {"fit_gain_min_points": FIT_GAIN_MIN, "ise_change_min_pct": ISE_CHANGE_MIN,
                                       "quantization_share_min": dc.QUANTIZATION_SHARE,
                                       "rule": SIGNIFICANCE_RULE},
                      "interval_level": dc.LEVEL, "max_causes": MAX_CAUSES},
        "notes": notes + (["t_act present: delays and lost updates read from it"] if t_act is not None else
                          ["no t_act: delays and lost updates inferred from y and u"]),
        "elapsed_s": time.perf_counter() - started,
    }
    arrays = {"t": t_grid, "y": y, "u": record.u, "nominal": nominal.yhat, "extended": yhat_ext,
              "heldout_extended": held_ext, "residual": e_nom}
    return _clean(report), arrays


def controls(ise, gain_fit) -> bool:
    """A delay that matters for its control gain: the ISE changes by at least ISE_CHANGE_MIN %, and the delay
    does not predict held-out data visibly worse than the model without it (by FIT_GAIN_MIN points or more): a
    delay model that does is not an explanation of the record, whatever its ISE (a varying delay at its largest
    variance, 0 or a full period, taking up misfit the data hold elsewhere)."""
    return ise is not None and abs(ise) >= ISE_CHANGE_MIN and gain_fit > -FIT_GAIN_MIN


def _minor_entry(ctx, ev, cause, alongside, dbic, gain_fit, ise) -> dict:
    from . import diagnose_causes as dc

    iv = dc.intervals(ctx, ev)[cause]
    why = f"held-out fit gain {gain_fit:+.3g} points < {FIT_GAIN_MIN:g}"
    if cause in dc.DELAY_CAUSES:
        if ise is not None and abs(ise) >= ISE_CHANGE_MIN:
            why += (f"; ISE change {ise:+.3g} %, but it predicts held-out data worse than the model without it "
                    f"(by {-gain_fit:.3g} >= {FIT_GAIN_MIN:g} points)")
        else:
            why += (f"; ISE change {ise:+.3g} % (|change| < {ISE_CHANGE_MIN:g} %)" if ise is not None
                    else "; control gain not computed (--no-control-gain): judged on the fit alone")
    where = f" alongside {' and '.join(alongside)}" if alongside else ""
    return {"cause": cause, "estimate": dc.estimates(ctx, ev)[cause], "interval": iv, "uncertainty": dc.half_widths(iv),
            "delta_bic": dbic, "alongside": list(alongside), "gain": gain_fit, "ise_change_pct": ise,
            "why": f"detectable{where} (delta BIC {dbic:.1f} > {BIC_MARGIN:g}) but negligible: {why}"}


def _refine(ctx, named, current, exclusive, plausible, fit_set, heldout, control_of, delta_bic, timing_verdict):
    """After the forward selection: drop a named cause the others make redundant (its removal costs no more than
    the BIC margin, or less than the significance thresholds), and swap a named cause for a plausible one
    (detectable alone; ``plausible`` is in the order of their support alone) when the model with it has the lower
    BIC and it matters. Twice at most."""
    import math

    from . import diagnose_causes as dc

    def bic(ev):
        return -2 * ev.loglik + ev.n_params * math.log(ctx.n)

    def matters(c, full, rest) -> bool:
        g = heldout(full)["fit_pct"] - heldout(rest)["fit_pct"]
        ctl = control_of(c, fit_set(full)) if c in dc.DELAY_CAUSES else None
        ise = ctl.get("ise_reduction_pct") if ctl and ctl.get("available") else None
        return g >= FIT_GAIN_MIN or controls(ise, g)

    named = list(named)
    for _ in range(2):
        changed = False
        if len(named) > 1:
            for c in list(named):
                rest = [d for d in named if d != c]
                ev_rest = fit_set(rest, start=current.model.without(c))
                if delta_bic(current, ev_rest) <= BIC_MARGIN or not matters(c, named, rest):
                    named, current, changed = rest, ev_rest, True
                    break
        best = None
        for c in named:
            rest = [d for d in named if d != c]
            for alt in plausible:
                trial = rest + [alt]
                if alt in named or any(ex <= frozenset(trial) for ex in exclusive):
                    continue
                if {alt, c} == {"fractional_delay", "packet_loss"}:
                    # timing_verdict decides between these two, read alongside the rest, when they are the two
                    # best supported alone (as in the forward selection)
                    if set(plausible[:2]) != {alt, c}:
                        continue
                    if timing_verdict(rest).get("supports") == alt:
                        ev = fit_set(trial, start=current.model.without(c))
                        if not (alt == "fractional_delay" and dc.at_sigma_bound(ev)) and matters(alt, trial, rest):
                            best = (trial, ev, alt, rest)
                            break
                    continue
                ev = fit_set(trial, start=current.model.without(c))
                if alt == "fractional_delay" and dc.at_sigma_bound(ev):
                    continue  # as in the forward selection
                # better supported, and not worse on held-out data by a significant amount (a likelihood that
                # absorbs misfit as variance, the fractional delay's, must not trade away a cause that predicts)
                if (bic(ev) < bic(current) and heldout(trial)["fit_pct"] > heldout(named)["fit_pct"] - FIT_GAIN_MIN
                        and (best is None or bic(ev) < bic(best[1]))):
                    best = (trial, ev, alt, rest)
            if best is not None and {best[2], c} == {"fractional_delay", "packet_loss"}:
                break
        if best is not None:
            trial, ev, alt, rest = best
            if matters(alt, trial, rest):
                named, current, changed = trial, ev, True
        elif (frozenset({"fractional_delay", "packet_loss"}) in exclusive and "fractional_delay" in named
              and {"constant_delay", "packet_loss"} <= set(plausible) and len(named) + 1 <= MAX_CAUSES):
            # blind, a varying delay holds no lost updates beside it; the one other explanation of inputs that
            # switch late by varying amounts, a constant delay with lost updates (delays of d or d + h), is one
            # swap away only as a pair: judged by the rule of a swap, each of the two mattering
            rest = [d for d in named if d != "fractional_delay"]
            trial = rest + ["constant_delay", "packet_loss"]
            start = current.model.without("fractional_delay").with_("constant_delay",
                                                                     delay_s=current.model.delay_s)
            ev = fit_set(trial, start=start)
            if (bic(ev) < bic(current) and heldout(trial)["fit_pct"] > heldout(named)["fit_pct"] - FIT_GAIN_MIN
                    and all(matters(c, trial, [d for d in trial if d != c])
                            for c in ("constant_delay", "packet_loss"))):
                named, current, changed = trial, ev, True
        if not changed:
            break
    return named, current


def nominal_model_text() -> str:
    return "nominal plant, u(k) held from t_k"


def control_gain_ise(plant, h, cause, estimate, t_act, t_grid, seeds: int = 5) -> dict:
    """ISE of the loop with the controller on model 1 and on model 2, on the nominal plant with the diagnosed
    delay (the measured sequence when t_act is present, else the Beta distribution on [0, h) with the estimated
    mean and standard deviation)."""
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
        spec = f"const:{estimate['delay_s']!r}"
        what = f"constant delay {estimate['delay_s']:.4g} s"
    else:
        if t_act is not None:
            tau = (t_act - t_grid)[np.isfinite(t_act)]
            what = f"the measured delay sequence ({tau.size} values)"
        else:
            mean, std = min(max(estimate["mean_s"], 0.0), h * (1 - 1e-9)), estimate["std_s"]
            rng = np.random.default_rng(0)
            m, v = mean / h, min((std / h) ** 2, 0.99 * (mean / h) * (1 - mean / h))
            if v <= 1e-12 or m <= 0:
                tau = np.full(400, mean)
            else:  # the Beta distribution on [0, h) with the estimated mean and standard deviation
                k = m * (1 - m) / v - 1
                tau = np.minimum(h * rng.beta(m * k, (1 - m) * k, 400), h * (1 - 1e-9))
            what = f"a Beta distribution on [0, h) with mean {mean:.4g} s, std {std:.3g} s"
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
    except ValueError as err:  # a plant the loop's controller cannot be built for (its order): said, not raised
        return {"available": False, "reason": f"the loop does not simulate with this plant ({err})"}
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
                "covered by it" if cause == "constant_delay" and estimate["delay_s"] >= h else None,
    }


def _fmt_est(est: dict, iv: dict) -> str:
    def one(k, v):
        lo_hi = iv.get(k)
        if lo_hi is None or None in lo_hi:
            return f"{k} = {v:.4g}"
        return f"{k} = {v:.4g} [{lo_hi[0]:.4g}, {lo_hi[1]:.4g}]"

    return ", ".join(one(k, v) for k, v in est.items())


def render(rep: dict) -> str:
    inp, nom, ev = rep["input"], rep["nominal"], rep["nominal"]["residual"]
    sig = rep["selection"]["significance"]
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
    lines.append(f"Extended model: {rep['extended']['model']}")
    if rep["extended"].get("estimated_with"):
        lines.append(f"  estimates from the model that also holds the minor {' and '.join(rep['extended']['estimated_with'])}"
                     " (detectable: leaving it out would bias them)")
    for note in rep["extended"]["notes"]:
        lines.append(f"  {note}")
    lines.append("")
    lines.append(f"Ranking, each cause alone (delta BIC = BIC nominal - BIC extension; detectable above "
                 f"{rep['selection']['margin']:g}; named when the held-out fit gains >= {sig['fit_gain_min_points']:g} "
                 f"point or a delay changes the ISE by >= {sig['ise_change_min_pct']:g} %):")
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
    if rep.get("html"):
        lines.append(f"report: {rep['html']}")
    return "\n".join(lines)
