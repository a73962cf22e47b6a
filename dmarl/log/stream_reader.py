"""Streams the records of an MCAP file with every check the format allows; names where and
why reading had to stop.

``FileStream(f, size)`` iterates a file's records in file order (chunks opened) through mcap's
own ``StreamReader`` with ``validate_crcs``: it checks each chunk's CRC and the data-section
CRC. On top of that it checks what mcap's Python reader does not: each attachment's CRC, the
summary CRC, that every record's length field matches its fields, that no CRC is missing, that
nothing follows the closing magic, and that the summary's statistics and indexes describe the
data section. After iterating, ``FileStream.verdict`` is one of

- ``complete``: closed properly, every check passed;
- ``incomplete``: the file ends inside (or right after) a record, as a killed writer leaves
  it: everything before is intact;
- ``damaged``: anything else (a CRC fails, a record does not parse, bytes after the end).

``problems`` says why, one line each. An attachment that fails its CRC is left out and
reading goes on (its framing is whole); any other damaged record ends the reading there.

A cut is told from damage by the record where reading stopped: a killed writer leaves a record
whose claimed length runs past the end of the file *and* whose own fields cannot all be read
from what is left, each inside that claimed length; a record whose fields end inside the file
while its length field says otherwise, one with a field that runs past its own claimed end, and
one claiming more than an MCAP record can hold (MAX_RECORD_BYTES) are damage, however far
before the file's end they lie. So is any record that stops the reading of a file ending in the
closing magic: that file was closed, so no kill cut it off.

Imports: mcap (stream reader, records), the standard library.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import IO, Any, BinaryIO, Literal, cast

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

from dmarl.words import counted

MAGIC = b"\x89MCAP0\r\n"
MAX_RECORD_BYTES = 4 * 2**30
"""mcap's own limit on a record (and here on a chunk's decompressed content), bytes."""
Verdict = Literal["complete", "incomplete", "damaged"]

_OPCODES: dict[type, int] = {
    Header: Opcode.HEADER, Footer: Opcode.FOOTER, Schema: Opcode.SCHEMA, Channel: Opcode.CHANNEL,
    Message: Opcode.MESSAGE, Chunk: Opcode.CHUNK, MessageIndex: Opcode.MESSAGE_INDEX,
    ChunkIndex: Opcode.CHUNK_INDEX, Attachment: Opcode.ATTACHMENT, AttachmentIndex: Opcode.ATTACHMENT_INDEX,
    Statistics: Opcode.STATISTICS, Metadata: Opcode.METADATA, MetadataIndex: Opcode.METADATA_INDEX,
    SummaryOffset: Opcode.SUMMARY_OFFSET, DataEnd: Opcode.DATA_END,
}  # fmt: skip
_BY_OPCODE = {op: cls for cls, op in _OPCODES.items()}
_DATA_RECORDS = (Header, Schema, Channel, Message, Chunk, MessageIndex, Attachment, Metadata)
_SUMMARY_RECORDS = (Schema, Channel, Statistics, ChunkIndex, AttachmentIndex, MetadataIndex, SummaryOffset)
_FOOTER_CRC_SPAN = 1 + 8 + 8 + 8  # the footer's opcode, length, summary_start, summary_offset_start


class _Truncated(Exception):
    """A read would go past the end of the file."""


class _Overrun(Exception):
    """A record's field would go past the record's own claimed end."""


class _ExactReader(io.BufferedIOBase):
    """A file view whose reads return exactly what is asked, or raise _Truncated.

    mcap's stream reader takes a short read for data; with this it stops cleanly at the
    record a crash cut off, and never allocates a bogus huge length.
    """

    def __init__(self, f: IO[bytes], size: int, limit: int | None = None) -> None:
        self._f = f
        self._size = size
        self._limit = limit  # reads past it raise _Overrun first: a record's claimed end

    def readable(self) -> bool:
        return True

    def read(self, n: int | None = -1) -> bytes:
        pos = self._f.tell()
        if n is None or n < 0:
            n = self._size - pos
        if self._limit is not None and pos + n > self._limit:
            raise _Overrun(pos)
        if pos + n > self._size:
            raise _Truncated(pos)
        data = self._f.read(n)
        if len(data) != n:  # pragma: no cover - the file shrank while being read
            raise _Truncated(pos)
        return data

    def tell(self) -> int:
        return self._f.tell()


@dataclass
class FileStream:
    """The records of an MCAP file in file order, checked; see the module docstring.

    Iterating yields ``(chunk number, record)`` (0 outside chunks; the records of a chunk are
    yielded one by one, the chunk itself is not). Afterwards: ``verdict``, ``problems``,
    ``good_bytes`` (end of the last whole, valid record of the data section) and
    ``data_whole`` (the data section was read to its end: no record of it is missing).
    """

    f: BinaryIO
    size: int
    problems: list[str] = field(default_factory=list)
    good_bytes: int = 0
    data_whole: bool = False
    cut: bool = False
    footer: bool = False
    data_crc: int = 0
    """The data-section CRC of the data end record (0: none was written)."""
    stopped_at: int | None = None
    """Where the record that ended the reading starts (None: read to the end)."""
    stop_reason: str = ""
    """Why reading stopped there (the problem without its place)."""
    chunks: list[tuple[int, int]] = field(default_factory=list)
    """(offset, length) of every chunk record."""
    message_count: int = 0
    damaged_attachments: list[str] = field(default_factory=list)
    """Names of attachments that fail their CRC (left out; reading went on past them)."""
    _offsets: dict[str, list[int]] = field(default_factory=lambda: {"attachment": [], "metadata": []})
    _summary: list[tuple[int, McapRecord]] = field(default_factory=list)
    _summary_start: int = 0

    @property
    def verdict(self) -> Verdict:
        if self.footer and self.data_whole and not self.problems:
            return "complete"
        return "incomplete" if self.cut and len(self.problems) == 1 else "damaged"

    def __iter__(self) -> Iterator[tuple[int, McapRecord]]:
        self.f.seek(0)
        reader = _ExactReader(self.f, self.size)
        stream: Iterator[McapRecord] = StreamReader(
            cast(IO[bytes], reader), emit_chunks=True, validate_crcs=True
        ).records
        start, chunk_no = len(MAGIC), 0
        while True:
            try:
                rec = next(stream)
            except StopIteration:
                break
            except CRCValidationError as e:
                if not isinstance(e.record, DataEnd):
                    self._stop(start, f"a {type(e.record).__name__} fails its CRC")
                    return
                # every chunk and attachment passed its own CRC: the events are whole
                self.problems.append(
                    "the data section fails its CRC"
                    + (
                        " too"
                        if self.damaged_attachments
                        else " (a byte outside the chunks and attachments changed: the header, "
                        "a metadata record or an index)"
                    )
                )
                self._data_end(e.record)
                start = self.good_bytes = self._summary_start = self._end_of(start)
                self.f.seek(start)
                stream = StreamReader(cast(IO[bytes], reader), skip_magic=True, emit_chunks=True).records
                continue
            except Exception as e:  # mcap, zstd, lz4, struct, utf-8: damaged bytes raise many kinds
                self._stop(start, _describe(e))
                return
            end = reader.tell()
            why = self._frame_problem(start, end, rec)
            if why is not None:
                self._stop(start, why)
                return
            if isinstance(rec, Chunk):
                try:
                    inner = self._open_chunk(rec)
                except CRCValidationError:
                    self._stop(
                        start, "the chunk " + ("fails its CRC" if rec.uncompressed_crc else "has no CRC")
                    )
                    return
                except Exception as e:
                    self._stop(start, f"the chunk does not decompress ({_describe(e)})")
                    return
                chunk_no += 1
                self.chunks.append((start, end - start))
                self.good_bytes = end
                for r in inner:
                    self.message_count += isinstance(r, Message)
                    yield chunk_no, r
            else:
                self.good_bytes = end
                if isinstance(rec, Attachment | Metadata):
                    self._offsets["attachment" if isinstance(rec, Attachment) else "metadata"].append(start)
                bad = self._attachment_problem(start, end, rec) if isinstance(rec, Attachment) else None
                if bad is not None and isinstance(rec, Attachment):  # its framing is whole: read on
                    self.problems.append(bad + ": it is left out")
                    self.damaged_attachments.append(rec.name)
                elif isinstance(rec, DataEnd):
                    self._data_end(rec)
                    self._summary_start = end
                elif isinstance(rec, Footer):
                    self._check_footer(start, rec)
                elif self.data_whole:
                    self._summary.append((start, rec))
                else:
                    self.message_count += isinstance(rec, Message)
                    yield 0, rec
            start = end
        self.good_bytes = reader.tell()
        if self.good_bytes != self.size:
            self.problems.append(f"{counted(self.size - self.good_bytes, 'byte')} follow the closing magic")

    def _data_end(self, rec: DataEnd) -> None:
        self.data_crc, self.data_whole = rec.data_section_crc, True

    # -- checks -----------------------------------------------------------------------

    def _pread(self, n: int, offset: int) -> bytes:
        return os.pread(self.f.fileno(), n, offset)

    def _end_of(self, start: int) -> int:
        (length,) = struct.unpack("<Q", self._pread(8, start + 1))
        return int(start + 9 + length)

    def _frame_problem(self, start: int, end: int, rec: McapRecord) -> str | None:
        """Why the record read from ``start`` to ``end`` is not what the file says there, if it is not."""
        head = self._pread(9, start)
        opcode, length = head[0], struct.unpack("<Q", head[1:])[0]
        name = type(rec).__name__
        if opcode != _OPCODES[type(rec)]:
            return f"a record of unknown type {opcode:#04x}"
        builder = RecordBuilder()
        rec.write(builder)  # type: ignore[no-untyped-call, unused-ignore]
        size = len(builder.end()) - 9  # type: ignore[no-untyped-call, unused-ignore]
        if start + 9 + length != end or size != length:
            return f"the {name} record's length field says {length} bytes, its fields take {size}"
        if isinstance(rec, Header) != (start == len(MAGIC)):
            return "the file does not start with one Header record"
        if not self.data_whole and not isinstance(rec, (*_DATA_RECORDS, DataEnd)):
            return f"a {name} record inside the data section"
        if self.data_whole and not isinstance(rec, (*_SUMMARY_RECORDS, Footer)):
            return f"a {name} record after the data end"
        return None

    def _attachment_problem(self, start: int, end: int, rec: Attachment) -> str | None:
        stored = struct.unpack("<I", self._pread(4, end - 4))[0]
        if stored == 0 or zlib.crc32(self._pread(end - start - 13, start + 9)) != stored:
            return f"the attachment {rec.name!r} at byte {start} " + (
                "has no CRC" if stored == 0 else "fails its CRC"
            )
        return None

    @staticmethod
    def _open_chunk(chunk: Chunk) -> list[McapRecord]:
        if chunk.uncompressed_crc == 0:
            raise CRCValidationError(0, 0, chunk)  # dmarl writes a CRC for every chunk
        if chunk.uncompressed_size > MAX_RECORD_BYTES:  # never allocate what a damaged size claims
            raise ValueError(f"claims {chunk.uncompressed_size} bytes once decompressed")
        return breakup_chunk(chunk, validate_crc=True)

    def _check_footer(self, start: int, footer: Footer) -> None:
        self.footer = True
        first_offset = next((o for o, r in self._summary if isinstance(r, SummaryOffset)), 0)
        want_start = self._summary_start if self._summary else 0
        if (footer.summary_start, footer.summary_offset_start) != (want_start, first_offset):
            self.problems.append("the footer does not point at the summary")
            return
        crc_from = footer.summary_start or start
        if footer.summary_crc == 0:
            self.problems.append("the summary has no CRC")
        elif zlib.crc32(self._pread(start + _FOOTER_CRC_SPAN - crc_from, crc_from)) != footer.summary_crc:
            self.problems.append("the summary fails its CRC")
        else:
            self.problems.extend(self._summary_disagreements())

    def _summary_disagreements(self) -> list[str]:
        records = [r for _, r in self._summary]
        out: list[str] = []
        stats = [r for r in records if isinstance(r, Statistics)]
        if stats and stats[0].message_count != self.message_count:
            out.append(
                f"the summary counts {stats[0].message_count} messages, "
                f"the data section holds {self.message_count}"
            )
        indexed = sorted((r.chunk_start_offset, r.chunk_length) for r in records if isinstance(r, ChunkIndex))
        if indexed != sorted(self.chunks):
            out.append(
                f"the summary indexes {len(indexed)} chunks, the data section holds {len(self.chunks)}"
            )
        for kind, cls in (("attachment", AttachmentIndex), ("metadata", MetadataIndex)):
            listed = sorted(r.offset for r in records if isinstance(r, cls))
            if listed != sorted(self._offsets[kind]):
                out.append(f"the summary's {kind} index does not match the {kind} records")
        return out

    def _stop(self, start: int, why: str) -> None:
        """Reading stopped at the record that starts at ``start``: a cut, or damage."""
        self.stopped_at, self.stop_reason = start, why
        self.cut = self._is_cut(start)
        if not self.cut:
            self.problems.append(f"damaged record at byte {start}: {why}")
            return
        left = self.size - start
        where = (
            f"the file ends after its last whole record (byte {min(start, self.size)})"
            if left <= 0
            else f"the file ends inside a record that starts at byte {start} ({counted(left, 'byte')} of it "
            f"{'is' if left == 1 else 'are'} there)"
        )
        self.problems.append(
            where + (": closing the file was cut off" if self.data_whole else ", without a summary: "
                     "the writer did not close it (a crash or a kill)")
        )  # fmt: skip

    def _is_cut(self, start: int) -> bool:
        left = self.size - start
        if self.size > len(MAGIC) and self._pread(len(MAGIC), self.size - len(MAGIC)) == MAGIC:
            return False  # it ends with the closing magic: the writer closed it, nothing cut it off
        if self.footer:  # only the closing magic is left to read
            return left < len(MAGIC) and MAGIC.startswith(self._pread(left, start))
        if left < 9:  # the file ends inside the magic, or inside a record's opcode and length
            return left <= 0 or self._pread(1, start)[0] in _BY_OPCODE
        opcode = self._pread(1, start)[0]
        (length,) = struct.unpack("<Q", self._pread(8, start + 1))
        cls = _BY_OPCODE.get(opcode)
        if cls is None or start + 9 + length <= self.size or length > MAX_RECORD_BYTES:
            return False  # unknown bytes, a record inside the file, or a length no writer wrote
        # It claims more than the file holds: a cut, unless its own fields end inside the file
        # or one of them runs past the record's claimed end (a damaged field length).
        body = _ExactReader(io.BytesIO(self._pread(left - 9, start + 9)), left - 9, limit=length)
        try:
            _read_fields(cls, body, length)
        except (_Truncated, EndOfFile):
            return True
        except Exception:
            return False
        return False


def _read_fields(cls: type, body: _ExactReader, length: int) -> Any:
    stream = ReadDataStream(cast(IO[bytes], body))
    return cls.read(stream, length) if cls is Message else cls.read(stream)  # type: ignore[attr-defined]


def _describe(e: BaseException) -> str:
    if isinstance(e, _Truncated):
        return "a length field points past the end of the file"
    text = str(e).splitlines()[0] if str(e) else ""
    return f"{type(e).__name__}: {text}"[:200] if text else type(e).__name__


def read_magic(f: BinaryIO) -> bytes:
    """The file's first bytes (up to the length of the magic)."""
    f.seek(0)
    return f.read(len(MAGIC))


__all__ = ["MAGIC", "FileStream", "Verdict", "read_magic"]
