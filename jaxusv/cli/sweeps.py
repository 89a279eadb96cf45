"""``jaxusv sweeps [NAME]``: the example run definitions shipped with jaxusv, or one of them as TOML."""
from __future__ import annotations

from .. import examples
from ..validate import ConfigError


def add_arguments(p) -> None:
    p.add_argument("name", nargs="?", help="print this example's TOML (to copy and edit) instead of the list")


def cmd_sweeps(args) -> int:
    if args.name:
        print(examples.path(args.name).read_text(), end="")
        return 0
    where = examples.folder()
    if where is None:
        raise ConfigError("sweeps: no shipped examples found (the jaxusv.sweeps data package is missing)",
                          key="sweeps")
    width = max(len(n) for n in examples.names())
    for name in examples.names():
        print(f"{name:<{width}}  {examples.description(where / f'{name}{examples.SUFFIX}')}")
    example = "paper_waves" if "paper_waves" in examples.names() else examples.names()[0]
    print(f"(in {where}; run one by name, e.g. jaxusv simulate {example} --out out)")
    return 0
