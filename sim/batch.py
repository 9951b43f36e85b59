"""The batch engine: N fault-free experiments in lockstep, one sample at a time, each step one numpy call over all N.

What it covers (:func:`uncovered` says why not, for a configuration it leaves to the event engine,
:func:`canloop.sim.loop.simulate`): the compensators ``none`` (models 1 and 2), ``buffered``, ``measured`` and
``lqg``; any loop (plant of any order, design choices, RLS settings, h, duration), every delay sequence, family and
trace, the references, ``u_limit``, the node computation times and the bit rate, and every plant effect: gain,
saturation, deadzone, sensor bias, noise, measurement quantisation, the load step and packet loss (a lost Control
frame is on the bus but never written: the actuator holds its last value); the sampled ISE. Not covered, run by
the event engine: bus faults and intruders, interfering traffic, the watchdog, controller restarts,
acknowledgements, measurement timeouts, packet loss where the actuator reports its writes (the measured and lqg
compensators: the controller then misses a report), the continuous ISE.

What a sample is, row by row, exactly as the event engine does it (:mod:`canloop.sim.loop`'s module docstring):
the plant is integrated through every input change before t_k (an actuation written at t_k itself comes after the
sample, as :class:`canloop.sim.loop.EventKind` orders them), y(t_k) is read, the sensor's reading (effects, the
Measurement frame's float32) goes on the bus after the sensor's computation time, the controller receives it at
the end of the frame, identifies (eqs. 20-21), designs (eqs. 22-23), computes u(k) (clipped to ``u_limit``), and
its Control frame (float32) goes on the bus after its computation time; the actuator writes u(k) at
max(t_k + tau_k, arrival + its computation time) (an overrun when the frame came too late), or never when a newer
sample was written first (superseded). The bus is free when each frame is ready unless the previous frame still
holds it (start = max(ready, bus idle), as :meth:`canloop.busconf.canbus.CanBusModel.transmit`). The measured and
lqg actuators send ``Actuated(k, delay)`` when they write u(k), after their computation time: the bus takes it after
Control k and before Measurement k + 1 when the write comes before t_(k+1), the order the event heap then keeps.
Since no frame's timing depends on a value, every instant is computed before the loop; the loop computes the
values.

Per-row checks (a row that fails one is run again by the event engine, ``engine = "event"``): every reading and
every u must be encodable in its frame (a diverging loop's are not: the event engine then drops the frame and
the controller sees a gap), Measurement k must reach the controller before t_(k+1) (else the event engine
sends the next sample's frame first), and, for the compensators whose actuator reports, u(k) must be written
before t_(k+1) and its reported delay be within [0, h) (else the heap's order of the frames, or the node's
handling of a report it does not take, is the event engine's).

The maths is the nodes', the very functions the node objects call, written on lanes
(:mod:`canloop.lanes`: one experiment's floats there, N experiments' arrays here): the RLS step and the gain
band (:func:`canloop.nodes.identification.rls_gain`, :func:`~canloop.nodes.identification.rls_correct`,
:func:`~canloop.nodes.identification.gain_band`), the design's static gain, Sylvester system and polynomials
(:mod:`canloop.nodes.design`; the N systems solved by one stacked LAPACK call, the kernel the node's design
calls), the control law and its limit (:func:`canloop.nodes.control_law.rst_law`,
:func:`~canloop.nodes.control_law.clip`), the measured compensator's regressor, moments and expected model
(:mod:`canloop.nodes.compensation`), the LQG's filter and law (:func:`canloop.nodes.lqg.lqg_predict`,
:func:`~canloop.nodes.lqg.lqg_update`), a non-modal plant's step (:func:`canloop.plant.integrator.held_input_step`).
Two parts are second implementations: the modal plant's step (:class:`canloop.plant.integrator.BatchIntegrator`,
on real and imaginary parts with CPython's complex formulas: the same bits), and the matrix exponentials (of a
non-modal plant's steps and the LQG's Gamma(tau): :func:`canloop.plant.integrator.expm_stack` on the stack where
the node objects call scipy's expm, equal to rounding, not to the bit; docs/batch.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from canloop.config.experiment import ExperimentConfig

#: rows of one lockstep at most (a block's rows of one group are run in chunks of this size, or fewer)
BLOCK_ROWS = 2000
#: rows x samples of one lockstep at most: its state and sequences take about 264 bytes per row and sample (a
#: block of 2000 rows of 122 samples: 61 MiB), so a chunk holds at most about 130 MiB whatever the experiments'
#: length, and a worker (180 MiB with canloop loaded) stays far below 1 GiB (docs/batch.md)
MAX_ROW_SAMPLES = 500_000


#: every field of ExperimentConfig, by what the batch engine does with it: it models these (``effects``,
#: ``compensator`` and ``ise_definition`` in part: :func:`uncovered`; ``restart_from`` acts only with restarts) ...
MODELLED_FIELDS = frozenset({
    "model", "delay", "seed", "duration_s", "h", "plant", "effects", "reference", "ise_definition", "ise_window_s",
    "rls", "extra_pole", "design", "u_limit", "timing", "bitrate_bps", "restart_from", "compensator", "buffer_s",
    "buffer_percentile"})
#: ... and leaves a row with any of these set to the event engine. A new field must join one of the two sets
#: (tests/test_batch.py holds them to ExperimentConfig's fields), so that no setting is silently ignored.
EVENT_ONLY_FIELDS = frozenset({
    "interference", "bus_faults", "watchdog", "controller_restarts", "acknowledge", "measurement_timeout_s"})


def uncovered(cfg: ExperimentConfig) -> str | None:
    """Why the batch engine does not run ``cfg`` (the event engine does), or None when it does. (Read through the
    groups, not the flat shorthand properties, and stopping at the first reason: it is asked of every row, and the
    shorthand's two lookups per name made it 17 % of a block's CPU.)"""
    faults, supervision, loop = cfg.faults, cfg.supervision, cfg.loop
    fx = faults.effects
    if not cfg.compensation.entry.batch_engine:
        return f"compensator {cfg.compensation.name}"
    if faults.bus.active:
        return "bus faults"
    if cfg.bus.interference:
        return "interfering traffic"
    if supervision.watchdog is not None:
        return "the watchdog"
    if faults.controller_restarts:
        return "controller restarts"
    if supervision.acknowledge:
        return "acknowledged inputs"
    if supervision.measurement_timeout_s is not None:
        return "measurement timeout"
    if fx.packet_loss_rate and cfg.compensation.entry.info.reports_actuation:
        return "packet loss with actuation reports"
    if loop.ise_definition != "sampled":
        return "continuous ISE"
    if cfg.n_samples > 65536:
        return "more samples than a frame's k counts"
    return None


def covers(cfg: ExperimentConfig) -> bool:
    """True when the batch engine runs ``cfg`` (:func:`uncovered`)."""
    return uncovered(cfg) is None


def _uncovered_each(cfgs: list[ExperimentConfig]) -> list[str | None]:
    """:func:`uncovered` of each row, asked once per distinct set of the groups it reads (the loop, the
    compensation, the bus, the faults, the supervision: not the model, the delay or the seed). Told apart by
    identity: a sweep's rows are built from one another and share these objects, so a block of thousands of rows
    asks a handful of times; rows with equal but distinct objects are asked again, to the same answer."""
    memo: dict[tuple, str | None] = {}
    out = []
    for cfg in cfgs:
        key = (id(cfg.loop), id(cfg.compensation), id(cfg.bus), id(cfg.faults), id(cfg.supervision))
        if key not in memo:
            memo[key] = uncovered(cfg)
        out.append(memo[key])
    return out


def covers_each(cfgs: list[ExperimentConfig]) -> list[bool]:
    """:func:`covers` of each row, asked once per distinct set of the groups it reads (:func:`_uncovered_each`)."""
    return [reason is None for reason in _uncovered_each(cfgs)]


def _distinct(parts: list) -> tuple[list, np.ndarray]:
    """The distinct objects of ``parts`` by identity, in their first order, and each one's index into them: what
    the lockstep computes once per distinct group of its rows' configurations (the rows of a sweep share their
    groups' objects) and spreads to the rows by the index."""
    first: dict[int, int] = {}
    index = np.array([first.setdefault(id(part), len(first)) for part in parts], np.intp)
    uniques = list({id(part): part for part in parts}.values())
    return uniques, index


