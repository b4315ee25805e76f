"""Outputs: the one check of an output path, the lock of an output folder, and atomic writes.

Every verb that writes checks its outputs with :func:`check_output` before any work starts, holds
:func:`output_lock` on the folder it writes while it runs, and writes each file through :func:`atomic_write`: a
crash or an error never leaves a half-written output or a temporary, never loses the old file, and never
replaces (or writes through) anything that is not a regular file.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Literal

from editfollower.core.errors import OutputError

try:  # POSIX; elsewhere an output folder is not locked
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None  # type: ignore[assignment]

#: The lock file :func:`output_lock` keeps in a folder while a process writes it (removed when it ends).
LOCK_NAME = ".editfollower.lock"

OutputKind = Literal["file", "dir"]


def check_output(
    path: str | Path, kind: OutputKind = "file", *, files: Iterable[str] = (), create: bool = False
) -> Path:
    """Refuse an output path that cannot be written as ``kind``, before any work starts.

    Args:
        path: the output file (``kind="file"``) or folder (``kind="dir"``); missing folders above it are allowed
            (they are created when written, or now with ``create``).
        kind: whether ``path`` is to be a file or a folder.
        files: for a folder: the names of files it will hold, each checked as a file output.
        create: create the folder (``path`` itself for a folder, its parent for a file) now.

    Returns:
        ``path`` as a Path.

    Raises:
        OutputError: naming ``path``: a directory where a file is wanted, a file where a folder is wanted, a
            parent that is a file, a folder that cannot be made or written, or an existing path that is no
            regular file or folder (a device, a FIFO, a socket: never replaced, never written through).
    """
    text = str(path)
    path = Path(path)
    existing = _stat(path)
    if existing is not None and not (stat.S_ISREG(existing.st_mode) or stat.S_ISDIR(existing.st_mode)):
        raise OutputError(
            f"is a {_file_type(existing.st_mode)}, neither a regular file nor a directory: never replaced", path
        )
    if kind == "file":
        if (existing is not None and stat.S_ISDIR(existing.st_mode)) or text.endswith(("/", os.sep)):
            raise OutputError("is a directory: name a file", text)  # as given: "out.json/" names a folder
        folder = path.parent
    else:
        if existing is not None and not stat.S_ISDIR(existing.st_mode):
            raise OutputError("is a file, not a directory: name a directory", path)
        folder = path
    ancestor = _existing_ancestor(folder, path)
    try:
        with tempfile.TemporaryFile(dir=ancestor):  # what os.access cannot tell: a read-only mount, a full disk
            pass
        if create:
            folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise OutputError(f"cannot write here ({error.strerror or error})", path) from None
    for name in files:
        check_output(path / name, "file")
    return path


def check_outputs_apart(outputs: Iterable[str | Path], inputs: Iterable[str | Path] = ()) -> None:
    """Refuse two outputs that are one file, an output that is one of ``inputs``, or one inside an input folder
    (where the next read of that folder would take it for input).

    Raises:
        OutputError: naming the output.
    """
    seen: dict[Path, Path] = {}
    resolved_inputs = [(Path(i), Path(i).resolve()) for i in inputs]
    for output in map(Path, outputs):
        where = output.resolve()
        if where in seen:
            raise OutputError(f"is also the output {seen[where]}: give each output its own path", output)
        seen[where] = output
        for given, source in resolved_inputs:
            if where == source:
                raise OutputError(f"is the input {given}: it would be overwritten; write elsewhere", output)
            if source.is_dir() and source in where.parents:
                raise OutputError(
                    f"is inside the input folder {given}, whose next read would take it for input: write elsewhere",
                    output,
                )


@contextlib.contextmanager
def output_lock(folder: str | Path, *, name: str = LOCK_NAME, shared: bool = False) -> Iterator[Path]:
    """Hold an advisory lock on the output ``folder`` while writing it: a second writer gets a clear error at once.

    The lock is ``flock`` on ``folder / name``, which the OS drops when the process ends, even by ``kill -9``;
    a lock file left by a killed process is taken over. ``shared`` locks coexist with each other (processes
    that share ``folder`` by their own claims) and exclude an exclusive one. The folder is created; on exit the
    lock file is removed by its last holder, and so are the folders this call created while they are empty.

    Raises:
        OutputError: naming ``folder``: another process holds the lock (its pid, when known).
    """
    folder = Path(folder)
    created = [p for p in [folder, *folder.parents] if not p.exists()]
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise OutputError(f"cannot write here ({error.strerror or error})", folder) from None
    path = folder / name
    fd = _lock(path, folder, shared) if fcntl is not None else None
    try:
        yield path
    finally:
        if fd is not None:
            _unlock(fd, path)
        for made in created:  # innermost first
            with contextlib.suppress(OSError):
                made.rmdir()  # only while empty


def remove_empty_folders(folder: str | Path, top: str | Path) -> None:
    """Remove ``folder`` and its parents below ``top`` while they are empty (what a refused run left behind)."""
    folder, top = Path(folder), Path(top)
    while folder != top and top in folder.parents and folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()
        folder = folder.parent


def _lock(path: Path, folder: Path, shared: bool) -> int:
    """An open descriptor of ``path`` holding the flock; the file it holds is the one at ``path`` now."""
    while True:
        try:
            # no link followed, no FIFO waited on: a lock file planted as either is refused below
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o644)
        except OSError as error:
            raise OutputError(f"cannot write here ({error.strerror or error})", path) from None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise OutputError("is not a regular file: it cannot be the lock of this folder; remove it", path)
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except OSError:
            holder = os.read(fd, 64).decode(errors="replace").strip()
            os.close(fd)
            pid = f" (pid {holder})" if holder.isdigit() else ""
            raise OutputError(
                f"another editfollower process{pid} is writing here now: wait for it to end, or write elsewhere",
                folder,
            ) from None
        try:
            if os.path.samestat(os.fstat(fd), os.stat(path)):  # not a file its last holder removed meanwhile
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    if not shared:
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
    return fd


def _unlock(fd: int, path: Path) -> None:
    """Release the lock; the last holder (the one that can take it exclusively) removes the file first."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        pass  # a shared holder is still there: the file is theirs now
    else:
        with contextlib.suppress(OSError):
            path.unlink()
    finally:
        os.close(fd)


