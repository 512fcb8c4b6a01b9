"""The results store of a sweep: an append-only JSON-lines file that survives a kill.

Each finished task appends all of its rows in one write, each row carrying its task key
and the task's row count. On start a sweep reads the file, drops a torn last line and
the rows of any task that is not complete (rewriting the file atomically), and runs only
the missing tasks, so a killed sweep resumes with nothing lost and nothing duplicated.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

RESULTS_FORMAT_VERSION = 1


def load_results(path: str | os.PathLike, *, repair: bool = False) -> list[dict[str, Any]]:
    """Rows of complete tasks in a results file (missing file: no rows).

    Args:
        path: The JSON-lines file.
        repair: Rewrite the file without a torn last line and without the rows of
            incomplete tasks (what a resuming sweep does).

    Raises:
        ValueError: for a line in the middle of the file that is not valid JSON, or a
            row of another format version.
    """
    path = Path(path)
    if not path.exists():
        return []
    lines = path.read_text().split("\n")
    torn = lines[-1] != ""  # a final line without its newline was cut off mid-write
    rows = []
    for i, line in enumerate(lines[:-1]):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}:{i + 1} is not valid JSON ({err}); the results file is corrupt") from err
        if row.get("format_version") != RESULTS_FORMAT_VERSION:
            raise ValueError(f"{path}:{i + 1} has format version {row.get('format_version')!r}")
        rows.append(row)
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["task"]] = counts.get(r["task"], 0) + 1
    complete = [r for r in rows if counts[r["task"]] == r["n_rows"]]
    if repair and (torn or len(complete) != len(rows)):
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in complete))
        os.replace(tmp, path)
    return complete


def append_results(path: str | os.PathLike, rows: list[dict[str, Any]]) -> None:
    """Append one task's rows in one write, flushed to disk."""
    with open(path, "a") as fh:
        fh.write("".join(json.dumps(r) + "\n" for r in rows))
        fh.flush()
        os.fsync(fh.fileno())