def run_block(configs: list[ExperimentConfig]) -> list[dict]:
    """The rows of ``configs``, in order: the batch engine's for those it covers (grouped by loop and model, each
    group in lockstep), the event engine's for the rest and for the rows a per-row check sent back. Each row's
    ``engine`` says which; a batch row's ``wall_s`` and ``cpu_s`` are the block's batch part divided by its rows.
    With one BLAS thread (:func:`canloop.blas.one_blas_thread`): the event engine's rows call scipy's ``expm``
    (a plant without distinct modes, the LQG's Gamma(tau)), which OpenBLAS's spinning threads slow a hundredfold on
    busy cores; the batch engine's own CPU per row was the same either way (1.92 and 1.93 ms, load 12-13)."""
    from canloop.blas import one_blas_thread

    with one_blas_thread():
        return _run_block(configs)


def _run_block(configs: list[ExperimentConfig]) -> list[dict]:
    from canloop.sim.sweep import run_experiment

    out: list[dict | None] = [None] * len(configs)
    covered = [i for i, reason in enumerate(_uncovered_each(configs)) if reason is None]
    t0_wall, t0_cpu = time.perf_counter(), time.thread_time()
    results = []
    for part, outcome in _chunks([configs[i] for i in covered], checked=True):  # each chunk reduced to rows at once
        results += [(covered[part[j]], result) for j, result in outcome.results()]
    wall = (time.perf_counter() - t0_wall) / max(1, len(results))
    cpu = (time.thread_time() - t0_cpu) / max(1, len(results))
    for i, result in results:
        result.update(wall_s=wall, cpu_s=cpu, engine="batch")
        out[i] = result
    for i, cfg in enumerate(configs):
        if out[i] is None:
            out[i] = run_experiment(cfg)
    return out  # type: ignore[return-value]


def _group_key(cfg: ExperimentConfig) -> tuple:
    """Rows that can share one lockstep: the same plant, h, length, model and design (array shapes and constants;
    the design by what :meth:`ExperimentConfig.design_spec` makes it of)."""
    loop = cfg.loop
    entry = cfg.compensation.entry
    return (loop.plant, loop.h, cfg.n_samples, cfg.model, loop.design, loop.extra_pole, entry.batch_controller,
            entry.info.reports_actuation)


