"""Rewriting one table of a card file, TOML-aware and atomically.

``optimal --write`` replaces a card's ``[reference]`` table and leaves every other byte of
the file as it was (comments, layout). The table is found by scanning the file's lines as
TOML does (a ``[reference]`` inside a multi-line string, a description for instance, is
text, not a header), and the result is checked by parsing it: every other table must read
back unchanged and ``[reference]`` must read back as the new table. Files are written to a
temporary name and moved into place only when everything is ready, so a failure leaves
the card and its trajectory file as they were.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["replace_table", "write_atomically"]

_HEADER = re.compile(r"^\s*\[\s*([A-Za-z0-9_.\"' -]+?)\s*\]\s*(#.*)?$")
_ARRAY_HEADER = re.compile(r"^\s*\[\[")


def _table_spans(lines: list[str]) -> list[tuple[str, int]]:
    """``(header name, line index)`` of each table header outside multi-line strings."""
    spans, delimiter = [], None
    for i, line in enumerate(lines):
        if delimiter is not None:
            if line.count(delimiter) % 2 == 1:
                delimiter = None
            continue
        code = line.split("#", 1)[0] if '"' not in line and "'" not in line else line
        for quote in ('"""', "'''"):
            if code.count(quote) % 2 == 1:
                delimiter = quote
                break
        if delimiter is not None:
            continue
        if _ARRAY_HEADER.match(line):
            spans.append(("[[array]]", i))
            continue
        match = _HEADER.match(line)
        if match:
            spans.append((match.group(1).strip().strip("\"'"), i))
    return spans


def replace_table(text: str, name: str, table_text: str, expected: dict[str, Any]) -> str:
    """``text`` with its top-level table ``[name]`` (up to the next header) replaced by
    ``table_text``; ``ValueError`` if there is no such table or the result does not read
    back as ``expected`` there with every other table unchanged."""
    lines = text.splitlines(keepends=True)
    spans = _table_spans(lines)
    starts = [i for header, i in spans if header == name]
    if len(starts) != 1:
        raise ValueError(f"expected one [{name}] table, found {len(starts)}")
    start = starts[0]
    end = next((i for _, i in spans if i > start), len(lines))
    body = table_text if table_text.endswith("\n") else table_text + "\n"
    if end < len(lines):
        body += "\n"
    new = "".join(lines[:start]) + body + "".join(lines[end:])
    old_data, new_data = tomllib.loads(text), tomllib.loads(new)
    if new_data.get(name) != expected:
        raise ValueError(f"the rewritten [{name}] table does not read back as computed")
    old_data.pop(name, None)
    new_data.pop(name, None)
    if old_data != new_data:
        raise ValueError(f"rewriting [{name}] would change other tables")
    return new


def write_atomically(path: Path, data: bytes) -> Path:
    """Write ``data`` to a temporary file beside ``path`` (not yet moved; returns it)."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    return tmp
