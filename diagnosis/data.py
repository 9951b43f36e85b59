"""Measured data for ``canloop diagnose``: a CSV from a rig or an MCAP recording made by canloop, checked.

A :class:`MeasuredRecord` holds, per sample k, the sampling instant t_k, the measured output y(k), the control
value u(k) the controller computed at t_k, optionally the reference r(k) and the actual actuation instant
t_act(k) (NaN where u(k) was never applied). A canloop recording names its samples: its ``grid`` is then k h, and
t the instant each reading was actually taken (however late); a sample whose controller computed no u (its
Measurement frame lost) is read as the last u held, never applied, and said so in ``notes``. Everything a user can get wrong raises
:class:`canloop.errors.InputError` with one line naming the file, the line or sample, and what is accepted.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from canloop.errors import InputError

REQUIRED = ("t", "y", "u")
OPTIONAL = ("r", "t_act")
MIN_SAMPLES = 40  # fewer than this and no cause (2 initial states + up to 3 parameters + folds) can be told apart
MCAP_MAGIC = b"\x89MCAP"


@dataclass
class MeasuredRecord:
    source: str
    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    r: np.ndarray | None
    t_act: np.ndarray | None  # NaN: u(k) never applied
    h: float  # sampling period inferred from t (median spacing)
    kind: str  # "csv" | "mcap"
    truncated: bool = False  # a recording cut short (no MCAP footer): what it holds
    notes: list[str] = field(default_factory=list)
    # the sampling schedule k h when the record names its samples (a canloop recording): t is then the instant
    # each reading was actually taken, off its slot by the sensor's scheduling jitter
    grid: np.ndarray | None = None
    config: dict | None = None  # a canloop recording's configuration (ExperimentConfig.to_json): its loop

    @property
    def n(self) -> int:
        return int(self.t.size)

    @property
    def closed_loop_hint(self) -> bool:
        """A reference column with values: the record was (probably) taken in closed loop."""
        return self.r is not None and bool(np.any(np.isfinite(self.r)))


def _number(text: str, where: str, column: str, allow_empty: bool) -> float:
    s = text.strip()
    if s == "":
        if allow_empty:
            return math.nan
        raise InputError(f"{where}, column {column!r}: empty cell (a number is required)")
    try:
        v = float(s)
    except ValueError:
        raise InputError(f"{where}, column {column!r}: {s!r} is not a number") from None
    if not math.isfinite(v):
        raise InputError(f"{where}, column {column!r}: {s!r} is not a finite number (NaN/inf are not accepted)")
    return v


def _unreadable(path: Path, err: OSError) -> InputError:
    """The one-line error for an input file that cannot be opened."""
    if isinstance(err, FileNotFoundError):
        return InputError(f"{path}: no such file (expected a CSV with columns t, y, u[, r, t_act] or an MCAP)")
    if isinstance(err, IsADirectoryError):
        return InputError(f"{path}: is a directory, not a CSV or MCAP file")
    return InputError(f"{path}: cannot be read ({err.strerror})")


def read_csv(path: Path) -> MeasuredRecord:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text CSV (and not an MCAP recording: no MCAP magic bytes)") from None
    except OSError as err:
        raise _unreadable(path, err) from None
    rows = list(csv.reader(text.splitlines()))
    rows_nonempty = [(i + 1, row) for i, row in enumerate(rows) if any(c.strip() for c in row)]
    if not rows_nonempty:
        raise InputError(f"{path}: empty file (expected a header line with columns t, y, u[, r, t_act])")
    header_line, header = rows_nonempty[0]
    names = [c.strip().lower() for c in header]
    for name in REQUIRED:
        if name not in names:
            raise InputError(
                f"{path} line {header_line}: no column {name!r} in the header {header!r}; "
                "required columns: t, y, u (optional: r, t_act), any order"
            )
    seen = set()
    for name in names:
        if name in REQUIRED + OPTIONAL and name in seen:
            raise InputError(f"{path} line {header_line}: column {name!r} appears twice in the header")
        seen.add(name)
    index = {name: names.index(name) for name in REQUIRED + OPTIONAL if name in names}
    cols: dict[str, list[float]] = {name: [] for name in index}
    for line, row in rows_nonempty[1:]:
        where = f"{path} line {line}"
        if len(row) < len(names):
            raise InputError(f"{where}: {len(row)} fields, the header has {len(names)}")
        for name, i in index.items():
            cols[name].append(_number(row[i], where, name, allow_empty=name in OPTIONAL))
    arr = {name: np.asarray(v, float) for name, v in cols.items()}
    r = arr.get("r")
    t_act = arr.get("t_act")
    if t_act is not None and not np.any(np.isfinite(t_act)):
        t_act = None  # an empty column: not measured
    return _checked(str(path), "csv", arr["t"], arr["y"], arr["u"], r, t_act, lambda k: f"line {rows_nonempty[1 + k][0]}")


def read_mcap(path: Path, loop: str | None = None) -> MeasuredRecord:
    """A canloop recording, complete or truncated (a recorder killed mid-run): a truncated one is diagnosed from
    the samples it holds, and says so; its trailing samples whose actuation record did not make it into the file
    are dropped (they would read as lost updates). ``loop``: that loop of a network recording (its samples in its
    own time, its configuration; :func:`canloop.recording.mcapfile.read_recording`)."""
    from canloop.recording.mcapfile import network_loop_hint, read_recording

    rec = read_recording(path, loop=loop)
    hint = network_loop_hint(rec)
    if hint is not None:
        raise InputError(hint)
    truncated = not rec.recovered.get("complete", True)
    samples = [s for s in rec.samples if s.get("y") is not None]
    while samples and samples[-1].get("u") is None:  # the run ended before its controller answered them
        samples.pop()
    notes = []
    # a sample the controller computed no u for (its Measurement frame lost on the bus): the actuator received
    # nothing and held the last u, so that is u(k), never applied (t_act empty)
    uncontrolled = [s["k"] for s in samples if s.get("u") is None]
    held = 0.0
    for i, s in enumerate(samples):
        if s.get("u") is None:
            samples[i] = {**s, "u": held, "t_actuation_s": None}
        held = samples[i]["u"]
    if uncontrolled:
        notes.append(f"{len(uncontrolled)} samples without a control value (k = "
                     f"{', '.join(map(str, uncontrolled[:5]))}{', ...' if len(uncontrolled) > 5 else ''}: the "
                     "controller computed none, its measurement lost): read as the last u held, never applied")
    if truncated:
        acted = [i for i, s in enumerate(samples) if s.get("t_actuation_s") is not None]
        dropped = len(samples) - (acted[-1] + 1) if acted else 0
        samples = samples[:len(samples) - dropped]
        if len(samples) < MIN_SAMPLES:
            raise InputError(
                f"{path}: truncated MCAP (no footer; the first incomplete record is at byte "
                f"{rec.recovered.get('truncated_at_bytes')}) holds {len(samples)} complete samples; diagnose needs "
                f"at least {MIN_SAMPLES}")
        notes.append(f"truncated recording (no footer, cut at byte {rec.recovered.get('truncated_at_bytes')}): "
                     f"diagnosed from the {len(samples)} samples it holds"
                     + (f"; the last {dropped} dropped, their actuation not recorded before the cut"
                        if dropped else ""))
    if not samples:
        raise InputError(f"{path}: no /loop/sample records with both y and u (is this a canloop recording?)")

    def col(name: str) -> np.ndarray:
        return np.asarray([math.nan if s.get(name) is None else float(s[name]) for s in samples], float)

    t = col("t_sample_s")
    if not np.all(np.isfinite(t)):
        k = next(s["k"] for s in samples if s.get("t_sample_s") is None)
        raise InputError(f"{path}: sample k={k} has no t_sample_s")
    r = col("r")
    t_act = col("t_actuation_s")
    if not np.any(np.isfinite(t_act)):
        t_act = None
    ks = [s["k"] for s in samples]
    from canloop.config.experiment import config_field

    h = config_field(rec.metadata.get("config"), "h")
    grid = None
    if isinstance(h, (int, float)) and h > 0 and all(isinstance(k, int) for k in ks):
        grid = np.asarray(ks, float) * float(h)
    record = _checked(str(path), "mcap", t, col("y"), col("u"), r, t_act, lambda i: f"sample k={ks[i]}", grid)
    record.truncated = truncated
    record.notes = notes
    config = rec.metadata.get("config")
    record.config = config if config_field(config, "plant") is not None else None
    return record


def _checked(source, kind, t, y, u, r, t_act, where, grid=None) -> MeasuredRecord:
    """The record, or InputError at its first defect. With ``grid`` (the sampling schedule of named samples)
    the slots must be one period apart (no sample missing), the instants increasing, however far off their
    slots (the diagnosis reports the jitter); without, the instants must be spaced by the median period to
    within 25 %."""
    n = t.size
    if n < MIN_SAMPLES:
        raise InputError(f"{source}: {n} samples; diagnose needs at least {MIN_SAMPLES} to tell causes apart")
    for name, v in (("y", y), ("u", u), ("t", t)):
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise InputError(f"{source} {where(int(bad[0]))}: {name} is missing or not a finite number")
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        what = "duplicated" if dt[k - 1] == 0 else "not increasing"
        raise InputError(f"{source} {where(k)}: t = {t[k]!r} is {what} (previous t = {t[k - 1]!r}); t must be "
                         "strictly increasing")
    h = float(np.median(dt))
    if grid is not None:
        h = float(np.median(np.diff(grid)))
        skipped = np.flatnonzero(np.abs(np.diff(grid) - h) > 1e-6 * h)
        if skipped.size:
            k = int(skipped[0]) + 1
            raise InputError(f"{source} {where(k)}: the samples before it are missing (slot {grid[k - 1] / h:.0f} "
                             f"then {grid[k] / h:.0f}); diagnose needs every sample of the record")
        irregular = np.zeros(0, int)  # a named reading however late is still its slot's (t increases: above)
    else:
        irregular = np.flatnonzero(np.abs(dt - h) > 0.25 * h)
    if irregular.size:
        k = int(irregular[0]) + 1
        raise InputError(f"{source} {where(k)}: sampling gap {dt[k - 1]:.6g} s against the median period "
                         f"{h:.6g} s; diagnose needs uniform sampling (jitter under 25 % of the period)")
    if t_act is not None:
        early = np.flatnonzero(np.isfinite(t_act) & (t_act < t - 1e-9))
        if early.size:
            k = int(early[0])
            raise InputError(f"{source} {where(k)}: t_act = {t_act[k]!r} is before its sampling instant t = {t[k]!r}")
    return MeasuredRecord(source, t, y, u, r, t_act, h, kind, grid=grid)


def read_measured(path: str | os.PathLike[str], loop: str | None = None) -> MeasuredRecord:
    """CSV or MCAP (by the MCAP magic bytes, else as CSV); ``loop``: one loop of a network recording (MCAP only)."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as err:
        raise _unreadable(p, err) from None
    if head == MCAP_MAGIC:
        return read_mcap(p, loop)
    if p.suffix.lower() == ".mcap":
        raise InputError(f"{p}: not an MCAP file (it does not start with the MCAP magic bytes)")
    if loop is not None:
        raise InputError(f"{p}: --network-loop {loop}: a CSV holds one loop; it is for a network recording (MCAP)")
    return read_csv(p)


def write_csv(path: str | os.PathLike[str], t, y, u, r=None, t_act=None) -> None:
    """The CSV layout ``read_csv`` accepts (full float precision; NaN t_act written as an empty cell)."""
    cols = {"t": t, "y": y, "u": u}
    if r is not None:
        cols["r"] = r
    if t_act is not None:
        cols["t_act"] = t_act
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(list(cols))
        for k in range(len(t)):
            w.writerow(["" if not math.isfinite(float(c[k])) else repr(float(c[k])) for c in cols.values()])
