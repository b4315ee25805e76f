"""The event store: Parquet, one row per event, arrays as list columns; one file, or a directory of parts.

Every Parquet file carries a schema name and version in its key-value metadata and is refused on read if either
differs, so a file from another tool or another version of this one fails with a clear error instead of wrong
numbers. Writes go to a temporary file beside the target and are renamed into place: a crash never leaves a
half-written store, and an existing store is replaced only by a complete one. Reading gives back bit-identical
events.

A *parts directory* is the resumable form for large extractions: one part per unit of work (a source file or a
recording), each written atomically as soon as its unit is done, readable as one dataset by
``pyarrow.dataset.dataset(directory)``. Beside the parts it holds ``_editfollower.json`` (the manifest: what was
extracted, with which settings, the parts in order, and whether the extraction finished) and ``_skipped.csv``
(the files that gave no part). Both names start with ``_`` so that ``pyarrow.dataset`` skips them, as it skips
the ``.``-prefixed temporaries. :func:`read_events` and :func:`read_metadata` accept either form.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from editfollower.core import files
from editfollower.core.errors import DataError, SchemaError
from editfollower.core.files import LOCK_NAME, atomic_write
from editfollower.core.types import Event
from editfollower.data.common import Criteria
from editfollower.data.plausibility import check_event_fields, check_events

SCHEMA_NAME = "editfollower.events"
SCHEMA_VERSION = 2  # 2 adds the ``meta`` column
#: versions this reader reads: a version 1 store (no ``meta``) reads as events with empty ``meta``
READABLE_VERSIONS = (1, 2)
ARRAY_FIELDS = ("gap", "v_follower", "v_leader", "a_follower", "a_leader")
STRING_FIELDS = (
    "event_id",
    "source",
    "recording",
    "follower_id",
    "leader_id",
    "follower_class",
    "leader_class",
    "leader_type",
)
FLOAT_FIELDS = ("dt", "t0", "follower_length", "leader_length")

SCHEMA = pa.schema(
    [pa.field(name, pa.string(), nullable=False) for name in STRING_FIELDS]
    + [pa.field(name, pa.float64(), nullable=False) for name in FLOAT_FIELDS]
    + [pa.field(name, pa.large_list(pa.float64()), nullable=False) for name in ARRAY_FIELDS]
    + [pa.field("meta", pa.string(), nullable=False)]  # a JSON object of str -> str, "{}" for none
)

PARTS_SCHEMA_NAME = "editfollower.event-parts"
MANIFEST_NAME = "_editfollower.json"
PARTS_SKIPPED_NAME = "_skipped.csv"
SKIPPED_COLUMNS = ("file", "kind", "exception", "reason")
_PART = re.compile(r"part-[A-Za-z0-9._-]+\.parquet")
#: files.atomic_write names its temporaries ``.<target name>.<8 mkstemp characters>.tmp<suffix>``
_TEMPORARY = r"\.(?:{name})\.[a-z0-9_]{{8}}\.tmp(?:\.[A-Za-z0-9]+)?"


def events_to_table(events: Sequence[Event], metadata: dict[str, Any] | None = None) -> pa.Table:
    """Events as an Arrow table of :data:`SCHEMA` with the schema stamp (and ``metadata``) in its metadata."""
    columns: dict[str, pa.Array] = {}
    for name in STRING_FIELDS:
        columns[name] = pa.array([getattr(e, name) for e in events], pa.string())
    for name in FLOAT_FIELDS:
        columns[name] = pa.array(np.array([getattr(e, name) for e in events], dtype=np.float64), pa.float64())
    lengths = np.array([e.n_samples for e in events], dtype=np.int64)
    offsets = pa.array(np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64), pa.int64())
    for name in ARRAY_FIELDS:
        values = np.concatenate([getattr(e, name) for e in events]) if events else np.zeros(0)
        columns[name] = pa.LargeListArray.from_arrays(offsets, pa.array(values, pa.float64()))
    columns["meta"] = pa.array([json.dumps(e.meta, sort_keys=True) for e in events], pa.string())
    stamp = {
        "schema": SCHEMA_NAME,
        "schema_version": str(SCHEMA_VERSION),
        "metadata": json.dumps(metadata or {}, sort_keys=True),
    }
    schema = SCHEMA.with_metadata({f"editfollower.{k}".encode(): v.encode() for k, v in stamp.items()})
    return pa.Table.from_arrays([columns[f.name] for f in SCHEMA], schema=schema)


def write_events(path: str | Path, events: Sequence[Event], metadata: dict[str, Any] | None = None) -> Path:
    """Write ``events`` to the Parquet store ``path`` atomically.

    Args:
        path: target file (``.parquet``); its directory is created if needed.
        events: the events; their ids must be unique.
        metadata: JSON-serialisable facts to keep with the store (criteria, sources, command line...).
    """
    ids = [e.event_id for e in events]
    if len(set(ids)) != len(ids):
        raise DataError("refusing to write a store with duplicate event ids", path)
    check_event_fields(path, events)  # what the reader refuses is never written
    table = events_to_table(events, metadata)
    # the same events give the same bytes: a resumed parts directory equals an uninterrupted one; page checksums
    # let a read tell a flipped bit from data
    return atomic_write(
        path, lambda tmp: pq.write_table(table, tmp, compression="zstd", write_page_checksum=True), suffix=".parquet"
    )


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The ``metadata`` dict stored with the events of ``path``, a store file or a parts directory.

    Raises:
        DataError: as :func:`read_events`.
    """
    if Path(path).is_dir():
        return dict(read_manifest(path, complete=True)["metadata"])
    return _stamped_metadata(path, _check_schema(path, _open(path).schema_arrow))


