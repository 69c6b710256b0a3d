"""Griffe extension for the API reference: the docstrings' Sphinx roles (``:func:`x```, ``:class:`~a.B```,
``:mod:`m```, ...) rendered as code (``x``, ``B``, ``m``) instead of as literal text.

The docstrings keep Sphinx's notation, which editors and ``help()`` readers know; this only changes how
mkdocstrings displays it."""

from __future__ import annotations

import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(?:func|class|mod|meth|attr|data|obj|exc|const):`(~?)([^`<]+?)(?:\s*<[^>]*>)?`")


def strip_roles(text: str) -> str:
    """``:func:`wme.api.train``` -> ```wme.api.train```; ``:class:`~a.B``` -> ```B```."""
    def one(m: re.Match) -> str:
        target = m.group(2).strip()
        return f"`{target.rsplit('.', 1)[-1] if m.group(1) else target}`"
    return ROLE.sub(one, text)


class SphinxRoles(griffe.Extension):
    def on_instance(self, *, node: Any, obj: griffe.Object, agent: Any, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = strip_roles(obj.docstring.value)
