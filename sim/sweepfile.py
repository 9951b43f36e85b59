"""A sweep's results as Parquet (pyarrow): one row per experiment, written and read by this module only.

The file ``OUT.parquet`` holds complete results only. While a sweep runs, finished rows go into a journal
folder beside it, ``OUT.parquet.parts/``, one Parquet part per flush, each written to a temporary name and then
renamed (a part is whole or absent, whatever kills the process). A sweep started again reads the file and the
journal, and computes only the rows whose ``row_id`` is in neither; at the end the file is rewritten (again
through a temporary name) with every row once, in the sweep's order, and the journal removed.

Columns: ``row_id`` (:meth:`ExperimentConfig.digest` salted with canloop's version), the label columns of
:class:`canloop.sim.sweep.Experiment` (model, reference, one per axis, delay, delay_family, delay_mean_s,
delay_std_s, seed), the results of :func:`canloop.sim.sweep.run_experiment`, ``config`` (the whole
configuration, canonical JSON of :meth:`ExperimentConfig.to_json`; :func:`read_config` reads it back) and
``canloop_version``. The file's metadata key ``canloop.sweep`` holds ``{"format": 1, "canloop": VERSION}``.
Every value but ``wall_s`` and ``cpu_s`` (measurements) is the same to the bit when the same sweep is run again.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Iterable, Sequence
from pathlib import Path

from canloop import __version__
from canloop.errors import InputError
from canloop.config.experiment import ExperimentConfig

FORMAT_VERSION = 1
META_KEY = b"canloop.sweep"


def record(row_id: str, labels: dict, config_json: str, result: dict) -> dict:
    """One row of the table (``config_json``: ``settings_json.canonical(config.to_json())``)."""
    return {"row_id": row_id, **labels, **result, "config": config_json, "canloop_version": __version__}


def read_config(row: dict) -> ExperimentConfig:
    """The configuration a row was computed with (the ``config`` column, through the one serialisation)."""
    return ExperimentConfig.from_json(json.loads(row["config"]), where=f"row {row['row_id'][:12]}.config")


def _table(rows: Sequence[dict]):
    import pyarrow as pa

    table = pa.Table.from_pylist(list(rows))
    meta = {META_KEY: json.dumps({"format": FORMAT_VERSION, "canloop": __version__}).encode()}
    return table.replace_schema_metadata(meta)


def _write_atomic(table, path: Path) -> None:
    import pyarrow.parquet as pq

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        pq.write_table(table, tmp, compression="zstd")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def read_table(path: str | Path, where: str | None = None):
    """The Parquet table of a sweep file; InputError when it is not one canloop wrote."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    where = where or str(path)
    try:
        with pq.ParquetFile(path) as file:  # not pq.read_table: its datasets module costs 0.5 s to import
            table = file.read()
    except (OSError, pa.ArrowException) as err:
        raise InputError(f"{where}: cannot read it as Parquet ({str(err).splitlines()[0][:120]})") from None
    meta = (table.schema.metadata or {}).get(META_KEY)
    if meta is None or "row_id" not in table.column_names:
        raise InputError(f"{where}: not a canloop sweep file (no {META_KEY.decode()} metadata); choose another --out")
    try:
        fmt = json.loads(meta)["format"]
    except (ValueError, KeyError, TypeError):
        fmt = None
    if fmt != FORMAT_VERSION:
        raise InputError(f"{where}: sweep file format {fmt!r}; this canloop reads format {FORMAT_VERSION}")
    return table


def _concat(tables: list):
    import pyarrow as pa

    if not tables:
        return None
    return pa.concat_tables(tables, promote_options="permissive")


