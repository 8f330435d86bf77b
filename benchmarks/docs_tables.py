"""Rewrite the RL tables of ``docs/results.md`` from ``python -m benchmarks.reproduce --report``.

The tables follow the lines marked "*Generated* by `python -m benchmarks.reproduce --report`"; each such
table (its consecutive lines starting with ``|``) is replaced, in order, by the report's next table.

    python -m benchmarks.docs_tables            # rewrite docs/results.md
    python -m benchmarks.docs_tables --check    # exit 1 if the docs' tables differ from the report
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
from pathlib import Path

from benchmarks import reproduce

DOCS = Path(__file__).resolve().parent.parent / "docs" / "results.md"
MARKER = "*Generated* by `python -m benchmarks.reproduce --report`"


def tables(lines: list[str]) -> list[list[str]]:
    """The blocks of consecutive lines starting with ``|``."""
    out: list[list[str]] = []
    block: list[str] = []
    for line in [*lines, ""]:
        if line.startswith("|"):
            block.append(line)
        elif block:
            out.append(block)
            block = []
    return out


def rewrite(doc: list[str], new_tables: list[list[str]]) -> list[str]:
    """``doc`` with the table after each marker replaced by the next of ``new_tables`` (a marker followed by
    a code block, not a table, is left as it is)."""
    out, pending, i = [], list(new_tables), 0
    while i < len(doc):
        line = doc[i]
        out.append(line)
        i += 1
        if line.startswith(MARKER) and pending:
            j = i
            while j < len(doc) and not doc[j].startswith(("|", "```", "#")):  # the marker's own lines
                j += 1
            if j == len(doc) or not doc[j].startswith("|"):
                continue
            out.extend(doc[i:j])
            i = j
            while i < len(doc) and doc[i].startswith("|"):  # the old table
                i += 1
            out.extend(pending.pop(0))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args()
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        sys.argv = ["reproduce", "--report"]
        reproduce.main()
    doc = DOCS.read_text().split("\n")
    new = rewrite(doc, tables(buffer.getvalue().split("\n")))
    if args.check:
        sys.exit(int(new != doc))
    DOCS.write_text("\n".join(new))


if __name__ == "__main__":
    main()
