"""One self-contained HTML report of a run directory, and a Markdown twin of it: what the report says (its
look is :mod:`editfollower.experiments.report_render`).

``build_report(run_dir, html_path)`` reads what the pipeline left in ``run_dir`` and writes

- ``html_path``: one HTML file that needs nothing else. Every figure is embedded as a base64 ``data:`` PNG, the
  CSS is inline, there is no script and no web font, and a Content-Security-Policy ``<meta>`` forbids the browser
  to fetch anything but ``data:`` images, so opening the file never makes a request off the machine.
- ``markdown_path`` (default: ``html_path`` with the suffix ``.md``): the same content as Markdown, the figures
  referenced by a path relative to the Markdown file (so it renders on GitHub or in an editor beside the run).

Sections, each included when its files exist (layout of ``run_dir``)::

    Verdict           benchmark/results.json (a few lines: which knobs work, accuracy against IDM, the cost of the
                      knob at factor 1, comfort and safety against the aims of editfollower.evaluation.knob, and which
                      checkpoint, benchmark/runs/<run_id>/model.pt, to hand to the ACC)
    Dataset summary   summary.txt, summary.png, labels.csv (counts of events by split x leader type)
    Benchmark tables  benchmark/results.json (the records, rendered as the tables the benchmark writes, by
                      editfollower.experiments.tables, with the benchmark's title and settings: accuracy, safety, and
                      every
                      Edit_ model against Edit_IDM and IDM at the same request)
    Controllability   controllability/controllability.json (the per-model summary, as summary.md shows it),
                      controllability/figures/**/*.png (SVG twins are ignored)
    Provenance        manifest.json (commands, versions, step times, start/finish, settings)

Every input is structured (JSON, CSV, PNG, plain text): the report renders the same objects the experiments
rendered into their own Markdown, and never parses Markdown back.

Expected files that are absent are listed in a "Not in this run" note; a directory with none of them is an error.
Without ``manifest.json`` the provenance section still records the versions of the process that built the report
and says that the commands are unknown.

Bad input: with ``strict=True`` (the default) a file that is present but unusable (a PNG that does not decode, a
JSON file that is not of the documented shape, a ``labels.csv`` without its columns, text that is not UTF-8)
raises :class:`~editfollower.core.errors.DataError` naming the file, before anything is written: a report that
silently lacks a figure is easy to misread. With ``strict=False`` such a file is skipped and the report shows a
visible note in its place (and :attr:`ReportResult.skipped` lists it). Both outputs are written atomically.
"""

from __future__ import annotations

import base64
import io
import json
import os
import platform
import shlex
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any
from urllib.parse import quote

import pandas as pd

from editfollower import __version__
from editfollower.core.errors import DataError
from editfollower.core.files import atomic_write
from editfollower.data.split import SPLITS
from editfollower.experiments.control_summary import read_control_summary
from editfollower.experiments.jsonfiles import read_json
from editfollower.experiments.records import RESULTS_JSON, Results, read_results
from editfollower.experiments.report_render import (
    Part,
    Section,
    bullets,
    error_note,
    figure,
    heading,
    paragraph,
    preformatted,
    render_html,
    render_markdown,
    table_part,
    text_table_html,
)
from editfollower.experiments.table_format import TextTable, text_table_markdown
from editfollower.experiments.verdict import verdict

__all__ = ["ReportResult", "build_report", "current_versions", "figure_caption"]