class _Lockstep:
    """One group of rows (:func:`_group_key`) run sample by sample."""

    def __init__(self, configs: list[ExperimentConfig]) -> None:
        self.configs = configs

    def run(self) -> _Outcome:
        with np.errstate(all="ignore"):  # a diverging row's infinities are found and sent back, not warned about
            return self._run()

    def _run(self) -> _Outcome:
        from canloop.busconf.canbus import IFS_BITS, frame_bits
        from canloop.busconf.codec import default_facts
        from canloop.config.setup import LoopSetup
        from canloop.nodes.steps import inside_window
        from canloop.plant.integrator import BatchIntegrator
        cfgs = self.configs
        N, first = len(cfgs), cfgs[0]
        n, h = first.n_samples, first.h
        entry = first.compensation.entry
        reports = entry.info.reports_actuation  # the same for every row of the group (_group_key)
        t_s = np.arange(n) * h

        # -- per row: the nodes as LoopSetup builds them (their initial state is read, not re-derived) -----------
        taus = np.empty((N, n))
        hold = np.full(N, np.nan)
        family_rows = _family_delays(cfgs, n, h, taus)
        setups: list = []
        for i, cfg in enumerate(cfgs):
            if i in family_rows:  # drawn already, by family, all rows at once
                setup = _Setup(buffer_s=None, cfg=cfg)
            else:
                setup = LoopSetup(cfg)
                taus[i] = setup.taus
            if setup.buffer_s is not None:  # an actuator holding u(k) to t_k + d
                hold[i] = setup.buffer_s
            setups.append(setup)
        controller = _CONTROLLERS[entry.batch_controller](cfgs, setups)
        # each distinct PlantEffects once (its noise and lost updates drawn from its own seed), spread to its rows
        fxs, fx_of = _distinct([cfg.faults.effects for cfg in cfgs])
        draws = [fx.draws(n) for fx in fxs]
        noise = np.array([d[0] for d in draws])[fx_of]
        lost = np.array([d[1] for d in draws], bool)[fx_of]  # Control(k) never reaches the actuator
        losing = np.array([fx.packet_loss_rate > 0 for fx in fxs], bool)[fx_of]

        # -- every instant, before the loop (no frame's timing depends on a value) ----------------------------
        facts = default_facts()
        meas, ctrl, report = facts.spec("Measurement"), facts.spec("Control"), facts.spec("Actuated")
        buses, bus_of = _distinct([cfg.bus for cfg in cfgs])  # each bus's numbers once, spread to its rows
        bit_s = np.array([1.0 / bus.bitrate_bps for bus in buses])[bus_of]
        dur_m = frame_bits(meas.dlc, False, "worst") * bit_s
        dur_c = frame_bits(ctrl.dlc, False, "worst") * bit_s
        dur_r = frame_bits(report.dlc, False, "worst") * bit_s
        ifs = IFS_BITS * bit_s
        sensor_s = np.array([bus.timing.sensor_s for bus in buses])[bus_of]
        controller_s = np.array([bus.timing.controller_s for bus in buses])[bus_of]
        actuator_s = np.array([bus.timing.actuator_s for bus in buses])[bus_of]
        due = np.where(np.isnan(hold)[:, None], taus, np.maximum(hold[:, None], taus))
        t_due = t_s[None, :] + due
        t_mrx, t_crx = np.empty((N, n)), np.empty((N, n))
        idle = np.full(N, -np.inf)
        for k in range(n):
            end = np.maximum(t_s[k] + sensor_s, idle) + dur_m
            t_mrx[:, k], idle = end, end + ifs
            end = np.maximum(end + controller_s, idle) + dur_c
            t_crx[:, k], idle = end, end + ifs
            if reports:  # Actuated(k) goes on the bus when u(k) is written, before sample k + 1 (checked below)
                written = np.maximum(t_due[:, k], end + actuator_s)
                end = np.maximum(written + actuator_s, idle) + dur_r
                idle = end + ifs
        send_back = np.zeros(N, bool)
        send_back |= (t_mrx[:, :-1] >= t_s[None, 1:]).any(axis=1)  # the next sample's frame would go first
        t_ready = t_crx + actuator_s[:, None]
        overrun = t_ready > t_due
        late = t_crx > t_s[None, :] + h
        t_apply = np.maximum(t_due, t_ready)
        if reports:
            # the event heap sends Actuated(k) at the write of u(k): before Measurement k + 1 only when the write
            # comes before t_(k+1) (then no write is superseded, and every report reaches the controller before
            # the next measurement); a row where one does not is sent back
            send_back |= (t_apply[:, :-1] >= t_s[None, 1:]).any(axis=1)
        buffer_late = t_apply > t_s[None, :] + hold[:, None]  # BufferedActuator: written after t_k + d (NaN: none)
        # a lost Control frame is on the bus but never received: nothing is written, counted or superseded for it
        t_written = np.where(lost, np.inf, t_apply) if lost.any() else t_apply
        later_min = np.minimum.accumulate(t_written[:, ::-1], axis=1)[:, ::-1]  # min over samples >= j
        superseded = np.zeros((N, n), bool)
        superseded[:, :-1] = later_min[:, 1:] < t_written[:, :-1]
        received = ~lost
        overrun, late, buffer_late, superseded = (overrun & received, late & received, buffer_late & received,
                                                  superseded & received)
        effective = ~superseded & received
        t_act = np.where(effective, t_apply, np.nan)
        if reports:  # the delays the Actuated frames carry (Actuator.report), to the controller
            reported, bad = _reported_delays(facts, t_apply - t_s[None, :], h)
            send_back |= bad
            send_back |= controller.take_reports(reported)
        # the input changes before each sample: slot s of step k holds the s-th sample j written in [t_(k-1), t_k)
        if not lost.any() and (t_apply[:, :-1] < t_s[None, 1:]).all() and (t_apply >= t_s[None, :]).all():
            # every row's u(j) written within [t_j, t_(j+1)) (so none superseded): step k's one write is u(k - 1),
            # what the general case below finds, without its sorting and scattering (5 us a row)
            slots = int(n > 1)
            change = np.broadcast_to((np.arange(n) - 1)[:, None, None], (n, 1, N))
        else:
            step_of = np.searchsorted(t_s, t_apply.ravel(), side="right").reshape(N, n)
            rows_j, js = np.nonzero(effective & (step_of < n))
            steps = step_of[rows_j, js]
            new_group = np.ones(rows_j.size, bool)
            new_group[1:] = (rows_j[1:] != rows_j[:-1]) | (steps[1:] != steps[:-1])
            starts = np.flatnonzero(new_group)
            rank = np.arange(rows_j.size) - np.repeat(starts, np.diff(np.append(starts, rows_j.size)))
            slots = int(rank.max()) + 1 if rank.size else 0
            change = np.full((n, slots, N), -1, np.intp)
            change[steps, rank, rows_j] = js

        # -- the plant side: effects and frame quantisation -----------------------------------------------------
        bias = np.array([fx.sensor_bias for fx in fxs])[fx_of]
        noise_std = np.array([fx.noise_std for fx in fxs])[fx_of]
        qstep = np.array([fx.quantization_step or 0.0 for fx in fxs])[fx_of]
        sat = np.array([np.inf if fx.saturation_limit is None else fx.saturation_limit for fx in fxs])[fx_of]
        dead = np.array([np.nan if fx.deadzone_width is None else fx.deadzone_width for fx in fxs])[fx_of]
        gain = np.array([fx.gain_ratio for fx in fxs])[fx_of]
        sensing = bool(bias.any() or noise_std.any() or qstep.any())
        actuating = bool(np.isfinite(sat).any() or np.isfinite(dead).any() or (gain != 1.0).any())
        y_range = _float_range(facts, "Measurement", "y")
        u_range = _float_range(facts, "Control", "u")
        references, reference_of = _distinct([cfg.loop.reference for cfg in cfgs])  # each evaluated once
        ref = np.stack([reference.values(t_s) for reference in references])[reference_of]

        # a load step (PlantEffects.load): from its instant on, every write adds it (fx.actuate(u) + fx.load(t)),
        # and at the instant itself the plant is integrated to it and given the last written input plus the step
        t_load = np.array([np.inf if fx.load_step_time_s is None else fx.load_step_time_s for fx in fxs])[fx_of]
        magnitude = np.array([fx.load_step_magnitude for fx in fxs])[fx_of]
        load_add = np.where(t_apply >= t_load[:, None], magnitude[:, None], 0.0)
        # the step before whose sample the load comes (at a sample's instant: after it, EventKind's order)
        k_load = np.searchsorted(t_s, t_load, side="right")
        loading = bool((k_load < n).any())
        written = _actuated(np.zeros(N), sat, dead, gain) if loading else None  # fx.actuate(u) of the last write

        plant = BatchIntegrator(first.plant, N)
        y_true, u_k, pe = np.empty((N, n)), np.empty((N, n)), np.empty((N, n))
        plant_input, actuated = np.zeros((N, n)), np.zeros((N, n))
        all_rows = np.arange(N)
        for k in range(n):
            pending = (k_load == k) if loading else None
            for s in range(slots):  # the writes of u(j) before t_k, in time order (apply_at: integrate, then hold)
                j = change[k, s]
                rows = j >= 0
                jj = np.where(rows, j, 0)
                if pending is not None and pending.any():  # the load before this slot's writes at or after it
                    now = pending & (~rows | (t_apply[all_rows, jj] >= t_load))
                    if now.any():
                        plant.advance_to(t_load, now)
                        plant.set_input(written + magnitude, now)
                        pending = pending & ~now
                if rows.any():
                    plant.advance_to(t_apply[all_rows, jj], rows)
                    plant.set_input(plant_input[all_rows, jj], rows)
                    if written is not None:
                        written = np.where(rows, actuated[all_rows, jj], written)
            if pending is not None and pending.any():  # after the last write before sample k
                plant.advance_to(t_load, pending)
                plant.set_input(written + magnitude, pending)
            plant.advance_to(np.full(N, t_s[k]))
            y = plant.output()
            y_true[:, k] = y
            # the sensor's reading (PlantEffects.measure) as the Measurement frame carries it
            if sensing:
                y = y + bias + noise_std * noise[:, k]
                y = np.where(qstep > 0, qstep * np.round(y / np.where(qstep > 0, qstep, 1.0)), y)
            else:  # PlantEffects.measure without bias, noise or quantisation: y + 0.0 + 0.0 * 0.0
                y = y + 0.0
            y, bad = _carried(y, y_range)
            send_back |= bad
            u, pe[:, k] = controller.step(k, y, ref[:, k])
            u_k[:, k] = u
            # the Control frame's u, and what the plant gets of it (PlantEffects.actuate)
            u, bad = _carried(u, u_range)
            send_back |= bad
            if actuating:
                u = _actuated(u, sat, dead, gain)
            actuated[:, k] = u
            plant_input[:, k] = u + load_add[:, k]

        theta_last, design_last = controller.theta(), controller.design_theta()
        # every row's counts at once (integer sums)
        counts = [(name, c.tolist()) for name, c in controller.events()] + [
            (name, flags.sum(axis=1).tolist()) for name, flags in (
                ("actuator.overrun", overrun), ("actuator.late", late), ("actuator.superseded", superseded),
                ("actuator.buffer_late", buffer_late))]
        if lost.any():  # the actuator counts the updates missing between two it received (Actuator.on_control)
            got = ~lost
            first, last = got.argmax(axis=1), n - 1 - got[:, ::-1].argmax(axis=1)
            counts.append(("actuator.missing", np.where(got.any(axis=1), last - first + 1 - got.sum(axis=1),
                                                        0).tolist()))
        if losing.any():  # the event engine counts the draw's lost updates whenever the rate is not 0, 0 too
            counts.append(("bus.lost_control", [int(c) if on else None
                                                 for c, on in zip(lost.sum(axis=1).tolist(), losing.tolist())]))
        # the sampled ISE (ise_sampled): e(k)^2 of every row at once (elementwise), then each window's samples
        # summed along the rows of a C-contiguous stack, which numpy sums with the pairwise summation of the row
        # alone, as ise_sampled sums its one row (the same bits; e2[:, window] as numpy's indexing lays it out is
        # not C-contiguous, and numpy then adds down the columns: other bits)
        e2 = (ref - y_true) ** 2
        ise = np.empty(N)
        by_window: dict[tuple, list[int]] = {}
        for i, cfg in enumerate(cfgs):
            by_window.setdefault(cfg.loop.ise_window_s, []).append(i)
        for window, rows in by_window.items():
            squared = np.ascontiguousarray(e2[rows][:, inside_window(t_s, window)])
            ise[rows] = h * np.add.reduce(squared, axis=1)
        return _Outcome(cfgs, t_s, ref, y_true, u_k, taus, t_act, pe, theta_last, design_last, counts, ise,
                        send_back)


