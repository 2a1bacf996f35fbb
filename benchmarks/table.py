"""What every benchmark ends with: a markdown table on stdout and, with --json FILE, its records."""
from __future__ import annotations

import json
import os
from typing import Iterable, Sequence


def print_table(head: Sequence[str], rows: Iterable[Sequence[object]]) -> None:
    """A markdown table: the header, the rule, then one line per row of already formatted cells."""
    print(" | ".join(head))
    print(" | ".join("---" for _ in head))
    for cells in rows:
        print(" | ".join(str(c) for c in cells))


def write_json(path: str | None, records) -> None:
    """Write `records` to `path` (its folder made if needed); nothing when path is None."""
    if not path:
        return
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    with open(path, "w") as fh:
        json.dump(records, fh, indent=1)
