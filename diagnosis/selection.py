"""Which causes a record holds: each alone, then a greedy forward selection refined by drops and swaps, made
again without its first choice.

Contract: a :class:`Selection` is made on a record's :class:`~.model.Context` with its candidate causes; it keeps
every fit it makes (a model per set of causes, its held-out prediction, its control gain), so that a set is
fitted once and the report reads the same fits the choice was made on. :meth:`Selection.rank_alone` ranks each
cause alone against the nominal model (``ranking``); :meth:`Selection.select` returns the named causes, their
fitted model and the causes detectable but negligible beside them (minor). The rule (the thresholds below and
the module docstring of :mod:`.diagnose`): detectable when delta BIC > ``BIC_MARGIN``, named when it also matters
(:func:`controls`, ``FIT_GAIN_MIN``). The independent fits are shared among ``workers`` processes
(:func:`canloop.forks.fork_map`), the same fits as in one: the choice does not depend on their number.

May import: numpy, :mod:`canloop.forks`, the diagnosis's model, searches, intervals, delay evidence, quantization,
residuals (the whiteness test) and control gain. Imported by: :mod:`.diagnose`.
"""

from __future__ import annotations

import math

import numpy as np

from canloop.forks import fork_map

from .causes import DELAY_CAUSES, EXCLUSIVE, EXCLUSIVE_BLIND
from .control_gain import ISE_CHANGE_MIN_PCT
from .fitting import nrmse_fit_pct, one_step_prediction
from .intervals import estimates, half_widths, intervals
from .model import Model
from .quantization import QUANTIZATION_SHARE, quantization_finding, quantize
from .residuals import WHITE_P, ljung_box
from .searches import fit_model, heldout_prediction
from .timing_evidence import mixing_comparison
from .variance_components import at_sigma_bound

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
# practical significance (docs/diagnosis.md): a detectable cause is named only when modelling it removes model
# error worth at least 1 % of the output's variation on held-out data, or it changes the ISE of the record's
# closed-loop experiment by at least 1 % (any cause: its own injection simulated with and without it)
FIT_GAIN_MIN = 1.0  # NRMSE fit points, held out
ISE_CHANGE_MIN = ISE_CHANGE_MIN_PCT  # percent of the ISE, the record's experiment with the cause against without it
SIGNIFICANCE_RULE = ("named when delta BIC > margin (detectable) and the held-out simulation fit gains at least "
                     "fit_gain_min_points, or the record's closed-loop experiment simulated with the cause at its "
                     "estimate changes the ISE by at least ise_change_min_pct against without it (each direction, added "
                     "to the nominal loop and removed from the explanation, at the bound of its 95 % range nearest "
                     "no change, the larger; 0 when the two are of opposite signs); quantization (on a lattice) when "
                     "q^2/12 is at least quantization_share_min of the residual variance or by the ISE rule; "
                     "detectable but below: minor")
PAIR = ("fractional_delay", "packet_loss")  # without t_act, told apart by the per-sample delays' distribution


