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
  ``pbd.part`` (index of this file in a split run, the run's first file, the previous file), at
  every flush ``pbd.seq`` (key -> last sequence number written so far, cumulative over the run), and
  at close ``pbd.stats`` (per-stream counts, bytes and gaps as JSON).

A run is one or more files in one folder: ``run.mcap``, ``run_001.mcap``, ``run_002.mcap`` ...
(:func:`part_path`). A writer rolls over to the next part when a file is full (``split_bytes`` /
``split_s``), and a writer opened on a run that already has files (a restarted recorder) never
truncates one: it continues as the next free part, with the sequence numbers of the last ``pbd.seq``
record as its baseline for gap accounting. :func:`run_files` lists the parts of a run;
:func:`read_messages`, :func:`info` and :func:`read_metadata` given a run's first file (or its folder)
read the whole run.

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
import re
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
    "McapRunWriter", "McapMessage", "KeyFilter", "key_matches", "cell_pattern", "read_messages", "read_metadata",
    "last_sequences", "info", "format_info", "run_files", "resolve_files", "part_path", "part_index", "RUN_FILE",
    "COMPRESSIONS", "MESSAGE_ENCODING", "SCHEMA_ENCODING",
]

MiB = 1 << 20
MAGIC = b"\x89MCAP0\r\n"
MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
LIBRARY = f"pbd/{__version__} mcap-python/{_mcap_version}"
RUN_FILE = "run.mcap"  # the first file of a run in its folder
SEQ_RECORD = "pbd.seq"  # metadata record: key -> last sequence number written (cumulative)


# ---------------------------------------------------------------- key expressions

@lru_cache(maxsize=4096)
def _key_expr(s: str):
    import zenoh  # here, not at import: the recorder (a node module) imports this module

    return zenoh.KeyExpr(s)


def key_matches(pattern: str, key: str) -> bool:
    """Whether key expression ``pattern`` matches ``key``, by zenoh's own rules (``KeyExpr.intersects``):
    ``*`` one chunk, ``**`` any number of chunks (none included), ``$*`` part of a chunk."""
    return _key_expr(pattern).intersects(_key_expr(key))


def cell_pattern(pattern: str) -> str:
    """A pattern not starting with ``pbd/`` is relative to the cell:
    ``sim_robot/truth/**`` -> ``pbd/*/sim_robot/truth/**``; ``**`` stays ``**``."""
    return pattern if pattern.startswith("pbd/") or pattern == "**" else "pbd/*/" + pattern


class KeyFilter:
    """Which keys a sink takes: those matching some ``include`` glob and no ``exclude`` glob
    (:func:`key_matches`; the answer is cached per key). Shared by the recorder and the rerun
    mirror, so one pattern means the same in both."""

    def __init__(self, include: Sequence[str] = ("**",), exclude: Sequence[str] = ()):
        if isinstance(include, str) or isinstance(exclude, str):
            raise TypeError("include and exclude are lists of patterns, not strings")
        self.include = tuple(include)
        self.exclude = tuple(exclude)
        self._cache: dict[str, bool] = {}

    @classmethod
    def for_cell(cls, include: Sequence[str] = ("**",), exclude: Sequence[str] = ()) -> "KeyFilter":
        """A filter from node parameters, where relative patterns are under ``pbd/<cell>/`` (:func:`cell_pattern`)."""
        return cls([cell_pattern(x) for x in include], [cell_pattern(x) for x in exclude])

    def __call__(self, key: str) -> bool:
        keep = self._cache.get(key)
        if keep is None:
            keep = self._cache[key] = (any(key_matches(p, key) for p in self.include)
                                       and not any(key_matches(p, key) for p in self.exclude))
        return keep

    def __repr__(self):
        return f"KeyFilter(include={list(self.include)}, exclude={list(self.exclude)})"


# ---------------------------------------------------------------- file names of a split run

def part_path(first: str | os.PathLike, index: int) -> Path:
    """Path of part ``index`` of a run whose first file is ``first``: run.mcap, run_001.mcap, ...
    (also used for run.rrd, run_001.rrd, ...)."""
    first = Path(first)
    return first if index == 0 else first.with_name(f"{first.stem}_{index:03d}{first.suffix}")


_PART = re.compile(r"^(?P<stem>.+)_(?P<index>\d{3,})$")


def part_index(first: str | os.PathLike, path: str | os.PathLike) -> int | None:
    """The index of ``path`` in the run whose first file is ``first`` by name (0 for ``first``
    itself), or None if the name is not one of that run's."""
    first, path = Path(first), Path(path)
    if path.name == first.name:
        return 0
    m = _PART.match(path.stem)
    if m and m["stem"] == first.stem and path.suffix == first.suffix and int(m["index"]) > 0:
        return int(m["index"])
    return None