#: event counts the event engine reports even at 0 (an experiment with packet loss counts its lost updates); a
#: row's count None is no count
KEPT_AT_ZERO = frozenset({"bus.lost_control"})


@dataclass
class _Outcome:
    """What one lockstep computed, every row's sequences as (N, n) arrays (``send_back``: the rows a per-row check
    sends to the event engine): read as traces (:meth:`traces`) or reduced to a sweep's rows at once
    (:meth:`results`)."""

    cfgs: list[ExperimentConfig]
    t: np.ndarray
    r: np.ndarray
    y_true: np.ndarray
    u: np.ndarray
    tau_injected: np.ndarray
    t_act: np.ndarray
    prediction_error: np.ndarray
    theta: np.ndarray
    design_theta: np.ndarray
    counts: list[tuple[str, list[int | None]]]  # each event's count of every row (None: not counted)
    ise_sampled: np.ndarray
    send_back: np.ndarray

    def traces(self) -> list[BatchTrace | None]:
        """Each row's :class:`BatchTrace`, None for a row sent back."""
        out: list[BatchTrace | None] = []
        for i, cfg in enumerate(self.cfgs):
            if self.send_back[i]:
                out.append(None)
                continue
            events = {name: int(c[i]) for name, c in self.counts if c[i] or c[i] == 0 and name in KEPT_AT_ZERO}
            out.append(BatchTrace(cfg, self.t, self.r[i], self.y_true[i], self.u[i], self.tau_injected[i],
                                  self.t_act[i], self.prediction_error[i], self.theta[i], events,
                                  float(self.ise_sampled[i]), self.design_theta[i]))
        return out

    def results(self) -> list[tuple[int, dict]]:
        """(row, its results) of every row not sent back (:func:`canloop.sim.sweep.results_of`, what
        :meth:`BatchTrace.result` gives for one row), all rows at once; rows of equal event counts share one
        events dict (so results_of writes its JSON once)."""
        from canloop.sim.sweep import results_of

        keep = np.flatnonzero(~self.send_back)
        if not keep.size:
            return []
        names = [name for name, _ in self.counts]
        per_row = list(zip(*(c for _, c in self.counts)))
        shared: dict[tuple, dict] = {}
        events = []
        for i in keep.tolist():
            key = per_row[i]
            if key not in shared:
                shared[key] = {name: c for name, c in zip(names, key) if c or c == 0 and name in KEPT_AT_ZERO}
            events.append(shared[key])
        ise = self.ise_sampled[keep]
        rows = results_of([self.cfgs[i] for i in keep.tolist()], self.t, self.y_true[keep], self.u[keep],
                          self.t_act[keep] - self.t[None, :], self.tau_injected[keep], self.prediction_error[keep],
                          self.theta[keep], events, ise, ise)
        return list(zip(keep.tolist(), rows))


