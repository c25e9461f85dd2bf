"""End to end: real pipelines launched as real processes over a real Zenoh router on loopback."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time


import schemas
from tests.e2e import ROOT, Launch, alive, client, wait_until

PIPE = """
name: e2e
cell: {cell}
nodes:
  source:
    type: "smoke:SOURCE"
    params: {{tick_hz: 50.0}}
    restart: on-failure
    max_restarts: 3
    backoff_s: 0.2
  transform:
    type: "smoke:TRANSFORM"
    inputs: {{pose: source/pose}}
"""


def _write(tmp_path, text, name="p.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_sigkill_node_is_restarted_on_failure(tmp_path):
    p = _write(tmp_path, PIPE.format(cell="e2e_restart"))
    with Launch(p, "--no-record") as la:
        la.wait_alive(["source", "transform"])
        pid = la.pids()["source"]
        os.kill(pid, signal.SIGKILL)
        la.wait_for(r"source failed \(killed by SIGKILL\); restart 1/3 in 0.20 s")
        n0 = len(la.lines)
        la.wait_for(r"\[pbd\] started source .* pid (\d+)", start=n0)
        la.wait_for(r"\[pbd\] source is alive", start=n0)
        assert la.pids()["source"] != pid
        # data flows again through the restarted source
        s = client(la.endpoint)
        got = []
        sub = s.declare_subscriber("pbd/e2e_restart/transform/pose", lambda smp: got.append(1))
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
        s.close()
        assert got
        la.signal(signal.SIGINT)
        assert la.wait() == 0


def test_ctrl_c_leaves_no_process_behind(tmp_path):
    p = _write(tmp_path, PIPE.format(cell="e2e_ctrlc"))
    with Launch(p, "--no-record") as la:
        la.wait_alive(["source", "transform"])
        kids = la.descendants()
        assert len(kids) >= 2
        la.signal(signal.SIGINT)
        assert la.wait(30) == 0  # a liveness bound; the launcher's own stop budget is 2 s per stage
        assert wait_until(lambda: not [k for k in kids if alive(k)], 10), [k for k in kids if alive(k)]


def test_children_die_with_a_killed_launcher(tmp_path):
    p = _write(tmp_path, PIPE.format(cell="e2e_orphan"))
    with Launch(p, "--no-record") as la:
        la.wait_alive(["source", "transform"])
        kids = la.descendants()
        la.proc.send_signal(signal.SIGKILL)
        la.proc.wait(5)
        deadline = time.monotonic() + 5
        while [k for k in kids if alive(k)] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert [k for k in kids if alive(k)] == []


def test_required_node_failure_exits_nonzero(tmp_path):
    p = _write(tmp_path, """
        name: e2e
        cell: e2e_fail
        nodes:
          crasher:
            type: "tests.e2e_nodes:CRASHER"
            params: {fail_after: 3}
            restart: on-failure
            max_restarts: 2
            backoff_s: 0.1
    """)
    with Launch(p, "--no-record") as la:
        code = la.wait(60)
        assert code == 1, la.text()
        assert la.count(r"crasher failed \(exit code 1\); restart \d/2") == 2
        assert "giving up" in la.text()
        assert "pipeline failed: required node crasher failed" in la.text()


def test_duration_stops_cleanly(tmp_path):
    p = _write(tmp_path, PIPE.format(cell="e2e_dur"))
    with Launch(p, "--no-record", "--duration", "2") as la:
        assert la.wait(30) == 0
        assert "stopped: duration 2 s elapsed" in la.text()


def test_malformed_pipeline_is_refused_with_file_node_key(tmp_path):
    p = _write(tmp_path, """
        name: e2e
        nodes:
          source: {type: "smoke:SOURCE", params: {tick_hz: "x"}}
          transform: {type: "smoke:TRANSFORM", inputs: {pose: ghost/pose}}
    """)
    r = subprocess.run([sys.executable, "-m", "pbd.cli", "launch", str(p)], capture_output=True, text=True, cwd=ROOT,
                       timeout=60)
    assert r.returncode == 2
    assert f"{p}: node 'source': key 'params.tick_hz': expected float, got str" in r.stderr
    assert f"{p}: node 'transform': key 'inputs.pose': dangling input 'ghost/pose'" in r.stderr


def test_garbage_on_every_input_is_rejected_and_counted(tmp_path):
    """Garbage published on every input key of a running pipeline: every typed
    input rejects and counts it, and every node stays alive."""
    p = ROOT / "pipelines" / "smoke.yaml"
    out = tmp_path / "run"
    with Launch(p, "--record", out, "--rerun", "none", "--set", "source.tick_hz=20") as la:
        la.wait_alive(["source", "transform", "recorder"])
        g = json.loads(subprocess.run([sys.executable, "-m", "pbd.cli", "graph", str(p), "--json"], cwd=ROOT,
                                      capture_output=True, text=True).stdout)
        s = client(la.endpoint)
        diags = {}
        sub = s.declare_subscriber("pbd/smoke/*/diagnostics",
                                   lambda smp: diags.__setitem__(str(smp.key_expr).split("/")[2],
                                                                 schemas.decode(smp.payload.to_bytes())))
        keys = set()
        for n in g["nodes"].values():
            for i in n["inputs"].values():
                keys.add(i["key"].replace("**", "garbage/stream"))
        garbage = [b"", b"\x00", b"\xc1" * 40, os.urandom(64), b"\x81\xa2_t\xa9pbd.Nope/1",
                   schemas.encode(schemas.Log(text="right codec, wrong type"))]
        for _ in range(5):
            for k in keys:
                for gb in garbage:
                    s.put(k, gb)
            time.sleep(0.1)
        time.sleep(2.5)
        sub.undeclare()
        tokens = {str(r.ok.key_expr).split("/")[2] for r in s.liveliness().get("pbd/smoke/*/alive", timeout=2.0) if r.ok}
        s.close()
        assert {"source", "transform", "recorder"} <= tokens
        for name, pid in la.pids().items():
            assert alive(pid), f"{name} died"
        tr = {x.name: x for x in diags["transform"].streams if x.direction == "in"}
        assert tr["pose"].rejected >= 5 * len(garbage)
        la.signal(signal.SIGINT)
        assert la.wait(20) == 0


def test_required_node_killed_on_stop_fails_the_run(tmp_path):
    p = _write(tmp_path, """
        name: e2e
        cell: e2e_stubborn
        nodes:
          stubborn: {type: "tests.e2e_nodes:STUBBORN", stop_timeout_s: 0.5}
    """)
    with Launch(p, "--no-record", "--duration", "1") as la:
        assert la.wait(30) == 1, la.text()
        assert "stubborn did not stop within 0.5 s: SIGKILL" in la.text()
        assert "required node stubborn had to be killed on stop" in la.text()


def test_replay_without_replace_is_refused():
    r = subprocess.run([sys.executable, "-m", "pbd.cli", "launch", "pipelines/smoke.yaml", "--replay",
                        "tests/fixtures/smoke.mcap"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "--replay RUN.mcap and --replace N1,N2 go together" in r.stderr


def _count(path, key) -> int:
    """Messages on ``key`` flushed to the (possibly still growing) MCAP file ``path`` so far."""
    from pbd.mcap_io import read_messages

    try:
        return sum(1 for m in read_messages([path]) if m.key == key)  # that file alone, not the whole run
    except (FileNotFoundError, ValueError):
        return 0


def test_a_restarted_recorder_continues_the_run(tmp_path):
    """SIGKILL of the recorder under on-failure: the restarted one writes the next part, nothing is wiped."""
    from pbd.mcap_io import info, read_messages, run_files

    out = tmp_path / "run"
    with Launch(ROOT / "pipelines" / "smoke.yaml", "--record", out, "--rerun", "none") as la:
        la.wait_alive(["source", "transform", "recorder"])
        key = "pbd/smoke/transform/pose"
        first = out / "run.mcap"
        # conditions, not sleeps: the first part holds 20 flushed poses before the kill, the second 20 after
        assert wait_until(lambda: _count(first, key) >= 20, 60), la.text()
        os.kill(la.pids()["recorder"], signal.SIGKILL)
        la.wait_for(r"recorder failed \(killed by SIGKILL\); restart 1/")
        n0 = len(la.lines)
        la.wait_for(r"\[pbd\] recorder is alive", start=n0)
        assert wait_until(lambda: _count(out / "run_001.mcap", key) >= 20, 60), la.text()
        la.signal(signal.SIGINT)
        assert la.wait(30) == 0, la.text()
    files = run_files(out / "run.mcap")
    assert [f.name for f in files] == ["run.mcap", "run_001.mcap"]
    seqs = [[m.seq for m in read_messages([f]) if m.key == key] for f in files]
    # the first part survived whole: its poses are consecutive (no gap up to the kill); the second continues
    assert len(seqs[0]) >= 20 and seqs[0] == list(range(seqs[0][0], seqs[0][0] + len(seqs[0])))
    assert len(seqs[1]) >= 20 and seqs[1][0] > seqs[0][-1]
    d = info(out / "run.mcap")
    assert d["streams"][key]["count"] == len(seqs[0]) + len(seqs[1])


def test_a_sink_of_any_name_starts_first_stops_last_and_gets_only_its_run_context(tmp_path, monkeypatch):
    """The launcher knows no node type: a spec that declares itself a sink (here named "tap", reading one stream)
    starts, and is alive, before any producer, and is stopped after every producer has exited; it gets the run
    context items its spec lists (and the value of its switch), a node that lists none gets none."""
    import io

    from pbd.launcher import Launcher
    from pbd.pipeline import load

    p = _write(tmp_path, """
        name: e2e
        cell: e2e_tap
        nodes:
          source: {type: "smoke:SOURCE", params: {tick_hz: 50.0}}
          listener: {type: "tests.e2e_nodes:TAP"}
    """)
    out = io.StringIO()
    la = Launcher(load(str(p)), record_dir=str(tmp_path / "run"), switches={"tap": "loud"}, out=out)
    assert la.node_config("listener")["run"] == {"run_dir": str(tmp_path / "run"), "pipeline": "e2e",
                                                 "switch": "loud"}
    assert la.node_config("source")["run"] == {}
    events = []
    spawn, kill = la._spawn, la._kill
    monkeypatch.setattr(la, "_spawn", lambda c: (events.append(("spawn", c.cfg.name, set(la.alive))), spawn(c)))

    def on_kill(c, sig=signal.SIGKILL):
        if sig == signal.SIGTERM:
            others = [o for o in la.children.values() if o is not c and o.proc is not None]
            events.append(("term", c.cfg.name, {o.cfg.name for o in others if o.proc.poll() is None}))
        kill(c, sig)

    monkeypatch.setattr(la, "_kill", on_kill)
    try:
        la.start()
        assert la.wait_alive(60.0)
    finally:
        la.stop()
    assert events[:2] == [("spawn", "listener", set()), ("spawn", "source", {"listener"})], events
    assert events[2:] == [("term", "source", {"listener"}), ("term", "listener", set())], events
    log = out.getvalue()
    assert f"'run_dir': '{tmp_path / 'run'}', 'pipeline': 'e2e', 'pipeline_yaml': '', 'git_rev': ''" in log, log
    assert "'switch': 'loud'" in log
    # switched off: left out of the run
    off = Launcher(load(str(p)), record_dir=str(tmp_path / "run"), switches={"tap": None}, quiet=True)
    assert list(off.children) == ["source"]