def _leading_metadata(path: Path) -> dict[str, dict[str, str]] | None:
    """The metadata records before the first data record (where the writer puts ``pbd`` and
    ``pbd.part``), read without touching the rest of the file; None if unreadable."""
    out: dict[str, dict[str, str]] = {}
    try:
        with open(path, "rb") as f:
            for op, off, length in _record_heads(f):
                if op == Opcode.HEADER:
                    continue
                if op != Opcode.METADATA:
                    break
                f.seek(off)
                m = Metadata.read(_stream(f.read(length)))
                out[m.name] = dict(m.metadata)
    except (OSError, ValueError, struct.error):
        return None
    return out


def _part_of(path: Path) -> tuple[Path, int]:
    """(first file, index) of the run ``path`` belongs to. The ``pbd.part`` record decides (so a
    file that merely looks like ``name_001.mcap`` is its own run); without one (a file cut
    before its header was out), the name and an existing first file do."""
    m = _PART.match(path.stem)
    if not m:
        return path, 0
    part = (_leading_metadata(path) or {}).get("pbd.part")
    if part is not None:
        try:
            index = int(part.get("index") or 0)
        except ValueError:
            index = 0
        first = part.get("first_file", "")
        if index > 0 and first and part_index(path.with_name(first), path) is not None:
            return path.with_name(first), index
        return path, 0
    base = path.with_name(m["stem"] + path.suffix)
    return (base, int(m["index"])) if base.exists() and int(m["index"]) > 0 else (path, 0)


def _existing_parts(first: Path) -> list[tuple[int, Path]]:
    """(index, path) of every file in ``first``'s folder named as a part of its run, in index order."""
    try:
        names = os.listdir(first.parent)
    except OSError:
        return []
    out = []
    for n in names:
        i = part_index(first, first.with_name(n))
        if i is not None:
            out.append((i, first.with_name(n)))
    return sorted(out)


def run_files(path: str | os.PathLike) -> list[Path]:
    """All existing files of the (possibly split or restarted) run that ``path`` belongs to, in
    order: given the first file (``run.mcap``), any later part (``run_003.mcap``) or the run's
    folder. A file named like a part whose ``pbd.part`` record names another first file (or
    none) is not a part of this run. Empty if nothing exists."""
    path = Path(path)
    if path.is_dir():
        path = path / RUN_FILE
    first, _ = _part_of(path)
    out = []
    for i, p in _existing_parts(first):
        if i > 0:
            part = (_leading_metadata(p) or {}).get("pbd.part")
            if part is not None and (part.get("first_file") != first.name or part.get("index") in ("", "0", None)):
                continue  # named like a part but written as a file of its own
        out.append(p)
    return out


