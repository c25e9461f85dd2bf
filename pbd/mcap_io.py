"""The MCAP layer of a run: writing every stream to ``run.mcap`` and reading it back.

Pure file code: no Zenoh, no wall clock (the caller supplies every time stamp).

Layout of a file written by :class:`McapRunWriter`:

* one channel per key expression (topic = the key, e.g. ``pbd/cell/sim_robot/joint_states``),
  message encoding ``msgpack``, channel metadata ``{"pbd_type": "pbd.JointState/1"}``;
* the schema of each message type embedded once per file: name ``pbd.JointState/1``, encoding
  ``jsonschema``, data ``json.dumps(schemas.json_schema(cls))``. A payload whose type this build
  does not know (or that has no type) gets no schema (schema id 0);
* per message: ``log_time`` = receive wall time (ns since the Unix epoch), ``publish_time`` = the
  header stamp (sim time, ns), ``sequence`` = the stream's sequence number (mod 2**32, MCAP's field
  is 32 bits; gap accounting uses the full number);
* a metadata record ``pbd`` (pipeline YAML, parameters, git revision ... as given by the caller),
  ``pbd.part`` (index of this file in a split run), and at close ``pbd.stats`` (per-stream counts,
  bytes and gaps as JSON).

Crash safety: :meth:`McapRunWriter.flush` closes the open chunk and hands the bytes to the OS, so
after a ``kill -9`` the file holds every flushed chunk. Such a file has no summary or footer;
:func:`read_messages`, :func:`read_metadata` and :func:`info` then read it as a stream and stop
cleanly at the truncated tail (mcap's own ``NonSeekingReader`` reads it too, up to the tail, where it
raises).
"""

from __future__ import annotations

import heapq
import io
import json
import os
import struct
from functools import lru_cache
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple, Sequence

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer
from mcap.writer import __version__ as _mcap_version

import schemas

from . import __version__

__all__ = [
    "McapRunWriter", "McapMessage", "key_matches", "read_messages", "read_metadata", "info", "format_info",
    "run_files", "part_path", "COMPRESSIONS", "MESSAGE_ENCODING", "SCHEMA_ENCODING",
]

MiB = 1 << 20
MAGIC = b"\x89MCAP0\r\n"
MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
LIBRARY = f"pbd/{__version__} mcap-python/{_mcap_version}"


# ---------------------------------------------------------------- key expressions

@lru_cache(maxsize=4096)
def _split(s: str) -> tuple[str, ...]:
    return tuple(s.split("/"))


def key_matches(pattern: str, key: str) -> bool:
    """Zenoh-style glob match of a key expression: ``*`` matches exactly one chunk, ``**`` any
    number of chunks (including none); other chunks match literally. ``pbd/**`` matches ``pbd``."""
    p, k = _split(pattern), _split(key)
    # dp over (pattern index, key index); patterns are a few chunks, so this is tiny
    memo: dict[tuple[int, int], bool] = {}

    def m(i: int, j: int) -> bool:
        r = memo.get((i, j))
        if r is not None:
            return r
        if i == len(p):
            r = j == len(k)
        elif p[i] == "**":
            r = m(i + 1, j) or (j < len(k) and m(i, j + 1))
        elif j == len(k):
            r = False
        else:
            r = (p[i] == "*" or p[i] == k[j]) and m(i + 1, j + 1)
        memo[(i, j)] = r
        return r

    return m(0, 0)


# ---------------------------------------------------------------- file names of a split run

def part_path(first: str | os.PathLike, index: int) -> Path:
    """Path of part ``index`` of a run whose first file is ``first``: run.mcap, run_001.mcap, ..."""
    first = Path(first)
    return first if index == 0 else first.with_name(f"{first.stem}_{index:03d}{first.suffix}")


def run_files(first: str | os.PathLike) -> list[Path]:
    """The existing files of a (possibly split) run, in order, given its first file."""
    out, i = [], 0
    while part_path(first, i).exists():
        out.append(part_path(first, i))
        i += 1
    return out


# ---------------------------------------------------------------- writer

