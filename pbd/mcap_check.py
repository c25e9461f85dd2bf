"""Integrity of MCAP files: find where a file is damaged, and finalise a cut one.

Pure file code on the mcap library (``StreamReader`` walks the records; ``breakup_chunk`` checks
a chunk's CRC; ``Writer`` writes the summary, indexes and CRCs of a recovered file).

:func:`verify` walks every record of a file and says where it is damaged: a record whose length
runs past the end (the file is cut: a recorder killed mid-write, or truncated), a chunk whose CRC
(of its uncompressed records) does not match or that does not decompress, the data section's CRC
(files written by pbd carry one), the summary's CRC, a record that does not parse. Each problem
names the byte offset. Without ``deep``, chunks are decompressed only when the data section has
no CRC to check them cheaply, or when it does not match (to find which chunk is bad).

:func:`recover` rewrites a cut or damaged file as a complete one, as ``mcap recover`` does: every
schema, channel, metadata record and every message of each intact chunk, in order, then the
summary (statistics, chunk and metadata indexes), with CRCs; what it dropped is counted and
stored in a ``pbd.recovered`` metadata record. In place, it writes a temporary file in the same
folder and renames it over the original (atomic: a crash leaves one or the other). The result
reads with the standard library in its default mode (``mcap.reader.make_reader(f).iter_messages()``).

:func:`validate_payloads` checks every message payload against the JSON schema embedded for its
channel (``pbd info --validate``).
"""

from __future__ import annotations

import fcntl
import json
import os
import struct
import sys
import tempfile
import zlib
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk, get_chunk_data_stream
from mcap.writer import CompressionType, Writer

__all__ = ["McapDamaged", "verify", "check_or_raise", "recover", "is_complete", "validate_payloads", "RECOVERED_RECORD"]

