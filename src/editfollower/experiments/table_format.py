"""Tables as data and as text: the :class:`Table` type (columns, blocks of rows, cells of mean and sd over seeds)
and its Markdown, CSV and LaTeX, and :class:`TextTable` (cells already formatted as text: the controllability
summary, the report's counts and versions) with its Markdown. :mod:`editfollower.experiments.tables` builds the
benchmark's
tables from run records; the report renders the same objects as HTML (:mod:`editfollower.experiments.
report_render`).

Each cell prints as the mean +- sample standard deviation over split seeds (the mean alone with one seed); the best
mean of each block and column is in bold (lower is better for errors, higher for correlations), when the block has
at least two values to compare. ``/`` marks a figure that does not apply, ``-`` one that could not be computed.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from editfollower.core.files import atomic_write

NOT_APPLICABLE = "/"
MISSING = "-"


@dataclass(frozen=True)
class Column:
    """A table column: the record key its values come from, its title, and which way is better.

    ``better`` is ``"lower"``, ``"higher"`` or None (no bold: a time gap is neither better long nor short).
    """

    key: str
    title: str
    better: str | None = None

    def __post_init__(self) -> None:
        if self.better not in (None, "lower", "higher"):
            raise ValueError(f"Column.better must be 'lower', 'higher' or None, got {self.better!r}")


@dataclass(frozen=True)
class Cell:
    """Mean and sample standard deviation (ddof 1; NaN for one value) of the finite values over seeds."""

    mean: float
    sd: float
    n: int

    @classmethod
    def of(cls, values: Iterable[float | None]) -> Cell:
        """Summary of ``values``; None and NaN (a figure that could not be computed) are left out."""
        finite = np.array([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
        if finite.size == 0:
            return cls(float("nan"), float("nan"), 0)
        sd = float(finite.std(ddof=1)) if finite.size > 1 else float("nan")
        return cls(float(finite.mean()), sd, int(finite.size))


@dataclass(frozen=True)
class Row:
    """One table row: its label and a cell per column key (None: the figure does not apply)."""

    label: str
    cells: Mapping[str, Cell | None]


@dataclass(frozen=True)
class Block:
    """A titled group of rows; the best values are marked within a block."""

    title: str
    rows: Sequence[Row]


@dataclass(frozen=True)
class Table:
    """Columns, blocks, a caption, and notes printed under the Markdown table."""

    caption: str
    columns: Sequence[Column]
    blocks: Sequence[Block]
    notes: Sequence[str] = field(default_factory=tuple)


@dataclass(frozen=True)
class TextTable:
    """A table of cells already formatted as text.

    ``align`` holds per column ``"left"``, ``"right"`` or None (the default for a column not listed: the report's
    HTML right-aligns the cells that are numbers); the rows of ``strong_rows`` (indices into ``rows``) are printed
    in bold.
    """

    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    align: tuple[str | None, ...] = ()
    strong_rows: frozenset[int] = frozenset()

    def __post_init__(self) -> None:
        if any(a not in (None, "left", "right") for a in self.align):
            raise ValueError(f"TextTable.align holds 'left', 'right' or None, got {self.align!r}")

    def alignment(self, column: int) -> str | None:
        """The alignment of column ``column`` (None where ``align`` does not say)."""
        return self.align[column] if column < len(self.align) else None


def format_number(x: float, digits: int = 3) -> str:
    """``digits`` significant digits, without exponent for ordinary magnitudes (``12.3``, ``0.0123``, ``1234``)."""
    if not math.isfinite(x):
        return MISSING
    if x != 0 and (abs(x) >= 1e5 or abs(x) < 1e-4):
        return f"{x:.{digits - 1}e}"
    if abs(x) >= 10**digits:
        return f"{x:.0f}"
    return f"{x:.{digits}g}"


def best_rows(table: Table) -> dict[tuple[int, str], set[int]]:
    """(block index, column key) -> indices of the rows holding that block's best mean of that column.

    Only columns with a ``better`` direction, and only blocks with at least two finite values in the column;
    tied rows are all best.
    """
    best: dict[tuple[int, str], set[int]] = {}
    for b, block in enumerate(table.blocks):
        for column in table.columns:
            if column.better is None:
                continue
            values = {
                r: cell.mean
                for r, row in enumerate(block.rows)
                if (cell := row.cells.get(column.key)) is not None and math.isfinite(cell.mean)
            }
            if len(values) < 2:
                continue
            target = min(values.values()) if column.better == "lower" else max(values.values())
            best[(b, column.key)] = {r for r, v in values.items() if v == target}
    return best


def cell_text(cell: Cell | None, plus_minus: str) -> str:
    """A cell as the tables print it: ``mean<plus_minus>sd`` (the sd only over several seeds), ``/`` for a figure
    that does not apply (None), ``-`` for one that could not be computed."""
    if cell is None:
        return NOT_APPLICABLE
    if cell.n == 0:
        return MISSING
    text = format_number(cell.mean)
    if cell.n > 1 and math.isfinite(cell.sd):
        text += f"{plus_minus}{format_number(cell.sd, 2)}"
    return text


def to_markdown(table: Table) -> str:
    """The table as GitHub Markdown: a row per block title (in italics), best values in ``**bold**``."""
    best = best_rows(table)
    header = ["Model", *(c.title for c in table.columns)]
    lines = [f"**{table.caption}**", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for b, block in enumerate(table.blocks):
        lines.append(f"| *{block.title}* |" + " |" * len(table.columns))
        for r, row in enumerate(block.rows):
            cells = []
            for column in table.columns:
                text = cell_text(row.cells.get(column.key), " ± ")
                cells.append(f"**{text}**" if r in best.get((b, column.key), ()) else text)
            lines.append("| " + " | ".join([row.label, *cells]) + " |")
    if table.notes:
        lines.append("")
        lines.extend(f"- {note}" for note in table.notes)
    return "\n".join(lines) + "\n"


def text_table_markdown(table: TextTable) -> str:
    """The table as a GitHub pipe table (``|`` in a cell escaped, bold rows in ``**bold**``), without a final
    newline."""
    marks = {None: "---", "left": ":---", "right": "---:"}

    def line(cells: Iterable[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    rows = [[f"**{c}**" if i in table.strong_rows and c else c for c in row] for i, row in enumerate(table.rows)]
    separator = "|" + "|".join(marks[table.alignment(j)] for j in range(len(table.header))) + "|"
    return "\n".join([line(table.header), separator, *map(line, rows)])


def to_csv(table: Table) -> str:
    """The table as CSV: ``block, model``, then per column its mean and ``<title> sd``, then ``seeds`` (the
    most values behind any cell of the row) and ``best`` (the titles of the columns where the row is best in its
    block, ``;``-separated). Cells that do not apply or could not be computed are empty."""
    best = best_rows(table)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    header = ["block", "model"]
    for column in table.columns:
        header += [column.title, f"{column.title} sd"]
    writer.writerow([*header, "seeds", "best"])
    for b, block in enumerate(table.blocks):
        for r, row in enumerate(block.rows):
            values: list[Any] = [block.title, row.label]
            seeds = 0
            for column in table.columns:
                cell = row.cells.get(column.key)
                if cell is None or cell.n == 0:
                    values += ["", ""]
                    continue
                seeds = max(seeds, cell.n)
                values += [repr(cell.mean), repr(cell.sd) if math.isfinite(cell.sd) else ""]
            marks = [c.title for c in table.columns if r in best.get((b, c.key), ())]
            writer.writerow([*values, seeds, ";".join(marks)])
    return buffer.getvalue()


def latex_escape(text: str) -> str:
    """``text`` with LaTeX's special characters escaped."""
    replacements = {
        "\\": r"\textbackslash{}",
        "&": r"\&",
        "%": r"\%",
        "$": r"\$",
        "#": r"\#",
        "_": r"\_",
        "{": r"\{",
        "}": r"\}",
        "~": r"\textasciitilde{}",
        "^": r"\^{}",
        "±": r"$\pm$",
    }
    return "".join(replacements.get(ch, ch) for ch in text)


