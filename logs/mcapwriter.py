"""A small MCAP writer (spec v0, https://mcap.dev/spec) built for a writer thread beside a
real-time loop: little Python per message, and nothing long under the GIL.

Why not ``mcap.writer.Writer``: it builds a dataclass per message and writes each message-index
entry with its own ``struct.pack`` call, so finalising a chunk of a few thousand messages holds
the GIL for several milliseconds, and the control thread, which needs the GIL to wake up, waits
that long.  Here a message is one ``struct.pack`` into a bytearray plus two appends to an
``array('Q')``; finalising a chunk is zstd and ``zlib.crc32`` straight from the chunk buffer,
16 KiB at a time with a call between slices (where the recorder waits out the real-time loop's busy
part), and file writes of the pieces as they are: no copy of a chunk under the GIL, no long stretch
of computation, and the chunk buffer is allocated once and reused.  Why, measured in the
User-Mode-Linux guest (1 kHz pair, 10 s, 3 rounds each): there a compute-bound thread delays a
real-time wake-up by up to ~5 ms, a page fault costs ~22 us (3.8 on the host), and the first
version (one zstd call and the record copies per 512 KiB chunk, a fresh buffer each) gave 8-15 wake
stalls over 3 ms per run (max 7.5-14.9 ms) and 0.27-0.57 % overruns; this one with the recorder's
pauses 0-1 (max 4.1 ms) and 0.02-0.45 %, as with no log at all (0-1, max 5.6 ms; 0.01-0.15 %).
The output is checked by the tests with the python ``mcap`` reader, Rerun's Rust reader and
``@mcap/core`` (Foxglove's).

Layout written: magic, Header, then at top level Schema / Channel / Attachment / Metadata
records as they are added, and Chunk records (each followed by its MessageIndex records);
``finish`` writes DataEnd and a summary (schemas, channels, statistics, chunk / attachment /
metadata indexes, summary offsets), the Footer and the closing magic.  Everything is indexed.
"""

from __future__ import annotations

import os
import struct
import zlib
from array import array
from typing import IO, Callable

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX, OP_CHUNK_INDEX = range(1, 9)
OP_ATTACHMENT, OP_ATTACHMENT_INDEX, OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = \
    range(9, 16)

_MSG = struct.Struct("<BQHIQQ")     # opcode, record length, channel, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<BQQQQI")   # opcode, record length, start, end, uncompressed size, crc
_INDEX_HEAD = struct.Struct("<BQHI")     # opcode, record length, channel, entries' byte length
_INITIAL_CHUNK_BUFFER = 64 * 1024
_SLICE = 16 * 1024     # bytes compressed between two system calls (~0.1 ms; the ratio ~0.6 % worse)
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


def _s(text: str) -> bytes:
    b = text.encode()
    return _U32.pack(len(b)) + b


def _strmap(d: dict[str, str]) -> bytes:
    body = b"".join(_s(k) + _s(v) for k, v in d.items())
    return _U32.pack(len(body)) + body


