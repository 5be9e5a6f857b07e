"""A Griffe extension for the API reference: the package's docstrings are numpydoc, whose
cross-references are Sphinx roles (``:func:`simulate```, ``:class:`~rehab_ilc.io.config.Config```);
mkdocstrings renders Markdown, where a role would show literally. Each role becomes an
autorefs reference to the object it names, resolved as Sphinx resolves it (a full path; a path
relative to the module with a leading dot; otherwise a name of the docstring's own module or
class, or one it imports): a link where the reference renders that object, its name as code
elsewhere. ``~`` shows the last part of the name only, as in Sphinx.
"""

from __future__ import annotations

import html
import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(?P<kind>class|func|meth|mod|data|attr|obj|exc|const):`(?P<target>[^`]+)`")


def _scope(obj: griffe.Object) -> list[griffe.Object]:
    """Where a bare name in ``obj``'s docstring is looked up: ``obj`` itself, its class, its module."""
    chain, o = [], obj
    while o is not None:
        chain.append(o)
        o = o.parent
    return chain


def _resolve(target: str, obj: griffe.Object, package: griffe.Module) -> str | None:
    """The full path of the object ``target`` names in ``obj``'s docstring, or None."""
    if target.startswith("."):
        module = obj if obj.is_module else obj.module
        base = module.path if module.is_init_module else module.path.rsplit(".", 1)[0]
        return f"{base}.{target.lstrip('.')}"
    if "." in target and target.split(".", 1)[0] == package.name:
        return target
    head, _, rest = target.partition(".")
    for scope in _scope(obj):
        member = scope.members.get(head) if hasattr(scope, "members") else None
        if member is None:
            continue
        path = member.target_path if member.is_alias else member.path
        return f"{path}.{rest}" if rest else path
    return target if "." in target else None


def convert(text: str, obj: griffe.Object, package: griffe.Module) -> str:
    """``text`` with each Sphinx role replaced by an optional autorefs reference."""

    def replace(match: re.Match) -> str:
        target = match["target"].strip()
        short = target.startswith("~")
        target = target.lstrip("~")
        if "<" in target and target.endswith(">"):  # :func:`title <target>`
            title, target = (part.strip() for part in target[:-1].split("<", 1))
        else:
            title = target.rsplit(".", 1)[-1] if short else target.lstrip(".")
        if match["kind"] in ("func", "meth") and not title.endswith(")"):
            title += "()"
        code = f"<code>{html.escape(title)}</code>"
        path = _resolve(target, obj, package)
        if path is None:
            return code
        return f'<autoref identifier="{html.escape(path)}" optional>{code}</autoref>'

    return ROLE.sub(replace, text)


class SphinxRoles(griffe.Extension):
    """Rewrite the roles of every docstring of the package, once it is loaded."""

    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        seen: set[int] = set()

        def visit(obj: griffe.Object) -> None:
            if id(obj) in seen:
                return
            seen.add(id(obj))
            if obj.docstring is not None:
                obj.docstring.value = convert(obj.docstring.value, obj, pkg)
            for member in obj.members.values():
                if not member.is_alias:
                    visit(member)

        visit(pkg)
