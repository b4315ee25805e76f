"""How the report looks: its document model (sections of parts, each part both HTML and Markdown), the
renderers of text, tables and figures into both, and the two pages.

The HTML page needs nothing else: the CSS is inline, there is no script and no web font, figures come as
``data:`` URIs, and a Content-Security-Policy ``<meta>`` forbids the browser to fetch anything but ``data:``
images. Text from the run's files is HTML-escaped everywhere. The benchmark tables come as
:class:`editfollower.experiments.table_format.Table` objects, the same ones the benchmark writes as Markdown, CSV and
LaTeX.
"""

from __future__ import annotations

import html
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from editfollower.experiments.table_format import Table, TextTable, best_rows, cell_text, to_markdown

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

# Cells that hold a number (or "/" / "-", which stand in numeric columns): right-aligned in a column without
# an alignment of its own.
_NUMBER = re.compile(r"^[-+−]?(\d[\d,]*\.?\d*|\.\d+)([eE][-+]?\d+)?( ?± ?[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?)?$")


@dataclass
class Part:
    """A piece of both documents: its HTML and its Markdown."""

    html: str
    md: str


@dataclass
class Section:
    """A ``##`` section of the report: its anchor, its title and its parts in order."""

    anchor: str
    title: str
    parts: list[Part] = field(default_factory=list)

    def add(self, html_text: str, md_text: str) -> None:
        """Append a part given as its HTML and its Markdown."""
        self.parts.append(Part(html_text, md_text))


def md_escape(text: str) -> str:
    """``text`` with Markdown's special characters escaped (for text that must show as it is)."""
    return re.sub(r"([\\`*_\[\]<>|])", r"\\\1", text)


def slug(title: str) -> str:
    """The anchor GitHub gives a Markdown heading ``title``."""
    return re.sub(r"[^a-z0-9 -]", "", title.lower()).replace(" ", "-")


def heading(text: str) -> Part:
    """A ``###`` heading inside a section."""
    return Part(f"<h3>{html.escape(text)}</h3>", f"### {text}")


def paragraph(lines: Sequence[str]) -> Part:
    """Lines of one paragraph; the line breaks are kept (the inputs are line-oriented, one fact per line)."""
    return Part(
        "<p>" + "<br>\n".join(html.escape(line.strip()) for line in lines) + "</p>",
        "\n\n".join(line.strip() for line in lines),
    )


def _code_html(text: str) -> str:
    """``text`` HTML-escaped, with the spans between backticks as ``<code>``."""
    pieces = text.split("`")
    if len(pieces) % 2 == 0:  # an unpaired backtick: no code span
        return html.escape(text)
    return "".join(f"<code>{html.escape(p)}</code>" if i % 2 else html.escape(p) for i, p in enumerate(pieces))


def bullets(lines: Sequence[str]) -> Part:
    """A bulleted list, one item per line; text between backticks is code (a path, a command)."""
    items = "\n".join(f"<li>{_code_html(line.strip())}</li>" for line in lines)
    return Part(f"<ul>\n{items}\n</ul>", "\n".join(f"- {line.strip()}" for line in lines))


def preformatted(text: str) -> Part:
    """Text shown as it is, in a monospaced block (a fence longer than any run of backticks in it)."""
    fence = "```"
    while fence in text:
        fence += "`"
    return Part(f"<pre>{html.escape(text.rstrip())}</pre>", f"{fence}text\n{text.rstrip()}\n{fence}")


def figure(uri: str, size: tuple[int, int], caption: str, name: str, link: str) -> Part:
    """An image: embedded from the ``data:`` ``uri`` in HTML, linked by the relative, URL-quoted ``link`` in
    Markdown; ``size`` is (width, height) [px], ``name`` the file shown beside the caption."""
    width, height = size
    return Part(
        f'<figure><img src="{uri}" width="{width}" height="{height}" alt="{html.escape(caption)}">'
        f"<figcaption>{html.escape(caption)} (<code>{html.escape(name)}</code>)</figcaption></figure>",
        f"![{md_escape(caption)}]({link})\n\n*{md_escape(caption)}* (`{name}`)",
    )


