"""Sweeps: many experiments described by a small TOML file, each one row of a tidy table.

A sweep file::

    [sweep]
    seeds = 30                      # seeds 0..29 (or a list of seeds)
    ref = true                      # one `ref` row per combination of the axes (the improvement's ISE_ref)
    loop = "loops/dc_motor.toml"    # the loop every experiment starts from (default: the paper's; --loop)

    [base]                          # fields every experiment shares (ExperimentConfig's JSON, as to_json writes)
    duration_s = 40.0

    [axes]                          # one list of values per ExperimentConfig field; dotted for nested settings
    model = [1, 2]
    reference = ["square", "step:2"]    # shorthand strings where a field has one (AXIS_SHORTHANDS)
    "rls.p0" = [10.0, 100.0]
    "rls.theta0" = ["none", [1.0, -0.25, 0.1, 0.1, 0.1]]   # "none": None (TOML has no null)
    loop = ["loops/paper.toml", "loops/third_order_lag.toml"]  # loop files: each sets the loop's fields

    [delays]                        # the delay axis: named sequences and families by statistics
    specs = ["rd100", "invgam", "const:0.1", "file:trace.csv"]
    [[delays.grid]]
    family = "normal"               # uniform, normal, gamma, invgamma (canloop.config.distributions)
    mean_s = {start = 0.0, stop = 0.3, num = 10}     # or a list; every mean in [0, h)
    std_s = [0.0, 0.02, 0.04]
    unreachable = "skip"            # or "error" (default): a (mean, std) the family cannot have

The experiments are the product axes x delays x seeds, in that order (the file's order of the axes). A row is
identified by :meth:`ExperimentConfig.digest` of its whole configuration salted with canloop's version (and, for
a trace file, its content), so a row is computed once whatever the sweep that asks for it. Loop files
(:mod:`canloop.config.loop`) are found relative to the sweep file's folder, then to the working directory; a
``loop`` axis's label column holds each loop's name. Every mistake in the
file is one :class:`InputError` naming the file and the key.

The rows (:func:`run_experiment`) are computed by one function wherever they run: in this process, on a local
Dask cluster or on a remote one (:mod:`canloop.sim.engine`); the same configuration gives the same numbers to
the bit (every draw is seeded by the configuration).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import time
import typing
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from canloop import __version__, settings_json
from canloop.errors import InputError
from canloop.config.delays import parse_delay
from canloop.config.distributions import FAMILIES, Unreachable, family_spec
from canloop.config.experiment import (SHORTHAND, ExperimentConfig, Reference, as_written_flat, canonical_path,
                                      grouped)

ROW_SALT = f"canloop {__version__}"
SWEEP_KEYS = {"seeds", "ref", "loop"}
#: the axis whose values are loop files (each sets every field of the loop: canloop.config.loop.Loop)
LOOP_AXIS = "loop"
GRID_KEYS = {"family", "mean_s", "std_s", "unreachable"}
TOP_KEYS = {"sweep", "base", "axes", "delays"}
# fields a sweep sets in its own tables, not in [axes]
NOT_AXES = {"delay": "the [delays] table", "seed": "sweep.seeds"}


def _reference_shorthand(value):
    return settings_json.dump(Reference.parse(value))


# field path -> reading of a string value (a registry, as python-can's MESSAGE_WRITERS: a field brings its parser)
AXIS_SHORTHANDS: dict[str, Callable[[str], object]] = {"reference": _reference_shorthand}


@dataclass(frozen=True)
class Experiment:
    """One row to compute: its identity, its configuration and the label columns that describe it."""

    row_id: str
    config: ExperimentConfig
    labels: dict
    config_json: str  # settings_json.canonical(config.to_json()): the row's ``config`` column, hashed for row_id


@dataclass(frozen=True)
class Axis:
    path: str  # "model", "rls.p0"
    values: tuple  # typed values, ready for set_field


@dataclass(frozen=True)
class SweepSpec:
    source: str
    base: ExperimentConfig
    axes: tuple[Axis, ...]
    delays: tuple[str, ...]
    seeds: tuple[int, ...]
    ref: bool = True
    skipped: tuple[str, ...] = ()  # grid cells left out as unreachable (said to the user)

    @property
    def axis_columns(self) -> tuple[str, ...]:
        return tuple(a.path for a in self.axes)

    def size(self) -> int:
        """The number of rows :meth:`experiments` lists at most (a configuration asked twice is one row), without
        listing them."""
        combos = math.prod(len(a.values) for a in self.axes)
        return combos * ((1 if self.ref else 0) + len(self.delays) * len(self.seeds))

    def experiments(self) -> list[Experiment]:
        """Every row, in the sweep's order (axes, then delays, then seeds); a configuration asked twice once."""
        out: list[Experiment] = []
        seen: set[str] = set()
        sequences = {spec: parse_delay(spec, h=None) for spec in self.delays + ("ref",)}
        trace_salt = {spec: _trace_salt(seq) for spec, seq in sequences.items()}
        for combo in itertools.product(*(a.values for a in self.axes)):
            cfg = self.base
            for axis, value in zip(self.axes, combo):
                cfg = set_field(cfg, axis.path, value)
            labels = {axis.path: _label(value) for axis, value in zip(self.axes, combo)}
            delays = (("ref", (0,)),) if self.ref else ()
            for spec, seeds in delays + tuple((d, self.seeds) for d in self.delays):
                seq = sequences[spec]
                mean_s, std_s = seq.nominal_statistics(cfg.h)
                spec_cfg = replace(cfg, delay=spec)  # each seed's row is this one reseeded (its groups shared)
                template = _seed_template(spec_cfg.reseeded(_SEED_MARK))
                spec_labels = {"model": spec_cfg.model, "reference": spec_cfg.loop.reference.spec, **labels,
                               "delay": spec, "delay_family": seq.name, "delay_mean_s": mean_s,
                               "delay_std_s": std_s}
                salt = ROW_SALT + trace_salt[spec]
                for seed in seeds:
                    row_cfg = spec_cfg.reseeded(seed)
                    # = settings_json.canonical(row_cfg.to_json()): the text differs from the template in the seed
                    config_json = (settings_json.canonical(row_cfg.to_json()) if template is None
                                   else template.replace(_SEED_TEXT, f'"seed":{seed}'))
                    # = row_cfg.digest(salt), from the text the row keeps anyway
                    row_id = settings_json.digest_of_canonical(config_json, salt)
                    if row_id in seen:
                        continue
                    seen.add(row_id)
                    out.append(Experiment(row_id, row_cfg, {**spec_labels, "seed": seed}, config_json))
        return out


