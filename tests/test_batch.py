"""The batch engine (canloop.sim.batch) against the event engine (canloop.sim.loop.simulate), the reference.

The verification sweep: 2000 rows drawn (seeded) over every axis the batch engine covers: the shipped loops (orders
1 to 3, modal and non-modal plants), models 1 and 2, the compensators none, buffered, measured and lqg, the
paper's delay sequences, families, constants (below and above h), a trace file with delays beyond a period
(superseded writes), the references, RLS and design settings, u_limit, node timings and bit rates (overruns),
plant effects (the load step and lost updates among them) and two durations. Every row's ISE, final theta, design model, u and y sequence must equal the event
engine's to the bit (both engines call the same lane functions: canloop.lanes, docs/batch.md), but where a matrix
exponential enters (a non-modal plant's step, the lqg's Gamma(tau): scipy's expm for one matrix, expm_stack for a
stack), within the issue's 1e-9 relative; and its flags (diverged, overruns, every event count) must be identical.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from canloop.busconf.canbus import PeriodicSource
from canloop.config.experiment import BusFaults, ExperimentConfig, NodeTiming, Reference
from canloop.config.loop import read_loop
from canloop.nodes.actuator import WatchdogSettings
from canloop.nodes.control_law import ControlLaw, compute_batch, limit_batch
from canloop.nodes.design import DesignSpec, pole_placement, pole_placement_batch
from canloop.nodes.history import LoopHistory
from canloop.nodes.identification import RLSSettings, RecursiveLeastSquares, project_gain_batch, rls_update_batch
from canloop.plant.effects import PlantEffects
from canloop.sim.batch import covers, run_block, simulate_batch, uncovered
from canloop.sim.loop import simulate
from canloop.sim.sweep import result_of, run_experiment

ROOT = Path(__file__).resolve().parents[1]
LOOPS = sorted((ROOT / "loops").glob("*.toml"))


def _verification_configs(n_rows: int, trace_path: Path) -> list[ExperimentConfig]:
    rng = np.random.default_rng(20261223)
    loops = [read_loop(p) for p in LOOPS]
    delays_any = ["rd75", "rd100", "norm", "gam", "invgam", "ref", "const:0.1", "const:0.4", "const:0.0015",
                  "uniform:0.15,0.05", "normal:0.1,0.03", "gamma:0.2,0.05", "invgamma:0.2,0.05",
                  f"file:{trace_path}"]
    delays_in_period = ["rd75", "norm", "gam", "const:0.1", "uniform:0.15,0.05", "normal:0.1,0.03"]
    references = [Reference(), Reference.parse("step:2"), Reference.parse("square:0.5")]
    rls = [RLSSettings(), RLSSettings(p0=10.0), RLSSettings(forgetting=0.98, trace_max=1e3), RLSSettings(p0=1000.0)]
    effects = [PlantEffects(), PlantEffects(noise_std=0.01, seed=3), PlantEffects(quantization_step=0.002),
               PlantEffects(gain_ratio=1.3, sensor_bias=0.05), PlantEffects(saturation_limit=3.0),
               PlantEffects(deadzone_width=0.05),
               # a load step between samples, and one at a sample's instant (9.9 s = 30 h: after the sample)
               PlantEffects(load_step_time_s=13.0, load_step_magnitude=0.5),
               PlantEffects(load_step_time_s=30 * 0.33, load_step_magnitude=-0.4, saturation_limit=3.0)]
    # lost updates (noise and losses from one stream), with a load step; not where the actuator reports its writes
    lossy = [PlantEffects(packet_loss_rate=0.1, seed=4), PlantEffects(packet_loss_rate=0.3, noise_std=0.005, seed=5),
             PlantEffects(packet_loss_rate=0.05, load_step_time_s=7.0, load_step_magnitude=0.3, deadzone_width=0.05,
                          seed=6)]
    timings = [NodeTiming(), NodeTiming(controller_s=0.01)]
    out = []
    # the plants without distinct modes (dc_motor's integrator, third_order_lag's triple pole) take the exact
    # step by the matrix exponential, about 30 times the event engine's modal cost: about 1 % of the rows
    slow = {"dc_motor", "third_order_lag"}
    weights = np.array([0.02 if lp.name in slow else 1.0 for lp in loops])
    weights /= weights.sum()
    for i in range(n_rows):
        loop = loops[rng.choice(len(loops), p=weights)]
        compensator = str(rng.choice(["none", "buffered", "measured", "lqg"], p=[0.6, 0.2, 0.1, 0.1]))
        delay = str(rng.choice(delays_any if compensator == "none" else delays_in_period))
        model = 2 if compensator in ("measured", "lqg") else int(rng.integers(1, 3))  # their own models: model 2's
        cfg = loop.experiment(
            model=model, delay=delay, seed=int(rng.integers(0, 1000)), compensator=compensator,
            reference=references[rng.integers(len(references))],
            rls=rls[rng.integers(len(rls))],
            extra_pole=float(rng.choice([0.0, 0.3])),
            u_limit=[None, 2.0, 5.0][rng.integers(3)],
            effects=(effects + ([] if compensator in ("measured", "lqg") else lossy))[
                rng.integers(len(effects) + (0 if compensator in ("measured", "lqg") else len(lossy)))],
            timing=timings[rng.integers(len(timings))],
            bitrate_bps=int(rng.choice([500_000, 125_000])),
            duration_s=float(rng.choice([40.0, 20.0])),
        )
        out.append(cfg)
    return out


@pytest.fixture(scope="module")
def trace_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("trace") / "delays.csv"
    # a measured-looking trace with delays beyond a period: 0.45 s then 0.05 s writes u(k+1) before u(k)
    path.write_text("\n".join(str(v) for v in [0.1, 0.45, 0.05, 0.2, 0.7, 0.0, 0.3, 0.001, 0.32, 0.15]) + "\n")
    return path


def _same(a, b) -> bool:
    """Equal to the bit (NaN where the other is NaN)."""
    return np.array_equal(np.asarray(a, float), np.asarray(b, float), equal_nan=True)


def _close(a, b) -> bool:
    """Within the issue's 1e-9 relative (NaN where the other is NaN)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    both_nan = np.isnan(a) & np.isnan(b)
    diff = np.where(both_nan, 0.0, np.abs(a - b) / np.maximum(np.abs(b), 1e-300))
    return float(np.max(diff, initial=0.0)) <= 1e-9


