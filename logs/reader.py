"""Reading hil logs: fast vectorised columns, run info, frames and events; clear errors.

    cols = read_cycles("runs/x.mcap")        # dict of numpy arrays, one entry per cycle
    info = read_run_info("runs/x.mcap")      # config / model documents, DBC, versions, case
    frames = read_frames("runs/x.mcap")      # raw CAN frames (timestamp, id, data, direction)

This module parses MCAP itself (top-level records, chunks, message indexes) so that a whole
chunk of Cycle messages decodes with one numpy gather and a structured-dtype view; the fixed
wire layout that makes this possible is described in logs/schema.py.  Messages that do not
have that layout fall back to the protobuf runtime.  The python ``mcap`` package and
``@mcap/core`` (Foxglove's reader) read the same files; the tests check all three agree.

Strictness.  A file that was not finalised (the recorder was killed, the disk filled, the
file was cut) raises LogError saying so and how many cycles are readable; pass
``recover=True`` (``--recover`` on the command line) to read every complete chunk.  A file
that is not MCAP, not a hil log, or of a newer log schema version raises LogError too.

Damage.  A chunk whose CRC or compression fails, a message index that points outside its
chunk, or a record whose length runs past the end of the file raise LogError naming the byte
offset.  With ``recover=True`` a bad chunk is skipped (the others are read), a bad index is
replaced by a linear scan of its chunk, and the top-level scan resynchronises on the next
chunk record; each is listed in ``LogFile.damage`` and reported once on stderr.
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import LogError
from logs import schema

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX = 1, 2, 3, 4, 5, 6, 7
OP_ATTACHMENT, OP_METADATA, OP_DATA_END = 9, 12, 15
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MSG_HEAD = 31        # opcode 1 + length 8 + channel 2 + sequence 4 + log_time 8 + publish_time 8
DEFAULT_BATCH = 65536


class _Buf:
    """Little-endian primitives over a memoryview, with bounds checks that raise LogError."""

    __slots__ = ("b", "p", "end", "what")

    def __init__(self, b: memoryview, p: int, end: int, what: str) -> None:
        self.b, self.p, self.end, self.what = b, p, end, what

    def _need(self, n: int) -> None:
        if self.p + n > self.end:
            raise LogError(f"malformed {self.what} record")

    def u16(self) -> int:
        self._need(2)
        v = _U16.unpack_from(self.b, self.p)[0]
        self.p += 2
        return v

    def u32(self) -> int:
        self._need(4)
        v = _U32.unpack_from(self.b, self.p)[0]
        self.p += 4
        return v

    def u64(self) -> int:
        self._need(8)
        v = _U64.unpack_from(self.b, self.p)[0]
        self.p += 8
        return v

    def raw(self, n: int) -> memoryview:
        self._need(n)
        v = self.b[self.p:self.p + n]
        self.p += n
        return v

    def string(self) -> str:
        return bytes(self.raw(self.u32())).decode("utf-8", "replace")

    def strmap(self) -> dict[str, str]:
        n = self.u32()
        stop = self.p + n
        out = {}
        while self.p < stop:
            k = self.string()
            out[k] = self.string()
        return out


@dataclass
class _ChunkRef:
    offset: int                  # file offset of the chunk record
    start_ns: int
    end_ns: int
    uncompressed_size: int
    crc: int
    compression: str
    data_pos: int                # file offset of the (compressed) records
    data_len: int
    index: dict[int, np.ndarray] = field(default_factory=dict)   # channel -> (n, 2) u64 (log_time, offset)
    index_ok: bool = True        # False: a message index record of this chunk was malformed


@dataclass(frozen=True)
class Channel:
    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes


@dataclass(frozen=True, eq=False)
class RunInfo(Mapping):
    """What a log says about the run that made it (also a read-only Mapping of these fields)."""

    path: str
    config_doc: dict[str, Any]        # the merged scenario document (Scenario.raw)
    model_doc: dict[str, Any]         # the model file (controller.model_file.model_to_dict)
    design_doc: dict[str, Any] | None  # the observer design it ran with (None: not recorded)
    dbc_text: str                     # the bench.dbc the frames were encoded with
    hil_version: str
    git_revision: str
    git_dirty: bool | None
    controller_kind: str
    schema_version: int
    source: str                       # sim | control | demo | ...
    case_index: int | None
    case_name: str
    x0: list[float] | None
    period_s: float
    n_theta_f: int
    n_theta_g: int
    finalised: bool
    metadata: dict[str, str]          # the raw hil.log record
    end: dict[str, str] | None        # the hil.log_end record (None if not finalised)

    def __getitem__(self, key: str) -> Any:
        if key not in self.__dataclass_fields__:
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(self.__dataclass_fields__)

    def __len__(self) -> int:
        return len(self.__dataclass_fields__)


class LogFile:
    """One scan of an MCAP file's top-level records (chunks are decompressed lazily)."""

    def __init__(self, path: str | Path, *, recover: bool = False) -> None:
        self.path = str(path)
        self.recover = recover
        p = Path(path)
        if p.is_dir():
            raise LogError(f"{path}: is a directory, not a log file")
        try:
            self._fd = os.open(p, os.O_RDONLY)
        except FileNotFoundError:
            raise LogError(f"{path}: no such file") from None
        except OSError as e:
            raise LogError(f"{path}: cannot open: {e.strerror}") from None
        try:
            size = os.fstat(self._fd).st_size
            if size == 0:
                raise LogError(f"{path}: not an MCAP file (the file is empty)")
            self.size = size
            if size < len(MAGIC) or self._read(0, len(MAGIC)) != MAGIC:
                raise LogError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")
            self.chunks: list[_ChunkRef] = []
            self.attachments: dict[str, tuple[str, bytes]] = {}
            self.metadata: dict[str, dict[str, str]] = {}
            self.schemas: dict[int, tuple[str, str, bytes]] = {}
            self.channel_defs: dict[int, tuple[int, str, str]] = {}    # id -> (schema id, topic, encoding)
            self.channel_meta: dict[int, dict[str, str]] = {}          # id -> the channel's metadata
            self.attachment_times: dict[str, tuple[int, int]] = {}     # name -> (log_time, create_time)
            self.loose: dict[int, list[int]] = {}                      # top-level messages (unchunked files)
            self.library = ""
            self.data_end = False
            self.truncated_at: int | None = None
            self.damaged_at: int | None = None     # where the top-level scan derailed in a complete file
            self.damage: list[str] = []            # what recover skipped or rescanned
            self._scan()
            self.finalised = self.data_end and self._read(size - len(MAGIC), len(MAGIC)) == MAGIC
            if not self.finalised and self.truncated_at is None:
                self.truncated_at = size
        except BaseException:
            os.close(self._fd)
            raise

    def _read(self, pos: int, n: int) -> bytes:
        """n bytes at pos (pread: no mapping, so reading a big log keeps the RSS small)."""
        out = os.pread(self._fd, n, pos)
        while len(out) < n:
            more = os.pread(self._fd, n - len(out), pos + len(out))
            if not more:
                break
            out += more
        return out

    # ---------------------------------------------------------------- top-level scan

    def _derail(self, pos: int, why: str) -> int | None:
        """The scan cannot go on at pos: where to resume (recover and a chunk record follows), or
        None (stop here: a cut file, or a damaged one without recover)."""
        complete = self._read(self.size - len(MAGIC), len(MAGIC)) == MAGIC and pos < self.size - len(MAGIC)
        if complete and self.damaged_at is None:
            self.damaged_at = pos
        if not self.recover:
            self.truncated_at = pos
            return None
        nxt = self._next_chunk(pos + 1)
        if nxt is None:
            if complete:
                self._note(f"byte {pos}: {why}; no chunk record after it")
            self.truncated_at = pos
            return None
        self._note(f"byte {pos}: {why}; resumed at the chunk record at byte {nxt} "
                   f"({nxt - pos} bytes skipped)")
        return nxt

    _CHUNK_MARKS = (b"\x04\x00\x00\x00zstd", b"\x03\x00\x00\x00lz4")   # compression name, 37 bytes in

    def _next_chunk(self, start: int) -> int | None:
        """The offset of the next plausible chunk record at or after start (linear search)."""
        step = 1 << 20
        pos = start
        while pos < self.size:
            block = self._read(pos, step + 64)
            hits = [i for i in (block.find(m, 37) for m in self._CHUNK_MARKS) if i >= 0]
            while hits:
                i = min(hits)
                cand = pos + i - 37
                if cand >= start and block[i - 37] == OP_CHUNK:
                    ln = _U64.unpack_from(block, i - 36)[0]
                    if cand + 9 + ln <= self.size:
                        return cand
                hits = [j for j in (block.find(m, i + 1) for m in self._CHUNK_MARKS) if j >= 0]
            pos += step
        return None

    def _note(self, what: str) -> None:
        import sys
        self.damage.append(what)
        print(f"warning: {self.path}: damaged log, {what}", file=sys.stderr, flush=True)

    def _scan(self) -> None:
        size = self.size
        pos = len(MAGIC)
        while pos < size:
            if pos + 9 > size:
                self.truncated_at = pos
                return
            head = self._read(pos, 9)
            op = head[0]
            ln = _U64.unpack_from(head, 1)[0]
            body = pos + 9
            end = body + ln
            if end > size or not 1 <= op <= OP_DATA_END:
                nxt = self._derail(pos, f"a record (opcode {op}) of {ln} bytes runs past the end of the file"
                                   if end > size else f"unknown opcode {op}")
                if nxt is None:
                    return
                pos = nxt
                continue
            if op == OP_CHUNK:
                raw = self._read(body, min(ln, 64))        # the fixed fields and the compression name
                r = _Buf(memoryview(raw), 0, len(raw), "chunk")
            elif op in (OP_MESSAGE, OP_FOOTER):
                raw = self._read(body, min(ln, 16))
                r = _Buf(memoryview(raw), 0, len(raw), "message")
            else:
                raw = self._read(body, ln)
                r = _Buf(memoryview(raw), 0, len(raw), _OPNAMES.get(op, f"opcode {op}"))
            try:
                if op == OP_CHUNK:
                    start_ns, end_ns, usize, crc = r.u64(), r.u64(), r.u64(), r.u32()
                    comp = r.string()
                    dlen = r.u64()
                    dpos = body + r.p
                    if dpos + dlen > end:
                        raise LogError("malformed chunk record")
                    self.chunks.append(_ChunkRef(pos, start_ns, end_ns, usize, crc, comp, dpos, dlen))
                elif op == OP_MESSAGE_INDEX:
                    ch = r.u16()
                    n = r.u32()
                    if self.chunks and n % 16 == 0 and r.p + n <= len(raw):
                        self.chunks[-1].index[ch] = np.frombuffer(raw, dtype="<u8", count=n // 8,
                                                                  offset=r.p).reshape(-1, 2).copy()
                    elif self.chunks:
                        self.chunks[-1].index_ok = False
                elif op == OP_ATTACHMENT:
                    times = (r.u64(), r.u64())
                    name, media = r.string(), r.string()
                    data = bytes(r.raw(r.u64()))
                    self.attachments[name] = (media, data)
                    self.attachment_times[name] = times
                elif op == OP_METADATA:
                    name = r.string()
                    self.metadata[name] = r.strmap()
                elif op == OP_SCHEMA:
                    sid = r.u16()
                    name, enc = r.string(), r.string()
                    self.schemas[sid] = (name, enc, bytes(r.raw(r.u32())))
                elif op == OP_CHANNEL:
                    cid, sid = r.u16(), r.u16()
                    topic, enc = r.string(), r.string()
                    self.channel_defs[cid] = (sid, topic, enc)
                    self.channel_meta[cid] = r.strmap()
                elif op == OP_MESSAGE:
                    self.loose.setdefault(r.u16(), []).append(pos)
                elif op == OP_HEADER:
                    r.string()
                    self.library = r.string()
                elif op == OP_DATA_END:
                    self.data_end = True
                    return
            except LogError as e:
                if not self.recover:
                    raise LogError(f"{self.path}: {e} at byte {pos}; --recover skips it") from None
                nxt = self._derail(pos, str(e))
                if nxt is None:
                    return
                pos = nxt
                continue
            pos = end

    # ---------------------------------------------------------------- checks

    def require_finalised(self, what: str = "cycles") -> None:
        if self.finalised or self.recover:
            return
        n = self.count_complete("cycle")
        if self.damaged_at is not None:
            raise LogError(f"{self.path}: the log is damaged at byte {self.damaged_at} of {self.size} (a record "
                           f"there cannot be read); --recover reads the {n} cycles before it and every "
                           "intact chunk after it")
        recoverable = (f"{n} cycles in {len(self.complete_chunks())} complete chunks are readable with --recover"
                       if n else "no complete chunk of cycles is recoverable")
        raise LogError(f"{self.path}: the log was not finalised (the recording was killed, or the file is "
                       f"cut at byte {self.truncated_at} of {self.size}); {recoverable}")

    def complete_chunks(self) -> list[_ChunkRef]:
        return self.chunks

    def count_complete(self, which: str) -> int:
        ch = self.channel_id(which, required=False)
        if ch is None:
            return 0
        n = 0
        for c in self.chunks:
            if c.index:
                idx = c.index.get(ch)
                n += 0 if idx is None else len(idx)
                continue
            try:        # a chunk written without its index (the writer stopped right after it)
                n += len(self._scan_chunk(self._chunk_bytes(c), c).get(ch, ()))
            except LogError:
                pass
        return n

    def hil_metadata(self) -> dict[str, str]:
        meta = self.metadata.get("hil.log")
        if meta is None:
            if not self.finalised and not self.chunks:
                raise LogError(f"{self.path}: truncated before its run information (cut at byte "
                               f"{self.truncated_at} of {self.size}); nothing is recoverable")
            raise LogError(f"{self.path}: an MCAP file, but not a hil log (no 'hil.log' metadata record)")
        try:
            v = int(meta.get("schema_version", ""))
        except ValueError:
            raise LogError(f"{self.path}: bad schema_version {meta.get('schema_version')!r} in its hil.log metadata") from None
        if v > schema.SCHEMA_VERSION:
            raise LogError(f"{self.path}: written with log schema version {v}, newer than this hil "
                           f"(version {HIL_VERSION_STR}) reads (up to {schema.SCHEMA_VERSION}); upgrade hil")
        if v < 1:
            raise LogError(f"{self.path}: unknown log schema version {v}")
        return meta

    # ---------------------------------------------------------------- channels

    def _chunk_bytes(self, c: _ChunkRef) -> bytes:
        raw = self._read(c.data_pos, c.data_len)
        try:
            if c.compression == "zstd":
                import zstandard
                data = zstandard.ZstdDecompressor().decompress(raw, max_output_size=c.uncompressed_size)
            elif c.compression == "lz4":
                import lz4.frame
                data = lz4.frame.decompress(raw)
            elif c.compression == "":
                data = bytes(raw)
            else:
                raise LogError(f"{self.path}: chunk at byte {c.offset} uses unsupported compression {c.compression!r}")
        except LogError:
            raise
        except Exception as e:  # noqa: BLE001 - zstd/lz4 errors
            raise LogError(f"{self.path}: chunk at byte {c.offset} is corrupt ({e})") from None
        if len(data) != c.uncompressed_size or (c.crc and zlib.crc32(data) != c.crc):
            raise LogError(f"{self.path}: chunk at byte {c.offset} is corrupt (size or CRC mismatch)")
        return data

    def _ensure_channels(self) -> None:
        """Schemas and channels live inside the first chunk (python mcap writer); parse it."""
        if self.channel_defs:
            return
        for c in self.chunks[:2]:
            self._scan_chunk(self._chunk_bytes(c), c, register_only=True)
            if self.channel_defs:
                return

    def _scan_chunk(self, data: bytes, c: _ChunkRef | None, register_only: bool = False) -> dict[int, np.ndarray]:
        """Sequential parse of a chunk's records: registers schemas/channels, returns message offsets."""
        mv = memoryview(data)
        pos, size = 0, len(data)
        offs: dict[int, list[int]] = {}
        while pos + 9 <= size:
            op = mv[pos]
            ln = _U64.unpack_from(mv, pos + 1)[0]
            end = pos + 9 + ln
            if end > size:
                break
            if op == OP_MESSAGE:
                if not register_only:
                    offs.setdefault(_U16.unpack_from(mv, pos + 9)[0], []).append(pos)
            elif op == OP_SCHEMA:
                r = _Buf(mv, pos + 9, end, "schema")
                sid = r.u16()
                name, enc = r.string(), r.string()
                self.schemas[sid] = (name, enc, bytes(r.raw(r.u32())))
            elif op == OP_CHANNEL:
                r = _Buf(mv, pos + 9, end, "channel")
                cid, sid = r.u16(), r.u16()
                topic, enc = r.string(), r.string()
                self.channel_defs[cid] = (sid, topic, enc)
                self.channel_meta[cid] = r.strmap()
            pos = end
        return {k: np.asarray(v, dtype=np.int64) for k, v in offs.items()}

    def channels(self) -> dict[int, Channel]:
        self._ensure_channels()
        out = {}
        for cid, (sid, topic, enc) in self.channel_defs.items():
            sname, senc, sdata = self.schemas.get(sid, ("", "", b""))
            out[cid] = Channel(cid, topic, enc, sname, senc, sdata)
        return out

    _TOPICS = {"cycle": schema.CYCLE_TOPIC, "frame": schema.FRAME_TOPIC, "event": schema.EVENT_TOPIC}

    def channel_id(self, which: str, required: bool = True) -> int | None:
        topic = self._TOPICS[which]
        for cid, ch in self.channels().items():
            if ch.topic == topic:
                return cid
        if required:
            raise LogError(f"{self.path}: no {topic} channel (not a hil log?)")
        return None

    def message_offsets(self) -> Iterator[tuple[bytes, dict[int, np.ndarray]]]:
        """Per complete chunk: (decompressed records, channel -> message record offsets)."""
        self._ensure_channels()
        last = len(self.chunks) - 1
        for i, c in enumerate(self.chunks):
            try:
                data = self._chunk_bytes(c)
            except LogError as e:
                if not self.recover:
                    raise LogError(f"{e}; --recover skips that chunk and reads the others") from None
                if i < last or self.finalised:         # a cut last chunk is the normal end of a killed run
                    self._note(f"skipped the chunk at byte {c.offset}, {str(e).rpartition('is ')[2]}")
                continue
            index = None
            if c.index and (self.finalised or i < last):
                index = {k: v[:, 1].astype(np.int64) for k, v in c.index.items()}
                if not c.index_ok or not _index_fits(data, index):
                    if not self.recover:
                        raise LogError(f"{self.path}: the message index of the chunk at byte {c.offset} is "
                                       "damaged (it points outside the chunk's messages); --recover reads that "
                                       "chunk by a linear scan")
                    self._note(f"the message index of the chunk at byte {c.offset} is bad; read by a linear scan")
                    index = None
            yield data, (self._scan_chunk(data, c) if index is None else index)
        if self.loose:
            # an unchunked file: top-level messages (another writer)
            yield self._read(0, self.size), {k: np.asarray(v, dtype=np.int64) for k, v in self.loose.items()}

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> "LogFile":
        return self

    def __exit__(self, *a: Any) -> None:
        self.close()