#: a seed no sweep asks for, written into a row's canonical JSON once per axis combination and delay; each row's
#: text is that with its own seed (json writes an int as str(int)), 40 times cheaper than dumping every row
_SEED_MARK = 7_340_288_591_403_375_629
_SEED_TEXT = f'"seed":{_SEED_MARK}'


def _seed_template(cfg: ExperimentConfig) -> str | None:
    """The canonical JSON of ``cfg`` (seed :data:`_SEED_MARK`), or None when the mark's text is not there exactly
    once (then every row is dumped)."""
    text = settings_json.canonical(cfg.to_json())
    return text if text.count(_SEED_TEXT) == 1 and text.count(str(_SEED_MARK)) == 1 else None


def _trace_salt(seq) -> str:
    """A trace file's content is part of a row's identity (the configuration holds only its path)."""
    if seq.kind != "file":
        return ""
    return "\ntrace " + hashlib.sha256(repr(seq.trace).encode()).hexdigest()


def _label(value):
    """A label column's value: a scalar as it is, anything else (a tuple, settings) as canonical JSON."""
    from canloop.config.loop import Loop

    if isinstance(value, Reference):
        return value.spec
    if isinstance(value, Loop):
        return value.name
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return settings_json.canonical(value)


# -- setting one field of a configuration --------------------------------------------------------------------

def _field_type(cls, name: str):
    hints = typing.get_type_hints(cls)
    return hints[name]


def _dataclass_of(tp):
    """The dataclass in a type (X, or X | None), or None."""
    if dataclasses.is_dataclass(tp):
        return tp
    for option in typing.get_args(tp):
        if dataclasses.is_dataclass(option):
            return option
    return None