def _modal(cfg) -> bool:
    """Whether the plant integrates in modal coordinates (distinct, nonzero poles): no matrix exponential."""
    return not (cfg.plant.den[-1] == 0.0 or cfg.plant.order == 3)


def test_the_verification_sweep_matches_the_event_engine(trace_file):
    configs = _verification_configs(2000, trace_file)
    assert all(covers(cfg) for cfg in configs)
    traces = simulate_batch(configs)
    sent_back = [cfg for cfg, tr in zip(configs, traces) if tr is None]
    compared = exact = 0
    superseded = overruns = saturated = non_modal = lossy = loaded = 0
    by_compensator: dict[str, int] = {}
    for cfg, tr in zip(configs, traces):
        if tr is None:
            continue
        ev = simulate(cfg)
        where = f"{cfg.plant} model {cfg.model} {cfg.compensator} {cfg.delay} seed {cfg.seed}"
        # the same lane functions on both sides: equal to the bit, but where a matrix exponential enters (a
        # non-modal plant's step, the lqg's Gamma(tau): scipy's expm for one matrix, expm_stack for a stack), to
        # the bound (docs/batch.md says by how much)
        same = _same if _modal(cfg) and cfg.compensator != "lqg" else _close
        exact += same is _same
        assert same(tr.ise_sampled, ev.ise), where
        assert same(tr.theta, ev.theta[-1]), where
        assert same(tr.y_true, ev.y_true), where
        assert same(tr.u, ev.u), where
        assert same(tr.design_theta, ev.design_theta), where
        assert np.array_equal(tr.tau_injected, ev.tau_injected), where  # the same draws, to the bit
        assert np.array_equal(np.isnan(tr.t_act), np.isnan(ev.t_act)), where
        assert tr.events == ev.events, where
        b = tr.result()
        e = result_of(cfg, ev.t, ev.y_true, ev.u, ev.tau_actual, ev.tau_injected, ev.prediction_error, ev.theta[-1],
                      ev.events, ev.ise, ev.ise_sampled)
        assert (b["diverged"], b["overruns"], json.loads(b["events"])) == (
            e["diverged"], e["overruns"], json.loads(e["events"])), where
        compared += 1
        by_compensator[cfg.compensator] = by_compensator.get(cfg.compensator, 0) + 1
        superseded += tr.events.get("actuator.superseded", 0) > 0
        overruns += tr.events.get("actuator.overrun", 0) > 0
        saturated += tr.events.get("controller.saturated", 0) > 0
        non_modal += not _modal(cfg)
        lossy += tr.events.get("bus.lost_control", 0) > 0
        loaded += cfg.effects.load_step_time_s is not None
    # the sweep reaches what it is meant to: superseded writes, overruns, saturation; few rows sent back
    assert superseded and overruns and saturated and non_modal and lossy > 50 and loaded > 50
    assert exact > 0.85 * compared  # most rows are held to the bit
    assert min(by_compensator.get(name, 0) for name in ("none", "buffered", "measured", "lqg")) >= 100
    assert len(sent_back) < 0.05 * len(configs)
    for cfg in sent_back:
        ev = simulate(cfg)
        # sent back because a value left what its frame carries (the event engine drops it), or, for the
        # compensators whose actuator reports, because a write came at or after the next sample (superseded: NaN),
        # or the last one a period or more (to the frame's microsecond) after its sample
        late_write = not (np.all(ev.t_act[:-1] < ev.t[1:]) and ev.t_act[-1] - ev.t[-1] < cfg.h - 1e-6)
        assert "bus.unencodable" in ev.events or (cfg.compensation.entry.info.reports_actuation and late_write), (
            f"{cfg.plant} {cfg.compensator} {cfg.delay} seed {cfg.seed}")
    assert compared + len(sent_back) == len(configs)


