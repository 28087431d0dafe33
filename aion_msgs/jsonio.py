"""Every message as JSON, and the JSON Schema of each, generated from the dataclasses (one source of truth).

Recordings (services.recorder) store each key's messages this way, so Foxglove, jq or any JSON reader opens them
without this package, and :func:`from_json` turns them back into the very message (arrays keep dtype, shape and
bytes, base64-coded; JSON object keys are strings, so integer keys are restored from the field's type). A recording
may hold an array's bytes once, in a typed channel beside it (the camera's images): the array then names that
channel instead of carrying ``data``, and the reader puts the bytes back before :func:`from_json`.
The committed ``aion_msgs/schemas.json`` is what ``python -m aion_msgs.jsonio --write`` prints; a test fails when
a field changes without it.
"""

from __future__ import annotations

import argparse
import base64
import dataclasses
import json
import sys
import types
import typing
from pathlib import Path
from typing import Any

import numpy as np

from .codec import SCHEMA_VERSION, TYPE_KEY, Message, MessageError
from .messages import ALL_MESSAGES, BY_TYPE

SCHEMAS_FILE = Path(__file__).with_name("schemas.json")
ARRAY_SCHEMA = {
    "type": "object",
    "description": "an n-d array: numpy dtype, shape, and the C-order bytes, base64 (data); or, in a recording, the "
                   "channel whose message of the same publish time holds those bytes (channel)",
    "properties": {"dtype": {"type": "string"}, "shape": {"type": "array", "items": {"type": "integer"}},
                   "data": {"type": "string", "contentEncoding": "base64"}, "channel": {"type": "string"}},
    "required": ["dtype", "shape"],
    "oneOf": [{"required": ["data"]}, {"required": ["channel"]}],
}


def _hints(cls: type[Message]) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _plain(value: Any) -> Any:
    """A wire value (codec._to_wire) as JSON: bytes of arrays base64-coded."""
    if isinstance(value, dict):
        if set(value) == {"dtype", "shape", "data"} and isinstance(value["data"], bytes):
            return {**value, "data": base64.b64encode(value["data"]).decode("ascii")}
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


def to_json(msg: Message, elsewhere: dict[str, str] | None = None) -> dict[str, Any]:
    """The message as a JSON object, its type under ``_type``; each array field ``elsewhere`` names holds the
    channel its bytes are in instead of them."""
    wire = msg._to_wire()
    for name, channel in (elsewhere or {}).items():
        arr = wire[name]
        wire[name] = {"dtype": arr["dtype"], "shape": arr["shape"], "channel": channel}
    return {TYPE_KEY: msg.TYPE, **_plain(wire)}


def _wire(tp: Any, value: Any, path: str) -> Any:
    """A JSON value back to the wire form of type ``tp``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return None if value is None else _wire(inner[0], value, path)
    if tp is np.ndarray:
        if isinstance(value, dict) and "channel" in value and "data" not in value:
            raise MessageError(path, f"its bytes are in channel {value['channel']!r}: read it with services.recording.messages")
        if isinstance(value, dict) and isinstance(value.get("data"), bytes):  # put back from that channel by the reader
            return value
        if not isinstance(value, dict) or not isinstance(value.get("data"), str):
            raise MessageError(path, "expected an array object with base64 data")
        try:
            return {**value, "data": base64.b64decode(value["data"], validate=True)}
        except ValueError as e:
            raise MessageError(f"{path}.data", f"not base64 ({e})") from None
    if isinstance(tp, type) and issubclass(tp, Message):
        if not isinstance(value, dict):
            raise MessageError(path, f"expected an object, got {type(value).__name__}")
        hints = _hints(tp)
        return {k: _wire(hints[k], v, f"{path}.{k}") if k in hints else v for k, v in value.items()}
    if origin is dict and isinstance(value, dict) and args and args[0] is int:
        try:
            return {int(k): v for k, v in value.items()}
        except ValueError:
            raise MessageError(path, f"keys {list(value)[:3]} are not integers") from None
    return value


def from_json(obj: dict[str, Any], cls: type[Message] | None = None) -> Message:
    """The message a :func:`to_json` object holds (validated as on the wire); its ``_type`` must be ``cls``'s."""
    if not isinstance(obj, dict):
        raise MessageError("json", f"expected an object, got {type(obj).__name__}")
    kind = obj.get(TYPE_KEY)
    target = cls or BY_TYPE.get(kind)  # type: ignore[arg-type]
    if target is None or kind != target.TYPE:
        raise MessageError(TYPE_KEY, f"message type {kind!r} is not {target.TYPE if target else sorted(BY_TYPE)!r}")
    body = {k: v for k, v in obj.items() if k != TYPE_KEY}
    return target._from_wire(target.TYPE, _wire(target, body, target.TYPE))


def _schema_of(tp: Any, defs: dict[str, Any]) -> dict[str, Any]:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return {"anyOf": [_schema_of(a, defs) for a in args]}
    if tp is type(None):
        return {"type": "null"}
    if tp is np.ndarray:
        return dict(ARRAY_SCHEMA)
    if isinstance(tp, type) and issubclass(tp, Message):
        if tp.TYPE not in defs:
            defs[tp.TYPE] = {}
            defs[tp.TYPE] = _object_schema(tp, defs)
        return {"$ref": f"#/$defs/{tp.TYPE}"}
    if origin is dict:
        return {"type": "object", "additionalProperties": _schema_of(args[1], defs)}
    if origin in (tuple, list):
        return {"type": "array", "items": _schema_of(args[0], defs)}
    simple = {bool: "boolean", int: "integer", float: "number", str: "string"}
    if tp in simple:
        return {"type": simple[tp]}
    raise TypeError(f"no JSON Schema for {tp!r}")


def _object_schema(cls: type[Message], defs: dict[str, Any]) -> dict[str, Any]:
    hints = _hints(cls)
    props: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        props[f.name] = _schema_of(hints[f.name], defs)
        if doc := f.metadata.get("doc"):
            props[f.name]["description"] = doc
    return {"type": "object", "title": cls.TYPE, "description": (cls.__doc__ or "").strip().split("\n\n")[0],
            "properties": props, "required": [f.name for f in dataclasses.fields(cls)],  # type: ignore[arg-type]
            "additionalProperties": False}


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of ``cls``'s :func:`to_json` objects."""
    defs: dict[str, Any] = {}
    top = _object_schema(cls, defs)
    top["properties"] = {TYPE_KEY: {"const": cls.TYPE}, **top["properties"]}
    top["required"] = [TYPE_KEY, *top["required"]]
    out = {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": f"aion_msgs/v{SCHEMA_VERSION}/{cls.TYPE}", **top}
    if defs:
        out["$defs"] = defs
    return out


def all_schemas() -> dict[str, Any]:
    """Every message's schema, by type name, with the wire schema version: what schemas.json holds."""
    return {"schema_version": SCHEMA_VERSION, "messages": {m.TYPE: json_schema(m) for m in ALL_MESSAGES}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m aion_msgs.jsonio", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--write", action="store_true", help=f"write {SCHEMAS_FILE.name} instead of printing it")
    args = ap.parse_args(argv)
    text = json.dumps(all_schemas(), indent=1, sort_keys=True) + "\n"
    if args.write:
        SCHEMAS_FILE.write_text(text)
        print(f"wrote {SCHEMAS_FILE}")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