def check_path(path: str, where: str) -> None:
    """An ExperimentConfig field path (``rls.p0``, ``loop.rls.p0``; a shorthand name first), or an InputError
    naming ``where``."""
    cls = ExperimentConfig
    given = path.split(".")
    parts = canonical_path(path).split(".")
    for i, name in enumerate(parts):
        fields = [f.name for f in dataclasses.fields(cls) if f.init]
        if name not in fields:
            if i == 0:
                fields = fields + sorted(SHORTHAND)
            owner = "ExperimentConfig" if i == 0 else ".".join(given[: i - (len(parts) - len(given))])
            raise InputError(f"{where}: {name!r} is not a field of {owner} (fields: {', '.join(fields)})")
        tp = _field_type(cls, name)
        if i < len(parts) - 1:
            inner = _dataclass_of(tp)
            if inner is None:
                raise InputError(f"{where}: {'.'.join(parts[: i + 1])} has no fields (it is a value)")
            cls = inner


def set_field(cfg, path: str, value):
    """cfg with the field at ``path`` (dotted) replaced by value; nested settings are replaced, not mutated. The
    ``loop`` axis's value (a :class:`canloop.config.loop.Loop`) replaces every field of the loop."""
    if path == LOOP_AXIS:
        return replace(cfg, loop=value)
    return _set(cfg, canonical_path(path), value)


def _set(cfg, path: str, value):
    name, _, rest = path.partition(".")
    if not rest:
        return replace(cfg, **{name: value})
    inner = getattr(cfg, name)
    if inner is None:  # an optional settings object that is off: the field's dataclass at its defaults
        inner = _dataclass_of(_field_type(type(cfg), name))()
    return replace(cfg, **{name: _set(inner, rest, value)})


def _get_field(cfg, path: str):
    for name in canonical_path(path).split("."):
        cfg = getattr(cfg, name)
    return cfg


def _set_json(doc: dict, path: str, value) -> dict:
    doc = json.loads(json.dumps(doc))
    node = doc
    parts = path.split(".")
    for name in parts[:-1]:
        if not isinstance(node.get(name), dict):
            node[name] = {}
        node = node[name]
    node[parts[-1]] = value
    return doc


def _allows_none(path: str) -> bool:
    cls, tp = ExperimentConfig, None
    for name in canonical_path(path).split("."):
        tp = _field_type(cls, name)
        cls = _dataclass_of(tp)
    return type(None) in typing.get_args(tp)


def _typed_value(base_doc: dict, path: str, raw, where: str):
    """The typed value of an axis entry, read through the one serialisation (so it is checked like a file's).
    TOML has no null: the string "none" is None for a field that may be None (``u_limit``, ``rls.theta0``)."""
    shorthand = AXIS_SHORTHANDS.get(path)
    if raw == "none" and _allows_none(path):
        raw = None
    elif shorthand is not None and isinstance(raw, str):
        raw = shorthand(raw)
    try:
        cfg = ExperimentConfig.from_json(_set_json(base_doc, canonical_path(path), raw), where="config")
    except InputError as err:
        text = str(err)
        for prefix in (f"config.{canonical_path(path)}: ", "config: "):
            if text.startswith(prefix):
                text = text[len(prefix):]
        raise InputError(f"{where} = {raw!r}: {text}") from None
    return _get_field(cfg, path)


# -- reading a sweep file ------------------------------------------------------------------------------------

def load_spec(path: str | Path, overrides: dict | None = None) -> SweepSpec:
    """The sweep a TOML file describes (``overrides``: tables from the command line, merged over the file's)."""
    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover - Python 3.10
        import tomli as tomllib

    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise InputError(f"{path}: cannot read the sweep file: {err.strerror}") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: is not a text (TOML) file") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{path}: not valid TOML: {err}") from None
    for table, values in (overrides or {}).items():
        doc.setdefault(table, {}).update(values)
    return spec_from_document(doc, str(path))


def _flatten_axes(table: dict, prefix: str = "") -> list[tuple[str, object]]:
    out = []
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            out += _flatten_axes(value, path + ".")
        else:
            out.append((path, value))
    return out