class SweepFile:
    """The results file of one sweep and its journal (rules in the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.journal = self.path.with_name(self.path.name + ".parts")
        self._parts = 0

    def check(self) -> None:
        """Where the file goes can take it: a .parquet name, a folder that exists and is writable."""
        p = self.path
        if p.suffix.lower() != ".parquet":
            raise InputError(f"--out {p}: the results are a Parquet file; give a name ending in .parquet")
        if p.is_dir():
            raise InputError(f"--out {p}: is a directory; give a file name such as {p / 'sweep.parquet'}")
        parent = p.parent if str(p.parent) else Path(".")
        if not parent.is_dir():
            raise InputError(f"--out {p}: folder {parent} does not exist")
        if not os.access(parent, os.W_OK):
            raise InputError(f"--out {p}: folder {parent} is not writable")
        if p.exists():
            read_table(p, f"--out {p}")

    @contextlib.contextmanager
    def lock(self):
        """Hold ``OUT.parquet.lock`` while the sweep runs: a second sweep into the same file is refused (two
        writers would each rewrite the file from their own view of the journal)."""
        import fcntl

        lock_path = self.path.with_name(self.path.name + ".lock")
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise InputError(f"--out {self.path}: another canloop sweep is writing it (it holds {lock_path}); "
                             "wait for it to finish or choose another --out") from None
        try:
            yield
        finally:
            try:
                lock_path.unlink(missing_ok=True)
            finally:
                os.close(fd)

    def _part_paths(self) -> list[Path]:
        if not self.journal.is_dir():
            return []
        for stale in self.journal.glob(".*.tmp"):  # a part whose writer died before the rename
            stale.unlink(missing_ok=True)
        return sorted(self.journal.glob("part-*.parquet"))

    def existing(self):
        """Every row already computed (the file, then the journal's parts), or None."""
        tables = [read_table(self.path)] if self.path.exists() else []
        for part in self._part_paths():
            try:
                tables.append(read_table(part))
            except InputError:  # cannot happen for a renamed part; if it does, its rows are computed again
                part.unlink(missing_ok=True)
        return _concat(tables)

    def done_ids(self) -> set[str]:
        table = self.existing()
        return set() if table is None else set(table.column("row_id").to_pylist())

    def append(self, rows: Sequence[dict]) -> None:
        """Journal finished rows (one part, whole or absent)."""
        if not rows:
            return
        self.journal.mkdir(exist_ok=True)
        self._parts += 1
        name = f"part-{time.time_ns():020d}-{os.getpid()}-{self._parts:06d}.parquet"
        _write_atomic(_table(rows), self.journal / name)

    def finish(self, order: Sequence[str]):
        """Rewrite the file with every row once (``order``'s rows first, in that order; rows of other sweeps
        after them, as they were) and remove the journal. Returns the table of ``order``'s rows."""
        import pyarrow as pa

        table = self.existing()
        if table is None:
            return None
        ids = table.column("row_id").to_pylist()
        first: dict[str, int] = {}
        for i, row_id in enumerate(ids):
            first.setdefault(row_id, i)
        wanted = [first[r] for r in order if r in first]
        wanted_set = set(order)
        others = [i for r, i in first.items() if r not in wanted_set]
        parts = self._part_paths()
        in_order = len(first) == len(ids) and wanted + others == list(range(len(ids)))
        if parts or not in_order:
            # (the rows already in order, as one process's journal of a sweep in order has them, are not copied:
            # a take of 10 000 rows of their configurations' text costs 70 ms)
            merged = table if in_order else table.take(pa.array(wanted + others, pa.int64()))
            merged = merged.replace_schema_metadata(_table([{"row_id": ""}]).schema.metadata)
            _write_atomic(merged, self.path)
            for part in parts:
                part.unlink(missing_ok=True)
            table = merged
        if self.journal.is_dir():
            try:
                self.journal.rmdir()
            except OSError:  # another process's part appeared meanwhile: leave it for its owner
                pass
        return table.slice(0, len(wanted))


def rows_of(table, columns: Iterable[str] | None = None) -> list[dict]:
    """A table's rows as dicts (all columns, or ``columns``)."""
    if columns is not None:
        table = table.select([c for c in columns if c in table.column_names])
    return table.to_pylist()
