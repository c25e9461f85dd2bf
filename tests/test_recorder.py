"""Tests of the MCAP layer (pbd/mcap_io.py) and the recorder node (pbd/recorder.py).

Crash files are made here, from bytes a writer had flushed, and read both by pbd's reader and by
mcap's own streaming reader; the end-to-end tests run the recorder as a process on a real router
and SIGKILL / SIGTERM it.
"""

from __future__ import annotations

import io
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, SeekingReader, make_reader

import schemas
from pbd import bus
from pbd import mcap_io as mi
from pbd.mcap_io import McapRunWriter, info, key_matches, read_messages, read_metadata
from pbd.contract import RawSample
from bench.recording import bench_writer
from pbd.recorder import NODE, write_summary
from schemas import DepthImage, Header, JointState, Log, PoseStamped
from tests.e2e import wait_until

REPO = Path(__file__).resolve().parents[1]
T0 = 1_700_000_000_000_000_000  # a wall time (ns)
META = {"pipeline": "test", "pipeline_yaml": "nodes:\n  a: {type: smoke}\n", "params": '{"a": {"x": 1}}',
        "git_rev": "0123abc"}


def joint_state(i: int, n: int = 3) -> JointState:
    return JointState(header=Header(stamp_ns=i * 10_000_000, seq=i, frame_id="base"),
                      name=[f"j{k}" for k in range(n)], position=np.arange(n) * 0.1 + i,
                      velocity=np.zeros(n), effort=np.zeros(n))


def depth(i: int, h: int = 48, w: int = 64) -> DepthImage:
    rng = np.random.default_rng(i)
    return DepthImage(header=Header(stamp_ns=i * 33_333_333, seq=i, frame_id="cam"),
                      data=(800 + rng.integers(0, 20, (h, w))).astype(np.uint16))


def write_js(w: McapRunWriter, key: str, i: int, log_ns: int | None = None, seq: int | None = None):
    m = joint_state(i)
    w.write(key, "pbd.JointState/1", schemas.encode(m), i if seq is None else seq, m.header.stamp_ns,
            T0 + i * 1_000_000 if log_ns is None else log_ns)


class Unseekable(io.BytesIO):
    """What a pipe looks like to mcap.reader.make_reader."""

    def seekable(self):
        return False


def mcap_streaming_prefix(data: bytes):
    """Messages mcap's NonSeekingReader yields before it stops (at the end or at a damaged tail)."""
    r = make_reader(Unseekable(data))
    assert isinstance(r, NonSeekingReader)
    out, err = [], None
    try:
        for sc, ch, m in r.iter_messages(log_time_order=False):
            out.append((ch.topic, m.sequence, m.data))
    except Exception as e:  # the truncated tail
        err = e
    return out, err


# ---------------------------------------------------------------- key expressions

@pytest.mark.parametrize("pattern,key,ok", [
    ("**", "pbd/c/n/s", True),
    ("pbd/**", "pbd", True),
    ("pbd/*/n/s", "pbd/c/n/s", True),
    ("pbd/*/s", "pbd/c/n/s", False),
    ("pbd/*/*/s", "pbd/c/n/s", True),
    ("pbd/c/**/s", "pbd/c/n/s", True),
    ("pbd/c/**/s", "pbd/c/s", True),
    ("pbd/c/**/s", "pbd/c/a/b/s", True),
    ("pbd/c/**/s", "pbd/c/a/b/t", False),
    ("pbd/c/sim_robot/truth/**", "pbd/c/sim_robot/truth/holes", True),
    ("pbd/c/sim_robot/truth/**", "pbd/c/sim_robot/state", False),
    ("pbd/c/n", "pbd/c/n/s", False),
    ("pbd/c/n/s", "pbd/c/n", False),
    ("**/depth", "pbd/c/cam/depth", True),
    ("**/depth", "pbd/c/cam/depth2", False),
    ("pbd/*/**", "pbd/c", True),
])
def test_key_matches(pattern, key, ok):
    assert key_matches(pattern, key) is ok


# ---------------------------------------------------------------- writer and reader

