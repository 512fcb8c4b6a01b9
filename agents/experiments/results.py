"""The results store of a sweep: an append-only JSON-lines file that survives a kill.

Each finished task appends all of its rows in one write. Every row carries its task key
(``env|seed|method``), the hash of the task's full configuration (``config_hash``), its
index in the task and the task's row count; the task's last row (``stage: "final"``) also
holds the configuration itself, so that a later sweep can say which field differs. On
start a sweep reads the file, drops a torn last line and the rows of any task that is not
complete (rewriting the file atomically), and runs only the missing tasks, so a killed
sweep resumes with nothing lost and nothing duplicated.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

#: Version 2 added ``config_hash``, ``index`` and the final row's ``config``; version 3
#: the reported rows' per-episode ``returns`` (paired differences) and ``"paper"`` rows
#: (a method at the paper's own best parameters).
RESULTS_FORMAT_VERSION = 3

#: The fields every row has, with their JSON types (a JSON number may be an int or a float).
ROW_FIELDS: dict[str, type | tuple[type, ...]] = {
    "task": str,
    "config_hash": str,
    "index": int,
    "n_rows": int,
    "env": str,
    "seed": int,
    "method": str,
    "stage": str,
    "params": dict,
    "value_mean": (int, float),
    "value_se2": (int, float),
    "defer_frequency": (int, float),
    "n_episodes": int,
}


def config_hash(config: dict[str, Any]) -> str:
    """The identity of a task: a hash of its JSON-ready configuration (key order does not matter)."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def config_diff(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    """The fields (dotted for nested ones) where two configurations differ, each with both values."""
    out = []
    for k in sorted(old.keys() | new.keys()):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_diff(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k} is {a!r} there, {b!r} now")
    return out


def load_results(path: str | os.PathLike, *, repair: bool = False) -> list[dict[str, Any]]:
    """Rows of complete tasks in a results file (missing file: no rows), each task once.

    A complete task that appears twice (two sweeps on one file, concatenated files)
    counts once: the second copy of each row is dropped.

    Args:
        path: The JSON-lines file.
        repair: Rewrite the file without a torn last line, the rows of incomplete tasks
            and second copies (what a resuming sweep does).

    Raises:
        ValueError: naming the line, for a line in the middle of the file that is not
            valid JSON, that is JSON but not a result row, or a row of another format
            version; naming the task, for a task whose copies disagree or one held with
            two configurations.
    """
    path = Path(path)
    if not path.exists():
        return []
    lines = path.read_text().split("\n")
    torn = lines[-1] != ""  # a final line without its newline was cut off mid-write
    n_lines = 0
    # (task, config_hash) -> {index: (line number, row)}, in file order
    groups: dict[tuple[str, str], dict[int, tuple[int, dict[str, Any]]]] = {}
    for i, line in enumerate(lines[:-1]):
        if not line.strip():
            continue
        n_lines += 1
        where = f"{path}:{i + 1}"
        try:
            row = json.loads(line)
        except (json.JSONDecodeError, RecursionError) as err:
            raise ValueError(f"{where} is not valid JSON ({err}); the results file is corrupt") from err
        _check_row(row, where)
        group = groups.setdefault((row["task"], row["config_hash"]), {})
        first = group.get(row["index"])
        if first is None:
            group[row["index"]] = (i + 1, row)
        elif json.dumps(first[1], sort_keys=True) != json.dumps(row, sort_keys=True):
            raise ValueError(
                f"{where} repeats row {row['index']} of task {row['task']} (first at line {first[0]}) with other "
                "values: the file holds two runs of one configuration that disagree; keep one of them"
            )
    complete = {key: group for key, group in groups.items() if len(group) == _n_rows(path, group)}
    _check_one_config_per_task(path, complete)
    rows = sorted((r for group in complete.values() for r in group.values()), key=lambda lr: lr[0])
    out = [r for _, r in rows]
    if repair and (torn or len(out) != n_lines):
        write_results(path, out)
    return out


def _check_row(row: Any, where: str) -> None:
    """Raise a ValueError naming ``where`` unless ``row`` is a result row of this format."""
    if not isinstance(row, dict):
        raise ValueError(f"{where} is not a result row: a JSON {type(row).__name__}, not an object")
    version = row.get("format_version")
    if "format_version" not in row:
        raise ValueError(f"{where} is not a result row: it has no 'format_version'")
    if type(version) is not int or version != RESULTS_FORMAT_VERSION:
        old = type(version) is int and version == 1  # not True, which equals 1
        hint = " (rows without a configuration hash, from sltd 0.1)" if old else ""
        raise ValueError(
            f"{where} has format version {version!r}{hint}; this sltd reads version {RESULTS_FORMAT_VERSION} "
            "only: move the file away or write to another results file"
        )
    for name, kind in ROW_FIELDS.items():
        if name not in row:
            raise ValueError(f"{where} is not a result row: it has no {name!r}")
        value = row[name]
        if isinstance(value, bool) or not isinstance(value, kind):  # JSON true is no number
            raise ValueError(f"{where} is not a result row: {name!r} is {value!r}")
    exact = row.get("exact")
    if exact is not None and not (
        isinstance(exact, dict) and all(_number(exact.get(k)) for k in ("value", "defer_frequency"))
    ):
        raise ValueError(f"{where} is not a result row: 'exact' is {exact!r}, not null or a value and a frequency")
    if row["stage"] not in ("screen", "paper", "final"):
        raise ValueError(f"{where} is not a result row: 'stage' is {row['stage']!r}, not 'screen', 'paper' or 'final'")
    if not 0 <= row["index"] < row["n_rows"]:
        raise ValueError(f"{where} is not a result row: 'index' {row['index']} is outside 0..n_rows-1")
    if (row["stage"] == "final") != (row["index"] == row["n_rows"] - 1):  # a task's last row is its final one
        raise ValueError(f"{where} is not a result row: stage {row['stage']!r} at index {row['index']}")
    if row["stage"] == "final":
        cfg = row.get("config")
        if not isinstance(cfg, dict) or config_hash(cfg) != row["config_hash"]:
            raise ValueError(f"{where} is not a result row: its 'config' does not match its 'config_hash'")


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _n_rows(path: Path, group: dict[int, tuple[int, dict[str, Any]]]) -> int:
    counts = {r["n_rows"] for _, r in group.values()}
    if len(counts) > 1:
        line, row = max(group.values(), key=lambda lr: lr[0])
        raise ValueError(f"{path}:{line}: the rows of task {row['task']} disagree on its row count {sorted(counts)}")
    return counts.pop()


def _check_one_config_per_task(path: Path, complete: dict[tuple[str, str], dict]) -> None:
    """Refuse a file that holds one task, complete, under two configurations: which is the result?"""
    seen: dict[str, dict[str, Any]] = {}
    for (task, _), group in complete.items():
        line, final = next(lr for lr in group.values() if lr[1]["stage"] == "final")
        if task in seen:
            first_line, first = seen[task]["line"], seen[task]["row"]
            diff = "; ".join(config_diff(first["config"], final["config"]))
            raise ValueError(
                f"{path} holds task {task} twice with different configurations (final rows at lines {first_line} "
                f"and {line}: {diff}); keep one of them"
            )
        seen[task] = {"line": line, "row": final}


def write_results(path: str | os.PathLike, rows: list[dict[str, Any]]) -> None:
    """Replace the file's rows with ``rows``, atomically (a kill leaves the old file or the new one)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    os.replace(tmp, path)


def append_results(path: str | os.PathLike, rows: list[dict[str, Any]]) -> None:
    """Append one task's rows in one write, flushed to disk."""
    with open(path, "a") as fh:
        fh.write("".join(json.dumps(r) + "\n" for r in rows))
        fh.flush()
        os.fsync(fh.fileno())
