"""Command lines: generated from config dataclasses (one --flag per field, help from the field's docstring), and
argparse types that refuse a bad value at parse time in one usage line naming the option, the value and the range."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import math
import typing
from collections.abc import Callable
from typing import Any


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keeps a module docstring's layout and shows every default."""


def whole_number(text: str) -> int:
    """An int that may be written 1e7 or 200_000, as step budgets are."""
    try:
        value = float(text.replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value.is_integer():
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number")
    return int(value)


def _range(lo: float | None, hi: float | None, unit: str) -> str:
    u = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        return f"in [{lo:g}, {hi:g}]{u}"
    return f">= {lo:g}{u}" if lo is not None else f"<= {hi:g}{u}"


def int_in(lo: int | None = 1, hi: int | None = None) -> Callable[[str], int]:
    """An integer count in [lo, hi]: ``type=int_in(1)`` refuses 0, -3 and 2.5."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer; must be {_range(lo, hi, '')}") from None
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"{v} is out of range; must be an integer {_range(lo, hi, '')}")
        return v
    return parse


def float_in(lo: float | None = 0.0, hi: float | None = None, unit: str = "") -> Callable[[str], float]:
    """A finite number in [lo, hi] (NaN and infinity are refused: they pass every comparison's negation)."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number; must be finite and {_range(lo, hi, unit)}") from None
        if not math.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"{text} is out of range; must be finite and {_range(lo, hi, unit)}")
        return v
    return parse


def floats_in(lo: float | None = 0.0, hi: float | None = None, unit: str = "") -> Callable[[str], list[float]]:
    """A comma-separated, non-empty list of finite numbers in [lo, hi]."""
    one = float_in(lo, hi, unit)

    def parse(text: str) -> list[float]:
        vals = [one(v.strip()) for v in text.split(",") if v.strip()]
        if not vals:
            raise argparse.ArgumentTypeError(f"{text!r} holds no value; give comma-separated numbers {_range(lo, hi, unit)}")
        return vals
    return parse


def finite_float(text: str) -> float:
    """Any finite number: NaN and infinity pass every range check written as a negated comparison, so none gets in."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not finite; give a finite number")
    return value


def dataclass_parser(cls: type, prog: str, description: str | None) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description=description, formatter_class=HelpFormatter)
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        t = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[operator]
        helptext = docs.get(f.name, "").replace("%", "%%") or " "
        if t is bool:
            ap.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=helptext)
        else:
            kind: Any = whole_number if t is int else finite_float if t is float else str
            ap.add_argument(flag, type=kind, default=default, help=helptext)
    return ap


def parse_dataclass(cls: type, prog: str, description: str | None, argv: list[str] | None = None) -> Any:
    """The config the command line asks for; a ValueError from its validation becomes a usage error."""
    ap = dataclass_parser(cls, prog, description)
    args = ap.parse_args(argv)
    try:
        return cls(**vars(args))
    except ValueError as e:
        ap.error(str(e))


def field_docs(cls: type) -> dict[str, str]:
    """Docstrings written under dataclass fields (the CleanRL habit)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        try:
            tree = ast.parse(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for a, b in zip(body, body[1:], strict=False):
            if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
                docs[a.target.id] = " ".join(str(b.value.value).split())
    return docs
