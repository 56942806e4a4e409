"""Table-driven JSON codec shared by every message kind.

A message kind is a dataclass whose fields carry a `Spec` in their metadata;
encoding and decoding both run the same validation over the JSON-native
values, so what one side can send the other side can read, and nothing the
decoder would reject ever leaves the encoder.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from .dims import Dims

MAX_MESSAGE_BYTES = 8 * 1024 * 1024
"""Largest encoded message (UTF-8 bytes), checked before parsing so a hostile
or runaway publisher cannot make a node parse arbitrarily large input, with
room for large networks (SCHEMAS.md, Limits and validation)."""

MAX_ABS = 1e9
"""Physical bound on counts, densities, times and steps: no urban network holds
a billion vehicles, so a larger value is a unit or encoding bug, not data."""

MAX_OBJECTIVE = 1e15
"""The objective includes penalty weights (docs/model.md §4), so it may
legitimately exceed MAX_ABS; it is informational, bounded only against garbage."""

MAX_TEXT = 256
"""Longest text field (network name, status, strategy)."""

FREE = "steps"
"""Axis name of a free-length axis (the forecast horizon); any other axis name
is a `Dims` attribute."""

# rule -> (lowest, highest) allowed value
_RULES = {
    "count": (0.0, MAX_ABS),
    "share": (0.0, 1.0),
    "objective": (-MAX_OBJECTIVE, MAX_OBJECTIVE),
}


MAX_REASON = 400
"""Longest `MessageError.reason`: the reason may quote the input (an unknown region id, a
field name), and a multi-MB id must not become a multi-MB log line."""


def printable(text: str, limit: int) -> str:
    """`text` as one printable line of at most `limit` characters.

    Error texts end up in logs, and they may quote hostile input: a control
    character would break the line, and a lone surrogate (a JSON escape such
    as \\ud800 decodes to one) cannot be encoded for the ROS logger at all.
    Such characters are written as escapes.
    """
    if not text.isprintable():
        text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class MessageError(ValueError):
    """A message that cannot be encoded or decoded; names the field and the reason.

    Both are printable and bounded (`printable`): safe to log whatever the input was.
    """

    def __init__(self, field: str, reason: str):
        field, reason = printable(str(field), MAX_TEXT), printable(str(reason), MAX_REASON)
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


@dataclass(frozen=True)
class Spec:
    """How one message field travels: its JSON type, value rule and shape."""

    kind: str  # "int" | "number" | "text" | "network" | "ids" | "edges" | "array" | "object"
    rule: str = "count"  # key of _RULES, for "number" and "array"
    axes: tuple = ()  # "array": Dims attribute per axis, or FREE
    ids: str = ""  # "ids": the Dims attribute the ids must equal
    minimum: int = 0  # "int": smallest allowed value
    nullable: bool = False
    # the field may be left out (read as None; an explicit null is refused unless nullable) and is
    # left out when None: a field added to a kind that older messages of it lack
    optional: bool = False


def spec(kind: str, **kw) -> dataclasses.Field:
    """A dataclass field carrying its wire `Spec`."""
    return dataclasses.field(metadata={"spec": Spec(kind, **kw)})


def _json_type(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    for kind, name in ((dict, "object"), (list, "array"), (str, "string"), ((int, float), "number")):
        if isinstance(value, kind):
            return name
    return type(value).__name__


def _is_number(value) -> bool:
    # bool is an int in Python but never a count in a message
    return type(value) in (int, float)


def _check_range(name: str, a: np.ndarray, rule: str) -> None:
    if not np.isfinite(a).all():
        raise MessageError(name, "NaN or infinity")
    lo, hi = _RULES[rule]
    bad = a[(a < lo) | (a > hi)]
    if bad.size == 0:
        return
    x = float(bad.flat[0])
    if rule == "share":
        raise MessageError(name, f"share {x!r} outside [0, 1]")
    if x < 0 and lo == 0:
        raise MessageError(name, f"negative value {x!r}, counts must be >= 0")
    raise MessageError(name, f"value {x!r} beyond the physical bound {hi:g}")


def _as_floats(name: str, values: list) -> np.ndarray:
    for v in values:
        if not _is_number(v):
            raise MessageError(name, f"expected numbers, got {_json_type(v)}")
    try:
        return np.array(values, dtype=float)
    except OverflowError:  # an integer literal beyond float range
        raise MessageError(name, f"value beyond the physical bound {MAX_ABS:g}") from None


def _check_int(name, value, s: Spec, dims):
    if type(value) is not int:
        got = repr(value) if type(value) is float else _json_type(value)
        raise MessageError(name, f"expected an integer, got {got}")
    if value < s.minimum:
        reason = "negative" if value < 0 else f"must be >= {s.minimum}"
        raise MessageError(name, f"{reason} ({value})")
    if value > MAX_ABS:
        raise MessageError(name, f"value {value} beyond the physical bound {MAX_ABS:g}")
    return value


def _check_number(name, value, s: Spec, dims):
    if value is None and s.nullable:
        return None
    if not _is_number(value):
        raise MessageError(name, f"expected a number, got {_json_type(value)}")
    x = _as_floats(name, [value])
    _check_range(name, x, s.rule)
    return float(x[0])


def _check_text(name, value, s: Spec, dims):
    if not isinstance(value, str):
        raise MessageError(name, f"expected a string, got {_json_type(value)}")
    if not 1 <= len(value) <= MAX_TEXT:
        raise MessageError(name, f"length {len(value)} outside 1..{MAX_TEXT}")
    if s.kind == "network" and dims is not None and dims.network is not None and value != dims.network:
        raise MessageError(name, f"{value!r} is not this network ({dims.network!r})")
    return value


def _check_ids(name, value, s: Spec, dims):
    if not isinstance(value, list):
        raise MessageError(name, f"expected an array of region ids, got {_json_type(value)}")
    for rid in value:
        if isinstance(rid, bool) or not isinstance(rid, (int, str)):
            raise MessageError(name, f"region id must be an integer or a string, got {_json_type(rid)}")
    if len(set(value)) != len(value):
        raise MessageError(name, "duplicate region id")
    if dims is not None:
        unknown = [rid for rid in value if rid not in dims.region_ids]
        if unknown:
            raise MessageError(name, f"unknown region id {unknown[0]!r}")
        expected = getattr(dims, s.ids)
        if tuple(value) != expected:
            raise MessageError(name, f"does not match the network: expected {list(expected)}")
    return tuple(value)


def _check_edges(name, value, s: Spec, dims):
    """Directed (from_id, to_id) region pairs: the order of an edge axis (``E``)."""
    if not isinstance(value, list):
        raise MessageError(name, f"expected an array of [from, to] region id pairs, got {_json_type(value)}")
    for pair in value:
        if not isinstance(pair, list) or len(pair) != 2:
            raise MessageError(name, "every edge is a [from, to] pair of region ids")
        for rid in pair:
            if isinstance(rid, bool) or not isinstance(rid, (int, str)):
                raise MessageError(name, f"region id must be an integer or a string, got {_json_type(rid)}")
    edges = tuple(tuple(pair) for pair in value)
    if dims is not None and edges != dims.edges:
        raise MessageError(name, f"does not match the network's {dims.E} edges in their order")
    return edges


def _check_array(name, value, s: Spec, dims):
    """Walk the nested lists level by level (no recursion, so no depth limit)."""
    want = [None if dims is None or axis == FREE else getattr(dims, axis) for axis in s.axes]
    expected = f"({', '.join(s.axes)})"
    if dims is not None:
        expected += f" = ({', '.join('*' if n is None else str(n) for n in want)})"
    level, shape = [value], []
    for axis, size in zip(s.axes, want):
        if any(type(item) is not list for item in level):
            raise MessageError(name, f"wrong shape: expected {expected}, not enough nested arrays")
        lengths = {len(item) for item in level}
        if size is None:
            if len(lengths) > 1:
                raise MessageError(name, f"wrong shape: ragged along axis {axis}")
            size = lengths.pop() if lengths else 0
        elif lengths - {size}:
            got = min(lengths - {size})
            raise MessageError(name, f"wrong shape: expected {expected}, axis {axis} has length {got}")
        shape.append(size)
        level = [x for item in level for x in item]
    if any(type(x) is list for x in level):
        raise MessageError(name, f"wrong shape: expected {expected}, too many nested arrays")
    a = _as_floats(name, level).reshape(shape)
    _check_range(name, a, s.rule)
    return a


OBJECT_DEPTH = 3  # "object": nested objects at most this deep (a configuration's sections)
OBJECT_ITEMS = 256  # "object": keys and list items at most, over the whole object


def _check_object(name, value, s: Spec, dims):
    """A JSON object of settings: strings, numbers, booleans, nulls, lists of those, nested objects.

    Only the shape is checked here; what the settings mean is the reader's
    to check (`mfd_coordinator.config.CoordinatorConfig.from_dict`).
    """
    if not isinstance(value, dict):
        raise MessageError(name, f"expected an object, got {_json_type(value)}")
    items, todo = 0, [(name, value, 1)]
    while todo:
        path, obj, depth = todo.pop()
        for key, v in obj.items():
            items += 1
            if items > OBJECT_ITEMS:
                raise MessageError(name, f"more than {OBJECT_ITEMS} entries")
            if len(key) > MAX_TEXT:
                raise MessageError(path, f"key of length {len(key)} over {MAX_TEXT}")
            where = f"{path}.{key}"
            if isinstance(v, dict):
                if depth >= OBJECT_DEPTH:
                    raise MessageError(where, f"nested deeper than {OBJECT_DEPTH} objects")
                todo.append((where, v, depth + 1))
            elif isinstance(v, list):
                items += len(v)
                if items > OBJECT_ITEMS or not all(_is_scalar(x) for x in v):
                    raise MessageError(where, "a list of at most a few strings, numbers or booleans expected")
            elif not _is_scalar(v):
                raise MessageError(where, f"unexpected {_json_type(v)}")
    return value


def _is_scalar(v) -> bool:
    if isinstance(v, str):
        return len(v) <= MAX_TEXT
    if type(v) is float:
        return bool(np.isfinite(v))
    return v is None or type(v) in (bool, int)


_CHECKS = {
    "int": _check_int,
    "number": _check_number,
    "text": _check_text,
    "network": _check_text,
    "ids": _check_ids,
    "edges": _check_edges,
    "array": _check_array,
    "object": _check_object,
}


def _specs(cls) -> list[tuple[str, Spec]]:
    return [(f.name, f.metadata["spec"]) for f in dataclasses.fields(cls)]


def _check_schema(obj: dict, schema: str, reads: tuple = ()) -> None:
    """`obj`'s schema is `schema`, or one of the earlier versions in `reads` that this build still reads."""
    if "schema" not in obj:
        raise MessageError("schema", "missing field")
    got = obj["schema"]
    if not isinstance(got, str):
        raise MessageError("schema", f"expected a string, got {_json_type(got)}")
    name, _, version = got.rpartition("@")
    want_name, _, want_version = schema.rpartition("@")
    if name != want_name:
        raise MessageError("schema", f"wrong message kind {got[:MAX_TEXT]!r}, expected {schema!r}")
    if version != want_version and got not in reads:
        also = "".join(f" and {r}" for r in reads)
        reason = f"unsupported version {version[:MAX_TEXT]!r} of {name} (this build reads {schema}{also})"
        raise MessageError("schema", reason)