def _stamped_metadata(path: str | Path, stamp: dict[str, str]) -> dict[str, Any]:
    """The metadata dict of a store file's schema stamp, refused (a DataError naming the file) unless it is a JSON
    object."""
    try:
        metadata = json.loads(stamp.get("metadata", "{}"))
    except ValueError as error:
        raise DataError(f"the store's metadata stamp is not JSON ({error})", path) from None
    if not isinstance(metadata, dict):
        raise DataError(f"the store's metadata stamp is a JSON {type(metadata).__name__}, not an object", path)
    return metadata


def read_events(path: str | Path) -> list[Event]:
    """Read every event of the store ``path``: one Parquet file, or a finished parts directory (parts in order).

    Raises:
        DataError: the file is missing, truncated or not Parquet; it holds a null, a repeated event id, an
            implausible value (:func:`~editfollower.data.plausibility.check_events`) or a malformed metadata stamp;
            a parts directory is not finished, or its manifest is malformed or names parts outside it.
        SchemaError: the file is not an editfollower event store, of another schema version, or a column is of
            another type.
    """
    path = Path(path)
    if not path.is_dir():
        return _read_file(path)
    manifest = read_manifest(path, complete=True)
    events = [event for name in manifest["parts"] for event in _read_file(path / name)]
    _refuse_duplicates(path, [e.event_id for e in events])  # each part is unique; so must the whole be
    return events


def _refuse_duplicates(path: str | Path, ids: Sequence[str]) -> None:
    """Refuse a store whose event ids repeat (the writers refuse to write one; ``event:...#id`` needs them unique)."""
    seen: set[str] = set()
    for event_id in ids:
        if event_id in seen:
            raise DataError(f"event id {event_id!r} occurs more than once: a crafted or merged store?", path)
        seen.add(event_id)


def _check_values(path: str | Path, table: pa.Table) -> None:
    """Refuse a table holding a null (a scalar, a list, or a list's element): the writer never stores one."""
    for name in table.column_names:
        column = table.column(name)
        nulls = column.null_count
        if not nulls and name in ARRAY_FIELDS:
            nulls = sum(chunk.values.null_count for chunk in column.chunks)
        if nulls:
            raise DataError(f"column {name} holds {nulls} null value(s): not written by editfollower", path)


def _read_file(path: Path) -> list[Event]:
    """The events of one store file, refused whole (a DataError naming it) if any part of it does not decode
    or any stored value is implausible (:mod:`editfollower.data.plausibility`)."""
    file = _open(path)
    _stamped_metadata(path, _check_schema(path, file.schema_arrow))
    try:
        table = file.read()
        _check_values(path, table)
        events = _decode(table)
    except DataError:
        raise
    except (pa.ArrowException, OSError, UnicodeDecodeError, ValueError, TypeError) as error:
        raise DataError(f"cannot read the event store ({type(error).__name__}: {error})", path) from None
    _refuse_duplicates(path, [e.event_id for e in events])
    check_events(path, events)
    return events