def resolve_files(path: str | os.PathLike | Sequence[str | os.PathLike]) -> list[Path]:
    """The files a reader reads for ``path``: a run's folder or first file -> every part of the
    run (:func:`run_files`); a later part -> that part alone; a list -> exactly those files."""
    if isinstance(path, (str, os.PathLike)):
        p = Path(path)
        if p.is_dir():
            p = p / RUN_FILE
        if _part_of(p)[1] == 0:
            return run_files(p) or [p]  # [p] when missing: opening it gives the error
        return [p]
    out = [Path(x) for x in path]
    if not out:
        raise ValueError("no files given")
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
    metadata). ``include`` / ``exclude``: key-expression globs (:class:`KeyFilter`); a key is
    recorded if it matches some include pattern and no exclude pattern.

    No file is ever truncated: files are created with ``open(..., "xb")``. If the run already has
    files (a recorder restarted on the same run folder), the writer starts at the part after the
    last existing one (:attr:`first_index` > 0) and takes the last ``pbd.seq`` record of the run
    as the previous sequence number of each key.

    Gap accounting (sequence numbers start at 1 per stream): per key, a sequence number more than
    one above the previous one counts the missing numbers as gaps (see :meth:`gaps`); the first
    number of a key counts ``seq - 1`` (a recorder that started late, or restarted, says what it
    missed); a number at or below the previous one counts as a reset (the publisher restarted).
    Both are in :meth:`stats` and in the ``pbd.stats`` record.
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
        existing = run_files(self.first_path)
        # a run that has files already: continue after the last one, from its last sequence numbers
        self.first_index = max((part_index(self.first_path, p) or 0 for p in existing), default=-1) + 1
        self.baseline_seq: dict[str, int] = last_sequences(existing) if existing else {}
        self._previous_name = existing[-1].name if existing else ""
        self.metadata = {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in metadata.items()}
        self.compression = compression
        self.chunk_size = int(chunk_size)
        self.split_bytes = int(split_bytes)
        self.split_ns = int(round(split_s * 1e9))
        self.filter = KeyFilter(include, exclude)
        self.include, self.exclude = self.filter.include, self.filter.exclude
        self.files: list[Path] = []
        self.skipped = 0  # messages excluded by the filters
        self._streams: dict[str, _Stream] = {}
        self._total_gaps = 0
        self._seq_dirty = False  # sequence numbers written since the last pbd.seq record
        self._f = None
        self._w: Writer | None = None
        self._closed = False
        self._open(self.first_index)

    # -- files
    def _open(self, index: int):
        while True:  # never truncate: a part that appeared meanwhile is skipped
            p = part_path(self.first_path, index)
            try:
                self._f = open(p, "xb")
                break
            except FileExistsError:
                index += 1
        previous = self.files[-1].name if self.files else self._previous_name
        self._w = Writer(self._f, chunk_size=self.chunk_size, compression=COMPRESSIONS[self.compression])
        self._w.start(profile="", library=LIBRARY)
        self._w.add_metadata("pbd", self.metadata)
        self._w.add_metadata("pbd.part", {"index": str(index), "first_file": self.first_path.name,
                                          "previous_file": previous,
                                          "writer_first_index": str(self.first_index)})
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
        try:
            self._add_seq_record(w)
            w.add_metadata("pbd.stats", {"streams": json.dumps(self.stats()), "skipped": str(self.skipped),
                                         "files": json.dumps([p.name for p in self.files])})
            w.finish()
        finally:
            f.close()

    def last_seq(self) -> dict[str, int]:
        """Key -> last sequence number of the run so far (the baseline plus what this writer wrote)."""
        out = dict(self.baseline_seq)
        out.update({k: s.last_seq for k, s in self._streams.items() if s.last_seq is not None})
        return out

    def _add_seq_record(self, w: Writer):
        w.add_metadata(SEQ_RECORD, {k: str(v) for k, v in sorted(self.last_seq().items())})
        self._seq_dirty = False

    @property
    def path(self) -> Path:
        """The file being written (the last one after :meth:`close`)."""
        return self.files[-1]

    # -- writing
    def wants(self, key: str) -> bool:
        """Whether ``key`` passes the include/exclude filters (cached per key)."""
        return self.filter(key)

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
            if last is None:
                last = self.baseline_seq.get(key, 0)  # streams start at 1: a late start misses seq - 1
            if seq > last + 1:
                st.gaps += seq - last - 1
                self._total_gaps += seq - last - 1
            elif seq <= last:  # the publisher restarted
                st.resets += 1
            st.last_seq = seq
            self._seq_dirty = True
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
        """Close the open chunk, then write a ``pbd.seq`` record (the last sequence numbers now on
        disk) if any were written, and hand everything to the OS (survives a kill of the process)."""
        if self._w is not None:
            self._w.flush()
            if self._seq_dirty:
                self._add_seq_record(self._w)
                self._f.flush()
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

    ``path``: a run's first file or folder (every part of the run is read, :func:`run_files`),
    one later part (that file alone), or a list of files (exactly those), merged by log time.
    ``topics``: keys to keep (None = all). ``[start_ns, end_ns)``: log-time window. Complete files
    are read through their index; a file without summary/footer (the recorder was killed) is read
    as a stream up to its last complete chunk.
    """
    if isinstance(topics, str):
        topics = [topics]
    files = resolve_files(path)
    if len(files) == 1:
        yield from _iter_file(files[0], topics, start_ns, end_ns)
        return
    its = [_iter_file(p, topics, start_ns, end_ns) for p in files]
    yield from heapq.merge(*its, key=lambda m: m.log_time_ns)


def read_metadata(path: str | os.PathLike | Sequence[str | os.PathLike]) -> dict[str, dict[str, str]]:
    """All metadata records of one file: name -> {key: value} (e.g. ``["pbd"]["git_rev"]``); of a
    record written more than once (``pbd.seq``), the last. ``path``: a file, a run's folder (its
    first file), or a list of files (the first)."""
    if not isinstance(path, (str, os.PathLike)):
        path = resolve_files(path)[0]
    elif Path(path).is_dir():
        path = Path(path) / RUN_FILE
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


def _last_seq_record(path: Path) -> dict[str, str] | None:
    """The last ``pbd.seq`` record of one file, None if it has none. A complete file is read
    through its metadata index; a truncated one by walking its record headers (no chunk is read)."""
    with open(path, "rb") as f:
        r = _complete_reader(f)
        if r is not None:
            summary = r.get_summary()
            idx = [m for m in summary.metadata_indexes if m.name == SEQ_RECORD] if summary is not None else []
            if idx:
                f.seek(idx[-1].offset + 9)
                return dict(Metadata.read(_stream(f.read(idx[-1].length - 9))).metadata)
            return None
        last = None
        name = SEQ_RECORD.encode()
        try:
            for op, off, length in _record_heads(f):
                if op == Opcode.METADATA and length >= 4 + len(name):
                    f.seek(off)
                    n = struct.unpack("<I", f.read(4))[0]
                    if n == len(name) and f.read(n) == name:
                        last = (off, length)
        except ValueError:
            return None
        if last is None:
            return None
        f.seek(last[0])
        return dict(Metadata.read(_stream(f.read(last[1]))).metadata)


def last_sequences(path: str | os.PathLike | Sequence[str | os.PathLike]) -> dict[str, int]:
    """Key -> the last sequence number on disk in a run (``path`` as for :func:`read_messages`),
    from its newest ``pbd.seq`` record (the writer adds one at every flush, cumulative over the
    run); {} if none was written. Cheap: no message is read."""
    for p in reversed(resolve_files(path)):
        try:
            rec = _last_seq_record(p)
        except OSError:
            continue
        if rec is not None:
            return {k: int(v) for k, v in rec.items()}
    return {}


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


def _file_info(path: Path) -> dict:
    """Figures of one file (see :func:`info`), ``rate_hz`` not yet filled in."""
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
    meta = read_metadata(path)
    return {"path": str(path), "size_bytes": path.stat().st_size, "complete": complete,
            "message_count": sum(e["count"] for e in streams.values()),
            "start_ns": min((e["first_ns"] for e in streams.values()), default=0),
            "end_ns": max((e["last_ns"] for e in streams.values()), default=0),
            "streams": streams, "metadata": {name: sorted(d) for name, d in meta.items()}}


def info(path: str | os.PathLike | Sequence[str | os.PathLike]) -> dict:
    """Figures of a recording; ``path`` as for :func:`read_messages` (a run's first file or
    folder: the whole run, every part; a later part: that file; a list: those files).

    ``streams`` (topic -> topic, schema, count, rate_hz, first_ns, last_ns, log time),
    ``message_count``, ``start_ns``/``end_ns``/``duration_s`` (log time), ``metadata`` (record
    name -> keys, over all files), ``complete`` (False: some file has no summary, e.g. after
    kill -9), ``size_bytes`` (all files), ``path`` (the first file), ``parts`` (names of the files
    the figures cover) and ``files`` (per file: name, size_bytes, complete, message_count,
    start_ns, end_ns)."""
    files = resolve_files(path)
    per = [_file_info(p) for p in files]
    streams: dict[str, dict] = {}
    meta: dict[str, set] = {}
    for d in per:
        for e in d["streams"].values():
            _add_stream(streams, e["topic"], e["schema"], e["count"], e["first_ns"], e["last_ns"])
        for name, keys in d["metadata"].items():
            meta.setdefault(name, set()).update(keys)
    for e in streams.values():
        span = (e["last_ns"] - e["first_ns"]) * 1e-9
        e["rate_hz"] = (e["count"] - 1) / span if e["count"] > 1 and span > 0 else 0.0
    counted = [d for d in per if d["message_count"]]
    start = min((d["start_ns"] for d in counted), default=0)
    end = max((d["end_ns"] for d in counted), default=0)
    return {
        "path": str(files[0]), "size_bytes": sum(d["size_bytes"] for d in per),
        "complete": all(d["complete"] for d in per),
        "parts": [p.name for p in files],
        "files": [{"name": Path(d["path"]).name, **{k: d[k] for k in ("size_bytes", "complete", "message_count",
                                                                     "start_ns", "end_ns")}} for d in per],
        "message_count": sum(d["message_count"] for d in per),
        "start_ns": start, "end_ns": end, "duration_s": (end - start) * 1e-9,
        "streams": dict(sorted(streams.items())),
        "metadata": {name: sorted(keys) for name, keys in meta.items()},
    }


def _fmt_time(ns: int) -> str:
    import datetime

    return datetime.datetime.fromtimestamp(ns * 1e-9, datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + "Z"


def format_info(d: dict) -> str:
    """Human-readable text of :func:`info`'s dict."""
    files = d.get("files", ())
    incomplete = [f["name"] for f in files if not f["complete"]]
    lines = [
        f"file:     {d['path']} ({d['size_bytes'] / MiB:.1f} MiB{'' if d['complete'] else ', INCOMPLETE: no summary, read up to the last complete chunk'})",
        *([f"parts:    {len(d['parts'])} files ({d['parts'][0]} .. {d['parts'][-1]}); figures below cover all of them"
           + (f"; incomplete: {', '.join(incomplete)}" if incomplete else "")]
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
