"""canloop sweep: the delay families' statistics, the sweep file's errors, row identity, resuming an interrupted
sweep without a duplicate or a hole, and the same numbers to the bit in every run (the Dask cluster test is in
tests/test_sweep_dask.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest
from harness import canloop, start_canloop
from scipy import integrate, stats

from canloop import __version__
from canloop.cli.app import main
from canloop.errors import InputError
from canloop.config.delays import parse_delay
from canloop.config.distributions import FAMILIES, Unreachable
from canloop.sim.engine import Engine
from canloop.config.experiment import ExperimentConfig, Reference
from canloop.sim.sweep import MEASURED_COLUMNS, execute, result_of, results_of, spec_from_document
from canloop.sim.sweepfile import SweepFile, read_config

H = 0.33


# -- the delay families ------------------------------------------------------------------------------------

@pytest.mark.parametrize("family,mean_s,std_s", [
    ("uniform", 0.165, 0.06), ("uniform", 0.05, 0.02),
    ("normal", 0.165, 0.04), ("normal", 0.04, 0.035), ("normal", 0.3, 0.02),
    ("gamma", 0.059, 0.06), ("gamma", 0.2, 0.05),
    ("invgamma", 0.251, 0.04), ("invgamma", 0.1, 0.05),
])
def test_family_draws_have_the_asked_statistics(family, mean_s, std_s):
    v = parse_delay(f"{family}:{mean_s},{std_s}").values(200_000, seed=7)
    assert v.min() >= 0.0 and v.max() < H
    # 200 000 draws: the sample mean scatters by std / 450 (< 0.2 ms), the std by a little more
    assert v.mean() == pytest.approx(mean_s, abs=5e-4)
    assert v.std() == pytest.approx(std_s, abs=6e-4)


def test_truncated_normal_parameters_against_numerical_integrals():
    mu, sigma = FAMILIES["normal"].parameters(0.04, 0.035, H)
    density = stats.norm(mu, sigma).pdf
    mass = integrate.quad(density, 0, H)[0]
    m1 = integrate.quad(lambda x: x * density(x), 0, H)[0] / mass
    m2 = integrate.quad(lambda x: x * x * density(x), 0, H)[0] / mass
    assert m1 == pytest.approx(0.04, rel=1e-6)
    assert math.sqrt(m2 - m1 * m1) == pytest.approx(0.035, rel=1e-6)
    assert mu < 0.04  # the mass piled against 0 needs a centre below the mean


def test_truncated_normal_quantiles_are_scipy_stats_truncnorm_s():
    """The normal family's quantiles are scipy.stats.truncnorm.ppf's without importing scipy.stats: intervals in
    the left tail, the right tail and the centre, widths from 0.007 to 20 standard deviations, and q = 0 and 1."""
    from canloop.config.distributions import truncated_normal_quantile

    rng = np.random.default_rng(3)
    for _ in range(300):
        mu, sigma = rng.uniform(-2 * H, 3 * H), H * math.exp(rng.uniform(-5.0, 3.0))
        u = rng.random((3, 40))
        u[0, 0], u[1, 1] = 0.0, 1.0
        a, b = -mu / sigma, (H - mu) / sigma
        np.testing.assert_allclose(truncated_normal_quantile(u, a, b, mu, sigma),
                                   stats.truncnorm.ppf(u, a, b, loc=mu, scale=sigma), rtol=1e-12, atol=0)

@pytest.mark.parametrize("spec,why", [
    # uniform: the interval m +- sqrt(3) s must fit in [0, h): 0.05 - sqrt(3) 0.04 < 0
    ("uniform:0.05,0.04", "cannot have std"),
    # gamma: k = m / (h - m) = 9 at m = 0.297; the power law's std sqrt(k/(k+2)) h/(k+1) = 0.0299 < 0.04 (by hand)
    ("gamma:0.297,0.04", "cannot have std"),
    ("normal:0.0,0.01", "every delay would be 0"),
    ("normal:0.33,0.01", "must be in [0, h)"),
    ("gamma:-0.01,0.01", "must be in [0, h)"),
])
def test_unreachable_statistics_are_refused(spec, why):
    with pytest.raises(InputError, match=__import__("re").escape(why)):
        parse_delay(spec)


def test_std_zero_is_the_constant_mean_and_cells_share_their_uniforms():
    np.testing.assert_array_equal(parse_delay("gamma:0.1,0.0").values(4, 3), [0.1] * 4)
    a = parse_delay("uniform:0.1,0.02").values(50, 5)
    b = parse_delay("uniform:0.2,0.02").values(50, 5)
    np.testing.assert_allclose(b - a, 0.1, atol=1e-12)  # common random numbers: the same uniforms shifted


# -- the sweep file ----------------------------------------------------------------------------------------

SMALL = {
    "sweep": {"seeds": 3},
    "base": {"duration_s": 20.0},
    "axes": {"model": [1, 2]},
    "delays": {"specs": ["rd100"], "grid": [{"family": "normal", "mean_s": [0.1], "std_s": [0.0, 0.03]}]},
}


def _write(tmp_path, text: str):
    path = tmp_path / "s.toml"
    path.write_text(text)
    return path


BAD = [
    ('[axes]\nmodle = [1, 2]\n', "axes.modle: 'modle' is not a field of ExperimentConfig"),
    ('[axes]\n"rls.pzero" = [1.0]\n', "axes.rls.pzero: 'pzero' is not a field of rls"),
    ('[axes]\nmodel = []\n', "axes.model: empty axis"),
    ('[axes]\nmodel = [1, 3]\n', "axes.model[1] = 3: model 3: must be 1 or 2"),
    ('[sweep]\nseed = 3\n', "sweep.seed: unknown key"),
    ('[delays]\nspecs = []\n', "delays.specs: empty axis"),
    ('[[delays.grid]]\nfamily = "normal"\nmean_s = [0.1, 0.4]\nstd_s = [0.01]\n',
     "delays.grid[0].mean_s[1] = 0.4: a mean must be in [0, h) = [0, 0.33) s"),
    ('[[delays.grid]]\nfamily = "uniform"\nmean_s = [0.05]\nstd_s = [0.04]\n',
     "delays.grid[0]: mean_s[0] = 0.05, std_s[0] = 0.04: uniform with mean 0.05 s cannot have std 0.04 s"),
    ('[[delays.grid]]\nfamily = "weibull"\nmean_s = [0.1]\nstd_s = [0.01]\n', "delays.grid[0].family = 'weibull'"),
    ('[delays]\nspecs = ["rd101"]\n', "delays.specs[0]: delay 'rd101': unknown"),
    ('[base]\nrls = {p0 = "big"}\n', "base.rls.p0: 'big' is not a number"),
    ('[axes]\nmodel = [1, 2\n', "not valid TOML"),
    ('[axes]\n"effects.packet_loss_rate" = [0.1, 1.5]\n',
     "axes.effects.packet_loss_rate[1] = 1.5: config.faults.effects: effects.packet_loss_rate = 1.5: must be a "
     "probability in [0, 1]"),
    ('[axes]\n"effects.load_step_time_s" = [-1.0]\n', "effects.load_step_time_s = -1.0: must be >= 0 s"),
]


@pytest.mark.parametrize("text,message", BAD)
def test_bad_sweep_file_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, text, message):
    spec = _write(tmp_path, text if "delays" in text else text + '[delays]\nspecs = ["rd100"]\n')
    out = tmp_path / "out.parquet"
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(spec) in err and message in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]  # no file, no journal


def test_unreachable_scheduler_is_one_line_exit_2(tmp_path, capsys):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    spec = _write(tmp_path, '[delays]\nspecs = ["rd100"]\n')
    out = tmp_path / "out.parquet"
    assert main(["sweep", str(spec), "--out", str(out), "--scheduler", f"tcp://127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"tcp://127.0.0.1:{port}: cannot reach a Dask scheduler" in err
    assert not out.exists() and not (tmp_path / "out.parquet.parts").exists()


def test_out_that_is_not_a_sweep_file_is_refused(tmp_path, capsys):
    import pyarrow as pa

    other = tmp_path / "other.parquet"
    pq.write_table(pa.table({"x": [1, 2]}), other)
    spec = _write(tmp_path, '[delays]\nspecs = ["rd100"]\n')
    assert main(["sweep", str(spec), "--out", str(other), "--workers", "1"]) == 2
    assert "not a canloop sweep file" in capsys.readouterr().err
    assert pq.read_table(other).column_names == ["x"]  # left as it was


def test_axes_shorthands_and_nested_fields():
    spec = spec_from_document({
        "axes": {"reference": ["square", "step:2"], "rls": {"p0": [10.0, 1000.0]}, "u_limit": [2.0]},
        "delays": {"specs": ["gam"]}, "sweep": {"seeds": [4], "ref": False}})
    rows = spec.experiments()
    assert len(rows) == 4
    assert rows[3].config.reference == Reference("step", 2.0) and rows[3].config.rls.p0 == 1000.0
    assert rows[1].config.reference == Reference() and rows[1].config.rls.p0 == 1000.0  # the last axis turns fastest
    assert rows[0].labels == {"model": 2, "reference": "square:1", "rls.p0": 10.0, "u_limit": 2.0, "delay": "gam",
                              "delay_family": "gam", "delay_mean_s": 0.059, "delay_std_s": 0.06, "seed": 4}


def test_size_counts_the_rows_without_listing_them():
    """SweepSpec.size (what canloop sweep reads to start the cluster's fork server early) against hand counts: the
    product of the axes times (the ref row + delays x seeds)."""
    spec = spec_from_document({"sweep": {"seeds": 3}, "axes": {"model": [1, 2], "rls.p0": [10.0, 100.0, 1000.0]},
                               "delays": {"specs": ["rd100", "const:0.1"]}})
    assert spec.size() == 2 * 3 * (1 + 2 * 3) == len(spec.experiments())
    no_ref = spec_from_document({"sweep": {"seeds": [4, 9], "ref": False}, "delays": {"specs": ["rd75"]}})
    assert no_ref.size() == 2 == len(no_ref.experiments())


@pytest.mark.parametrize("pays, C", [("forked_pool_pays", "FORK_COST_S"),
                                     ("local_cluster_pays", "LOCAL_CLUSTER_COST_S")])
def test_other_processes_run_only_where_they_finish_sooner(pays, C):
    """The rules of sim/engine.py: rows of W s of CPU go to w processes (forked, or a local Dask cluster's) when
    W / w plus their own cost C is less than W; else they run in this process (the same rows, the same bits)."""
    from canloop.sim import engine

    pays, C = getattr(engine, pays), getattr(engine, C)
    for w in (2, 4, 8):
        bound = C * w / (w - 1)
        assert not pays(0.99 * bound, w) and pays(1.01 * bound, w)
        # just past the bound the processes' wall (W / w + C) is below this process's (W)
        assert 1.01 * bound / w + C < 1.01 * bound
    assert not pays(1e6, 1)


def test_a_sweep_on_this_machine_runs_where_it_finishes_sooner(monkeypatch):
    """bench.toml's size on two cores: processes forked from this one, or where the platform cannot fork, this
    process (a local Dask cluster costs more than it saves there); a sweep of 1000 rows: this process."""
    from canloop.sim import engine

    monkeypatch.setattr(engine.os, "cpu_count", lambda: 2)
    configs = [ExperimentConfig(seed=s) for s in range(10_000)]
    cpu_s = engine.estimated_cpu_s(configs)
    assert engine.local_cluster_pays(cpu_s, 8) and not engine.local_cluster_pays(cpu_s, 2)
    monkeypatch.setattr(engine, "can_fork", lambda: True)
    chosen = engine.open_engine(configs=configs, n_experiments=len(configs))
    assert type(chosen) is engine.ForkEngine and chosen.workers == 2
    assert type(engine.open_engine(configs=configs[:1000], n_experiments=1000)) is Engine
    assert type(engine.open_engine(workers=2, configs=configs[:1000], n_experiments=1000)) is engine.ForkEngine
    monkeypatch.setattr(engine, "can_fork", lambda: False)
    assert type(engine.open_engine(configs=configs, n_experiments=len(configs))) is Engine


def test_forked_blocks_cover_every_row_once_in_lockstep_groups():
    """A forked pool's blocks: every row once; the batch engine's rows about two blocks a worker, of 200 rows at
    least; the event engine's (acknowledged inputs) in blocks of their own."""
    from canloop.sim import engine

    configs = ([ExperimentConfig(seed=s) for s in range(1000)] + [ExperimentConfig(seed=s, model=1) for s in range(300)]
               + [ExperimentConfig(seed=s, acknowledge=True) for s in range(40)])
    blocks = engine.forked_blocks(configs, 2)
    assert sorted(i for block in blocks for i in block) == list(range(len(configs)))
    sizes = [len(b) for b in blocks if b[0] < 1300]
    # 1300 rows, blocks of ceil(1300 / 4) = 325 at most: model 2's 1000 in four of 250, model 1's 300 in one
    assert sorted(sizes) == [250, 250, 250, 250, 300]
    event = [b for b in blocks if b[0] >= 1300]
    assert all(i >= 1300 for b in event for i in b) and len(event) == 8  # 40 rows, four blocks a worker


def _without_times(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in ("wall_s", "cpu_s")}


def test_a_forked_pool_gives_this_process_rows_and_survives_a_killed_worker():
    """The forked pool's rows are this process's to the bit (its wall and CPU columns apart). A worker killed
    after the first block breaks the pool: a new one, of new processes, computes every block not yet received,
    and every row arrives once; closed, no worker is left."""
    import os
    import signal
    from pathlib import Path

    from canloop.sim import engine

    configs = [ExperimentConfig(seed=s, model=1 + s % 2) for s in range(1600)]  # 2 groups, 4 blocks of 400
    expected = [_without_times(row) for row in engine.run_configs(configs, workers=1)]
    pool = engine.ForkEngine(2)
    got: dict[int, dict] = {}
    with pool:
        rows = pool.run(configs)
        i, row = next(rows)
        got[i] = row
        first = set(pool.pids)
        assert len(first) == 2
        os.kill(next(iter(first)), signal.SIGKILL)
        for i, row in rows:
            assert i not in got
            got[i] = row
        assert pool.pids and not pool.pids & first  # a new pool finished the sweep
        last = set(pool.pids)
    assert [_without_times(got[i]) for i in range(len(configs))] == expected
    assert not any(Path(f"/proc/{pid}").exists() for pid in first | last)


def _engine_in_a_daemon(queue) -> None:
    from canloop.sim import engine

    configs = [ExperimentConfig(seed=s) for s in range(10_000)]
    queue.put([type(engine.open_engine(workers=w, configs=configs, n_experiments=10_000)).__name__
               for w in (None, 2)])


def test_a_daemonic_worker_computes_in_its_own_process():
    """A daemonic process (a multiprocessing pool's worker) may not start processes: there every sweep runs in
    the process itself, never a forked pool or a local cluster."""
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_engine_in_a_daemon, args=(queue,), daemon=True)
    child.start()
    assert queue.get(timeout=120) == ["Engine", "Engine"]
    child.join(timeout=60)
    assert child.exitcode == 0


def _die(rows):
    import os

    os._exit(3)


def test_a_forked_pool_whose_workers_always_die_stops_after_three_pools(monkeypatch):
    """A block that kills every worker it reaches (out of memory, say) does not restart pools for ever: after
    FORK_RETRIES pools broken without a block received, the run raises, naming it."""
    from concurrent.futures.process import BrokenProcessPool

    from canloop.sim import engine

    monkeypatch.setattr(engine, "_forked_task", _die)  # the forked workers inherit the patched module
    pool = engine.ForkEngine(2)
    with pytest.raises(BrokenProcessPool, match=f"{engine.FORK_RETRIES} pools of forked workers died"):
        with pool:
            list(pool.run([ExperimentConfig(seed=s) for s in range(8)]))
    assert not pool.pids


def test_row_id_is_the_configuration_digest_salted_with_the_version():
    rows = spec_from_document(SMALL).experiments()
    # ref (one seed) + rd100 and two normal cells x 3 seeds, for each model
    assert len(rows) == 2 * (1 + 3 * 3) and len({r.row_id for r in rows}) == len(rows)
    for r in rows:
        assert r.row_id == r.config.digest(f"canloop {__version__}")
    assert rows[0].config == ExperimentConfig(model=1, delay="ref", seed=0, duration_s=20.0)


def test_each_rows_text_is_its_own_configurations_canonical_json():
    """experiments() writes a row's text from one template per axis combination and delay, with the row's seed
    put in: it must be the text dumping the row's configuration gives (seeds of several digits, a seed equal to
    another field's value, the bus faults' and effects' own seeds set)."""
    from canloop import settings_json

    doc = {"sweep": {"seeds": [0, 7, 12, 100, 4_000_000_123]}, "axes": {"model": [1, 2], "effects.seed": [0, 7],
           "bus_faults.seed": [3]}, "delays": {"specs": ["rd100", "normal:0.1,0.02"]}}
    rows = spec_from_document(doc).experiments()
    assert len(rows) == 2 * 2 * (1 + 2 * 5)
    for r in rows:
        assert r.config_json == settings_json.canonical(r.config.to_json())
        assert r.row_id == r.config.digest(f"canloop {__version__}")


def test_a_reseeded_configuration_is_the_configuration_replaced_with_that_seed():
    from dataclasses import replace

    from canloop.config.experiment import BusFaults

    cfg = ExperimentConfig(model=1, delay="normal:0.1,0.02", compensator="buffered", buffer_s=0.2, seed=3,
                           bus_faults=BusFaults(loss=0.1, seed=5))
    for seed in (0, 3, 4_000_000_123):
        again = cfg.reseeded(seed)
        assert again == replace(cfg, seed=seed) and repr(again) == repr(replace(cfg, seed=seed))
        assert again.seed == seed and cfg.seed == 3  # the original is left as it was
        assert again.to_json() == replace(cfg, seed=seed).to_json()
        assert again.digest("salt") == replace(cfg, seed=seed).digest("salt")
    assert cfg.reseeded(9).loop is cfg.loop  # the groups shared, not rebuilt


def test_a_rows_results_are_the_same_in_a_stack_and_alone_and_as_numpy_reduces_its_row():
    """results_of reduces N rows at once (the batch engine's blocks); every column of every row must be the value
    numpy gives for that row alone (the event engine's rows: result_of), to the bit: rows with gaps (a superseded
    write's NaN delay, a NaN u, NaN prediction errors inside the ISE window, a row without any), a diverging
    row, two ISE windows and two amplitudes, estimates of two sizes, shared and own events dicts."""
    rng = np.random.default_rng(17)
    N, n = 41, 122
    t = np.arange(n) * H
    y = rng.normal(0.0, 1.0, (N, n)) * 10.0 ** rng.integers(-3, 2, (N, 1))
    u = rng.normal(0.0, 3.0, (N, n))
    tau = rng.uniform(0.0, H, (N, n))
    tau_in = rng.uniform(0.0, H, (N, n))
    pe = rng.normal(0.0, 0.1, (N, n))
    tau[3, [5, 17]] = np.nan
    tau[4, :] = np.nan
    u[5, 40] = np.nan
    u[6, :] = np.nan
    pe[7, 60:63] = np.nan
    pe[8, :] = np.nan
    y[9, 70:] = np.inf
    y[10, 80:] = np.nan
    y[11, :] = np.nan
    loops = [ExperimentConfig(), ExperimentConfig(ise_window_s=(2.0, 30.0), reference=Reference.parse("step:2"))]
    cfgs = [loops[i % 3 == 0] for i in range(N)]
    thetas = [rng.normal(size=5 if i % 2 else 4) for i in range(N)]
    shared = {"actuator.overrun": 2, "controller.saturated": 1}
    events = [shared if i % 4 else {"actuator.late": i} for i in range(N)]
    ise = rng.uniform(0.0, 10.0, N)
    ise[9] = np.inf
    together = results_of(cfgs, t, y, u, tau, tau_in, pe, thetas, events, list(ise), list(ise))
    for i, cfg in enumerate(cfgs):
        alone = result_of(cfg, t, y[i], u[i], tau[i], tau_in[i], pe[i], thetas[i], events[i], ise[i], ise[i])
        assert list(together[i]) == list(alone)
        for key, value in alone.items():
            assert np.asarray(together[i][key]).tobytes() == np.asarray(value).tobytes(), (i, key)
        # what numpy gives for the row alone, one reduction each
        lo, hi = cfg.ise_window_s
        ok_tau, ok_u = np.isfinite(tau[i]), np.isfinite(u[i])
        window_pe = pe[i][(t >= lo) & (t <= hi)]
        window_pe = window_pe[np.isfinite(window_pe)]
        before = u[i][(t < lo) & ok_u]
        expected = {
            "tau_mean_s": np.mean(tau[i][ok_tau]) if ok_tau.any() else math.nan,
            "tau_std_s": np.std(tau[i][ok_tau]) if ok_tau.any() else math.nan,
            "tau_injected_mean_s": np.mean(tau_in[i]), "tau_injected_std_s": np.std(tau_in[i]),
            "u_absmax": np.max(np.abs(u[i][ok_u])) if ok_u.any() else 0.0,
            "u_absmax_before_window": np.max(np.abs(before)) if before.size else 0.0,
            "pe_rms": np.sqrt(np.mean(window_pe**2)) if window_pe.size else math.nan,
        }
        for key, value in expected.items():
            assert np.float64(together[i][key]).tobytes() == np.float64(value).tobytes(), (i, key)
        assert together[i]["theta"] == thetas[i].tolist()
        assert together[i]["events"] == json.dumps(dict(sorted(events[i].items())), separators=(",", ":"))
        y_max = np.nanmax(np.abs(y[i])) if i != 11 else math.inf
        assert together[i]["y_absmax"] == y_max, i
        assert together[i]["diverged"] == (i == 9 or not y_max <= 5.0 * abs(cfg.reference.amplitude)), i
    assert together[9]["diverged"] and together[11]["diverged"] and not together[10]["diverged"]


def test_trace_file_content_is_part_of_the_row_identity(tmp_path):
    trace = tmp_path / "tau.txt"
    trace.write_text("0.1\n0.2\n")
    doc = {"delays": {"specs": [f"file:{trace}"]}, "sweep": {"ref": False}}
    first = spec_from_document(doc).experiments()[0].row_id
    trace.write_text("0.1\n0.25\n")
    assert spec_from_document(doc).experiments()[0].row_id != first


# -- running, resuming, determinism ------------------------------------------------------------------------

class InterruptAfter(Engine):
    """The in-process engine, interrupted (as by Ctrl-C) after n rows."""

    def __init__(self, n: int) -> None:
        self.n = n

    def run(self, configs):
        for count, item in enumerate(super().run(configs)):
            if count == self.n:
                raise KeyboardInterrupt
            yield item


def _values(table):
    return table.drop(list(MEASURED_COLUMNS)).to_pylist()


def test_interrupted_sweep_resumes_without_duplicate_or_hole_and_matches_to_the_bit(tmp_path, monkeypatch):
    import canloop.sim.sweep as sweep

    monkeypatch.setattr(sweep, "FLUSH_S", 0.0)  # journal every row (the interruption may come at any one)
    spec = spec_from_document(SMALL, "small")
    ids = [e.row_id for e in spec.experiments()]

    whole, run = execute(spec, SweepFile(tmp_path / "whole.parquet"), Engine())
    assert run.computed == len(ids) and whole.column("row_id").to_pylist() == ids

    part = SweepFile(tmp_path / "part.parquet")
    with pytest.raises(KeyboardInterrupt):
        execute(spec, part, InterruptAfter(7))
    assert not part.path.exists() and len(list(part.journal.glob("part-*.parquet"))) == 7
    assert len(part.done_ids()) == 7

    table, run = execute(spec, part, Engine())
    assert (run.reused, run.computed) == (7, len(ids) - 7)
    assert table.column("row_id").to_pylist() == ids  # every row once, in the sweep's order
    assert not part.journal.exists()
    assert _values(table) == _values(whole)  # the same numbers, to the bit (floats compared exactly)

    again, run = execute(spec, part, Engine())
    assert run.computed == 0 and _values(again) == _values(whole)


def test_rows_hold_their_whole_configuration(tmp_path):
    spec = spec_from_document(SMALL)
    table, _ = execute(spec, SweepFile(tmp_path / "s.parquet"), Engine())
    rows = table.to_pylist()
    for exp, row in zip(spec.experiments(), rows):
        cfg = read_config(row)
        assert cfg == exp.config and cfg.digest(f"canloop {__version__}") == row["row_id"]
    r = rows[1]  # model 1, rd100, seed 0: what canloop sim computes for it
    from canloop.sim.loop import simulate

    tr = simulate(ExperimentConfig(model=1, delay="rd100", seed=0, duration_s=20.0))
    assert r["ise"] == tr.ise and r["tau_mean_s"] == float(np.nanmean(tr.tau_actual))
    assert r["diverged"] is False and json.loads(r["events"]).get("actuator.overrun", 0) == r["overruns"]


def test_cli_sweep_summary_json_and_plots(tmp_path, capsys):
    spec = _write(tmp_path, """
[sweep]
seeds = 3
[base]
duration_s = 20.0
[axes]
model = [1, 2]
[[delays.grid]]
family = "uniform"
mean_s = [0.05, 0.15]
std_s = [0.0, 0.04]
unreachable = "skip"
""")
    out = tmp_path / "s.parquet"
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "1", "--json",
                 "--plots", str(tmp_path / "plots")]) == 0
    captured = capsys.readouterr()
    assert captured.err == ""  # no progress bar when the output is not a terminal
    doc = json.loads(captured.out)
    assert doc["rows"] == 2 * (1 + 3 * 3) and doc["computed"] == doc["rows"]
    assert doc["skipped_unreachable_cells"] == ["uniform:0.05,0.04"]  # 0.05 - sqrt(3) 0.04 < 0
    cells = {c["delay"]: c for c in doc["summary"]["cells"]}
    table = pq.read_table(out).to_pylist()
    ise = {(r["model"], r["delay"], r["seed"]): r["ise"] for r in table}
    c = cells["uniform:0.15,0.04"]
    i1 = [ise[(1, "uniform:0.15,0.04", s)] for s in range(3)]
    i2 = [ise[(2, "uniform:0.15,0.04", s)] for s in range(3)]
    ref = ise[(1, "ref", 0)]
    expected = 100 * (np.mean(i1) - np.mean(i2)) / (np.mean(i1) - ref)
    assert c["pairs"]["1-2"]["improvement_pct"] == pytest.approx(expected, rel=1e-12)
    assert c["models"]["1"]["ise_median"] == pytest.approx(np.median(i1))
    pngs = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert "improvement_1_vs_2.png" in pngs and any(p.startswith("ise_vs_mean") for p in pngs)
    assert all((tmp_path / "plots" / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)

    assert main(["sweep", str(spec), "--out", str(out), "--workers", "1", "--summary"]) == 0
    text = capsys.readouterr().out
    assert "0 computed" in text and "imp. 1-2" in text and "uniform 150 ms, 40 ms" in text


def test_cli_sweep_from_flags(tmp_path, capsys):
    out = tmp_path / "f.parquet"
    assert main(["sweep", "--axis", "model=1,2", "--delays", "rd100,normal:0.1,0.02", "--seeds", "1",
                 "--out", str(out), "--workers", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["rows"] == 2 * 3
    assert sorted(set(pq.read_table(out).column("delay").to_pylist())) == ["normal:0.1,0.02", "rd100", "ref"]


def test_none_reads_as_none_for_optional_fields_only(tmp_path, capsys):
    spec = spec_from_document({"axes": {"u_limit": ["none", 2.0]}, "delays": {"specs": ["rd100"]},
                               "sweep": {"ref": False}})
    assert [e.config.u_limit for e in spec.experiments()] == [None, 2.0]
    with pytest.raises(InputError, match=r"axes.extra_pole\[0\] = 'none': 'none' is not a number"):
        spec_from_document({"axes": {"extra_pole": ["none"]}, "delays": {"specs": ["rd100"]}})


def test_a_second_sweep_into_the_same_file_is_refused_while_the_first_runs(tmp_path, capsys):
    out = tmp_path / "s.parquet"
    spec = _write(tmp_path, '[delays]\nspecs = ["rd100"]\n')
    with SweepFile(out).lock():
        assert main(["sweep", str(spec), "--out", str(out), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "another canloop sweep is writing it" in err
    assert not out.exists()
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "1"]) == 0  # the lock is gone with its holder
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.parquet", "s.toml"]


def test_ctrl_c_keeps_the_finished_rows_and_the_same_command_finishes(tmp_path):
    import signal
    import time

    # about 8 s of work for one worker, journalled every second (FLUSH_S): the interrupt lands mid-sweep even when
    # a loaded machine slows everything alike (with 20 s experiments the sweep could finish before it arrived).
    # Acknowledged inputs keep the rows on the event engine: the batch engine computes these 162 rows in a second
    spec = _write(tmp_path, '[sweep]\nseeds = 40\n[base]\nduration_s = 100.0\nacknowledge = true\n'
                            '[axes]\nmodel = [1, 2]\n[delays]\nspecs = ["rd100", "invgam"]\n')
    out = tmp_path / "s.parquet"
    args = ("sweep", spec, "--out", out, "--workers", "1", "--json")
    proc = start_canloop(*args)
    parts = tmp_path / "s.parquet.parts"
    deadline = time.monotonic() + 60
    while not list(parts.glob("part-*.parquet")):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and err.count("\n") == 1 and "interrupted" in err, err
    assert not out.exists() and not (tmp_path / "s.parquet.lock").exists()
    kept = SweepFile(out).done_ids()
    assert 0 < len(kept) < 2 * (1 + 2 * 40)
    done = canloop(*args)
    doc = json.loads(done.stdout)
    assert (doc["reused"], doc["computed"]) == (len(kept), doc["rows"] - len(kept))
    ids = pq.read_table(out).column("row_id").to_pylist()
    assert ids == [e.row_id for e in spec_from_document(
        {"sweep": {"seeds": 40}, "base": {"duration_s": 100.0, "acknowledge": True}, "axes": {"model": [1, 2]},
         "delays": {"specs": ["rd100", "invgam"]}}).experiments()]


@pytest.mark.parametrize("name,rows", [("smoke", 292), ("bench", 10_004), ("map", 18_484), ("readings", 1_464)])
def test_shipped_sweep_files_read_and_expand(name, rows):
    from pathlib import Path

    from canloop.sim.sweep import load_spec

    spec = load_spec(Path(__file__).resolve().parents[1] / "sweeps" / f"{name}.toml")
    assert len(spec.experiments()) == rows
