"""A lean, unchunked MCAP writer for episode journals (internal to the archive).

Same file as `mcap.writer.Writer(use_chunking=False)` produces (header, schemas, channels, messages,
metadata, attachments, data end, summary with schemas, channels, statistics, attachment and metadata
indexes, summary offsets, footer), but a message record is one `struct.pack` plus its bytes (about 6×
cheaper per sample than the generic writer). Callers check every value first (see `writer.py`): a
record is only started once all its fields are known to fit.
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from typing import Any

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
_MESSAGE = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_FIXED = 2 + 4 + 8 + 8
_PACK_MESSAGE = _MESSAGE.pack
_MESSAGE_SIZE = _MESSAGE.size
_OP_MESSAGE = int(Opcode.MESSAGE)
MAX_CHANNELS = 65535


class McapFile:
    """Appends MCAP records to the buffer `buf` (its owner hands the bytes on and clears it; `pos` counts
    every byte ever appended). profile, library: header fields."""

    def __init__(self, buf: bytearray, profile: str, library: str) -> None:
        self.buf = buf
        self.pos = 0
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._counts: defaultdict[int, int] = defaultdict(int)
        self._messages = 0
        self._start = 0
        self._end = 0
        self._metadata: list[MetadataIndex] = []
        self._attachments: list[AttachmentIndex] = []
        self._write(MAGIC)
        self._record(Header(profile=profile, library=library))

    def _write(self, data: bytes) -> None:
        self.buf += data
        self.pos += len(data)

    def _record(self, record: Any) -> tuple[int, int]:
        b = RecordBuilder()
        record.write(b)
        data = b.end()
        offset = self.pos
        self._write(data)
        return offset, len(data)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Write a schema record; returns its id (from 1)."""
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._record(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        """Write a channel record; returns its id (from 1). schema_id: 0 for no schema."""
        if len(self._channels) >= MAX_CHANNELS:
            raise ValueError(f"more than {MAX_CHANNELS} channels")
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata={})
        self._channels.append(channel)
        self._record(channel)
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        """Write one message record (values already checked: u16, u64, u64, u32)."""
        n = len(data)
        buf = self.buf
        buf += _PACK_MESSAGE(_OP_MESSAGE, _MESSAGE_FIXED + n, channel_id, sequence, log_time, publish_time)
        buf += data
        self.pos += _MESSAGE_SIZE + n
        self._counts[channel_id] += 1
        if log_time < self._start or not self._messages:
            self._start = log_time
        if log_time > self._end:
            self._end = log_time
        self._messages += 1

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset, length = self._record(Metadata(name=name, metadata=data))
        self._metadata.append(MetadataIndex(offset=offset, length=length, name=name))

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        offset, length = self._record(Attachment(create_time=create_time, log_time=log_time, name=name,
                                                 media_type=media_type, data=data))
        self._attachments.append(AttachmentIndex(offset=offset, length=length, create_time=create_time,
                                                 log_time=log_time, data_size=len(data), name=name,
                                                 media_type=media_type))

    def finish(self) -> None:
        """Write data end, the summary and the footer (the output stays open)."""
        self._record(DataEnd(data_section_crc=0))
        start = self.pos
        b = RecordBuilder()
        offsets = []
        stats = Statistics(message_count=self._messages, schema_count=len(self._schemas),
                           channel_count=len(self._channels), attachment_count=len(self._attachments),
                           metadata_count=len(self._metadata), chunk_count=0, message_start_time=self._start,
                           message_end_time=self._end, channel_message_counts=dict(self._counts))
        for opcode, group in ((Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels),
                              (Opcode.STATISTICS, [stats]), (Opcode.ATTACHMENT_INDEX, self._attachments),
                              (Opcode.METADATA_INDEX, self._metadata)):
            group_start = b.count
            for record in group:
                record.write(b)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=start + group_start,
                                         group_length=b.count - group_start))
        offset_start = start + b.count
        for o in offsets:
            o.write(b)
        summary = b.end()
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, start, offset_start), zlib.crc32(summary))
        self._write(summary)
        self._record(Footer(summary_start=start, summary_offset_start=offset_start, summary_crc=crc))
        self._write(MAGIC)