def to_latex(table: Table, label: str | None = None) -> str:
    """The table as a LaTeX ``table`` with a booktabs ``tabular`` (needs ``\\usepackage{booktabs}``): a
    ``\\multicolumn`` italic row per block, best values in ``\\textbf``, ``$\\pm$`` between mean and sd."""
    best = best_rows(table)
    n = len(table.columns) + 1
    lines = [
        r"\begin{table}[t]",
        r"\centering",
        rf"\caption{{{latex_escape(table.caption)}}}",
    ]
    if label:
        lines.append(rf"\label{{{label}}}")
    lines += [
        r"\begin{tabular}{l" + "c" * len(table.columns) + "}",
        r"\toprule",
        " & ".join(["Model", *(latex_escape(c.title) for c in table.columns)]) + r" \\",
    ]
    for b, block in enumerate(table.blocks):
        lines.append(r"\midrule")
        lines.append(rf"\multicolumn{{{n}}}{{l}}{{\textit{{{latex_escape(block.title)}}}}} \\")
        for r, row in enumerate(block.rows):
            cells = []
            for column in table.columns:
                text = cell_text(row.cells.get(column.key), " $\\pm$ ")
                cells.append(rf"\textbf{{{text}}}" if r in best.get((b, column.key), ()) else text)
            lines.append(" & ".join([latex_escape(row.label), *cells]) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines) + "\n"


def write_table(table: Table, stem: str | Path) -> dict[str, Path]:
    """Write ``stem.md``, ``stem.csv`` and ``stem.tex`` atomically; returns the paths by format."""
    stem = Path(stem)
    out = {}
    for fmt, text in (("md", to_markdown(table)), ("csv", to_csv(table)), ("tex", to_latex(table, stem.name))):
        path = stem.with_name(f"{stem.name}.{fmt}")
        out[fmt] = atomic_write(path, lambda tmp, text=text: tmp.write_text(text), f".{fmt}")
    return out
