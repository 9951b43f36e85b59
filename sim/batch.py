"""The batch engine: N fault-free experiments in lockstep, one sample at a time, each step one numpy call over all N.

What it covers (:func:`uncovered` says why not, for a configuration it leaves to the event engine,
:func:`canloop.sim.loop.simulate`): the compensators ``none`` (models 1 and 2) and ``buffered``; any loop
(plant of any order, design choices, RLS settings, h, duration), every delay sequence, family and trace, the
references, ``u_limit``, the node computation times and the bit rate, and the plant effects gain, saturation,
deadzone, sensor bias, noise and measurement quantisation; the sampled ISE. Not covered, run by the event engine:
bus faults and intruders, interfering traffic, the watchdog, controller restarts, acknowledgements, measurement
timeouts, the measured compensator (its reports share the bus with the loop's frames and arrive in an order the
event heap decides), packet loss and the load step, the continuous ISE.

What a sample is, row by row, exactly as the event engine does it (:mod:`canloop.sim.loop`'s module docstring):
the plant is integrated through every input change before t_k (an actuation written at t_k itself comes after the
sample, as :class:`canloop.sim.loop.EventKind` orders them), y(t_k) is read, the sensor's reading (effects, the
Measurement frame's float32) goes on the bus after the sensor's computation time, the controller receives it at
the end of the frame, identifies (eqs. 20-21), designs (eqs. 22-23), computes u(k) (clipped to ``u_limit``), and
its Control frame (float32) goes on the bus after its computation time; the actuator writes u(k) at
max(t_k + tau_k, arrival + its computation time) (an overrun when the frame came too late), or never when a newer
sample was written first (superseded). The bus is free when each frame is ready unless the previous frame still
holds it (start = max(ready, bus idle), as :meth:`canloop.busconf.canbus.CanBusModel.transmit`). Since no frame's
timing depends on a value, every instant is computed before the loop; the loop computes the values.

Per-row checks (a row that fails one is run again by the event engine, ``engine = "event"``): every reading and
every u must be encodable in its frame (a diverging loop's are not: the event engine then drops the frame and
the controller sees a gap), and Measurement k must reach the controller before t_(k+1) (else the event engine
sends the next sample's frame first).

The maths is the nodes': :func:`canloop.nodes.identification.rls_update_batch`,
:func:`~canloop.nodes.identification.project_gain_batch`, :func:`canloop.nodes.design.pole_placement_batch`,
:func:`canloop.nodes.control_law.compute_batch` and :class:`canloop.plant.integrator.BatchIntegrator`, each the
scalar function's operations in the scalar function's order over a leading batch dimension.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from canloop.config.experiment import ExperimentConfig, ise_sampled

#: rows of one lockstep at most (a block's rows of one group are run in chunks of this size, or fewer)
BLOCK_ROWS = 2000
#: rows x samples of one lockstep at most: its state and sequences take about 240 bytes per row and sample (a
#: block of 2000 rows of 122 samples: 59 MiB), so a chunk holds at most about 120 MiB whatever the experiments'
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
    if fx.packet_loss_rate:
        return "packet loss"
    if fx.load_step_time_s is not None and fx.load_step_time_s <= loop.duration_s:
        return "load step"
    if loop.ise_definition != "sampled":
        return "continuous ISE"
    if cfg.n_samples > 65536:
        return "more samples than a frame's k counts"
    return None


def covers(cfg: ExperimentConfig) -> bool:
    """True when the batch engine runs ``cfg`` (:func:`uncovered`)."""
    return uncovered(cfg) is None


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
    covered = [i for i, cfg in enumerate(configs) if covers(cfg)]
    t0_wall, t0_cpu = time.perf_counter(), time.thread_time()
    results = []
    for part, traces in _chunks([configs[i] for i in covered], checked=True):  # each chunk reduced to rows at once
        results += results_of_traces([(covered[j], trace) for j, trace in zip(part, traces) if trace is not None])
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
    return (loop.plant, loop.h, cfg.n_samples, cfg.model, loop.design, loop.extra_pole)


class _Lockstep:
    """One group of rows (:func:`_group_key`) run sample by sample."""

    def __init__(self, configs: list[ExperimentConfig]) -> None:
        self.configs = configs

    def run(self) -> list[BatchTrace | None]:
        with np.errstate(all="ignore"):  # a diverging row's infinities are found and sent back, not warned about
            return self._run()

    def _run(self) -> list[BatchTrace | None]:
        from canloop.busconf.canbus import IFS_BITS, frame_bits
        from canloop.busconf.codec import default_codec
        from canloop.config.setup import LoopSetup
        from canloop.nodes.control_law import compute_batch, limit_batch
        from canloop.nodes.design import pole_placement_batch
        from canloop.nodes.identification import project_gain_batch, rls_update_batch
        from canloop.plant.integrator import BatchIntegrator
        cfgs = self.configs
        N, first = len(cfgs), cfgs[0]
        n, h, n_a = first.n_samples, first.h, first.plant.order
        spec = first.design_spec()
        t_s = np.arange(n) * h

        # -- per row: the nodes as LoopSetup builds them (their initial state is read, not re-derived) -----------
        taus = np.empty((N, n))
        hold = np.full(N, np.nan)
        init = {}
        theta0, P0, low, high, has_rst0, rst0 = [], [], np.full(N, np.nan), np.full(N, np.nan), [], []
        lam, trace_max, u_limit = np.empty(N), np.empty(N), np.full(N, np.inf)
        family_rows = _family_delays(cfgs, n, h, taus)
        for i, cfg in enumerate(cfgs):
            if i in family_rows:  # drawn already, by family, all rows at once
                setup = _Setup(buffer_s=None)
            else:
                setup = LoopSetup(cfg)
                taus[i] = setup.taus
            if setup.buffer_s is not None:  # an actuator holding u(k) to t_k + d
                hold[i] = setup.buffer_s
            # what the controller's initial state depends on (ExperimentConfig.controller_settings, the buffer)
            loop = cfg.loop  # the groups, not the flat shorthand (two lookups a name, for every row)
            key = (cfg.compensation.name, cfg.model, loop.plant, loop.h, repr(loop.rls), loop.u_limit, setup.buffer_s)
            if key not in init:
                c = (LoopSetup(cfg) if isinstance(setup, _Setup) else setup).controller()
                init[key] = (c.rls.theta_list(), c.rls.P, c.estimator.gain_bounds, c.rst, c.rls.settings)
            th, P, bounds, rst, rls = init[key]
            theta0.append(th)
            P0.append(P)
            if bounds is not None:
                low[i], high[i] = bounds
            has_rst0.append(rst is not None)
            rst0.append(rst)
            lam[i], trace_max[i] = rls.forgetting, rls.trace_max
            if loop.u_limit is not None:
                u_limit[i] = loop.u_limit
        theta = np.array(theta0, float)
        P = np.array(P0, float)
        p = theta.shape[1]
        nb = p - n_a
        R = np.full((N, nb + 1), np.nan)
        S = np.full((N, n_a + 1), np.nan)
        T = np.full((N, len(spec.observer(nb, n_a))), np.nan)
        has_design = np.array(has_rst0, bool)
        for i, rst in enumerate(rst0):
            if rst is not None:
                R[i], S[i], T[i] = rst.R, rst.S, rst.T

        # -- every instant, before the loop (no frame's timing depends on a value) ----------------------------
        codec = default_codec()
        meas, ctrl = codec.spec("Measurement"), codec.spec("Control")
        buses = [cfg.bus for cfg in cfgs]
        bit_s = np.array([1.0 / bus.bitrate_bps for bus in buses])
        dur_m = frame_bits(meas.dlc, False, "worst") * bit_s
        dur_c = frame_bits(ctrl.dlc, False, "worst") * bit_s
        ifs = IFS_BITS * bit_s
        sensor_s = np.array([bus.timing.sensor_s for bus in buses])
        controller_s = np.array([bus.timing.controller_s for bus in buses])
        actuator_s = np.array([bus.timing.actuator_s for bus in buses])
        t_mrx, t_crx = np.empty((N, n)), np.empty((N, n))
        idle = np.full(N, -np.inf)
        for k in range(n):
            end = np.maximum(t_s[k] + sensor_s, idle) + dur_m
            t_mrx[:, k], idle = end, end + ifs
            end = np.maximum(end + controller_s, idle) + dur_c
            t_crx[:, k], idle = end, end + ifs
        send_back = np.zeros(N, bool)
        send_back |= (t_mrx[:, :-1] >= t_s[None, 1:]).any(axis=1)  # the next sample's frame would go first
        due = np.where(np.isnan(hold)[:, None], taus, np.maximum(hold[:, None], taus))
        t_due = t_s[None, :] + due
        t_ready = t_crx + actuator_s[:, None]
        overrun = t_ready > t_due
        late = t_crx > t_s[None, :] + h
        t_apply = np.maximum(t_due, t_ready)
        buffer_late = t_apply > t_s[None, :] + hold[:, None]  # BufferedActuator: written after t_k + d (NaN: none)
        later_min = np.minimum.accumulate(t_apply[:, ::-1], axis=1)[:, ::-1]  # min over samples >= j
        superseded = np.zeros((N, n), bool)
        superseded[:, :-1] = later_min[:, 1:] < t_apply[:, :-1]
        effective = ~superseded
        t_act = np.where(effective, t_apply, np.nan)
        # the input changes before each sample: slot s of step k holds the s-th sample j written in [t_(k-1), t_k)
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
        fxs = [cfg.faults.effects for cfg in cfgs]
        noise = np.zeros((N, n))
        for i, fx in enumerate(fxs):
            if fx.noise_std:
                noise[i] = fx.rng().standard_normal(n)
        bias = np.array([fx.sensor_bias for fx in fxs])
        noise_std = np.array([fx.noise_std for fx in fxs])
        qstep = np.array([fx.quantization_step or 0.0 for fx in fxs])
        sat = np.array([np.inf if fx.saturation_limit is None else fx.saturation_limit for fx in fxs])
        dead = np.array([np.nan if fx.deadzone_width is None else fx.deadzone_width for fx in fxs])
        gain = np.array([fx.gain_ratio for fx in fxs])
        sensing = bool(bias.any() or noise_std.any() or qstep.any())
        actuating = bool(np.isfinite(sat).any() or np.isfinite(dead).any() or (gain != 1.0).any())
        y_range = _float_range(codec, "Measurement", "y")
        u_range = _float_range(codec, "Control", "u")
        references: dict = {}  # each distinct reference evaluated once
        for cfg in cfgs:
            if cfg.loop.reference not in references:
                references[cfg.loop.reference] = cfg.loop.reference.values(t_s)
        ref = np.stack([references[cfg.loop.reference] for cfg in cfgs])

        plant = BatchIntegrator(first.plant, N)
        depth = max(n_a, nb) + 3
        y_hist, u_hist, r_hist = np.zeros((N, depth)), np.zeros((N, depth)), np.zeros((N, depth))
        y_true, u_k, pe = np.empty((N, n)), np.empty((N, n)), np.empty((N, n))
        plant_input = np.zeros((N, n))
        theta_last = theta.copy()
        saturated = np.zeros(N, np.int64)
        refused = np.zeros(N, np.int64)
        projected = np.zeros(N, np.int64)
        all_rows = np.arange(N)
        for k in range(n):
            for s in range(slots):  # the writes of u(j) before t_k, in time order (apply_at: integrate, then hold)
                j = change[k, s]
                rows = j >= 0
                if rows.any():
                    jj = np.where(rows, j, 0)
                    plant.advance_to(t_apply[all_rows, jj], rows)
                    plant.set_input(plant_input[all_rows, jj], rows)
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
            # the controller: identification (eqs. 20-21), the gain band, the design (eqs. 22-23), the law
            phi = np.concatenate([y_hist[:, :n_a], u_hist[:, :nb]], axis=1)
            pe[:, k], _ = rls_update_batch(theta, P, phi, y, lam, trace_max)
            projected += project_gain_batch(theta, P, n_a, low, high)
            R_new, S_new, T_new, ok = pole_placement_batch(theta, spec, n_a)
            if ok.all():
                R, S, T = R_new, S_new, T_new
                has_design[:] = True
            else:
                refused += ~ok
                R[ok], S[ok], T[ok] = R_new[ok], S_new[ok], T_new[ok]
                has_design |= ok
            r = ref[:, k]
            u = compute_batch(R, S, T, has_design, y_hist, u_hist, r_hist, y, r)
            u, clipped = limit_batch(u, u_limit)
            saturated += clipped
            for hist, value in ((y_hist, y), (u_hist, u), (r_hist, r)):
                hist[:, 1:] = hist[:, :-1]
                hist[:, 0] = value
            u_k[:, k] = u
            if k == n - 1:
                theta_last = theta.copy()
            # the Control frame's u, and what the plant gets of it (PlantEffects.actuate)
            u, bad = _carried(u, u_range)
            send_back |= bad
            if actuating:
                u = np.minimum(np.maximum(u, -sat), sat)
                u = np.where(np.isnan(dead), u, np.where(np.abs(u) <= dead, 0.0, u - np.copysign(dead, u)))
                u = u * gain
            plant_input[:, k] = u + 0.0

        traces: list[BatchTrace | None] = []
        for i, cfg in enumerate(cfgs):
            if send_back[i]:
                traces.append(None)
                continue
            events = {}
            for name, count in (("controller.saturated", saturated[i]), ("controller.design_refused", refused[i]),
                                ("controller.gain_projected", projected[i]), ("actuator.overrun", overrun[i].sum()),
                                ("actuator.late", late[i].sum()), ("actuator.superseded", superseded[i].sum()),
                                ("actuator.buffer_late", buffer_late[i].sum())):
                if count:
                    events[name] = int(count)
            traces.append(BatchTrace(cfg, t_s, ref[i], y_true[i], u_k[i], taus[i], t_act[i], pe[i], theta_last[i],
                                     events, ise_sampled(t_s, ref[i] - y_true[i], h, cfg.loop.ise_window_s)))
        return traces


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

    @property
    def tau_actual(self) -> np.ndarray:
        return self.t_act - self.t

    def result(self) -> dict:
        """The row's results (:func:`canloop.sim.sweep.result_of`)."""
        from canloop.sim.sweep import result_of

        return result_of(self.config, self.t, self.y_true, self.u, self.tau_actual, self.tau_injected,
                         self.prediction_error, self.theta, self.events, self.ise_sampled, self.ise_sampled)


