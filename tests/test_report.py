"""The HTML/Markdown report of a run directory: pipe tables, sections, bad input, self-containedness, and the page
as a real browser (headless Chromium via Selenium) renders it."""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from datetime import datetime, timezone
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote

import matplotlib
import pandas as pd
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from editfollower import __version__
from editfollower.core.errors import DataError
from editfollower.experiments.records import Results, write_results
from editfollower.experiments.report import build_report, figure_caption
from editfollower.experiments.report_render import table_html, text_table_html
from editfollower.experiments.tables import (
    Block,
    Cell,
    Column,
    Row,
    Table,
    TextTable,
    accuracy_table,
    text_table_markdown,
    to_markdown,
)
from tests.browser import headless_chromium, network_urls


def _record(name: str, metric: str | None, seed: int, **figures: float) -> dict:
    leaf = name if metric is None else f"edit_{name}_{metric}"
    return {"run_id": f"seed{seed}/{leaf}", "name": name, "conditioned": metric is not None, "metric": metric,
            "seed": seed, **figures}  # fmt: skip


#: Two seeds of IDM, LSTM and Edit_LSTM (speed), as the benchmark's results.json holds them.
RECORDS = [
    _record("idm", None, 0, spacing_mse=38.4, speed_mse=2.45, collision_rate=0.0, min_ttc_s=15.7),
    _record("idm", None, 1, spacing_mse=42.8, speed_mse=2.45, collision_rate=0.0, min_ttc_s=15.7),
    _record("lstm", None, 0, spacing_mse=40.0, speed_mse=2.6, courtesy_mse_speed=0.000853, min_ttc_s=9.05),
    _record("lstm", None, 1, spacing_mse=47.4, speed_mse=2.64, courtesy_mse_speed=0.000853, min_ttc_s=9.05),
    *(
        _record(
            "lstm",
            "speed",
            seed,
            spacing_mse=35.8,
            speed_mse=2.02,
            courtesy_mse=0.000523,
            courtesy_correlation=0.762,
            median_spacing_mse=52.9,
            collision_rate=0.0,
            min_ttc_s=13.1,
            sweep_spearman=1.0,
            wrong_way_fraction=0.0,
            behaved_ratio=2.1,
            time_gap_change_s=-0.31,
        )
        for seed in (0, 1)
    ),
]
RESULTS = Results(
    tuple(RECORDS),
    "Benchmark: 3 runs, 2 grouped split seeds, 6 events",
    ("editfollower 0.1.0; data fingerprint abc; models idm, lstm", 'Shared training config: {"epochs": 30}'),
)

CONTROLLABILITY = {
    "factors": [0.5, 0.75, 1.0, 1.25, 1.5],
    "split": "test",
    "models": [
        {
            "model": "Edit_LSTM (speed)",
            "summary": {
                "n_events": 6,
                "sweep_spearman": 0.9,
                "wrong_way_fraction": 0.1,
                "behaved_ratio": 2.1,
                "time_gap_change_s": -0.31,
                "time_gap_monotone": 1.0,
                "flat_fraction": None,
            },
            "events": [],
        }
    ],
}

FIGURES = ("time_gap_density", "requested_vs_behaved", "spearman_histogram", "case_edit_lstm", "sine_edit_lstm")

MANIFEST = {
    "commands": ["editfollower pipeline --out runs/fhwa", ["editfollower", "report", "runs/fhwa", "-o", "a b.html"]],
    "versions": {"editfollower": "0.1.0", "torch": "2.5.0", "python": "3.11.7", "numpy": "2.1", "platform": "Linux"},
    "steps": [{"name": "extract", "seconds": 1.25}, {"name": "train", "seconds": 100.0}],
    "started": "2025-01-01T10:00:00+00:00",
    "finished": "2025-01-01T10:02:00+00:00",
    "settings": {"seed": 0, "epochs": 30},
}


