"""A Griffe extension for the API reference: the docstrings' Sphinx roles as Markdown code.

The docstrings write ``:func:`simulate``` and ``:class:`~jaxusv.model.control.Gains```
(reStructuredText); mkdocstrings renders Markdown, so each role becomes inline code of its
target (the last component when the target starts with ``~``).
"""
from __future__ import annotations

import re

from griffe import Extension

ROLE = re.compile(r":(?:py:)?(?:func|class|mod|meth|data|attr|exc|obj|const):`(~?)([^`]+)`")


def markdown_roles(text: str) -> str:
    def code(m):
        target = m.group(2)
        return f"`{target.rsplit('.', 1)[-1] if m.group(1) else target}`"
    return ROLE.sub(code, text)


class SphinxRoles(Extension):
    """Rewrite the roles of every docstring Griffe loads."""

    def on_instance(self, *, obj, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = markdown_roles(obj.docstring.value)