def _values(raw, where: str) -> list[float]:
    """A list of numbers, or {start, stop, num} (numpy.linspace, both ends included)."""
    if isinstance(raw, dict):
        unknown = sorted(set(raw) - {"start", "stop", "num"})
        if unknown or not {"start", "stop", "num"} <= set(raw):
            raise InputError(f"{where}: a range is {{start = A, stop = B, num = N}} (got keys {', '.join(sorted(raw))})")
        num = raw["num"]
        if isinstance(num, bool) or not isinstance(num, int) or num < 1:
            raise InputError(f"{where}.num = {num!r}: must be an integer >= 1")
        try:
            # 12 significant digits: 0.15, not linspace's 0.15000000000000002 (the spec string shows the float)
            return [float(f"{v:.12g}") for v in np.linspace(float(raw["start"]), float(raw["stop"]), num)]
        except (TypeError, ValueError):
            raise InputError(f"{where}: start and stop must be numbers") from None
    if not isinstance(raw, list):
        raise InputError(f"{where}: {raw!r} is neither a list of numbers nor {{start, stop, num}}")
    if not raw:
        raise InputError(f"{where}: empty axis (give at least one value)")
    out = []
    for i, v in enumerate(raw):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(f"{where}[{i}] = {v!r}: not a number")
        out.append(float(v))
    return out


def _unknown(table: dict, allowed: set[str], where: str) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise InputError(f"{where}.{extra[0]}: unknown key (keys: {', '.join(sorted(allowed))})")


def spec_from_document(doc: dict, source: str = "sweep") -> SweepSpec:
    """The sweep of a parsed TOML document; ``source`` (the file name) prefixes every error."""
    extra = sorted(set(doc) - TOP_KEYS)
    if extra:
        raise InputError(f"{source}: {extra[0]}: unknown table (tables: {', '.join(sorted(TOP_KEYS))})")
    for table in TOP_KEYS:
        if table in doc and not isinstance(doc[table], dict):
            raise InputError(f"{source}: {table}: must be a table ([{table}])")
    sweep = doc.get("sweep", {})
    _unknown(sweep, SWEEP_KEYS, f"{source}: sweep")
    seeds = _seeds(sweep.get("seeds", 1), f"{source}: sweep.seeds")
    ref = sweep.get("ref", True)
    if not isinstance(ref, bool):
        raise InputError(f"{source}: sweep.ref = {ref!r}: true or false")

    base_table = doc.get("base", {})
    for key in NOT_AXES:
        if key in base_table:
            raise InputError(f"{source}: base.{key}: set in {NOT_AXES[key]}, not in [base]")
    for path, raw in _flatten_axes(base_table):
        if path in AXIS_SHORTHANDS and isinstance(raw, str):
            base_table = _set_json(base_table, path, AXIS_SHORTHANDS[path](raw))
    loop = sweep.get("loop")
    if loop is not None and not isinstance(loop, str):
        raise InputError(f"{source}: sweep.loop = {loop!r}: the path of a loop file")
    default_doc = (ExperimentConfig() if loop is None else
                   _read_loop(loop, source, f"{source}: sweep.loop").experiment()).to_json()
    merged = _deep_merge(default_doc, grouped(base_table))
    try:
        base = ExperimentConfig.from_json(merged, where=f"{source}: base")
    except InputError as err:  # the key as the [base] table wrote it
        raise InputError(as_written_flat(str(err), f"{source}: base")) from None
    base_doc = base.to_json()

    axes = []
    for path, raw in _flatten_axes(doc.get("axes", {})):
        where = f"{source}: axes.{path}"
        if path in NOT_AXES:
            raise InputError(f"{where}: set in {NOT_AXES[path]}, not in [axes]")
        if path == LOOP_AXIS:
            if not isinstance(raw, list) or not raw or not all(isinstance(v, str) for v in raw):
                raise InputError(f"{where} = {raw!r}: a list of loop files, e.g. loop = [\"loops/paper.toml\"]")
            loops = tuple(_read_loop(v, source, f"{where}[{i}]") for i, v in enumerate(raw))
            names = [lp.name for lp in loops]
            for i, name in enumerate(names):
                if name in names[:i]:
                    raise InputError(f"{where}[{i}]: a loop named {name!r} is already on the axis (give it another "
                                     "name in its file)")
            axes.append(Axis(path, loops))
            continue
        check_path(path, where)
        if not isinstance(raw, list):
            raise InputError(f"{where} = {raw!r}: an axis is a list of values, e.g. {path} = [1, 2]")
        if not raw:
            raise InputError(f"{where}: empty axis (give at least one value)")
        values = tuple(_typed_value(base_doc, path, v, f"{where}[{i}]") for i, v in enumerate(raw))
        for i, v in enumerate(values):
            if v in values[:i]:
                raise InputError(f"{where}[{i}]: {raw[i]!r} is already on the axis")
        axes.append(Axis(path, values))

    delays, skipped = _delays(doc.get("delays", {}), source, base, axes)
    spec = SweepSpec(source, base, tuple(axes), tuple(delays), seeds, ref, tuple(skipped))
    _check_combinations(spec)
    return spec