def test_a_row_is_the_same_alone_and_in_a_block():
    configs = [ExperimentConfig(model=m, delay=d, seed=s) for m in (1, 2) for d in ("rd100", "invgam") for s in range(5)]
    together = run_block(configs)
    for cfg, row in zip(configs, together):
        alone = run_block([cfg])[0]
        drop = ("wall_s", "cpu_s")
        assert {k: v for k, v in alone.items() if k not in drop} == {k: v for k, v in row.items() if k not in drop}
        assert row["engine"] == "batch"


def test_a_sweeps_blocks_hold_one_lockstep_each_and_every_row_once():
    from canloop.sim.batch import _group_key, lockstep_blocks

    # two models (two locksteps), rows of the event engine among them, and a group of 7 rows cut by 3
    configs = [ExperimentConfig(model=m, delay=d, seed=s) for m in (1, 2) for d in ("rd100", "invgam") for s in range(5)]
    configs[3] = replace(configs[3], acknowledge=True)
    configs[14] = replace(configs[14], acknowledge=True)
    configs += [ExperimentConfig(model=1, seed=s, duration_s=20.0) for s in range(7)]
    blocks = lockstep_blocks(configs, 3)
    assert sorted(i for block in blocks for i in block) == list(range(len(configs)))
    for block in blocks:
        kinds = {"event" if not covers(configs[i]) else _group_key(configs[i]) for i in block}
        assert len(kinds) == 1 and 1 <= len(block) <= 3
    sizes = sorted(len(block) for block in blocks if configs[block[0]].duration_s == 20.0)
    assert sizes == [2, 2, 3]  # 7 rows in three near-equal blocks, not 3 + 3 + 1
    # a block is what run_block computes: the rows are the same however they are cut
    together = run_block(configs)
    for block in blocks:
        for i, row in zip(block, run_block([configs[i] for i in block])):
            assert {k: v for k, v in row.items() if k not in ("wall_s", "cpu_s")} == {
                k: v for k, v in together[i].items() if k not in ("wall_s", "cpu_s")}


def test_every_configuration_field_is_modelled_or_left_to_the_event_engine():
    import dataclasses

    from canloop.sim.batch import EVENT_ONLY_FIELDS, MODELLED_FIELDS

    from canloop.config.experiment import GROUPS, SHORTHAND

    # every field of every group, by its flat name (a group's field without one fails here: KeyError), and the
    # top-level ones: a field added to ExperimentConfig fails here until it is classified (the next test gives
    # each event-only field's reason)
    flat = {path: name for name, path in SHORTHAND.items()}
    names = {f.name for f in dataclasses.fields(ExperimentConfig) if f.name not in GROUPS}
    names |= {flat[(group, f.name)] for group, cls in GROUPS.items() for f in dataclasses.fields(cls)}
    assert names == MODELLED_FIELDS | EVENT_ONLY_FIELDS and not MODELLED_FIELDS & EVENT_ONLY_FIELDS


