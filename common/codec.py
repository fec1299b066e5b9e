"""One msgpack codec for every message.

Wire format: a msgpack map ``{"type": <class name>, "v": <schema version>,
"f": {<field>: <value>}}``. Arrays travel as ``{"nd": dtype-string, "s": shape,
"b": raw little-endian bytes}``. Decoding validates, for every field: presence,
scalar type, array dtype, array shape, finiteness, and a size cap; the error
names the message, the field, what was expected and what arrived.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import types
import typing

import msgpack
import numpy as np

__all__ = [
    "SCHEMA_VERSION",
    "SCHEMA_CHANGES",
    "MAX_MESSAGE_BYTES",
    "MAX_ARRAY_ELEMENTS",
    "MAX_RUN_ID_CHARS",
    "KEY_CHUNK_FIELDS",
    "DecodeError",
    "check_run_id",
    "array_field",
    "register",
    "encode",
    "decode",
    "validate",
    "MESSAGE_TYPES",
]

SCHEMA_VERSION = 4
#: What each schema version changed (named in the error an old or new sender gets).
SCHEMA_CHANGES = {
    2: "Grasp gained approach, T_world_gripper, clearance_m, opening_m and q_gravity "
       "(executable grasps, issue 10)",
    3: "GraspSet gained mu, min_width_m and max_width_m (the gripper the grasp stage used, "
       "for the planner's model strategies, issue 11)",
    4: "Grasp gained q_gravity_design, GraspSet mass_kg, grip_force_n and design_mu (the "
       "executable criterion's weight rule, issue 10)",
}
#: Largest accepted message (bytes): a 200k-point cloud with view directions is ~10 MB.
MAX_MESSAGE_BYTES = 256 * 1024 * 1024
#: Largest accepted array (elements): 10 million points x 3.
MAX_ARRAY_ELEMENTS = 30_000_000

#: Longest accepted run id (characters): it becomes a key chunk and a directory name.
MAX_RUN_ID_CHARS = 128
#: Fields that every service turns into a key chunk or a path component (``<p>/scan/<run>/..``,
#: ``runs/<run>/recording.rrd``): checked by :func:`check_run_id` in every message that has one.
KEY_CHUNK_FIELDS = ("run_id",)

MESSAGE_TYPES: dict[str, type] = {}
#: The registered classes (a set, for the codec's type tests).
_CLASSES: set[type] = set()


class DecodeError(ValueError):
    """A message could not be decoded; the text names field, expected and received."""


def array_field(dtype: str, shape: tuple, *, optional: bool = False, finite: bool = True,
                default=dataclasses.MISSING):
    """Declare an ndarray field: ``shape`` uses ``None`` for a free dimension."""
    meta = {"array": (np.dtype(dtype).str, tuple(shape), finite, optional)}
    if optional and default is dataclasses.MISSING:
        default = None
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def register(cls):
    """Class decorator: make ``cls`` a frozen, registered message type."""
    cls = dataclasses.dataclass(frozen=True, eq=False)(cls)
    MESSAGE_TYPES[cls.__name__] = cls
    _CLASSES.add(cls)
    cls.SCHEMA_VERSION = SCHEMA_VERSION
    return cls


def _describe(value) -> str:
    if isinstance(value, np.ndarray):
        return f"array dtype={value.dtype} shape={value.shape}"
    if isinstance(value, dict):
        return f"map with keys {sorted(map(str, value))[:8]}"
    if isinstance(value, (bytes, bytearray)):
        return f"{len(value)} bytes"
    if isinstance(value, (list, tuple)):  # never repr a container: it may nest 1000s deep
        return f"{type(value).__name__} of {len(value)} item(s)"
    text = repr(value)
    return f"{type(value).__name__} {text[:60]}"


def _short(value) -> str:
    """``repr`` of a scalar (cut at 60 characters), :func:`_describe` of a container."""
    if isinstance(value, (list, tuple, dict)):
        return _describe(value)
    return repr(value)[:60]


def _dtype_name(descriptor) -> str:
    """A received dtype descriptor for an error text: the numpy name of a plain numeric one
    (``'<f4'`` -> ``float32``), else its :func:`_short` form, never parsed beyond that."""
    if isinstance(descriptor, str) and re.fullmatch(r"[<>|=]?[biufc][1-9][0-9]?", descriptor):
        try:
            return str(np.dtype(descriptor))
        except TypeError:
            pass
    return _short(descriptor)


def check_run_id(value, where: str = "run_id") -> str:
    """Return ``value`` if it is a run id: one key chunk (``common.keys.check_chunk``), not
    ``.`` or ``..``, at most :data:`MAX_RUN_ID_CHARS` characters; else :class:`DecodeError`."""
    from common.keys import check_chunk

    if isinstance(value, str) and len(value) > MAX_RUN_ID_CHARS:
        raise DecodeError(f"{where}: expected one key chunk of at most {MAX_RUN_ID_CHARS} "
                          f"characters, got {len(value)} characters")
    try:
        check_chunk(value, where)
    except ValueError as exc:
        raise DecodeError(str(exc)) from None
    if not isinstance(value, str) or set(value) <= {"."}:
        raise DecodeError(f"{where}: expected one key chunk that is a directory name (not "
                          f"'.' or '..'), got {value!r}")
    return value


def _check_array(arr: np.ndarray, where: str, spec) -> np.ndarray:
    dtype, shape, finite, _ = spec
    if arr.dtype.str != dtype:  # array_field stores np.dtype(...).str
        raise DecodeError(f"{where}: expected dtype {np.dtype(dtype)}, got {arr.dtype}")
    if arr.size > MAX_ARRAY_ELEMENTS:
        raise DecodeError(f"{where}: expected at most {MAX_ARRAY_ELEMENTS} elements, "
                          f"got {arr.size}")
    return _check_values(arr, where, shape, finite)


#: Arrays up to this many values are checked for finiteness value by value: a GraspSet holds
#: ~100 arrays of 3-16 values, where numpy's cost per call is most of the check.
_SMALL_ARRAY = 32


def _all_finite(arr: np.ndarray) -> bool:
    """``np.isfinite(arr).all()`` of a float array; small ones value by value in Python, 2-3x
    faster (the block's GraspSet of 10 grasps: encode 0.51-0.53 -> 0.42 ms, decode
    0.74-0.78 -> 0.61 ms with :func:`_check_values`; docs/deploy.md, "Transport cost").
    For large arrays isfinite is as fast as anything tried (their sum: 1.1x its time)."""
    if arr.size <= _SMALL_ARRAY:
        return all(map(math.isfinite, arr.ravel().tolist()))
    return bool(np.isfinite(arr).all())


def _check_values(arr: np.ndarray, where: str, shape: tuple, finite: bool) -> np.ndarray:
    """The shape and finiteness checks of :func:`_check_array`, for an array whose dtype and
    size are known to fit (decoding checks both before it builds the array)."""
    if arr.ndim != len(shape) or any(s is not None and s != a
                                     for s, a in zip(shape, arr.shape, strict=True)):
        want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
        raise DecodeError(f"{where}: expected shape {want}, got {arr.shape}")
    if finite and arr.dtype.kind == "f" and not _all_finite(arr):
        bad = int((~np.isfinite(arr)).sum())
        raise DecodeError(f"{where}: expected finite values, got {bad} NaN/Inf value(s)")
    return arr


def _is_float(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and \
        math.isfinite(float(value))


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _anything(value) -> bool:
    return True


@functools.cache
def _checker(hint):
    """``value -> bool``: does ``value`` fit the type hint ``hint`` (built once per hint)."""
    origin = typing.get_origin(hint)
    if hint is typing.Any:
        return _anything
    if origin in (typing.Union, types.UnionType):
        subs = tuple(_checker(h) for h in typing.get_args(hint))
        return lambda value: any(c(value) for c in subs)
    if hint is type(None):
        return lambda value: value is None
    if hint is float:
        return _is_float
    if hint is int:
        return _is_int
    if hint is bool:
        return lambda value: isinstance(value, bool)
    if hint is str:
        return lambda value: isinstance(value, str)
    if origin in (list, tuple):
        inner = _checker((typing.get_args(hint) or (typing.Any,))[0])
        if inner is _anything:
            return lambda value: isinstance(value, (list, tuple))
        return lambda value: isinstance(value, (list, tuple)) and all(inner(v) for v in value)
    if origin is dict or hint is dict:
        return lambda value: isinstance(value, dict)
    if isinstance(hint, type) and hint.__name__ in MESSAGE_TYPES:
        return lambda value: isinstance(value, hint)
    return _anything


def _loose(hint) -> bool:
    """Whether a value of ``hint`` may hold a message that is not named in it (``Any``, a bare
    ``list``/``tuple``/``dict``, an unknown class): validated by looking, as before."""
    if hint is typing.Any or hint in (list, tuple, dict, object):
        return True
    args = typing.get_args(hint)
    if not args:
        return not (hint in (float, int, bool, str, type(None)) or
                    (isinstance(hint, type) and hint.__name__ in MESSAGE_TYPES))
    return any(_loose(a) for a in args if a is not Ellipsis)


@dataclasses.dataclass(frozen=True)
class _Field:
    """What the codec needs of one message field, worked out once per class."""

    name: str
    array: tuple | None   # array_field's (dtype str, shape, finite, optional)
    hint: object
    check: object         # _checker(hint)
    nested: str | None    # the message type named in the hint (_nested_type)
    origin: object        # typing.get_origin(hint)
    key_chunk: bool       # in KEY_CHUNK_FIELDS
    recurse: bool         # validate() looks inside the value for messages
    has_default: bool


@functools.cache
def _fields(cls) -> tuple[_Field, ...]:
    """The :class:`_Field` plan of a message class. Resolving the string annotations and the
    hints' checks once, not per message, is most of what validating small messages costs (a
    GraspSet of 20 grasps: 3.1 ms to encode before, see docs/deploy.md "Transport cost")."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        nested = _nested_type(hint)
        out.append(_Field(f.name, f.metadata.get("array"), hint, _checker(hint), nested,
                          typing.get_origin(hint), f.name in KEY_CHUNK_FIELDS,
                          nested is not None or _loose(hint),
                          f.default is not dataclasses.MISSING))
    return tuple(out)