def _read_loop(path: str, source: str, where: str):
    """A loop file named in a sweep file: relative to the sweep file's folder, else to the working directory."""
    from canloop.config.loop import read_loop

    candidate = Path(source).parent / path
    try:
        return read_loop(candidate if candidate.is_file() else Path(path))
    except InputError as err:
        raise InputError(f"{where}: {err}") from None


def _deep_merge(doc: dict, over: dict) -> dict:
    out = dict(doc)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _seeds(raw, where: str) -> tuple[int, ...]:
    if isinstance(raw, bool):
        raise InputError(f"{where} = {raw!r}: a number of seeds (N: seeds 0..N-1) or a list of seeds")
    if isinstance(raw, int):
        if raw < 1:
            raise InputError(f"{where} = {raw}: at least 1 seed")
        return tuple(range(raw))
    if isinstance(raw, list):
        if not raw:
            raise InputError(f"{where}: empty axis (give at least one seed)")
        for i, s in enumerate(raw):
            if isinstance(s, bool) or not isinstance(s, int) or s < 0:
                raise InputError(f"{where}[{i}] = {s!r}: a seed is an integer >= 0")
        if len(set(raw)) != len(raw):
            raise InputError(f"{where}: a seed appears twice")
        return tuple(raw)
    raise InputError(f"{where} = {raw!r}: a number of seeds (N: seeds 0..N-1) or a list of seeds")


def _sampling_periods(base: ExperimentConfig, axes: list[Axis]) -> list[float]:
    for axis in axes:
        if axis.path == "h":
            return [float(v) for v in axis.values]
        if axis.path == LOOP_AXIS:
            return sorted({float(loop.h) for loop in axis.values})
    return [base.h]