def results_of_traces(traces: list[tuple[int, BatchTrace]]) -> list[tuple[int, dict]]:
    """(index, the row's results) of each (index, trace), the rows of the same sampling instants reduced together
    (:func:`canloop.sim.sweep.results_of`)."""
    from canloop.sim.sweep import results_of

    by_instants: dict[tuple, list[tuple[int, BatchTrace]]] = {}
    for item in traces:
        by_instants.setdefault((item[1].t.size, float(item[1].t[-1])), []).append(item)
    out = []
    for items in by_instants.values():
        trs = [tr for _, tr in items]
        stack = lambda name: np.stack([getattr(tr, name) for tr in trs])  # noqa: E731
        rows = results_of([tr.config for tr in trs], trs[0].t, stack("y_true"), stack("u"), stack("tau_actual"),
                          stack("tau_injected"), stack("prediction_error"), [tr.theta for tr in trs],
                          [tr.events for tr in trs], [tr.ise_sampled for tr in trs], [tr.ise_sampled for tr in trs])
        out += [(i, row) for (i, _), row in zip(items, rows)]
    return out


def simulate_batch(configs: list[ExperimentConfig]) -> list[BatchTrace | None]:
    """The batch engine's runs of ``configs`` (each covered: :func:`covers`), in order; None for a row a
    per-row check sends back to the event engine (module docstring)."""
    out: list[BatchTrace | None] = [None] * len(configs)
    for part, traces in _chunks(configs):
        for i, trace in zip(part, traces):
            out[i] = trace
    return out