@functools.cache
def _field_names(cls) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


def _is_message(value) -> bool:
    return type(value) in _CLASSES or (dataclasses.is_dataclass(value)
                                       and not isinstance(value, type))


def validate(msg) -> None:
    """Validate an in-memory message (the same checks decoding makes)."""
    cls = type(msg)
    for f in _fields(cls):
        value = getattr(msg, f.name)
        spec = f.array
        if spec is not None:
            if value is None and spec[3]:
                continue
            if not isinstance(value, np.ndarray):
                raise DecodeError(f"{cls.__name__}.{f.name}: expected an array, got "
                                  f"{_describe(value)}")
            _check_array(value, f"{cls.__name__}.{f.name}", spec)
        elif not f.check(value):
            raise DecodeError(f"{cls.__name__}.{f.name}: expected {f.hint}, got "
                              f"{_describe(value)}")
        elif f.key_chunk:
            check_run_id(value, f"{cls.__name__}.{f.name}")
        elif f.recurse:
            for sub in (value if isinstance(value, (list, tuple)) else (value,)):
                if _is_message(sub):
                    validate(sub)


#: Values ``_to_wire`` hands to msgpack unchanged.
_PLAIN = frozenset((int, float, str, bool, type(None), bytes))


def _to_wire(value):
    t = type(value)
    if t in _PLAIN:
        return value
    if isinstance(value, np.ndarray):
        arr = np.ascontiguousarray(value)
        if arr.dtype.byteorder == ">":
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        return {"nd": arr.dtype.str, "s": list(arr.shape), "b": arr.tobytes()}
    if _is_message(value):
        return {"type": t.__name__, "v": SCHEMA_VERSION,
                "f": {name: _to_wire(getattr(value, name)) for name in _field_names(t)}}
    if isinstance(value, (list, tuple)):
        return [_to_wire(v) for v in value]
    if isinstance(value, dict):
        return {k: _to_wire(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        return value.item()
    return value


def encode(msg) -> bytes:
    """Validate and encode a registered message to bytes."""
    if type(msg).__name__ not in MESSAGE_TYPES:
        raise TypeError(f"encode: expected a registered message, got {type(msg).__name__}")
    validate(msg)
    return msgpack.packb(_to_wire(msg), use_bin_type=True)


_ARRAY_KEYS = frozenset(("nd", "s", "b"))


def _array_from_wire(obj, where: str, spec) -> np.ndarray:
    if not isinstance(obj, dict) or obj.keys() != _ARRAY_KEYS:
        raise DecodeError(f"{where}: expected an array map {{nd, s, b}}, got {_describe(obj)}")
    dtype_s, shape, raw = obj["nd"], obj["s"], obj["b"]
    want_dtype, want_shape = spec[0], spec[1]
    # The descriptor must be exactly what encode writes for this field: never hand an outside
    # string to np.dtype(), which parses sub-array shapes, record lists and zero-size types.
    if dtype_s != want_dtype:
        raise DecodeError(f"{where}: expected dtype {np.dtype(want_dtype)}, got "
                          f"{_dtype_name(dtype_s)}")
    dtype = np.dtype(want_dtype)
    if not isinstance(shape, list) or not all(isinstance(s, int) and not isinstance(s, bool)
                                              and s >= 0 for s in shape):
        raise DecodeError(f"{where}: expected a shape list of non-negative ints, got "
                          f"{_describe(shape)}")
    if len(shape) != len(want_shape):
        raise DecodeError(f"{where}: expected a shape of {len(want_shape)} dimension(s), got "
                          f"{len(shape)}")
    if not isinstance(raw, bytes):
        raise DecodeError(f"{where}: expected raw bytes, got {_describe(raw)}")
    n = math.prod(shape)
    if n > MAX_ARRAY_ELEMENTS:
        raise DecodeError(f"{where}: expected at most {MAX_ARRAY_ELEMENTS} elements, "
                          f"got a declared shape {tuple(shape)} ({n} elements)")
    if n * dtype.itemsize != len(raw):
        raise DecodeError(f"{where}: declared dtype {dtype} shape {tuple(shape)} needs "
                          f"{n * dtype.itemsize} bytes, got {len(raw)}")
    arr = np.frombuffer(raw, dtype=dtype).reshape(shape).copy()
    return _check_values(arr, where, want_shape, spec[2])  # dtype and size checked above


def _from_wire(obj, expected: str | None = None, where: str = "message"):
    if not isinstance(obj, dict) or not {"type", "v", "f"} <= set(obj):
        raise DecodeError(f"{where}: expected a message map {{type, v, f}}, got {_describe(obj)}")
    name, version, fields = obj["type"], obj["v"], obj["f"]
    if not isinstance(name, str) or name not in MESSAGE_TYPES:
        raise DecodeError(f"{where}: expected one of {sorted(MESSAGE_TYPES)}, got type "
                          f"{_short(name)}")
    if expected is not None and name != expected:
        raise DecodeError(f"{where}: expected a {expected} message, got {name}")
    if version != SCHEMA_VERSION:
        raise DecodeError(f"{name}: expected schema version {SCHEMA_VERSION}, got "
                          f"{_short(version)}{_version_hint(version)}")
    if not isinstance(fields, dict):
        raise DecodeError(f"{name}: expected a field map, got {_describe(fields)}")
    cls = MESSAGE_TYPES[name]
    plan = _fields(cls)
    known = {f.name for f in plan}
    unknown = set(fields) - known
    if unknown:
        raise DecodeError(f"{name}: unexpected field(s) {sorted(map(str, unknown))}")
    kwargs = {}
    for f in plan:
        fname = f.name
        if fname not in fields:
            if f.has_default:
                continue
            raise DecodeError(f"{name}.{fname}: expected a value, the field is missing")
        value = fields[fname]
        spec = f.array
        if spec is not None:
            kwargs[fname] = (None if (value is None and spec[3])
                             else _array_from_wire(value, f"{name}.{fname}", spec))
            continue
        hint, sub = f.hint, f.nested
        if sub is not None and value is not None:
            w = f"{name}.{fname}"
            if f.origin in (list, tuple):
                if not isinstance(value, list):
                    raise DecodeError(f"{w}: expected a list of {sub}, got {_describe(value)}")
                kwargs[fname] = [_from_wire(v, sub, f"{w}[{i}]") for i, v in enumerate(value)]
            else:
                kwargs[fname] = _from_wire(value, sub, w)
            continue
        if isinstance(value, list) and f.origin is tuple:
            value = tuple(value)
        if not f.check(value):
            raise DecodeError(f"{name}.{fname}: expected {hint}, got {_describe(value)}")
        if f.key_chunk:
            check_run_id(value, f"{name}.{fname}")
        kwargs[fname] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise DecodeError(f"{name}: {exc}") from exc


def _version_hint(version) -> str:
    """Why a version differs, for the error text: an older or a newer sender."""
    if not isinstance(version, int) or isinstance(version, bool):
        return ""
    if version < SCHEMA_VERSION:
        changes = "; ".join(f"v{v}: {text}" for v, text in sorted(SCHEMA_CHANGES.items())
                            if v > version)
        return (f" (sent by an older nbv-grasp; {changes or 'see common/codec.py'}): update "
                f"the sending service")
    return " (sent by a newer nbv-grasp): update this service"


def _nested_type(hint) -> str | None:
    """Name of the message type nested in ``hint`` (``X``, ``X | None``, ``list[X]``)."""
    for h in (hint, *typing.get_args(hint)):
        if isinstance(h, type) and h.__name__ in MESSAGE_TYPES:
            return h.__name__
        for a in typing.get_args(h):
            if isinstance(a, type) and a.__name__ in MESSAGE_TYPES:
                return a.__name__
    return None


def decode(data: bytes, expected: type | None = None):
    """Decode and validate bytes into a message; raise :class:`DecodeError` on any defect.

    Parameters
    ----------
    data : bytes
        The payload.
    expected : message class, optional
        Raise unless the payload is of this type.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError(f"payload: expected bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise DecodeError(f"payload: expected at most {MAX_MESSAGE_BYTES} bytes, got {len(data)}")
    if len(data) == 0:
        raise DecodeError("payload: expected a msgpack message, got 0 bytes")
    try:
        obj = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True,
                              max_bin_len=MAX_MESSAGE_BYTES)
    except Exception as exc:  # msgpack raises several unrelated types on corrupt input
        raise DecodeError(f"payload: expected msgpack, got undecodable bytes "
                          f"({type(exc).__name__}: {exc})") from exc
    return _from_wire(obj, None if expected is None else expected.__name__)