RECOVERED_RECORD = "pbd.recovered"
MAGIC = b"\x89MCAP0\r\n"
_COMP = {"": CompressionType.NONE, "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}


class McapDamaged(ValueError):
    """A file is damaged; the text names the file and where."""


def _damage_text(path, problems: list[str]) -> str:
    return f"{path}: damaged: " + "; ".join(problems)


def _records(f, size):
    """(offset, record) of each record of ``f`` after the magic (chunks not opened), up to the
    footer; a record that cannot be read ends it as (offset, the exception)."""
    f.seek(len(MAGIC))
    it = iter(StreamReader(f, skip_magic=True, emit_chunks=True, record_size_limit=max(size, 1)).records)
    while True:
        off = f.tell()
        try:
            rec = next(it)
        except StopIteration:
            return
        except Exception as e:  # noqa: BLE001 -- any parse failure is damage (or the cut) at this offset
            yield off, e
            return
        yield off, rec


def _crc_upto(f, end: int) -> int:
    f.seek(0)
    crc, left = 0, end
    while left > 0:
        b = f.read(min(left, 1 << 20))
        if not b:
            break
        crc = zlib.crc32(b, crc)
        left -= len(b)
    return crc


def verify(path: str | os.PathLike, deep: bool = False) -> dict:
    """Check one file. Returns ``{"path", "size_bytes", "complete" (summary and footer present),
    "chunks", "problems": [text naming a byte offset, ...], "cut_at": offset where the readable
    records end when the file is cut, else None}``. ``deep``: decompress and CRC-check every chunk
    even when the data section's CRC matches. Raises OSError if the file cannot be read."""
    path = Path(path)
    size = path.stat().st_size
    out = {"path": str(path), "size_bytes": size, "complete": False, "chunks": 0, "problems": [], "cut_at": None}
    probs = out["problems"]
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
        if head != MAGIC:
            if MAGIC.startswith(head):
                out["cut_at"] = len(head)
                probs.append(f"cut at byte {len(head)}: ends inside the magic (an empty recording)")
            else:
                probs.append("not an MCAP file (bad magic at byte 0)")
            return out
        f.seek(max(0, size - len(MAGIC)))
        ends_whole = size >= 2 * len(MAGIC) and f.read(len(MAGIC)) == MAGIC  # a cut file does not end in the magic
        chunks: list[tuple[int, Chunk]] = []
        indexes: dict[int, list[MessageIndex]] = {}  # chunk offset -> the message indexes after it
        data_end = footer = None
        footer_off = data_end_off = None
        for off, rec in _records(f, size):
            if isinstance(rec, Exception):
                # a record that runs past EOF is a cut file; anything else is damage
                f.seek(off)
                hdr = f.read(9)
                length = int.from_bytes(hdr[1:9], "little") if len(hdr) == 9 else None
                if (len(hdr) < 9 or length is None or off + 9 + length > size) and ends_whole:
                    out["cut_at"] = off
                    probs.append(f"record at byte {off} claims {length} bytes, past the end of the file, which "
                                 "yet ends whole: a damaged length field")
                elif len(hdr) < 9 or length is None or off + 9 + length > size:
                    out["cut_at"] = off
                    probs.append(f"cut at byte {off} of {size}: the file ends inside a record "
                                 "(no summary: its writer was killed or the file was truncated)")
                else:
                    probs.append(f"record at byte {off} does not parse ({type(rec).__name__}: {rec})")
                    out["cut_at"] = off
                break
            if isinstance(rec, Chunk):
                chunks.append((off, rec))
            elif isinstance(rec, MessageIndex) and chunks:
                indexes.setdefault(chunks[-1][0], []).append(rec)
            elif isinstance(rec, DataEnd):
                data_end, data_end_off = rec, off
            elif isinstance(rec, Footer):
                footer, footer_off = rec, off
        out["chunks"] = len(chunks)
        if footer is not None and out["cut_at"] is None:
            out["complete"] = True
            if footer.summary_start > footer_off or footer.summary_offset_start > footer_off:
                probs.append(f"footer at byte {footer_off} is damaged: its summary offsets point past it")
            elif footer.summary_crc and footer.summary_start:
                end = footer_off + 1 + 8 + 8 + 8  # the CRC covers the summary and the footer up to itself
                f.seek(footer.summary_start)
                if zlib.crc32(f.read(end - footer.summary_start)) != footer.summary_crc:
                    probs.append(f"summary CRC mismatch (summary at byte {footer.summary_start}): "
                                 "its indexes and statistics cannot be trusted")
        elif out["cut_at"] is None:
            out["cut_at"] = size
            probs.append(f"cut at byte {size}: no footer (its writer was killed or the file was truncated)")
        data_ok = None
        if data_end is not None and data_end.data_section_crc:
            data_ok = _crc_upto(f, data_end_off) == data_end.data_section_crc
            if not data_ok:
                probs.append(f"data section CRC mismatch (data section ends at byte {data_end_off})")
        if deep or data_ok is not True:
            for off, ch in chunks:
                where = f"chunk at byte {off} (log time {ch.message_start_time}..{ch.message_end_time} ns)"
                try:
                    actual = _chunk_index(ch)
                except Exception as e:  # noqa: BLE001 -- CRC mismatch, bad compressed data, bad inner record
                    probs.append(f"{where} is damaged: {type(e).__name__}: {e}")
                    continue
                times = [t for v in actual.values() for t, _ in v]
                if times and (min(times) != ch.message_start_time or max(times) != ch.message_end_time):
                    probs.append(f"{where}: its header's time range does not match its messages "
                                 f"({min(times)}..{max(times)} ns; damaged header)")
                if off in indexes:  # the message indexes that follow it must describe it
                    listed = {mi.channel_id: sorted(mi.records) for mi in indexes[off]}
                    last_of_cut = out["cut_at"] is not None and off == chunks[-1][0]  # its indexes may be cut
                    if any(actual.get(c) != v for c, v in listed.items()) or (
                            not last_of_cut and set(listed) != set(actual)):
                        probs.append(f"the message index after the {where} does not match the chunk "
                                     "(damaged: seeking readers would mis-time or miss its messages)")
    return out


def _chunk_index(ch: Chunk) -> dict[int, list[tuple[int, int]]]:
    """channel id -> sorted (log time, offset) of the messages in a chunk, from its records (CRC checked)."""
    stream, length = get_chunk_data_stream(ch, validate_crc=True)
    out: dict[int, list] = {}
    while stream.count < length:
        off = stream.count
        op = stream.read1()
        n = stream.read8()
        body = stream.read(n)
        if op == Opcode.MESSAGE:
            cid = int.from_bytes(body[0:2], "little")
            t = int.from_bytes(body[6:14], "little")
            out.setdefault(cid, []).append((t, off))
    return {k: sorted(v) for k, v in out.items()}


def is_complete(path: str | os.PathLike) -> bool:
    """Whether the standard reader opens ``path`` through its summary (cheap: footer and summary only)."""
    try:
        with open(path, "rb") as f:
            s = make_reader(f).get_summary()
            return s is not None
    except (McapError, OSError, ValueError, EOFError, struct.error, RuntimeError):  # a cut or damaged tail
        return False


def recover(path: str | os.PathLike, out: str | os.PathLike | None = None, if_needed: bool = False) -> dict:
    """Rewrite ``path`` as a complete MCAP (see the module text): into ``out``, or in place when
    ``out`` is None (the file's mode is kept). Returns ``{"path", "messages", "chunks",
    "dropped_chunks", "cut_at", "problems", "per_topic": {topic: count}, "after_flush"}``.
    ``if_needed``: in place, leave a file that is complete by then alone (``{"path", "skipped":
    True}``); two recoveries of one file (a restarted recorder's and the launcher's) take an
    exclusive lock on it in turn, so the second finds it done. Raises McapDamaged if nothing of
    the file is readable (no MCAP header), OSError if it cannot be written."""
    path = Path(path)
    if out is None:
        with open(path, "rb") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # released when closed
            if if_needed and is_complete(path):
                return {"path": str(path), "skipped": True}
            return _recover(path, None)
    return _recover(path, out)


def _recover(path: Path, out) -> dict:
    rep = verify(path)
    if rep["problems"] and rep["problems"][0].startswith("not an MCAP file"):
        raise McapDamaged(_damage_text(path, rep["problems"]))
    dest = Path(out) if out is not None else path
    fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=".recover")
    result = {"path": str(dest), "messages": 0, "chunks": 0, "dropped_chunks": 0, "cut_at": rep["cut_at"],
              "problems": rep["problems"], "per_topic": {}}
    try:
        with os.fdopen(fd, "wb") as fo, open(path, "rb") as f:
            comp = None
            w = None
            schema_ids: dict[int, int] = {}
            chan_ids: dict[int, int] = {}
            channels: dict[int, Channel] = {}
            pending: list = []  # records before the first chunk tells the compression
            flushed: dict[str, int] = {}  # the last pbd.seq record: key -> last sequence number at the last flush
            last32: dict[str, int] = {}  # key -> sequence field (32 bits) of its last message in the file
            count_after: dict[str, int] = {}  # key -> messages after the last pbd.seq record (the last flush)

            def writer():
                nonlocal w
                if w is None:
                    w = Writer(fo, compression=comp or CompressionType.NONE, enable_data_crcs=True)
                    w.start(profile="", library="pbd recover")
                return w

            def handle(r):
                if isinstance(r, Schema):
                    if r.id not in schema_ids:
                        schema_ids[r.id] = writer().register_schema(r.name, r.encoding, r.data)
                elif isinstance(r, Channel):
                    if r.id not in chan_ids:
                        channels[r.id] = r
                        chan_ids[r.id] = writer().register_channel(r.topic, r.message_encoding,
                                                                   schema_ids.get(r.schema_id, 0), dict(r.metadata))
                elif isinstance(r, Message):
                    cid = chan_ids.get(r.channel_id)
                    if cid is None:
                        return
                    writer().add_message(cid, r.log_time, r.data, r.publish_time, r.sequence)
                    result["messages"] += 1
                    t = channels[r.channel_id].topic
                    result["per_topic"][t] = result["per_topic"].get(t, 0) + 1
                    last32[t] = r.sequence
                    count_after[t] = count_after.get(t, 0) + 1
                elif isinstance(r, Metadata):
                    writer().add_metadata(r.name, dict(r.metadata))
                    if r.name == "pbd.seq":
                        count_after.clear()
                        flushed.clear()
                        flushed.update({k: int(v) for k, v in r.metadata.items() if v.isdigit()})

            size = path.stat().st_size
            for off, rec in _records(f, size):
                if isinstance(rec, Exception):
                    break
                if isinstance(rec, Chunk):
                    if comp is None:
                        comp = _COMP.get(rec.compression, CompressionType.NONE)
                        for r in pending:
                            handle(r)
                        pending = []
                    try:
                        inner = breakup_chunk(rec, validate_crc=True)
                    except Exception:  # noqa: BLE001 -- a damaged chunk: drop it, count it
                        result["dropped_chunks"] += 1
                        continue
                    result["chunks"] += 1
                    for r in inner:
                        handle(r)
                elif isinstance(rec, (Schema, Channel, Message, Metadata)):
                    if comp is None:
                        pending.append(rec)
                    else:
                        handle(rec)
                elif isinstance(rec, DataEnd):
                    break  # the summary is rebuilt
            for r in pending:
                handle(r)
            wr = writer()
            # what is on disk after the last flush: the last sequence number of each key (widened from the
            # 32-bit field with the last pbd.seq record); run accounting counts these as written, not lost
            after = {}
            for k, s32 in last32.items():
                b = flushed.get(k, 0)
                full = (b - (b & 0xFFFFFFFF)) + s32
                if full < b and b - full > (1 << 31):
                    full += 1 << 32
                if full > b:
                    after[k] = full - b
            result["after_flush"] = after
            result["count_after_flush"] = dict(count_after)
            wr.add_metadata(RECOVERED_RECORD, {
                "after_flush": json.dumps(after), "count_after_flush": json.dumps(count_after),
                "from_bytes": str(size), "cut_at": "" if rep["cut_at"] is None else str(rep["cut_at"]),
                "messages": str(result["messages"]), "dropped_chunks": str(result["dropped_chunks"]),
                "problems": json.dumps(rep["problems"])})
            wr.finish()
        if out is None:
            os.chmod(tmp, os.stat(path).st_mode & 0o7777)
        os.replace(tmp, dest)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return result


