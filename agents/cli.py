"""Command lines generated from config dataclasses: one --flag per field, help from the field's docstring."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import typing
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
            kind: Any = whole_number if t is int else t if t in (float, str) else str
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
