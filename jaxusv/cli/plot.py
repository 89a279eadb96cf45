"""``jaxusv plot DIR``: :func:`jaxusv.plots.plot` of a run directory, the files it writes listed."""
from __future__ import annotations

from ..montecarlo.plots import FORMATS
from ..plots import plot


def add_arguments(p) -> None:
    p.add_argument("dir", help="a run directory of jaxusv simulate, montecarlo (merged) or tune")
    p.add_argument("--out", help="where to write the figures (default: DIR/plots)")
    p.add_argument("--format", default="png", choices=FORMATS,
                   help="png (150 dpi, the default), pdf or svg")
    p.add_argument("--quiet", action="store_true", help="do not list the files written")


def cmd_plot(args) -> int:
    files = plot(args.dir, args.out, args.format)
    if not args.quiet:
        print("\n".join(str(f) for f in files))
    return 0
