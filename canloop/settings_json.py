"""Settings objects (frozen dataclasses) to JSON and back, losslessly: the one serialisation of a configuration.

Every place that stores or reads a configuration (a run directory, a recording's metadata, a sweep row's hash,
a saved controller state) goes through :func:`dump` and :func:`load`, driven by the dataclass's type hints:

- ``int``, ``float``, ``str``, ``bool``, ``None``; ``X | None``; ``tuple[T, ...]`` and ``tuple[T1, T2]``;
  nested dataclasses. A float that JSON cannot hold (``inf``, ``-inf``, ``nan``) is written as that string, so
  the document is strict JSON (``json.dumps(..., allow_nan=False)`` accepts it) and reads back to the same bits.
- :func:`load` is strict: an unknown key, a value of the wrong type or a value the dataclass itself refuses is
  one :class:`~canloop.errors.InputError` naming the key's path (``config.bus_faults.loss``). A key that is
  missing takes the field's default, so a document written before a field existed still reads.

May import: the standard library and :mod:`canloop.errors` only (it is part of the root).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import types
import typing
from typing import Any

from canloop.errors import InputError

_NON_FINITE = {"inf": math.inf, "-inf": -math.inf, "nan": math.nan}


_FIELD_NAMES: dict[type, tuple[str, ...]] = {}  # a dataclass's init fields, looked up once per class
_PLAIN = (int, str, bool, type(None))


def dump(obj: Any) -> Any:
    """The JSON-ready value of a settings object (dataclass, tuple, number, string, bool or None)."""
    tp = type(obj)
    if tp is float:
        return obj if math.isfinite(obj) else ("nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf"))
    if tp in _PLAIN:
        return obj
    names = _FIELD_NAMES.get(tp)
    if names is None and dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        names = _FIELD_NAMES[tp] = tuple(f.name for f in dataclasses.fields(obj) if f.init)
    if names is not None:
        return {name: dump(getattr(obj, name)) for name in names}
    if isinstance(obj, (tuple, list)):
        return [dump(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): dump(v) for k, v in obj.items()}
    if isinstance(obj, float) and not math.isfinite(obj):
        return "nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if hasattr(obj, "item"):  # a numpy scalar
        return dump(obj.item())
    raise TypeError(f"{type(obj).__name__} is not a settings value")


def canonical(obj: Any) -> str:
    """One line of JSON, keys sorted: the same settings give the same text (and the same :func:`digest`)."""
    return json.dumps(dump(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)


def digest(obj: Any, salt: str = "") -> str:
    """SHA-256 (hex) of :func:`canonical` (and ``salt``, e.g. canloop's version): a row's identity."""
    return digest_of_canonical(canonical(obj), salt)


def digest_of_canonical(text: str, salt: str = "") -> str:
    """:func:`digest` of the object whose :func:`canonical` text is ``text`` (when the text is kept anyway)."""
    return hashlib.sha256((salt + "\n" + text).encode()).hexdigest()


def load(cls: type, data: Any, where: str = "config") -> Any:
    """The ``cls`` instance ``data`` (from :func:`dump`, or a hand-written subset) describes."""
    return _load(cls, data, where)


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _load(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(tp)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _load(option, value, where)
            except InputError as err:
                errors.append(err)
        raise errors[0] if errors else InputError(f"{where}: {value!r} is not allowed")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{where}: {value!r} is not a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_load(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise InputError(f"{where}: {value!r} must have {len(args)} entries")
        return tuple(_load(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise InputError(f"{where}: {value!r} is not an object of {tp.__name__}'s fields")
        hints = _hints(tp)
        fields = {f.name for f in dataclasses.fields(tp) if f.init}
        unknown = sorted(set(value) - fields)
        if unknown:
            raise InputError(f"{where}.{unknown[0]}: not a field of {tp.__name__} (fields: {', '.join(sorted(fields))})")
        kwargs = {name: _load(hints[name], v, f"{where}.{name}") for name, v in value.items()}
        try:
            return tp(**kwargs)
        except InputError as err:
            raise InputError(f"{where}: {err}") from None
        except (TypeError, ValueError) as err:
            raise InputError(f"{where}: {err}") from None
    if tp is bool:
        if not isinstance(value, bool):
            raise InputError(f"{where}: {value!r} is not true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where}: {value!r} is not an integer")
        return value
    if tp is float:
        if isinstance(value, str) and value in _NON_FINITE:
            return _NON_FINITE[value]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where}: {value!r} is not a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise InputError(f"{where}: {value!r} is not a string")
        return value
    raise TypeError(f"{where}: no JSON reading for type {tp!r}")