#: Expected inputs per section, relative to the run directory (what the "Not in this run" note lists).
DATASET_FILES = ("summary.txt", "summary.png", "labels.csv")
BENCHMARK_RESULTS = f"benchmark/{RESULTS_JSON}"
CONTROLLABILITY_JSON = "controllability/controllability.json"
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
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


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
        self.results: Results | None = None  # the benchmark's, once read (the verdict judges them)

    def rel(self, path: Path) -> str:
        return path.relative_to(self.run_dir).as_posix()

    def problem(self, section: Section, error: DataError) -> None:
        """Raise ``error`` (strict), or skip the file with a visible note."""
        if self.strict:
            raise error
        where = self.rel(error.path) if error.path is not None and error.path.is_relative_to(self.run_dir) else ""
        reason = str(error).removeprefix(f"{error.path}: ") if error.path is not None else str(error)
        self.skipped.append(f"{where}: {reason}" if where else reason)
        section.parts.append(error_note(f"Skipped {where}: {reason}" if where else f"Skipped: {reason}"))

    def read_text(self, path: Path) -> str:
        try:
            return path.read_text(encoding="utf-8")
        except UnicodeDecodeError as err:
            raise DataError(f"not UTF-8 text ({err.reason} at byte {err.start})", path) from err
        except OSError as err:
            raise DataError(f"cannot be read ({err.strerror})", path) from err

    def figure(self, section: Section, path: Path, caption: str) -> None:
        """Embed one PNG (as a data: URI in HTML, by relative path in Markdown)."""
        try:
            data, size = _read_png(path)
        except DataError as err:
            self.problem(section, err)
            return
        self.figures += 1
        uri = "data:image/png;base64," + base64.b64encode(data).decode("ascii")
        link = quote(_relative(path, self.markdown_dir))
        section.parts.append(figure(uri, size, caption, self.rel(path), link))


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


def _kv_table(header: tuple[str, str], items: Iterable[tuple[str, Any]]) -> TextTable:
    """Name-value rows, left-aligned (a version such as 2.1 is not a number to line up)."""
    return TextTable(header, tuple((str(k), _scalar(v)) for k, v in items), ("left", "left"))


def _scalar(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, ensure_ascii=False)


def _add_table(section: Section, table: TextTable) -> None:
    section.add(text_table_html(table), text_table_markdown(table))


def _dataset(ctx: _Context) -> Section | None:
    paths = {name: ctx.run_dir / name for name in DATASET_FILES}
    ctx.missing.extend(name for name, p in paths.items() if not p.is_file())
    if not any(p.is_file() for p in paths.values()):
        return None
    section = Section("dataset-summary", "Dataset summary")
    if paths["summary.txt"].is_file():
        try:
            section.parts.append(preformatted(ctx.read_text(paths["summary.txt"])))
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
            section.parts.append(heading("Events by split and leader type"))
            _add_table(section, table)
    return section


def _label_counts(path: Path) -> TextTable:
    """Counts of events by split (rows) x leader type (columns), with totals, from ``labels.csv``."""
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
    return TextTable(header, tuple(rows))


def _benchmark(ctx: _Context) -> Section | None:
    """The benchmark's title and settings, then both tables with their captions and notes, from its records."""
    path = ctx.run_dir / BENCHMARK_RESULTS
    if not path.is_file():
        ctx.missing.append(BENCHMARK_RESULTS)
        return None
    section = Section("benchmark-tables", "Benchmark tables")
    try:
        results = read_results(path)
    except DataError as err:
        ctx.problem(section, err)
        return section
    ctx.results = results
    if results.title:
        section.parts.append(heading(results.title))
    if results.about:
        section.parts.append(paragraph(results.about))
    section.parts.extend(table_part(table) for table in results.tables().values())
    return section


def _verdict(ctx: _Context) -> Section | None:
    """The ten-second summary of the benchmark's results (:func:`verdict`); None without usable results (the
    benchmark section says why). Built after :func:`_benchmark`, which reads them."""
    if ctx.results is None:
        return None
    section = Section("verdict", "Verdict")
    section.parts.append(
        paragraph([f"Means over the seeds of {BENCHMARK_RESULTS}; n/a: a figure that is not in the results."])
    )
    for title, lines in verdict(ctx.results.records, ctx.run_dir):
        section.parts += [heading(title), bullets(lines)]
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