def test_round_trip_schemas_times_metadata(tmp_path):
    p = tmp_path / "run.mcap"
    sent = []
    with McapRunWriter(p, META, compression="zstd", chunk_size=50_000) as w:
        for i in range(1, 41):
            js, d = joint_state(i), depth(i)
            w.write("pbd/c/robot/joint_states", "pbd.JointState/1", schemas.encode(js), i, js.header.stamp_ns, T0 + 2 * i)
            sent.append(("pbd/c/robot/joint_states", i, T0 + 2 * i, js.header.stamp_ns))
            if i % 4 == 0:
                w.write("pbd/c/cam/depth", "pbd.DepthImage/1", schemas.encode(d), i // 4, d.header.stamp_ns, T0 + 2 * i + 1)
                sent.append(("pbd/c/cam/depth", i // 4, T0 + 2 * i + 1, d.header.stamp_ns))
        w.write("pbd/c/ext/raw", None, b"\x00\x01\x02", None, None, T0 + 1000)
        w.write("pbd/c/new/thing", "pbd.FromTheFuture/7", b"\x80", 1, 5, T0 + 1001)
        sent += [("pbd/c/ext/raw", 0, T0 + 1000, 0), ("pbd/c/new/thing", 1, T0 + 1001, 5)]

    got = list(read_messages(p))
    assert [(m.key, m.seq, m.log_time_ns, m.publish_time_ns) for m in got] == sent  # log-time order
    js = [m for m in got if m.key.endswith("joint_states")]
    assert all(m.schema_name == "pbd.JointState/1" for m in js)
    assert schemas.fields_equal(schemas.decode(js[6].payload), joint_state(7), skip=()) == []
    dm = [m for m in got if m.key.endswith("depth")]
    assert np.array_equal(schemas.decode(dm[2].payload).data, depth(12).data)
    assert [m.schema_name for m in got[-2:]] == ["", "pbd.FromTheFuture/7"]

    # the file as mcap's own reader sees it
    with open(p, "rb") as f:
        r = make_reader(f)
        assert isinstance(r, SeekingReader)
        s = r.get_summary()
        topics = {c.topic: c for c in s.channels.values()}
        assert set(topics) == {"pbd/c/robot/joint_states", "pbd/c/cam/depth", "pbd/c/ext/raw", "pbd/c/new/thing"}
        assert all(c.message_encoding == "msgpack" for c in topics.values())
        sc = s.schemas[topics["pbd/c/robot/joint_states"].schema_id]
        assert (sc.name, sc.encoding) == ("pbd.JointState/1", "jsonschema")
        assert json.loads(sc.data) == schemas.json_schema(JointState)
        assert s.schemas[topics["pbd/c/cam/depth"].schema_id].name == "pbd.DepthImage/1"
        assert topics["pbd/c/ext/raw"].schema_id == 0 and topics["pbd/c/new/thing"].schema_id == 0
        assert topics["pbd/c/new/thing"].metadata == {"pbd_type": "pbd.FromTheFuture/7"}
        assert len(s.schemas) == 2  # one per type, not per message
        assert s.statistics.message_count == len(sent)

    meta = read_metadata(p)
    assert meta["pbd"] == META
    assert meta["pbd.part"]["index"] == "0"
    stats = json.loads(meta["pbd.stats"]["streams"])
    assert stats["pbd/c/robot/joint_states"]["count"] == 40 and stats["pbd/c/cam/depth"]["count"] == 10

    # topic and time windows
    sub = list(read_messages(p, topics=["pbd/c/cam/depth"], start_ns=T0 + 17, end_ns=T0 + 50))
    assert [m.seq for m in sub] == [2, 3, 4, 5, 6]  # depth j is logged at T0 + 8j + 1


def test_filters_include_exclude(tmp_path):
    keys = ["pbd/c/robot/joint_states", "pbd/c/robot/debug", "pbd/c/cam/depth", "pbd/c/sim_robot/truth/holes",
            "pbd/c/sim_robot/truth/disk_angle", "pbd/c/sim_robot/state"]
    w = McapRunWriter(tmp_path / "run.mcap", META, include=["pbd/*/robot/**", "pbd/c/sim_robot/**"],
                      exclude=["**/debug", "pbd/c/sim_robot/truth/**"])
    for i, k in enumerate(keys):
        assert w.write(k, "pbd.JointState/1", schemas.encode(joint_state(1)), 1, 0, T0 + i) == (
            k in ("pbd/c/robot/joint_states", "pbd/c/sim_robot/state"))
    w.close()
    assert {m.key for m in read_messages(tmp_path / "run.mcap")} == {"pbd/c/robot/joint_states", "pbd/c/sim_robot/state"}
    assert w.skipped == 4
    assert set(w.stats()) == {"pbd/c/robot/joint_states", "pbd/c/sim_robot/state"}


def test_split_by_size_gives_complete_files_holding_everything(tmp_path):
    first = tmp_path / "run.mcap"
    split = 300_000
    w = McapRunWriter(first, META, compression="lz4", chunk_size=60_000, split_bytes=split)
    n = 200
    for i in range(1, n + 1):
        d = depth(i, 96, 128)  # ~25 KB, noisy: compresses ~2x
        w.write("pbd/c/cam/depth", "pbd.DepthImage/1", schemas.encode(d), i, d.header.stamp_ns, T0 + i)
        write_js(w, "pbd/c/robot/js", i, T0 + i)
    w.close()
    files = mi.run_files(first)
    assert files == w.files and len(files) >= 4
    assert [f.name for f in files[:3]] == ["run.mcap", "run_001.mcap", "run_002.mcap"]
    seen = []
    for k, f in enumerate(files):
        assert f.stat().st_size <= split + 30_000  # one message + summary of slack
        with open(f, "rb") as fh:
            s = SeekingReader(fh).get_summary()  # complete: summary and footer present
            assert s is not None and s.chunk_indexes
            schema_names = {c.name for c in s.schemas.values()}
        msgs = list(read_messages([f]))  # a list: exactly that file
        assert schema_names == {m.schema_name for m in msgs}  # each file embeds the schemas it uses
        meta = read_metadata(f)
        assert meta["pbd"] == META and meta["pbd.part"]["index"] == str(k)
        seen += [(m.key, m.seq) for m in msgs]
    expect = [(k, i) for i in range(1, n + 1) for k in ("pbd/c/cam/depth", "pbd/c/robot/js")]
    assert sorted(seen) == sorted(expect) and len(seen) == len(expect)  # no loss, no duplicates
    merged = list(read_messages(files))
    assert [m.log_time_ns for m in merged] == sorted(m.log_time_ns for m in merged)
    assert len(merged) == len(expect)
    # the first file (or the folder) stands for the whole run; a later part for itself
    assert list(read_messages(first)) == merged == list(read_messages(tmp_path))
    assert {(m.key, m.seq) for m in read_messages(files[1])} == {(m.key, m.seq) for m in read_messages([files[1]])}
    d = info(first)
    assert d["parts"] == [f.name for f in files] and d["complete"]
    assert d["message_count"] == len(expect) and d["streams"]["pbd/c/cam/depth"]["count"] == n
    assert d["size_bytes"] == sum(f.stat().st_size for f in files)
    assert "figures below cover all of them" in mi.format_info(d)
    assert info(files[1])["parts"] == [files[1].name]


def test_split_by_duration(tmp_path):
    w = McapRunWriter(tmp_path / "run.mcap", META, split_s=1.0)
    for i in range(35):  # 3.5 s of log time at 10 Hz
        write_js(w, "pbd/c/r/js", i + 1, T0 + i * 100_000_000)
    w.close()
    assert len(w.files) == 4
    spans = []
    for f in w.files:
        t = [m.log_time_ns for m in read_messages([f])]
        spans.append((len(t), (t[-1] - t[0]) * 1e-9))
    assert [c for c, _ in spans] == [10, 10, 10, 5]
    assert all(s < 1.0 for _, s in spans)


def test_gap_accounting(tmp_path):
    w = McapRunWriter(tmp_path / "run.mcap", META)
    for s in [1, 2, 3, 6, 7, 10]:  # 4, 5, 8, 9 missing
        write_js(w, "pbd/c/a/js", s)
    for s in [1, 2, 3]:
        write_js(w, "pbd/c/b/js", s)
    write_js(w, "pbd/c/b/js", 1, seq=1)  # the publisher restarted: a reset, not a gap
    write_js(w, "pbd/c/b/js", 2, seq=2)
    w.write("pbd/c/raw/x", None, b"x", None, None, T0)  # no sequence numbers: nothing to count
    for s in [6, 7]:  # first seen at 6: the recorder started late and missed 1 .. 5
        write_js(w, "pbd/c/late/js", s)
    assert w.gaps() == {"pbd/c/a/js": 4, "pbd/c/b/js": 0, "pbd/c/raw/x": 0, "pbd/c/late/js": 5}
    assert w.total_gaps == 9
    assert w.stats()["pbd/c/b/js"]["resets"] == 1
    w.close()
    stats = json.loads(read_metadata(tmp_path / "run.mcap")["pbd.stats"]["streams"])
    assert stats["pbd/c/a/js"]["gaps"] == 4 and stats["pbd/c/a/js"]["count"] == 6
    assert stats["pbd/c/late/js"]["gaps"] == 5


def test_seq_beyond_32_bits_is_stored_mod_2_32_but_counted_in_full(tmp_path):
    w = McapRunWriter(tmp_path / "run.mcap", META)
    for s in (2**32 - 1, 2**32, 2**32 + 2):
        write_js(w, "pbd/c/a/js", 1, seq=s)
    w.close()
    # a first number 4e9 ahead is no proof of 4e9 lost samples (seqacct.MAX_GAP): an anomaly, not gaps;
    # then 2**32 + 1 is missing
    assert w.gaps()["pbd/c/a/js"] == 1
    assert w.stats()["pbd/c/a/js"]["anomalies"] == 1
    assert [m.seq for m in read_messages(tmp_path / "run.mcap")] == [2**32 - 1, 0, 2]


# ---------------------------------------------------------------- crash files

@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_kill9_file_readable_up_to_last_flush(tmp_path, compression):
    """A kill -9 leaves exactly what the writer had flushed: copy the bytes on disk after a
    flush, with more messages written (but not flushed) since."""
    p = tmp_path / "run.mcap"
    w = McapRunWriter(p, META, compression=compression, chunk_size=1 << 20)
    for i in range(1, 101):
        write_js(w, "pbd/c/r/js", i)
    w.flush()
    for i in range(101, 131):  # in the open chunk: lost by the crash
        write_js(w, "pbd/c/r/js", i)
    crashed = p.read_bytes()
    w.close()
    c = tmp_path / "crashed.mcap"
    c.write_bytes(crashed)

    got = list(read_messages(c))
    assert [m.seq for m in got] == list(range(1, 101))
    assert schemas.decode(got[-1].payload).header.seq == 100
    assert read_metadata(c)["pbd"] == META
    d = info(c)
    assert not d["complete"] and d["message_count"] == 100
    # mcap's own streaming reader: the same messages, then it stops at the missing tail
    out, err = mcap_streaming_prefix(crashed)
    assert [s for _, s, _ in out] == list(range(1, 101))
    assert isinstance(err, McapError)


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_truncated_at_random_offsets(tmp_path, compression):
    p = tmp_path / "run.mcap"
    w = McapRunWriter(p, META, compression=compression, chunk_size=20_000)
    for i in range(1, 301):
        write_js(w, "pbd/c/r/js", i)
        if i % 7 == 0:
            d = depth(i, 24, 32)
            w.write("pbd/c/cam/depth", "pbd.DepthImage/1", schemas.encode(d), i // 7, 0, T0 + i * 1_000_000 + 1)
    w.close()
    data = p.read_bytes()
    full = [(m.key, m.seq, m.payload) for m in read_messages(p)]
    with open(p, "rb") as f:
        chunks = sorted(SeekingReader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    ends = [c.chunk_start_offset + c.chunk_length for c in chunks]
    assert len(chunks) >= 5
    # messages per chunk, in file order (log times are unique and chunks follow each other in time)
    times = [m.log_time_ns for m in read_messages(p)]
    counts = [sum(1 for t in times if c.message_start_time <= t <= c.message_end_time) for c in chunks]
    assert sum(counts) == len(full)
    rng = random.Random(1)
    offsets = [rng.randrange(8, len(data)) for _ in range(40)] + [e + d for e in ends[:3] for d in (-1, 0, 1, 9)]
    t = tmp_path / "cut.mcap"
    for off in offsets:
        t.write_bytes(data[:off])
        expect = sum(n for n, e in zip(counts, ends) if e <= off)
        got = [(m.key, m.seq, m.payload) for m in read_messages(t)]
        assert got == full[:expect], f"cut at {off}"
        out, _ = mcap_streaming_prefix(data[:off])
        assert sorted(out) == sorted(full[:expect]), f"mcap reader, cut at {off}"


def test_killed_before_first_flush_keeps_header_and_metadata(tmp_path):
    p = tmp_path / "run.mcap"
    w = McapRunWriter(p, META)
    write_js(w, "pbd/c/r/js", 1)  # in the open chunk only
    early = p.read_bytes()
    w.close()
    c = tmp_path / "c.mcap"
    c.write_bytes(early)
    assert read_metadata(c)["pbd"] == META
    assert list(read_messages(c)) == []
    for cut in (0, 3):  # killed inside the magic: an empty recording, not an error
        c.write_bytes(early[:cut])
        assert list(read_messages(c)) == [] and read_metadata(c) == {}


def test_read_messages_rejects_non_mcap(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match="not an MCAP"):
        list(read_messages(p))


# ---------------------------------------------------------------- runs of several files (restart, split)

def crash_copy(w: McapRunWriter, path: Path) -> bytes:
    """Bytes of ``path`` as a kill -9 of the writer now would leave them (what was flushed)."""
    data = path.read_bytes()
    w.close()
    path.write_bytes(data)
    return data


@pytest.mark.parametrize("crashed", [False, True], ids=["closed", "killed"])
def test_restarted_writer_appends_a_part_and_never_truncates(tmp_path, crashed):
    first = tmp_path / "run.mcap"
    a = McapRunWriter(first, META, chunk_size=1 << 20)
    for i in range(1, 51):
        write_js(a, "pbd/c/r/js", i)
    a.flush()  # on disk: seq 1 .. 50 (and a pbd.seq record saying so)
    for i in range(51, 61):  # in the open chunk: lost if the recorder is killed now
        write_js(a, "pbd/c/r/js", i)
    before = crash_copy(a, first) if crashed else (a.close(), first.read_bytes())[1]

    b = McapRunWriter(first, {**META, "git_rev": "second"})  # the launcher restarts the recorder
    assert b.first_index == 1 and b.path == tmp_path / "run_001.mcap"
    assert b.baseline_seq == {"pbd/c/r/js": 50 if crashed else 60}
    for i in range(61, 101):  # the publisher went on; these arrive after the restart
        write_js(b, "pbd/c/r/js", i)
    write_js(b, "pbd/c/new/js", 3)  # a stream first seen now: 1 and 2 were missed
    b.close()
    if crashed:  # the killed part was finalised (summary, indexes): the standard reader reads it by default
        from mcap.reader import make_reader

        with open(first, "rb") as f:
            assert [m.sequence for _, _, m in make_reader(f).iter_messages()] == list(range(1, 51))
        assert info(first)["files"][0]["complete"]
    else:
        assert first.read_bytes() == before  # the first part is untouched
    # lost in the crash / while down: 51 .. 60 if killed; a clean restart lost nothing
    assert b.gaps() == {"pbd/c/r/js": 10 if crashed else 0, "pbd/c/new/js": 2}
    assert b.stats()["pbd/c/r/js"]["resets"] == 0

    assert mi.run_files(first) == [first, tmp_path / "run_001.mcap"]
    kept = list(range(1, 51 if crashed else 61)) + list(range(61, 101))
    assert [m.seq for m in read_messages(first, topics=["pbd/c/r/js"])] == kept  # the whole run, in order
    d = info(first)
    # the restarted writer finalised the killed part: every part is complete
    assert d["parts"] == ["run.mcap", "run_001.mcap"] and d["complete"]
    assert d["message_count"] == len(kept) + 1 and d["streams"]["pbd/c/r/js"]["count"] == len(kept)
    assert [f["complete"] for f in d["files"]] == [True, True]
    assert read_metadata(first)["pbd"]["git_rev"] == "0123abc"  # the first part's
    part = read_metadata(tmp_path / "run_001.mcap")["pbd.part"]
    assert (part["index"], part["first_file"], part["previous_file"]) == ("1", "run.mcap", "run.mcap")
    assert mi.last_sequences(first) == {"pbd/c/r/js": 100, "pbd/c/new/js": 3}

    c = McapRunWriter(first, META)  # a third start: the next free part, again never truncating
    c.close()
    assert c.path.name == "run_002.mcap" and len(mi.run_files(first)) == 3
    assert mi.last_sequences(first) == {"pbd/c/r/js": 100, "pbd/c/new/js": 3}  # carried over


def test_restart_after_a_split_continues_after_the_last_part(tmp_path):
    first = tmp_path / "run.mcap"
    a = McapRunWriter(first, META, split_s=1.0)
    for i in range(25):  # 2.5 s: run.mcap, run_001.mcap, run_002.mcap
        write_js(a, "pbd/c/r/js", i + 1, T0 + i * 100_000_000)
    a.close()
    b = McapRunWriter(first, META)
    write_js(b, "pbd/c/r/js", 26, T0 + 3_000_000_000)
    b.close()
    assert [p.name for p in mi.run_files(first)] == ["run.mcap", "run_001.mcap", "run_002.mcap", "run_003.mcap"]
    assert b.total_gaps == 0
    assert [m.seq for m in read_messages(first)] == list(range(1, 27))


def test_run_files_from_any_part_or_the_folder(tmp_path):
    first = tmp_path / "run.mcap"
    w = McapRunWriter(first, META, split_s=1.0)
    for i in range(25):
        write_js(w, "pbd/c/r/js", i + 1, T0 + i * 100_000_000)
    w.close()
    parts = [first, tmp_path / "run_001.mcap", tmp_path / "run_002.mcap"]
    for given in (first, parts[2], tmp_path, str(parts[1])):
        assert mi.run_files(given) == parts, given
    assert mi.resolve_files(parts[2]) == [parts[2]] and mi.resolve_files(tmp_path) == parts
    assert mi.resolve_files([parts[2], parts[0]]) == [parts[2], parts[0]]
    # a file that merely looks like a part (its own first file) is neither a part nor followed
    other = McapRunWriter(tmp_path / "cut.mcap", META)
    other.close()
    lookalike = McapRunWriter(tmp_path / "cut_001_src.mcap", META)  # written as a run of its own ...
    lookalike.close()
    os.replace(tmp_path / "cut_001_src.mcap", tmp_path / "cut_001.mcap")  # ... then named like a part
    assert mi.run_files(tmp_path / "cut.mcap") == [tmp_path / "cut.mcap"]
    assert mi.run_files(tmp_path / "cut_001.mcap") == [tmp_path / "cut_001.mcap"]
    assert mi.resolve_files(tmp_path / "cut_001.mcap") == [tmp_path / "cut_001.mcap"]
    assert mi.run_files(tmp_path / "none.mcap") == []
    with pytest.raises(FileNotFoundError):
        list(read_messages(tmp_path / "none.mcap"))


# ---------------------------------------------------------------- info

def test_info_figures_complete_and_truncated(tmp_path):
    p = tmp_path / "run.mcap"
    w = McapRunWriter(p, META, chunk_size=10_000)
    for i in range(200):  # 100 Hz for 2 s, and 10 Hz depth
        write_js(w, "pbd/c/r/js", i + 1, T0 + i * 10_000_000)
        if i % 10 == 0:
            d = depth(i)
            w.write("pbd/c/cam/depth", "pbd.DepthImage/1", schemas.encode(d), i // 10 + 1, 0, T0 + i * 10_000_000 + 5)
    w.flush()
    crashed = p.read_bytes()
    w.close()
    d = info(p)
    assert d["complete"] and d["message_count"] == 220
    js, dep = d["streams"]["pbd/c/r/js"], d["streams"]["pbd/c/cam/depth"]
    assert (js["schema"], js["count"], js["first_ns"], js["last_ns"]) == ("pbd.JointState/1", 200, T0, T0 + 1_990_000_000)
    assert js["rate_hz"] == pytest.approx(100.0)
    assert dep["count"] == 20 and dep["rate_hz"] == pytest.approx(10.0, rel=1e-6)
    assert d["duration_s"] == pytest.approx(1.99)
    assert d["metadata"]["pbd"] == sorted(META)
    text = mi.format_info(d)
    assert "pbd/c/r/js" in text and "pbd.JointState/1" in text and "100.0" in text and "INCOMPLETE" not in text
    # the streaming path gives the same figures on the crash copy (flushed before the summary)
    c = tmp_path / "c.mcap"
    c.write_bytes(crashed)
    dc = info(c)
    assert not dc["complete"] and dc["streams"] == d["streams"]
    assert "INCOMPLETE" in mi.format_info(dc)


# ---------------------------------------------------------------- recorder logic (no bus)

def raw(key, msg, recv_ns, seq=None):
    t = schemas.type_name(msg)
    s = msg.header.seq if seq is None else seq
    return RawSample(key, schemas.encode(msg), t, s, msg.header.stamp_ns, recv_ns)


def test_recorder_logic_flushes_by_receive_time_and_summarizes(tmp_path):
    rec = NODE.make_logic({"flush_s": 0.5, "exclude": ["sim_robot/truth/**"], "compression": "zstd"},
                          run={"run_dir": str(tmp_path), "pipeline": "t", "pipeline_yaml": "x: 1", "git_rev": "feed"})
    p = tmp_path / "run.mcap"
    for i in range(1, 11):  # 10 messages over 0.45 s of receive time: no flush yet
        rec.on_message("streams", raw("pbd/c/r/js", joint_state(i), T0 + i * 50_000_000))
    rec.on_message("streams", raw("pbd/c/sim_robot/truth/holes", PoseStamped(header=Header(seq=1)), T0))
    assert list(read_messages(p)) == []  # still in the open chunk
    rec.on_message("streams", raw("pbd/c/r/js", joint_state(13), T0 + 600_000_000))  # 0.55 s since the first
    got = [m.seq for m in read_messages(p)]  # a kill now would keep these
    assert got == list(range(1, 11)) + [13]
    rec.on_message("streams", raw("pbd/c/r/js", joint_state(14), T0 + 650_000_000))
    for _ in range(5):  # ticks flush what is pending (0.5 s = 5 ticks at 10 Hz)
        out = rec.on_tick()
    assert [m.seq for m in read_messages(p)][-1] == 14
    for _ in range(5):
        out = rec.on_tick()
    (name, stats), = out  # one stats message per second
    assert name == "stats" and stats.level == 1 and stats.streams[0].gaps == 2 and stats.streams[0].received == 12
    assert "2 missing" in stats.message
    write_summary(tmp_path / "summary.json", "master", {"result": "ok"})  # another section survives
    rec.close()
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["master"] == {"result": "ok"}
    r = s["recorder"]
    assert r["files"] == ["run.mcap"] and r["message_count"] == 12 and r["gaps"] == 2 and r["skipped"] == 1
    assert r["streams"]["pbd/c/r/js"]["bytes"] == sum(len(schemas.encode(joint_state(i))) for i in [*range(1, 11), 13, 14])
    meta = read_metadata(p)["pbd"]
    assert (meta["pipeline_yaml"], meta["git_rev"], meta["pipeline"]) == ("x: 1", "feed", "t")
    assert info(p)["complete"]


def test_recorder_rejects_bad_params(tmp_path):
    with pytest.raises(ValueError, match="flush_s"):
        NODE.make_logic({"flush_s": 2.0}, run={"run_dir": str(tmp_path)})
    with pytest.raises(ValueError, match="compression"):
        NODE.make_logic({"compression": "gzip"}, run={"run_dir": str(tmp_path)})


def test_recorder_params_are_documented():
    for name, p in NODE.param_fields.items():
        assert p.doc, name
    assert NODE.inputs["streams"].schema is None and NODE.inputs["streams"].source == "**"
    assert NODE.inputs["streams"].policy == "all"
    assert NODE.tick_hz >= 1.0 / NODE.param_fields["flush_s"].default


def test_recorder_restarted_on_its_run_dir_continues_the_run(tmp_path):
    run = {"run_dir": str(tmp_path), "pipeline": "t", "git_rev": "feed"}
    a = NODE.make_logic({}, run=run)
    for i in range(1, 21):
        a.on_message("streams", raw("pbd/c/r/js", joint_state(i), T0 + i * 1_000_000))
    a.close()
    b = NODE.make_logic({}, run=run)  # what the launcher's restart policy does: same run_dir
    for i in range(24, 31):  # 21 .. 23 went by while it was down
        b.on_message("streams", raw("pbd/c/r/js", joint_state(i), T0 + i * 1_000_000))
    b.close()
    assert [m.seq for m in read_messages(tmp_path / "run.mcap")] == list(range(1, 21)) + list(range(24, 31))
    r = json.loads((tmp_path / "summary.json").read_text())["recorder"]
    # summary.json covers the whole run (both recorders); this recorder's own figures apart
    assert r["files"] == r["run_files"] == ["run.mcap", "run_001.mcap"]
    assert r["message_count"] == 27 and r["gaps"] == 3
    assert r["this_recorder"]["files"] == ["run_001.mcap"] and r["this_recorder"]["message_count"] == 7
    assert [x["finished"] for x in r["recorders"]] == [True, True]
    assert b.stats_message().level == 1


def _disk_full(*args, **kw):
    raise OSError(28, "No space left on device")


@pytest.mark.parametrize("where", ["write", "flush", "close", "close-bug"])
def test_recorder_write_failure_is_fatal(tmp_path, monkeypatch, where):
    """Disk full while writing a message, flushing or finishing the file (or any failure to
    finish it): FatalError, so the process exits non-zero and the restart policy applies; never
    a handler error that the runtime logs and goes on from. (The e2e test below makes a real one.)"""
    from pbd.contract import FatalError

    rec = NODE.make_logic({}, run={"run_dir": str(tmp_path)})
    rec.on_message("streams", raw("pbd/c/r/js", joint_state(1), T0))
    if where == "close-bug":
        monkeypatch.setattr(rec.writer, "close", lambda: 1 / 0)
    else:
        monkeypatch.setattr(rec.writer, where, _disk_full)
    with pytest.raises(FatalError, match="No space left" if where != "close-bug" else "division"):
        if where == "write":
            rec.on_message("streams", raw("pbd/c/r/js", joint_state(2), T0 + 1))
        elif where == "flush":
            for _ in range(10):  # 1 s of ticks: the pending message is flushed
                rec.on_tick()
        else:
            rec.close()


def test_truth_exclusion_matches_the_cell_pipeline(tmp_path):
    """``exclude: ['sim_robot/truth/**']`` (the documented example, for the cell's sim) drops exactly the sim's
    ground-truth streams of the shipped cell pipeline, in the recorder and the rerun mirror alike."""
    from pbd.pipeline import load
    from pbd.rerun_mirror import NODE as MIRROR

    g = load(str(REPO / "pipelines" / "cell.yaml")).graph()
    keys = {o["key"] for n in g["nodes"].values() for o in n["outputs"].values()}
    truth = {o["key"] for name, o in g["nodes"]["sim_robot"]["outputs"].items() if name.startswith("truth/")}
    assert truth and truth < keys
    example = NODE.param_fields["exclude"].doc.split("e.g. ")[1].split(" ")[0]
    assert example == "['<node>/truth/**']"  # here the node is the cell's sim_robot
    rec = NODE.make_logic({"exclude": ["sim_robot/truth/**"]}, run={"run_dir": str(tmp_path)})
    try:
        assert {k for k in keys if not rec.writer.wants(k)} == truth
    finally:
        rec.writer.close()
    mirror = MIRROR.make_logic({"mode": "none", "exclude": ["sim_robot/truth/**"]})
    assert {k for k in keys if not mirror.filter(k)} == truth


def test_key_filter_relative_patterns_and_cache():
    f = mi.KeyFilter.for_cell(["sim_robot/**", "pbd/*/glove/imu"], ["sim_robot/truth/**"])
    assert f.include == ("pbd/*/sim_robot/**", "pbd/*/glove/imu") and f.exclude == ("pbd/*/sim_robot/truth/**",)
    assert f("pbd/cell/sim_robot/state") and f("pbd/other/glove/imu")
    assert not f("pbd/cell/sim_robot/truth/holes") and not f("pbd/cell/glove/liberty")
    assert mi.KeyFilter()("pbd/a/b/c") and mi.cell_pattern("**") == "**"
    with pytest.raises(TypeError):
        mi.KeyFilter("**")  # a string is not a list of patterns


def test_resolve_run_dir_never_reuses_a_run_it_was_not_given(tmp_path, monkeypatch):
    from pbd.recorder import RUN_DIR_ENV, resolve_run_dir, utc_stamp

    monkeypatch.delenv(RUN_DIR_ENV, raising=False)
    t = 1_700_000_000_123_000_000  # 2023-11-14 22:13:20 UTC
    assert utc_stamp(t) == "20231114T221320Z"
    a = resolve_run_dir("", "cell", root=tmp_path, wall_ns=t)
    assert a == tmp_path / "cell" / "20231114T221320Z" and a.is_dir() and a.is_absolute()
    (a / "run.mcap").write_bytes(b"x")
    b = resolve_run_dir("", "cell", root=tmp_path, wall_ns=t)  # same second: a new folder
    c = resolve_run_dir("", "cell", root=tmp_path, wall_ns=t)  # even while b is still empty
    assert (b.name, c.name) == ("20231114T221320Z-1", "20231114T221320Z-2")
    d = resolve_run_dir("", "cell", root=tmp_path, wall_ns=t, create=False)  # a name only
    assert d.name == "20231114T221320Z-3" and not d.exists()
    assert resolve_run_dir(str(a), "cell") == a  # given: used as it is (a restarted sink finds its run)
    monkeypatch.setenv(RUN_DIR_ENV, str(b))
    assert resolve_run_dir("", "cell", root=tmp_path) == b
    monkeypatch.chdir(tmp_path)
    assert resolve_run_dir("rel/run", "cell") == tmp_path / "rel" / "run"


def test_git_revision(tmp_path):
    from pbd.recorder import git_revision

    rev = git_revision(REPO)
    sha = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    assert rev == (sha + ("-dirty" if dirty else "") if sha else "unknown")  # a checkout without git: unknown
    assert git_revision(tmp_path) == "unknown"  # not a repository


def test_bench_writer_reports_its_figures():
    """The figures only (speed is measured by `pbd bench recorder`, never asserted here)."""
    r = bench_writer(seconds=0.5)
    assert r["required_mb_per_s"] == pytest.approx(61, rel=0.1)  # 30 Hz x (814 KB depth + 1.2 MB cloud) + small
    assert r["recorder_mb_per_s"] > 0 and r["msgs_per_s"] > 0
    assert 0.2 < r["file_ratio"] < 1.0  # depth-like data compresses, but not to nothing


# ---------------------------------------------------------------- end to end, on a router

def spawn_recorder(router, tmp_path, cell, preexec_fn=None, **params):
    cfg = {"type": "recorder", "name": "recorder", "cell": cell,
           "params": params, "run": {"run_dir": str(tmp_path), "pipeline": "e2e", "git_rev": "e2e"}}
    env = dict(os.environ, PBD_NODE_CONFIG=json.dumps(cfg), PBD_ROUTER=router.endpoint,
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", "pbd.engine"], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, preexec_fn=preexec_fn)


def wait_running(session, cell, proc, timeout=15.0):
    """Block until the recorder publishes diagnostics (its subscriptions are then in place)."""
    got = []
    sub = session.declare_subscriber(bus.key(cell, "recorder", "diagnostics"), lambda s: got.append(1))
    t = time.monotonic()
    try:
        while not got:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() - t < timeout, "recorder did not come up"
            time.sleep(0.02)
    finally:
        sub.undeclare()


class ReceivedCount:
    """What the recorder's runtime says arrived on its input (its diagnostics, once a second)."""

    def __init__(self, session, cell):
        self.n = -1
        self._sub = session.declare_subscriber(bus.key(cell, "recorder", "diagnostics"), self._on)

    def _on(self, sample):
        d = schemas.decode(sample.payload.to_bytes())
        self.n = max([self.n] + [s.received for s in d.streams if s.name == "streams"])

    def wait_for(self, n, proc, timeout=15.0):
        t = time.monotonic()
        while self.n < n:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() - t < timeout, f"recorder saw {self.n} of {n} messages"
            time.sleep(0.02)
        self._sub.undeclare()


def publish_for(session, cell, seconds, hz=100.0, first=1, stop=None):
    """JointState on one key and Log on another, with attachments as NodeRunner.publish makes
    them, sequence numbers from ``first``; returns [(key, seq, wall time of the put)]. Ends early
    when the threading.Event ``stop`` is set."""
    pubs = {s: session.declare_publisher(bus.key(cell, "src", s)) for s in ("joint_states", "log")}
    sent = []
    t0 = time.monotonic() - (first - 1) / hz
    i = first - 1
    while time.monotonic() - t0 < seconds and not (stop is not None and stop.is_set()):
        i += 1
        m = joint_state(i)
        pubs["joint_states"].put(schemas.encode(m), attachment=bus.pack_attachment("pbd.JointState/1", i, m.header.stamp_ns))
        sent.append((bus.key(cell, "src", "joint_states"), i, time.time()))
        if i % 10 == 0:
            lm = Log(header=Header(stamp_ns=m.header.stamp_ns, seq=i // 10), node="src", text=f"tick {i}")
            pubs["log"].put(schemas.encode(lm), attachment=bus.pack_attachment("pbd.Log/1", i // 10, lm.header.stamp_ns))
            sent.append((bus.key(cell, "src", "log"), i // 10, time.time()))
        time.sleep(max(0.0, t0 + i / hz - time.monotonic()))
    for p in pubs.values():
        p.undeclare()
    return sent


@pytest.fixture
def router():
    r = bus.Router()
    yield r
    r.close()


def test_e2e_sigkill_keeps_everything_flushed_before_it(router, tmp_path):
    """The open chunk is flushed every flush_s while messages arrive: what was on disk before a kill -9 is
    still readable after it. (How much a kill loses depends on how far the machine let the recorder lag, so
    the test waits for the flush on disk instead of assuming it happened within a wall-clock bound.)"""
    cell = "e2ekill"
    proc = spawn_recorder(router, tmp_path, cell, flush_s=0.5)
    session = bus.open_client(router.endpoint)
    p = tmp_path / "run.mcap"

    def on_disk():
        try:
            return {(m.key, m.seq) for m in read_messages([p])}
        except (FileNotFoundError, ValueError):
            return set()

    try:
        wait_running(session, cell, proc)
        sent = publish_for(session, cell, 1.0)
        old = [(k, s) for k, s, _ in sent]
        # flushed while the run goes on (more messages keep coming): a liveness bound, not a speed figure
        stop = threading.Event()
        first = max(s for k, s, _ in sent if k.endswith("joint_states")) + 1
        more = threading.Thread(target=publish_for, args=(session, cell, 60.0),
                                kwargs={"first": first, "stop": stop}, daemon=True)
        more.start()
        assert wait_until(lambda: set(old) <= on_disk(), 30), "the first second never reached the disk"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        stop.set()
        more.join(10)
    finally:
        session.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not info(p)["complete"]  # no summary: it really died mid-run
    got = {(m.key, m.seq): m for m in read_messages(p)}
    assert len(old) > 50
    missing = [ks for ks in old if ks not in got]
    assert not missing, f"{len(missing)} messages flushed before the kill are missing: {missing[:5]}"
    assert all(k.startswith(f"pbd/{cell}/src/") for k, _ in got)  # its own diagnostics never loop back
    m = got[(bus.key(cell, "src", "joint_states"), 5)]
    assert m.schema_name == "pbd.JointState/1" and m.publish_time_ns == joint_state(5).header.stamp_ns
    assert schemas.decode(m.payload).position[0] == pytest.approx(5.0)
    assert read_metadata(p)["pbd"]["git_rev"] == "e2e"
    assert not (tmp_path / "summary.json").exists()


def test_e2e_sigterm_finishes_file_and_summary(router, tmp_path):
    cell = "e2eterm"
    proc = spawn_recorder(router, tmp_path, cell)
    session = bus.open_client(router.endpoint)
    try:
        wait_running(session, cell, proc)
        arrived = ReceivedCount(session, cell)
        sent = publish_for(session, cell, 0.8)
        # every message is in the recorder's queue (not necessarily written): from here the stop
        # must lose nothing, the runtime hands what is queued on a never-drop input to the logic
        arrived.wait_for(len(sent), proc)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        session.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    p = tmp_path / "run.mcap"
    d = info(p)
    assert d["complete"]
    assert sorted((m.key, m.seq) for m in read_messages(p)) == sorted((k, s) for k, s, _ in sent)
    s = json.loads((tmp_path / "summary.json").read_text())["recorder"]
    assert s["message_count"] == len(sent) and s["gaps"] == 0
    assert s["streams"][bus.key(cell, "src", "joint_states")]["count"] == sum(1 for k, _, _ in sent if k.endswith("joint_states"))


def _small_disk(limit_bytes):
    """preexec_fn: files of the child may not grow past ``limit_bytes`` (writes fail with EFBIG,
    like a full disk, instead of SIGXFSZ killing it)."""
    import resource

    def f():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return f


def test_e2e_write_failure_exits_non_zero(router, tmp_path):
    cell = "e2efull"
    proc = spawn_recorder(router, tmp_path, cell, preexec_fn=_small_disk(64_000), flush_s=0.1)
    session = bus.open_client(router.endpoint)
    try:
        wait_running(session, cell, proc)
        pub = session.declare_publisher(bus.key(cell, "src", "joint_states"))
        t, i = time.monotonic(), 0
        while proc.poll() is None:  # ~200 B a message: 64 kB is full within a few hundred
            assert time.monotonic() - t < 120.0, "the recorder kept running on a full disk"  # liveness only
            i += 1
            m = joint_state(i)
            pub.put(schemas.encode(m), attachment=bus.pack_attachment("pbd.JointState/1", i, m.header.stamp_ns))
            time.sleep(0.001)
        err = proc.stderr.read().decode()
    finally:
        session.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode != 0
    assert "fatal: recorder: cannot" in err and "File too large" in err
    got = [m.seq for m in read_messages(tmp_path / "run.mcap")]  # what was flushed stays readable
    assert got and got == list(range(1, len(got) + 1))