def check_or_raise(path: str | os.PathLike, deep: bool = False) -> dict:
    """:func:`verify`, raising :class:`McapDamaged` if anything but a cut tail is wrong (a cut file
    is read up to its last complete record; the caller says it is incomplete)."""
    rep = verify(path, deep=deep)
    bad = [p for p in rep["problems"] if not p.startswith("cut at byte")]
    if bad and bad[0].startswith("not an MCAP file"):
        raise McapDamaged(f"{path}: not an MCAP file (bad magic at byte 0)")
    if bad:
        raise McapDamaged(_damage_text(path, bad))
    return rep


def validate_payloads(path: str | os.PathLike, max_errors: int = 20) -> dict:
    """Check every message payload of one file against the JSON schema embedded for its channel
    (``schemas.core.payload_validator``: msgpack decoded, bins checked as bytes). Returns
    ``{"path", "messages", "checked", "no_schema": count, "invalid": count, "errors": [text, ...]
    (the first ``max_errors``)}``. The file is read as a stream up to a cut tail; damage raises
    McapDamaged."""
    import msgpack

    from schemas.core import payload_validator

    check_or_raise(path, deep=True)
    out = {"path": str(path), "messages": 0, "checked": 0, "no_schema": 0, "invalid": 0, "errors": []}
    validators: dict[int, object] = {}
    schemas_: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    size = Path(path).stat().st_size

    def one(m: Message):
        out["messages"] += 1
        ch = channels.get(m.channel_id)
        sc = schemas_.get(ch.schema_id) if ch is not None else None
        if sc is None or sc.encoding != "jsonschema":
            out["no_schema"] += 1
            return
        v = validators.get(sc.id)
        if v is None:
            v = validators[sc.id] = payload_validator(json.loads(sc.data))
            if b'"contentEncoding": "base64"' in sc.data and b"x-msgpack" not in sc.data:
                out["legacy_schemas"] = True
        try:
            body = msgpack.unpackb(m.data, raw=False, strict_map_key=True)
            errs = [f"{'/'.join(map(str, e.absolute_path)) or '(top)'}: {e.message}" for e in v.iter_errors(body)]
        except Exception as e:  # noqa: BLE001 -- not msgpack at all
            errs = [f"not msgpack: {type(e).__name__}: {e}"]
        out["checked"] += 1
        if errs:
            out["invalid"] += 1
            if len(out["errors"]) < max_errors:
                out["errors"].append(f"{ch.topic} @ log {m.log_time} ns ({sc.name}): {errs[0]}")

    def rec(r):
        if isinstance(r, Schema):
            schemas_[r.id] = r
        elif isinstance(r, Channel):
            channels[r.id] = r
        elif isinstance(r, Message):
            one(r)

    with open(path, "rb") as f:
        for _, r in _records(f, size):
            if isinstance(r, Exception) or isinstance(r, DataEnd):
                break
            if isinstance(r, Chunk):
                for x in breakup_chunk(r, validate_crc=True):
                    rec(x)
            else:
                rec(r)
    return out


def main(argv=None) -> int:
    """``python -m pbd.mcap_check recover FILE...``: finalise each file in place if it still needs it
    (a restarted recorder runs this in the background, niced, in a process of its own); one JSON
    line per file on stdout."""
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] != "recover":
        print("usage: python -m pbd.mcap_check recover FILE...", file=sys.stderr)
        return 2
    try:
        os.nice(10)
    except OSError:
        pass
    code = 0
    for f in args[1:]:
        try:
            r = recover(f, if_needed=True)
        except (OSError, ValueError) as e:
            r, code = {"path": f, "error": f"{type(e).__name__}: {e}"}, 1
        print(json.dumps(r), flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
