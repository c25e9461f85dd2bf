"""Pacing end to end (pipelines/cell.yaml: sim_robot never outruns depth_camera): same seed same run on an idle
and a loaded machine, a paced node killed and restarted, a sim restarted (its stamps go back)."""

import json
import os
import signal

import numpy as np
import pytest

import schemas
from pbd.mcap_io import read_messages
from tests.e2e import ROOT, CpuBurners, Launch, client, wait_until

CELL = ROOT / "pipelines" / "cell.yaml"
PACED = ("sim_robot/state", "sim_robot/joint_states", "depth_camera/depth", "depth_camera/points",
         "depth_camera/pose")


def _by_key(path) -> dict[str, list]:
    out: dict[str, list] = {}
    for m in read_messages(path):
        out.setdefault(m.key, []).append(m)
    return out


class _Count:
    """Counts samples on some keys of a running pipeline (for conditions, never for rates)."""

    def __init__(self, la, *streams):
        self.s = client(la.endpoint)
        self.n = {k: 0 for k in streams}
        self.subs = [self.s.declare_subscriber(f"pbd/cell/{k}", lambda _, k=k: self.n.__setitem__(k, self.n[k] + 1))
                     for k in streams]

    def close(self):
        for x in self.subs:
            x.undeclare()
        self.s.close()


def _run(out, frames: int) -> dict[str, list]:
    with Launch(CELL, "--record", out, "--rerun", "none") as la:
        la.wait_alive(["sim_robot", "depth_camera", "recorder"], timeout=120)
        c = _Count(la, "depth_camera/depth")
        assert wait_until(lambda: c.n["depth_camera/depth"] >= frames, 300), la.text()
        c.close()
        la.signal(signal.SIGINT)
        assert la.wait(60) == 0, la.text()
    run = _by_key(out / "run.mcap")
    run["launcher output"] = la.lines
    return run


@pytest.mark.slow
def test_same_seed_same_run_idle_and_with_both_cores_busy(tmp_path):
    """Two runs of the paced cell with the same seed, the second with a CPU burner per core: the paced streams
    hold the same messages (count, stamps, payloads within the outputs' tolerances) over their common span."""
    idle = _run(tmp_path / "idle", 40)
    with CpuBurners():
        busy = _run(tmp_path / "busy", 40)
    end = min(idle["pbd/cell/depth_camera/depth"][-1].publish_time_ns,
              busy["pbd/cell/depth_camera/depth"][-1].publish_time_ns)
    tol = {"depth_camera/points": 1e-6, "depth_camera/pose": 1e-9}
    for k in PACED:
        a = [m for m in idle[f"pbd/cell/{k}"] if m.publish_time_ns <= end]
        b = [m for m in busy[f"pbd/cell/{k}"] if m.publish_time_ns <= end]
        assert len(a) == len(b) > 10, (k, len(a), len(b))
        assert [m.publish_time_ns for m in a] == [m.publish_time_ns for m in b], k
        for x, y in zip(a, b):
            diffs = schemas.fields_equal(schemas.decode(x.payload), schemas.decode(y.payload), atol=tol.get(k, 0.0))
            assert not diffs, (k, x.publish_time_ns, diffs[:3])
    # the loaded run was slower in wall time, not different: its achieved sim-time rates are the declared ones
    for run in (idle, busy):
        rep = schemas.decode(run["pbd/cell/depth_camera/rates"][-1].payload)
        depth = next(s for s in rep.streams if s.name == "depth")
        assert depth.declared_hz == 30.0 and not depth.short, depth
        state_in = next(s for s in rep.streams if s.name == "state")
        said = [x for x in run["launcher output"] if "pacing" in x or "stale" in x]
        assert state_in.dropped == 0, (state_in, said)


