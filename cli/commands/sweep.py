"""canloop sweep: many experiments from a TOML file (or flags), as a Parquet table; resumable; on Dask."""

from __future__ import annotations

import contextlib
import sys

from ._common import plots_dir, positive_int, print_json, split_delay_specs

HELP = ("run a sweep of experiments (axes over the configuration, delay families x seeds) into a Parquet file; "
        "resumable, on a local or remote Dask cluster")


def add_arguments(p) -> None:
    p.add_argument("spec", nargs="?", metavar="SPEC.toml", help="the sweep file (see sweeps/smoke.toml)")
    p.add_argument("--out", required=True, metavar="FILE.parquet",
                   help="results, one row per experiment; an existing file is resumed (only missing rows run)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run on this Dask cluster; 'local': a local Dask cluster (default: processes forked from "
                        "this one on this machine's cores)")
    p.add_argument("--workers", type=positive_int, help="processes on this machine (default: all cores, or this "
                   "process when the work is under 0.7 s of CPU; 1: in this process)")
    p.add_argument("--axis", action="append", default=[], metavar="FIELD=V1,V2",
                   help="an axis over an ExperimentConfig field (over the file's), e.g. model=1,2 or rls.p0=[1.0,100.0]")
    p.add_argument("--delays", metavar="SPEC,SPEC", help="the delay specs (over the file's), e.g. rd100,normal:0.1,0.02")
    p.add_argument("--seeds", type=positive_int, help="seeds 0..N-1 (over the file's)")
    p.add_argument("--loop", metavar="FILE.toml", help="the loop every experiment starts from (over the file's "
                   "sweep.loop; default: the paper's loop)")
    p.add_argument("--summary", action="store_true", help="print the improvement and ISE per cell as a table")
    p.add_argument("--plots", metavar="DIR", help="write the improvement heatmaps and ISE-against-mean figures")
    p.add_argument("--json", action="store_true", help="print one JSON document")


def _overrides(args) -> dict:
    """The command line's tables, as a sweep file would hold them."""
    from canloop.errors import InputError

    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover - Python 3.10
        import tomli as tomllib
    out: dict = {}
    for text in args.axis:
        name, sep, values = text.partition("=")
        name = name.strip()
        if not sep or not name or not values.strip():
            raise InputError(f"--axis {text!r}: give FIELD=V1,V2 (e.g. model=1,2)")
        values = values.strip()
        if not values.startswith("["):
            items = []
            for item in values.split(","):
                item = item.strip()
                try:
                    tomllib.loads(f"v = {item}")
                    items.append(item)
                except tomllib.TOMLDecodeError:
                    items.append('"' + item.replace("\\", "\\\\").replace('"', '\\"') + '"')
            values = "[" + ", ".join(items) + "]"
        try:
            parsed = tomllib.loads(f"v = {values}")["v"]
        except tomllib.TOMLDecodeError as err:
            raise InputError(f"--axis {text!r}: not a list of values ({err})") from None
        out.setdefault("axes", {})[name] = parsed
    if args.delays is not None:
        specs = split_delay_specs(args.delays)
        out.setdefault("delays", {})["specs"] = specs
    if args.seeds is not None:
        out.setdefault("sweep", {})["seeds"] = args.seeds
    if args.loop is not None:
        import os

        out.setdefault("sweep", {})["loop"] = os.path.abspath(args.loop)  # the command line's: from the cwd
    return out


def _rows_by_engine(table) -> dict[str, int]:
    """How many of the file's rows each engine made (the ``engine`` column; rows of an older file have none)."""
    from collections import Counter

    if "engine" not in table.column_names:
        return {}
    return dict(sorted(Counter(v for v in table.column("engine").to_pylist() if v is not None).items()))


class Terminated(KeyboardInterrupt):
    """SIGTERM during a sweep: stopped as by Ctrl-C (the finished rows kept), exit 143 (128 + 15)."""


class _Stops:
    """The stop a signal asked for. The handler raises it at once (a wait in the main thread ends there), and
    keeps it here too: Python runs a handler at the main thread's next bytecode, which may be a garbage
    collector's callback (distributed registers one), a finaliser or a weakref callback, where an exception is
    printed as "ignored" and dropped. :meth:`check`, called as each row arrives, raises it again."""

    def __init__(self) -> None:
        self.requested: type[KeyboardInterrupt] | None = None

    def check(self) -> None:
        if self.requested is not None:
            raise self.requested