def _stat(path: Path) -> os.stat_result | None:
    """``os.stat`` (through links: a link to ``/dev/null`` is a device), or None for no such path."""
    try:
        return os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as error:
        raise OutputError(f"cannot be checked ({error.strerror or error})", path) from None


def _file_type(mode: int) -> str:
    kinds = [(stat.S_ISCHR, "character device"), (stat.S_ISBLK, "block device"), (stat.S_ISFIFO, "FIFO")]
    kinds.append((stat.S_ISSOCK, "socket"))
    return next((name for test, name in kinds if test(mode)), "special file")


def _existing_ancestor(folder: Path, path: Path) -> Path:
    """The nearest folder at or above ``folder`` that exists; a file there is refused."""
    for ancestor in [folder, *folder.parents]:
        found = _stat(ancestor)
        if found is None:
            continue
        if not stat.S_ISDIR(found.st_mode):
            raise OutputError(f"cannot write here: {ancestor} is a file, not a directory", path)
        return ancestor
    return Path(".")


def atomic_write(path: str | Path, write: Callable[[Path], object], suffix: str = "") -> Path:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, then rename it to ``path``.

    The temporary file is removed if ``write`` fails, so ``path`` is either the old file or the complete new one.
    ``suffix`` ends the temporary name (some writers pick the format from it).

    Raises:
        OutputError: ``path`` is a directory or an existing path that is no regular file (never replaced), or
            its folder cannot be made.
    """
    path = Path(path)
    existing = _stat(path)
    if existing is not None and not stat.S_ISREG(existing.st_mode):
        check_output(path, "file")  # names the problem (a directory, a device...)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        check_output(path, "file")
        raise
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + suffix, dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; a written output gets a normal file's mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _sync_directory(path.parent)
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _sync_directory(directory: Path) -> None:
    """Flush the rename to disk, so a power cut cannot lose the new file (POSIX only)."""
    if os.name != "posix":
        return
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
