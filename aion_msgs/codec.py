"""Msgpack codec with validation on decode.

Every message is a frozen dataclass whose fields carry a ``spec`` in their
metadata. Encoding turns the dataclass into plain msgpack types; arrays travel
as ``{"dtype": str, "shape": [int], "data": bytes}`` (never pickle). Decoding
checks every field against its spec and raises one :class:`MessageError`
naming the field and the problem, so a service can count and drop bad input.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

SCHEMA_VERSION = 4
"""Bumped on any incompatible wire change; carried in every Header and checked on decode."""

TYPE_KEY = "_type"
"""Top-level key naming the message type, so foreign payloads are rejected."""

_ALLOWED_DTYPES = {"uint8", "uint16", "int16", "int32", "int64", "float32", "float64", "bool"}


class MessageError(ValueError):
    """Raised for any payload that does not decode into a valid message."""

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem


Spec = Callable[[str, Any], Any]
"""A spec validates a decoded wire value for a field path and returns the Python value."""


def _fail(path: str, problem: str) -> MessageError:
    return MessageError(path, problem)


def int_spec(lo: int | None = None, hi: int | None = None) -> Spec:
    def check(path: str, v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise _fail(path, f"expected int, got {type(v).__name__}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise _fail(path, f"value {v} outside [{lo}, {hi}]")
        return v

    return check


def float_spec(lo: float | None = None, hi: float | None = None, finite: bool = True) -> Spec:
    def check(path: str, v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise _fail(path, f"expected float, got {type(v).__name__}")
        v = float(v)
        if finite and not math.isfinite(v):
            raise _fail(path, f"value {v} is not finite")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise _fail(path, f"value {v} outside [{lo}, {hi}]")
        return v

    return check


def bool_spec() -> Spec:
    def check(path: str, v: Any) -> bool:
        if not isinstance(v, bool):
            raise _fail(path, f"expected bool, got {type(v).__name__}")
        return v

    return check


def str_spec(max_len: int = 256, choices: tuple[str, ...] | None = None) -> Spec:
    def check(path: str, v: Any) -> str:
        if not isinstance(v, str):
            raise _fail(path, f"expected str, got {type(v).__name__}")
        if len(v) > max_len:
            raise _fail(path, f"string of length {len(v)} exceeds {max_len}")
        if choices is not None and v not in choices:
            raise _fail(path, f"value {v!r} not one of {list(choices)}")
        return v

    return check


def optional(inner: Spec) -> Spec:
    def check(path: str, v: Any) -> Any:
        return None if v is None else inner(path, v)

    return check


def list_spec(inner: Spec, max_len: int = 4096) -> Spec:
    def check(path: str, v: Any) -> tuple[Any, ...]:
        if not isinstance(v, list | tuple):
            raise _fail(path, f"expected list, got {type(v).__name__}")
        if len(v) > max_len:
            raise _fail(path, f"list of length {len(v)} exceeds {max_len}")
        return tuple(inner(f"{path}[{i}]", x) for i, x in enumerate(v))

    return check


def dict_spec(key: Spec, value: Spec, max_len: int = 4096) -> Spec:
    def check(path: str, v: Any) -> dict[Any, Any]:
        if not isinstance(v, dict):
            raise _fail(path, f"expected map, got {type(v).__name__}")
        if len(v) > max_len:
            raise _fail(path, f"map of size {len(v)} exceeds {max_len}")
        return {key(f"{path}.key", k): value(f"{path}[{k!r}]", x) for k, x in v.items()}

    return check


def array_spec(
    dtype: str,
    shape: tuple[int | None, ...],
    finite: bool = False,
    max_elems: int = 4_000_000,
) -> Spec:
    """Array of an exact dtype; ``None`` in ``shape`` matches any length on that axis."""

    def check(path: str, v: Any) -> np.ndarray:
        if isinstance(v, np.ndarray):  # constructing in Python, not decoding
            arr = v
        else:
            arr = decode_array(path, v, max_elems)
        if str(arr.dtype) != dtype:
            raise _fail(path, f"dtype {arr.dtype} is not the required {dtype}")
        if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=False)):
            raise _fail(path, f"shape {tuple(arr.shape)} does not match {shape}")
        if finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise _fail(path, "contains NaN or infinite values")
        return arr

    return check


def nested(cls: type[Message]) -> Spec:
    def check(path: str, v: Any) -> Message:
        if isinstance(v, cls):
            return v
        return cls._from_wire(path, v)

    return check


def encode_array(arr: np.ndarray) -> dict[str, Any]:
    arr = np.ascontiguousarray(arr)
    return {"dtype": str(arr.dtype), "shape": list(arr.shape), "data": arr.tobytes()}


def decode_array(path: str, v: Any, max_elems: int) -> np.ndarray:
    if not isinstance(v, dict) or set(v) != {"dtype", "shape", "data"}:
        raise _fail(path, "expected array map with keys dtype, shape, data")
    dtype, shape, data = v["dtype"], v["shape"], v["data"]
    if not isinstance(dtype, str) or dtype not in _ALLOWED_DTYPES:
        raise _fail(path, f"dtype {dtype!r} not one of {sorted(_ALLOWED_DTYPES)}")
    if not isinstance(shape, list) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise _fail(path, f"shape {shape!r} is not a list of non-negative ints")
    if not isinstance(data, bytes):
        raise _fail(path, "array data is not bytes")
    n = int(np.prod(shape)) if shape else 1
    if n > max_elems:
        raise _fail(path, f"{n} elements exceed the limit {max_elems}")
    np_dtype = np.dtype(dtype)
    if len(data) != n * np_dtype.itemsize:
        raise _fail(path, f"{len(data)} bytes do not fit shape {shape} of {dtype}")
    # Copy so the array owns writable memory and does not pin the msgpack buffer.
    return np.frombuffer(data, dtype=np_dtype).reshape(shape).copy()


def _to_wire(value: Any) -> Any:
    if isinstance(value, Message):
        return value._to_wire()
    if isinstance(value, np.ndarray):
        return encode_array(value)
    if isinstance(value, tuple | list):
        return [_to_wire(v) for v in value]
    if isinstance(value, dict):
        return {k: _to_wire(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        return value.item()
    return value


M = TypeVar("M", bound="Message")


class Message:
    """Base of all wire messages: frozen dataclasses with specs on every field."""

    TYPE: ClassVar[str] = ""

    def __post_init__(self) -> None:
        # Validate on construction too, so a bad message never reaches the wire.
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            spec: Spec = f.metadata["spec"]
            object.__setattr__(self, f.name, spec(f"{self.TYPE}.{f.name}", getattr(self, f.name)))

    def _to_wire(self) -> dict[str, Any]:
        return {f.name: _to_wire(getattr(self, f.name)) for f in dataclasses.fields(self)}  # type: ignore[arg-type]

    @classmethod
    def _from_wire(cls: type[M], path: str, v: Any) -> M:
        if not isinstance(v, dict):
            raise _fail(path, f"expected map, got {type(v).__name__}")
        names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
        missing = [n for n in names if n not in v]
        extra = [k for k in v if k not in names]
        if missing:
            raise _fail(f"{path}.{missing[0]}", "missing field")
        if extra:
            raise _fail(f"{path}.{extra[0]!s}", "unknown field")
        kwargs = {}
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            kwargs[f.name] = f.metadata["spec"](f"{path}.{f.name}", v[f.name])
        try:
            return cls(**kwargs)
        except MessageError:
            raise
        except (TypeError, ValueError) as e:
            raise _fail(path, str(e)) from None

    def to_bytes(self) -> bytes:
        wire = self._to_wire()
        wire[TYPE_KEY] = self.TYPE
        return msgpack.packb(wire, use_bin_type=True)

    @classmethod
    def from_bytes(cls: type[M], data: bytes | bytearray | memoryview) -> M:
        try:
            wire = msgpack.unpackb(bytes(data), raw=False, strict_map_key=False, max_bin_len=64 << 20)
        except Exception as e:  # msgpack raises many types; all mean "not a message"
            raise MessageError(cls.TYPE, f"not valid msgpack ({type(e).__name__}: {e})") from None
        if not isinstance(wire, dict):
            raise MessageError(cls.TYPE, f"expected a map at top level, got {type(wire).__name__}")
        kind = wire.pop(TYPE_KEY, None)
        if kind != cls.TYPE:
            raise MessageError(f"{cls.TYPE}.{TYPE_KEY}", f"message type {kind!r} is not {cls.TYPE!r}")
        return cls._from_wire(cls.TYPE, wire)


def field(spec: Spec, default: Any = dataclasses.MISSING, doc: str = "") -> Any:
    """A dataclass field carrying its wire spec (and a docstring for the schema docs)."""
    md: Mapping[str, Any] = {"spec": spec, "doc": doc}
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=md)
    if isinstance(default, list | dict):
        raise TypeError("mutable defaults are not allowed")
    return dataclasses.field(default=default, metadata=md)