@contextlib.contextmanager
def _stopped_by_signals():
    """While the sweep runs, SIGINT raises KeyboardInterrupt and SIGTERM :class:`Terminated` in this (the main)
    thread, whatever this process inherited: a shell starting the sweep in the background (``canloop sweep ... &``
    in a script) leaves SIGINT ignored, and SIGTERM's default ends the process without the journal's last rows
    or the cluster's shutdown. Yields the :class:`_Stops` to check; a stop dropped where Python cannot raise is
    not printed as "ignored". The handlers and ``sys.unraisablehook`` before are restored afterwards."""
    import signal
    import threading

    stops = _Stops()
    if threading.current_thread() is not threading.main_thread():  # signal handlers belong to the main thread
        yield stops
        return

    def handler(kind: type[KeyboardInterrupt]):
        def on_signal(signum, frame):
            stops.requested = stops.requested or kind
            raise kind
        return on_signal

    hook = sys.unraisablehook

    def unraisable(info) -> None:
        if not (isinstance(info.exc_value, KeyboardInterrupt) and stops.requested is not None):
            hook(info)  # anything else is printed as before

    before = {signal.SIGINT: signal.signal(signal.SIGINT, handler(KeyboardInterrupt)),
              signal.SIGTERM: signal.signal(signal.SIGTERM, handler(Terminated))}
    sys.unraisablehook = unraisable
    try:
        yield stops
    finally:
        for signum, previous in before.items():
            signal.signal(signum, previous)
        sys.unraisablehook = hook


def run(args) -> int:
    # from the first step: a signal while the spec is read, the rows are listed or the cluster starts stops the
    # command too (a shell's background job inherits SIGINT ignored, and the handlers were the run's alone)
    with _stopped_by_signals() as stops:
        try:
            network = args.spec is not None and _is_network_sweep(args.spec)
            if not network:
                return _run(args, stops)
        except KeyboardInterrupt as stop:  # before the rows were computed: the run's own stop is handled in _run
            return _stopped(stop, " before any row was computed; nothing was written")
        try:
            return _network_sweep(args, stops)
        except KeyboardInterrupt as stop:
            return _stopped(stop, "; nothing was written (a network sweep writes its file once every cell has run)")


def _stopped(stop: KeyboardInterrupt, detail: str) -> int:
    """The line and the exit status of a sweep stopped by SIGINT (130) or SIGTERM (143)."""
    what = "terminated" if isinstance(stop, Terminated) else "interrupted"
    sys.stderr.write(f"canloop sweep: {what}{detail}\n")
    return 143 if isinstance(stop, Terminated) else 130


def _run(args, stops: _Stops) -> int:
    from canloop.errors import InputError
    from canloop.sim.engine import open_engine
    from canloop.sim.sweep import execute, load_spec, spec_from_document
    from canloop.sim.sweepfile import SweepFile

    overrides = _overrides(args)
    if args.spec is not None:
        spec = load_spec(args.spec, overrides)
    elif overrides.get("axes") or overrides.get("delays"):
        spec = spec_from_document(overrides, "command line")
    else:
        raise InputError("give a sweep file (SPEC.toml) or --axis/--delays on the command line")
    sweep_file = SweepFile(args.out)
    sweep_file.check()
    if args.scheduler is None and not sweep_file.path.exists():  # a new sweep's local cluster (where this
        # platform cannot fork): its fork server's imports (about 1.5 s of CPU) run beside the listing of the rows
        from canloop.sim.engine import start_fork_server_for

        start_fork_server_for(spec.size(), spec.base.n_samples, args.workers)
    if args.plots is not None:
        from pathlib import Path

        existing = Path(args.plots)
        if existing.exists() and not existing.is_dir():
            raise InputError(f"--plots {args.plots}: is a file, not a directory")
    experiments = spec.experiments()
    with sweep_file.lock():
        done_ids = sweep_file.done_ids()
        missing_configs = [e.config for e in experiments if e.row_id not in done_ids]
        missing = len(missing_configs)
        # a bad scheduler fails here: nothing written
        engine = open_engine(args.scheduler, args.workers, missing, missing_configs)
        progress = _progress(missing)
        try:
            with engine:
                def on_rows(n: int) -> None:
                    stops.check()
                    if progress:
                        progress.update(n)

                table, done = execute(spec, sweep_file, engine, on_rows, experiments)
        except KeyboardInterrupt as stop:
            if progress:
                progress.close()
            if sweep_file.path.exists() and not sweep_file.journal.exists():  # stopped as the file was finished
                return _stopped(stop, f" after the sweep: every row is in {sweep_file.path}")
            return _stopped(stop, f"; the finished rows are kept in {sweep_file.journal}; run the same command "
                                  "again to compute only the rest")
        if progress:
            progress.close()
    try:
        return _report(args, spec, sweep_file, table, done)
    except KeyboardInterrupt as stop:
        return _stopped(stop, f" after the sweep: every row is in {sweep_file.path}")


