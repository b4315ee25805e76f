"""One self-contained HTML report of a run directory, and a Markdown twin of it.

``build_report(run_dir, html_path)`` reads what the pipeline left in ``run_dir`` and writes

- ``html_path``: one HTML file that needs nothing else. Every figure is embedded as a base64 ``data:`` PNG, the
  CSS is inline, there is no script and no web font, and a Content-Security-Policy ``<meta>`` forbids the browser
  to fetch anything but ``data:`` images, so opening the file never makes a request off the machine.
- ``markdown_path`` (default: ``html_path`` with the suffix ``.md``): the same content as Markdown, the figures
  referenced by a path relative to the Markdown file (so it renders on GitHub or in an editor beside the run).

Sections, each included when its files exist (layout of ``run_dir``)::

    Dataset summary   summary.txt, summary.png, labels.csv (counts of events by split x leader type)
    Benchmark tables  benchmark/benchmark.md (the lines before its first table, and its notes),
                      benchmark/table_accuracy.md, benchmark/table_safety.md (converted to HTML tables)
    Controllability   controllability/summary.md, controllability/figures/**/*.png (SVG twins are ignored)
    Provenance        manifest.json (commands, versions, step times, start/finish, settings)

Expected files that are absent are listed in a "Not in this run" note; a directory with none of them is an error.
Without ``manifest.json`` the provenance section still records the versions of the process that built the report
and says that the commands are unknown.

Bad input: with ``strict=True`` (the default) a file that is present but unusable (a PNG that does not decode, a
manifest that is not a JSON object of the documented shape, a ``labels.csv`` without its columns, text that is
not UTF-8) raises :class:`~editfollower.errors.DataError` naming the file, before anything is written: a report
that silently lacks a figure is easy to misread. With ``strict=False`` such a file is skipped and the report shows
a visible note in its place (and :attr:`ReportResult.skipped` lists it). Both outputs are written atomically.
"""

from __future__ import annotations

import base64
import html
import io
import json
import os
import platform
import re
import shlex
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any
from urllib.parse import quote

from editfollower import __version__
from editfollower.data.split import SPLITS
from editfollower.errors import DataError
from editfollower.files import atomic_write

__all__ = [
    "PipeTable",
    "ReportResult",
    "build_report",
    "current_versions",
    "figure_caption",
    "markdown_to_html",
    "parse_pipe_table",
    "table_to_html",
    "table_to_markdown",
]

#: Expected inputs per section, relative to the run directory (what the "Not in this run" note lists).
DATASET_FILES = ("summary.txt", "summary.png", "labels.csv")
BENCHMARK_FILES = ("benchmark/benchmark.md", "benchmark/table_accuracy.md", "benchmark/table_safety.md")
CONTROLLABILITY_SUMMARY = "controllability/summary.md"
CONTROLLABILITY_FIGURES = "controllability/figures"
MANIFEST = "manifest.json"

#: Captions of the controllability figures with fixed names, in the order they are shown.
FIGURE_CAPTIONS: dict[str, str] = {
    "time_gap_density": "Time-gap distribution for each requested psi factor",
    "requested_vs_behaved": "Behaved psi against the requested psi factor",
    "spearman_histogram": "Per-event Spearman rank correlation of the psi factor and the behaved psi",
}
#: Captions of the per-model figures, by file-name prefix, in the order they are shown.
PREFIX_CAPTIONS: dict[str, str] = {
    "case_": "Case study on a real event: {}",
    "sine_": "Sine-wave lead speed: {}",
}

# Only data: images and the inline style sheet may load; everything else (scripts, fonts, frames, links that
# prefetch) is refused by the browser even if some input text smuggled a reference in.
_CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, Helvetica, Arial, sans-serif; color: #1f2328;
       max-width: 72rem; margin: 0 auto; padding: 1rem 1.5rem 4rem; line-height: 1.45; }
