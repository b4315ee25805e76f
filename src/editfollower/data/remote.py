"""Inputs on object storage, read through ``pyarrow.fs``: whether a path is a URI, listing it, copying files.

pyarrow is imported inside the functions, so a local extraction never loads it for this.
"""

from __future__ import annotations

import posixpath
import re
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from editfollower.core.errors import DataError


@dataclass(frozen=True)
class Remote:
    """An input on object storage: the URI as given and the directory (in its filesystem) units are relative to."""

    uri: str
    base: str
    display_root: str  # what messages call ``base``: the URI of that directory


def is_uri(path: str | Path) -> bool:
    """Whether ``path`` is a URI (``scheme://...``) to read through ``pyarrow.fs`` rather than a local path."""
    return isinstance(path, str) and re.match(r"^[A-Za-z][A-Za-z0-9+.-]*://", path) is not None


def list_remote(uri: str) -> tuple[Remote, list[str], str | None]:
    """The remote root, the files under it (relative, '/'-separated) and, for a URI naming one file, that file.

    For one file the root is the folder above its folder, so the loader sees the file's folder name (FHWA reads
    HV or ACC from it), and the files beside it are listed too (companions that ``unit_files`` names).

    Raises:
        DataError: the URI names nothing, or cannot be listed.
    """
    import pyarrow as pa
    import pyarrow.fs as pafs

    plain_uri = uri.partition("?")[0].rstrip("/")
    try:
        filesystem, root = pafs.FileSystem.from_uri(uri)
        info = filesystem.get_file_info(root)
        if info.type == pafs.FileType.NotFound:
            raise DataError("no such file or directory", uri)
        if info.type != pafs.FileType.File:
            found = filesystem.get_file_info(pafs.FileSelector(root, recursive=True))
            relative = sorted(posixpath.relpath(i.path, root) for i in found if i.type == pafs.FileType.File)
            return Remote(uri, root, plain_uri), relative, None
        folder = posixpath.dirname(root)
        above = posixpath.dirname(folder)
        keep = 0 if above in ("", folder) else 1  # a file at the top of a bucket or disk has no folder to keep
        base = above if keep else folder
        siblings = filesystem.get_file_info(pafs.FileSelector(folder))
        relative = sorted(posixpath.relpath(i.path, base) for i in siblings if i.type == pafs.FileType.File)
        display_root = plain_uri.rsplit("/", 1 + keep)[0]
        return Remote(uri, base, display_root), relative, posixpath.relpath(root, base)
    except (OSError, pa.ArrowException) as error:
        raise DataError(f"cannot list ({error})", uri) from None


def fetch(remote: Remote, names: Sequence[str], local: Path, display: str) -> None:
    """Copy ``names`` (relative to ``remote.base``) from object storage into ``local``, keeping their layout.

    Raises:
        DataError: a file cannot be copied; the message names ``display`` (the unit).
    """
    import pyarrow as pa
    import pyarrow.fs as pafs

    try:
        filesystem, _ = pafs.FileSystem.from_uri(remote.uri)
        for name in names:
            target = local / name
            target.parent.mkdir(parents=True, exist_ok=True)
            with filesystem.open_input_stream(posixpath.join(remote.base, name)) as src, open(target, "wb") as dst:
                shutil.copyfileobj(src, dst, 1 << 20)
    except (OSError, pa.ArrowException) as error:
        raise DataError(f"cannot copy from {remote.uri} ({error})", display) from None