def _report(args, spec, sweep_file, table, done) -> int:
    """What a finished sweep prints (and its --summary, --plots, --json)."""
    doc = {
        "spec": spec.source, "out": str(sweep_file.path), "rows": done.rows, "computed": done.computed,
        "reused": done.reused, "wall_s": done.wall_s, "engine": done.engine,
        "experiments_per_s": done.computed / done.wall_s if done.wall_s > 0 and done.computed else None,
        "skipped_unreachable_cells": list(spec.skipped),
        "rows_by_engine": _rows_by_engine(table),
    }
    summary = None
    if args.summary or args.plots or args.json:
        from canloop.analysis.sweep_summary import summarise

        summary = summarise(table, spec.axis_columns)
    if args.plots is not None:
        from canloop.analysis.sweep_plots import plot_sweep

        doc["plots"] = [str(p) for p in plot_sweep(summary, plots_dir(args.plots))]
    if args.json:
        doc["summary"] = summary
        print_json(doc)
        return 0
    rate = f", {doc['experiments_per_s']:.0f} experiments/s" if doc["experiments_per_s"] else ""
    engines = ", ".join(f"{n} by the {name} engine" for name, n in doc["rows_by_engine"].items())
    print(f"sweep {spec.source}: {done.rows} rows ({done.computed} computed, {done.reused} already in the file; "
          f"{engines}) in {done.wall_s:.1f} s on {done.engine}{rate} -> {sweep_file.path}")
    if spec.skipped:
        print(f"{len(spec.skipped)} grid cells left out as unreachable by their family (e.g. {spec.skipped[0]})")
    if args.summary:
        from canloop.analysis.sweep_summary import render_summary

        print(render_summary(summary))
    for p in doc.get("plots", []):
        print(f"wrote {p}")
    return 0


def _is_network_sweep(spec: str) -> bool:
    """A sweep file with a [network] table (canloop.network.sweep); anything unreadable is the ordinary path's."""
    from canloop.network.sweep import is_network_sweep

    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover - Python 3.10
        import tomli as tomllib
    try:
        with open(spec, "rb") as f:
            return is_network_sweep(tomllib.load(f))
    except (OSError, ValueError):
        return False


def _network_sweep(args, stops: _Stops) -> int:
    """canloop sweep on a network sweep file: one network per cell, one row per cell, seed and loop."""
    from pathlib import Path

    from canloop.errors import InputError
    from canloop.network.sweep import load_network_sweep, run_sweep, summarise, write_rows

    for flag, given in (("--axis", args.axis), ("--delays", args.delays), ("--seeds", args.seeds),
                        ("--loop", args.loop), ("--scheduler", args.scheduler), ("--plots", args.plots)):
        if given:
            raise InputError(f"{flag}: not for a network sweep ({args.spec} has a [network] table); "
                             "set its axes and seeds in the file")
    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover - Python 3.10
        import tomli as tomllib
    with open(args.spec, "rb") as f:
        sweep = load_network_sweep(args.spec, tomllib.load(f))
    out = Path(args.out)
    if out.suffix != ".parquet":
        raise InputError(f"--out {args.out}: a network sweep writes a .parquet file")
    if not out.parent.is_dir():
        raise InputError(f"--out {args.out}: the folder {out.parent} does not exist")
    cells = len(list(sweep.cells()))
    progress = _progress(cells)
    def on_cell(n: int) -> None:
        stops.check()
        if progress:
            progress.update(n)

    rows = run_sweep(sweep, on_cell, args.workers)
    if progress:
        progress.close()
    write_rows(rows, out)
    axes = [name for name, _ in sweep.axes]
    summary = summarise(rows, axes)
    if args.json:
        print_json({"spec": sweep.source, "out": str(out), "cells": cells, "rows": len(rows), "summary": summary})
        return 0
    print(f"network sweep {sweep.source}: {cells} networks, {len(rows)} rows -> {out}")
    if args.summary:
        head = "  ".join(f"{a:>18}" for a in axes)
        print(f"{head}  {'loop':>12}  seeds  diverged   ISE mean  delay mean  delay max      bound")
        for r in summary:
            cells_text = "  ".join(f"{str(r[a]):>18}" for a in axes)
            ise = "-" if r["ise_mean"] is None else f"{r['ise_mean']:.4f}"
            bound = "none" if r["delay_bound_s"] is None else f"{r['delay_bound_s'] * 1e3:.1f} ms"
            print(f"{cells_text}  {r['loop']:>12}  {r['seeds']:>5}  {r['diverged']:>8}  {ise:>9}  "
                  f"{r['delay_mean_s'] * 1e3:>7.1f} ms {r['delay_max_s'] * 1e3:>7.1f} ms {bound:>10}")
    return 0


def _progress(total: int):
    """A progress bar on a terminal (experiments, rate, time left) once the sweep has run 2 s; none otherwise."""
    if total == 0 or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="exp", delay=2.0, file=sys.stderr, smoothing=0.1, dynamic_ncols=True)