def _decode(table: pa.Table) -> list[Event]:
    """Events from a store table, one per row."""
    n = table.num_rows
    scalars = {name: table.column(name).to_pylist() for name in STRING_FIELDS + FLOAT_FIELDS}
    arrays = {}
    for name in ARRAY_FIELDS:
        column = table.column(name).combine_chunks()
        offsets = column.offsets.to_numpy()
        values = column.values.to_numpy(zero_copy_only=False)
        arrays[name] = [values[offsets[i] : offsets[i + 1]].copy() for i in range(n)]
    events = []
    metas = [_decode_meta(text) for text in table.column("meta").to_pylist()] if "meta" in table.column_names else None
    for i in range(n):
        fields = {name: scalars[name][i] for name in scalars}
        fields.update({name: arrays[name][i] for name in ARRAY_FIELDS})
        events.append(Event(**fields, meta=metas[i] if metas else {}))
    return events


def _decode_meta(text: str) -> dict[str, str]:
    """One ``meta`` cell: a JSON object of str -> str (a ValueError otherwise, which the reader reports)."""
    meta = json.loads(text)
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise ValueError(f"a meta cell is not a JSON object of strings: {text[:80]!r}")
    return meta


def read_event_ids(path: str | Path) -> list[str]:
    """The ``event_id`` column of one store file (cheap: no arrays are read)."""
    file = _open(path)
    _check_schema(path, file.schema_arrow)
    try:
        table = file.read(columns=["event_id"])
    except (pa.ArrowException, OSError) as error:
        raise DataError(f"cannot read the event store ({error})", path) from None
    _check_values(path, table)
    ids = table.column("event_id").to_pylist()
    _refuse_duplicates(path, ids)
    return ids


def _open(path: str | Path) -> pq.ParquetFile:
    path = Path(path)
    if not path.is_file():
        raise DataError("no such event store", path)
    try:
        return pq.ParquetFile(path, page_checksum_verification=True)
    except (pa.ArrowException, OSError) as error:
        raise DataError(f"not a readable Parquet file, truncated or corrupt? ({error})", path) from None


def _check_schema(path: str | Path, schema: pa.Schema) -> dict[str, str]:
    raw = schema.metadata or {}
    stamp = {k.decode()[len("editfollower.") :]: v.decode() for k, v in raw.items() if k.startswith(b"editfollower.")}
    if stamp.get("schema") != SCHEMA_NAME:
        raise SchemaError("not an editfollower event store (no editfollower schema stamp)", path)
    if stamp.get("schema_version") not in [str(v) for v in READABLE_VERSIONS]:
        raise SchemaError(
            f"event store of schema version {stamp.get('schema_version')}, this editfollower reads version(s) "
            f"{', '.join(map(str, READABLE_VERSIONS))}: re-extract the events with this version",
            path,
        )
    expected_fields = [f for f in SCHEMA if f.name != "meta" or stamp["schema_version"] != "1"]
    missing = [f.name for f in expected_fields if f.name not in schema.names]
    if missing:
        raise SchemaError(f"event store lacks column(s) {', '.join(missing)}", path)
    for expected in expected_fields:
        found = schema.field(expected.name).type
        if found != expected.type:
            raise SchemaError(f"column {expected.name} is of type {found}, the event store's is {expected.type}", path)
    return stamp


# ------------------------------------------------------------------------------------------------ parts directory


def part_name(unit: str) -> str:
    """The part file name of a unit, from its path relative to the input (stable across runs and machines).

    A readable slug of the path plus a hash of it, so two paths never share a part even where their slugs agree.
    """
    slug = re.sub(r"[^A-Za-z0-9._-]+", "_", unit).strip("._")[:80] or "unit"
    digest = hashlib.sha1(unit.encode()).hexdigest()[:10]
    return f"part-{slug}-{digest}.parquet"


def is_parts_directory(path: str | Path) -> bool:
    """Whether ``path`` is a directory holding a parts manifest."""
    return (Path(path) / MANIFEST_NAME).is_file()