class _Stream:
    __slots__ = ("type", "count", "bytes", "gaps", "resets", "last_seq", "first_log_ns", "last_log_ns",
                 "first_stamp_ns", "last_stamp_ns")

    def __init__(self, type_name: str | None, log_ns: int, stamp_ns: int):
        self.type = type_name
        self.count = self.bytes = self.gaps = self.resets = 0
        self.last_seq: int | None = None
        self.first_log_ns = self.last_log_ns = log_ns
        self.first_stamp_ns = self.last_stamp_ns = stamp_ns

    def as_dict(self) -> dict:
        return {"type": self.type, "count": self.count, "bytes": self.bytes, "gaps": self.gaps,
                "resets": self.resets, "first_log_ns": self.first_log_ns, "last_log_ns": self.last_log_ns,
                "first_stamp_ns": self.first_stamp_ns, "last_stamp_ns": self.last_stamp_ns}


def _schema_class(type_name: str | None):
    """The registered class whose exact ``name/version`` is ``type_name``, else None."""
    if not type_name:
        return None
    try:
        cls = schemas.by_name(type_name)
    except KeyError:
        return None
    return cls if schemas.type_name(cls) == type_name else None


class McapRunWriter:
    """Writes the streams of a run to ``path`` (normally ``<run_dir>/run.mcap``).

    ``metadata``: the ``pbd`` metadata record (str -> str; other values are stored as JSON).
    ``compression``: "zstd" | "lz4" | "none", per chunk. ``chunk_size``: uncompressed bytes per chunk.
    ``split_bytes`` (B) / ``split_s`` (s of log time): when > 0, roll over to ``run_001.mcap``,
    ``run_002.mcap``, ... in the same folder once the current file holds that many bytes (counting
    the open chunk uncompressed, so a file stays under about ``split_bytes`` plus one message and
    the summary) or spans that long; every file is complete on its own (schemas, channels,
    metadata). ``include`` / ``exclude``: key-expression globs (:func:`key_matches`); a key is
    recorded if it matches some include pattern and no exclude pattern.

    Gap accounting: per key, a sequence number more than one above the previous one counts the
    missing numbers as gaps (see :meth:`gaps`); a number at or below the previous one counts as a
    reset (the publisher restarted). Both are kept in :meth:`stats` and in the ``pbd.stats`` record.
    """

    def __init__(self, path: str | os.PathLike, metadata: dict[str, str], compression: str = "zstd",
                 chunk_size: int = 4 * MiB, split_bytes: int = 0, split_s: float = 0.0,
                 include: Sequence[str] = ("**",), exclude: Sequence[str] = ()):
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {sorted(COMPRESSIONS)}, got {compression!r}")
        if chunk_size <= 0 or split_bytes < 0 or split_s < 0:
            raise ValueError("chunk_size must be > 0, split_bytes and split_s >= 0")
        self.first_path = Path(path)
        self.first_path.parent.mkdir(parents=True, exist_ok=True)
        self.metadata = {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in metadata.items()}
        self.compression = compression
        self.chunk_size = int(chunk_size)
        self.split_bytes = int(split_bytes)
        self.split_ns = int(round(split_s * 1e9))
        self.include = tuple(include)
        self.exclude = tuple(exclude)
        self.files: list[Path] = []
        self.skipped = 0  # messages excluded by the filters
        self._keep: dict[str, bool] = {}
        self._streams: dict[str, _Stream] = {}
        self._total_gaps = 0
        self._f = None
        self._w: Writer | None = None
        self._closed = False
        self._open(0)

    # -- files
    def _open(self, index: int):
        p = part_path(self.first_path, index)
        self._f = open(p, "wb")
        self._w = Writer(self._f, chunk_size=self.chunk_size, compression=COMPRESSIONS[self.compression])
        self._w.start(profile="", library=LIBRARY)
        self._w.add_metadata("pbd", self.metadata)
        self._w.add_metadata("pbd.part", {"index": str(index), "first_file": self.first_path.name,
                                          "previous_file": part_path(self.first_path, index - 1).name if index else ""})
        self._f.flush()  # header and metadata on disk at once: a file killed early is still an MCAP
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[tuple[str, str | None], int] = {}
        self._file_first_log: int | None = None
        self._disk = self._f.tell()  # bytes handed to the file so far
        self._pending = 0  # bytes added since the file last grew (the open chunk, uncompressed)
        self._part = index
        self.files.append(p)

    def _finish_file(self):
        w, f = self._w, self._f
        self._w = self._f = None
        w.add_metadata("pbd.stats", {"streams": json.dumps(self.stats()), "skipped": str(self.skipped),
                                     "files": json.dumps([p.name for p in self.files])})
        w.finish()
        f.close()

    @property
    def path(self) -> Path:
        """The file being written (the last one after :meth:`close`)."""
        return self.files[-1]

    # -- writing
    def wants(self, key: str) -> bool:
        """Whether ``key`` passes the include/exclude filters (cached per key)."""
        keep = self._keep.get(key)
        if keep is None:
            keep = any(key_matches(p, key) for p in self.include) and not any(key_matches(p, key) for p in self.exclude)
            self._keep[key] = keep
        return keep

    def write(self, key: str, type_name: str | None, payload: bytes, seq: int | None, stamp_ns: int | None,
              log_time_ns: int) -> bool:
        """Record one sample; returns False if the filters exclude ``key``.

        ``type_name`` (``pbd.Name/1``) or None for an untyped payload; ``seq`` the stream's
        sequence number or None; ``stamp_ns`` the header stamp (sim time) or None; ``log_time_ns``
        the receive wall time (ns since the epoch).
        """
        if self._closed:
            raise ValueError("write to a closed McapRunWriter")
        if not self.wants(key):
            self.skipped += 1
            return False
        stamp = stamp_ns or 0
        st = self._streams.get(key)
        if st is None:
            st = self._streams[key] = _Stream(type_name, log_time_ns, stamp)
        if seq is not None:
            last = st.last_seq
            if last is not None:
                if seq > last + 1:
                    st.gaps += seq - last - 1
                    self._total_gaps += seq - last - 1
                elif seq <= last:
                    st.resets += 1
            st.last_seq = seq
        if self._w is None:
            self._open(self._part + 1)
        elif self.split_ns and self._file_first_log is not None and log_time_ns - self._file_first_log >= self.split_ns:
            self._finish_file()
            self._open(self._part + 1)
        if self._file_first_log is None:
            self._file_first_log = log_time_ns
        cid = self._channel_ids.get((key, type_name))
        if cid is None:
            cid = self._register(key, type_name)
        self._w.add_message(cid, log_time_ns, payload, stamp, (seq or 0) & 0xFFFFFFFF)
        n = len(payload)
        st.count += 1
        st.bytes += n
        st.type = type_name
        st.last_log_ns = log_time_ns
        st.last_stamp_ns = stamp
        if self.split_bytes:
            disk = self._f.tell()
            if disk != self._disk:  # a chunk was written, including this message
                self._disk, self._pending = disk, 0
            else:
                self._pending += n + 31  # record header + message fields
            if disk + self._pending >= self.split_bytes:
                self._finish_file()  # the next write opens the next part
        return True

    def _register(self, key: str, type_name: str | None) -> int:
        sid = 0
        cls = _schema_class(type_name)
        if cls is not None:
            sid = self._schema_ids.get(type_name)
            if sid is None:
                data = json.dumps(schemas.json_schema(cls)).encode()
                sid = self._schema_ids[type_name] = self._w.register_schema(type_name, SCHEMA_ENCODING, data)
        cid = self._w.register_channel(key, MESSAGE_ENCODING, sid, {"pbd_type": type_name or ""})
        self._channel_ids[(key, type_name)] = cid
        return cid

    def flush(self):
        """Close the open chunk and hand everything to the OS (survives a kill of the process)."""
        if self._w is not None:
            self._w.flush()
            self._disk, self._pending = self._f.tell(), 0

    def close(self):
        """Write the summary and footer of the current file and close it. Idempotent."""
        if self._closed:
            return
        if self._w is not None:
            self._finish_file()
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- accounting
    def gaps(self) -> dict[str, int]:
        """Missing sequence numbers per recorded key (every recorded key, 0 if none)."""
        return {k: s.gaps for k, s in self._streams.items()}

    @property
    def total_gaps(self) -> int:
        return self._total_gaps

    def stats(self) -> dict[str, dict]:
        """Per recorded key: type, count, bytes (payload), gaps, resets, first/last log and stamp times (ns)."""
        return {k: s.as_dict() for k, s in self._streams.items()}

    @property
    def message_count(self) -> int:
        return sum(s.count for s in self._streams.values())

    @property
    def payload_bytes(self) -> int:
        return sum(s.bytes for s in self._streams.values())