h1 { font-size: 1.7rem; margin-bottom: .2rem; }
h2 { border-bottom: 1px solid #d0d7de; padding-bottom: .2rem; margin-top: 2.5rem; }
h3 { font-size: 1.1rem; margin-top: 1.6rem; }
.meta { color: #59636e; font-size: .9rem; margin-top: 0; }
nav.toc { background: #f6f8fa; border: 1px solid #d0d7de; border-radius: 6px; padding: .4rem 1.2rem;
          display: inline-block; }
nav.toc ul { margin: .3rem 0; padding-left: 1.2rem; }
.note { background: #fff8c5; border: 1px solid #d4a72c; border-radius: 6px; padding: .5rem 1rem; margin: 1rem 0; }
.note.error { background: #ffebe9; border-color: #cf222e; }
.note ul { margin: .3rem 0; }
pre { background: #f6f8fa; border: 1px solid #d0d7de; border-radius: 6px; padding: .6rem .8rem;
      overflow-x: auto; font-size: .82rem; line-height: 1.3; }
code { font-size: .88em; }
.table-wrap { overflow-x: auto; margin: .8rem 0 1.2rem; }
table { border-collapse: collapse; font-size: .85rem; }
th, td { border: 1px solid #d0d7de; padding: .25rem .5rem; vertical-align: top; }
thead th { background: #eaeef2; position: sticky; top: 0; }
tbody tr:nth-child(even) td { background: #f6f8fa; }
tr.group th { background: #ddf4ff; text-align: left; font-weight: 600; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
td:first-child { white-space: nowrap; }
figure { margin: 1rem 0 1.8rem; }
figure img { max-width: 100%; height: auto; border: 1px solid #d0d7de; }
figcaption { color: #59636e; font-size: .9rem; margin-top: .3rem; }
"""

_NUMBER = re.compile(r"^[-+−]?(\d[\d,]*\.?\d*|\.\d+)([eE][-+]?\d+)?( ?± ?[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?)?$")
_SEPARATOR_CELL = re.compile(r"^:?-+:?$")
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
_LIST_ITEM = re.compile(r"^\s*[-*+]\s+")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------------------------------------------
# Markdown subset: pipe tables, headings, paragraphs, bullet lists, fenced code; inline **bold**, *italic*, `code`.


@dataclass(frozen=True)
class PipeTable:
    """A parsed GitHub pipe table.

    Attributes:
        header: the column titles (raw Markdown text of each cell).
        align: per column ``"left"``, ``"right"``, ``"center"`` or ``None`` (from the separator row).
        rows: the body, each row padded or cut to ``len(header)`` cells (raw Markdown text).
    """

    header: tuple[str, ...]
    align: tuple[str | None, ...]
    rows: tuple[tuple[str, ...], ...]


def _split_row(line: str) -> list[str]:
    """Cells of one ``| a | b |`` line; ``\\|`` is a literal pipe inside a cell."""
    text = line.strip()
    if text.startswith("|"):
        text = text[1:]
    if text.endswith("|") and not text.endswith("\\|"):
        text = text[:-1]
    return [cell.strip().replace("\\|", "|") for cell in re.split(r"(?<!\\)\|", text)]


def _is_separator(line: str) -> bool:
    cells = _split_row(line)
    return line.strip().startswith("|") and bool(cells) and all(_SEPARATOR_CELL.match(c) for c in cells)


def _alignment(cell: str) -> str | None:
    if cell.startswith(":") and cell.endswith(":"):
        return "center"
    if cell.endswith(":"):
        return "right"
    return "left" if cell.startswith(":") else None


def parse_pipe_table(text: str | Sequence[str]) -> PipeTable:
    """Parse a GitHub pipe table: a header row, a separator row (``|---|:--:|``), then the body rows.

    Body rows with fewer cells than the header are padded with empty cells, extra cells are dropped (as GitHub
    does). Raises :class:`DataError` when the text is not a pipe table.
    """
    lines = [line for line in (text.splitlines() if isinstance(text, str) else text) if line.strip()]
    if len(lines) < 2 or not lines[0].strip().startswith("|"):
        raise DataError("not a pipe table: it needs a '| header |' row and a '|---|' separator row")
    if not _is_separator(lines[1]):
        raise DataError(f"not a pipe table: the second row {lines[1].strip()!r} is not a '|---|' separator")
    header = _split_row(lines[0])
    align = [_alignment(c) for c in _split_row(lines[1])]
    align = (align + [None] * len(header))[: len(header)]
    rows = []
    for line in lines[2:]:
        cells = _split_row(line)
        rows.append(tuple((cells + [""] * len(header))[: len(header)]))
    return PipeTable(tuple(header), tuple(align), tuple(rows))


def _inline(text: str) -> str:
    """Escape ``text`` for HTML, then render ``**bold**``, ``*italic*`` and ```code```.

    Underscores are left alone: model names such as ``Edit_LSTM_IDM`` are not emphasis.
    """
    out = html.escape(text, quote=True)
    out = re.sub(r"`([^`]+)`", r"<code>\1</code>", out)
    out = re.sub(r"\*\*(?=\S)(.+?)(?<=\S)\*\*", r"<strong>\1</strong>", out)
    return re.sub(r"(?<![*\w])\*(?=[^\s*])(.+?)(?<=[^\s*])\*(?![*\w])", r"<em>\1</em>", out)


def _plain(text: str) -> str:
    """A cell's text without its emphasis markers (to test whether it is a number)."""
    return re.sub(r"[*`]", "", text).strip()


def _is_group_row(row: Sequence[str]) -> bool:
    """A block title row of the benchmark tables: ``| *Baseline Models* | | |``."""
    first = row[0].strip() if row else ""
    return len(row) > 1 and re.fullmatch(r"\*[^*].*\*", first) is not None and not any(c.strip() for c in row[1:])


def table_to_html(table: PipeTable) -> str:
    """The table as an HTML ``<table>`` (inside a horizontally scrolling ``<div>``).

    Cells are HTML-escaped and their inline Markdown rendered; a column's alignment comes from the separator row,
    or, when that says nothing, numeric cells are right-aligned. A row whose only cell is italic text (a block
    title of the benchmark tables) spans the whole width.
    """
    n = len(table.header)

    def style(j: int) -> str:
        return f' style="text-align:{table.align[j]}"' if table.align[j] else ""

    head = "".join(f'<th scope="col"{style(j)}>{_inline(c)}</th>' for j, c in enumerate(table.header))
    body = []
    for row in table.rows:
        if _is_group_row(row):
            body.append(f'<tr class="group"><th colspan="{n}" scope="rowgroup">{_inline(row[0])}</th></tr>')
            continue
        cells = []
        for j, cell in enumerate(row):
            # "/" (does not apply) and "-" (not computed) stand in numeric columns: aligned with the numbers
            numeric = table.align[j] is None and (_plain(cell) in {"/", "-"} or _NUMBER.match(_plain(cell)) is not None)
            klass = ' class="num"' if numeric else ""
            cells.append(f"<td{klass}{style(j)}>{_inline(cell)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return (
        '<div class="table-wrap"><table>\n<thead><tr>'
        + head
        + "</tr></thead>\n<tbody>\n"
        + "\n".join(body)
        + "\n</tbody></table></div>"
    )


def table_to_markdown(table: PipeTable) -> str:
    """The table as GitHub pipe-table Markdown (``|`` in a cell escaped)."""
    marks = {None: "---", "left": ":---", "right": "---:", "center": ":---:"}

    def row(cells: Iterable[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    return "\n".join([row(table.header), "|" + "|".join(marks[a] for a in table.align) + "|", *map(row, table.rows)])


@dataclass(frozen=True)
class _Block:
    """One Markdown block: ``kind`` is heading, table, list, code or paragraph; ``lines`` its source lines."""

    kind: str
    lines: tuple[str, ...]

    @property
    def key(self) -> tuple[str, ...]:
        """What two copies of the same block share (to show a block found in two files once)."""
        return tuple(line.strip() for line in self.lines)


def _starts_block(lines: Sequence[str], i: int) -> bool:
    s = lines[i].strip()
    table = s.startswith("|") and i + 1 < len(lines) and _is_separator(lines[i + 1])
    return bool(_HEADING.match(s) or s.startswith("```") or _LIST_ITEM.match(lines[i]) or table)


def _blocks(text: str) -> list[_Block]:
    """Split Markdown text into blocks."""
    lines = text.splitlines()
    out: list[_Block] = []
    i = 0
    while i < len(lines):
        s = lines[i].strip()
        if not s:
            i += 1
            continue
        if s.startswith("```"):
            fence = s[: len(s) - len(s.lstrip("`"))]
            j = i + 1
            while j < len(lines) and not lines[j].strip().startswith(fence):
                j += 1
            out.append(_Block("code", tuple(lines[i : j + 1])))
            i = j + 1
            continue
        if _HEADING.match(s):
            out.append(_Block("heading", (lines[i],)))
            i += 1
            continue
        j = i + 1
        if s.startswith("|") and j < len(lines) and _is_separator(lines[j]):
            while j < len(lines) and lines[j].strip().startswith("|"):
                j += 1
            kind = "table"
        elif _LIST_ITEM.match(lines[i]):
            while j < len(lines) and lines[j].strip() and (_LIST_ITEM.match(lines[j]) or lines[j][:1] in " \t"):
                j += 1
            kind = "list"
        else:
            while j < len(lines) and lines[j].strip() and not _starts_block(lines, j):
                j += 1
            kind = "paragraph"
        out.append(_Block(kind, tuple(lines[i:j])))
        i = j
    return out


def _block_html(block: _Block, heading_shift: int) -> str:
    if block.kind == "heading":
        match = _HEADING.match(block.lines[0].strip())
        assert match is not None
        level = min(len(match.group(1)) + heading_shift, 6)
        return f"<h{level}>{_inline(match.group(2))}</h{level}>"
    if block.kind == "table":
        return table_to_html(parse_pipe_table(block.lines))
    if block.kind == "code":
        body = (
            block.lines[1:-1] if len(block.lines) > 1 and block.lines[-1].strip().startswith("```") else block.lines[1:]
        )
        return "<pre><code>" + html.escape("\n".join(body)) + "</code></pre>"
    if block.kind == "list":
        items: list[str] = []
        for line in block.lines:
            if _LIST_ITEM.match(line):
                items.append(_LIST_ITEM.sub("", line, count=1).strip())
            else:
                items[-1] += " " + line.strip()
        return "<ul>\n" + "\n".join(f"<li>{_inline(item)}</li>" for item in items) + "\n</ul>"
    # Line breaks are kept: the files this reads are line-oriented (one fact per line).
    return "<p>" + "<br>\n".join(_inline(line.strip()) for line in block.lines) + "</p>"


def _block_markdown(block: _Block, heading_shift: int) -> str:
    if block.kind == "heading":
        match = _HEADING.match(block.lines[0].strip())
        assert match is not None
        return "#" * min(len(match.group(1)) + heading_shift, 6) + " " + match.group(2)
    if block.kind == "paragraph":  # one paragraph per line, as the HTML keeps the line breaks
        return "\n\n".join(line.strip() for line in block.lines)
    return "\n".join(line.rstrip() for line in block.lines)


def markdown_to_html(text: str, heading_shift: int = 0) -> str:
    """Render the Markdown subset this package writes (pipe tables, headings, paragraphs, bullet lists, fenced
    code; inline bold, italics and code) as HTML; headings go ``heading_shift`` levels down (at most ``<h6>``)."""
    return "\n".join(_block_html(b, heading_shift) for b in _blocks(text))


# ----------------------------------------------------------------------------------------------------------------
# Report content: every section is built twice, as HTML and as Markdown, from the same reads.


@dataclass
class _Part:
    """A piece of both documents."""

    html: str
    md: str


@dataclass
class _Section:
    anchor: str
    title: str
    parts: list[_Part] = field(default_factory=list)

    def add(self, html_text: str, md_text: str) -> None:
        self.parts.append(_Part(html_text, md_text))


@dataclass(frozen=True)
class ReportResult:
    """What :func:`build_report` wrote.

    Attributes:
        html_path: the self-contained HTML file.
        markdown_path: the Markdown twin.
        sections: titles of the sections in the report, in order.
        missing: expected inputs (paths relative to the run directory) that are not in the run.
        skipped: ``"path: reason"`` of inputs that were present but unusable (only with ``strict=False``).
        figures: number of figures embedded.
        html_bytes: size of the HTML file [bytes].
    """

    html_path: Path
    markdown_path: Path
    sections: tuple[str, ...]
    missing: tuple[str, ...]
    skipped: tuple[str, ...]
    figures: int
    html_bytes: int


class _Context:
    """The run being reported and the problems met while reading it."""

    def __init__(self, run_dir: Path, markdown_dir: Path, strict: bool) -> None:
        self.run_dir = run_dir
        self.markdown_dir = markdown_dir
        self.strict = strict
        self.missing: list[str] = []
        self.skipped: list[str] = []
        self.figures = 0

    def rel(self, path: Path) -> str:
        return path.relative_to(self.run_dir).as_posix()

    def problem(self, section: _Section, error: DataError) -> None:
        """Raise ``error`` (strict), or skip the file with a visible note."""
        if self.strict:
            raise error
        where = self.rel(error.path) if error.path is not None and error.path.is_relative_to(self.run_dir) else ""
        reason = str(error).removeprefix(f"{error.path}: ") if error.path is not None else str(error)
        self.skipped.append(f"{where}: {reason}" if where else reason)
        text = f"Skipped {where}: {reason}" if where else f"Skipped: {reason}"
        section.add(f'<p class="note error">{html.escape(text)}</p>', f"> **{_md_escape(text)}**")

    def read_text(self, path: Path) -> str:
        try:
            return path.read_text(encoding="utf-8")
        except UnicodeDecodeError as err:
            raise DataError(f"not UTF-8 text ({err.reason} at byte {err.start})", path) from err
        except OSError as err:
            raise DataError(f"cannot be read ({err.strerror})", path) from err

    def figure(self, section: _Section, path: Path, caption: str) -> None:
        """Embed one PNG (as a data: URI in HTML, by relative path in Markdown)."""
        try:
            data, (width, height) = _read_png(path)
        except DataError as err:
            self.problem(section, err)
            return
        self.figures += 1
        uri = "data:image/png;base64," + base64.b64encode(data).decode("ascii")
        name = self.rel(path)
        section.add(
            f'<figure><img src="{uri}" width="{width}" height="{height}" alt="{html.escape(caption)}">'
            f"<figcaption>{html.escape(caption)} (<code>{html.escape(name)}</code>)</figcaption></figure>",
            f"![{_md_escape(caption)}]({quote(_relative(path, self.markdown_dir))})\n\n*{_md_escape(caption)}* "
            f"(`{name}`)",
        )


def _md_escape(text: str) -> str:
    return re.sub(r"([\\`*_\[\]<>|])", r"\\\1", text)


def _relative(path: Path, start: Path) -> str:
    """``path`` relative to ``start`` with forward slashes (absolute where none exists, e.g. another drive)."""
    try:
        return Path(os.path.relpath(path, start)).as_posix()
    except ValueError:
        return path.resolve().as_posix()


def _read_png(path: Path) -> tuple[bytes, tuple[int, int]]:
    """The bytes and (width, height) [px] of a PNG, decoded in full so that a truncated file is caught."""
    from PIL import Image  # matplotlib's own dependency; imported here to keep the module import light

    try:
        data = path.read_bytes()
    except OSError as err:
        raise DataError(f"cannot be read ({err.strerror})", path) from err
    if not data.startswith(_PNG_SIGNATURE):
        raise DataError("not a PNG image (no PNG signature)", path)
    try:
        with Image.open(io.BytesIO(data)) as image:
            image.load()
            size = image.size
    except Exception as err:  # Pillow raises OSError, SyntaxError, ValueError... for broken files
        raise DataError(f"not a readable PNG image ({err})", path) from err
    return data, size


def _pre(text: str) -> _Part:
    fence = "```"
    while fence in text:
        fence += "`"
    return _Part(f"<pre>{html.escape(text.rstrip())}</pre>", f"{fence}text\n{text.rstrip()}\n{fence}")


def _kv_table(header: tuple[str, str], items: Iterable[tuple[str, Any]]) -> PipeTable:
    """Name-value rows, left-aligned (a version such as 2.1 is not a number to line up)."""
    return PipeTable(header, ("left", "left"), tuple((str(k), _scalar(v)) for k, v in items))


def _scalar(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, ensure_ascii=False)


def _add_table(section: _Section, table: PipeTable) -> None:
    section.add(table_to_html(table), table_to_markdown(table))


def _add_markdown(section: _Section, blocks: Sequence[_Block], heading_shift: int = 2) -> None:
    """Add blocks of an input file; its ``#`` headings become ``###`` (under the report's ``##`` sections)."""
    for block in blocks:
        section.add(_block_html(block, heading_shift), _block_markdown(block, heading_shift))


def _markdown_blocks(ctx: _Context, section: _Section, path: Path) -> list[_Block] | None:
    """The blocks of a Markdown file; ``None`` (after :meth:`_Context.problem`) when it is unusable."""
    try:
        blocks = _blocks(ctx.read_text(path))
        for block in blocks:  # a malformed table shows up now, naming the file, not while rendering
            if block.kind == "table":
                parse_pipe_table(block.lines)
    except DataError as err:
        ctx.problem(section, err if err.path is not None else DataError(str(err), path))
        return None
    return blocks


def _dataset(ctx: _Context) -> _Section | None:
    paths = {name: ctx.run_dir / name for name in DATASET_FILES}
    ctx.missing.extend(name for name, p in paths.items() if not p.is_file())
    if not any(p.is_file() for p in paths.values()):
        return None
    section = _Section("dataset-summary", "Dataset summary")
    if paths["summary.txt"].is_file():
        try:
            section.parts.append(_pre(ctx.read_text(paths["summary.txt"])))
        except DataError as err:
            ctx.problem(section, err)
    if paths["summary.png"].is_file():
        ctx.figure(section, paths["summary.png"], "Dataset summary: durations, speeds and psi distributions")
    if paths["labels.csv"].is_file():
        try:
            table = _label_counts(paths["labels.csv"])
        except DataError as err:
            ctx.problem(section, err)
        else:
            section.add("<h3>Events by split and leader type</h3>", "### Events by split and leader type")
            _add_table(section, table)
    return section


def _label_counts(path: Path) -> PipeTable:
    """Counts of events by split (rows) x leader type (columns), with totals, from ``labels.csv``."""
    import pandas as pd

    try:
        labels = pd.read_csv(path, dtype={"split": str, "leader_type": str})
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, OSError) as err:
        raise DataError(f"not a readable CSV file ({err})", path) from err
    absent = [c for c in ("event_id", "split", "leader_type") if c not in labels.columns]
    if absent:
        raise DataError(f"lacks the column(s) {', '.join(absent)} (has {', '.join(map(str, labels.columns))})", path)
    split = labels["split"].fillna("(none)")
    leader = labels["leader_type"].fillna("(none)")
    counts = pd.crosstab(split, leader)
    order = [s for s in SPLITS if s in counts.index] + sorted(s for s in counts.index if s not in SPLITS)
    columns = sorted(counts.columns)
    rows = [(s, *(str(int(counts.at[s, c])) for c in columns), str(int(counts.loc[s].sum()))) for s in order]
    rows.append(("all", *(str(int(counts[c].sum())) for c in columns), str(len(labels))))
    header = ("split", *columns, "all")
    return PipeTable(header, (None,) * len(header), tuple(rows))


def _benchmark(ctx: _Context) -> _Section | None:
    """benchmark.md's header, the two tables (from their own files), then benchmark.md's remaining notes.

    benchmark.md repeats both tables with their captions and notes; a block that a table file also holds is
    shown once, from the table file.
    """
    paths = {name: ctx.run_dir / name for name in BENCHMARK_FILES}
    ctx.missing.extend(name for name, p in paths.items() if not p.is_file())
    if not any(p.is_file() for p in paths.values()):
        return None
    section = _Section("benchmark-tables", "Benchmark tables")
    tables = {}
    for name in BENCHMARK_FILES[1:]:
        if paths[name].is_file():
            blocks = _markdown_blocks(ctx, section, paths[name])
            if blocks is not None:
                tables[name] = blocks
    seen = {b.key for blocks in tables.values() for b in blocks}
    overview: list[_Block] = []
    head: list[_Block] = []
    tail: list[_Block] = []
    if paths["benchmark/benchmark.md"].is_file():
        overview = _markdown_blocks(ctx, section, paths["benchmark/benchmark.md"]) or []
        first_table = next((i for i, b in enumerate(overview) if b.kind == "table"), len(overview))
        head = [b for b in overview[:first_table] if b.key not in seen]
        tail = [b for b in overview[first_table:] if b.key not in seen]
    _add_markdown(section, head)
    for blocks in tables.values():
        _add_markdown(section, blocks)
    if tail:
        if tables:
            section.add("<h3>More from benchmark.md</h3>", "### More from benchmark.md")
        _add_markdown(section, tail)
    return section


def figure_caption(path: Path) -> str:
    """A caption for a controllability figure, from its file name (``case_<model>.png`` -> a case study...)."""
    stem = path.stem
    if stem in FIGURE_CAPTIONS:
        return FIGURE_CAPTIONS[stem]
    for prefix, caption in PREFIX_CAPTIONS.items():
        if stem.startswith(prefix) and len(stem) > len(prefix):
            return caption.format(stem[len(prefix) :])
    text = stem.replace("_", " ").strip()
    return text[:1].upper() + text[1:]


def _figure_order(path: Path, root: Path) -> tuple[int, int, str]:
    """Fixed-name figures first (in :data:`FIGURE_CAPTIONS` order), then per-model ones by prefix, then the rest."""
    stem = path.stem
    if stem in FIGURE_CAPTIONS:
        return (0, list(FIGURE_CAPTIONS).index(stem), "")
    for k, prefix in enumerate(PREFIX_CAPTIONS):
        if stem.startswith(prefix):
            return (1, k, path.relative_to(root).as_posix())
    return (2, 0, path.relative_to(root).as_posix())


def _controllability(ctx: _Context) -> _Section | None:
    summary = ctx.run_dir / CONTROLLABILITY_SUMMARY
    root = ctx.run_dir / CONTROLLABILITY_FIGURES
    figures = sorted(root.rglob("*.png"), key=lambda p: _figure_order(p, root)) if root.is_dir() else []
    if not summary.is_file():
        ctx.missing.append(CONTROLLABILITY_SUMMARY)
    if not figures:
        ctx.missing.append(CONTROLLABILITY_FIGURES + "/*.png")
    if not summary.is_file() and not figures:
        return None
    section = _Section("controllability", "Controllability")
    if summary.is_file():
        blocks = _markdown_blocks(ctx, section, summary)
        if blocks is not None:
            _add_markdown(section, blocks)
    for path in figures:
        ctx.figure(section, path, figure_caption(path))
    return section


def current_versions() -> dict[str, str]:
    """Versions of the running process: editfollower, torch, numpy, python and the platform."""

    def version(package: str) -> str:
        try:
            return metadata.version(package)
        except metadata.PackageNotFoundError:
            return "not installed"

    return {
        "editfollower": __version__,
        "torch": version("torch"),
        "numpy": version("numpy"),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def _load_manifest(path: Path) -> dict[str, Any]:
    """The manifest, checked against the documented shape (DataError naming the file otherwise)."""
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise DataError(f"not valid JSON ({err.msg} at line {err.lineno}, column {err.colno})", path) from err
    except UnicodeDecodeError as err:
        raise DataError("not UTF-8 text", path) from err
    except OSError as err:
        raise DataError(f"cannot be read ({err.strerror})", path) from err
    if not isinstance(manifest, dict):
        raise DataError(f"must hold a JSON object, not {type(manifest).__name__}", path)
    commands = manifest.get("commands", [])
    if not isinstance(commands, list) or not all(
        isinstance(c, str) or (isinstance(c, list) and all(isinstance(a, str) for a in c)) for c in commands
    ):
        raise DataError("'commands' must be a list of command lines (strings or lists of arguments)", path)
    for key in ("versions", "settings"):
        if not isinstance(manifest.get(key, {}), dict):
            raise DataError(f"'{key}' must be a JSON object", path)
    steps = manifest.get("steps", [])
    if not isinstance(steps, list) or not all(isinstance(s, dict) and "name" in s for s in steps):
        raise DataError("'steps' must be a list of objects with a 'name' (and 'seconds')", path)
    for step in steps:
        seconds = step.get("seconds")
        if seconds is not None and (isinstance(seconds, bool) or not isinstance(seconds, (int, float))):
            raise DataError(f"step {step['name']!r}: 'seconds' must be a number, not {seconds!r}", path)
    return manifest


def _duration(started: Any, finished: Any) -> str | None:
    try:
        seconds = (datetime.fromisoformat(str(finished)) - datetime.fromisoformat(str(started))).total_seconds()
    except (TypeError, ValueError):  # unparsable, or one naive and one aware
        return None
    return _seconds(seconds)


def _seconds(seconds: float) -> str:
    return f"{seconds:.1f} s" if seconds < 120 else f"{seconds:.1f} s ({seconds / 60:.1f} min)"


def _provenance(ctx: _Context) -> _Section:
    """Always present: the manifest when there is one, the versions of this process otherwise."""
    section = _Section("provenance", "Provenance")
    path = ctx.run_dir / MANIFEST
    manifest = None
    if path.is_file():
        try:
            manifest = _load_manifest(path)
        except DataError as err:
            ctx.problem(section, err)
    else:
        ctx.missing.append(MANIFEST)
    if manifest is None:
        text = "Commands: unknown (no usable manifest.json in this run)."
        section.add(f"<p>{html.escape(text)}</p>", text)
        section.add(
            "<h3>Versions of the process that built this report</h3>",
            "### Versions of the process that built this report",
        )
        _add_table(section, _kv_table(("package", "version"), current_versions().items()))
        return section

    commands = [c if isinstance(c, str) else shlex.join(c) for c in manifest.get("commands", [])]
    section.add("<h3>Commands</h3>", "### Commands")
    if commands:
        section.parts.append(_pre("\n".join(commands)))
    else:
        section.add("<p>No commands recorded.</p>", "No commands recorded.")
    timing = [(k, manifest[k]) for k in ("started", "finished") if k in manifest]
    duration = _duration(manifest.get("started"), manifest.get("finished"))
    if duration is not None:
        timing.append(("wall time", duration))
    if timing:
        _add_table(section, _kv_table(("run", "time"), timing))
    if manifest.get("versions"):
        section.add("<h3>Versions</h3>", "### Versions")
        _add_table(section, _kv_table(("package", "version"), manifest["versions"].items()))
    steps = manifest.get("steps", [])
    if steps:
        section.add("<h3>Steps</h3>", "### Steps")
        extra = sorted({k for s in steps for k in s} - {"name", "seconds"})
        rows = []
        for step in steps:
            seconds = step.get("seconds")
            rows.append(
                (
                    str(step["name"]),
                    "" if seconds is None else f"{seconds:.1f}",
                    *(_scalar(step.get(k, "")) for k in extra),
                )
            )
        total = sum(s.get("seconds") or 0.0 for s in steps)
        rows.append(("**total**", f"**{total:.1f}**", *("" for _ in extra)))
        header = ("step", "seconds", *extra)
        _add_table(section, PipeTable(header, (None,) * len(header), tuple(rows)))
    if manifest.get("settings"):
        section.add("<h3>Settings</h3>", "### Settings")
        section.parts.append(_pre(json.dumps(manifest["settings"], indent=2, ensure_ascii=False, sort_keys=True)))
    other = {
        k: v
        for k, v in manifest.items()
        if k not in {"commands", "versions", "steps", "started", "finished", "settings"}
    }
    if other:
        section.add("<h3>Other manifest fields</h3>", "### Other manifest fields")
        section.parts.append(_pre(json.dumps(other, indent=2, ensure_ascii=False, sort_keys=True)))
    return section


def _slug(title: str) -> str:
    return re.sub(r"[^a-z0-9 -]", "", title.lower()).replace(" ", "-")


def _render_html(title: str, meta: str, sections: Sequence[_Section], missing: Sequence[str]) -> str:
    toc = [f'<li><a href="#{s.anchor}">{html.escape(s.title)}</a></li>' for s in sections]
    if missing:
        toc.append('<li><a href="#not-in-this-run">Not in this run</a></li>')
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f'<meta http-equiv="Content-Security-Policy" content="{_CSP}">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{html.escape(title)}</title>",
        f"<style>{_CSS}</style>",
        "</head><body>",
        f"<h1>{html.escape(title)}</h1>",
        f'<p class="meta">{html.escape(meta)}</p>',
        '<nav class="toc"><strong>Contents</strong><ul>' + "".join(toc) + "</ul></nav>",
    ]
    if missing:
        items = "".join(f"<li><code>{html.escape(m)}</code></li>" for m in missing)
        out.append(f'<div class="note" id="not-in-this-run"><strong>Not in this run:</strong><ul>{items}</ul></div>')
    for s in sections:
        out.append(f'<section id="{s.anchor}"><h2>{html.escape(s.title)}</h2>')
        out.extend(p.html for p in s.parts)
        out.append("</section>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def _render_markdown(title: str, meta: str, sections: Sequence[_Section], missing: Sequence[str]) -> str:
    out = [f"# {_md_escape(title)}", "", _md_escape(meta), ""]
    out.extend(f"- [{s.title}](#{_slug(s.title)})" for s in sections)
    if missing:
        out += ["", "**Not in this run:** " + ", ".join(f"`{m}`" for m in missing)]
    for s in sections:
        out += ["", f"## {s.title}"]
        for part in s.parts:
            out += ["", part.md]
    return "\n".join(out) + "\n"


def build_report(
    run_dir: str | Path,
    html_path: str | Path,
    markdown_path: str | Path | None = None,
    *,
    strict: bool = True,
    generated_at: datetime | None = None,
    log: Callable[[str], object] | None = None,
) -> ReportResult:
    """Write the HTML report of ``run_dir`` to ``html_path`` and its Markdown twin to ``markdown_path``.

    Args:
        run_dir: a run directory written by ``editfollower pipeline`` (layout in the module docstring).
        html_path: the self-contained HTML file to write.
        markdown_path: the Markdown file to write; ``None`` -> ``html_path`` with the suffix ``.md``.
        strict: raise on a present but unusable input (``True``), or skip it with a note in the report.
        generated_at: the time printed as "generated at" (default: now, local time zone).
        log: called with one line per file written (e.g. ``print``).

    Returns:
        A :class:`ReportResult`. Raises :class:`DataError` naming ``run_dir`` when it does not exist or holds
        none of the expected inputs, and (with ``strict``) naming the unusable file; nothing is written then.
    """
    run_dir = Path(run_dir).resolve()
    html_path = Path(html_path)
    markdown_path = html_path.with_suffix(".md") if markdown_path is None else Path(markdown_path)
    if not run_dir.exists():
        raise DataError("run directory does not exist", run_dir)
    if not run_dir.is_dir():
        raise DataError("is not a directory (expected a run directory)", run_dir)
    for path in (html_path, markdown_path):
        if path.is_dir():
            raise DataError("is a directory (expected the report file to write)", path)
    if markdown_path.resolve() == html_path.resolve():
        raise DataError("the Markdown and HTML reports cannot be the same file", html_path)
    ctx = _Context(run_dir, markdown_path.resolve().parent, strict)
    built = [_dataset(ctx), _benchmark(ctx), _controllability(ctx)]
    if not any(built) and not (run_dir / MANIFEST).is_file():
        expected = [*DATASET_FILES, *BENCHMARK_FILES, CONTROLLABILITY_SUMMARY, CONTROLLABILITY_FIGURES, MANIFEST]
        raise DataError(
            f"nothing to report: none of {', '.join(expected)} is in this directory (is it a run directory?)",
            run_dir,
        )
    sections = [s for s in built if s is not None] + [_provenance(ctx)]
    when = (generated_at or datetime.now(timezone.utc).astimezone()).isoformat(timespec="seconds")
    title = f"editfollower report: {run_dir.name}"
    meta = f"Run directory {run_dir}; generated at {when} by editfollower {__version__}."
    html_text = _render_html(title, meta, sections, ctx.missing)
    md_text = _render_markdown(title, meta, sections, ctx.missing)
    atomic_write(markdown_path, lambda tmp: tmp.write_text(md_text, encoding="utf-8"), ".md")
    atomic_write(html_path, lambda tmp: tmp.write_bytes(html_text.encode("utf-8")), ".html")
    for path in (html_path, markdown_path):
        if log is not None:
            log(f"wrote {path}")
    return ReportResult(
        html_path=html_path,
        markdown_path=markdown_path,
        sections=tuple(s.title for s in sections),
        missing=tuple(ctx.missing),
        skipped=tuple(ctx.skipped),
        figures=ctx.figures,
        html_bytes=len(html_text.encode("utf-8")),
    )