@pytest.mark.parametrize("change, reason", [
    ({"bus_faults": BusFaults(loss=0.1)}, "bus faults"),
    ({"interference": (PeriodicSource(0x50, 0.01),)}, "interfering traffic"),
    ({"measurement_timeout_s": 0.2}, "measurement timeout"),
    ({"watchdog": WatchdogSettings()}, "the watchdog"),
    ({"controller_restarts": ((10.0, 11.0),)}, "controller restarts"),
    ({"acknowledge": True}, "acknowledged inputs"),
    ({"compensator": "measured", "effects": PlantEffects(packet_loss_rate=0.05)}, "packet loss with actuation reports"),
    ({"ise_definition": "continuous"}, "continuous ISE"),
])
def test_what_the_batch_engine_does_not_cover_runs_on_the_event_engine(change, reason):
    cfg = replace(ExperimentConfig(model=2, delay="rd75", seed=1), **change)
    assert uncovered(cfg) == reason
    row = run_block([cfg, ExperimentConfig(seed=1)])
    assert row[0]["engine"] == "event" and row[1]["engine"] == "batch"
    expected = run_experiment(cfg)
    assert row[0]["ise"] == expected["ise"] and row[0]["events"] == expected["events"]


def test_a_diverging_row_is_sent_back_to_the_event_engine():
    cfg = ExperimentConfig(model=1, delay="const:0.5", seed=0)  # diverges: its y leaves what a frame carries
    assert covers(cfg) and simulate_batch([cfg]) == [None]
    row = run_block([cfg])[0]
    assert row["engine"] == "event" and "bus.unencodable" in json.loads(row["events"])


def test_a_reporting_row_whose_write_comes_after_the_next_sample_is_sent_back():
    # the controller's 0.34 s (beyond h = 0.33 s) puts every write after t_(k+1): the event heap then sends
    # Measurement k + 1 before Actuated(k), an order the batch engine does not model (the lqg refuses such a loop:
    # its design holds the loop's own delay within the period)
    late = ExperimentConfig(model=2, compensator="measured", delay="rd75", seed=2,
                            timing=NodeTiming(controller_s=0.34), duration_s=10.0)
    on_time = replace(late, timing=NodeTiming(controller_s=0.01))
    assert covers(late) and simulate_batch([late]) == [None]
    assert simulate_batch([on_time])[0] is not None
    rows = run_block([late, on_time])
    assert [row["engine"] for row in rows] == ["event", "batch"]
    assert rows[0]["ise"] == run_experiment(late)["ise"]


# -- the node maths on lanes of N: each row the scalar functions' bits ---------------------------------------------

def test_rls_update_on_lanes_is_each_experiments_scalar_update_to_the_bit():
    """N experiments' RLS steps and gain bands in one call of each: every row equals its own scalar
    RecursiveLeastSquares to the bit, a non-finite row is left as it was, the trace bound and the band included."""
    rng = np.random.default_rng(5)
    N = 7
    for model in (1, 2):
        scalars = [RecursiveLeastSquares(model, RLSSettings(trace_max=50.0)) for _ in range(N)]
        theta = np.ascontiguousarray(np.array([s.theta for s in scalars]).T)
        P = np.ascontiguousarray(np.array([s.P for s in scalars]).transpose(1, 2, 0))
        clamps = np.zeros(N, int)
        for step in range(200):
            phi = rng.normal(size=(theta.shape[0], N)) * (1 + 20 * (step % 50 < 5))  # bursts that hit the bound
            y = rng.normal(size=N)
            if step == 17:
                phi[1, 3] = np.nan  # refused by row 3's scalar RLS: its estimate stays
            errs = [s.update(phi[:, i], y[i]) for i, s in enumerate(scalars)]
            err_b, clamped = rls_update_batch(theta, P, list(phi), y, np.full(N, 0.99), np.full(N, 50.0))
            clamps += clamped
            assert np.array_equal(err_b, np.array(errs), equal_nan=True)
            low, high = np.full(N, 0.05), np.full(N, 0.2)
            low[0] = high[0] = np.nan  # row 0 has no band
            moved = [s.project_gain(low[i], high[i]) if i else False for i, s in enumerate(scalars)]
            moved_b, _ = project_gain_batch(theta, P, 2, low, high)
            assert moved_b.tolist() == moved
            for i, s in enumerate(scalars):
                assert theta[:, i].tolist() == s.theta_list() and np.array_equal(P[:, :, i], s.P)
        assert clamps.tolist() == [s.windup_clamps for s in scalars] and clamps.sum() > 0
        assert any(s.updates < 200 for s in scalars)