def _png(path: Path, width_in: float = 3.0, height_in: float = 2.0, dpi: int = 60) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(width_in, height_in), dpi=dpi)
    ax.plot([0, 1, 2], [0, 1, 0])
    ax.set_title(path.stem)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def make_run_dir(root: Path) -> Path:
    """A small but complete fake run directory: every file the report knows, real PNGs, the benchmark's files
    written from :data:`RECORDS` as the benchmark writes them."""
    run = root / "run"
    (run / "benchmark").mkdir(parents=True)
    (run / "summary.txt").write_text('Fake data: 6 events\n  <speed> & "gap"   columns\n')
    _png(run / "summary.png", width_in=20.0, height_in=2.0, dpi=100)  # 2000 px: wider than the page
    pd.DataFrame(
        {
            "event_id": [f"e{i}" for i in range(6)],
            "split": ["train", "train", "train", "val", "test", "test"],
            "leader_type": ["ACC", "ACC", "HV", "HV", "ACC", "HV"],
            "psi_speed": [0.1] * 6,
        }
    ).to_csv(run / "labels.csv", index=False)
    write_results(run / "benchmark", RESULTS)
    (run / "controllability" / "figures").mkdir(parents=True)
    (run / "controllability" / "controllability.json").write_text(json.dumps(CONTROLLABILITY))
    for name in FIGURES:
        _png(run / "controllability" / "figures" / f"{name}.png")
        (run / "controllability" / "figures" / f"{name}.svg").write_text("<svg xmlns='http://www.w3.org/2000/svg'/>")
    (run / "manifest.json").write_text(json.dumps(MANIFEST))
    return run


@pytest.fixture(scope="module")
def full_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_run_dir(tmp_path_factory.mktemp("report"))


@pytest.fixture
def run_copy(full_run: Path, tmp_path: Path) -> Path:
    """A copy of the full run that a test may break."""
    return Path(shutil.copytree(full_run, tmp_path / "run"))


class _References(HTMLParser):
    """Every URL a page could load or link: src/href-like attributes, url() and @import in CSS, meta refresh."""

    URL_ATTRIBUTES = frozenset(
        {"src", "href", "srcset", "poster", "data", "action", "formaction", "background", "cite", "ping", "manifest"}
    )

    def __init__(self) -> None:
        super().__init__()
        self.refs: list[str] = []
        self.tags: set[str] = set()
        self._in_style = False

    def _css(self, text: str) -> None:
        self.refs += re.findall(r"url\(\s*['\"]?([^'\")\s]+)", text)
        self.refs += re.findall(r"@import\s+['\"]([^'\"]+)", text)

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.add(tag)
        self._in_style = tag == "style"
        values = dict(attrs)
        for name, value in attrs:
            if value is None:
                continue
            if name in self.URL_ATTRIBUTES or name.endswith(":href"):
                self.refs.append(value)
            if name == "style":
                self._css(value)
        if tag == "meta" and (values.get("http-equiv") or "").lower() == "refresh":
            self.refs.append(values.get("content") or "")

    def handle_endtag(self, tag: str) -> None:
        self._in_style = False

    def handle_data(self, data: str) -> None:
        if self._in_style:
            self._css(data)


def external_references(html_text: str) -> list[str]:
    """References that are neither a data: URI nor a fragment of the page itself (so would leave the file)."""
    parser = _References()
    parser.feed(html_text)
    return [r for r in parser.refs if not (r.startswith("data:") or r.startswith("#"))]


# ---------------------------------------------------------------------------------------------------------------
# Rendering tables


def test_benchmark_table_html_groups_bold_and_numbers() -> None:
    out = table_html(accuracy_table(RECORDS))
    assert out.count('<tr class="group"><th colspan="5" scope="rowgroup"><em>') == 2
    assert "<em>Baseline Models</em>" in out and "<em>Speed-based Courtesy</em>" in out
    assert '<td class="num"><strong>40.6 ± 3.1</strong></td>' in out  # best of its block, sd over two seeds
    assert '<td class="num">43.7 ± 5.2</td>' in out
    assert '<td class="num"><strong>0.000523 ± 0</strong></td>' in out  # lower than its baseline's
    assert '<td class="num">/</td>' in out  # "does not apply" lines up with the numbers
    assert "<td>Edit_LSTM</td>" in out and "<td>LSTM (baseline)</td>" in out


def test_table_text_is_escaped() -> None:
    table = Table("c", (Column("x", "<x> & y", "lower"),), (Block("*B*", (Row("<b>m</b>", {"x": Cell.of([1.0])}),)),))
    out = table_html(table)
    assert "&lt;x&gt; &amp; y" in out and "&lt;b&gt;m&lt;/b&gt;" in out and "<b>" not in out
    assert "<em>*B*</em>" in out