def error_note(text: str) -> Part:
    """A visible note in place of an input that could not be used."""
    return Part(f'<p class="note error">{html.escape(text)}</p>', f"> **{md_escape(text)}**")


def _wrap(head: Iterable[str], body: Iterable[str]) -> str:
    return (
        '<div class="table-wrap"><table>\n<thead><tr>'
        + "".join(head)
        + "</tr></thead>\n<tbody>\n"
        + "\n".join(body)
        + "\n</tbody></table></div>"
    )


def table_html(table: Table) -> str:
    """A benchmark table as an HTML ``<table>`` (in a horizontally scrolling ``<div>``): a full-width row per
    block title, numbers right-aligned, each block's best values in ``<strong>`` (as
    :func:`~editfollower.experiments.table_format.
    to_markdown` marks them)."""
    best = best_rows(table)
    n = len(table.columns) + 1
    head = [f'<th scope="col">{html.escape(t)}</th>' for t in ("Model", *(c.title for c in table.columns))]
    body = []
    for b, block in enumerate(table.blocks):
        title = html.escape(block.title)
        body.append(f'<tr class="group"><th colspan="{n}" scope="rowgroup"><em>{title}</em></th></tr>')
        for r, row in enumerate(block.rows):
            cells = [f"<td>{html.escape(row.label)}</td>"]
            for column in table.columns:
                text = html.escape(cell_text(row.cells.get(column.key), " ± "))
                strong = r in best.get((b, column.key), ())
                cells.append(f'<td class="num">{f"<strong>{text}</strong>" if strong else text}</td>')
            body.append("<tr>" + "".join(cells) + "</tr>")
    return _wrap(head, body)


def table_part(table: Table) -> Part:
    """A benchmark table with its caption above and its notes below, in both documents."""
    parts = [f"<p><strong>{html.escape(table.caption)}</strong></p>", table_html(table)]
    if table.notes:
        parts.append("<ul>\n" + "\n".join(f"<li>{html.escape(n)}</li>" for n in table.notes) + "\n</ul>")
    return Part("\n".join(parts), to_markdown(table).rstrip("\n"))


def text_table_html(table: TextTable) -> str:
    """A :class:`~editfollower.experiments.table_format.TextTable` as an HTML ``<table>``: each column aligned as the
    table says,
    or, where it says nothing, the cells that are numbers right-aligned."""

    def style(j: int) -> str:
        return f' style="text-align:{table.alignment(j)}"' if table.alignment(j) else ""

    head = [f'<th scope="col"{style(j)}>{html.escape(c)}</th>' for j, c in enumerate(table.header)]
    body = []
    for i, row in enumerate(table.rows):
        cells = []
        for j, cell in enumerate(row):
            numeric = table.alignment(j) is None and (cell in {"/", "-"} or _NUMBER.match(cell) is not None)
            text = html.escape(cell)
            if i in table.strong_rows and cell:
                text = f"<strong>{text}</strong>"
            klass = ' class="num"' if numeric else ""
            cells.append(f"<td{klass}{style(j)}>{text}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return _wrap(head, body)


def render_html(title: str, meta: str, sections: Sequence[Section], missing: Sequence[str]) -> str:
    """The whole report as one self-contained HTML page: title, ``meta`` line, contents, the "Not in this run"
    note listing ``missing`` inputs, then every section."""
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


def render_markdown(title: str, meta: str, sections: Sequence[Section], missing: Sequence[str]) -> str:
    """The Markdown twin of :func:`render_html` (GitHub Markdown; headings give the contents' anchors)."""
    out = [f"# {md_escape(title)}", "", md_escape(meta), ""]
    out.extend(f"- [{s.title}](#{slug(s.title)})" for s in sections)
    if missing:
        out += ["", "**Not in this run:** " + ", ".join(f"`{m}`" for m in missing)]
    for s in sections:
        out += ["", f"## {s.title}"]
        for part in s.parts:
            out += ["", part.md]
    return "\n".join(out) + "\n"
