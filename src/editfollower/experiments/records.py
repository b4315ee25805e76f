"""The benchmark's results on disk: one flat record per run and seed, and every file written from them.

Layout of a benchmark directory ``OUT`` (the part this module writes and reads)::

    OUT/results.json                   {"title", "about", "records"}: the records and the lines saying how they
                                       were made (what the report reads back)
    OUT/results.csv                    the records as a table
    OUT/table_accuracy.{md,csv,tex}    the paper's table (editfollower.experiments.tables.accuracy_table)
    OUT/table_safety.{md,csv,tex}      safety, leak-free and controllability
    (editfollower.experiments.tables.safety_table)
    OUT/table_equal_requests.{md,csv,tex}  every Edit_ model against Edit_IDM and IDM at the same request
    OUT/table_training.{md,csv,tex}    epochs, the kept epoch, and the epochs and minutes to meet the aims
    OUT/benchmark.md                   the title, the lines and the tables

Both the files here and the report render the tables of :func:`editfollower.experiments.tables.benchmark_tables` from
the
same records. The module needs no torch, so a report of a finished run starts quickly.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from editfollower.core.errors import DataError, EditFollowerError
from editfollower.core.files import atomic_write
from editfollower.experiments.jsonfiles import read_json, write_json
from editfollower.experiments.tables import Table, benchmark_tables, to_markdown, write_table

RESULTS_JSON = "results.json"
#: Keys every record has (the tables group by them).
RECORD_KEYS = ("name", "conditioned", "metric", "seed")


@dataclass(frozen=True)
class Results:
    """The benchmark's records and what introduces them.

    Attributes:
        records: one flat dict per run and seed (:func:`editfollower.experiments.evaluate.flatten_evaluation`
            plus ``run_id``, ``seed``, the training figures ``train_*`` and ``eval_seconds``).
        title: the heading of ``benchmark.md`` and of the report's benchmark section.
        about: lines under the title: versions, settings, the time the invocation took.
    """

    records: tuple[Mapping[str, Any], ...]
    title: str
    about: tuple[str, ...] = ()

    def tables(self) -> dict[str, Table]:
        """The tables by name (:func:`editfollower.experiments.tables.benchmark_tables`)."""
        return benchmark_tables(self.records)


def write_results(out: str | Path, results: Results) -> dict[str, Path]:
    """``results.json``, ``results.csv``, the tables (Markdown, CSV, LaTeX) and ``benchmark.md`` into ``out``;
    returns the paths by name (``results_json``, ``table_accuracy_md``, ``benchmark_md``...)."""
    out = Path(out)
    if not results.records:
        raise EditFollowerError(f"{out}: no evaluated run to build tables from")
    files: dict[str, Path] = {}
    frame = pd.DataFrame(list(results.records))
    files["results_csv"] = atomic_write(out / "results.csv", lambda tmp: frame.to_csv(tmp, index=False), ".csv")
    files["results_json"] = write_json(
        out / RESULTS_JSON, {"title": results.title, "about": list(results.about), "records": list(results.records)}
    )
    tables = results.tables()
    for key, table in tables.items():
        for fmt, path in write_table(table, out / f"table_{key}").items():
            files[f"table_{key}_{fmt}"] = path
    about = [*results.about, ""] if results.about else []
    text = "\n".join([f"# {results.title}", "", *about, *(to_markdown(t) for t in tables.values())])
    files["benchmark_md"] = atomic_write(out / "benchmark.md", lambda tmp: tmp.write_text(text), ".md")
    return files


def read_results(path: str | Path) -> Results:
    """The results in ``path`` (a ``results.json``), checked against the shape :func:`write_results` writes.

    A file from before the title and lines were kept holds only ``records``: its title is empty.

    Raises:
        DataError: naming the file, when it cannot be read or lacks the records the tables need.
    """
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("records"), list) or not data["records"]:
        raise DataError("must hold a JSON object with a non-empty list of 'records'", path)
    for i, record in enumerate(data["records"]):
        absent = [k for k in RECORD_KEYS if not isinstance(record, dict) or k not in record]
        if absent:
            raise DataError(f"record {i} lacks {', '.join(absent)}", path)
    title, about = data.get("title", ""), data.get("about", [])
    if not isinstance(title, str) or not isinstance(about, list) or not all(isinstance(x, str) for x in about):
        raise DataError("'title' must be text and 'about' a list of lines", path)
    return Results(tuple(data["records"]), title, tuple(about))
