"""What a cause does to the loop: the record's closed-loop experiment simulated with and without it.

Contract: a :class:`LoopExperiment` is the experiment of one record (a canloop recording's own configuration, or,
for a CSV, the loop's experiment over the record's duration), made *nominal*: no injected delay (``ref``: the loop's
own computation and bus delays only), no hidden plant effect, no bus fault; the recorded noise, the controller, its
compensator and supervision as recorded. :meth:`LoopExperiment.ise` simulates it
(:func:`canloop.sim.loop.simulate`) with a set of causes at given estimates, each cause mapped onto the simulation's
own injection (a delay sequence, or a field of :class:`canloop.plant.effects.PlantEffects`), and returns the ISE
(the mean over :data:`STOCHASTIC_SEEDS` seeds when a cause is drawn at random each sample: lost updates, a varying
delay; the same draws with and without the cause). :meth:`LoopExperiment.change` is a cause's ISE change,
100 (ISE with - ISE without) / ISE without, beside a set of other causes; :meth:`LoopExperiment.cause_report`
both directions (added to the nominal loop; removed from the full explanation) with the interval the estimate's
interval gives. An experiment that cannot say (a record too short for the ISE window, a plant the loop does not
simulate with, a loop that diverges with and without the cause) says why, for that cause.

It replaces the paper's own measure of a delay (Table 2: the controller on model 1 against model 2 on the diagnosed
delay), which the diagnosis used to ask of a delay alone: that measure says what compensating a delay gains, not
what the cause costs, and asks nothing of a loss, a limit or a bias.

Nothing is left behind (a delay file written for a varying delay is removed).

May import: numpy, :mod:`canloop.config`, :mod:`canloop.plant`, :mod:`canloop.sim`. Imported by: the selection and
:mod:`.diagnose`.
"""

from __future__ import annotations

import math
import os
import tempfile

import numpy as np

# a cause drawn at random each sample (which updates are lost, each sample's delay) changes the ISE by its draw as
# well as by its size: its change is the mean over this many seeds, with and without on the same draws (common
# random numbers), reported with the seeds' standard error. The change is heavy-tailed (a lost update at a
# reference step costs far more than one elsewhere: 17 % of the updates lost on the paper's loop, 20 seeds, changes
# from -3 % to +81 %, mean +18 %, the means of blocks of 5 seeds +5 % to +25 %): 5 seeds do not measure it to a
# point, but they judge it against 1 %, and each seed is a full simulation of the record's experiment (13 ms)
STOCHASTIC_SEEDS = 5
STOCHASTIC = frozenset({"packet_loss", "fractional_delay"})
ISE_CHANGE_MIN_PCT = 1.0  # the naming rule's threshold (selection.ISE_CHANGE_MIN, which reads it from here)
# the batch engine's lockstep costs about as much as 4-5 event-engine runs of a 40 s experiment whatever its rows
# (measured on this machine: 1 row 76-89 ms, 5 rows 81-96 ms, 10 rows 150 ms, against 19 ms a run): fewer runs
# than this are left to the event engine
BATCH_MIN_ROWS = 6


def _beta_delays(mean_s: float, std_s: float, h: float, n: int = 400, seed: int = 0) -> np.ndarray:
    """A delay sequence on [0, h) with the estimated mean and standard deviation (a Beta distribution, drawn with
    ``seed``; constant when it does not vary)."""
    mean = min(max(mean_s, 0.0), h * (1 - 1e-9))
    m, v = mean / h, min((std_s / h) ** 2, 0.99 * (mean / h) * (1 - mean / h))
    if v <= 1e-12 or m <= 0:
        return np.full(n, mean)
    k = m * (1 - m) / v - 1
    return np.minimum(h * np.random.default_rng(seed).beta(m * k, (1 - m) * k, n), h * (1 - 1e-9))


class _DelayFile:
    """A delay sequence as a ``file:`` spec, removed on exit."""

    def __init__(self, tau: np.ndarray):
        self.tau, self.path = tau, None

    def __enter__(self) -> str:
        fd, self.path = tempfile.mkstemp(suffix=".txt", prefix="canloop_diag_")
        with os.fdopen(fd, "w") as f:
            f.write("\n".join(repr(float(v)) for v in self.tau))
        return f"file:{self.path}"

    def __exit__(self, *exc) -> None:
        os.unlink(self.path)