def test_text_table_alignment_bold_and_escaping() -> None:
    table = TextTable(
        ("Model", "Spacing MSE", "Note"),
        (("<b>x</b> & y", "40.6 ± 3.1", "a | b"), ("total", "2", "")),
        ("left", "right"),
        strong_rows=frozenset({1}),
    )
    out = text_table_html(table)
    assert '<td style="text-align:left">&lt;b&gt;x&lt;/b&gt; &amp; y</td>' in out and "<b>" not in out
    assert '<td style="text-align:right">40.6 ± 3.1</td>' in out
    assert "<td>a | b</td>" in out  # no alignment, not a number: left as text
    assert '<td style="text-align:left"><strong>total</strong></td>' in out and "<td></td>" in out
    assert out.count("<tr>") == 3  # header + two body rows
    assert text_table_markdown(table).splitlines() == [
        "| Model | Spacing MSE | Note |",
        "|:---|---:|---|",
        "| <b>x</b> & y | 40.6 ± 3.1 | a \\| b |",
        "| **total** | **2** |  |",
    ]


def test_figure_captions() -> None:
    assert figure_caption(Path("case_edit_lstm_speed.png")) == "Case study on a real event: edit_lstm_speed"
    assert figure_caption(Path("sine_lstm.png")) == "Sine-wave lead speed: lstm"
    assert figure_caption(Path("time_gap_density.png")).startswith("Time-gap distribution")
    assert figure_caption(Path("other_plot.png")) == "Other plot"


def test_reference_checker_finds_remote_urls() -> None:
    bad = (
        '<img src="https://example.org/a.png"><a href="http://x.test/">x</a><div style="background:url(//cdn/x)">'
        "<style>@import 'http://fonts/x.css'; body{background:url(\"http://y/z\")}</style><img src='data:image/png;'>"
    )
    assert sorted(external_references(bad)) == sorted(
        ["https://example.org/a.png", "http://x.test/", "//cdn/x", "http://fonts/x.css", "http://y/z"]
    )


# ---------------------------------------------------------------------------------------------------------------
# The report of a run directory


def test_full_report(full_run: Path, tmp_path: Path) -> None:
    when = datetime(2025, 2, 3, 4, 5, 6, tzinfo=timezone.utc)
    result = build_report(full_run, tmp_path / "out" / "report.html", generated_at=when)
    assert result.sections == ("Verdict", "Dataset summary", "Benchmark tables", "Controllability", "Provenance")
    assert result.missing == () and result.skipped == ()
    assert result.figures == 1 + len(FIGURES)  # the SVG twins are not embedded
    assert result.markdown_path == tmp_path / "out" / "report.md"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["report.html", "report.md"]  # no temp files
    text = result.html_path.read_text()
    assert result.html_bytes == len(text.encode())
    assert "generated at 2025-02-03T04:05:06+00:00" in text
    for anchor in ("verdict", "dataset-summary", "benchmark-tables", "controllability", "provenance"):
        assert f'<a href="#{anchor}">' in text and f'<section id="{anchor}">' in text
    assert "Not in this run" not in text
    # Verdict: first, from the same records (Edit_LSTM's knob works; it has no factor-1 figure, so n/a).
    assert text.index('<section id="verdict">') < text.index('<section id="dataset-summary">')
    assert "<li>Edit_LSTM (speed): works</li>" in text and "<li>Edit_LSTM (speed) at factor 1: n/a</li>" in text
    # Dataset: escaped summary text, counts by split x leader type (train: 2 ACC, 1 HV).
    assert "&lt;speed&gt; &amp; &quot;gap&quot;" in text
    assert '<tr><td>train</td><td class="num">2</td><td class="num">1</td><td class="num">3</td></tr>' in text
    assert '<tr><td>all</td><td class="num">3</td><td class="num">3</td><td class="num">6</td></tr>' in text
    # Benchmark: the title and settings of results.json, both tables once each, with their notes.
    assert "<h3>Benchmark: 3 runs, 2 grouped split seeds, 6 events</h3>" in text
    assert "<p>editfollower 0.1.0; data fingerprint abc; models idm, lstm<br>\nShared training config: " in text
    assert text.count("Accuracy on the test split") == 1 and text.count("Safety, leak-free") == 1
    assert '<th scope="col">Spacing MSE [m^2]</th>' in text
    assert '<td class="num"><strong>40.6 ± 3.1</strong></td>' in text
    assert "Edit_LSTM (speed) gains only through the leak" in text and "The knob works" in text
    # Controllability: the summary table and the five figures in their fixed order, with captions.
    assert "<h3>Controllability of the psi knob (test split)</h3>" in text
    assert '<th scope="col" style="text-align:right">mean per-event Spearman</th>' in text
    assert '<td>Edit_LSTM (speed)</td><td style="text-align:right">6</td>' in text
    order = [text.index(f"controllability/figures/{name}.png") for name in FIGURES]
    assert order == sorted(order)
    assert "Case study on a real event: edit_lstm" in text
    # Provenance: commands (a list of arguments is quoted), start/finish, versions, steps with their total.
    assert "editfollower pipeline --out runs/fhwa\neditfollower report runs/fhwa -o &#x27;a b.html&#x27;" in text
    assert "120.0 s (2.0 min)" in text
    assert '<td><strong>total</strong></td><td class="num"><strong>101.2</strong></td>' in text
    assert '<td style="text-align:left">torch</td><td style="text-align:left">2.5.0</td>' in text
    assert external_references(text) == []