class Selection:
    """The fits of one record's diagnosis and the choice made on them (see the module docstring)."""

    def __init__(self, ctx, plant, nominal, candidates, control_gain: bool, loop: dict | None = None,
                 experiment=None, workers: int = 1):
        self.ctx, self.plant, self.control_gain = ctx, plant, control_gain
        # processes that share the independent fits (:func:`canloop.forks.fork_map`): the same fits, sooner
        self.workers = workers
        # the record's closed-loop experiment (:class:`.control_gain.LoopExperiment`): every cause's ISE change
        self.experiment = experiment if control_gain else None
        self.loop = loop  # the loop's other fields (design, identification, reference, ...) for the control gain
        self.h, self.t_act, self.t_grid = ctx.plant.h, ctx.t_act, ctx.t
        self.y, self.n = ctx.y, ctx.n
        self.log_n = math.log(ctx.n)
        self.candidates = candidates
        self.nominal = nominal  # the nominal model evaluated (every delta BIC's reference)
        self.singles = {c: fit_model(ctx, (c,)) for c in candidates}
        self.fits_by_set = {frozenset(): nominal, **{frozenset([c]): ev for c, ev in self.singles.items()}}
        self.fold = (np.arange(self.n) // FOLD_BLOCK) % FOLDS
        self.heldout_cache: dict = {}
        self.ise_cache: dict = {}
        self.exclusive = EXCLUSIVE if self.t_act is not None else EXCLUSIVE_BLIND
        self.mixing = None
        self.ranking: list[dict] = []
        self.dbic0: dict = {}

    def delta_bic(self, ev, ref) -> float:
        return 2 * (ev.loglik - ref.loglik) - (ev.n_params - ref.n_params) * self.log_n

    # -- held-out gain: 5-fold cross-validation over blocks of FOLD_BLOCK samples taken in turn ------------------
    def heldout(self, causes) -> dict:
        """The held-out prediction of the set ``causes``, each fold's fit started from the set's own fit (made
        here when no step before asked for it: the pair swap's ``_matters`` reads sets it did not fit)."""
        key = frozenset(causes)
        if key not in self.heldout_cache:
            ctx, y = self.ctx, self.y
            start = self.fit_set(key).model

            def fold(f_i):
                test = self.fold == f_i
                return heldout_prediction(ctx, tuple(key), ~test, start)[test]

            pred = np.empty(self.n)
            workers = self.workers if dear(key, not ctx.measured_timing, heldout=True) else 1
            for f_i, p in enumerate(fork_map(fold, range(FOLDS), workers)):
                pred[self.fold == f_i] = p
            pred1 = one_step_prediction(ctx.plant.a, y, pred)
            skip = ctx.plant.order
            self.heldout_cache[key] = {
                "fit_pct": nrmse_fit_pct(y, pred),
                "rms": float(np.sqrt(np.mean((y - pred) ** 2))),
                "one_step_rms": float(np.sqrt(np.mean((y - pred1)[skip:] ** 2))),
                "yhat": pred,
            }
        return self.heldout_cache[key]

    def fit_set(self, causes, start=None, given=None):
        """The model of a set of causes, fitted from each cause's own fit, from ``start`` and from ``given`` (a
        model of some of them: the others searched given it), the best kept: coordinate descent can stop in a
        poor local optimum (a cause's own fit can hold another's effect: a delay fitted alone takes up a
        saturation's, and started there the pair does not find the loop's own small delay beside the limit)."""
        key = frozenset(causes)
        if key not in self.fits_by_set:
            self.fits_by_set[key] = self._fit_new(causes, start, given)
        return self.fits_by_set[key]

    def fit_sets(self, requests) -> None:
        """:meth:`fit_set` of each request (causes, start, given) whose set has no fit yet, every start of every
        set one task shared among :attr:`workers` processes when one of them is dear (:func:`dear`): the same fits as
        one after the other (each is a function of the singles and its own start alone). The dear tasks are taken
        first, so that no process is left with one of them when the others are done."""
        todo = {}
        for causes, start, given in requests:
            key = frozenset(causes)
            if key not in self.fits_by_set and key not in todo:
                todo[key] = (list(causes), self._starts(causes, start, given))
        tasks = [(key, i) for key, (_, starts) in todo.items() for i in range(len(starts))]
        blind = not self.ctx.measured_timing
        tasks.sort(key=lambda task: not dear(task[0], blind))  # the dear first; stable: else the requests' order
        workers = self.workers if any(dear(key, blind) for key in todo) else 1
        evs = fork_map(lambda task: fit_model(self.ctx, todo[task[0]][0], start=todo[task[0]][1][task[1]]), tasks,
                       workers)
        by_set: dict = {key: [None] * len(starts) for key, (_, starts) in todo.items()}
        for (key, i), ev in zip(tasks, evs):
            by_set[key][i] = ev
        for key, fits in by_set.items():
            self.fits_by_set[key] = max(fits, key=lambda ev: ev.loglik)  # the first of the best, as one by one

    def _starts(self, causes, start, given) -> list[Model]:
        """A set's starts (:meth:`fit_set`): each cause's own fit, ``start`` when it holds the set's causes, and
        ``given`` when it holds some of them; a start equal to one before it left out (the same fit: fitted from
        the first, the first of the best kept)."""
        starts = [Model({c: self.singles[c].model.params[c] for c in causes})]
        if start is not None and set(start.causes) == set(causes):
            starts.append(start)
        if given is not None and given.causes and set(given.causes) < set(causes):
            starts.append(given)
        unique: dict = {}
        for s in starts:
            unique.setdefault(s.key(), s)
        return list(unique.values())

    def _fit_new(self, causes, start, given):
        """The best of a set's fits from each of its starts (:meth:`fit_set`), the first of the best on a tie."""
        workers = self.workers if dear(causes, not self.ctx.measured_timing) else 1
        evs = fork_map(lambda s: fit_model(self.ctx, list(causes), start=s), self._starts(causes, start, given),
                       workers)
        return max(evs, key=lambda ev: ev.loglik)

    def refit_without(self, rest, current, cause):
        """The model of ``rest`` (``current``'s causes but ``cause``) at its best: the one fitted before, or the
        one fitted from ``current``'s estimates of ``rest``, whichever has the higher likelihood (kept for the set
        from then on). A cause's delta BIC beside the others is measured against the others at their best: the
        others' fit made before it was added can sit in a poorer local optimum than the one the fit with it
        finds, and the difference, which is the others' and not its own, would then count as its support (every
        candidate added to a saturation with lost updates gaining the same 572 in BIC, a load step, a deadzone and
        a constant delay alike)."""
        key = frozenset(rest)
        if key not in self.fits_by_set:
            return self.fit_set(rest, start=current.model.without(cause))
        ev = fit_model(self.ctx, list(rest), start=current.model.without(cause))
        if ev.loglik > self.fits_by_set[key].loglik:
            self.fits_by_set[key] = ev
            self.heldout_cache.pop(key, None)  # its held-out prediction starts from the set's fit
        return self.fits_by_set[key]

    def ise_of(self, cause, ev) -> float | None:
        """The ISE change of ``cause`` in the fitted model ``ev``, the rule's: the record's experiment with the
        cause against without it, added to the nominal loop and removed from ``ev``'s other causes (at their
        estimates), over the 95 % range its estimate's interval gives, the bound nearest to no change
        (:meth:`.control_gain.LoopExperiment.rule_change`); None without the experiment or where it cannot say."""
        if self.experiment is None:
            return None
        key = (cause, frozenset(ev.causes), ev.loglik)
        if key not in self.ise_cache:
            est = estimates(self.ctx, ev)
            self.ise_cache[key] = self.experiment.rule_change(cause, est[cause], intervals(self.ctx, ev)[cause],
                                                              {d: est[d] for d in ev.causes if d != cause})
        return self.ise_cache[key]

    def allowed(self, causes) -> bool:
        """No two causes one record cannot hold together."""
        return not any(ex <= frozenset(causes) for ex in self.exclusive)

    # -- stage 1: each cause alone against the nominal model -----------------------------------------------------
    def rank_alone(self) -> list[dict]:
        ctx, y, nominal, t_act = self.ctx, self.y, self.nominal, self.t_act
        quant0 = quantization_finding(ctx, nominal.lf.rss / self.n)
        ranking = []
        for c, ev in self.singles.items():
            est = estimates(ctx, ev)[c]
            iv = intervals(ctx, ev)[c]
            ranking.append({"cause": c, "delta_bic": self.delta_bic(ev, nominal), "structural": False,
                            "estimate": est, "interval": iv, "uncertainty": half_widths(iv),
                            "fit_pct": nrmse_fit_pct(y, ev.yhat),
                            "at_sigma_bound": c == "fractional_delay" and t_act is None and at_sigma_bound(ev)})
        if quant0 is not None:
            ranking.append({"cause": "quantization", "delta_bic": None,
                            "structural": quant0["share"] >= QUANTIZATION_SHARE, "estimate": {"step": quant0["step"]},
                            "interval": {"step": quant0["interval"]},
                            "uncertainty": half_widths({"step": quant0["interval"]}),
                            "fit_pct": nrmse_fit_pct(y, quantize(nominal.yhat, quant0["step"], quant0["offset"]))})
        # a fractional delay whose delays would be 0 or a full period is no candidate alone: after the others
        ranking.sort(key=lambda r: (not r["structural"], bool(r.get("at_sigma_bound")),
                                    -(r["delta_bic"] if r["delta_bic"] is not None else -math.inf)))
        self.ranking = ranking
        self.dbic0 = {r["cause"]: r["delta_bic"] for r in ranking if r["delta_bic"] is not None}
        return ranking

    def timing_verdict(self, rest: list[str]) -> dict:
        """Without t_act, which of a fractional delay and lost updates explains the record beside the causes
        ``rest``: the per-sample delay distribution (decoded from the residual of ``rest``) decides.
        ``supports``: the one chosen (absent when the record has too few visible changes to tell)."""
        verdict = {"alongside": list(rest), **mixing_comparison(self.ctx, self.fit_set(rest) if rest else None)}
        if "loglik_beta" not in verdict:
            return verdict
        supports = mixing_supports(verdict)
        return verdict if supports is None else {**verdict, "supports": supports}

    def decide_mixing(self, pool, score, base):
        """Without t_act, a fractional delay and packet loss the two best supported candidates: the loser of
        :meth:`timing_verdict` is judged after the other."""
        top2 = sorted(pool, key=lambda c: -score[c])[:2]
        if self.t_act is not None or set(top2) != set(PAIR) or not all(score[c] > BIC_MARGIN for c in PAIR):
            return None
        self.mixing = self.timing_verdict(list(base.causes))
        if "supports" not in self.mixing:
            return None
        return PAIR[0] if self.mixing["supports"] == PAIR[1] else PAIR[1]

    # -- greedy forward selection: statistically detectable, then practically significant -----------------------
    def forward(self, named, current):
        """Add causes while one is detectable and matters; returns the set, its fit, and the causes detectable
        but negligible alongside it (minor)."""
        named = list(named)
        while True:
            minor: dict[str, dict] = {}
            pool = [c for c in self.candidates if c not in named and self.allowed(named + [c])]
            if not pool or len(named) >= MAX_CAUSES:
                return named, current, minor
            if named:
                requests = {c: (named + [c], current.model.with_(c, **self.singles[c].model.params[c]),
                                current.model) for c in pool}
                self.fit_sets(requests.values())
                fits = {c: self.fit_set(*requests[c]) for c in pool}
                score = {c: self.delta_bic(fits[c], current) for c in pool}
            else:
                fits = self.singles
                score = {c: self.dbic0[c] for c in pool}
            if "fractional_delay" in pool and at_sigma_bound(fits["fractional_delay"]):
                # its delays would be 0 or a full period: no delay varying inside the period beside the causes
                # named so far (beside another one that takes up the misfit it may be one)
                pool.remove("fractional_delay")
                if not pool:
                    return named, current, minor
            loser = self.decide_mixing(pool, score, current)
            if loser is not None:
                # the supported one is judged first; the other only if that one turns out negligible
                winner = self.mixing["supports"]
                score[winner], score[loser] = max(score[winner], score[loser]), min(score[winner], score[loser])
                if not named:  # the ranking shows the supported one first
                    ranking = self.ranking
                    i, j = (next(i for i, r in enumerate(ranking) if r["cause"] == c) for c in (winner, loser))
                    if i > j:
                        ranking[i], ranking[j] = ranking[j], ranking[i]
            pick = self._first_that_matters(named, pool, fits, score, minor)
            if pick is None:
                return named, current, minor
            named.append(pick)
            current = fits[pick]

    def _first_that_matters(self, named, pool, fits, score, minor):
        """The best supported cause of ``pool`` that is detectable beside ``named`` and matters; the detectable
        ones before it that do not go to ``minor``. At the first step (nothing named), once the causes detectable
        alone are judged, those that were not are scored again beside the minor ones found (:meth:`_rescored`),
        and one detectable only with them is judged with them: its held-out gain is the one it adds to them."""
        base = list(named)  # the named causes and the minor ones found so far at this stage
        score = dict(score)
        queue = sorted(pool, key=lambda c: -score[c])
        rescored = False
        while queue:
            if score[queue[0]] <= BIC_MARGIN:
                if rescored or named or not base:
                    break
                # the first step: the causes not detectable alone, scored again beside the minor effects found (a
                # cause can show only with one of them: a sensor bias that a load step later takes back, each
                # alone barely visible). Only there: beside named causes the sets would be of three and four, each
                # fit dearer, for a case (two effects that cancel beside a third) no record has shown
                queue = self._rescored(base, queue, score)
                rescored = True
                continue
            c = queue.pop(0)
            # a cause that shows only beside the minor effects (rescored) predicts only with them
            ref = base if rescored else named
            gain_fit = self.heldout(ref + [c])["fit_pct"] - self.heldout(ref)["fit_pct"]
            if gain_fit >= FIT_GAIN_MIN:
                return c
            with_c, d = fits[c], score[c]
            ise = None
            if len(base) > len(named) and (self.allowed(base + [c]) or c in DELAY_CAUSES):
                # a cause named for its ISE change must be detectable beyond the negligible effects better
                # supported than it: fitted alone it can take up their deviation (a varying delay's likelihood
                # after the input's changes; a limit just below the largest input for a gain 0.3 % low), and its
                # ISE change, read where the loop's inputs go beyond the record's, would then be theirs
                if self.allowed(base + [c]):
                    with_c = self.fit_set(base + [c],
                                          start=self.fit_set(base).model.with_(c, **self.singles[c].model.params[c]),
                                          given=self.fit_set(base).model)
                    d = self.delta_bic(with_c, self.fit_set(base))
                if not (d > BIC_MARGIN and self.allowed(base + [c])):
                    continue
            ise = self.ise_of(c, with_c)
            if controls(ise, gain_fit):
                return c
            minor[c] = _minor_entry(self.ctx, with_c, c, base, d, gain_fit, ise)
            base.append(c)
        return None

    def _rescored(self, base, queue, score) -> list[str]:
        """The causes of ``queue`` that ``base`` can hold, their ``score`` made their delta BIC beside ``base``
        (the fits shared among the workers), in the order of it."""
        ref = self.fit_set(base)
        queue = [c for c in queue if self.allowed(base + [c])]
        requests = [(base + [c], ref.model.with_(c, **self.singles[c].model.params[c]), ref.model) for c in queue]
        self.fit_sets(requests)
        for c, request in zip(queue, requests):
            score[c] = self.delta_bic(self.fit_set(*request), ref)
        return sorted(queue, key=lambda c: -score[c])

    def select(self):
        """Forward selection and refinement in turn until the set repeats (4 rounds at most), then once more
        without the first cause chosen (:meth:`_restart`) when two or more are named, or one that leaves a misfit
        (:meth:`_misfit`); returns (named causes, their fitted model, the minor causes)."""
        named, current, minor = self._select_from([], self.nominal)
        if len(named) > 1 or (named and self._misfit(named, current)):
            named, current, minor = self._restart(named, current, minor)
        for a, b in (DELAY_CAUSES, DELAY_CAUSES[::-1]):  # nested: one delay is reported, the better supported
            if a in minor and b in minor and (minor[a]["delta_bic"] or 0) < (minor[b]["delta_bic"] or 0):
                del minor[a]
        return named, current, minor

    def _misfit(self, named, current) -> bool:
        """Whether one named cause leaves a residual the report would call not white (Ljung-Box p below
        :data:`.residuals.WHITE_P`): an explanation that misses something, whose selection is made again without it
        (:meth:`_restart`). Two effects that cancel, a sensor bias that a load step later takes back, are each barely
        visible alone, and a cause that mimics their sum is chosen first (lost updates, decoded where the bias
        shows). A varying delay is not asked: its residual is correlated after the input's changes by its own
        model (the variance components), white or not. No threshold of its own."""
        if named[0] == "fractional_delay":
            return False
        return ljung_box(self.y - current.yhat)[2] < WHITE_P

    def _select_from(self, named, current):
        plausible = sorted((c for c in self.candidates if (self.dbic0.get(c) or -math.inf) > BIC_MARGIN),
                           key=lambda c: -self.dbic0[c])
        visited = set()
        minor: dict = {}
        for _ in range(4):
            named, current, minor = self.forward(named, current)
            visited.add(frozenset(named))
            refined, refined_fit = self.refine(named, current, plausible)
            if frozenset(refined) in visited:  # unchanged, or back to a set already selected: stop there
                break
            named, current = refined, refined_fit
        return named, current, minor

    def _restart(self, named, current, minor):
        """The selection made again without the first cause the forward selection chose (then with it allowed
        back, from the set found), the better of the two kept by the swap rule (:meth:`_better`: the lower BIC,
        and a held-out fit not ``FIT_GAIN_MIN`` points worse). The greedy's first step is the one most exposed
        to taking up other causes' effects: a cause fitted alone to a record of two holds what it can of both (a
        saturation's limit read low takes up a deadzone and a load step), the others are then judged beside it,
        and a drop or a swap of one cause at a time does not reach the pair that is there. No threshold of its
        own."""
        first = named[0]
        kept = (self.candidates, list(self.ranking), self.mixing)
        self.candidates = [c for c in kept[0] if c != first]
        try:
            alt, alt_fit, alt_minor = self._select_from([], self.nominal)
        finally:
            self.candidates = kept[0]
        if alt:
            alt, alt_fit, alt_minor = self._select_from(alt, alt_fit)  # the first cause may come back beside them
        if alt and frozenset(alt) != frozenset(named) and self._better(alt_fit, current, alt, named):
            return alt, alt_fit, alt_minor
        self.ranking[:], self.mixing = kept[1], kept[2]
        return named, current, minor

    def bic(self, ev) -> float:
        return self._bic(ev)

    def _bic(self, ev) -> float:
        return -2 * ev.loglik + ev.n_params * math.log(self.ctx.n)

    def _matters(self, c, full, rest) -> bool:
        g = self.heldout(full)["fit_pct"] - self.heldout(rest)["fit_pct"]
        return g >= FIT_GAIN_MIN or controls(self.ise_of(c, self.fit_set(full)), g)

    def _better(self, ev, current, trial, named) -> bool:
        """Better supported, and not worse on held-out data by a significant amount (a likelihood that absorbs
        misfit as variance, the fractional delay's, must not trade away a cause that predicts). Blind, a varying
        delay in place of lost updates is judged by the BIC alone, as in the refinement's swap of the two
        explanations of late switching: the varying delay predicts held-out data with its mean alone and the lost
        updates are decoded from the whole record, so the held-out fit leans to the losses by construction."""
        if self._bic(ev) >= self._bic(current):
            return False
        if (self.t_act is None and "fractional_delay" in trial and "fractional_delay" not in named
                and "packet_loss" in named and "packet_loss" not in trial):
            return True
        return self.heldout(trial)["fit_pct"] > self.heldout(named)["fit_pct"] - FIT_GAIN_MIN

    def refine(self, named, current, plausible):
        """After the forward selection: drop a named cause the others make redundant (its removal costs no more
        than the BIC margin, or less than the significance thresholds), and swap a named cause for a plausible one
        (detectable alone; ``plausible`` is in the order of their support alone) when the model with it has the
        lower BIC and it matters. Blind, a varying delay and a constant delay with lost updates are swapped for
        each other both ways by the lower BIC alone. Twice at most."""
        named = list(named)
        for _ in range(2):
            changed = False
            if len(named) > 1:
                for c in list(named):
                    rest = [d for d in named if d != c]
                    ev_rest = self.refit_without(rest, current, c)
                    if self.delta_bic(current, ev_rest) <= BIC_MARGIN or not self._matters(c, named, rest):
                        named, current, changed = rest, ev_rest, True
                        break
            best = self._best_swap(named, current, plausible)
            if best is not None:
                trial, ev, alt, rest = best
                if self._matters(alt, trial, rest):
                    named, current, changed = trial, ev, True
            elif frozenset(PAIR) in self.exclusive and (other := other_late_switching(named, current.model)):
                # blind, a varying delay holds no lost updates beside it; the one other explanation of inputs that
                # switch late by varying amounts, a constant delay with lost updates (delays of d or d + h), is one
                # swap away only as a pair. Both ways judged by the lower BIC alone, each cause swapped in
                # mattering: the held-out fit is no evidence between the two (:func:`undecided`), a varying delay
                # predicting held-out data with its mean alone, lost updates decoded from the whole record
                trial, rest, start = other
                if "fractional_delay" in named:
                    if {"constant_delay", "packet_loss"} <= set(plausible) and len(trial) <= MAX_CAUSES:
                        ev = self.fit_set(trial, start=start)
                        if (self._bic(ev) < self._bic(current)
                                and all(self._matters(c, trial, [d for d in trial if d != c])
                                        for c in ("constant_delay", "packet_loss"))):
                            named, current, changed = trial, ev, True
                elif "fractional_delay" in self.candidates and self.allowed(trial):
                    ev = self.fit_set(trial)
                    if (self._bic(ev) < self._bic(current) and not at_sigma_bound(ev)
                            and self._matters("fractional_delay", trial, rest)):
                        named, current, changed = trial, ev, True
            if not changed:
                break
        return named, current

    def _best_swap(self, named, current, plausible):
        """(trial set, its fit, the cause swapped in, the others) of the best swap of a named cause for a plausible
        one, or None."""
        best = None
        for c in named:
            rest = [d for d in named if d != c]
            alts = [alt for alt in plausible if alt not in named and self.allowed(rest + [alt])]
            for i, alt in enumerate(alts):
                trial = rest + [alt]
                if {alt, c} == set(PAIR):
                    # timing_verdict decides between these two, read alongside the rest, when they are the two
                    # best supported alone (as in the forward selection)
                    if set(plausible[:2]) != {alt, c}:
                        continue
                    if self.timing_verdict(rest).get("supports") == alt:
                        ev = self.fit_set(trial, start=current.model.without(c))
                        if not (alt == "fractional_delay" and at_sigma_bound(ev)) and self._matters(alt, trial, rest):
                            best = (trial, ev, alt, rest)
                            break
                    continue
                if frozenset(trial) not in self.fits_by_set:
                    # the fits this loop makes in turn up to the pair's (which may end it), shared among the workers
                    j = next((k for k in range(i, len(alts)) if {alts[k], c} == set(PAIR)), len(alts))
                    self.fit_sets([(rest + [a], current.model.without(c), None) for a in alts[i:j]])
                ev = self.fit_set(trial, start=current.model.without(c))
                if alt == "fractional_delay" and at_sigma_bound(ev):
                    continue  # as in the forward selection
                if self._better(ev, current, trial, named) and (best is None or self._bic(ev) < self._bic(best[1])):
                    best = (trial, ev, alt, rest)
            if best is not None and {best[2], c} == set(PAIR):
                break
        return best


def dear(causes, blind: bool, heldout: bool = False) -> bool:
    """Whether a fit of ``causes`` (``heldout``: a held-out fold's) costs more than a fork (about 5 ms): one that
    decodes lost updates (blind), or a varying delay's variance-components fit (blind, not a fold's: a fold fits
    its mean by output error). Measured on the ``--cli`` benchmark's 20 records: those fits 16-38 ms median, the
    lost updates' folds 26 ms; every other fit 3 ms, every other fold 2 ms. A map of cheaper tasks runs in this
    process: forking it cost a single-cause record 13 % of its time."""
    return blind and ("packet_loss" in causes or (not heldout and "fractional_delay" in causes))


def mixing_supports(verdict: dict) -> str | None:
    """Which of a varying delay and lost updates the per-sample delay distribution supports
    (:func:`canloop.diagnosis.timing_evidence.mixing_comparison`'s log likelihoods over ``samples`` visible
    changes), or None when it cannot tell and the fits' BIC order the two.

    The Beta family holds the two-point one ("0 or a full period") as its limit, so its likelihood is never lower.
    A varying delay needs the Beta's advantage to reach MIXING_MARGIN. Lost updates need that advantage not to pay
    for the Beta's second parameter at BIC's price (log(samples) / 2) by the same margin: with few visible changes
    (a slow plant's, whose response to a change shows over more samples than the evidence reads) a two-point
    distribution is no evidence of its own. No threshold of its own: BIC's penalty and MIXING_MARGIN."""
    advantage = verdict["loglik_beta"] - verdict["loglik_two_point"]
    if advantage >= MIXING_MARGIN:
        return PAIR[0]
    if advantage - 0.5 * math.log(verdict["samples"]) <= -MIXING_MARGIN:
        return PAIR[1]
    return None


def other_late_switching(named, model: Model):
    """Blind, the other explanation of inputs that switch late by varying amounts in the set ``named``, fitted as
    ``model``: a varying delay for a constant delay with lost updates (delays of d or d + h), or the other way
    round. (The set with it in their place, the causes kept, a start for its fit or None), or None when ``named``
    holds neither."""
    if "fractional_delay" in named:
        rest = [c for c in named if c != "fractional_delay"]
        start = model.without("fractional_delay").with_("constant_delay", delay_s=model.delay_s)
        return rest + ["constant_delay", "packet_loss"], rest, start
    if {"constant_delay", "packet_loss"} <= set(named):
        rest = [c for c in named if c not in ("constant_delay", "packet_loss")]
        return rest + ["fractional_delay"], rest, None
    return None


def undecided(delta_bic: float, heldout_alt_pct: float, heldout_named_pct: float,
              alternative_varies: bool) -> str | None:
    """Whether a record cannot choose between the named set and the other explanation of late switching, blind
    (``delta_bic``: the alternative's BIC minus the named set's; the held-out fits of each; ``alternative_varies``:
    the alternative is the one with the varying delay). "alike" when, by the rule's own thresholds, the alternative
    is neither detectably worse (delta BIC <= BIC_MARGIN) nor visibly different on held-out data (within
    FIT_GAIN_MIN points). "opposite" when neither is better than the other by the swap rule
    (:meth:`Selection._better`: a lower BIC and a held-out fit not FIT_GAIN_MIN points worse), the two criteria
    pointing opposite ways, except where the alternative's only advantage is a better held-out fit than a varying
    delay's: that prediction uses the varying delay's mean alone and so disfavours it by construction, and is no
    evidence against it. None when one of them is better. No threshold of its own."""
    if delta_bic <= BIC_MARGIN and abs(heldout_alt_pct - heldout_named_pct) < FIT_GAIN_MIN:
        return "alike"
    alt_better = delta_bic < 0 and heldout_alt_pct > heldout_named_pct - FIT_GAIN_MIN
    named_better = delta_bic > 0 and heldout_named_pct > heldout_alt_pct - FIT_GAIN_MIN
    if alt_better or named_better or (delta_bic > 0 and not alternative_varies):
        return None
    return "opposite"


def controls(ise, gain_fit) -> bool:
    """A cause that matters for the loop: its ISE change is at least ISE_CHANGE_MIN % in magnitude, and it does
    not predict held-out data visibly worse than the model without it (by FIT_GAIN_MIN points or more): a model
    that does is not an explanation of the record, whatever its ISE (a varying delay at its largest variance, 0 or
    a full period, taking up misfit the data hold elsewhere)."""
    return ise is not None and abs(ise) >= ISE_CHANGE_MIN and gain_fit > -FIT_GAIN_MIN


def _minor_entry(ctx, ev, cause, alongside, dbic, gain_fit, ise) -> dict:
    iv = intervals(ctx, ev)[cause]
    why = f"held-out fit gain {gain_fit:+.3g} points < {FIT_GAIN_MIN:g}"
    if ise is not None and abs(ise) >= ISE_CHANGE_MIN:
        why += (f"; ISE change {ise:+.3g} %, but it predicts held-out data worse than the model without it "
                f"(by {-gain_fit:.3g} >= {FIT_GAIN_MIN:g} points)")
    else:
        why += (f"; ISE change {ise:+.3g} %: below {ISE_CHANGE_MIN:g} % in magnitude within its 95 % range"
                + (" (or the two directions, added to the nominal loop and removed from the explanation, are of "
                   "opposite signs)" if ise == 0.0 else "")
                if ise is not None else "; ISE change not computed: judged on the fit alone")
    where = f" alongside {' and '.join(alongside)}" if alongside else ""
    return {"cause": cause, "estimate": estimates(ctx, ev)[cause], "interval": iv, "uncertainty": half_widths(iv),
            "delta_bic": dbic, "alongside": list(alongside), "gain": gain_fit, "ise_change_pct": ise,
            "why": f"detectable{where} (delta BIC {dbic:.1f} > {BIC_MARGIN:g}) but negligible: {why}"}