def _chunks(configs: list[ExperimentConfig], checked: bool = False):
    """(row indices, their traces) of each lockstep: rows grouped by :func:`_group_key`, each group in chunks of
    at most :data:`BLOCK_ROWS` rows and :data:`MAX_ROW_SAMPLES` rows x samples. ``checked``: every row is known
    to be covered (:func:`covers`), else each is asked."""
    groups: dict[tuple, list[int]] = {}
    for i, cfg in enumerate(configs):
        reason = None if checked else uncovered(cfg)
        if reason is not None:
            raise ValueError(f"the batch engine does not cover this configuration: {reason}")
        groups.setdefault(_group_key(cfg), []).append(i)
    for rows in groups.values():
        chunk = max(1, min(BLOCK_ROWS, MAX_ROW_SAMPLES // configs[rows[0]].n_samples))
        for start in range(0, len(rows), chunk):
            part = rows[start:start + chunk]
            yield part, _Lockstep([configs[i] for i in part]).run()


@dataclass
class _Setup:
    """What the lockstep reads of a LoopSetup, for a row whose delays were drawn by :func:`_family_delays`."""

    buffer_s: float | None


def _family_delays(cfgs: list[ExperimentConfig], n: int, h: float, taus: np.ndarray) -> set[int]:
    """The delays of the rows of compensator ``none`` whose delay is a family (``normal:MEAN,STD``, ...), into
    ``taus``: each row's own uniforms (its seeded stream, as :meth:`DelaySequence.values` draws them), then each
    family's quantiles for all its rows at once (scipy's ppf is elementwise: the same bits, one call instead of
    one per row, which cost 1.6 ms a row). Returns the rows done; LoopSetup draws the others."""
    from canloop.config.delays import parse_delay
    from canloop.config.distributions import FAMILIES, seeded_rng

    by_spec: dict[str, list[int]] = {}
    for i, cfg in enumerate(cfgs):
        if not cfg.compensation.entry.holds:  # a held actuator's d depends on the delays: its LoopSetup draws them
            seq = parse_delay(cfg.delay, h=None)
            if seq.kind == "family":
                by_spec.setdefault(cfg.delay, []).append(i)
    done: set[int] = set()
    for spec, rows in by_spec.items():
        seq = parse_delay(spec, h=None)
        uniforms = np.stack([seeded_rng(seq.name, cfgs[i].seed).random(n) for i in rows])
        taus[rows] = FAMILIES[seq.name].draw(uniforms, seq.mean_s, seq.std_s, h)
        done.update(rows)
    return done


def _float_range(codec, message: str, signal: str) -> tuple[float, float]:
    sig = codec._compiled(message).message.get_signal_by_name(signal)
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