def test_markdown_twin_links_existing_figures(full_run: Path, tmp_path: Path) -> None:
    md_path = tmp_path / "elsewhere" / "r.md"
    result = build_report(full_run, tmp_path / "r.html", md_path)
    md = md_path.read_text()
    assert result.markdown_path == md_path
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert len(links) == result.figures
    for link in links:
        assert not link.startswith("/") and (md_path.parent / unquote(link)).resolve().is_file()
    assert "data:image" not in md
    assert "| IDM | **40.6 ± 3.1** | **2.45 ± 0** | / | / |" in md
    assert "### Benchmark: 3 runs" in md and "- [Controllability](#controllability)" in md


def test_report_tables_are_the_benchmark_tables(full_run: Path, tmp_path: Path) -> None:
    """The report renders the same tables the benchmark wrote, from the same records: its Markdown holds each
    table file as it is, and benchmark.md is the report's benchmark section."""
    md = build_report(full_run, tmp_path / "r.html").markdown_path.read_text()
    for name, table in RESULTS.tables().items():
        written = (full_run / "benchmark" / f"table_{name}.md").read_text()
        assert written == to_markdown(table) and written.rstrip("\n") in md
    section = md.split("## Benchmark tables\n\n")[1].split("\n\n## ")[0]
    benchmark_md = (full_run / "benchmark" / "benchmark.md").read_text()
    assert section.replace("### ", "# ", 1).replace("\n\n", "\n") == benchmark_md.replace("\n\n", "\n").rstrip()


def test_every_edit_model_is_judged_against_edit_idm_at_the_same_request(tmp_path: Path) -> None:
    """With Edit_IDM runs in the records, the report shows their rows with the other Edit_ models and the table
    of spacing MSE ratios to Edit_IDM (same metric, request row and seed) next to those to plain IDM."""
    edit_idm = [
        _record("idm", "speed", seed, spacing_mse=30.0, median_spacing_mse=40.0, history_spacing_mse=45.0)
        for seed in (0, 1)
    ]
    run = tmp_path / "run"
    write_results(run / "benchmark", Results((*RECORDS, *edit_idm), "Benchmark with Edit_IDM"))
    result = build_report(run, tmp_path / "r.html")
    text = result.html_path.read_text()
    assert "Spacing MSE at equal requests" in text
    assert '<th scope="col">vs Edit_IDM, median psi</th>' in text and '<th scope="col">vs IDM, median psi</th>' in text
    before_training = text[: text.index("Training, mean ± sd")]  # the training table comes after it
    rows = re.findall(r"<tr><td>(Edit_[A-Z_]+)</td>(.*?)</tr>", before_training)
    equal = [(label, re.findall(r'<td class="num">(?:<strong>)?([^<]*)', cells)) for label, cells in rows][-2:]
    # Edit_LSTM: 35.8 / 30 with the recorded psi, 52.9 / 40 at the median, no history figure of its own;
    # against IDM (38.4 and 42.8 m^2 over the two seeds) Edit_IDM's 30 is 0.781 and 0.701
    assert equal == [
        ("Edit_IDM", ["/", "/", "/", "0.741 ± 0.057", "0.988 ± 0.076", "1.11 ± 0.085"]),
        ("Edit_LSTM", ["1.19 ± 0", "1.32 ± 0", "-", "0.884 ± 0.068", "1.31 ± 0.1", "-"]),
    ]
    assert "Edit_LSTM (speed) does not beat Edit_IDM at the same request: ratio recorded psi 1.19, median" in text
    assert "<td>Edit_IDM</td>" in text.split("Accuracy on the test split")[1].split("Safety, leak-free")[0]
    md = result.markdown_path.read_text()
    assert "| Edit_IDM | / | / | / | **0.741 ± 0.057** | **0.988 ± 0.076** | 1.11 ± 0.085 |" in md