class _History:
    """The controller's past, newest first, as :class:`canloop.nodes.history.LoopHistory` holds it without gaps:
    y(k-1), y(k-2), ..; u(k-1), ..; r(k-1), .. (zeros before the first sample: the plant at rest)."""

    def __init__(self, N: int, depth: int, n: int) -> None:
        # each past is a reversed view of a buffer of every sample (a push writes one column; nothing is shifted):
        # column depth + k holds sample k, so after k pushes the view starts at column depth + k - 1
        self._depth, self._k = depth, 0
        self._bufs = [np.zeros((N, depth + n + 1)) for _ in range(3)]
        self._view()

    def _view(self) -> None:
        start = self._depth + self._k
        self.y, self.u, self.r = (buf[:, start:start - self._depth:-1] for buf in self._bufs)

    def push(self, y: np.ndarray, u: np.ndarray, r: np.ndarray) -> None:
        col = self._depth + self._k + 1
        for buf, value in zip(self._bufs, (y, u, r)):
            buf[:, col] = value
        self._k += 1
        self._view()


class _RstControllers:
    """N :class:`canloop.nodes.controller.AdaptiveController` s of models 1 and 2 (compensators ``none`` and
    ``buffered``): identification (eqs. 20-21), the gain band, the design (eqs. 22-23), the control law."""

    def __init__(self, cfgs: list[ExperimentConfig], setups: list) -> None:
        N, first = len(cfgs), cfgs[0]
        self.n_a = n_a = first.plant.order
        self.spec = spec = first.design_spec()
        init, keys = {}, {}
        theta0, P0, has_rst0, rst0 = [], [], [], []
        self.low, self.high = np.full(N, np.nan), np.full(N, np.nan)
        self.lam, self.trace_max, self.u_limit = np.empty(N), np.empty(N), np.full(N, np.inf)
        for i, (cfg, setup) in enumerate(zip(cfgs, setups)):
            # what the controller's initial state depends on (ExperimentConfig.controller_settings, the buffer)
            loop = cfg.loop  # the groups, not the flat shorthand (two lookups a name, for every row)
            parts = (id(cfg.compensation), cfg.model, id(loop), setup.buffer_s)  # what _init_key reads (the rows
            if parts not in keys:  # of a sweep share the groups' objects: its hashes and reprs once per distinct)
                keys[parts] = self._init_key(cfg, setup)
            key = keys[parts]
            if key not in init:
                init[key] = self._initial(setup.controller())
            th, P, bounds, rst, rls = init[key]
            theta0.append(th)
            P0.append(P)
            if bounds is not None:
                self.low[i], self.high[i] = bounds
            has_rst0.append(rst is not None)
            rst0.append(rst)
            self.lam[i], self.trace_max[i] = rls.forgetting, rls.trace_max
            if loop.u_limit is not None:
                self.u_limit[i] = loop.u_limit
        # lane-major (canloop.lanes): theta (p, N) and P (p, p, N), each lane one contiguous row
        self.theta_lanes = np.ascontiguousarray(np.array(theta0, float).T)
        self.P_lanes = np.ascontiguousarray(np.array(P0, float).transpose(1, 2, 0))
        nb = self._design_size() - n_a
        self.R = np.full((N, nb + 1), np.nan)
        self.S = np.full((N, n_a + 1), np.nan)
        self.T = np.full((N, len(spec.observer(nb, n_a))), np.nan)
        self.has_design = np.array(has_rst0, bool)
        for i, rst in enumerate(rst0):
            if rst is not None:
                self.R[i], self.S[i], self.T[i] = rst.R, rst.S, rst.T
        self.history = _History(N, max(n_a, nb) + 3, first.n_samples)
        self.saturated = np.zeros(N, np.int64)
        self.refused = np.zeros(N, np.int64)
        self.projected = np.zeros(N, np.int64)

    @property
    def theta_(self) -> np.ndarray:
        """The estimates (N, p): a view of the lanes."""
        return self.theta_lanes.T

    def _init_key(self, cfg: ExperimentConfig, setup) -> tuple:
        loop = cfg.loop
        return (cfg.compensation.name, cfg.model, loop.plant, loop.h, repr(loop.rls), loop.u_limit, setup.buffer_s)

    def _initial(self, c) -> tuple:
        return c.rls.theta_list(), c.rls.P, c.estimator.gain_bounds, c.rst, c.rls.settings

    def _design_size(self) -> int:
        return self.theta_.shape[1]

    def take_reports(self, reported: np.ndarray) -> np.ndarray:
        """The delays the actuator reported (N, n); the rows whose reports this controller cannot take."""
        return np.zeros(reported.shape[0], bool)

    def identify(self, k: int, y: np.ndarray) -> np.ndarray:
        from canloop.nodes.identification import project_gain_batch, rls_update_batch

        h, n_a = self.history, self.n_a
        phi = [h.y[:, i] for i in range(n_a)] + [h.u[:, j] for j in range(self.theta_lanes.shape[0] - n_a)]
        pe, _ = rls_update_batch(self.theta_lanes, self.P_lanes, phi, y, self.lam, self.trace_max)
        moved, b_sum = project_gain_batch(self.theta_lanes, self.P_lanes, n_a, self.low, self.high)
        self.projected += moved
        self.b_sum = None if moved.any() else b_sum  # theta's B(1), when no row was projected (the design's too)
        return pe

    def design_model(self) -> np.ndarray:
        return self.theta_

    def step(self, k: int, y: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sample k: the controller's u(k) (after u_limit) and its prediction error, from the measurement y."""
        from canloop.nodes.control_law import compute_batch, limit_batch
        from canloop.nodes.design import pole_placement_batch

        self.b_sum = None
        pe = self.identify(k, y)
        R_new, S_new, T_new, ok = pole_placement_batch(self.design_model(), self.spec, self.n_a, self.b_sum)
        if ok.all():
            self.R, self.S, self.T = R_new, S_new, T_new
            self.has_design[:] = True
        else:
            self.refused += ~ok
            self.R[ok], self.S[ok], self.T[ok] = R_new[ok], S_new[ok], T_new[ok]
            self.has_design |= ok
        h = self.history
        u = compute_batch(self.R, self.S, self.T, self.has_design, h.y, h.u, h.r, y, r)
        u, clipped = limit_batch(u, self.u_limit)
        self.saturated += clipped
        h.push(y, u, r)
        return u, pe

    def theta(self) -> np.ndarray:
        return self.theta_

    def design_theta(self) -> np.ndarray:
        return self.design_model()

    def events(self) -> list[tuple[str, np.ndarray]]:
        return [("controller.saturated", self.saturated), ("controller.design_refused", self.refused),
                ("controller.gain_projected", self.projected)]


class _MeasuredControllers(_RstControllers):
    """N :class:`canloop.nodes.compensation.MeasuredDelayController` s: the RLS on the delay-dependent model one
    sample behind, fed the reported delays (folded into the moments at Measurement k up to k - 2), model 2's
    design for E[B(tau)] (eq. 23) and control law. Every report has reached the controller before the next
    measurement (the rows where one would not are sent back), so no delay is unreported."""

    def __init__(self, cfgs: list[ExperimentConfig], setups: list) -> None:
        from canloop.plant.delay_dependence import BASIS_DEGREE

        self.degree = BASIS_DEGREE
        super().__init__(cfgs, setups)
        self.weight = np.zeros(len(cfgs))
        self.sums = [np.zeros(len(cfgs)) for _ in range(self.degree)]  # lanes of E[s^j]'s sums
        self.h = cfgs[0].h

    def _initial(self, c) -> tuple:
        if c.degree != self.degree:
            raise NotImplementedError("the batch engine's measured compensator has the basis degree of "
                                      "canloop.plant.delay_dependence")
        return c.rls.theta_list(), c.rls.P, None, c.rst, c.rls.settings

    def _design_size(self) -> int:
        return 2 * self.n_a + 1  # model 2's [a_1..a_n, b_1..b_(n+1)], the design's model

    def take_reports(self, reported: np.ndarray) -> np.ndarray:
        self.reported = reported
        return np.zeros(reported.shape[0], bool)

    def identify(self, k: int, y: np.ndarray) -> np.ndarray:
        from canloop.nodes.compensation import fold_delay, measured_regressor
        from canloop.nodes.identification import rls_update_batch

        n_a, h = self.n_a, self.history
        if k >= 2:  # MeasuredDelayController.on_measurement: fold(k - 2)
            self.weight, self.sums = fold_delay(self.weight, self.sums, self.reported[:, k - 2], self.h, self.lam,
                                                self.degree)
        if k == 0:  # nothing kept from a sample before: the identifier runs one sample behind
            return np.full(y.shape, np.nan)
        # y(k-1) with the regressor kept at sample k-1: y(k-2) .., u(k-2) .., tau_(k-2) .. (0 before the start)
        tau_past = [self.reported[:, k - 2 - m] if k - 2 - m >= 0 else np.zeros(y.shape) for m in range(n_a)]
        phi = measured_regressor(h.y[:, 1:].T, h.u[:, 1:].T, tau_past, self.h, self.degree, n_a)
        pe, _ = rls_update_batch(self.theta_lanes, self.P_lanes, phi, h.y[:, 0], self.lam, self.trace_max)
        return pe

    def design_model(self) -> np.ndarray:
        from canloop.nodes.compensation import expected_model, moments_of
        from canloop.lanes import stack

        return stack(expected_model(self.theta_lanes, moments_of(self.weight, self.sums), self.degree, self.n_a))

    def events(self) -> list[tuple[str, np.ndarray]]:
        return [("controller.saturated", self.saturated), ("controller.design_refused", self.refused)]


class _LqgControllers:
    """N :class:`canloop.nodes.lqg.LQGController` s (:func:`canloop.nodes.lqg.lqg_predict`, ``lqg_update``), each
    with its own design (its delay's) and the Gamma(tau) of each reported delay; every report has reached the
    controller before the next measurement (the rows where one would not are sent back)."""

    def __init__(self, cfgs: list[ExperimentConfig], setups: list) -> None:
        N, first = len(cfgs), cfgs[0]
        designs, thetas = [], []
        for cfg, setup in zip(cfgs, setups):
            c = setup.controller()
            designs.append(c.design)
            thetas.append(c.design_theta())
            if not c.design.reported:
                raise NotImplementedError("the batch engine's lqg is the reported-delay design")
        self.plant, self.h = first.plant, first.h
        # on lanes (canloop.lanes): the common plant's Phi and C floats, each row's design lanes of N
        self.Phi, self.C = designs[0].Phi.tolist(), designs[0].C.tolist()  # the rows' common plant and h (_group_key)
        self.K = list(np.ascontiguousarray(np.stack([d.K for d in designs]).T))
        self.L = list(np.ascontiguousarray(np.stack([d.L for d in designs]).T))
        self.M = np.array([d.M for d in designs], float)
        self.x_ref = list(np.ascontiguousarray(np.stack([d.x_ref for d in designs]).T))
        self.u_ref = np.array([d.u_ref for d in designs], float)
        self.theta_ = np.array(thetas, float)
        self.u_limit = np.array([np.inf if cfg.loop.u_limit is None else cfg.loop.u_limit for cfg in cfgs])
        self.x = [np.zeros(N) for _ in self.Phi]  # x^(k|k), n lanes
        self.u1, self.u2, self.z = np.zeros(N), np.zeros(N), np.zeros(N)
        self.saturated = np.zeros(N, np.int64)

    def take_reports(self, reported: np.ndarray) -> np.ndarray:
        """Gamma_2, Gamma_3 of every reported delay (:func:`canloop.plant.model.fractional_delay_matrices`, by
        :func:`canloop.plant.integrator.expm_stack`); a row with a delay the node would not take (one of a period or
        more, after the frame's rounding) is sent back."""
        from canloop.nodes.lqg import delay_gammas

        N, n = reported.shape
        whole = np.floor(reported / self.h + 1e-12)  # fractional_delay_matrices' d: 0 for a delay within the period
        bad = (whole != 0).any(axis=1)
        tau = np.where(whole == 0, reported, 0.0).ravel()
        G2, G3 = delay_gammas(self.plant, self.h, tau)
        nx = G2.shape[1]
        # lanes by sample: self.G2[j] is Gamma_2 of every row's delay j, n lanes of N
        self.G2 = np.ascontiguousarray(G2.reshape(N, n, nx).transpose(1, 2, 0))
        self.G3 = np.ascontiguousarray(G3.reshape(N, n, nx).transpose(1, 2, 0))
        return bad

    def step(self, k: int, y: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from canloop.nodes.control_law import limit_batch
        from canloop.nodes.lqg import lqg_predict, lqg_update

        if k == 0:
            x_pred = [0.0] * len(self.x)  # the plant at rest before the first sample
        else:
            x_pred = lqg_predict(self.Phi, self.x, self.G2[k - 1], self.G3[k - 1], self.u1, self.u2)
        x_hat, u, err = lqg_update(self.C, self.K, self.L, self.M, self.x_ref, self.u_ref, x_pred, self.u1, self.z,
                                   y, r)
        u, clipped = limit_batch(u, self.u_limit)
        self.saturated += clipped
        self.z = self.z + self.h * (r - y)
        self.x, self.u2, self.u1 = x_hat, self.u1, u
        return u, err

    def theta(self) -> np.ndarray:
        return self.theta_

    def design_theta(self) -> np.ndarray:
        return self.theta_

    def events(self) -> list[tuple[str, np.ndarray]]:
        return [("controller.saturated", self.saturated)]


#: the batch controllers, by :attr:`canloop.config.compensators.CompensatorEntry.batch_controller`
_CONTROLLERS = {"rst": _RstControllers, "measured": _MeasuredControllers, "lqg": _LqgControllers}


def _reported_delays(facts, delays_s: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """The delays the Actuated frames carry (:meth:`canloop.nodes.actuator.Actuator.report`: max(0, t - t_k)
    rounded as cantools rounds the ``delay_s`` signal, :meth:`canloop.busconf.codec.DbcFacts.quantiser`), and the
    rows with a report the controllers would not take (a delay not within [0, h) after the rounding)."""
    sig = facts.signal("Actuated", "delay_s")
    if sig.is_float:
        raise NotImplementedError("Actuated.delay_s: the batch engine carries an integer signal")
    values = np.maximum(0.0, delays_s)
    raw = np.round((values - sig.offset) / sig.scale)  # round half to even, as Python's round
    carried = raw * sig.scale + sig.offset
    bad = ~((carried >= 0.0) & (carried < h) & (carried <= sig.maximum)).all(axis=1)
    return carried, bad


@dataclass
class BatchTrace:
    """One row of a lockstep, as :class:`canloop.sim.loop.Trace` holds it (the parts a sweep's row is made of)."""

    config: ExperimentConfig
    t: np.ndarray
    r: np.ndarray
    y_true: np.ndarray
    u: np.ndarray  # the controller's u(k) (after u_limit, before the frame's float32)
    tau_injected: np.ndarray
    t_act: np.ndarray  # NaN where u(k) was superseded
    prediction_error: np.ndarray
    theta: np.ndarray  # the estimate after the last sample
    events: dict
    ise_sampled: float
    design_theta: np.ndarray | None = None  # the model the last design solved for (eq. 20/21 order)

    @property
    def tau_actual(self) -> np.ndarray:
        return self.t_act - self.t

    def result(self) -> dict:
        """The row's results (:func:`canloop.sim.sweep.result_of`)."""
        from canloop.sim.sweep import result_of

        return result_of(self.config, self.t, self.y_true, self.u, self.tau_actual, self.tau_injected,
                         self.prediction_error, self.theta, self.events, self.ise_sampled, self.ise_sampled)


def simulate_batch(configs: list[ExperimentConfig]) -> list[BatchTrace | None]:
    """The batch engine's runs of ``configs`` (each covered: :func:`covers`), in order; None for a row a
    per-row check sends back to the event engine (module docstring)."""
    out: list[BatchTrace | None] = [None] * len(configs)
    for part, outcome in _chunks(configs):
        for i, trace in zip(part, outcome.traces()):
            out[i] = trace
    return out


def _chunks(configs: list[ExperimentConfig], checked: bool = False):
    """(row indices, their :class:`_Outcome`) of each lockstep: rows grouped by :func:`_group_key`, each group in
    chunks of at most :data:`BLOCK_ROWS` rows and :data:`MAX_ROW_SAMPLES` rows x samples. ``checked``: every row
    is known to be covered (:func:`covers`), else each is asked."""
    if not checked:
        for reason in _uncovered_each(configs):
            if reason is not None:
                raise ValueError(f"the batch engine does not cover this configuration: {reason}")
    for rows in _groups(configs, [None] * len(configs)):
        chunk = max(1, min(BLOCK_ROWS, MAX_ROW_SAMPLES // configs[rows[0]].n_samples))
        for part in _near_equal(rows, chunk):
            yield part, _Lockstep([configs[i] for i in part]).run()


def _groups(configs: list[ExperimentConfig], reasons: list[str | None]) -> list[list[int]]:
    """The row indices of each lockstep group (:func:`_group_key`), in their first row's order; the rows with a
    reason (:func:`uncovered`) together, as one more group (the event engine's)."""
    groups: dict[tuple, list[int]] = {}
    of_parts: dict[tuple, list[int]] = {}  # _group_key (and its hash) once per distinct (loop, compensation, model)
    for i, (cfg, reason) in enumerate(zip(configs, reasons)):
        if reason is not None:
            groups.setdefault(("event engine",), []).append(i)
            continue
        parts = (id(cfg.loop), id(cfg.compensation), cfg.model)
        rows = of_parts.get(parts)
        if rows is None:
            rows = of_parts[parts] = groups.setdefault(_group_key(cfg), [])
        rows.append(i)
    return list(groups.values())


def _near_equal(rows: list[int], size: int) -> list[list[int]]:
    """``rows`` in the fewest parts of at most ``size`` rows, of sizes that differ by one at most (no short last
    part: a lockstep costs about 50 ms whatever its rows, 122 samples of numpy calls)."""
    count = -(-len(rows) // size)
    base, extra = divmod(len(rows), max(1, count))
    out, start = [], 0
    for p in range(count):
        end = start + base + (p < extra)
        out.append(rows[start:end])
        start = end
    return out


def lockstep_blocks(configs: list[ExperimentConfig], size: int) -> list[list[int]]:
    """The row indices of ``configs`` as blocks of at most ``size`` rows (each one task of a sweep,
    :func:`canloop.sim.sweep.run_batch`), each block's rows of one lockstep group (:func:`_group_key`; the event
    engine's rows apart) and a group's blocks of near-equal size. A lockstep costs about 50 ms whatever its rows
    (the numpy calls of 122 samples; 2000 rows take 420 ms), so a block cut across two groups, or a group's last
    few rows in a block of their own, pays it again for a few rows. Groups in their first row's order."""
    blocks: list[list[int]] = []
    for rows in _groups(configs, _uncovered_each(configs)):
        blocks += _near_equal(rows, size)
    return blocks


@dataclass
class _Setup:
    """What the lockstep reads of a LoopSetup, for a row whose delays were drawn by :func:`_family_delays`."""

    buffer_s: float | None
    cfg: ExperimentConfig

    def controller(self):
        from canloop.config.setup import LoopSetup

        return LoopSetup(self.cfg).controller()


def _family_delays(cfgs: list[ExperimentConfig], n: int, h: float, taus: np.ndarray) -> set[int]:
    """The delays of the rows of compensator ``none`` (an actuator that neither holds nor reports) into ``taus``,
    each spec parsed once and its rows drawn at once (:meth:`canloop.config.delays.DelaySequence.values_of_seeds`:
    each row's own seeded stream, the same bits as :class:`canloop.config.setup.LoopSetup`'s draw by
    :meth:`~canloop.config.delays.DelaySequence.values`, whose compensator ``none`` prepares nothing else; a
    family's quantiles in one call, which cost 1.6 ms a row one row at a time, and the streams' seeding for all
    rows at once, 15 us a row one at a time). Returns the rows done; LoopSetup draws the others (a held
    actuator's d depends on the delays, a measured or lqg node checks them)."""
    from canloop.config.delays import parse_delay

    compensations, compensation_of = _distinct([cfg.compensation for cfg in cfgs])
    own = [not c.entry.holds and not c.entry.info.reports_actuation for c in compensations]
    by_spec: dict[str, list[int]] = {}
    for i, (cfg, j) in enumerate(zip(cfgs, compensation_of.tolist())):
        if own[j]:
            by_spec.setdefault(cfg.delays.spec, []).append(i)
    done: set[int] = set()
    for spec, rows in by_spec.items():
        taus[rows] = parse_delay(spec, h=None).values_of_seeds(n, [cfgs[i].seed for i in rows], h)
        done.update(rows)
    return done


def _actuated(u: np.ndarray, sat: np.ndarray, dead: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """The plant input of the commands u (:meth:`canloop.plant.effects.PlantEffects.actuate` of every row):
    saturation (inf: none), deadzone (NaN: none), gain."""
    u = np.minimum(np.maximum(u, -sat), sat)
    u = np.where(np.isnan(dead), u, np.where(np.abs(u) <= dead, 0.0, u - np.copysign(dead, u)))
    return u * gain


def _float_range(facts, message: str, signal: str) -> tuple[float, float]:
    sig = facts.signal(message, signal)
    if not sig.is_float or sig.length != 32:
        raise NotImplementedError(f"{message}.{signal}: the batch engine carries 32-bit float signals only")
    return sig.minimum, sig.maximum


def _carried(values: np.ndarray, bounds: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The values as a 32-bit float signal carries them (:meth:`canloop.busconf.codec.FrameCodec.quantiser`), and
    the rows whose value it cannot carry (not finite, outside the DBC range, beyond single precision)."""
    lo, hi = bounds
    q = values.astype(np.float32).astype(float)
    bad = ~np.isfinite(values) | (values < lo) | (values > hi) | ~np.isfinite(q)
    return q, bad
