"""Read the printed results table back (``agents.experiments.report.format_table``), to check its figures."""

from __future__ import annotations

from dataclasses import dataclass

from agents.experiments.paper import PAPER

NAME_WIDTH = 30  #: the method column of format_table
HALF_ULP = 5e-4 + 1e-9  #: rounding to the table's three decimals


@dataclass
class Row:
    """One printed row: what a reader of the table sees."""

    value: float
    se2: float
    score: float | None
    defer: float | None
    paper: tuple[float, float] | None
    paper_defer: float | None
    seeds: int
    params: str
    identifiable: float | None = None


def _num(token: str) -> float | None:
    return None if token in ("—", "N/A") else float(token)


def parse_table(text: str) -> dict[str, Row]:
    """The rows of the first table in ``text`` (title, header, rule, rows up to a blank line)."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("method ")) + 2
    assert set(lines[start - 1]) == {"-"}, "the header is followed by a rule"
    rows: dict[str, Row] = {}
    for line in lines[start:]:
        if not line.strip() or line.startswith(("==", "ident.:")):
            break
        name, rest = line[:NAME_WIDTH].strip(), line[NAME_WIDTH:].split()
        value, pm, se2, score, defer, ident, *rest = rest
        assert pm == "±", line
        if rest[0] == "—":
            paper, rest = None, rest[1:]
        else:
            assert rest[1] == "±", line
            paper, rest = (float(rest[0]), float(rest[2])), rest[3:]
        paper_defer, seeds, *params = rest
        rows[name] = Row(
            float(value),
            float(se2),
            _num(score),
            _num(defer),
            paper,
            _num(paper_defer),
            int(seeds),
            " ".join(params),
            _num(ident),
        )
    return rows


def assert_row(row: Row, value: float, se2: float, defer: float | None, score: float | None = None) -> None:
    """The printed figures are the given ones, to the table's three decimals."""
    for printed, true in ((row.value, value), (row.se2, se2), (row.defer, defer), (row.score, score)):
        if true is None:
            assert printed is None
        else:
            assert printed is not None and abs(printed - true) <= HALF_ULP, (printed, true)


def assert_paper_columns(rows: dict[str, Row], paper_key: str) -> None:
    """Each printed row's paper columns are the paper's numbers for that method (and env)."""
    paper = PAPER[paper_key]
    for name, row in rows.items():
        if name not in paper:  # a row the paper has no number for (e.g. "Augmented-MDP (expert known)")
            assert row.paper is None and row.paper_defer is None, name
            continue
        value, se2, defer = paper[name]
        assert row.paper == (round(value, 3), round(se2, 3)), name
        assert row.paper_defer == (None if defer is None else round(defer, 3)), name


def params_text(params: dict[str, float]) -> str:
    """The "best params" cell of a grid point, as a reader should see it."""
    return ", ".join(f"{k}={v:g}" for k, v in params.items()) or "—"
