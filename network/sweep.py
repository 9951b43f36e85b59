"""Sweeps over a network's parameters (issue 22, point 5): ``canloop sweep SPEC.toml --out FILE.parquet`` with a
``[network]`` table runs one network per cell and writes one row per cell, seed and loop.

A network sweep file::

    [network]
    file = "../networks/bus125k_eight_loops.toml"   # the network every cell starts from (relative to this file)
    seeds = 3                                       # seeds 0..2 (or a list); the network's seed is replaced

    [axes]                                          # a key of the network file each, with a list of values
    "frames.bg_*.period_s" = [0.03, 0.02, 0.015]    # arrays of tables by name: frames.NAME, tasks.NAME, loops.NAME
    "loops.*.model" = [1, 2]                        # NAME may be a shell pattern (fnmatch): every match is set
    "tasks.logger.exec_s" = ["uniform:0.05,0.15", 0.2]
    "loops.loop_8.controller.priority" = [1]        # a loop's task tables: loops.NAME.sensor|controller|actuator
    "bus.bitrate_bps" = [125000, 250000]            # plain tables by their keys: bus, nodes.NODE

The cells are the product of the axes in the file's order, then the seeds. Each cell's network is the file's
document with the axis values set, read by :func:`canloop.network.file.parse_network` (so a value the network
file would refuse is the same one-line error, naming the axis), run by :func:`canloop.network.run.run_network`.

Columns: ``row_id`` (SHA-256 of the cell's network document, its seed and canloop's version), one column per
axis (named as in the file), ``seed``, ``loop``, ``model``, ``ise``, ``diverged``, ``delay_mean_s``,
``delay_std_s``, ``delay_max_s``, ``delay_p99_s``, ``delay_bound_s``, ``late_samples``, ``bus_utilisation``,
``bus_load_observed``, ``violations`` (observed values above their bounds, network-wide: 0 unless the analysis
is wrong), ``network``. The cells run on this machine's cores, in processes forked from this one
(:func:`_run_networks`). Unlike the experiment sweeps (:mod:`canloop.sim.sweep`), a network sweep writes the whole
table at the end (through a temporary name); it is not resumed and not spread over Dask.
"""

from __future__ import annotations

import copy
import fnmatch
import hashlib
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path

from canloop import __version__
from canloop.errors import InputError

_TOP = {"network", "axes"}
_NETWORK = {"file", "seeds"}
ARRAYS = ("frames", "tasks", "loops")


@dataclass(frozen=True)
class NetworkSweep:
    source: str
    document: dict
    base: Path
    axes: tuple[tuple[str, tuple], ...]
    seeds: tuple[int, ...]

    def cells(self):
        """(axis values, seed) in order: the product of the axes, then the seeds."""
        for values in itertools.product(*(v for _, v in self.axes)):
            for seed in self.seeds:
                yield dict(zip((name for name, _ in self.axes), values)), seed


def is_network_sweep(doc: dict) -> bool:
    return isinstance(doc, dict) and "network" in doc