def _delays(table: dict, source: str, base: ExperimentConfig, axes: list[Axis]) -> tuple[list[str], list[str]]:
    where = f"{source}: delays"
    _unknown(table, {"specs", "grid"}, where)
    periods = _sampling_periods(base, axes)
    out: list[str] = []
    skipped: list[str] = []
    specs = table.get("specs", [])
    if not isinstance(specs, list):
        raise InputError(f"{where}.specs = {specs!r}: a list of delay specs, e.g. [\"rd100\", \"invgam\"]")
    if "specs" in table and not specs:
        raise InputError(f"{where}.specs: empty axis (give at least one delay spec)")
    for i, spec in enumerate(specs):
        if not isinstance(spec, str):
            raise InputError(f"{where}.specs[{i}] = {spec!r}: a delay spec is a string")
        try:
            seq = parse_delay(spec, h=None)
            for h in periods:
                seq.check(h)
        except InputError as err:
            raise InputError(f"{where}.specs[{i}]: {err}") from None
        out.append(seq.spec)
    grids = table.get("grid", [])
    if isinstance(grids, dict):
        grids = [grids]
    if not isinstance(grids, list):
        raise InputError(f"{where}.grid: a table [[delays.grid]] of family, mean_s, std_s")
    for g, grid in enumerate(grids):
        gw = f"{where}.grid[{g}]"
        if not isinstance(grid, dict):
            raise InputError(f"{gw}: a table of family, mean_s, std_s")
        _unknown(grid, GRID_KEYS, gw)
        family = grid.get("family")
        if family not in FAMILIES:
            raise InputError(f"{gw}.family = {family!r}: one of {', '.join(FAMILIES)}")
        for key in ("mean_s", "std_s"):
            if key not in grid:
                raise InputError(f"{gw}: needs {key} (a list of seconds or {{start, stop, num}})")
        means = _values(grid["mean_s"], f"{gw}.mean_s")
        stds = _values(grid["std_s"], f"{gw}.std_s")
        policy = grid.get("unreachable", "error")
        if policy not in ("error", "skip"):
            raise InputError(f"{gw}.unreachable = {policy!r}: \"error\" or \"skip\"")
        for h in periods:
            for i, m in enumerate(means):
                if not 0.0 <= m < h:
                    raise InputError(f"{gw}.mean_s[{i}] = {m!r}: a mean must be in [0, h) = [0, {h:g}) s")
            for j, s in enumerate(stds):
                if s < 0.0:
                    raise InputError(f"{gw}.std_s[{j}] = {s!r}: a std must be >= 0 s")
        for i, m in enumerate(means):
            for j, s in enumerate(stds):
                spec = family_spec(family, m, s)
                try:
                    for h in periods:
                        parse_delay(spec, h=h)
                except Unreachable as err:
                    if policy == "skip":
                        skipped.append(spec)
                        continue
                    text = str(err).removeprefix(f"delay {spec!r}: ")
                    raise InputError(f"{gw}: mean_s[{i}] = {m:g}, std_s[{j}] = {s:g}: {text}; "
                                     "drop the cell or set unreachable = \"skip\"") from None
                if spec not in out:
                    out.append(spec)
    if not out:
        raise InputError(f"{where}: no delay to run (give delays.specs or a [[delays.grid]]"
                         + (f"; all {len(skipped)} grid cells are unreachable)" if skipped else ")"))
    return out, skipped


def _check_combinations(spec: SweepSpec) -> None:
    """Every combination of axis values must make a valid configuration (checked before anything runs)."""
    for combo in itertools.product(*(a.values for a in spec.axes)):
        cfg = spec.base
        try:
            for axis, value in zip(spec.axes, combo):
                cfg = set_field(cfg, axis.path, value)
        except (InputError, ValueError) as err:
            names = ", ".join(f"{a.path} = {_label(v)!r}" for a, v in zip(spec.axes, combo))
            raise InputError(f"{spec.source}: axes: the combination {names} is not a valid experiment: {err}") from None


# -- one row ---------------------------------------------------------------------------------------------------

RESULT_COLUMNS = (
    "ise", "ise_sampled", "tau_mean_s", "tau_std_s", "tau_injected_mean_s", "tau_injected_std_s", "overruns",
    "y_absmax", "u_absmax", "u_absmax_before_window", "diverged", "pe_rms", "theta", "events", "wall_s", "cpu_s",
    "engine",
)
MEASURED_COLUMNS = ("wall_s", "cpu_s")  # measurements of the run, not results: the only columns a rerun changes
DIVERGENCE_FACTOR = 5.0  # |y| beyond this many times the reference's amplitude: the loop diverged (the fault
# campaign's bound on a surviving loop)


def run_experiment(cfg: ExperimentConfig) -> dict:
    """One experiment's results on the event engine (:func:`canloop.sim.loop.simulate`): the values of
    :data:`RESULT_COLUMNS` (``wall_s``: its wall time, ``cpu_s``: the CPU time of the thread that ran it, which a
    loaded machine inflates much less than the wall time) and ``engine`` = "event"."""
    from canloop.sim.loop import simulate

    t0, c0 = time.perf_counter(), time.thread_time()
    tr = simulate(cfg)
    result = result_of(cfg, tr.t, tr.y_true, tr.u, tr.tau_actual, tr.tau_injected, tr.prediction_error,
                       tr.theta[-1], tr.events, tr.ise, tr.ise_sampled)
    result["wall_s"] = time.perf_counter() - t0
    result["cpu_s"] = time.thread_time() - c0
    result["engine"] = "event"
    return result