# ---------------------------------------------------------------- reading

class McapMessage(NamedTuple):
    key: str
    schema_name: str  # "pbd.JointState/1", or the channel's pbd_type, or ""
    payload: bytes
    log_time_ns: int
    publish_time_ns: int
    seq: int


def _complete_reader(f) -> SeekingReader | None:
    """A seeking reader if ``f`` is a complete MCAP with chunk indexes, else None."""
    try:
        f.seek(0, io.SEEK_END)
        size = f.tell()
        if size < 2 * len(MAGIC) + 29:
            return None
        f.seek(size - len(MAGIC))
        if f.read(len(MAGIC)) != MAGIC:
            return None
        f.seek(0)
        r = SeekingReader(f)
        s = r.get_summary()
        if s is None or not s.chunk_indexes:
            return None
        return r
    except Exception:  # a truncated or damaged tail: read it as a stream instead
        return None
    finally:
        f.seek(0)


def _record_heads(f) -> Iterator[tuple[int, int, int]]:
    """(opcode, body offset, body length) of every complete record from the start of ``f``; stops
    at the footer, at EOF, or at a record cut short by a truncation. Leaves ``f`` at the body."""
    f.seek(0, io.SEEK_END)
    size = f.tell()
    f.seek(0)
    head = f.read(len(MAGIC))
    if head != MAGIC:
        if MAGIC.startswith(head):
            return  # killed before the header was out: an empty recording
        raise ValueError(f"{getattr(f, 'name', 'stream')}: not an MCAP file (bad magic)")
    pos = len(MAGIC)
    while pos + 9 <= size:
        f.seek(pos)
        op, length = struct.unpack("<BQ", f.read(9))
        pos += 9
        if length > size - pos:
            return  # truncated mid-record
        yield op, pos, length
        pos += length
        if op == Opcode.FOOTER:
            return