def _record(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


class McapWriter:
    """Append-only MCAP writer; not thread-safe (one writer thread owns it)."""

    def __init__(self, stream: IO[bytes], *, library: str, profile: str = "", compression_level: int = 3,
                 chunk_capacity: int = _INITIAL_CHUNK_BUFFER) -> None:
        """``chunk_capacity``: bytes of the chunk buffer, allocated and touched here (a writer that cuts
        its chunks at N bytes gives N plus its largest message: doubling the buffer mid-run, fresh
        pages under the GIL, stalled a 1 kHz loop in the guest once a run, for 18-37 ms)."""
        import zstandard

        self._f = stream
        self._zstd = zstandard.ZstdCompressor(level=compression_level)
        self._pos = 0
        self._schemas: list[bytes] = []
        self._channels: list[bytes] = []
        self._chunk_indexes: list[bytes] = []
        self._attachment_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._counts: dict[int, int] = {}
        self._n_messages = 0
        self._n_attachments = 0
        self._n_metadata = 0
        self._t_min: int | None = None
        self._t_max = 0
        self._buf = bytearray(chunk_capacity)   # the open chunk: _buf[:_len]; zeroed (touched) now, reused
        self._len = 0
        self._index: dict[int, array] = {}
        self._c_min: int | None = None
        self._c_max = 0
        self._finished = False
        self._write(MAGIC + _record(OP_HEADER, _s(profile) + _s(library)))

    def _write(self, data: bytes | array) -> None:
        self._f.write(data)
        self._pos += memoryview(data).nbytes

    # ------------------------------------------------------------------ definitions

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        rec = _record(OP_SCHEMA, _U16.pack(sid) + _s(name) + _s(encoding) + _U32.pack(len(data)) + data)
        self._schemas.append(rec)
        self._write(rec)
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        cid = len(self._channels) + 1
        rec = _record(OP_CHANNEL, _U16.pack(cid) + _U16.pack(schema_id) + _s(topic) + _s(message_encoding)
                      + _strmap(metadata or {}))
        self._channels.append(rec)
        self._counts[cid] = 0
        self._write(rec)
        return cid

    def add_attachment(self, name: str, media_type: str, data: bytes, *, log_time: int, create_time: int) -> None:
        body = _U64.pack(log_time) + _U64.pack(create_time) + _s(name) + _s(media_type) + _U64.pack(len(data)) + data
        rec = _record(OP_ATTACHMENT, body + _U32.pack(zlib.crc32(body)))
        self._attachment_indexes.append(_record(OP_ATTACHMENT_INDEX, _U64.pack(self._pos) + _U64.pack(len(rec))
                                                + _U64.pack(log_time) + _U64.pack(create_time)
                                                + _U64.pack(len(data)) + _s(name) + _s(media_type)))
        self._n_attachments += 1
        self._write(rec)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        rec = _record(OP_METADATA, _s(name) + _strmap(data))
        self._metadata_indexes.append(_record(OP_METADATA_INDEX, _U64.pack(self._pos) + _U64.pack(len(rec)) + _s(name)))
        self._n_metadata += 1
        self._write(rec)

    # ------------------------------------------------------------------ messages

    def add_message(self, channel_id: int, log_time: int, data: bytes, sequence: int = 0) -> None:
        """Append to the open chunk (publish_time = log_time)."""
        buf = self._buf
        off = self._len
        end = off + _MSG.size + len(data)
        if end > len(buf):
            buf.extend(bytes(max(end - len(buf), len(buf))))   # double (a message beyond the capacity)
        _MSG.pack_into(buf, off, OP_MESSAGE, 22 + len(data), channel_id, sequence, log_time, log_time)
        buf[off + _MSG.size:end] = data
        self._len = end
        idx = self._index.get(channel_id)
        if idx is None:
            idx = self._index[channel_id] = array("Q")
        idx.append(log_time)
        idx.append(off)
        if self._c_min is None or log_time < self._c_min:
            self._c_min = log_time
        if log_time > self._c_max:
            self._c_max = log_time
        self._counts[channel_id] += 1

    @property
    def chunk_bytes(self) -> int:
        return self._len

    def _compress(self, between: Callable[[], None]) -> tuple[list[bytes], int]:
        """The open chunk as one zstd frame (in parts) and its CRC-32, a slice at a time with
        ``between()`` (a system call at least) after each: a long stretch of computation here delays
        a real-time thread's wake-up where the kernel does not preempt user code at once (the
        User-Mode-Linux guest: up to ~5 ms behind a compute-bound process, ~0.1 ms behind one that
        makes system calls)."""
        import zstandard

        view = memoryview(self._buf)[:self._len]
        try:
            z = self._zstd.compressobj(size=self._len)
            parts, crc = [], 0
            for i in range(0, self._len, _SLICE):
                piece = view[i:i + _SLICE]
                parts.append(z.compress(piece))
                parts.append(z.flush(zstandard.COMPRESSOBJ_FLUSH_BLOCK))   # else a 128 KiB block at once
                crc = zlib.crc32(piece, crc)
                between()
            parts.append(z.flush())
        finally:
            view.release()      # the buffer may grow again only once no view of it is left
        return [p for p in parts if p], crc

    def flush_chunk(self, between: Callable[[], None] = os.sched_yield) -> None:
        """Write the open chunk (zstd) and its message indexes, then flush the stream; ``between``
        is called between two slices of the compression (a system call at least)."""
        if not self._len:
            self._f.flush()
            return
        comp, crc = self._compress(between)
        t0, t1 = self._c_min or 0, self._c_max
        size = sum(map(len, comp))
        tail = _s("zstd") + _U64.pack(size)
        head = _CHUNK_HEAD.pack(OP_CHUNK, 28 + len(tail) + size, t0, t1, self._len, crc) + tail
        start = self._pos
        self._write(head)
        for part in comp:
            self._write(part)
        chunk_len = self._pos - start
        idx_offsets = b""
        for cid in sorted(self._index):
            entries = self._index[cid]
            idx_offsets += _U16.pack(cid) + _U64.pack(self._pos)
            self._write(_INDEX_HEAD.pack(OP_MESSAGE_INDEX, 6 + 8 * len(entries), cid, 8 * len(entries)))
            self._write(entries)    # (log_time, offset) pairs as u64, little endian like the host
            self._n_messages += len(entries) // 2
        index_len = self._pos - start - chunk_len
        self._chunk_indexes.append(_record(
            OP_CHUNK_INDEX, _U64.pack(t0) + _U64.pack(t1) + _U64.pack(start) + _U64.pack(chunk_len)
            + _U32.pack(len(idx_offsets)) + idx_offsets + _U64.pack(index_len) + _s("zstd")
            + _U64.pack(size) + _U64.pack(self._len)))
        if self._t_min is None or t0 < self._t_min:
            self._t_min = t0
        self._t_max = max(self._t_max, t1)
        self._len = 0
        self._index = {}
        self._c_min, self._c_max = None, 0
        self._f.flush()

    # ------------------------------------------------------------------ end

    def finish(self) -> None:
        """Last chunk, DataEnd, summary, footer, magic; flushes (does not close) the stream."""
        if self._finished:
            return
        self.flush_chunk()
        self._finished = True
        self._write(_record(OP_DATA_END, _U32.pack(0)))
        summary_start = self._pos
        parts: list[bytes] = []
        offsets: list[bytes] = []
        pos = summary_start
        counts = b"".join(_U16.pack(c) + _U64.pack(n) for c, n in sorted(self._counts.items()))
        stats = _record(OP_STATISTICS, _U64.pack(self._n_messages) + _U16.pack(len(self._schemas))
                        + _U32.pack(len(self._channels)) + _U32.pack(self._n_attachments)
                        + _U32.pack(self._n_metadata) + _U32.pack(len(self._chunk_indexes))
                        + _U64.pack(self._t_min or 0) + _U64.pack(self._t_max)
                        + _U32.pack(len(counts)) + counts)
        for op, group in ((OP_SCHEMA, self._schemas), (OP_CHANNEL, self._channels), (OP_STATISTICS, [stats]),
                          (OP_CHUNK_INDEX, self._chunk_indexes), (OP_ATTACHMENT_INDEX, self._attachment_indexes),
                          (OP_METADATA_INDEX, self._metadata_indexes)):
            if not group:
                continue
            data = b"".join(group)
            offsets.append(_record(OP_SUMMARY_OFFSET, struct.pack("<BQQ", op, pos, len(data))))
            parts.append(data)
            pos += len(data)
        summary_offset_start = pos
        summary = b"".join(parts) + b"".join(offsets)
        footer_head = struct.pack("<BQQQ", OP_FOOTER, 20, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._write(summary + footer_head + _U32.pack(crc) + MAGIC)
        self._f.flush()
