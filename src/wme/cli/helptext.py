"""The short ``--help`` of commands with many options (``wme train``, ``wme bench d4rl``): the options a
user sets, each with its default and help, then every other option by group, collapsed to its flag
names; ``--help-all`` prints tyro's full help (every option with its help)."""

from __future__ import annotations

import dataclasses
import inspect
import re
import textwrap
import typing
from typing import Any, Sequence

import tyro

HELP_ALL = "--help-all"


def _doc(cls: type, name: str) -> str:
    from tyro import _docstrings

    for c in cls.__mro__:
        if dataclasses.is_dataclass(c) and any(f.name == name for f in dataclasses.fields(c)):
            text = _docstrings.get_field_docstring(c, name, ())
            if text:
                return " ".join(text.split())
    return ""


def _wrap(text: str) -> list[str]:
    return textwrap.wrap(text, 96, initial_indent="      ", subsequent_indent="      ", break_on_hyphens=False)


def _suppressed(tp: Any) -> bool:
    return typing.get_origin(tp) is typing.Annotated and any(m is tyro.conf.Suppress for m in tp.__metadata__)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _arg_name(cls: type, field: dataclasses.Field) -> str:
    """A field's flag name as tyro spells it (``tyro.conf.arg(name=...)`` honoured; "" flattens)."""
    tp = typing.get_type_hints(cls, include_extras=True).get(field.name, field.type)
    name = field.name
    while typing.get_origin(tp) is typing.Annotated:
        for meta in tp.__metadata__:
            if isinstance(meta, tyro.conf._confstruct._ArgConfig) and meta.name is not None:
                name = meta.name
        tp = typing.get_args(tp)[0]
    return name


def _metavar(value: Any, tp: Any) -> str:
    while typing.get_origin(tp) is typing.Annotated:
        tp = typing.get_args(tp)[0]
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if typing.get_origin(tp) in (typing.Union, getattr(__import__("types"), "UnionType", None)) and len(args) == 1:
        tp = args[0]
        if typing.get_origin(tp) is tuple:
            return "VALUE [VALUE ...]"
    if typing.get_origin(tp) is typing.Literal:
        return "{" + ",".join(str(v) for v in typing.get_args(tp)) + "}"
    if tp is bool:
        return ""
    if isinstance(value, tuple) or typing.get_origin(tp) is tuple:
        inner = [a for a in typing.get_args(tp) if a is not Ellipsis]
        word = {int: "INT", float: "FLOAT", str: "STR"}.get(inner[0] if inner else None, "VALUE")
        return f"{word} [{word} ...]"
    return {int: "INT", float: "FLOAT", str: "STR"}.get(tp, "VALUE")


def _default(value: Any) -> str:
    if value is tyro.MISSING:
        return "required"
    if isinstance(value, tuple):
        return "default: " + (" ".join(str(v) for v in value) if value else "none")
    if isinstance(value, bool):
        return "default: " + ("on" if value else "off")
    return f"default: {'none' if value is None else value}"


def sections(cls: type) -> list[tuple[str, list[str]]]:
    """(title, field names) of a config dataclass, from its ``# ---- title ----`` source comments
    (one untitled section where it has none)."""
    names = [f.name for f in dataclasses.fields(cls)]
    owner = max((c for c in cls.__mro__ if dataclasses.is_dataclass(c)),
                key=lambda c: len(c.__dict__.get("__annotations__", {})))
    try:
        src = inspect.getsource(owner)
    except (OSError, TypeError):
        return [("options", names)]
    out: list[tuple[str, list[str]]] = []
    title = "options"
    for line in src.splitlines():
        m = re.match(r"\s*# -+ (.+?) -+\s*$", line)
        if m:
            title = m.group(1)
            continue
        m = re.match(r"\s{4}(\w+)\s*:", line)
        if m and m.group(1) in names:
            if not out or out[-1][0] != title:
                out.append((title, []))
            out[-1][1].append(m.group(1))
    return out or [("options", names)]


def _leaves(cls: type, prefix: str) -> list[str]:
    """Every flag of a (nested) dataclass under ``prefix``."""
    out = []
    for f in dataclasses.fields(cls):
        tp = typing.get_type_hints(cls, include_extras=True).get(f.name, f.type)
        while typing.get_origin(tp) is typing.Annotated:
            tp = typing.get_args(tp)[0]
        name = _arg_name(cls, f)
        if dataclasses.is_dataclass(tp):
            out += _leaves(tp, prefix + name + ".")
        else:
            out.append(_flag(prefix + name))
    return out


def short_help(command: Any, prog: str, first: Sequence[str], config_field: str = "config") -> str:
    """The short help of a command dataclass instance whose ``config_field`` is a flattened config:
    the ``first`` options (names of the command's or the config's fields) in full, the rest by group."""
    cls = type(command)
    cfg = getattr(command, config_field)
    ccls = type(cfg)
    own = {f.name: f for f in dataclasses.fields(cls) if f.name != config_field}
    conf = {f.name: f for f in dataclasses.fields(ccls)}
    desc = " ".join((cls.__doc__ or "").split())
    lines = [f"usage: {prog} [OPTIONS]", "", textwrap.fill(desc, 100), "", "options a user sets:"]
    hints_own = typing.get_type_hints(cls, include_extras=True)
    hints_conf = typing.get_type_hints(ccls, include_extras=True)
    shown = set()
    for name in list(first) + [n for n in own if n not in first and not _suppressed(hints_own[n])]:
        if name in own:
            value, tp, doc = getattr(command, name), hints_own[name], _doc(cls, name)
            flag = _flag(_arg_name(cls, own[name]))
        else:
            value, tp, doc = getattr(cfg, name), hints_conf[name], _doc(ccls, name)
            flag = _flag(_arg_name(ccls, conf[name]))
        shown.add(name)
        base = tp
        while typing.get_origin(base) is typing.Annotated:
            base = typing.get_args(base)[0]
        if base is bool:
            flag = f"{flag}, {flag[:2]}no-{flag[2:]}"
        head = f"  {flag} {_metavar(value, tp)}".rstrip()
        lines.append(head)
        body = f"{doc} ({_default(value)})" if doc else f"({_default(value)})"
        lines += _wrap(body)
    lines += ["", f"more options, by group (`{prog} {HELP_ALL}` shows each with its help and default):"]
    for title, names in sections(ccls):
        flat, nested = [], []
        for n in names:
            if n in shown or _suppressed(hints_conf[n]):
                continue
            tp = hints_conf[n]
            while typing.get_origin(tp) is typing.Annotated:
                tp = typing.get_args(tp)[0]
            if dataclasses.is_dataclass(tp):
                nested.append((_arg_name(ccls, conf[n]), tp))
            else:
                flat.append(_flag(_arg_name(ccls, conf[n])))
        if flat:
            lines.append(f"  {title} ({len(flat)}):")
            lines += _wrap(" ".join(flat))
        for name, tp in nested:
            leaves = _leaves(tp, name + ".")
            lines.append(f"  --{name}.* ({_doc(ccls, [f.name for f in conf.values() if _arg_name(ccls, f) == name][0]).split(' (')[0].rstrip('.')}; {len(leaves)}):")
            lines += _wrap(" ".join(leaves))
    return "\n".join(lines) + "\n"
