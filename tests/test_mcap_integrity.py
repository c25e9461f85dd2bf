"""Damaged, cut and killed recordings (issue 10, items 5, 6, 8, 10): readers check CRCs and say where a
file is damaged, a cut part is finalised so the standard mcap reader reads it in its default mode,
``pbd info --validate`` checks payloads against their embedded schemas, and the CLI answers in one line.
Corrupt files are produced here from freshly written ones, never committed."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader

import schemas
from pbd.mcap_check import McapDamaged, recover, validate_payloads, verify
from pbd.mcap_io import McapRunWriter, info, read_messages
from pbd.recorder import finalize_run
from schemas import Header, JointState, PointCloud
from tests.e2e import ROOT

T0 = 1_700_000_000_000_000_000
FIX = Path(__file__).resolve().parent / "fixtures"


def write_run(path: Path, n: int = 300, compression: str = "lz4", close: bool = True, flush_every: int = 50):
    w = McapRunWriter(path, {"pipeline": "t", "pipeline_yaml": "name: t\nnodes: {}\n"}, compression=compression,
                      chunk_size=4096)
    rng = np.random.default_rng(0)
    for i in range(1, n + 1):
        js = JointState(header=Header(stamp_ns=i * 1000, seq=i), name=["a", "b"], position=rng.random(2),
                        velocity=np.zeros(2), effort=np.zeros(2))
        w.write("pbd/c/s/js", "pbd.JointState/1", schemas.encode(js), i, js.header.stamp_ns, T0 + i * 1000)
        pc = PointCloud(header=Header(stamp_ns=i * 1000, seq=i), points=rng.random((20, 3)).astype(np.float32))
        w.write("pbd/c/cam/points", "pbd.PointCloud/1", schemas.encode(pc), i, pc.header.stamp_ns, T0 + i * 1000 + 1)
        if i % flush_every == 0:
            w.flush()
    if close:
        w.close()
    return w


def cli(*args, cwd=None):
    r = subprocess.run([sys.executable, "-m", "pbd.cli", *map(str, args)], capture_output=True, text=True,
                       cwd=cwd or ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, timeout=120)
    return r.returncode, r.stdout, r.stderr


def _flip(src: Path, dst: Path, frac: float):
    b = bytearray(src.read_bytes())
    b[int(len(b) * frac)] ^= 0xFF
    dst.write_bytes(b)


@pytest.mark.parametrize("frac", [0.3, 0.6, 0.9])
def test_a_flipped_byte_is_found_and_located(tmp_path, frac):
    write_run(tmp_path / "run.mcap")
    bad = tmp_path / "bad.mcap"
    _flip(tmp_path / "run.mcap", bad, frac)
    rep = verify(bad)
    assert rep["problems"] and any("byte" in p for p in rep["problems"])
    with pytest.raises(McapDamaged, match="damaged"):
        info(bad)
    rc, out, err = cli("info", bad)
    assert rc == 1 and err.count("\n") == 1 and "damaged" in err and "Traceback" not in err


def test_the_fixture_flip_at_60_percent_no_longer_reports_a_huge_duration(tmp_path):
    bad = tmp_path / "smoke.mcap"
    _flip(FIX / "smoke.mcap", bad, 0.6)
    rc, out, err = cli("info", bad)
    assert rc == 1 and "message index" in err and "14852421619" not in out


def test_an_lz4_damaged_chunk_is_one_line_in_every_reader(tmp_path):
    p = tmp_path / "run.mcap"
    write_run(p, compression="lz4")
    raw = bytearray(p.read_bytes())
    # scramble the compressed bytes of one chunk in the middle of the file (framing intact)
    from pbd.mcap_check import _records
    with open(p, "rb") as f:
        chunks = [(off, r) for off, r in _records(f, len(raw)) if type(r).__name__ == "Chunk"]
    off, ch = chunks[len(chunks) // 2]
    start = off + 9 + 8 + 8 + 8 + 4 + 4 + len(ch.compression) + 8 + 10
    raw[start:start + 40] = bytes(40)
    bad = tmp_path / "lz4bad.mcap"
    bad.write_bytes(raw)
    with pytest.raises(McapDamaged, match=f"chunk at byte {off}"):
        list(read_messages(bad))
    for args in (("info", bad), ("replay", bad, "--through", "x"), ("rerun", bad, "-o", tmp_path / "x.rrd")):
        rc, out, err = cli(*args)
        assert rc != 0 and "Traceback" not in err and f"chunk at byte {off}" in err, (args, err)


def test_killed_part_is_finalised_for_the_standard_reader(tmp_path):
    p = tmp_path / "run.mcap"
    w = write_run(p, close=False)
    cut = p.read_bytes()  # what a SIGKILL leaves: the flushed chunks, no summary
    w.close()
    p.write_bytes(cut)
    with open(p, "rb") as f:  # the standard reader in its default mode cannot read it as it is
        with pytest.raises(Exception):
            list(make_reader(f).iter_messages())
    kept = [(m.key, m.seq) for m in read_messages(p)]
    r = finalize_run(tmp_path)  # what the launcher does when the run stops
    assert r["recovered"][0]["messages"] == len(kept) > 0
    with open(p, "rb") as f:
        got = [(c.topic, m.sequence) for _, c, m in make_reader(f).iter_messages()]
    assert sorted(got) == sorted(kept)
    with open(p, "rb") as f:
        assert sum(1 for _ in NonSeekingReader(f).iter_messages()) == len(kept)
    assert verify(p, deep=True)["problems"] == []
    s = json.loads((tmp_path / "summary.json").read_text())["recorder"]
    assert s["message_count"] == len(kept) and s["unfinished"] == ["run.mcap"] and s["recovered"]


def test_pbd_recover_cli_on_a_truncated_file(tmp_path):
    write_run(tmp_path / "run.mcap")
    b = (tmp_path / "run.mcap").read_bytes()
    t = tmp_path / "half.mcap"
    t.write_bytes(b[: len(b) // 2])
    rc, out, err = cli("recover", t)
    assert rc == 0 and "summary and indexes written" in out and "cut at byte" in out
    with open(t, "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) > 0
    rc, out, err = cli("recover", tmp_path / "nope.mcap")
    assert rc == 1 and "no such file" in err


def test_restarted_writer_finalises_its_predecessors_part(tmp_path):
    p = tmp_path / "run.mcap"
    w = write_run(p, close=False)
    cut = p.read_bytes()
    w.close()
    p.write_bytes(cut)
    w2 = write_run(p, n=10)  # the restarted recorder continues as run_001.mcap
    assert w2.recovered and w2.recovered[0]["messages"] > 0
    for part in (p, tmp_path / "run_001.mcap"):
        with open(part, "rb") as f:
            assert sum(1 for _ in make_reader(f).iter_messages()) > 0


def test_info_validate_checks_every_payload_against_its_schema(tmp_path):
    p = tmp_path / "run.mcap"
    write_run(p, n=20)
    v = validate_payloads(p)
    assert v["checked"] == 40 and v["invalid"] == 0
    rc, out, err = cli("info", p, "--validate")
    assert rc == 0 and "40 payloads checked against their schemas, 0 invalid" in out
    # a payload that decodes as msgpack but breaks its schema: an array's data as text
    w = McapRunWriter(tmp_path / "b" / "run.mcap", {"pipeline": "t"}, compression="none")
    body = msgpack.unpackb(schemas.encode(JointState(name=["a"], position=np.zeros(1), velocity=np.zeros(1),
                                                     effort=np.zeros(1))))
    body["position"]["b"] = "AAAAAAAAAAA="
    w.write("pbd/c/s/js", "pbd.JointState/1", msgpack.packb(body), 1, 0, T0)
    w.close()
    rc, out, err = cli("info", tmp_path / "b" / "run.mcap", "--validate")
    assert rc == 1 and "1 invalid" in out and "position/b" in out and "msgpack bin" in out


def test_cli_errors_are_one_line(tmp_path):
    (tmp_path / "junk.mcap").write_bytes(b"hello, not an mcap")
    rc, out, err = cli("info", tmp_path / "junk.mcap")
    assert rc == 1 and err.strip() == f"pbd info: {tmp_path / 'junk.mcap'}: not an MCAP file (bad magic at byte 0)"
    rc, out, err = cli("info", tmp_path / "missing.mcap")
    assert rc == 1 and err.strip().endswith("missing.mcap: no such file")
    rc, out, err = cli("check", ROOT / "pipelines/smoke.yaml", "--set", "source.tick_hz=[1")
    assert rc == 2 and "not valid YAML" in err and "Traceback" not in err


def test_replay_through_fails_when_the_recording_ends_early(tmp_path):
    from pbd.replay import run_through

    b = (FIX / "smoke.mcap").read_bytes()
    cut = tmp_path / "half.mcap"
    cut.write_bytes(b[: len(b) // 2])
    rep = run_through(str(cut), "transform")
    assert rep.compared > 0 and not rep.diffs and not rep.ok  # what matched is no proof of the whole run
    assert any("ends early" in p for p in rep.problems)
    rc, out, err = cli("replay", cut, "--through", "transform")
    assert rc == 1 and "FAILED, the recording is incomplete" in out


def test_replay_through_fails_when_recorded_outputs_are_missing(tmp_path):
    from pbd.mcap_io import read_metadata
    from pbd.replay import run_through

    meta = read_metadata(FIX / "smoke.mcap")["pbd"]
    w = McapRunWriter(tmp_path / "run.mcap", meta, compression="none")
    for m in read_messages(FIX / "smoke.mcap"):
        if m.key.endswith("transform/pose") and m.seq in (10, 11, 12):
            continue  # the recorder never got these
        w.write(m.key, m.schema_name, m.payload, m.seq, m.publish_time_ns, m.log_time_ns)
    w.close()
    rep = run_through(str(tmp_path / "run.mcap"), "transform")
    assert not rep.ok and any("3 of the node's outputs are missing" in p for p in rep.problems), rep.text()


def test_every_flipped_byte_of_a_fresh_recording_is_found_and_no_reader_crashes(tmp_path):
    """pbd writes a data-section CRC and the summary CRC: a flip anywhere past the magic is found. And
    whatever the damage, readers answer McapDamaged (or read a cut file up to the cut), never crash."""
    import random

    write_run(tmp_path / "run.mcap", n=60)
    b = (tmp_path / "run.mcap").read_bytes()
    rng = random.Random(3)
    f = tmp_path / "f.mcap"
    missed, crashes = [], []
    for i in list(range(8, len(b), max(1, len(b) // 300))) + [len(b) - 30, len(b) - 9]:
        bb = bytearray(b)
        bb[i] ^= 1 << rng.randrange(8)
        f.write_bytes(bb)
        if not verify(f)["problems"]:
            missed.append(i)
        for fn in (info, lambda p: list(read_messages(p))):
            try:
                fn(f)
            except McapDamaged:
                pass
            except Exception as e:  # noqa: BLE001 -- a finding
                crashes.append((i, type(e).__name__, str(e)[:80]))
    for cut in range(0, len(b), max(1, len(b) // 60)):  # truncated anywhere: read up to the cut, or refused
        f.write_bytes(b[:cut])
        try:
            list(read_messages(f))
            info(f)
        except McapDamaged:
            pass
        except Exception as e:  # noqa: BLE001
            crashes.append((f"cut {cut}", type(e).__name__, str(e)[:80]))
    assert not missed and not crashes, (missed[:10], crashes[:10])