class LoopExperiment:
    """The record's closed-loop experiment, nominal, to be simulated with diagnosed causes (module docstring)."""

    def __init__(self, base, t_act=None, t_grid=None, t0_s: float = 0.0, source: str = ""):
        from canloop.config.experiment import BusFaults
        from canloop.plant.effects import PlantEffects

        fx = base.effects
        self.base = base.with_(effects=PlantEffects(noise_std=fx.noise_std, seed=fx.seed), delay="ref",
                               bus_faults=BusFaults())
        self.h = base.h
        self.t_act, self.t_grid = t_act, t_grid
        self.t0_s = t0_s  # the record's first instant: a load step's time is the experiment's time_s - t0
        self.source = source
        self.cache: dict = {}

    def describe(self) -> str:
        b = self.base
        return (f"{self.source}: {b.loop_name}, seed {b.seed}, {b.duration_s:g} s, ISE window "
                f"{b.ise_window_s[0]:.4g}-{b.ise_window_s[1]:.4g} s ({b.ise_definition}), noise std "
                f"{b.effects.noise_std:g}; nominal: no injected delay, effect or bus fault")

    @staticmethod
    def key(causes: dict) -> tuple:
        return tuple(sorted((c, tuple(sorted((k, round(float(v), 12)) for k, v in est.items())))
                            for c, est in causes.items()))

    def _delay(self, causes: dict, seed: int = 0):
        """The delay spec of ``causes`` (None: the nominal ``ref``), or a :class:`_DelayFile` for a varying delay
        (the measured sequence, or a Beta draw with ``seed``)."""
        if "constant_delay" in causes:
            return f"const:{max(float(causes['constant_delay']['delay_s']), 0.0)!r}"
        if "fractional_delay" in causes:
            est = causes["fractional_delay"]
            if self.t_act is not None:  # the measured sequence, moved and scaled to the mean and std asked for
                tau = (self.t_act - self.t_grid)[np.isfinite(self.t_act)]
                spread = float(np.std(tau, ddof=1)) if tau.size > 1 else 0.0
                scale = est["std_s"] / spread if spread > 0 else 0.0
                tau = np.clip(est["mean_s"] + (tau - np.mean(tau)) * scale, 0.0, self.h * (1 - 1e-9))
            else:
                tau = _beta_delays(est["mean_s"], est["std_s"], self.h, seed=seed)
            return _DelayFile(tau)
        return None

    def _effects(self, causes: dict, seed_offset: int):
        from canloop.plant.effects import PlantEffects

        fx = self.base.effects
        kw: dict = {"noise_std": fx.noise_std, "seed": fx.seed + seed_offset}
        for c, est in causes.items():
            if c == "actuator_saturation":
                kw["saturation_limit"] = max(float(est["limit"]), 0.0)
            elif c == "deadzone":
                kw["deadzone_width"] = max(float(est["width"]), 0.0)
            elif c == "quantization":
                kw["quantization_step"] = float(est["step"]) if est["step"] > 0 else None
            elif c == "gain_mismatch":
                kw["gain_ratio"] = float(est["gain_ratio"])
            elif c == "packet_loss":
                kw["packet_loss_rate"] = min(max(float(est["rate"]), 0.0), 1.0)
            elif c == "load_disturbance":
                kw["load_step_time_s"] = float(est["time_s"]) - self.t0_s
                kw["load_step_magnitude"] = float(est["magnitude"])
            elif c == "sensor_bias":
                kw["sensor_bias"] = float(est["bias"])
        return PlantEffects(**kw)

    def seeds(self, causes: dict) -> int:
        return STOCHASTIC_SEEDS if STOCHASTIC & set(causes) else 1

    def seed_free(self, causes: dict) -> bool:
        """Nothing in the experiment with ``causes`` depends on the seed: no noise, no cause drawn at random (a
        measured delay sequence is not drawn), the nominal delay."""
        random = set(causes) & STOCHASTIC
        if "fractional_delay" in random and self.t_act is not None:
            random.discard("fractional_delay")
        return not random and not self.base.effects.noise_std and self.base.delay == "ref"

    def ise(self, causes: dict, n_seeds: int | None = None) -> dict:
        """The experiment with ``causes`` (cause -> estimate) injected: {"ise", "diverged", "complete"} (ise the
        mean over the seeds; None when a run diverged or the window is not covered), or {"error": why}."""
        n_seeds = n_seeds or self.seeds(causes)
        runs = 1 if self.seed_free(causes) else n_seeds  # the same run n times: run once, for any n
        key = (self.key(causes), runs)
        if key not in self.cache:
            self.cache[key] = self._simulate(causes, runs)
        out = self.cache[key]
        if runs == 1 and n_seeds > 1 and "values" in out:
            values = out["values"] * n_seeds
            out = {**out, "values": values, "ise": float(np.mean(values))}  # as the mean of n runs
        return out

    def _run_config(self, causes: dict, j: int):
        """Run ``j`` of the experiment with ``causes``: (its configuration, the delay file it reads or None; the
        caller removes it once the run is done)."""
        delay = self._delay(causes, seed=j)
        spec = delay.__enter__() if isinstance(delay, _DelayFile) else (delay or "ref")
        cfg = self.base.with_(delay=spec, seed=self.base.seed + j, effects=self._effects(causes, j))
        return cfg, delay if isinstance(delay, _DelayFile) else None

    def _simulate(self, causes: dict, n_seeds: int) -> dict:
        from canloop.errors import InputError
        from canloop.sim.loop import simulate

        runs = []
        for j in range(n_seeds):
            delay = None
            try:
                cfg, delay = self._run_config(causes, j)
                tr = simulate(cfg)
            except (ValueError, InputError) as err:  # a plant or loop the simulation cannot run: said, not raised
                return {"error": f"the loop does not simulate with these values ({err})"}
            finally:
                if delay is not None and delay.path:
                    delay.__exit__()
            runs.append((cfg, tr.y_true, np.flatnonzero(np.isfinite(tr.y)), tr.ise))
            if _diverged(*runs[-1]):
                break
        return _outcome(runs)

    def prefetch(self, requests) -> None:
        """Simulate at once, on the batch engine (:func:`canloop.sim.batch.simulate_batch`: every row in lockstep,
        each step one numpy call over all rows), the runs of the experiments ``requests`` ((causes, n_seeds)
        pairs) not simulated yet that it covers, when they are at least :data:`BATCH_MIN_ROWS` runs; the rest is
        left to :meth:`ise` (the event engine, :func:`canloop.sim.loop.simulate`). The batch engine covers lost
        updates and a load step too (:func:`canloop.sim.batch.uncovered` says what it does not). Its ISE is the
        event engine's to 1e-9 relative (tests/test_batch.py); a row it sends back is run on the event engine."""
        from canloop.errors import InputError
        from canloop.sim.batch import covers, simulate_batch
        from canloop.sim.loop import simulate

        todo, files = [], []
        try:
            for causes, n_seeds in requests:
                runs = 1 if self.seed_free(causes) else (n_seeds or self.seeds(causes))
                key = (self.key(causes), runs)
                if key in self.cache or any(key == t[0] for t in todo):
                    continue
                try:
                    made = [self._run_config(causes, j) for j in range(runs)]
                except (ValueError, InputError):
                    continue  # said by ise() when asked
                files += [f for _, f in made if f is not None]
                if all(covers(cfg) for cfg, _ in made):
                    todo.append((key, [cfg for cfg, _ in made]))
            rows = [cfg for _, cfgs in todo for cfg in cfgs]
            if len(rows) < BATCH_MIN_ROWS:
                return
            traces = iter(simulate_batch(rows))
            for key, cfgs in todo:
                runs = []
                for cfg in cfgs:
                    tr = next(traces)
                    if tr is None:  # sent back by a per-row check
                        ev = simulate(cfg)
                        runs.append((cfg, ev.y_true, np.flatnonzero(np.isfinite(ev.y)), ev.ise))
                    else:
                        runs.append((cfg, tr.y_true, np.arange(tr.t.size), tr.ise_sampled))
                cut = next((i + 1 for i, run in enumerate(runs) if _diverged(*run)), len(runs))
                self.cache[key] = _outcome(runs[:cut])  # as the event engine's loop stops at a diverged run
        finally:
            for f in files:
                if f.path:
                    f.__exit__()

    def change(self, cause: str, estimate: dict, beside: dict) -> dict:
        """The ISE change of ``cause`` at ``estimate`` beside the causes ``beside``: {"ise_with", "ise_without",
        "change_pct"} (change_pct inf when only the loop with it diverges), or {"error": why}."""
        (with_, n), _ = self._change_runs(cause, estimate, beside)
        a, b = self.ise(with_, n), self.ise(beside, n)
        for r in (a, b):
            if "error" in r:
                return {"error": r["error"]}
            if not r["complete"]:
                w = self.base.ise_window_s
                return {"error": f"the record is too short for the loop's ISE window ({w[0]:g}-{w[1]:g} s; the "
                                 f"experiment is {self.base.duration_s:g} s)"}
        if b["diverged"]:
            return {"error": "the loop diverges without it too"}
        if a["diverged"]:
            return {"ise_with": None, "ise_without": b["ise"], "change_pct": math.inf, "diverges": True}
        if b["ise"] <= 0:
            return {"ise_with": a["ise"], "ise_without": b["ise"], "change_pct": 0.0, "seeds": n}
        diffs = 100.0 * (np.array(a["values"]) - np.array(b["values"])) / b["ise"]
        out = {"ise_with": a["ise"], "ise_without": b["ise"], "change_pct": float(np.mean(diffs)), "seeds": n}
        if n > 1:  # the seeds' (draws') uncertainty of the mean change
            out["seed_se_pct"] = float(np.std(diffs, ddof=1) / math.sqrt(n))
        return out

    def _change_runs(self, cause: str, estimate: dict, beside: dict) -> list:
        """The experiments :meth:`change` simulates: [(with the cause, n_seeds), (without it, n_seeds)]."""
        with_ = {**beside, cause: estimate}
        n = max(self.seeds(with_), self.seeds(beside))
        return [(with_, n), (beside, n)]

    def _range_runs(self, cause: str, estimate: dict, interval: dict, beside: dict) -> list:
        """The experiments of :meth:`cause_report`: both directions at the estimate and at its interval's ends."""
        out = []
        for other in ({}, beside):
            out += self._change_runs(cause, estimate, other)
            for k, (lo, hi) in (interval or {}).items():
                if k in estimate and all(map(math.isfinite, (lo, hi))):
                    for v in (lo, hi):
                        out += self._change_runs(cause, {**estimate, k: v}, other)
        return out

    def rule_change(self, cause: str, estimate: dict, interval: dict, beside: dict) -> float | None:
        """The change the naming rule reads (:func:`rule_value`): for each direction (added to the nominal loop;
        removed from ``beside`` with it) the bound of its 95 % range nearest to no change (0 when the range
        holds no change: the record does not establish that it matters), the larger in magnitude of the two, and
        0 when the two are of opposite signs (the record does not say which way it moves the loop); None when it
        cannot be computed. A change
        read only at the estimate would name an effect the record does not pin down (a limit above every input
        the record holds: its estimate at the largest input, its interval unbounded above, the loop's larger
        inputs clipped at the estimate)."""
        self.prefetch(self._change_runs(cause, estimate, {}) + self._change_runs(cause, estimate, beside))
        at_estimate = [self.change(cause, estimate, other) for other in ({}, beside)]
        if any("error" in r for r in at_estimate):
            return None
        if all(abs(r["change_pct"]) < ISE_CHANGE_MIN_PCT for r in at_estimate):
            # the range holds the estimate's change, so its bound nearest 0 is no larger: the interval's ends
            # cannot make it matter (their simulations are skipped)
            return max((r["change_pct"] for r in at_estimate), key=abs)
        if at_estimate[0]["change_pct"] * at_estimate[1]["change_pct"] < 0:
            # the ranges hold the estimate's changes, of opposite signs: each holds no change or they lie on
            # opposite sides of it, and the rule reads 0 whatever their ends (their simulations are skipped)
            return 0.0
        rep = self.cause_report(cause, estimate, interval, beside)
        if not rep["available"]:
            return None
        return rule_value(rep)

    def cause_reports(self, requests) -> list[dict]:
        """:meth:`cause_report` of each (cause, estimate, interval, beside) of ``requests``, their experiments
        simulated first in one call of :meth:`prefetch` (the batch engine's rows of all of them in one lockstep,
        rather than one per cause, each too few rows for it)."""
        requests = list(requests)
        self.prefetch([run for req in requests for run in self._range_runs(*req)])
        return [self.cause_report(*req) for req in requests]

    def cause_report(self, cause: str, estimate: dict, interval: dict, beside: dict) -> dict:
        """Both directions of a cause's ISE change, each with the range its estimate's 95 % interval gives (each
        parameter at its interval's ends, the others at their estimates): ``adding`` (to the nominal loop),
        ``removing`` (from the explanation ``beside`` + the cause), ``change_pct`` the larger in magnitude (the
        rule's); or ``available`` False with the reason."""
        out: dict = {"available": True, "beside": sorted(beside)}
        self.prefetch(self._range_runs(cause, estimate, interval, beside))
        for name, other in (("adding", {}), ("removing", beside)):
            r = self.change(cause, estimate, other)
            if "error" in r:
                return {"available": False, "reason": r["error"]}
            ends = [r["change_pct"]]
            for k, (lo, hi) in (interval or {}).items():
                if k not in estimate or not all(map(math.isfinite, (lo, hi))):
                    continue
                for v in (lo, hi):
                    e = self.change(cause, {**estimate, k: v}, other)
                    if "change_pct" in e:
                        ends.append(e["change_pct"])
            r["interval_pct"] = [min(ends), max(ends)]  # inf (JSON null): the loop diverges at that end
            if math.isinf(max(ends)):
                r["interval_diverges"] = True
            out[name] = r
        a, b = out["adding"]["change_pct"], out["removing"]["change_pct"]
        out["change_pct"] = a if abs(a) >= abs(b) else b
        out["rule_pct"] = rule_value(out)
        return out