def _index_fits(data: bytes, index: dict[int, np.ndarray]) -> bool:
    """Whether every offset of a chunk's message index starts a whole message record of its channel."""
    u8 = np.frombuffer(data, dtype=np.uint8)
    for ch, offs in index.items():
        if not len(offs):
            continue
        if offs.min() < 0 or offs.max() + _MSG_HEAD > len(data):
            return False
        if np.any(u8[offs] != OP_MESSAGE):
            return False
        if np.any(np.ascontiguousarray(_gather(u8, offs, 9, 2)).view("<u2")[:, 0] != ch):
            return False
        if np.any(offs + 9 + _record_lengths(u8, offs) > len(data)):
            return False
    return True


_OPNAMES = {OP_CHUNK: "chunk", OP_MESSAGE_INDEX: "message index", OP_ATTACHMENT: "attachment",
            OP_METADATA: "metadata", OP_SCHEMA: "schema", OP_CHANNEL: "channel", OP_MESSAGE: "message",
            OP_HEADER: "header"}

from hil import __version__ as HIL_VERSION_STR  # noqa: E402


@contextlib.contextmanager
def _opened(path: str | Path | LogFile, recover: bool) -> Iterator[LogFile]:
    """The open LogFile given, or open (and close) the path."""
    if isinstance(path, LogFile):
        yield path
        return
    lf = open_log(path, recover=recover)
    try:
        yield lf
    finally:
        lf.close()


