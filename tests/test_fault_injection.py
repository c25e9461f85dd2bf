"""Fault injection (issue 10): SIGKILL each node of pipelines/cell.yaml in turn while recording, then check
that the launcher restarts it per its policy, that no consumer is silent afterwards, that every MCAP part
of the run reads with the standard mcap reader in its default mode, and that summary.json accounts for
the losses. The figures per kill (time to restart, messages lost by the recorder's accounting) are
printed and written to <run>/fault_injection.json (run with -s to see them)."""

import json
import os
import signal
import threading
import time

import pytest
from mcap.reader import make_reader

import schemas
from pbd.mcap_io import read_messages
from pbd.seqacct import SeqTracker
from tests.e2e import ROOT, Launch, client

pytestmark = pytest.mark.slow

NODES = ["sim_robot", "depth_camera", "recorder", "rerun"]  # every node of pipelines/cell.yaml
CONSUMERS = {"depth_camera", "recorder", "rerun"}  # nodes with inputs


class DiagWatch:
    """The latest Diagnostics of every node, and when each input last grew its received count."""

    def __init__(self, session):
        self.lock = threading.Lock()
        self.last: dict[str, schemas.Diagnostics] = {}
        self.grew: dict[str, float] = {}  # node -> wall time its inputs' received counts last grew
        self.sub = session.declare_subscriber("pbd/cell/*/diagnostics", self._on)

    def _on(self, sample):
        try:
            d = schemas.decode(sample.payload.to_bytes(), schemas.Diagnostics)
        except schemas.SchemaError:
            return
        rec = sum(s.received for s in d.streams if s.direction == "in")
        with self.lock:
            old = self.last.get(d.node)
            old_rec = sum(s.received for s in old.streams if s.direction == "in") if old else None
            if old_rec is not None and rec > old_rec:
                self.grew[d.node] = time.monotonic()
            elif old_rec is not None and rec < old_rec:  # a restarted node counts from 0
                self.grew.pop(d.node, None)
            self.last[d.node] = d

    def wait_receiving(self, nodes, since: float, timeout: float = 30.0) -> dict[str, bool]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                ok = {n: self.grew.get(n, 0.0) > since for n in nodes}
            if all(ok.values()):
                return ok
            time.sleep(0.2)
        return ok


def test_sigkill_each_node_of_the_cell_pipeline(tmp_path):
    run = tmp_path / "run"
    figures = []
    kill_wall_ns = []
    with Launch(ROOT / "pipelines" / "cell.yaml", "--record", run, "--rerun", "save") as la:
        la.wait_alive(NODES, timeout=180)
        s = client(la.endpoint)
        watch = DiagWatch(s)
        alive = set(NODES)
        assert all(watch.wait_receiving(CONSUMERS, time.monotonic()).values())
        for node in NODES:
            pid = la.pids()[node]
            n0 = len(la.lines)
            t_kill = time.monotonic()
            kill_wall_ns.append(time.time_ns())
            os.kill(pid, signal.SIGKILL)
            la.wait_for(rf"\[pbd\] {node} failed \(killed by SIGKILL\)", start=n0, timeout=30)
            policy_restart = node != "rerun"  # cell.yaml: rerun has the default policy (never), not required
            fig = {"node": node, "restarted": False, "restart_s": None}
            if policy_restart:
                la.wait_for(rf"\[pbd\] {node} is alive", start=n0, timeout=120)
                fig["restart_s"] = round(time.monotonic() - t_kill, 2)
                fig["restarted"] = True
                assert la.pids()[node] != pid
            else:
                la.wait_for(rf"\[pbd\] {node} failed .*restart policy is never", start=n0, timeout=30)
                alive.discard(node)
                time.sleep(2.0)
                assert not any(f"started {node}" in x for x in la.lines[n0:])
            # no silent consumer: every consumer still alive receives again after the kill
            got = watch.wait_receiving(CONSUMERS & alive, time.monotonic())
            assert all(got.values()), (node, got, la.text()[-3000:])
            figures.append(fig)
        watch.sub.undeclare()
        s.close()
        la.signal(signal.SIGINT)
        assert la.wait(60) == 0, la.text()[-3000:]  # rerun is not required: its loss does not fail the run

    parts = sorted(run.glob("run*.mcap"))
    assert [p.name for p in parts] == ["run.mcap", "run_001.mcap"]  # the recorder's restart added a part
    readable = {}
    for p in parts:
        with open(p, "rb") as f:
            readable[p.name] = sum(1 for _ in make_reader(f).iter_messages())  # default mode, standard reader
        assert readable[p.name] > 0
    summary = json.loads((run / "summary.json").read_text())["recorder"]
    assert summary["files"] == [p.name for p in parts]
    assert summary["message_count"] == sum(readable.values())
    assert [r["finished"] for r in summary["recorders"]] == [False, True]  # the killed one left a progress record
    assert summary["recovered"] and summary["recovered"][0]["file"] == "run.mcap"
    streams = summary["streams"]
    # recount the losses from the sequence numbers on disk, each gap put in the window of the kill before it
    tr = SeqTracker()
    lost = [0] * len(NODES)
    for m in read_messages(run):
        g = tr.step(m.key, m.seq)
        if g:
            w = max([i for i, t in enumerate(kill_wall_ns) if t <= m.log_time_ns], default=None)
            assert w is not None, f"{g} lost on {m.key} before any kill"
            lost[w] += g
    per_key = {k: (v.get("gaps", 0), tr.of(k)[0], v.get("resets", 0), tr.of(k)[1]) for k, v in streams.items()
               if v.get("gaps", 0) != tr.of(k)[0]}
    after = summary["recovered"][0].get("after_flush")
    # summary.json accounts for every loss
    assert tr.gaps == summary["gaps"], (tr.gaps, summary["gaps"], per_key, after)
    for i, fig in enumerate(figures):
        fig["messages_lost"] = lost[i]
        fig["publisher_resets_seen"] = sum(v.get("resets", 0) for k, v in streams.items() if f"/{fig['node']}/" in k)
        fig["parts_readable"] = readable
    # killing a producer loses nothing already published (its streams restart: resets, not gaps); only the
    # recorder's own downtime loses samples, and those are counted
    assert all(v.get("gaps", 0) < 100_000 for v in streams.values())
    assert figures[NODES.index("sim_robot")]["publisher_resets_seen"] > 0
    (run / "fault_injection.json").write_text(json.dumps({"figures": figures, "total_gaps": summary["gaps"]}, indent=1))
    print(json.dumps({"figures": figures, "total_gaps": summary["gaps"], "messages": summary["message_count"]},
                     indent=1))