def test_missing_sections_are_listed(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "summary.txt").write_text("only a summary\n")
    result = build_report(run, tmp_path / "report.html")
    assert result.sections == ("Dataset summary", "Provenance")
    assert result.missing == (
        "summary.png",
        "labels.csv",
        "benchmark/results.json",
        "controllability/controllability.json",
        "controllability/figures/*.png",
        "manifest.json",
    )
    text = result.html_path.read_text()
    assert '<div class="note" id="not-in-this-run"><strong>Not in this run:</strong>' in text
    assert "<li><code>controllability/controllability.json</code></li>" in text
    # No manifest: the versions of this process, and the commands said to be unknown.
    cells = re.sub(r"<td[^>]*>", "<td>", text)
    assert "Commands: unknown" in text and f"<td>editfollower</td><td>{__version__}</td>" in cells
    assert "<td>python</td>" in cells and "<td>torch</td>" in cells
    assert "**Not in this run:** `summary.png`" in result.markdown_path.read_text()


def test_empty_or_absent_run_dir_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "empty" / "controllability").mkdir(parents=True)  # an empty folder is not a result
    with pytest.raises(DataError, match="nothing to report") as err:
        build_report(tmp_path / "empty", tmp_path / "r.html")
    assert err.value.path == (tmp_path / "empty").resolve()
    with pytest.raises(DataError, match="does not exist"):
        build_report(tmp_path / "nope", tmp_path / "r.html")
    assert not (tmp_path / "r.html").exists() and not (tmp_path / "r.md").exists()
    with pytest.raises(DataError, match="is a directory"):
        build_report(tmp_path / "empty", tmp_path)


def test_corrupt_png_strict_raises_and_lenient_skips_with_note(run_copy: Path, tmp_path: Path) -> None:
    bad = run_copy / "controllability" / "figures" / "sine_edit_lstm.png"
    bad.write_bytes(bad.read_bytes()[:200])  # a valid signature and header, truncated image data
    with pytest.raises(DataError, match="sine_edit_lstm.png: not a readable PNG") as err:
        build_report(run_copy, tmp_path / "r.html")
    assert err.value.path == bad.resolve()
    assert not (tmp_path / "r.html").exists()  # nothing written on error
    (run_copy / "summary.png").write_bytes(b"GIF89a not a png")
    with pytest.raises(DataError, match="summary.png: not a PNG image"):
        build_report(run_copy, tmp_path / "r.html")

    result = build_report(run_copy, tmp_path / "r.html", strict=False)
    assert result.figures == len(FIGURES) - 1
    assert [s.split(":")[0] for s in result.skipped] == ["summary.png", "controllability/figures/sine_edit_lstm.png"]
    text = result.html_path.read_text()
    assert '<p class="note error">Skipped summary.png: not a PNG image (no PNG signature)</p>' in text
    assert "Skipped controllability/figures/sine_edit_lstm.png: not a readable PNG image" in text


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ('{"commands": ["a"', "not valid JSON"),
        ("[1, 2]", "must hold a JSON object"),
        ('{"commands": "editfollower pipeline"}', "'commands' must be a list"),
        ('{"steps": [{"name": "x", "seconds": "fast"}]}', "'seconds' must be a number"),
    ],
)
def test_corrupt_manifest_raises_naming_the_file(run_copy: Path, tmp_path: Path, content: str, message: str) -> None:
    (run_copy / "manifest.json").write_text(content)
    with pytest.raises(DataError, match=re.escape(message)) as err:
        build_report(run_copy, tmp_path / "r.html")
    assert err.value.path == (run_copy / "manifest.json").resolve()
    result = build_report(run_copy, tmp_path / "r.html", strict=False)
    text = result.html_path.read_text()
    assert "Skipped manifest.json:" in text and "Commands: unknown" in text