def _controllability(ctx: _Context) -> Section | None:
    """The per-model summary (title, what the numbers mean, the table), then every figure."""
    summary_path = ctx.run_dir / CONTROLLABILITY_JSON
    root = ctx.run_dir / CONTROLLABILITY_FIGURES
    figures = sorted(root.rglob("*.png"), key=lambda p: _figure_order(p, root)) if root.is_dir() else []
    if not summary_path.is_file():
        ctx.missing.append(CONTROLLABILITY_JSON)
    if not figures:
        ctx.missing.append(CONTROLLABILITY_FIGURES + "/*.png")
    if not summary_path.is_file() and not figures:
        return None
    section = Section("controllability", "Controllability")
    if summary_path.is_file():
        try:
            summary = read_control_summary(summary_path)
        except DataError as err:
            ctx.problem(section, err)
        else:
            section.parts += [heading(summary.title), paragraph([summary.explanation()])]
            _add_table(section, summary.table())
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
    manifest = read_json(path)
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


def _provenance(ctx: _Context) -> Section:
    """Always present: the manifest when there is one, the versions of this process otherwise."""
    section = Section("provenance", "Provenance")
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
        section.parts += [
            paragraph(["Commands: unknown (no usable manifest.json in this run)."]),
            heading("Versions of the process that built this report"),
        ]
        _add_table(section, _kv_table(("package", "version"), current_versions().items()))
        return section

    commands = [c if isinstance(c, str) else shlex.join(c) for c in manifest.get("commands", [])]
    section.parts.append(heading("Commands"))
    section.parts.append(preformatted("\n".join(commands)) if commands else paragraph(["No commands recorded."]))
    timing = [(k, manifest[k]) for k in ("started", "finished") if k in manifest]
    duration = _duration(manifest.get("started"), manifest.get("finished"))
    if duration is not None:
        timing.append(("wall time", duration))
    if timing:
        _add_table(section, _kv_table(("run", "time"), timing))
    if manifest.get("versions"):
        section.parts.append(heading("Versions"))
        _add_table(section, _kv_table(("package", "version"), manifest["versions"].items()))
    if manifest.get("steps"):
        section.parts.append(heading("Steps"))
        _add_table(section, _steps_table(manifest["steps"]))
    if manifest.get("settings"):
        section.parts.append(heading("Settings"))
        section.parts.append(_json_block(manifest["settings"]))
    known = {"commands", "versions", "steps", "started", "finished", "settings"}
    other = {k: v for k, v in manifest.items() if k not in known}
    if other:
        section.parts.append(heading("Other manifest fields"))
        section.parts.append(_json_block(other))
    return section


def _steps_table(steps: list[dict[str, Any]]) -> TextTable:
    """The pipeline's stages with their seconds (and any other fields), and a bold total."""
    extra = sorted({k for s in steps for k in s} - {"name", "seconds"})
    rows = []
    for step in steps:
        seconds = step.get("seconds")
        rows.append(
            (str(step["name"]), "" if seconds is None else f"{seconds:.1f}", *(_scalar(step.get(k, "")) for k in extra))
        )
    total = sum(s.get("seconds") or 0.0 for s in steps)
    rows.append(("total", f"{total:.1f}", *("" for _ in extra)))
    return TextTable(("step", "seconds", *extra), tuple(rows), strong_rows=frozenset({len(rows) - 1}))


def _json_block(value: Any) -> Part:
    return preformatted(json.dumps(value, indent=2, ensure_ascii=False, sort_keys=True))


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
    built.insert(0, _verdict(ctx))  # first in the report, from the results the benchmark section read
    if not any(built) and not (run_dir / MANIFEST).is_file():
        expected = [*DATASET_FILES, BENCHMARK_RESULTS, CONTROLLABILITY_JSON, CONTROLLABILITY_FIGURES, MANIFEST]
        raise DataError(
            f"nothing to report: none of {', '.join(expected)} is in this directory (is it a run directory?)",
            run_dir,
        )
    sections = [s for s in built if s is not None] + [_provenance(ctx)]
    when = (generated_at or datetime.now(timezone.utc).astimezone()).isoformat(timespec="seconds")
    title = f"editfollower report: {run_dir.name}"
    meta = f"Run directory {run_dir}; generated at {when} by editfollower {__version__}."
    html_text = render_html(title, meta, sections, ctx.missing)
    md_text = render_markdown(title, meta, sections, ctx.missing)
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