def _diverged(cfg, y_true, sampled, ise) -> bool:
    from canloop.config.experiment import diverged

    return diverged(y_true, cfg.reference) or not math.isfinite(ise)


def _outcome(runs) -> dict:
    """{"ise", "values", "diverged", "complete"} of the runs (configuration, true output, the samples taken, ISE),
    the last one diverged or none."""
    from canloop.config.experiment import ise_coverage

    complete = True
    for cfg, y_true, sampled, ise in runs:
        if _diverged(cfg, y_true, sampled, ise):
            return {"ise": None, "diverged": True, "complete": complete}
        complete = complete and ise_coverage(sampled, cfg.h, cfg.ise_window_s)["complete"]
    values = [float(run[3]) for run in runs]
    return {"ise": float(np.mean(values)), "values": values, "diverged": False, "complete": complete}


def rule_value(report: dict) -> float:
    """Of a :meth:`LoopExperiment.cause_report`: each direction's 95 % range's bound nearest to 0 (0 when the
    range holds 0), the larger in magnitude of the two directions; 0 when the two are of opposite signs.

    Two directions that each establish a change, one a rise and the other a fall of the ISE (a limit that
    raises the nominal loop's ISE and lowers that of the loop with lost updates the record is explained by),
    contradict each other: the record then does not say which way the cause moves the loop, so it does not say
    what the cause does to it. A direction whose range holds no change does not contradict the other (a
    coarse quantizer beside a varying delay, whose removal moves the ISE within the delay's draws)."""
    vals = []
    for name in ("adding", "removing"):
        lo, hi = report[name]["interval_pct"]
        vals.append(0.0 if lo <= 0.0 <= hi else (lo if lo > 0 else hi))
    if vals[0] * vals[1] < 0:
        return 0.0
    return max(vals, key=abs)


def experiment_of(record, plant, h: float, loop: dict | None, t0_s: float, t_act=None, t_grid=None):
    """The experiment of a record: a canloop recording's configuration (its plant replaced by ``plant``, its
    period by ``h``), or, for a CSV, the loop ``loop`` (None: the paper's) run for the record's duration."""
    from canloop.config.experiment import ExperimentConfig

    if getattr(record, "config", None) is not None:
        cfg = ExperimentConfig.from_json(record.config, f"{record.source}: metadata config")
        return LoopExperiment(cfg.with_(plant=plant, h=h), t_act, t_grid, t0_s, "the recording's experiment")
    duration = float(record.t[-1] - record.t[0])
    cfg = ExperimentConfig(**{**(loop or {}), "plant": plant, "h": h, "duration_s": max(duration, h)})
    return LoopExperiment(cfg, t_act, t_grid, t0_s, "a CSV holds no experiment: the loop's, for the record's duration")
