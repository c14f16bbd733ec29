"""The MCAP byte layer the file readers share: record streams, compression and recovery.

Every reader of the project's MCAP files (scenario files, ROS 2 bags, run logs) reads the same
way: records in file order with chunks opened, and when the bytes stop making sense a
:class:`Damage` saying where and why, after the complete records of a chunk that was cut short
have been recovered (a writer killed mid-chunk leaves a prefix whose compressed blocks are
whole). What the readers do with the records, and the words of their errors, stay theirs.

Two record streams:

- :class:`RecordStream`: a seekable, uncompressed file read with mcap's non-seeking
  :class:`~mcap.stream_reader.StreamReader` (every record kind, the summary section included);
- :func:`file_records`: the record framing read directly, so a file compressed as a whole
  (rosbag2's ``compression_mode: file``) streams through zstd; stops at DataEnd.

The rest are the pieces they share: :data:`DECODE_ERRORS`, :func:`partial_chunk_records`,
:func:`cut_chunk_records` (and :func:`cut_chunk_payload`, the bytes it reads them from),
:func:`decompress_chunk`, :func:`decompress_partial`, :func:`read_summary`,
:func:`header_profile`, and :class:`ClosingContext` (a reader or writer as a context manager).
The run-log reader indexes chunks by byte position, so it takes the compression and recovery
pieces but walks the records itself.
"""

from __future__ import annotations

import io
import os
import struct
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Final, Self

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Header, McapRecord, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary

from .status import Cut

__all__ = [
    "DECODE_ERRORS",
    "MAGIC",
    "RECORD_PREFIX",
    "ClosingContext",
    "Damage",
    "RecordStream",
    "cut_chunk_payload",
    "cut_chunk_records",
    "decompress_chunk",
    "decompress_partial",
    "file_records",
    "header_profile",
    "inner_records",
    "partial_chunk_records",
    "read_exact",
    "read_summary",
    "record_cut",
]

MAGIC: Final = b"\x89MCAP0\r\n"
"""The eight bytes an MCAP file starts and ends with."""
RECORD_PREFIX: Final = 9
"""Bytes before a record's body: the opcode (u8) and the body length (u64, little-endian)."""
RECORD_SIZE_LIMIT: Final = 4 << 30
"""Largest record body :func:`file_records` reads from a stream of unknown size."""
# Whatever mcap, zstandard or lz4 raise on bytes that are cut short or corrupt.
DECODE_ERRORS: Final = (
    McapError,
    EOFError,
    ValueError,  # includes mcap's CRCValidationError and UnicodeDecodeError
    OSError,
    RuntimeError,  # lz4.frame
    IndexError,
    KeyError,
    MemoryError,
    zstandard.ZstdError,
    struct.error,  # a record header cut short
)
# Offset of the compression name in a chunk record's body: message_start_time,
# message_end_time, uncompressed_size (u64 each) and uncompressed_crc (u32) come first.
_CHUNK_COMPRESSION_AT: Final = 28


@dataclass(frozen=True)
class Damage:
    """The bytes of ``file`` could not be decoded from ``offset`` on (``size``: the file's
    length, ``None`` when it is read through a decompressor); ``recovered`` messages of a cut
    chunk were read before it."""

    file: str
    offset: int
    size: int | None
    cause: str
    recovered: int = 0
    cut: Cut = Cut.FILE_ENDS

    def describe(self) -> str:
        of = f" of {self.size}" if self.size is not None else ""
        rec = f"; {self.recovered} messages recovered from the cut chunk" if self.recovered else ""
        return (
            f"{self.file}: truncated or damaged at byte offset {self.offset}{of} "
            f"({self.cause}){rec}"
        )