def test_pole_placement_on_lanes_is_the_scalar_design_to_the_bit():
    rng = np.random.default_rng(9)
    spec = DesignSpec()
    for nb in (2, 3):
        thetas = np.concatenate([rng.normal([1.5, -0.6], 0.2, size=(300, 2)), rng.normal(0.1, 0.1, size=(300, nb))],
                                axis=1)
        thetas[0, 2:] = 0.0  # B(1) = 0: refused
        thetas[1, 0] = np.inf  # not finite: refused
        R, S, T, ok = pole_placement_batch(thetas, spec, 2)
        assert not ok[0] and not ok[1]
        for i, th in enumerate(thetas):
            try:
                rst = pole_placement(th, spec, 2)
            except ValueError:
                assert not ok[i]
                continue
            assert ok[i] and tuple(R[i]) == rst.R and tuple(S[i]) == rst.S and tuple(T[i]) == rst.T


def test_control_law_on_lanes_is_the_scalar_law_to_the_bit():
    from canloop.nodes.design import pole_placement

    rng = np.random.default_rng(2)
    N = 6
    rsts = [pole_placement([1.6, -0.7, 0.1 + 0.02 * i, 0.05, 0.01], DesignSpec(), 2) for i in range(N)]
    histories = [LoopHistory(6) for _ in range(N)]
    for history in histories:
        for _ in range(6):
            history.push(float(rng.normal()), float(rng.normal()), 1.0)
    y, r = rng.normal(size=N), np.full(N, -1.0)
    limits = np.array([0.5, 1e6] * (N // 2))  # the odd rows never clip
    laws = [ControlLaw(u_limit=float(limit)) for limit in limits]
    expected = [law.limit(law.compute(rst, hist, y[i], r[i])) for i, (law, rst, hist) in
                enumerate(zip(laws, rsts, histories))]
    rows = lambda name: np.array([getattr(x, name) for x in rsts])  # noqa: E731
    past = lambda name: np.array([getattr(hist, name) for hist in histories])  # noqa: E731
    u = compute_batch(rows("R"), rows("S"), rows("T"), np.ones(N, bool), past("y"), past("u"), past("r"), y, r)
    u, clipped = limit_batch(u, limits)
    assert u.tolist() == expected
    assert clipped.tolist() == [law.events["saturated"] == 1 for law in laws] and 0 < clipped.sum() < N
    # without a design: the last input
    assert compute_batch(rows("R"), rows("S"), rows("T"), np.zeros(N, bool), past("y"), past("u"), past("r"), y,
                         r).tolist() == [hist.u[0] for hist in histories]


def test_the_measured_compensators_maths_on_lanes_is_the_scalar_maths_to_the_bit():
    from canloop.nodes.compensation import delay_moments, expected_model, fold_delay, measured_regressor, moments_of

    rng = np.random.default_rng(11)
    h, lam, N = 0.2, 0.99, 5
    for n_a in (1, 2, 3):
        p = 2 * n_a + 3 * n_a
        weight, sums, delays = np.zeros(N), [np.zeros(N) for _ in range(3)], [[] for _ in range(N)]
        for _ in range(50):
            y_past, u_past = rng.normal(size=(n_a, N)), rng.normal(size=(n_a + 1, N))
            tau_past = rng.uniform(0, h, size=(n_a, N))
            phi_b = measured_regressor(y_past, u_past, tau_past, h, 3, n_a)
            assert len(phi_b) == p
            for i in range(N):
                phi = measured_regressor(y_past[:, i].tolist(), u_past[:, i].tolist(), tau_past[:, i].tolist(), h, 3,
                                         n_a)
                assert [v[i] for v in phi_b] == phi
            tau = rng.uniform(0, h, size=N)
            for i in range(N):
                delays[i].append(float(tau[i]))
            weight, sums = fold_delay(weight, sums, tau, h, np.full(N, lam), 3)
            theta = rng.normal(size=(p, N))
            model_b = expected_model(theta, moments_of(weight, sums), 3, n_a)
            for i in range(N):
                model = expected_model(theta[:, i].tolist(), delay_moments(delays[i], h, lam), 3, n_a)
                assert [v[i] for v in model_b] == model
        # no delay folded in yet: E[s^j] = 0, B = B0 with b_(n+1) = 0
        theta = rng.normal(size=(p, N))
        model_b = expected_model(theta, moments_of(np.zeros(N), [np.zeros(N)] * 3), 3, n_a)
        assert [v[0] for v in model_b] == expected_model(theta[:, 0].tolist(), [0.0] * 3, 3, n_a)
        assert model_b[-1].tolist() == [0.0] * N


def test_the_lqg_step_on_lanes_is_each_scalar_controllers_to_the_bit():
    """N LQG controllers of different delay distributions, each fed its own measurements and reported delays, against
    lqg_predict and lqg_update on lanes of N with the nodes' Gammas: every x^, u and innovation equal to the bit; the
    batch engine's Gammas (delay_gammas, all N delays at once) equal the nodes' to rounding."""
    from canloop.busconf.messages import Actuated, Measurement
    from canloop.config.setup import LoopSetup
    from canloop.nodes.lqg import delay_gammas, lqg_predict, lqg_update

    cfgs = [ExperimentConfig(compensator="lqg", delay=delay, seed=3) for delay in ("rd75", "rd100", "gam", "invgam")]
    nodes = [LoopSetup(cfg).controller() for cfg in cfgs]
    designs = [node.design for node in nodes]
    N, h, d0 = len(nodes), cfgs[0].h, designs[0]
    lanes = lambda name: list(np.ascontiguousarray(np.stack([getattr(d, name) for d in designs]).T))  # noqa: E731
    K, L, x_ref = lanes("K"), lanes("L"), lanes("x_ref")
    M, u_ref = np.array([d.M for d in designs]), np.array([d.u_ref for d in designs])
    Phi, C = d0.Phi.tolist(), d0.C.tolist()
    rng = np.random.default_rng(4)
    x, u1, u2, z = [np.zeros(N) for _ in Phi], np.zeros(N), np.zeros(N), np.zeros(N)
    for k in range(40):
        y, r = rng.normal(size=N), np.ones(N)
        if k == 0:
            x_pred = [0.0] * len(Phi)
        else:  # the delays of sample k - 1, reported as each node would hear them
            tau = rng.uniform(0, h, size=N)
            for node, t in zip(nodes, tau):
                node.on_actuated(Actuated(k - 1, float(t), 0))
            # the Gammas the nodes computed (scipy's expm per report); the batch engine's, by expm_stack, to rounding
            G2 = np.array([node.delays[k - 1][0] for node in nodes])
            G3 = np.array([node.delays[k - 1][1] for node in nodes])
            G2_b, G3_b = delay_gammas(cfgs[0].plant, h, tau)
            np.testing.assert_allclose(G2_b, G2, rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(G3_b, G3, rtol=1e-12, atol=1e-15)
            x_pred = lqg_predict(Phi, x, list(G2.T), list(G3.T), u1, u2)
        controls = [node.on_measurement(Measurement(k, float(v))) for node, v in zip(nodes, y)]
        x_hat, u, err = lqg_update(C, K, L, M, x_ref, u_ref, x_pred, u1, z, y, r)
        for i, (node, c) in enumerate(zip(nodes, controls)):
            assert [v[i] for v in x_hat] == node.x_filtered and u[i] == c.u and err[i] == node.last_error
        x, u2, u1, z = x_hat, u1, np.array([c.u for c in controls]), z + h * (r - y)


def test_the_reported_delays_are_rounded_as_the_actuated_frame_carries_them():
    from canloop.busconf.codec import default_facts, quantiser
    from canloop.sim.batch import _reported_delays

    rng = np.random.default_rng(8)
    h = 0.2
    delays = np.concatenate([rng.uniform(0, h, 20000), rng.integers(0, 200000, 2000) * 1e-6 + 0.5e-6,
                             [0.0, -1e-9, h - 1e-7, h - 4e-7, 2.5e-6, 3.5e-6]])
    quantise = quantiser("Actuated", "delay_s")
    carried, bad = _reported_delays(default_facts(), delays[None, :], h)
    scalar = [quantise(max(0.0, float(v))) for v in delays]
    assert carried[0].tolist() == scalar and not bad[0] and all(0.0 <= v < h for v in scalar)
    late = np.array([[0.05, h + 1e-3], [0.05, 0.1]])  # a delay of a period or more: the nodes do not take it
    assert _reported_delays(default_facts(), late, h)[1].tolist() == [True, False]
