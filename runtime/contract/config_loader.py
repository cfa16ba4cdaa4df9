"""The one strict TOML <-> dataclass loader: runtime, training and world configs all go through it (stdlib only).

A config schema is a (possibly nested) dataclass with type hints and defaults. :func:`from_dict` builds an
instance from a TOML table and rejects, with a one-line :class:`ConfigError` naming the key's full path:

* unknown keys, with "did you mean ..." (difflib) so a typo never silently falls back to a default;
* wrong types, with no coercion: ``bool`` is not an ``int``, the string ``"false"`` is not a ``bool``, a float
  given for an ``int`` field is an error (never truncated); an ``int`` is accepted for a ``float`` field;
* values outside a field's ``Literal[...]`` or ``Enum`` choices;
* numbers outside the range declared in the field's metadata,
  ``field(default=0.5, metadata={"range": (0.05, 5.0), "doc": "..."})`` (inclusive; ``None`` = unbounded
  side; applied to every element of a tuple/list field).

Tuples and lists are typed element-wise (``tuple[float, float]`` needs exactly two numbers,
``tuple[int, ...]`` any number of integers), ``dict[str, X]`` is an inline table. A nested dataclass field
is a TOML table; keys not given keep the parent's default instance (so ``drive.left`` and ``drive.right``
keep their own default node ids).

:func:`load_toml` reads a file with optional ``base = "other.toml"`` inheritance (relative to the file,
tables merged key by key, cycles detected); :func:`apply_overrides` applies ``KEY=VALUE`` strings (dotted
keys, value parsed as TOML, a bare word taken as a string); :func:`to_toml` writes an instance back.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import enum
import math
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from hdlrm.runtime.contract.errors import ConfigError, one_line

T = TypeVar("T")

#: Key in a config file naming the file it inherits from.
BASE_KEY = "base"
_MAX_BASE_DEPTH = 16


# --- reading files -------------------------------------------------------------------------------------


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse one TOML file; every failure is a one-line :class:`ConfigError` naming the file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {p}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read config {p}: {one_line(e)}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: invalid TOML: {one_line(e)}") from None


def merge_tables(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``: tables merge key by key, every other value (arrays too) is replaced."""
    out = copy.deepcopy(dict(base))
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_tables(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def load_toml(path: str | Path, *, _chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Read ``path``; a top-level ``base = "other.toml"`` (relative to this file) is read first and this
    file's keys are merged on top of it. A cycle or a chain deeper than 16 files is an error."""
    p = Path(path)
    resolved = p.resolve()
    if resolved in _chain:
        cycle = " -> ".join(q.name for q in (*_chain, resolved))
        raise ConfigError(f"{p}: 'base' inheritance forms a cycle ({cycle})")
    if len(_chain) >= _MAX_BASE_DEPTH:
        raise ConfigError(f"{p}: 'base' chain deeper than {_MAX_BASE_DEPTH} files")
    data = read_toml(p)
    base_name = data.pop(BASE_KEY, None)
    if base_name is None:
        return data
    if not isinstance(base_name, str) or not base_name:
        raise ConfigError(f"{p}: 'base' must be a file name, got {base_name!r}")
    parent = load_toml(p.parent / base_name, _chain=(*_chain, resolved))
    return merge_tables(parent, data)


# --- KEY=VALUE overrides -------------------------------------------------------------------------------


def parse_override(text: str) -> tuple[str, Any]:
    """``"a.b=VALUE"`` -> ``("a.b", value)``; VALUE is TOML (``0.5``, ``true``, ``[1, 2]``, ``"s"``), a bare
    word that is not TOML is taken as a string (``image=depth``) and then type-checked like any value."""
    if "=" not in text:
        raise ConfigError(f"override '{text}' must look like key=value")
    key, raw = (s.strip() for s in text.split("=", 1))
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override '{text}' has an empty key")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    """``data["a"]["b"] = value`` for ``key = "a.b"``, creating tables on the way."""
    *parents, last = key.split(".")
    node = data
    for i, part in enumerate(parents):
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"override '{key}': '{'.'.join(parents[: i + 1])}' is not a table")
        node = nxt
    node[last] = value


def apply_overrides(data: Mapping[str, Any], overrides: Iterable[str | tuple[str, Any]]) -> dict[str, Any]:
    """A copy of ``data`` with each ``KEY=VALUE`` string (or ``(key, value)`` pair) applied in order."""
    out = copy.deepcopy(dict(data))
    for item in overrides:
        key, value = parse_override(item) if isinstance(item, str) else item
        set_dotted(out, key, value)
    return out


# --- dict -> dataclass ---------------------------------------------------------------------------------


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def unknown_key_error(prefix: str, key: str, known: list[str]) -> ConfigError:
    """The one-line error for an unknown key: its full path and the closest known key (difflib), or the list."""
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
    if not close:
        close = sorted(k for k in known if k.startswith(key[:4]))[:1]
    path = _join(prefix, key)
    if close:
        return ConfigError(f"unknown config key '{path}' (did you mean '{_join(prefix, close[0])}'?)")
    return ConfigError(f"unknown config key '{path}' (known in {prefix or 'the top level'}: {', '.join(known)})")


def _type_name(value: Any) -> str:
    return f"{value!r}" if isinstance(value, bool | int | float | str) else type(value).__name__


def coerce(key: str, tp: Any, value: Any) -> Any:
    """``value`` checked against the type hint ``tp`` (see the module docstring for the rules)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise ConfigError(f"[{key}] must be a table, got {_type_name(value)}")
        return from_dict(tp, value, prefix=key)
    if tp is Any:
        return value
    if origin is typing.Literal:
        if not any(value == a and type(value) is type(a) for a in args):
            choices = ", ".join(repr(a) if not isinstance(a, str) else a for a in args)
            raise ConfigError(f"{key} = {_type_name(value)} is not one of {choices}")
        return value
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        for member in tp:
            if isinstance(value, str | int) and not isinstance(value, bool) and member.value == value:
                return member
        raise ConfigError(f"{key} = {_type_name(value)} is not one of {', '.join(str(m.value) for m in tp)}")
    if origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        errors = []
        for option in options:
            try:
                return coerce(key, option, value)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{key}: {_type_name(value)} fits none of its types")
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {_type_name(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} must be an integer, got {_type_name(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key} must be a number, got {_type_name(value)}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {_type_name(value)}")
        return value
    if origin is list:
        (item_tp,) = args or (Any,)
        if isinstance(value, str) and item_tp is str:  # one endpoint / name is accepted for a list of strings
            value = [value]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key} must be a list, got {_type_name(value)}")
        return [coerce(f"{key}[{i}]", item_tp, v) for i, v in enumerate(value)]
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key} must be a list, got {_type_name(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(f"{key}[{i}]", args[0], v) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key} must be a list of {len(args)} values, got {len(value)}")
        return tuple(coerce(f"{key}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if origin is dict:
        key_tp, val_tp = args or (str, Any)
        if not isinstance(value, dict):
            raise ConfigError(f"{key} must be a table, got {_type_name(value)}")
        return {coerce(f"{key} key", key_tp, k): coerce(f"{key}.{k}", val_tp, v) for k, v in value.items()}
    raise ConfigError(f"{key}: unsupported config type {tp}")


def from_dict(cls: type[T], data: Mapping[str, Any], *, prefix: str = "", base: T | None = None) -> T:
    """An instance of the dataclass ``cls`` from a TOML table: ``base`` (default ``cls()``) with the keys of
    ``data`` replaced after type checks; ranges of every field are then checked (:func:`check_ranges`)."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    if not isinstance(data, Mapping):
        raise ConfigError(f"[{prefix}] must be a table, got {_type_name(data)}")
    init_fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    known = sorted(init_fields)
    for k in data:
        if k not in init_fields:
            raise unknown_key_error(prefix, k, known)
    hints = typing.get_type_hints(cls)
    obj: Any = base if base is not None else cls()
    changes: dict[str, Any] = {}
    for k, v in data.items():
        key = _join(prefix, k)
        tp = hints[k]
        current = getattr(obj, k)
        if dataclasses.is_dataclass(current) and not isinstance(current, type):
            if not isinstance(v, dict):
                raise ConfigError(f"[{key}] must be a table, got {_type_name(v)}")
            changes[k] = from_dict(type(current), v, prefix=key, base=current)
        else:
            changes[k] = coerce(key, tp, v)
    out = dataclasses.replace(obj, **changes) if changes else copy.deepcopy(obj)
    check_ranges(out, prefix, recurse=False)
    return typing.cast(T, out)


def load(cls: type[T], path: str | Path | None, overrides: Iterable[str | tuple[str, Any]] = ()) -> T:
    """``cls`` from a TOML file (``base=`` inheritance, then ``overrides``); ``None`` = defaults + overrides.
    Errors from the file's content are prefixed with its path."""
    data = load_toml(path) if path is not None else {}
    data = apply_overrides(data, overrides)
    try:
        return from_dict(cls, data)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}" if path is not None else str(e)) from None


# --- ranges --------------------------------------------------------------------------------------------


def ranged(default: Any, lo: float | None, hi: float | None, doc: str = "") -> Any:
    """A dataclass field with a default and an inclusive range ``[lo, hi]`` (None = unbounded), checked by
    :func:`check_ranges` (so by :func:`from_dict` and the configs' ``validate()``); ``doc``: what it is.
    The one way every config and description in the project declares a ranged number."""
    metadata: dict[str, Any] = {"range": (lo, hi)}
    if doc:
        metadata["doc"] = doc
    return dataclasses.field(default=default, metadata=metadata)


def field_range(f: dataclasses.Field[Any]) -> tuple[float | None, float | None] | None:
    """The ``(lo, hi)`` range declared in a field's metadata, or None."""
    r = f.metadata.get("range")
    if r is None:
        return None
    lo, hi = r
    return lo, hi


def _fmt(x: float | None) -> str:
    if x is None:
        return "inf"
    return f"{x:g}"


def _check_number(key: str, value: Any, rng: tuple[float | None, float | None]) -> None:
    if isinstance(value, list | tuple):
        for i, v in enumerate(value):
            _check_number(f"{key}[{i}]", v, rng)
        return
    if isinstance(value, bool) or not isinstance(value, int | float):
        return
    lo, hi = rng
    ok = not (isinstance(value, float) and math.isnan(value))
    ok = ok and (lo is None or value >= lo) and (hi is None or value <= hi)
    if not ok:
        lo_s = "-inf" if lo is None else _fmt(lo)
        raise ConfigError(f"{key} = {value!r} is outside its range [{lo_s}, {_fmt(hi)}]")


def check_ranges(obj: Any, prefix: str = "", *, recurse: bool = True) -> None:
    """Raise :class:`ConfigError` for the first field of ``obj`` (and, with ``recurse``, of its nested
    dataclasses) whose value lies outside the ``range`` in its metadata."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        key = _join(prefix, f.name)
        if recurse and dataclasses.is_dataclass(value) and not isinstance(value, type):
            check_ranges(value, key)
            continue
        rng = field_range(f)
        if rng is not None:
            _check_number(key, value, rng)


# --- dataclass -> TOML ---------------------------------------------------------------------------------


def toml_value(v: Any) -> str:
    """One TOML value: bool, int, float (``repr``, so it reads back bit-identical), str, list/tuple, dict
    (inline table), Enum (its value)."""
    if isinstance(v, enum.Enum):
        return toml_value(v.value)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {toml_value(x)}" for k, x in v.items()) + " }" if v else "{}"
    raise ConfigError(f"cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "_-" for c in k) else toml_value(k)


def to_toml(obj: Any, *, header: str = "") -> str:
    """TOML text of a dataclass instance or a plain table: scalars first, then nested dataclasses (and the
    sub-tables of a plain table) as ``[section]`` tables; a dict-valued dataclass field is an inline table.
    ``header`` becomes ``#`` comment lines. Reading it back with :func:`from_dict` gives an equal instance."""
    table = _as_table(obj)
    lines: list[str] = [f"# {line}" if line else "#" for line in header.splitlines()]
    _write_table(table, "", lines)
    return "\n".join(lines).lstrip("\n") + "\n"


def _as_table(obj: Any) -> dict[str, Any]:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _as_table_value(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, Mapping):  # a plain table: its sub-tables become [sections] too
        return {str(k): _Section(_as_table(v)) if isinstance(v, Mapping) else _as_table_value(v)
                for k, v in obj.items()}
    raise TypeError(f"cannot write {type(obj).__name__} as a TOML table")


def _as_table_value(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return _Section(_as_table(v))
    return v


class _Section(dict[str, Any]):
    """A nested dataclass: written as a ``[section]`` (a plain dict value is written as an inline table)."""


def _write_table(table: Mapping[str, Any], name: str, lines: list[str]) -> None:
    for k, v in table.items():
        if not isinstance(v, _Section):
            lines.append(f"{_toml_key(k)} = {toml_value(v)}")
    for k, v in table.items():
        if isinstance(v, _Section):
            sub = _join(name, _toml_key(k))
            lines.extend(["", f"[{sub}]"])
            _write_table(v, sub, lines)
