"""Replay: regression through a node's logic, republishing with timing, recorded nodes standing in."""

import signal
import subprocess
import sys
import threading
import time


import schemas
from pbd import bus
from pbd.mcap_io import read_messages
from pbd.replay import Replayer, run_through
from tests.e2e import ROOT, Launch, client, wait_until

FIXTURE = ROOT / "tests" / "fixtures" / "smoke.mcap"


def test_fixture_through_transform_and_source_reproduces_recorded_outputs():
    for node in ("transform", "source"):
        rep = run_through(str(FIXTURE), node)
        assert rep.ok, rep.text()
        assert rep.compared >= 50


def test_through_detects_a_changed_node():
    rep = run_through(str(FIXTURE), "transform", params={"yaw": 0.31})
    assert not rep.ok and rep.compared >= 50
    assert any("pose.position" in d or "pose.orientation" in d for d in rep.diffs)
    r = subprocess.run([sys.executable, "-m", "pbd.cli", "replay", str(FIXTURE), "--through", "ghost"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "node 'ghost' is not in the recorded pipeline" in r.stderr
    r = subprocess.run([sys.executable, "-m", "pbd.cli", "replay", str(FIXTURE), "--through", "transform"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and "match" in r.stdout


def test_replayer_keeps_timing_seq_and_remaps_the_cell():
    router = bus.Router()
    s = bus.open_client(router.endpoint)
    got = []
    sub = s.declare_subscriber("pbd/other/**", lambda smp: got.append(
        (time.monotonic(), str(smp.key_expr), bus.unpack_attachment(smp.attachment.to_bytes()))))
    try:
        r = Replayer(s, str(FIXTURE), topics=["pbd/*/source/pose"], rate=4.0, cell="other", start_s=0.5, end_s=2.5)
        t0 = time.monotonic()
        r.run()
        assert wait_until(lambda: len(got) >= r.published)
        recorded = [m for m in read_messages(str(FIXTURE)) if m.key.endswith("source/pose")]
        t_first = next(iter(read_messages(str(FIXTURE)))).log_time_ns
        lo = t_first + int(0.5e9)
        window = [m for m in recorded if lo <= m.log_time_ns <= t_first + 2.5e9]
        assert len(got) == len(window) == r.published
        assert {k for _, k, _ in got} == {"pbd/other/source/pose"}
        assert [a[1] for _, _, a in got] == [m.seq for m in window]  # original sequence numbers
        assert [a[2] for _, _, a in got] == [m.publish_time_ns for m in window]  # original sim stamps
        # timing at 4x: no message before its due time (log time / 4 after the start); a slow machine can
        # only be late, so this holds anywhere, and the schedule spans ~0.5 s of wall time
        early = [(t - t0) - (m.log_time_ns - lo) / 4e9 for (t, _, _), m in zip(got, window)]
        assert min(early) >= -1e-3, min(early)
        assert (window[-1].log_time_ns - lo) / 4e9 > 0.4
        got.clear()

        class NoWait(threading.Event):
            def wait(self, timeout=None):
                raise AssertionError(f"max_rate replay waited {timeout} s")

        fast = Replayer(s, str(FIXTURE), max_rate=True, cell="other")
        fast._stop = NoWait()
        fast.run()
        assert wait_until(lambda: len(got) >= fast.published)
        assert fast.published == len(got) == sum(1 for _ in read_messages(str(FIXTURE)))
    finally:
        sub.undeclare()
        s.close()
        router.close()


def test_launch_with_recorded_source_standing_in():
    """--replay --replace source: the live transform consumes the recorded source and reproduces its outputs."""
    recorded = {schemas.decode(m.payload).header.stamp_ns: schemas.decode(m.payload)
                for m in read_messages(str(FIXTURE)) if m.key.endswith("transform/pose")}
    with Launch(ROOT / "pipelines" / "smoke.yaml", "--replay", FIXTURE, "--replace", "source", "--no-record",
                "--rerun", "none") as la:
        s = client(la.endpoint)
        got = []
        sub = s.declare_subscriber("pbd/smoke/transform/pose", lambda smp: got.append(schemas.decode(smp.payload.to_bytes())))
        la.wait_alive(["transform"])
        la.wait_for(r"replaying .* for source")
        deadline = time.monotonic() + 15
        while len(got) < 20 and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
        s.close()
        assert "started source" not in la.text()
        la.signal(signal.SIGINT)
        assert la.wait(20) == 0
    assert len(got) >= 20
    for m in got:
        ref = recorded.get(m.header.stamp_ns)
        assert ref is not None
        assert schemas.fields_equal(ref, m, atol=1e-9) == []


def test_info_and_rerun_cli(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pbd.cli", "info", str(FIXTURE)], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and "pbd/smoke/transform/pose" in r.stdout and "pbd.PoseStamped/1" in r.stdout
    out = tmp_path / "x.rrd"
    r = subprocess.run([sys.executable, "-m", "pbd.cli", "rerun", str(FIXTURE), "-o", str(out)], capture_output=True,
                       text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert out.stat().st_size > 1000
