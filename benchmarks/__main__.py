"""``python -m benchmarks [options]`` from the repository root (the command line's set-up:
the XLA options, float64 and one CPU device per core; see :mod:`benchmarks.cli`)."""
from .cli import main

raise SystemExit(main())
