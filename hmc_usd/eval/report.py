"""BENCHMARKS.md upkeep: every benchmark rewrites only its own ``## Title`` section."""

from __future__ import annotations

import os
import re
from pathlib import Path


def replace_section(path, title: str, text: str) -> None:
    """Replace (or append) the ``## {title}`` section of a markdown file, keeping the rest.

    ``text`` is the section's body, with or without its ``## {title}`` heading;
    the section runs to the next level-2 heading (its ``###`` subsections
    belong to it).  The file is replaced atomically.
    """
    path = Path(path)
    heading = f"## {title}"
    body = text.strip("\n")
    if not body.startswith(heading):
        body = heading + "\n\n" + body
    old = path.read_text() if path.exists() else "# Benchmarks\n"
    pattern = re.compile(rf"^{re.escape(heading)}[ \t]*\n.*?(?=^## |\Z)", re.S | re.M)
    if pattern.search(old):
        new = pattern.sub(lambda _m: body + "\n\n", old, count=1)
    else:
        new = old.rstrip("\n") + "\n\n" + body + "\n"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(new.rstrip("\n") + "\n")
    tmp.replace(path)