def _records(f) -> Iterator[tuple[int, bytes]]:
    """(opcode, body) of every complete record (see :func:`_record_heads`)."""
    for op, off, length in _record_heads(f):
        f.seek(off)
        yield op, f.read(length)


def _chunks_in_order(f) -> bool:
    """Whether the chunks of ``f`` follow each other in log time without overlap (then a
    streaming read chunk by chunk is in log-time order)."""
    last_end = None
    for op, off, length in _record_heads(f):
        if op == Opcode.CHUNK and length >= 16:
            f.seek(off)
            start, end = struct.unpack("<QQ", f.read(16))
            if last_end is not None and start < last_end:
                return False
            last_end = end
        elif op == Opcode.MESSAGE:
            return False  # unchunked messages: no time ranges to check
    return True


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def _scan(f, topics=None, start_ns=None, end_ns=None, metadata_only=False):
    """Stream through a (possibly truncated) file. Yields ('meta', Metadata) and
    ('msg', McapMessage); each chunk's messages in log-time order."""
    schemas_: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    want = set(topics) if topics is not None else None

    def msg_of(m: Message):
        ch = channels.get(m.channel_id)
        if ch is None:
            return None
        if want is not None and ch.topic not in want:
            return None
        if (start_ns is not None and m.log_time < start_ns) or (end_ns is not None and m.log_time >= end_ns):
            return None
        sc = schemas_.get(ch.schema_id)
        return McapMessage(ch.topic, sc.name if sc is not None else ch.metadata.get("pbd_type", ""), m.data,
                           m.log_time, m.publish_time, m.sequence)

    for op, body in _records(f):
        if op == Opcode.METADATA:
            yield "meta", Metadata.read(_stream(body))
        elif metadata_only:
            continue
        elif op == Opcode.SCHEMA:
            s = Schema.read(_stream(body))
            schemas_[s.id] = s
        elif op == Opcode.CHANNEL:
            c = Channel.read(_stream(body))
            channels[c.id] = c
        elif op == Opcode.MESSAGE:
            out = msg_of(Message.read(_stream(body), len(body)))
            if out is not None:
                yield "msg", out
        elif op == Opcode.CHUNK:
            chunk = Chunk.read(_stream(body))
            try:
                recs = breakup_chunk(chunk, validate_crc=True)
            except Exception:
                return  # a damaged chunk: everything before it has been yielded
            batch = []
            for r in recs:
                if isinstance(r, Schema):
                    schemas_[r.id] = r
                elif isinstance(r, Channel):
                    channels[r.id] = r
                elif isinstance(r, Message):
                    out = msg_of(r)
                    if out is not None:
                        batch.append(out)
            batch.sort(key=lambda m: m.log_time_ns)
            for out in batch:
                yield "msg", out