class ClosingContext:
    """``with reader_or_writer as x:`` closes it at the end of the block, however the block
    ends; the class that mixes this in defines ``close``."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def read_exact(stream: IO[bytes], n: int) -> bytes:
    """``n`` bytes of ``stream``, fewer only at its end (a decompressing stream may return
    short reads before that)."""
    parts = []
    while n > 0:
        b = stream.read(n)
        if not b:
            break
        parts.append(b)
        n -= len(b)
    return b"".join(parts)


def decompress_partial(compression: str, data: bytes) -> bytes | None:
    """What the complete blocks at the start of ``data`` (a compressed chunk cut short)
    decompress to; ``None`` for an unknown compression or bytes that do not decompress."""
    try:
        if compression == "zstd":
            payload: bytes = zstandard.ZstdDecompressor().decompressobj().decompress(data)
        elif compression == "lz4":
            payload = lz4.frame.LZ4FrameDecompressor().decompress(data)
        elif compression == "":
            payload = data
        else:
            return None
    except DECODE_ERRORS:
        return None
    return payload


def inner_records(payload: bytes) -> list[McapRecord]:
    """The complete schemas, channels and messages at the start of a chunk's (decompressed)
    records, up to the first record that is cut or does not decode."""
    readers: dict[int, Callable[[ReadDataStream, int], McapRecord]] = {
        Opcode.MESSAGE: Message.read,
        Opcode.CHANNEL: lambda s, _n: Channel.read(s),
        Opcode.SCHEMA: lambda s, _n: Schema.read(s),
    }
    records: list[McapRecord] = []
    p = 0
    while p + RECORD_PREFIX <= len(payload):
        opcode = payload[p]
        length = int.from_bytes(payload[p + 1 : p + RECORD_PREFIX], "little")
        if p + RECORD_PREFIX + length > len(payload):
            break
        read = readers.get(opcode)
        if read is not None:
            body = payload[p + RECORD_PREFIX : p + RECORD_PREFIX + length]
            try:
                records.append(read(ReadDataStream(io.BytesIO(body)), length))
            except DECODE_ERRORS:
                break
        p += RECORD_PREFIX + length
    return records


def cut_chunk_payload(body: bytes) -> bytes | None:
    """What the records of a chunk whose body (after opcode and length) was cut short
    decompress to, as far as their compressed blocks are whole; ``None`` when the chunk's
    header is cut or nothing decompresses."""
    pos = _CHUNK_COMPRESSION_AT
    if len(body) < pos + 4:
        return None
    n = int.from_bytes(body[pos : pos + 4], "little")
    try:
        compression = body[pos + 4 : pos + 4 + n].decode()
    except UnicodeDecodeError:
        return None
    pos += 4 + n + 8  # the u64 length of the (cut) compressed records
    if pos > len(body):
        return None
    return decompress_partial(compression, body[pos:])


def cut_chunk_records(body: bytes) -> list[McapRecord]:
    """The complete records at the start of a chunk whose body (after opcode and length) was
    cut short: decompress what is there and keep every whole schema, channel and message."""
    payload = cut_chunk_payload(body)
    return [] if payload is None else inner_records(payload)


_THREAD: Final = threading.local()


def _zstd() -> zstandard.ZstdDecompressor:
    """This thread's zstd decompressor: a ``ZstdDecompressor`` is not safe to share between
    threads (shared, concurrent reads of a valid log came out damaged or crashed)."""
    dz = getattr(_THREAD, "zstd", None)
    if dz is None:
        dz = _THREAD.zstd = zstandard.ZstdDecompressor()
    return dz


def decompress_chunk(compression: str, raw: bytes | memoryview, size: int) -> bytes:
    """The records of a whole chunk compressed with ``compression`` (``size``: their length
    uncompressed, as the chunk states it); raises ``ValueError`` for an unknown compression
    and one of :data:`DECODE_ERRORS` for bytes that do not decompress."""
    if compression == "zstd":
        return _zstd().decompress(raw, max_output_size=max(size, 1))
    if compression == "lz4":
        return lz4.frame.decompress(bytes(raw))
    if compression == "":
        return bytes(raw)
    raise ValueError(f"unsupported chunk compression {compression!r}")


def partial_chunk_records(raw: bytes) -> list[McapRecord]:
    """:func:`cut_chunk_records` of the record ``raw`` starts with (at its opcode), when it is
    a chunk that runs past the end of ``raw``. A complete record that failed to decode is
    corrupt, not cut: nothing in it is trusted."""
    if len(raw) < RECORD_PREFIX or raw[0] != Opcode.CHUNK:
        return []
    if RECORD_PREFIX + int.from_bytes(raw[1:RECORD_PREFIX], "little") <= len(raw):
        return []
    return cut_chunk_records(raw[RECORD_PREFIX:])


def record_cut(file: IO[bytes], offset: int, size: int) -> Cut:
    """Whether the record at ``offset`` of ``file`` (``size`` bytes) runs past the end of the
    file (cut) or is whole but cannot be decoded (damaged)."""
    file.seek(offset)
    head = file.read(RECORD_PREFIX)
    if (
        len(head) < RECORD_PREFIX
        or offset + RECORD_PREFIX + int.from_bytes(head[1:], "little") > size
    ):
        return Cut.FILE_ENDS
    return Cut.CORRUPT


def read_summary(
    file: IO[bytes], record_size_limit: int | None, *, check_end_magic: bool = False
) -> Summary | None:
    """The summary section of a seekable MCAP file, or ``None`` when it has none or it cannot
    be read. ``check_end_magic``: first require the closing magic (a file cut short has
    none), which saves parsing whatever bytes stand where the footer should be."""
    try:
        if check_end_magic:
            file.seek(-len(MAGIC), io.SEEK_END)
            if file.read(len(MAGIC)) != MAGIC:
                return None
            file.seek(0)
        return SeekingReader(file, record_size_limit=record_size_limit).get_summary()
    except DECODE_ERRORS:
        return None


def header_profile(path: str | os.PathLike[str]) -> str | None:
    """The MCAP header's profile (``"ros2"`` for a ROS 2 bag), or ``None`` when the file is
    not an MCAP file."""
    try:
        with open(path, "rb") as f:
            if f.read(len(MAGIC)) != MAGIC:
                return None
            prefix = f.read(RECORD_PREFIX)
            if len(prefix) < RECORD_PREFIX or prefix[0] != Opcode.HEADER:
                return None
            body = f.read(min(int.from_bytes(prefix[1:], "little"), 1 << 16))
        return Header.read(ReadDataStream(io.BytesIO(body))).profile
    except DECODE_ERRORS:
        return None


class RecordStream:
    """The records of a seekable MCAP file in order (chunks opened, CRCs checked), ending with
    a :class:`Damage` when the bytes stop making sense; the complete records of a cut chunk
    come first. The file must be positioned at its start; :attr:`offset` is the end of the
    last record decoded (for progress reports, and where damage starts)."""

    def __init__(self, file: IO[bytes], size: int, label: str) -> None:
        self._file = file
        self._size = size
        self._label = label
        self.offset = 0

    def __iter__(self) -> Iterator[McapRecord | Damage]:
        file, size = self._file, self._size
        records = StreamReader(file, emit_chunks=True, record_size_limit=size).records
        while True:
            try:
                record = next(records)
                inner = (
                    breakup_chunk(record, validate_crc=True)
                    if isinstance(record, Chunk)
                    else [record]
                )
            except StopIteration:
                return
            except DECODE_ERRORS as exc:
                offset = self.offset
                if offset >= size:
                    cause, cut = "the file ends before the MCAP footer", Cut.NO_FOOTER
                else:
                    detail = str(exc) or type(exc).__name__
                    cause = f"incomplete or corrupt record ({detail})"
                    cut = record_cut(file, offset, size)
                file.seek(offset)
                recovered = partial_chunk_records(file.read())
                yield from recovered
                n_messages = sum(isinstance(r, Message) for r in recovered)
                yield Damage(self._label, offset, size, cause, n_messages, cut)
                return
            self.offset = file.tell()
            yield from inner


def file_records(
    path: Path, *, zstd_file: bool, error: Callable[[str, str], Exception]
) -> Iterator[McapRecord | Damage]:
    """The schemas, channels, messages and header of one MCAP file in order (chunks opened),
    ending with a :class:`Damage` when the bytes stop making sense; complete records of a cut
    chunk are recovered first. Stops at DataEnd (the summary section is not read).

    ``zstd_file``: the whole file is one zstd stream. A file that cannot be opened, or is not
    MCAP, raises ``error(file, problem)`` (the caller's own exception)."""
    label = str(path)
    try:
        raw = open(path, "rb")  # noqa: SIM115 - closed in the finally below
    except OSError as exc:
        raise error(label, f"cannot open: {exc.strerror or exc}") from exc
    size: int | None = None
    stream: IO[bytes] = raw
    try:
        if zstd_file:
            stream = zstandard.ZstdDecompressor().stream_reader(raw)  # type: ignore[assignment]
        else:
            size = os.fstat(raw.fileno()).st_size
        try:
            head = read_exact(stream, len(MAGIC))
        except DECODE_ERRORS as exc:
            raise error(label, f"cannot decompress: {exc}") from exc
        if head != MAGIC:
            if len(head) < len(MAGIC) and MAGIC.startswith(head):
                yield Damage(label, 0, size, f"only {len(head)} bytes, the MCAP magic is cut")
                return
            raise error(label, f"not an MCAP file (it starts with {head[:8]!r})")
        offset = len(MAGIC)
        while True:
            try:
                prefix = read_exact(stream, RECORD_PREFIX)
                if len(prefix) == 0:
                    yield Damage(
                        label,
                        offset,
                        size,
                        "the file ends before the MCAP footer",
                        0,
                        Cut.NO_FOOTER,
                    )
                    return
                if len(prefix) < RECORD_PREFIX:
                    yield Damage(label, offset, size, "incomplete record header")
                    return
                opcode = prefix[0]
                length = int.from_bytes(prefix[1:], "little")
                limit = RECORD_SIZE_LIMIT if size is None else size - offset - RECORD_PREFIX
                if length > limit:
                    body = read_exact(stream, max(0, min(limit, RECORD_SIZE_LIMIT)))
                else:
                    body = read_exact(stream, length)
            except DECODE_ERRORS as exc:
                yield Damage(label, offset, size, f"cannot decompress ({exc})", 0, Cut.CORRUPT)
                return
            if len(body) < length:
                recovered = cut_chunk_records(body) if opcode == Opcode.CHUNK else []
                yield from recovered
                n = sum(isinstance(r, Message) for r in recovered)
                yield Damage(label, offset, size, "incomplete record", n)
                return
            try:
                records = _parse_record(opcode, body)
            except DECODE_ERRORS as exc:
                why = f"corrupt record ({exc or type(exc).__name__})"
                yield Damage(label, offset, size, why, 0, Cut.CORRUPT)
                return
            if records is None:  # DataEnd or Footer: the data section is complete
                return
            yield from records
            offset += RECORD_PREFIX + length
    finally:
        raw.close()


def _parse_record(opcode: int, body: bytes) -> list[McapRecord] | None:
    """The records a whole record body holds (a chunk's, opened); ``None`` at the end of the
    data section; ``[]`` for the kinds :func:`file_records` does not need."""
    s = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.CHUNK:
        return breakup_chunk(Chunk.read(s), validate_crc=True)
    if opcode == Opcode.MESSAGE:
        return [Message.read(s, len(body))]
    if opcode == Opcode.CHANNEL:
        return [Channel.read(s)]
    if opcode == Opcode.SCHEMA:
        return [Schema.read(s)]
    if opcode == Opcode.HEADER:
        return [Header.read(s)]
    if opcode in (Opcode.DATA_END, Opcode.FOOTER):
        return None
    return []  # indexes, attachments, metadata, statistics: not needed