def test_bad_labels_and_tables_name_the_file(run_copy: Path, tmp_path: Path) -> None:
    pd.DataFrame({"event_id": ["a"], "psi_speed": [0.1]}).to_csv(run_copy / "labels.csv", index=False)
    with pytest.raises(DataError, match=r"labels.csv: lacks the column\(s\) split, leader_type"):
        build_report(run_copy, tmp_path / "r.html")
    (run_copy / "labels.csv").unlink()
    results = run_copy / "benchmark" / "results.json"
    results.write_bytes(b'{"records": ["\xff\xfe"]}')
    with pytest.raises(DataError, match="results.json: not UTF-8"):
        build_report(run_copy, tmp_path / "r.html")
    results.write_text(json.dumps({"records": [{"name": "idm", "seed": 0}]}))
    with pytest.raises(DataError, match="results.json: record 0 lacks conditioned, metric"):
        build_report(run_copy, tmp_path / "r.html")
    (run_copy / "controllability" / "controllability.json").write_text('{"factors": "0.5"}')
    lenient = build_report(run_copy, tmp_path / "r.html", strict=False)
    assert [s.split(":")[0] for s in lenient.skipped] == [
        "benchmark/results.json",
        "controllability/controllability.json",
    ]


# ---------------------------------------------------------------------------------------------------------------
# A real browser


def _local(url: str) -> bool:
    return url.startswith(("file:", "data:"))


def test_report_in_headless_chromium(full_run: Path, tmp_path: Path) -> None:
    result = build_report(full_run, tmp_path / "report.html")
    probe = tmp_path / "probe.html"  # a page that does fetch off the machine: proves the network check can fail
    probe.write_text('<!DOCTYPE html><img src="http://127.0.0.1:9/probe.png">')
    driver = headless_chromium(tmp_path / "chromium-profile")  # skips when selenium or chromium is missing
    from selenium.webdriver.common.by import By

    start = time.perf_counter()
    try:
        driver.get(result.html_path.as_uri())
        assert driver.title == f"editfollower report: {full_run.name}"
        images = driver.execute_script(
            "return Array.from(document.images).map(i => ({ok: i.complete && i.naturalWidth > 0, alt: i.alt,"
            " natural: i.naturalWidth, shown: i.getBoundingClientRect().width}))"
        )
        assert len(images) == result.figures == 1 + len(FIGURES)
        assert all(image["ok"] for image in images), images
        page_width = driver.execute_script("return document.body.clientWidth")
        wide = images[0]  # summary.png, 2000 px: scaled down to the page by max-width
        assert wide["natural"] == 2000 and 0 < wide["shown"] <= page_width < 2000

        # labels counts, accuracy, safety, equal requests, training, controllability, start/finish, versions, steps
        assert len(driver.find_elements(By.TAG_NAME, "table")) == 9
        assert driver.find_elements(By.XPATH, "//th[normalize-space()='Spacing MSE [m^2]']")
        assert driver.find_elements(By.XPATH, "//td/strong[normalize-space()='40.6 ± 3.1']")
        assert driver.find_element(By.CSS_SELECTOR, "#controllability h2").text == "Controllability"

        resources = driver.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
        assert [r for r in resources if not _local(r)] == []
        urls = network_urls(driver)
        assert result.html_path.as_uri() in urls  # the log does record this page's requests
        assert [u for u in urls if not _local(u)] == []

        height = driver.execute_script("return document.documentElement.scrollHeight")
        driver.set_window_size(1280, min(height + 150, 6000))
        shot = tmp_path / "report.png"
        assert driver.save_screenshot(str(shot)) and shot.stat().st_size > 10_000
        if os.environ.get("EDITFOLLOWER_REPORT_SCREENSHOT"):  # to look at it by hand
            shutil.copy(shot, os.environ["EDITFOLLOWER_REPORT_SCREENSHOT"])

        driver.get(probe.as_uri())
        driver.execute_script("return document.readyState")
        assert "http://127.0.0.1:9/probe.png" in network_urls(driver)
    finally:
        driver.quit()
    assert time.perf_counter() - start < 30
