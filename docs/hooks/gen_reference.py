"""The configuration and command-line references, generated from the code.

:func:`config_entries` walks the config dataclasses (``jaxusv.config.SECTIONS`` and the
application sections, ``jaxusv.sections.SECTIONS``) and reads each field's type, default and
metadata: ``help`` (the meaning), ``choices``, ``len``, ``positive``, ``nonnegative``,
``minimum``, ``maximum``.  :func:`cli_markdown` walks the argparse parser of ``jaxusv`` and its
subparsers.  Both run at every ``mkdocs build`` (``docs/hooks/generated.py``), and
``tests/test_docs.py`` compares the entries with the keys the config parser accepts.
"""
from __future__ import annotations

import argparse
import dataclasses
import typing
from typing import NamedTuple, Optional, Union


class Entry(NamedTuple):
    """One config key of the reference."""

    section: str      # "simulation"
    key: str          # "dt"; "<coefficient>" for the vessel coefficients
    type: str         # "float", "list of 3 floats", ...
    default: str      # as TOML writes it, or "unset" with the fallback in `meaning`
    allowed: str      # choices and bounds, "" when any value of the type is accepted
    meaning: str      # the field's help text


def sections() -> dict[str, type]:
    """Section name -> dataclass, for every section a config file may hold."""
    from jaxusv import config, sections

    return {**config.SECTIONS, **sections.SECTIONS}


def toml(value) -> str:
    """A Python default as TOML writes it."""
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, float):
        short = f"{value:.6g}"
        return short if "e" in short and float(short) == value else repr(value)
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(toml(v) for v in value) + "]"
    if isinstance(value, typing.Mapping):
        return "{" + ", ".join(f"{k} = {toml(v)}" for k, v in value.items()) + "}"
    return str(value)


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _type(hint, meta) -> str:
    optional = typing.get_origin(hint) is Union and type(None) in typing.get_args(hint)
    args = [a for a in typing.get_args(hint) if a is not type(None)] if typing.get_origin(hint) is Union else [hint]
    if "len" in meta:
        text = f"list of {meta['len']} floats"
        if meta.get("choices"):
            text += " or string"
    elif meta.get("type"):
        text = meta["type"]
    elif meta.get("choices") and args and (typing.get_origin(args[0]) or args[0]) is tuple:
        text = "list of strings"
    else:
        names = {bool: "bool", int: "int", float: "float", str: "string", tuple: "list"}
        text = " or ".join(names.get(typing.get_origin(a) or a, getattr(a, "__name__", str(a))) for a in args)
    return text + (" (optional)" if optional else "")


def _allowed(meta) -> str:
    parts = []
    if meta.get("choices"):
        parts.append(", ".join(toml(c) for c in meta["choices"]))
    if meta.get("positive"):
        parts.append("> 0" + (" each" if "len" in meta else ""))
    if meta.get("nonnegative"):
        parts.append("≥ 0" + (" each" if "len" in meta else ""))
    if "minimum" in meta:
        parts.append(f"≥ {meta['minimum']}")
    if "maximum" in meta:
        m = meta["maximum"]
        parts.append("≤ 2⁶³ − 1" if m == 2**63 - 1 else f"≤ {m}")
    if meta.get("allowed"):
        parts.append(meta["allowed"])
    return "; ".join(parts)


def config_entries() -> list[Entry]:
    """Every key of every section, in the dataclasses' field order."""
    from jaxusv.model import vessel as vs
    from jaxusv.validate import key_name

    out = []
    for name, cls in sections().items():
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.name == "overrides" and name == "vessel":
                out.append(Entry(name, "<coefficient>", "float", "the preset's",
                                 "finite; <coefficient> one of " + ", ".join(vs.COEFFICIENTS),
                                 f.metadata.get("help", "")))
                continue
            meta = f.metadata
            kind = _type(hints[f.name], meta)
            allowed = _allowed(meta) or {"bool": "true, false", "float": "finite"}.get(kind.split(" ")[0], "")
            default = meta["table_default"] if "table_default" in meta else toml(_default(f))  # a sub-table parsed into another type
            out.append(Entry(name, key_name(f), kind, default, allowed, meta.get("help", "")))
    return out


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def config_markdown() -> str:
    """The reference as Markdown: one table per section."""
    out, current = [], None
    for e in config_entries():
        if e.section != current:
            current = e.section
            out += ["", f"### `[{current}]`", "", "| key | type | default | allowed | meaning |",
                    "|---|---|---|---|---|"]
        out.append(f"| `{e.section}.{e.key}` | {_cell(e.type)} | `{_cell(e.default)}` | {_cell(e.allowed)} | "
                   f"{_cell(e.meaning)} |")
    return "\n".join(out).lstrip() + "\n"


# -- command line ---------------------------------------------------------------------------

def parser() -> argparse.ArgumentParser:
    """The ``jaxusv`` argument parser, as the command line builds it."""
    from jaxusv import cli

    return cli.parser()


def _subparsers(p: argparse.ArgumentParser):
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                yield name, helps.get(name), sub


def _option_rows(p: argparse.ArgumentParser) -> list[str]:
    rows = []
    for a in p._actions:
        if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        if a.option_strings:
            names = ", ".join(a.option_strings)
            if a.nargs != 0:
                names += " " + (a.metavar if isinstance(a.metavar, str) else a.dest.upper())
        else:
            names = a.metavar if isinstance(a.metavar, str) else a.dest
        empty = a.default in (None, False, argparse.SUPPRESS) or a.default == [] or a.nargs == 0
        default = "" if empty else f"`{toml(a.default)}`"
        helptext = (a.help or "") % {"default": a.default, "prog": p.prog} if a.help and "%" in a.help else (a.help or "")
        rows.append(f"| `{_cell(names)}` | {default} | {_cell(helptext)} |")
    return rows


def cli_markdown() -> str:
    """Every subcommand of ``jaxusv``: its usage line and a table of its arguments."""
    top = parser()
    out = ["```text", top.format_usage().strip(), "```", ""]
    if top.description:
        out += [top.description.strip(), ""]
    out += ["| argument | default | meaning |", "|---|---|---|", *_option_rows(top), ""]
    for name, helptext, sub in _subparsers(top):
        out += [f"### `jaxusv {name}`", ""]
        if helptext:
            out += [helptext[0].upper() + helptext[1:] + ("" if helptext.endswith(".") else "."), ""]
        out += ["```text", sub.format_usage().strip(), "```", ""]
        rows = _option_rows(sub)
        if rows:
            out += ["| argument | default | meaning |", "|---|---|---|", *rows, ""]
    return "\n".join(out)


GENERATORS = {"config": config_markdown, "cli": cli_markdown}


def missing_help() -> list[str]:
    """The keys whose dataclass field carries no ``help`` text."""
    return [f"{e.section}.{e.key}" for e in config_entries() if not e.meaning]


def main(argv: Optional[list] = None) -> int:
    """``python docs/hooks/gen_reference.py config|cli``: print one reference (for a look)."""
    import sys

    argv = sys.argv[1:] if argv is None else argv
    print(GENERATORS[argv[0] if argv else "config"]())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