def test_killed_paced_camera_sim_stops_waiting_restart_and_pacing_resumes(tmp_path):
    """SIGKILL of depth_camera: the sim stops waiting once its liveliness goes and says so (log, diagnostics,
    rates: degraded), the launcher restarts the camera (restart: on-failure) and pacing resumes: frames again,
    none of the states due after it rejoined dropped."""
    out = tmp_path / "run"
    with Launch(CELL, "--record", out, "--rerun", "none") as la:
        la.wait_alive(["sim_robot", "depth_camera", "recorder"], timeout=120)
        c = _Count(la, "depth_camera/depth", "sim_robot/joint_states")
        assert wait_until(lambda: c.n["depth_camera/depth"] >= 10, 120), la.text()
        os.kill(la.pids()["depth_camera"], signal.SIGKILL)
        la.wait_for(r"pacing: stopped waiting for depth_camera \(liveliness lost\); run degraded", 60)
        n0 = c.n["sim_robot/joint_states"]
        assert wait_until(lambda: c.n["sim_robot/joint_states"] > n0 + 50, 60), la.text()  # not waiting
        la.wait_for(r"depth_camera failed \(killed by SIGKILL\); restart 1/", 60)
        la.wait_for(r"depth_camera is alive: paced again, pacing resumes", 120)
        d0 = c.n["depth_camera/depth"]
        assert wait_until(lambda: c.n["depth_camera/depth"] >= d0 + 10, 120), la.text()
        c.close()
        la.signal(signal.SIGINT)
        assert la.wait(60) == 0, la.text()
    run = _by_key(out / "run.mcap")
    rep = schemas.decode(run["pbd/cell/sim_robot/rates"][-1].payload)
    assert rep.degraded and "depth_camera" in rep.notes
    diag = schemas.decode(run["pbd/cell/sim_robot/diagnostics"][-1].payload)
    assert diag.level >= 1 and "run degraded" in diag.message
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["degraded"] is True
    assert "depth_camera" in summary["run"]["notes"]


def test_sim_restart_with_stamps_going_back_is_handled_by_every_consumer(tmp_path):
    """SIGKILL of sim_robot: the launcher restarts it and sim time starts over at 0. The camera renders the new
    run's states at once (its rate gate restarts), its acks follow the new stamps (the new sim's gate ignores
    older ones), and the recorder keeps both runs."""
    out = tmp_path / "run"
    with Launch(CELL, "--record", out, "--rerun", "none") as la:
        la.wait_alive(["sim_robot", "depth_camera", "recorder"], timeout=120)
        c = _Count(la, "depth_camera/depth")
        assert wait_until(lambda: c.n["depth_camera/depth"] >= 20, 120), la.text()
        os.kill(la.pids()["sim_robot"], signal.SIGKILL)
        la.wait_for(r"sim_robot failed \(killed by SIGKILL\); restart 1/", 60)
        n0 = len(la.lines)
        la.wait_for(r"\[pbd\] sim_robot is alive", 120, start=n0)
        d0 = c.n["depth_camera/depth"]
        assert wait_until(lambda: c.n["depth_camera/depth"] >= d0 + 15, 120), la.text()
        c.close()
        la.signal(signal.SIGINT)
        assert la.wait(60) == 0, la.text()
    run = _by_key(out / "run.mcap")
    for k in ("pbd/cell/sim_robot/state", "pbd/cell/depth_camera/depth"):
        st = np.array([m.publish_time_ns for m in run[k]])
        back = np.flatnonzero(np.diff(st) < 0)
        assert len(back) == 1, (k, back)  # one restart, seen once by the recorder
        assert st[back[0] + 1] < 100_000_000  # the new run starts near sim time 0
        assert len(st) - back[0] - 1 >= 10  # ...and goes on
    # after the restart the camera renders the new run's states on its 30 Hz schedule, none missed
    from pbd.contract import RateGate

    states = [m.publish_time_ns for m in run["pbd/cell/sim_robot/state"]]
    depth = [m.publish_time_ns for m in run["pbd/cell/depth_camera/depth"]]
    i = int(np.flatnonzero(np.diff(states) < 0)[0]) + 1  # the first state of the new run
    j = int(np.flatnonzero(np.diff(depth) < 0)[0]) + 1
    gate = RateGate(30.0)
    due = [s for s in states[i:] if gate.due(s)]
    assert depth[j:] == due[: len(depth) - j]