def _iter_file(path, topics, start_ns, end_ns) -> Iterator[McapMessage]:
    with open(path, "rb") as f:
        r = _complete_reader(f)
        if r is not None:
            for sc, ch, m in r.iter_messages(topics=list(topics) if topics is not None else None,
                                             starting_at=start_ns, ending_before=end_ns, log_time_order=True):
                yield McapMessage(ch.topic, sc.name if sc is not None else ch.metadata.get("pbd_type", ""), m.data,
                                  m.log_time, m.publish_time, m.sequence)
            return
        # truncated (kill -9) or unindexed: stream it. The recorder writes chunks in arrival
        # order, so chunk by chunk is log-time order; if chunks overlap in time (the wall clock
        # stepped back), sort everything instead.
        msgs = (m for kind, m in _scan(f, topics, start_ns, end_ns) if kind == "msg")
        if _chunks_in_order(f):
            yield from msgs
        else:
            yield from sorted(msgs, key=lambda m: m.log_time_ns)


def read_messages(path: str | os.PathLike | Sequence[str | os.PathLike], topics: Iterable[str] | None = None,
                  start_ns: int | None = None, end_ns: int | None = None) -> Iterator[McapMessage]:
    """Messages (key, schema_name, payload, log_time_ns, publish_time_ns, seq) in log-time order.

    ``path``: one file, or a list of files (the parts of a split run, see :func:`run_files`),
    merged by log time. ``topics``: keys to keep (None = all). ``[start_ns, end_ns)``: log-time
    window. Complete files are read through their index; a file without summary/footer (the
    recorder was killed) is read as a stream up to its last complete chunk.
    """
    if isinstance(topics, str):
        topics = [topics]
    if isinstance(path, (str, os.PathLike)):
        yield from _iter_file(path, topics, start_ns, end_ns)
        return
    its = [_iter_file(p, topics, start_ns, end_ns) for p in path]
    yield from heapq.merge(*its, key=lambda m: m.log_time_ns)


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """All metadata records of a file: name -> {key: value} (e.g. ``["pbd"]["git_rev"]``)."""
    out: dict[str, dict[str, str]] = {}
    with open(path, "rb") as f:
        r = _complete_reader(f)
        if r is not None:
            try:
                for m in r.iter_metadata():
                    out[m.name] = dict(m.metadata)
                return out
            except Exception:
                out = {}
        for kind, m in _scan(f, metadata_only=True):
            out[m.name] = dict(m.metadata)
    return out


# ---------------------------------------------------------------- info

