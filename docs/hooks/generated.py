"""mkdocs hooks: the pages that are generated at build time, so none of them can go stale.

- ``examples/<notebook>.md``: each jupytext percent notebook of ``notebooks/`` rendered as
  Markdown (text cells as they are, code cells as fenced Python; nothing is executed);
- ``changelog.md``: the repository's ``CHANGELOG.md`` (its ``docs/`` links made relative to the site);
- in any page, a line ``<!-- generated: NAME -->`` is replaced by the reference that
  ``docs/hooks/reference.py`` builds from the code (``config``, ``cli``).
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS = ROOT / "notebooks"
MARKER = re.compile(r"^<!-- generated: ([a-z_]+) -->$", re.MULTILINE)

if str(ROOT) not in sys.path:  # the checkout's jaxusv, not an installed one
    sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import reference  # noqa: E402  (the hooks folder is not a package)


def notebook_markdown(path: Path) -> str:
    """A percent-format notebook as Markdown: markdown cells verbatim, code cells fenced."""
    import jupytext

    nb = jupytext.read(path, fmt="py:percent")
    parts = []
    for cell in nb.cells:
        src = cell.source.strip("\n")
        if not src:
            continue
        parts.append(src if cell.cell_type == "markdown" else f"```python\n{src}\n```")
    source = path.relative_to(ROOT).as_posix()
    parts.append(f'!!! note "Source"\n    Rendered from `{source}` without outputs; run it with '
                 f"`python {source}` or open it in Jupyter through jupytext.")
    return "\n\n".join(parts) + "\n"


def on_files(files, config):
    for path in sorted(NOTEBOOKS.glob("[0-9][0-9]_*.py")):
        files.append(File.generated(config, f"examples/{path.stem}.md", content=notebook_markdown(path)))
    changelog = (ROOT / "CHANGELOG.md").read_text().replace("](docs/", "](")  # links from the docs root
    files.append(File.generated(config, "changelog.md", content=changelog))
    return files


def on_page_markdown(markdown, page, config, files):
    def fill(match):
        return reference.GENERATORS[match.group(1)]()
    return MARKER.sub(fill, markdown)