def validate(cls, obj: dict, dims: Dims | None):
    """Check a JSON object against message class `cls`; return the message."""
    _check_schema(obj, cls.SCHEMA, cls.READS)
    specs = _specs(cls)
    names = {n for n, _ in specs}
    # min, not sorted: a hostile object may hold millions of keys
    extra = min((k for k in obj if k != "schema" and k not in names), default=None)
    if extra is not None:
        raise MessageError(extra[:MAX_TEXT], "unknown field")
    values = {}
    for name, s in specs:
        if name not in obj and s.optional:
            values[name] = None
            continue
        if name not in obj:
            raise MessageError(name, "missing field")
        values[name] = _CHECKS[s.kind](name, obj[name], s, dims)
    cls.cross_check(values)
    return cls(**values)


def _check_size(size: int) -> None:
    if size > MAX_MESSAGE_BYTES:
        raise MessageError("message", f"size {size} bytes over the limit of {MAX_MESSAGE_BYTES} bytes")


def parse(text) -> dict:
    """JSON text (str or UTF-8 bytes) -> a JSON object, size checked first."""
    if isinstance(text, (bytes, bytearray)):
        size = len(text)
    elif isinstance(text, str):
        # len() is a lower bound of the UTF-8 size, so huge text is refused before encoding it
        exact = text.isascii() or len(text) > MAX_MESSAGE_BYTES
        size = len(text) if exact else len(text.encode("utf-8", "surrogatepass"))
    else:
        raise MessageError("message", f"expected JSON text, got {type(text).__name__}")
    _check_size(size)
    try:
        if not isinstance(text, str):
            text = bytes(text).decode("utf-8")
        obj = json.loads(text)
    except (ValueError, RecursionError) as err:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise MessageError("message", f"invalid JSON: {err}") from None
    if not isinstance(obj, dict):
        raise MessageError("message", f"not a JSON object (got {_json_type(obj)})")
    return obj


