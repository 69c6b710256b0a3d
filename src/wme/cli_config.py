"""Expose frozen config dataclasses as command-line options (every field, with its default).

Each field ``name`` becomes ``--prefix.name`` (or ``--name`` without a prefix); the help text is
the attribute docstring written under the field in the class source.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import types
import typing
from typing import Any


def field_docs(cls) -> dict[str, str]:
    """Attribute docstrings (a string literal right after a field) of a dataclass."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    docs: dict[str, str] = {}
    body = tree.body[0].body if tree.body else []
    for prev, node in zip(body, body[1:]):
        if (
            isinstance(prev, ast.AnnAssign)
            and isinstance(prev.target, ast.Name)
            and isinstance(node, ast.Expr)
            and isinstance(getattr(node, "value", None), ast.Constant)
            and isinstance(node.value.value, str)
        ):
            docs[prev.target.id] = " ".join(node.value.value.split())
    return docs


def _parse_bool(s: str) -> bool:
    v = s.lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean, got {s!r}")


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls, prefix: str = "", defaults=None) -> None:
    """Add one option per field of ``cls``; defaults from ``defaults`` (an instance) or the class."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    inst = defaults if defaults is not None else cls()
    group = parser.add_argument_group(f"{cls.__name__} ({prefix or 'options'})")
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        default = getattr(inst, f.name)
        name = f"--{prefix}.{f.name}" if prefix else f"--{f.name}"
        dest = f"{prefix}.{f.name}" if prefix else f.name
        help_text = f"{docs.get(f.name, '')} (default: {default!r})"
        origin = typing.get_origin(tp)
        args = typing.get_args(tp)
        if (origin is typing.Union or origin is types.UnionType) and type(None) in args:
            inner = [a for a in args if a is not type(None)][0]
            conv = _converter(inner)
            group.add_argument(name, dest=dest, type=lambda s, c=conv: None if s.lower() == "none" else c(s), default=argparse.SUPPRESS, help=help_text)
        elif origin in (tuple, list):
            inner = args[0] if args else str
            group.add_argument(name, dest=dest, type=_converter(inner), nargs="*", default=argparse.SUPPRESS, help=help_text)
        else:
            group.add_argument(name, dest=dest, type=_converter(tp), default=argparse.SUPPRESS, help=help_text)


def _converter(tp):
    if tp is bool:
        return _parse_bool
    if tp in (int, float, str):
        return tp
    return str


def dataclass_from_args(ns: argparse.Namespace, cls, prefix: str = "", base=None):
    """Build ``cls`` from ``base`` (or defaults), overriding fields given on the command line."""
    base = base if base is not None else cls()
    updates: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        dest = f"{prefix}.{f.name}" if prefix else f.name
        if hasattr(ns, dest):
            val = getattr(ns, dest)
            if isinstance(val, list):
                val = tuple(val)
            updates[f.name] = val
    return dataclasses.replace(base, **updates)
