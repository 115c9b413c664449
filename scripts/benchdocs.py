"""Writes one benchmark script's section of docs/benchmarks.md (between its markers)."""

from __future__ import annotations

import re
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parent.parent / "docs" / "benchmarks.md"
HEADER = "# Benchmarks\n\nEvery figure here is printed by a script in `scripts/` (`make bench` runs them all); rerun it to check.\n"


def write_section(name: str, title: str, body: str, path: Path = BENCHMARKS) -> None:
    """Replace the section `name` (or append it), keeping every other section as it is."""
    text = path.read_text() if path.exists() else HEADER
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    section = f"{start}\n## {title}\n\n{body}\n{end}"
    if start in text:
        text = re.sub(re.escape(start) + ".*?" + re.escape(end), lambda _: section, text, flags=re.S)
    else:
        text = text.rstrip() + "\n\n" + section + "\n"
    path.write_text(text)
    print(f"wrote the {name} section of {path}")
