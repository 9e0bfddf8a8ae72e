"""TFRecord framing in pure Python (no TensorFlow).

A TFRecord file is a sequence of records, each framed as::

    uint64  length                  little-endian, number of payload bytes
    uint32  masked_crc32c(length)   over the 8 length bytes
    bytes   data[length]
    uint32  masked_crc32c(data)

where ``masked_crc32c(x) = ((c >> 15) | (c << 17)) + 0xA282EAD8 (mod 2**32)`` and ``c`` is the
CRC-32C (Castagnoli) of ``x``. This module reads and writes that framing so that the data pipeline
can stream WOMD ``Scenario`` protos without importing TensorFlow. Only uncompressed files are
supported (WOMD ships uncompressed shards); a GZIP file is rejected with a clear error.

Public API
----------
- :func:`write_tfrecord` -- write records atomically (temp file in the same folder, then rename).
- :func:`iter_tfrecord` -- yield ``(index, payload)`` for every record, checking both CRCs.
- :func:`iter_tfrecord_checked` -- the same, but reports a bad data CRC per record and reads on.
- :func:`count_tfrecord` -- number of records (framing checked, payload CRC optionally skipped).
- :class:`TFRecordError` -- raised for truncated or corrupt input; names the file and record index.
"""

from __future__ import annotations

import os
import struct
import tempfile
from pathlib import Path
from typing import BinaryIO, Iterable, Iterator, Tuple, Union

import google_crc32c

__all__ = [
    "TFRecordError",
    "masked_crc32c",
    "write_tfrecord",
    "iter_tfrecord",
    "iter_tfrecord_checked",
    "count_tfrecord",
]

PathLike = Union[str, "os.PathLike[str]"]

_MASK_DELTA = 0xA282EAD8
_U32 = 0xFFFFFFFF
_HEADER = struct.Struct("<QI")  # length, masked crc of length
_FOOTER = struct.Struct("<I")  # masked crc of data
_LENGTH = struct.Struct("<Q")
_GZIP_MAGIC = b"\x1f\x8b"
# A single record larger than this is treated as a corrupt length field rather than attempted.
_MAX_RECORD_BYTES = 1 << 34


class TFRecordError(ValueError):
    """A TFRecord file is truncated or corrupt.

    Attributes:
        path: the file that failed.
        index: 0-based index of the record that could not be read.
        reason: what was wrong (e.g. ``"bad length crc"``, ``"bad data crc"``, ``"short read ..."``).
    """

    def __init__(self, path: PathLike, index: int, reason: str) -> None:
        self.path = str(path)
        self.index = int(index)
        self.reason = str(reason)
        super().__init__(
            f"{self.path}: record {self.index}: {self.reason} "
            "(the file is truncated or corrupt; re-download or regenerate it)"
        )

    def __reduce__(self):  # picklable across multiprocessing workers
        return (self.__class__, (self.path, self.index, self.reason))


def masked_crc32c(data: bytes) -> int:
    """The masked CRC-32C that TFRecord stores, as an unsigned 32-bit int."""
    crc = google_crc32c.value(data)
    return ((((crc >> 15) | (crc << 17)) & _U32) + _MASK_DELTA) & _U32


def _frame(record: bytes) -> bytes:
    length = _LENGTH.pack(len(record))
    return length + _FOOTER.pack(masked_crc32c(length)) + record + _FOOTER.pack(masked_crc32c(record))


def write_tfrecord(path: PathLike, records: Iterable[bytes]) -> int:
    """Write ``records`` as one uncompressed TFRecord file, atomically.

    The data goes to a temporary file in the destination folder, is flushed and fsynced, and is
    then renamed onto ``path``; a crash never leaves a partial file under the final name. Parent
    folders are created.

    Args:
        path: destination file.
        records: payloads (``bytes``/``bytearray``/``memoryview``), e.g. ``Scenario.SerializeToString()``.

    Returns:
        The number of records written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=str(path.parent))
    count = 0
    try:
        with os.fdopen(fd, "wb") as fh:
            for record in records:
                if not isinstance(record, (bytes, bytearray, memoryview)):
                    raise TypeError(
                        f"write_tfrecord({path}): record {count} is {type(record).__name__}, expected bytes "
                        "(serialize protos with .SerializeToString())"
                    )
                fh.write(_frame(bytes(record)))
                count += 1
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise
    return count


def _read_exact(fh: BinaryIO, n: int) -> bytes:
    chunks = []
    remaining = n
    while remaining > 0:
        chunk = fh.read(min(remaining, 1 << 24))
        if not chunk:
            break
        chunks.append(chunk)
        remaining -= len(chunk)
    return b"".join(chunks)


def _iter_frames(path: Path, check_data: bool) -> Iterator[Tuple[int, bytes, bool]]:
    """Yield ``(index, payload, data_crc_ok)``; ``data_crc_ok`` is True when ``check_data`` is off.

    A bad data CRC leaves the framing intact (the length has its own CRC), so it is reported and
    reading goes on; framing errors (truncation, bad length CRC, GZIP) raise :class:`TFRecordError`.
    """
    with open(path, "rb") as fh:
        index = 0
        while True:
            header = _read_exact(fh, _HEADER.size)
            if not header:
                return  # clean end of file at a record boundary
            if index == 0 and header[:2] == _GZIP_MAGIC:
                raise TFRecordError(
                    path,
                    0,
                    "file is GZIP-compressed; only uncompressed TFRecords are supported "
                    "(decompress it with `gunzip` first)",
                )
            if len(header) < _HEADER.size:
                raise TFRecordError(path, index, f"short read: {len(header)} of {_HEADER.size} header bytes")
            length, length_crc = _HEADER.unpack(header)
            if masked_crc32c(header[:8]) != length_crc:
                raise TFRecordError(path, index, "bad length crc")
            if length > _MAX_RECORD_BYTES:
                raise TFRecordError(path, index, f"implausible record length {length}")
            body = _read_exact(fh, length + _FOOTER.size)
            if len(body) < length + _FOOTER.size:
                raise TFRecordError(path, index, f"short read: {len(body)} of {length + _FOOTER.size} data+crc bytes")
            data = body[:length]
            ok = not check_data or masked_crc32c(data) == _FOOTER.unpack(body[length:])[0]
            yield index, data, ok
            index += 1


def _existing(path: PathLike) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"TFRecord file not found: {path}")
    return path


def iter_tfrecord(path: PathLike, verify: bool = True) -> Iterator[Tuple[int, bytes]]:
    """Yield ``(index, payload)`` for each record of an uncompressed TFRecord file.

    Args:
        path: the file.
        verify: check the data CRC of every record (the length CRC is always checked, since a
            wrong length would desynchronise the framing).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        TFRecordError: at the first truncated or corrupt record, naming the file and the record
            index; the records before it have already been yielded.
    """
    path = _existing(path)
    for index, data, ok in _iter_frames(path, check_data=verify):
        if not ok:
            raise TFRecordError(path, index, "bad data crc")
        yield index, data


def iter_tfrecord_checked(path: PathLike) -> Iterator[Tuple[int, bytes, bool]]:
    """Like :func:`iter_tfrecord`, but a record whose data CRC fails is yielded with ``False``
    (``(index, payload, data_crc_ok)``) and reading continues; framing errors still raise."""
    yield from _iter_frames(_existing(path), check_data=True)


def count_tfrecord(path: PathLike, verify: bool = False) -> int:
    """Number of records in ``path`` (raises :class:`TFRecordError` like :func:`iter_tfrecord`)."""
    n = 0
    for _ in iter_tfrecord(path, verify=verify):
        n += 1
    return n