def read_manifest(directory: str | Path, complete: bool = False) -> dict[str, Any]:
    """The manifest of a parts directory.

    Args:
        directory: the parts directory.
        complete: refuse a directory whose extraction has not finished (for readers of the events).

    Raises:
        DataError: no manifest, an unreadable one, or (``complete``) an unfinished extraction.
        SchemaError: a manifest of another tool or version.
    """
    path = Path(directory) / MANIFEST_NAME
    if not path.is_file():
        raise DataError(
            f"no such event store: a directory without {MANIFEST_NAME} (not an editfollower parts directory)",
            directory,
        )
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise DataError(f"cannot read the parts manifest ({error})", path) from None
    if not isinstance(manifest, dict) or manifest.get("schema") != PARTS_SCHEMA_NAME:
        raise SchemaError("not an editfollower parts manifest", path)
    if manifest.get("schema_version") not in READABLE_VERSIONS:
        raise SchemaError(
            f"parts directory of schema version {manifest.get('schema_version')}, this editfollower reads version(s) "
            f"{', '.join(map(str, READABLE_VERSIONS))}: re-extract the events with this version",
            directory,
        )
    _check_manifest(path, manifest)
    if complete and not manifest.get("complete"):
        raise DataError(
            "the extraction into this parts directory has not finished (interrupted?): run the same "
            "`editfollower extract ... --parts` again to extract the missing parts",
            directory,
        )
    return manifest


def _check_manifest(path: Path, manifest: dict[str, Any]) -> None:
    """Refuse a manifest not of the form :func:`write_manifest` writes: ``complete`` a bool, ``metadata`` an object,
    ``parts`` a list of distinct part file names, each a file directly in the manifest's folder."""
    if not isinstance(manifest.get("complete"), bool):
        raise DataError(f"the manifest's 'complete' is {manifest.get('complete')!r:.80}, not true or false", path)
    if not isinstance(manifest.get("metadata"), dict):
        raise DataError("the manifest's 'metadata' is not a JSON object", path)
    parts = manifest.get("parts")
    if not isinstance(parts, list):
        raise DataError(f"the manifest's 'parts' is {parts!r:.80}, not a list of part file names", path)
    folder = path.parent.resolve()
    for name in parts:
        # a name is a bare part-*.parquet (no separator, so no '..' or absolute path), and no link leads out
        if not isinstance(name, str) or not _PART.fullmatch(name) or (folder / name).resolve().parent != folder:
            raise DataError(f"the manifest names {name!r:.80}, not a part file inside {folder}", path)
    if len(set(parts)) != len(parts):
        raise DataError("the manifest names a part more than once", path)


def write_manifest(
    directory: str | Path, metadata: dict[str, Any], parts: Sequence[str] = (), complete: bool = False
) -> Path:
    """Write the manifest of a parts directory atomically.

    Args:
        directory: the parts directory (created if needed).
        metadata: what :func:`read_metadata` gives back (source, criteria, options, skipped files...).
        parts: the part file names in the order of their units.
        complete: True once every unit has been tried.
    """
    manifest = {
        "schema": PARTS_SCHEMA_NAME,
        "schema_version": SCHEMA_VERSION,
        "complete": bool(complete),
        "parts": list(parts),
        "metadata": metadata,
    }
    text = json.dumps(manifest, indent=1, sort_keys=True, default=str) + "\n"
    return atomic_write(Path(directory) / MANIFEST_NAME, lambda tmp: tmp.write_text(text))


def extraction_metadata(source: str, path: str | Path, criteria: Criteria, options: dict[str, Any]) -> dict[str, Any]:
    """The facts that define an extraction's result (source, input, criteria, options, version), JSON-ready."""
    from editfollower import __version__

    return {
        "source": source,
        "path": str(path),
        "criteria": vars(criteria),
        "options": {k: list(v) if isinstance(v, tuple) else v for k, v in options.items()},
        "editfollower_version": __version__,
    }


def require_same_settings(directory: str | Path, identity: dict[str, Any]) -> None:
    """Refuse to resume a parts directory extracted from another source or input, or with other criteria,
    options or version (``identity``: :func:`extraction_metadata` of this run); a new directory passes."""
    if not is_parts_directory(directory):
        return
    stored = read_manifest(directory)["metadata"]
    differ = [key for key, value in identity.items() if stored.get(key) != value]
    if differ:
        details = "; ".join(f"{key}: {stored.get(key)!r} there, {identity[key]!r} now" for key in differ)
        raise DataError(
            f"this parts directory was extracted with other settings ({details}): extract into a new directory, "
            "or delete this one",
            directory,
        )