def load_network_sweep(path: str | Path, doc: dict) -> NetworkSweep:
    """The network sweep of the file at ``path`` (already read as ``doc``); errors name the file and the key."""
    where = str(path)
    unknown = sorted(set(doc) - _TOP)
    if unknown:
        raise InputError(f"{where}: unknown table {unknown[0]!r} in a network sweep (known: network, axes)")
    net = doc["network"]
    if not isinstance(net, dict):
        raise InputError(f"{where}: network must be a table, [network]")
    bad = sorted(set(net) - _NETWORK)
    if bad:
        raise InputError(f"{where}: [network] unknown key {bad[0]!r} (known: file, seeds)")
    if not isinstance(net.get("file"), str):
        raise InputError(f"{where}: [network] file is missing (the network file every cell starts from)")
    network_path = Path(net["file"])
    if not network_path.is_absolute():
        network_path = Path(path).parent / network_path
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    try:
        network_doc = tomllib.loads(network_path.read_text())
    except OSError as err:
        raise InputError(f"{where}: [network] file {network_path}: cannot be read ({err.strerror})") from None
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{where}: [network] file {network_path}: not a TOML file ({err})") from None
    seeds = net.get("seeds", 1)
    if isinstance(seeds, int) and not isinstance(seeds, bool) and seeds >= 1:
        seeds = tuple(range(seeds))
    elif isinstance(seeds, list) and seeds and all(isinstance(s, int) and s >= 0 for s in seeds):
        seeds = tuple(seeds)
    else:
        raise InputError(f"{where}: [network] seeds {seeds!r}: a count >= 1 or a list of seeds >= 0")
    axes_doc = doc.get("axes", {})
    if not isinstance(axes_doc, dict):
        raise InputError(f"{where}: axes must be a table, [axes]")
    axes = []
    for name, values in axes_doc.items():
        if not isinstance(values, list) or not values:
            raise InputError(f"{where}: axes.{name!r}: a non-empty list of values")
        for value in values:  # every value must apply and give a network the file reader accepts
            cell_document(network_doc, {name: value}, f"{where}: axes.{name!r} = {value!r}",
                          network_path.parent)
        axes.append((name, tuple(values)))
    return NetworkSweep(where, network_doc, network_path.parent, tuple(axes), seeds)


def set_key(doc: dict, key: str, value, where: str) -> dict:
    """``doc`` with ``key`` (module docstring's syntax) set to ``value``; a key that matches nothing is an error."""
    out = copy.deepcopy(doc)
    parts = key.split(".")
    targets = [out]
    i = 0
    while i < len(parts) - 1:
        part, nxt = parts[i], []
        for t in targets:
            if part in ARRAYS and isinstance(t.get(part), list):
                pattern = parts[i + 1]
                nxt += [item for item in t[part] if isinstance(item, dict)
                        and fnmatch.fnmatchcase(str(item.get("name", "")), pattern)]
            elif isinstance(t.get(part), dict):
                nxt.append(t[part])
        if part in ARRAYS:
            i += 1  # the name pattern was consumed
        i += 1
        targets = nxt
        if not targets:
            raise InputError(f"{where}: {key!r} matches nothing in the network file")
    if i != len(parts) - 1:
        raise InputError(f"{where}: {key!r} names a table, not a key (e.g. frames.NAME.period_s)")
    for t in targets:
        t[parts[-1]] = value
    return out


def cell_document(document: dict, values: dict, where: str, base: Path):
    """The network of one cell: the document with the axis values set, parsed (errors name ``where``)."""
    from .file import parse_network

    doc = document
    for key, value in values.items():
        doc = set_key(doc, key, value, where)
    try:
        return doc, parse_network(doc, "network", base)
    except InputError as err:
        raise InputError(f"{where}: {err}") from None