def _message_index_times(f, offset: int) -> tuple[int, np.ndarray]:
    """(channel id, log times) of the MessageIndex record at ``offset``."""
    f.seek(offset)
    op, length = struct.unpack("<BQ", f.read(9))
    if op != Opcode.MESSAGE_INDEX:
        raise ValueError(f"expected a message index at {offset}")
    body = f.read(length)
    cid, n = struct.unpack_from("<HI", body)
    recs = np.frombuffer(body, dtype="<u8", count=n // 8, offset=6).reshape(-1, 2)
    return cid, recs[:, 0]


def _info_indexed(f, r: SeekingReader) -> dict | None:
    s = r.get_summary()
    per: dict[int, list] = {}
    for ci in s.chunk_indexes:
        if not ci.message_index_offsets:
            return None  # no message indexes: scan instead
        for _, off in ci.message_index_offsets.items():
            cid, t = _message_index_times(f, off)
            if len(t):
                e = per.setdefault(cid, [0, int(t.min()), int(t.max())])
                e[0] += len(t)
                e[1] = min(e[1], int(t.min()))
                e[2] = max(e[2], int(t.max()))
    streams = {}
    for cid, (n, t0, t1) in per.items():
        ch = s.channels[cid]
        sc = s.schemas.get(ch.schema_id)
        _add_stream(streams, ch.topic, sc.name if sc else ch.metadata.get("pbd_type", ""), n, t0, t1)
    return streams


def _add_stream(streams, topic, schema, n, t0, t1):
    e = streams.get(topic)
    if e is None:
        streams[topic] = {"topic": topic, "schema": schema, "count": n, "first_ns": t0, "last_ns": t1}
    else:  # the same key with another type: one line per key
        e["count"] += n
        e["first_ns"], e["last_ns"] = min(e["first_ns"], t0), max(e["last_ns"], t1)
        if schema not in e["schema"].split(", "):
            e["schema"] += ", " + schema


def info(path: str | os.PathLike) -> dict:
    """Figures of one MCAP file: ``streams`` (topic -> topic, schema, count, rate_hz, first_ns,
    last_ns, log time), ``message_count``, ``start_ns``/``end_ns``/``duration_s`` (log time),
    ``metadata`` (record name -> keys), ``complete`` (False: no summary, e.g. after kill -9),
    ``size_bytes``, ``parts`` (all files of the run when ``path`` is the first of a split run)."""
    path = Path(path)
    streams = None
    with open(path, "rb") as f:
        r = _complete_reader(f)
        if r is not None:
            streams = _info_indexed(f, r)
        complete = r is not None
        if streams is None:
            acc: dict[tuple[str, str], list] = {}
            for kind, m in _scan(f):
                if kind != "msg":
                    continue
                e = acc.get((m.key, m.schema_name))
                if e is None:
                    acc[(m.key, m.schema_name)] = [1, m.log_time_ns, m.log_time_ns]
                else:
                    e[0] += 1
                    e[1] = min(e[1], m.log_time_ns)
                    e[2] = max(e[2], m.log_time_ns)
            streams = {}
            for (topic, schema), (n, t0, t1) in acc.items():
                _add_stream(streams, topic, schema, n, t0, t1)
    for e in streams.values():
        span = (e["last_ns"] - e["first_ns"]) * 1e-9
        e["rate_hz"] = (e["count"] - 1) / span if e["count"] > 1 and span > 0 else 0.0
    meta = read_metadata(path)
    start = min((e["first_ns"] for e in streams.values()), default=0)
    end = max((e["last_ns"] for e in streams.values()), default=0)
    parts = run_files(path) if path.name == part_path(path, 0).name and part_path(path, 1).exists() else [path]
    return {
        "path": str(path), "size_bytes": path.stat().st_size, "complete": complete,
        "parts": [p.name for p in parts],  # the files of a split run, when given its first file
        "message_count": sum(e["count"] for e in streams.values()),
        "start_ns": start, "end_ns": end, "duration_s": (end - start) * 1e-9,
        "streams": dict(sorted(streams.items())),
        "metadata": {name: sorted(d) for name, d in meta.items()},
    }


def _fmt_time(ns: int) -> str:
    import datetime

    return datetime.datetime.fromtimestamp(ns * 1e-9, datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + "Z"


def format_info(d: dict) -> str:
    """Human-readable text of :func:`info`'s dict."""
    lines = [
        f"file:     {d['path']} ({d['size_bytes'] / MiB:.1f} MiB{'' if d['complete'] else ', INCOMPLETE: no summary, read up to the last complete chunk'})",
        *([f"parts:    {len(d['parts'])} files ({d['parts'][0]} .. {d['parts'][-1]}); figures below are for this file"]
          if len(d.get("parts", ())) > 1 else []),
        f"messages: {d['message_count']}",
        f"duration: {d['duration_s']:.3f} s" + (f" ({_fmt_time(d['start_ns'])} .. {_fmt_time(d['end_ns'])})" if d["message_count"] else ""),
        "metadata: " + ("; ".join(f"{n}: {', '.join(keys)}" for n, keys in d["metadata"].items()) or "none"),
        "streams:",
    ]
    rows = [(e["topic"], e["schema"] or "(no schema)", str(e["count"]), f"{e['rate_hz']:.1f}",
             f"{(e['first_ns'] - d['start_ns']) * 1e-9:.3f}", f"{(e['last_ns'] - d['start_ns']) * 1e-9:.3f}")
            for e in d["streams"].values()]
    head = ("topic", "schema", "count", "Hz", "first s", "last s")
    widths = [max(len(r[i]) for r in rows + [head]) for i in range(len(head))]
    for r in [head] + rows:
        lines.append("  " + "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))))
    return "\n".join(lines)
