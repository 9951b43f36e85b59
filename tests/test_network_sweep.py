"""Network sweeps (canloop.network.sweep): canloop sweep over a network file's parameters, one row per cell,
seed and loop, each the same as the network run on its own."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest

from canloop.cli.app import main
from canloop.errors import InputError
from canloop.network.file import read_network
from canloop.network.run import run_network
from canloop.network.sweep import set_key

ROOT = Path(__file__).resolve().parents[1]


def test_set_key_by_name_pattern_and_table():
    doc = {"frames": [{"name": "bg_0", "period_s": 1}, {"name": "bg_1", "period_s": 1}, {"name": "x", "period_s": 1}],
           "loops": [{"name": "a", "controller": {"priority": 1}}], "bus": {"bitrate_bps": 1}}
    out = set_key(doc, "frames.bg_*.period_s", 2, "t")
    assert [f["period_s"] for f in out["frames"]] == [2, 2, 1] and doc["frames"][0]["period_s"] == 1
    assert set_key(doc, "loops.a.controller.priority", 5, "t")["loops"][0]["controller"]["priority"] == 5
    assert set_key(doc, "bus.bitrate_bps", 9, "t")["bus"]["bitrate_bps"] == 9
    with pytest.raises(InputError, match="matches nothing"):
        set_key(doc, "frames.nope.period_s", 2, "t")


def test_a_network_sweep_is_the_network_run_cell_by_cell(tmp_path, capsys):
    spec = tmp_path / "sweep.toml"
    spec.write_text(f'''
[network]
file = "{ROOT / 'networks' / 'paper_invgam_like.toml'}"
seeds = [0, 3]

[axes]
"tasks.vision.exec_s" = ["uniform:0.05,0.1", "uniform:0.18,0.32"]
''')
    out = tmp_path / "rows.parquet"
    assert main(["sweep", str(spec), "--out", str(out), "--summary"]) == 0
    assert "4 rows" in capsys.readouterr().out
    rows = pq.read_table(out).to_pylist()
    assert [(r["tasks.vision.exec_s"], r["seed"]) for r in rows] == [
        ("uniform:0.05,0.1", 0), ("uniform:0.05,0.1", 3), ("uniform:0.18,0.32", 0), ("uniform:0.18,0.32", 3)]
    from dataclasses import replace

    net = read_network(ROOT / "networks" / "paper_invgam_like.toml")
    (direct,) = run_network(replace(net, seed=3))["loops"]
    assert rows[3]["ise"] == direct["ise"] and rows[3]["delay_mean_s"] == direct["delay_mean_s"]
    assert rows[0]["delay_mean_s"] < rows[2]["delay_mean_s"]  # a shorter higher-priority task, shorter delays
    assert all(r["violations"] == 0 for r in rows)


def test_a_network_sweep_on_forked_workers_is_this_process_sweep(tmp_path):
    """The cells on two processes forked from the command's (the default on two cores or more) give the rows of
    the same sweep run in the command's process (--workers 1), to the bit, in the same order."""
    from canloop.network.sweep import load_network_sweep, run_sweep

    spec = tmp_path / "sweep.toml"
    spec.write_text(f'''
[network]
file = "{ROOT / 'networks' / 'paper_invgam_like.toml'}"
seeds = [0, 1, 2]

[axes]
"tasks.vision.exec_s" = ["uniform:0.05,0.1", "uniform:0.18,0.32"]
''')
    import tomllib

    sweep = load_network_sweep(spec, tomllib.loads(spec.read_text()))
    cells = []
    forked = run_sweep(sweep, progress=cells.append, workers=2)
    assert forked == run_sweep(sweep, workers=1) and cells == [1] * 6
    out = tmp_path / "rows.parquet"
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "2"]) == 0
    assert pq.read_table(out).to_pylist() == forked


def _burn(cpu_s: float) -> dict:
    import time

    start = time.process_time()
    while time.process_time() - start < cpu_s:
        pass
    return {"cpu_s": cpu_s}


def test_a_network_sweep_forks_only_where_it_finishes_sooner(monkeypatch):
    """Without --workers, the first two cells run here and the rest go to a forked pool when their CPU, by the
    second cell's, pays the pool's cost (NETWORK_FORK_COST_S): cells of 0.15 s do, cells of a millisecond do not.
    Every report comes back in the cells' order, each once."""
    from canloop.network import sweep as ns
    from canloop.sim import engine

    pools = []

    class Recorded(engine.ForkedPool):
        def __init__(self, workers):
            super().__init__(workers)
            pools.append(workers)

    monkeypatch.setattr(engine, "ForkedPool", Recorded)
    monkeypatch.setattr(engine, "can_fork", lambda: True)
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    monkeypatch.setattr(ns, "_run_one", _burn)
    done = []
    assert ns._run_networks([0.001] * 6, done.append, None) == [{"cpu_s": 0.001}] * 6 and pools == []
    slow = [0.15, 0.15, 0.1, 0.11, 0.12, 0.13]
    assert ns._run_networks(slow, done.append, None) == [{"cpu_s": c} for c in slow] and pools == [2]
    assert done == [1] * 12
    assert ns._run_networks(slow[:2], None, 1) == [{"cpu_s": c} for c in slow[:2]] and pools == [2]


@pytest.mark.parametrize("axes, message", [
    ('"frames.nope.period_s" = [0.01]', "matches nothing"),
    ('"tasks.vision.exec_s" = [-1.0]', "exec_s"),
    ('"loops.*.model" = [3]', "model"),
])
def test_a_bad_network_sweep_is_one_line_exit_2_nothing_written(tmp_path, capsys, axes, message):
    spec = tmp_path / "sweep.toml"
    spec.write_text(f'[network]\nfile = "{ROOT / "networks" / "paper_invgam_like.toml"}"\n[axes]\n{axes}\n')
    out = tmp_path / "rows.parquet"
    assert main(["sweep", str(spec), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "sweep.toml" in err and "\n" not in err
    assert not out.exists()