def row_id(doc: dict, seed: int) -> str:
    text = json.dumps({"network": doc, "seed": seed, "canloop": __version__}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def run_sweep(sweep: NetworkSweep, progress=None, workers: int | None = None) -> list[dict]:
    """Every row of the sweep (module docstring), in order. Every cell's network is read first (a value the
    network file would refuse is refused before any cell runs); the cells then run on ``workers`` processes
    forked from this one (default: every core; 1: in this process), each network's run as it runs alone."""
    from dataclasses import replace

    labels = {name: _labeller(values) for name, values in sweep.axes}
    cells = []
    for values, seed in sweep.cells():
        doc, net = cell_document(sweep.document, values, sweep.source, sweep.base)
        cells.append((values, seed, row_id(doc, seed), replace(net, seed=seed)))
    reports = _run_networks([net for *_, net in cells], progress, workers)
    rows = []
    for (values, seed, rid, _), report in zip(cells, reports):
        for lp in report["loops"]:
            rows.append({
                "row_id": rid, **{k: labels[k](v) for k, v in values.items()}, "seed": seed, "loop": lp["name"],
                "model": lp["model"], "ise": lp["ise"], "diverged": lp["diverged"],
                "delay_mean_s": lp["delay_mean_s"], "delay_std_s": lp["delay_std_s"],
                "delay_max_s": lp["delay_max_s"], "delay_p99_s": lp["delay_p99_s"],
                "delay_bound_s": lp["delay_bound_s"], "late_samples": lp["late_samples"],
                "bus_utilisation": report["bus_utilisation"], "bus_load_observed": report["bus_load_observed"],
                "violations": len(report["violations"]), "network": report["name"],
            })
    return rows


def _run_one(net) -> dict:
    """One cell: :func:`canloop.network.run.run_network`."""
    from .run import run_network

    return run_network(net)


#: what a pool of forked processes costs a network sweep in wall time besides its cells' CPU shared over the
#: workers (forking them, each one's first cell with cold caches, the reports' trips back). Measured on two quiet
#: cores: 4 and 16 cells of networks/paper_invgam_like.toml and 6 and 12 of threeservos_rm.toml took 107-131 ms
#: (medians of five) more on a pool of two than half their time in this process
NETWORK_FORK_COST_S = 0.13


def _run_networks(nets: list, progress, workers: int | None) -> list[dict]:
    """:func:`_run_one` of each network, in order. On ``workers`` processes forked from this one
    (:class:`canloop.sim.engine.ForkedPool`; default: every core) where the platform forks
    (:func:`canloop.sim.engine.can_fork`; not in a daemonic worker, which may not start processes). Without
    ``workers``, the first two cells run here and the rest go to the pool when that finishes sooner, by the second
    cell's CPU time (the first pays the lazy imports): :func:`canloop.sim.engine.forked_pool_pays` with
    :data:`NETWORK_FORK_COST_S`."""
    import os
    import time

    from canloop.sim.engine import ForkedPool, can_fork, daemonic, forked_pool_pays

    asked = workers
    workers = workers or os.cpu_count() or 1
    reports: list = []

    def here(net) -> float:
        """Run ``net`` in this process; its CPU seconds."""
        start = time.process_time()
        reports.append(_run_one(net))
        if progress is not None:
            progress(1)
        return time.process_time() - start

    forking = workers > 1 and len(nets) > 1 and can_fork() and not daemonic()
    if forking and asked is None:
        for net in nets[:2]:
            cpu_s = here(net)
        rest = len(nets) - len(reports)
        forking = forked_pool_pays(rest * cpu_s, min(workers, rest), NETWORK_FORK_COST_S)
    if not forking:
        for net in nets[len(reports):]:
            here(net)
        return reports
    first = len(reports)
    out: list = reports + [None] * (len(nets) - first)
    with ForkedPool(min(workers, len(nets) - first)) as pool:
        for i, report in pool.map_unordered(_run_one, dict(enumerate(nets[first:], first))):
            out[i] = report
            if progress is not None:
                progress(1)
    return out


def _labeller(values):
    """How an axis's values go into its column (one type per column): integers as integers, numbers as floats,
    an axis with any other value as text."""
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return int
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return float
    return str


def write_rows(rows: list[dict], out: Path) -> None:
    """The rows as Parquet (through a temporary name: whole or absent)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pylist(rows).replace_schema_metadata(
        {b"canloop.network_sweep": json.dumps({"format": 1, "canloop": __version__}).encode()})
    tmp = out.with_name(f".{out.name}.part")
    pq.write_table(table, tmp, compression="zstd")
    tmp.replace(out)


def summarise(rows: list[dict], axes: list[str]) -> list[dict]:
    """Per cell (the axis values) and loop: the mean over seeds of the ISE and the delays, and the rows' count."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r[a] for a in axes) + (r["loop"],), []).append(r)
    out = []
    for key, members in groups.items():
        finite = [m["ise"] for m in members if not m["diverged"] and math.isfinite(m["ise"])]
        out.append({**dict(zip(axes, key[:-1])), "loop": key[-1], "seeds": len(members),
                    "diverged": sum(m["diverged"] for m in members),
                    "ise_mean": sum(finite) / len(finite) if finite else None,
                    "delay_mean_s": sum(m["delay_mean_s"] for m in members) / len(members),
                    "delay_max_s": max(m["delay_max_s"] for m in members),
                    "delay_bound_s": members[0]["delay_bound_s"],
                    "bus_utilisation": members[0]["bus_utilisation"]})
    return out