def part_files(directory: str | Path) -> list[Path]:
    """Every part file in a parts directory (finished or not), sorted by name."""
    return sorted(p for p in Path(directory).iterdir() if _PART.fullmatch(p.name) and p.is_file())


# ------------------------------------------------------------------------------------- output checks and tables


def check_output(path: str | Path, parts: bool) -> Path:
    """Refuse an output that cannot be written, before any input is read; create its folder.

    The store's own cases, then :func:`editfollower.core.files.check_output` (a device, FIFO or socket, a parent
    that is a file, a folder that cannot be written), for the store and its skipped-file table.

    Args:
        path: the store file, or (``parts``) the parts directory.
        parts: whether ``path`` is to be a parts directory.

    Raises:
        DataError: naming ``path``: a directory where a file is wanted (or a foreign directory where parts are
            wanted), a file where a directory is wanted, a parent that is a file, a folder that cannot be
            written, or a path that is no regular file or folder.
    """
    text = str(path)
    path = Path(path)
    if parts:
        if path.is_file():
            raise DataError("is a file, not a parts directory (drop --parts to write a single store file)", path)
        if path.is_dir() and not is_parts_directory(path) and any(p.name != LOCK_NAME for p in path.iterdir()):
            raise DataError(
                "is a directory of other files, not an editfollower parts directory: name a new or empty one", path
            )
        names = [MANIFEST_NAME, PARTS_SKIPPED_NAME]
        files.check_output(path, "dir", files=names, create=True)
    else:
        if path.is_dir() or text.endswith(("/", os.sep)):
            hint = "resume it with --parts" if is_parts_directory(path) else "name a .parquet file, or add --parts"
            raise DataError(f"is a directory ({hint})", path)
        files.check_output(path, "file", create=True)
        files.check_output(skipped_table_path(path, parts=False), "file")
    return path


def remove_stale_temporaries(folder: str | Path, names: Iterable[str]) -> list[Path]:
    """Delete the temporaries that an interrupted atomic write of one of the files ``names`` left in ``folder``.

    Only names of the form :func:`~editfollower.core.files.atomic_write` gives its temporaries are removed, so no
    other file is ever touched. Two extractions writing to one output at once are not supported.

    Returns:
        The removed files.
    """
    return _remove_temporaries(folder, [re.escape(name) for name in names])


def remove_stale_part_temporaries(directory: str | Path) -> list[Path]:
    """:func:`remove_stale_temporaries` for every part, the manifest and the skipped table of a parts directory."""
    return _remove_temporaries(directory, [_PART.pattern, re.escape(MANIFEST_NAME), re.escape(PARTS_SKIPPED_NAME)])


def _remove_temporaries(folder: str | Path, name_patterns: Sequence[str]) -> list[Path]:
    folder = Path(folder)
    if not folder.is_dir():
        return []
    pattern = re.compile("|".join(f"(?:{_TEMPORARY.format(name=name)})" for name in name_patterns))
    removed = []
    for path in folder.iterdir():
        if pattern.fullmatch(path.name) and path.is_file():
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


def skipped_table_path(output: str | Path, parts: bool) -> Path:
    """Where the skipped-file table of an output goes: ``_skipped.csv`` in a parts directory, else
    ``<store>.skipped.csv`` beside the store file."""
    output = Path(output)
    return output / PARTS_SKIPPED_NAME if parts else output.with_name(output.name + ".skipped.csv")


def write_skipped_table(path: str | Path, rows: Sequence[dict[str, str]]) -> Path | None:
    """Write the skipped-file table (columns :data:`SKIPPED_COLUMNS`) atomically; with no row, remove a stale one.

    Returns:
        The table's path, or None when there was nothing to list.
    """
    path = Path(path)
    if not rows:
        path.unlink(missing_ok=True)
        return None
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=SKIPPED_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: row.get(k, "") for k in SKIPPED_COLUMNS} for row in rows)
    return atomic_write(path, lambda tmp: tmp.write_text(buffer.getvalue()))