def open_log(path: str | Path, *, recover: bool = False) -> LogFile:
    """Scan a hil log: checks MCAP magic, hil metadata and schema version; strict about
    finalisation unless recover."""
    lf = LogFile(path, recover=recover)
    try:
        lf.hil_metadata()
        lf.require_finalised()
    except BaseException:
        lf.close()
        raise
    return lf


# --------------------------------------------------------------------------------------------
# run info


def _json_attachment(lf: LogFile, name: str) -> dict[str, Any]:
    if name not in lf.attachments:
        raise LogError(f"{lf.path}: the {name} attachment is missing")
    try:
        doc = json.loads(lf.attachments[name][1])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise LogError(f"{lf.path}: the {name} attachment is not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise LogError(f"{lf.path}: the {name} attachment must hold a JSON object")
    return doc


def run_info(lf: LogFile) -> RunInfo:
    meta = lf.hil_metadata()

    def num(key: str, conv: Any, default: Any) -> Any:
        try:
            return conv(meta[key]) if meta.get(key, "") != "" else default
        except ValueError:
            raise LogError(f"{lf.path}: bad {key} {meta[key]!r} in its hil.log metadata") from None

    dirty = meta.get("git_dirty")
    return RunInfo(
        path=lf.path, config_doc=_json_attachment(lf, "config.json"), model_doc=_json_attachment(lf, "model.json"),
        design_doc=_json_attachment(lf, "design.json") if "design.json" in lf.attachments else None,
        dbc_text=lf.attachments.get("bench.dbc", ("", b""))[1].decode("utf-8", "replace"),
        hil_version=meta.get("hil_version", ""), git_revision=meta.get("git_revision", ""),
        git_dirty=None if dirty not in ("true", "false") else dirty == "true",
        controller_kind=meta.get("controller_kind", ""), schema_version=int(meta["schema_version"]),
        source=meta.get("source", ""), case_index=num("case_index", int, None), case_name=meta.get("case_name", ""),
        x0=json.loads(meta.get("x0", "null") or "null"), period_s=num("period_s", float, 1e-3),
        n_theta_f=num("n_theta_f", int, 0), n_theta_g=num("n_theta_g", int, 0),
        finalised=lf.finalised, metadata=dict(meta), end=lf.metadata.get("hil.log_end"))


def read_run_info(path: str | Path, *, recover: bool = False) -> RunInfo:
    """The embedded config and model documents, DBC text, versions, controller kind, case."""
    with open_log(path, recover=recover) as lf:
        return run_info(lf)


# --------------------------------------------------------------------------------------------
# cycles


def _cycle_layout_of(lf: LogFile, ch: Channel) -> schema.CycleLayout | None:
    """The fixed layout matching the channel's descriptor, or None (then: protobuf runtime)."""
    if ch.schema_encoding != "protobuf" or not ch.schema_name.endswith(".Cycle"):
        raise LogError(f"{lf.path}: channel {ch.topic} has schema {ch.schema_name!r} ({ch.schema_encoding}), "
                       "not a hil Cycle")
    from google.protobuf import descriptor_pb2
    try:
        fds = descriptor_pb2.FileDescriptorSet.FromString(ch.schema_data)
    except Exception:  # noqa: BLE001
        raise LogError(f"{lf.path}: the schema of {ch.topic} is not a protobuf FileDescriptorSet") from None
    for f in fds.file:
        for m in f.message_type:
            if f"{f.package}.{m.name}" == ch.schema_name:
                got = [(x.name, x.number, x.type) for x in m.field]
                n_f = sum(1 for x in m.field if x.name.startswith("theta_f_"))
                n_g = sum(1 for x in m.field if x.name.startswith("theta_g_"))
                try:
                    want = [(x.name, x.number, x.type) for x in schema.file_descriptor(n_f, n_g).message_type[0].field]
                except ValueError:
                    return None
                return schema.cycle_layout(n_f, n_g) if got == want else None
    raise LogError(f"{lf.path}: the schema of {ch.topic} does not define {ch.schema_name}")


def _gather(u8: np.ndarray, offs: np.ndarray, start: int, length: int) -> np.ndarray:
    """(n, length) bytes u8[offs + start : offs + start + length] per row."""
    return u8[offs[:, None] + np.arange(start, start + length)]


def _record_lengths(u8: np.ndarray, offs: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(_gather(u8, offs, 1, 8)).view("<u8")[:, 0]


def _empty_cycles(n_f: int, n_g: int) -> dict[str, np.ndarray]:
    out = _columns(np.zeros(0, dtype=schema.cycle_layout(n_f, n_g).dtype), n_f, n_g)
    out["log_time_ns"] = np.zeros(0, dtype=np.int64)
    return out


_INT_FIELDS = {"cycle", "scheduled_ns", "woke_ns", "sensor_rx_ns", "command_tx_ns", "compute_ns", "status"}


def _columns(arr: np.ndarray, n_f: int, n_g: int) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for fl in schema.CYCLE_FIELDS:
        col = arr[fl.name]
        if fl.name == "overrun":
            out[fl.name] = col.astype(bool)
        elif fl.name in _INT_FIELDS:
            out[fl.name] = col.astype(np.int64)
        else:
            out[fl.name] = np.ascontiguousarray(col)
    out["theta_f"] = (np.stack([arr[f"theta_f_{i}"] for i in range(n_f)], axis=1) if n_f
                      else np.zeros((len(arr), 0)))
    out["theta_g"] = (np.stack([arr[f"theta_g_{i}"] for i in range(n_g)], axis=1) if n_g
                      else np.zeros((len(arr), 0)))
    return out


def _slow_rows(data: bytes, offs: np.ndarray, layout: schema.CycleLayout, cls: Any) -> np.ndarray:
    """Decode Cycle messages with the protobuf runtime into the layout's structured dtype."""
    arr = np.zeros(len(offs), dtype=layout.dtype)
    mv = memoryview(data)
    for i, o in enumerate(offs.tolist()):
        ln = _U64.unpack_from(mv, o + 1)[0]
        m = cls.FromString(bytes(mv[o + _MSG_HEAD:o + 9 + ln]))
        for fl in layout.fields:
            arr[fl.name][i] = getattr(m, fl.name)
    return arr


@dataclass
class ChunkPart:
    """What one chunk holds, decoded: cycle rows (the layout's structured dtype) with their
    log times, frames (read_frames columns) and events."""

    cycles: np.ndarray | None = None
    cycle_log_time_ns: np.ndarray | None = None
    frames: dict[str, np.ndarray] | None = None
    events: list["Event"] = field(default_factory=list)


class _Decoder:
    """Per-channel decoding state for one pass over a log's chunks."""

    def __init__(self, lf: LogFile, cycles: bool, frames: bool, events: bool) -> None:
        self.lf = lf
        meta = lf.hil_metadata()
        chans = lf.channels()
        self.cycle_id = lf.channel_id("cycle") if cycles else None
        self.frame_id = lf.channel_id("frame", required=False) if frames else None
        self.event_id = lf.channel_id("event", required=False) if events else None
        self.layout: schema.CycleLayout | None = None
        self.cycle_cls: Any = None
        self.frame_cls: Any = None
        self.event_cls: Any = None
        self.chans = chans
        if self.cycle_id is not None:
            ch = chans[self.cycle_id]
            try:
                self.layout = _cycle_layout_of(lf, ch)
            except LogError:
                raise
            except Exception as e:  # noqa: BLE001 - a damaged descriptor (bytes for names, ...)
                raise LogError(f"{lf.path}: the schema of {ch.topic} is damaged ({e})") from None
            if self.layout is None:
                try:
                    self.layout = schema.cycle_layout(int(meta.get("n_theta_f", 0)), int(meta.get("n_theta_g", 0)))
                except ValueError:
                    raise LogError(f"{lf.path}: bad n_theta_f / n_theta_g in its hil.log metadata") from None
                self.cycle_cls = self._cls(self.cycle_id)

    def _cls(self, cid: int) -> Any:
        ch = self.chans[cid]
        try:
            return schema.message_classes(ch.schema_data)[ch.schema_name]
        except Exception as e:  # noqa: BLE001 - protobuf refuses a damaged FileDescriptorSet in many ways
            raise LogError(f"{self.lf.path}: the schema of {ch.topic} is damaged ({str(e)[:120]})") from None

    def decode(self, data: bytes, index: dict[int, np.ndarray]) -> ChunkPart:
        try:
            return self._decode(data, index)
        except LogError:
            raise
        except Exception as e:  # noqa: BLE001 - messages that do not match their (damaged) schema
            raise LogError(f"{self.lf.path}: messages do not decode with the log's schema ({e!r:.120})") from None

    def _decode(self, data: bytes, index: dict[int, np.ndarray]) -> ChunkPart:
        part = ChunkPart()
        u8 = np.frombuffer(data, dtype=np.uint8)
        if self.cycle_id is not None:
            offs = index.get(self.cycle_id)
            if offs is not None and len(offs):
                part.cycles = self._cycles(data, u8, offs)
                part.cycle_log_time_ns = _log_times(u8, offs)
        if self.frame_id is not None:
            offs = index.get(self.frame_id)
            if offs is not None and len(offs):
                plen = _record_lengths(u8, offs).astype(np.int64) - (_MSG_HEAD - 9)
                fr = _frames_block(u8, offs, plen)
                if fr is None:
                    if self.frame_cls is None:
                        self.frame_cls = self._cls(self.frame_id)
                    fr = _frames_slow(data, offs, self.frame_cls)
                fr["log_time_ns"] = _log_times(u8, offs)
                part.frames = fr
        if self.event_id is not None:
            offs = index.get(self.event_id)
            if offs is not None and len(offs):
                if self.event_cls is None:
                    self.event_cls = self._cls(self.event_id)
                mv = memoryview(data)
                for o in offs.tolist():
                    ln = _U64.unpack_from(mv, o + 1)[0]
                    lt = _U64.unpack_from(mv, o + 15)[0]
                    m = self.event_cls.FromString(bytes(mv[o + _MSG_HEAD:o + 9 + ln]))
                    part.events.append(Event(lt, m.timestamp_ns, m.cycle, m.source, m.kind, m.code, m.message))
        return part

    def _cycles(self, data: bytes, u8: np.ndarray, offs: np.ndarray) -> np.ndarray:
        layout = self.layout
        assert layout is not None
        L = layout.size
        if self.cycle_cls is None and np.all(_record_lengths(u8, offs) == L + _MSG_HEAD - 9):
            g = _gather(u8, offs, _MSG_HEAD, L)
            if np.array_equal(g[:, layout.tag_positions],
                              np.broadcast_to(layout.tag_bytes, (len(offs), len(layout.tag_bytes)))):
                return g.view(layout.dtype)[:, 0]
        if self.cycle_cls is None:
            self.cycle_cls = self._cls(self.cycle_id)  # type: ignore[arg-type]
        return _slow_rows(data, offs, layout, self.cycle_cls)


def _log_times(u8: np.ndarray, offs: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(_gather(u8, offs, 15, 8)).view("<u8")[:, 0].astype(np.int64)


def iter_parts(lf: LogFile, *, cycles: bool = True, frames: bool = False,
               events: bool = False) -> Iterator[ChunkPart]:
    """One pass over the chunks of an open log, each decompressed once, decoded per channel."""
    dec = _Decoder(lf, cycles, frames, events)
    for data, index in lf.message_offsets():
        yield dec.decode(data, index)


def cycle_layout(lf: LogFile) -> schema.CycleLayout:
    layout = _Decoder(lf, True, False, False).layout
    assert layout is not None
    return layout


def batches_from_parts(parts: Iterator[ChunkPart], layout: schema.CycleLayout,
                       batch: int) -> Iterator[dict[str, np.ndarray]]:
    rows: list[np.ndarray] = []
    times: list[np.ndarray] = []
    have = 0
    for part in parts:
        if part.cycles is None:
            continue
        rows.append(part.cycles)
        times.append(part.cycle_log_time_ns)  # type: ignore[arg-type]
        have += len(part.cycles)
        if have >= batch:
            yield _finish_batch(rows, times, layout.n_f, layout.n_g)
            rows, times, have = [], [], 0
    if rows:
        yield _finish_batch(rows, times, layout.n_f, layout.n_g)


def iter_cycle_batches(path: str | Path | LogFile, *, batch: int = DEFAULT_BATCH,
                       recover: bool = False) -> Iterator[dict[str, np.ndarray]]:
    """The cycles of a log as dicts of columns, about ``batch`` cycles at a time (bounded memory)."""
    with _opened(path, recover) as lf:
        layout = cycle_layout(lf)
        yield from batches_from_parts(iter_parts(lf), layout, batch)


def _finish_batch(rows: list[np.ndarray], times: list[np.ndarray], n_f: int, n_g: int) -> dict[str, np.ndarray]:
    arr = np.concatenate(rows) if len(rows) > 1 else rows[0]
    out = _columns(arr, n_f, n_g)
    out["log_time_ns"] = np.concatenate(times) if len(times) > 1 else times[0]
    return out


def concat_batches(batches: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    keys = batches[0].keys()
    return {k: np.concatenate([b[k] for b in batches]) for k in keys}


def read_cycles(path: str | Path, *, recover: bool = False) -> dict[str, np.ndarray]:
    """Every cycle of a log, in cycle order: a dict of numpy arrays (see logs/SCHEMA.md for keys).

    Keys: cycle, t_s, scheduled_ns, woke_ns, sensor_rx_ns, command_tx_ns, compute_ns, overrun,
    y_rad, yd_rad, yd_dot, yd_ddot, x_hat1_rad, x_hat2_rad_s, x1_rad, x2_rad_s (NaN when the true
    state is unknown), f_hat, g_hat, u_c_n, u_a, u_n, s, status, obs_err_rad, theta_f (N, n_f),
    theta_g (N, n_g), log_time_ns.
    """
    with open_log(path, recover=recover) as lf:
        batches = list(iter_cycle_batches(lf, batch=1 << 62))
        if not batches:
            meta = lf.hil_metadata()
            return _empty_cycles(int(meta.get("n_theta_f", 0)), int(meta.get("n_theta_g", 0)))
    out = batches[0]
    c = out["cycle"]
    if len(c) > 1 and np.any(np.diff(c) < 0):
        order = np.argsort(c, kind="stable")
        out = {k: v[order] for k, v in out.items()}
    return out


# --------------------------------------------------------------------------------------------
# frames and events


_NO_FRAMES = {"timestamp_ns": np.int64, "log_time_ns": np.int64, "arbitration_id": np.int64,
              "direction": np.uint8, "is_extended_id": bool, "dlc": np.int64}


def concat_frames(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    if not parts:
        out = {k: np.zeros(0, t) for k, t in _NO_FRAMES.items()}
        out["data"] = np.zeros((0, 8), np.uint8)
        return out
    width = max(p["data"].shape[1] for p in parts)
    for p in parts:
        if p["data"].shape[1] < width:
            p["data"] = np.pad(p["data"], ((0, 0), (0, width - p["data"].shape[1])))
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def read_frames(path: str | Path | LogFile, *, recover: bool = False) -> dict[str, np.ndarray]:
    """Every raw CAN frame, in log order: timestamp_ns (bench monotonic clock), log_time_ns,
    arbitration_id, direction (1 rx, 2 tx), is_extended_id, dlc, data (N, max dlc) uint8."""
    with _opened(path, recover) as lf:
        parts = [p.frames for p in iter_parts(lf, cycles=False, frames=True) if p.frames is not None]
        return concat_frames(parts)


def _frames_block(u8: np.ndarray, offs: np.ndarray, plen: np.ndarray) -> dict[str, np.ndarray] | None:
    n = len(offs)
    dlcs = plen - schema.FRAME_HEAD_SIZE
    if np.any(dlcs < 0) or np.any(dlcs > 127):
        return None
    width = int(dlcs.max()) if n else 0
    out: dict[str, np.ndarray] = {"timestamp_ns": np.empty(n, np.int64), "arbitration_id": np.empty(n, np.int64),
           "direction": np.empty(n, np.uint8), "is_extended_id": np.empty(n, bool),
           "dlc": dlcs.astype(np.int64), "data": np.zeros((n, max(width, 8)), np.uint8)}
    for d in np.unique(dlcs).tolist():
        sel = np.flatnonzero(dlcs == d)
        g = _gather(u8, offs[sel], _MSG_HEAD, schema.FRAME_HEAD_SIZE + d)
        for pos, tag in schema.FRAME_TAGS.items():
            if not np.all(g[:, pos] == tag):
                return None
        if not np.all(g[:, schema.FRAME_HEAD_SIZE - 1] == d):
            return None
        v = g.view(schema.frame_dtype(d))[:, 0]
        out["timestamp_ns"][sel] = v["timestamp_ns"]
        out["arbitration_id"][sel] = v["arbitration_id"]
        out["direction"][sel] = v["direction"]
        out["is_extended_id"][sel] = v["is_extended_id"].astype(bool)
        if d:
            out["data"][sel, :d] = g[:, schema.FRAME_HEAD_SIZE:]
    return out


def _frames_slow(data: bytes, offs: np.ndarray, cls: Any) -> dict[str, np.ndarray]:
    mv = memoryview(data)
    msgs = []
    for o in offs.tolist():
        ln = _U64.unpack_from(mv, o + 1)[0]
        msgs.append(cls.FromString(bytes(mv[o + _MSG_HEAD:o + 9 + ln])))
    width = max([len(m.data) for m in msgs] + [8])
    d = np.zeros((len(msgs), width), np.uint8)
    for i, m in enumerate(msgs):
        d[i, :len(m.data)] = np.frombuffer(m.data, np.uint8)
    return {"timestamp_ns": np.array([m.timestamp_ns for m in msgs], np.int64),
            "arbitration_id": np.array([m.arbitration_id for m in msgs], np.int64),
            "direction": np.array([m.direction for m in msgs], np.uint8),
            "is_extended_id": np.array([m.is_extended_id for m in msgs], bool),
            "dlc": np.array([len(m.data) for m in msgs], np.int64), "data": d}


@dataclass(frozen=True, slots=True)
class Event:
    log_time_ns: int
    timestamp_ns: int
    cycle: int
    source: str
    kind: str
    code: int
    message: str


def read_events(path: str | Path | LogFile, *, recover: bool = False) -> list[Event]:
    """The fault / operator events of a log, in log order."""
    with _opened(path, recover) as lf:
        return [e for p in iter_parts(lf, cycles=False, events=True) for e in p.events]