def result_of(cfg: ExperimentConfig, t, y_true, u_k, tau_actual, tau_injected, prediction_error, theta_last,
              events: dict, ise: float, ise_sampled: float) -> dict:
    """The values of :data:`RESULT_COLUMNS` but the measured ones, from one run's sequences (sample by sample, as
    :class:`canloop.sim.loop.Trace` holds them): :func:`results_of` with one row."""
    row = lambda a: np.asarray(a, float)[None, :]  # noqa: E731
    return results_of([cfg], t, row(y_true), row(u_k), row(tau_actual), row(tau_injected), row(prediction_error),
                      [theta_last], [events], [ise], [ise_sampled])[0]


def results_of(cfgs: list[ExperimentConfig], t, y_true, u_k, tau_actual, tau_injected, prediction_error, theta_last,
               events: list[dict], ise, ise_sampled) -> list[dict]:
    """:func:`result_of` for N runs of the same sampling instants ``t`` (n,), the sequences (N, n) (``theta_last``:
    N estimates, of any sizes, or an (N, p) array), ``ise`` and ``ise_sampled`` N numbers: one function for both
    engines' rows, every column computed for all rows at once.

    Each statistic is numpy's reduction along a row of a C-contiguous stack, which numpy sums with the pairwise
    summation of the row alone (the same bits as on that row alone: tests/test_sweep.py holds the two equal); a
    row with a gap (a superseded write's NaN delay, a missing sample, a NaN prediction error) takes its own
    reduction over what it has. Rows passing the same ``events`` dict (the batch engine's rows of equal counts)
    share its JSON text."""
    N = len(cfgs)
    y_true, u_k, tau_actual, tau_injected, prediction_error = (
        np.ascontiguousarray(a, dtype=float) for a in (y_true, u_k, tau_actual, tau_injected, prediction_error))
    tau_injected_mean = tau_injected.mean(axis=1)
    tau_injected_std = tau_injected.std(axis=1)
    tau_whole = np.isfinite(tau_actual).all(axis=1)
    tau_mean = np.full(N, math.nan)
    tau_std = np.full(N, math.nan)
    if tau_whole.any():
        tau_mean[tau_whole] = tau_actual[tau_whole].mean(axis=1)
        tau_std[tau_whole] = tau_actual[tau_whole].std(axis=1)
    for i in np.flatnonzero(~tau_whole):
        tau = tau_actual[i][np.isfinite(tau_actual[i])]
        tau_mean[i] = float(np.mean(tau)) if tau.size else math.nan
        tau_std[i] = float(np.std(tau)) if tau.size else math.nan
    y_finite = np.isfinite(y_true).any(axis=1)
    with np.errstate(invalid="ignore"):
        y_absmax = np.where(y_finite, np.nanmax(np.where(np.isnan(y_true), -np.inf, np.abs(y_true)), axis=1), math.inf)
    # |u|'s maxima (a maximum is the same whatever the order it is taken in); a row with a gap over what it has
    u_whole = np.isfinite(u_k).all(axis=1)
    u_abs = np.abs(u_k)
    u_absmax = u_abs.max(axis=1) if u_k.shape[1] else np.zeros(N)
    u_before_max = np.zeros(N)
    pe_rms = np.full(N, math.nan)
    loops = [cfg.loop for cfg in cfgs]
    amplitude = np.array([abs(loop.reference.amplitude) or 1.0 for loop in loops])
    by_window: dict[tuple, list[int]] = {}
    for i, loop in enumerate(loops):
        by_window.setdefault(loop.ise_window_s, []).append(i)
    for (lo, hi), rows in by_window.items():
        inside, before = (t >= lo) & (t <= hi), t < lo
        rows = np.asarray(rows)
        if inside.any():
            pe = np.ascontiguousarray(prediction_error[rows][:, inside])
            pe_whole = np.isfinite(pe).all(axis=1)
            if pe_whole.any():
                pe_rms[rows[pe_whole]] = np.sqrt(np.mean(pe[pe_whole] ** 2, axis=1))
            for j in np.flatnonzero(~pe_whole):
                row = pe[j][np.isfinite(pe[j])]
                pe_rms[rows[j]] = float(np.sqrt(np.mean(row**2))) if row.size else math.nan
        if before.any():
            u_before_max[rows] = u_abs[rows][:, before].max(axis=1)
        for i in rows[~u_whole[rows]]:
            u_row = u_k[i]
            u = u_row[np.isfinite(u_row)]
            u_before = u_row[before & np.isfinite(u_row)]
            u_absmax[i] = float(np.max(np.abs(u))) if u.size else 0.0
            u_before_max[i] = float(np.max(np.abs(u_before))) if u_before.size else 0.0
    ise = np.asarray(ise, float)
    diverged = ~np.isfinite(ise) | ~(y_absmax <= DIVERGENCE_FACTOR * amplitude)
    if isinstance(theta_last, np.ndarray) and theta_last.ndim == 2:
        thetas = theta_last.astype(float, copy=False).tolist()
    else:
        thetas = [np.asarray(theta, float).tolist() for theta in theta_last]
    texts: dict[int, str] = {}  # id of an events dict -> its JSON (the list keeps every dict alive)
    for counts in events:
        if id(counts) not in texts:
            texts[id(counts)] = json.dumps(dict(sorted(counts.items())), separators=(",", ":"))
    columns = (ise.tolist(), np.asarray(ise_sampled, float).tolist(), tau_mean.tolist(), tau_std.tolist(),
               tau_injected_mean.tolist(), tau_injected_std.tolist(),
               [int(counts.get("actuator.overrun", 0)) for counts in events], y_absmax.tolist(), u_absmax.tolist(),
               u_before_max.tolist(), diverged.tolist(), pe_rms.tolist(), thetas,
               [texts[id(counts)] for counts in events])
    return [dict(zip(_RESULT_KEYS, values)) for values in zip(*columns)]


