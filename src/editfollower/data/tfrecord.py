"""TFRecord framing without TensorFlow: a streaming reader and a writer.

A TFRecord file is a sequence of records, each framed as

    uint64 length          (little endian)
    uint32 masked_crc32c(length bytes)
    byte   data[length]
    uint32 masked_crc32c(data)

with ``masked_crc(c) = ((c >> 15) | (c << 17)) + 0xa282ead8`` (mod 2^32) over CRC-32C (Castagnoli). Waymo's files
are uncompressed; a GZIP-compressed file (TensorFlow's ``compression_type="GZIP"``) is recognised by its magic
bytes and read transparently. A record's declared length is checked before its data are read: against the file's
size when it is uncompressed, and always against :data:`MAX_RECORD_BYTES`; a compressed stream is read in chunks,
so memory follows the bytes actually there.

The CRC comes from the ``google-crc32c`` package (a C extension) when it is installed (``pip install
'editfollower[waymo]'``); otherwise a pure-Python table implementation is used, with a warning: it is hundreds of
times slower, so a 1 GB Waymo segment takes minutes instead of a fraction of a second.
"""

from __future__ import annotations

import functools
import gzip
import os
import struct
import warnings
import zlib
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import BinaryIO

from editfollower.core.errors import DataError

#: file names of TFRecord files as the Waymo datasets release them (``*.tfrecord-00000-of-01000``, ``*.tfrecord``,
#: gzip-compressed ``*.tfrecord.gz``)
PATTERNS = ("*.tfrecord*",)
_MASK_DELTA = 0xA282EAD8
_HEADER = struct.Struct("<QI")  # length, masked crc of the length
_FOOTER = struct.Struct("<I")  # masked crc of the data
_GZIP_MAGIC = b"\x1f\x8b"
_CASTAGNOLI = 0x82F63B78  # CRC-32C polynomial, bit-reflected
#: Largest record [bytes] a file may declare. A Waymo perception Frame with its camera images and range images
#: is a few megabytes, a Motion Scenario about one; a larger length field is a damaged or crafted header. Parsing
#: a record of many tiny messages takes tens of times its size in memory, so the limit stays far below that of a
#: small machine.
MAX_RECORD_BYTES = 64 * 2**20
#: Bytes read at a time from a compressed stream, whose size is unknown until it ends: memory follows the data
#: actually there, never the length a header declares.
_READ_CHUNK = 2**22


@functools.cache
def _crc_table() -> tuple[int, ...]:
    """The 256-entry lookup table of the reflected CRC-32C polynomial."""
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ (_CASTAGNOLI if crc & 1 else 0)
        table.append(crc)
    return tuple(table)


def crc32c_python(data: bytes) -> int:
    """CRC-32C of ``data`` in pure Python (slow: the fallback when ``google-crc32c`` is missing)."""
    table = _crc_table()
    crc = 0xFFFFFFFF
    for byte in data:
        crc = table[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


@functools.cache
def _crc32c() -> Callable[[bytes], int]:
    """The fastest CRC-32C available, imported on first use."""
    try:
        import google_crc32c
    except ImportError:
        warnings.warn(
            "google-crc32c is not installed: TFRecord checksums are computed in pure Python, which is slow "
            "(about 10 MB/s); install it with: pip install 'editfollower[waymo]'",
            RuntimeWarning,
            stacklevel=3,
        )
        return crc32c_python
    return google_crc32c.value


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli) of ``data``."""
    return _crc32c()(data)


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC-32C of ``data`` (a rotation plus a constant, so CRCs of CRCs stay distinct)."""
    crc = crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


def _open(path: Path) -> tuple[BinaryIO, int | None]:
    """Open ``path`` for reading, through gzip when it is compressed; also the byte size when known."""
    handle = open(path, "rb")  # noqa: SIM115 (returned to the caller, who closes it)
    if handle.read(2) == _GZIP_MAGIC:
        handle.close()
        return gzip.open(path, "rb"), None  # type: ignore[return-value]
    handle.seek(0)
    return handle, os.fstat(handle.fileno()).st_size


def iter_records(path: str | Path, *, check_crc: bool = True) -> Iterator[bytes]:
    """Yield the records of a TFRecord file one at a time (the file is streamed, never loaded whole).

    Args:
        path: a TFRecord file, uncompressed or GZIP-compressed.
        check_crc: verify both checksums of every record.

    Yields:
        The data bytes of each record, in file order.

    Raises:
        DataError: naming the file and the record index, for a truncated record or a checksum mismatch.
    """
    path = Path(path)
    try:
        handle, size = _open(path)
    except OSError as error:
        raise DataError(f"cannot open ({error.strerror or error})", path) from None
    with handle:
        index = 0
        try:
            while True:
                start = handle.tell() if size is not None else None
                header = handle.read(_HEADER.size)
                if not header:
                    return
                if len(header) < _HEADER.size:
                    raise DataError(f"record {index} is truncated: the file ends inside its length header", path)
                length, length_crc = _HEADER.unpack(header)
                if check_crc and masked_crc32c(header[:8]) != length_crc:
                    raise DataError(
                        f"record {index} has a corrupt length header (CRC mismatch): not a TFRecord file, or damaged",
                        path,
                    )
                if size is not None and start is not None and start + _HEADER.size + length + _FOOTER.size > size:
                    raise DataError(
                        f"record {index} is truncated: it needs {length} data bytes but the file ends first "
                        "(an interrupted download?)",
                        path,
                    )
                if length > MAX_RECORD_BYTES:
                    raise DataError(
                        f"record {index} declares {length} data bytes, more than the {MAX_RECORD_BYTES} of the "
                        "largest record this reader accepts (a damaged or crafted length header)",
                        path,
                    )
                data = handle.read(length) if size is not None else _read_bounded(handle, length)
                footer = handle.read(_FOOTER.size)
                if len(data) < length or len(footer) < _FOOTER.size:
                    raise DataError(f"record {index} is truncated: the file ends inside its data", path)
                if check_crc and masked_crc32c(data) != _FOOTER.unpack(footer)[0]:
                    raise DataError(f"record {index} is corrupt: its data CRC does not match", path)
                yield data
                index += 1
        except (EOFError, gzip.BadGzipFile, zlib.error) as error:
            raise DataError(f"record {index}: compressed stream is damaged or truncated ({error})", path) from None


def _read_bounded(handle: BinaryIO, length: int) -> bytes:
    """Up to ``length`` bytes of ``handle``, read in chunks: fewer when the stream ends first."""
    chunks, left = [], length
    while left > 0:
        chunk = handle.read(min(left, _READ_CHUNK))
        if not chunk:
            break
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def write_records(path: str | Path, records: Iterable[bytes]) -> int:
    """Write ``records`` to a new uncompressed TFRecord file at ``path``; return how many were written."""
    count = 0
    with open(path, "wb") as handle:
        for data in records:
            data = bytes(data)
            length = struct.pack("<Q", len(data))
            handle.write(length)
            handle.write(_FOOTER.pack(masked_crc32c(length)))
            handle.write(data)
            handle.write(_FOOTER.pack(masked_crc32c(data)))
            count += 1
    return count