def decode_as(cls, text, dims: Dims | None):
    return validate(cls, parse(text), dims)


_MISSING = object()  # distinguishes an absent field from an explicit null


def _native(name: str, value, s: Spec):
    """Python/numpy value -> JSON-native value, left for `validate` to judge."""
    if isinstance(value, np.generic):
        return value.item()
    if s.kind == "array":
        try:
            return np.asarray(value).tolist()
        except (ValueError, TypeError):
            raise MessageError(name, "not a regular numeric array") from None
    if s.kind == "ids" and isinstance(value, (list, tuple, np.ndarray)):
        return [rid.item() if isinstance(rid, np.generic) else rid for rid in value]
    if s.kind == "edges" and isinstance(value, (list, tuple, np.ndarray)):
        return [[rid.item() if isinstance(rid, np.generic) else rid for rid in pair] for pair in value]
    return value


def _dims_default(s: Spec, dims: Dims | None):
    if dims is not None and s.kind == "network" and dims.network is not None:
        return dims.network
    if dims is not None and s.kind == "ids":
        return getattr(dims, s.ids)
    if dims is not None and s.kind == "edges":
        return dims.edges
    return _MISSING


def _lookup(src, name: str):
    if isinstance(src, dict):
        return src.get(name, _MISSING)
    return getattr(src, name, _MISSING)


def encode_as(cls, src: Any, dims: Dims | None, overrides: dict) -> str:
    """Encode `src` (a mapping or any object with the fields as attributes).

    `overrides` supply or replace fields; network and region ids default to
    those of `dims`.  Extra keys or attributes of `src` are ignored, so a
    PlantState or PlantCommand can be passed as it is.
    """
    unknown = sorted(set(overrides) - {n for n, _ in _specs(cls)})
    if unknown:
        raise MessageError(unknown[0], "unknown field")
    obj: dict[str, Any] = {"schema": cls.SCHEMA}
    for name, s in _specs(cls):
        if name in overrides:
            value = overrides[name]
        else:
            value = _lookup(src, name)
            if value is _MISSING:
                value = _dims_default(s, dims)
        if s.optional and (value is _MISSING or value is None):
            continue
        if value is _MISSING or value is None and not s.nullable:
            raise MessageError(name, "missing field")
        obj[name] = _native(name, value, s)
    validate(cls, obj, dims)
    text = json.dumps(obj, allow_nan=False, separators=(",", ":"))
    _check_size(len(text))  # ASCII: json.dumps escapes everything else
    return text