#: what :func:`results_of` gives of :data:`RESULT_COLUMNS`, in its order
_RESULT_KEYS = ("ise", "ise_sampled", "tau_mean_s", "tau_std_s", "tau_injected_mean_s", "tau_injected_std_s",
                "overruns", "y_absmax", "u_absmax", "u_absmax_before_window", "diverged", "pe_rms", "theta", "events")


def run_batch(configs: list[ExperimentConfig]) -> list[dict]:
    """The rows of a block of experiments, in order (one Dask task): the batch engine's where it covers the
    configuration, the event engine's for the rest (:func:`canloop.sim.batch.run_block`)."""
    from canloop.sim.batch import run_block

    return run_block(configs)


# -- running a sweep into its file ---------------------------------------------------------------------------

FLUSH_S = 1.0  # journal the finished rows at least this often (what an interrupted sweep keeps)
FLUSH_ROWS = 2000


@dataclass
class SweepRun:
    """What :func:`execute` did: rows in the sweep, reused from the file, computed now, and the time taken."""

    rows: int
    reused: int
    computed: int
    wall_s: float
    engine: str
    skipped_cells: int = 0


def execute(spec: SweepSpec, sweep_file, engine, progress: Callable[[int], None] | None = None,
            experiments: list[Experiment] | None = None):
    """Compute the rows of ``spec`` missing from ``sweep_file`` on ``engine`` (journalled as they finish), then
    write the file. Returns (the table of the spec's rows, :class:`SweepRun`)."""
    from canloop.sim.sweepfile import record

    t0 = time.perf_counter()
    experiments = spec.experiments() if experiments is None else experiments
    done = sweep_file.done_ids()
    missing = [e for e in experiments if e.row_id not in done]
    buffer: list[dict] = []
    last_flush = time.monotonic()
    try:
        for i, result in engine.run([e.config for e in missing]):
            e = missing[i]
            buffer.append(record(e.row_id, e.labels, e.config_json, result))
            if progress is not None:
                progress(1)
            if len(buffer) >= FLUSH_ROWS or time.monotonic() - last_flush >= FLUSH_S:
                sweep_file.append(buffer)
                buffer, last_flush = [], time.monotonic()
    finally:
        sweep_file.append(buffer)  # what finished is kept, however the loop ended
    table = sweep_file.finish([e.row_id for e in experiments])
    run = SweepRun(len(experiments), len(experiments) - len(missing), len(missing), time.perf_counter() - t0,
                   engine.name, len(spec.skipped))
    return table, run
