"""pipelines/kinesthetic.yaml end to end: separate processes over Zenoh, a skill taught once offline (a synthetic
subject's kinesthetic demonstration, optimised by the real global planner: tests/master_skills.py; no teacher
node publishes demonstrations on the bus yet) executed by the master on the MuJoCo cell, recorded; the run read
back from its MCAP. Slow (a minute or more of wall time)."""

from __future__ import annotations

import time

import numpy as np
import pytest

import schemas
from pbd import bus
from pbd.mcap_io import read_messages
from schemas import Header, TaskCommand
from tests.e2e import Launch, client
from tests.master_skills import TEACH_OVERRIDES, taught_skill

CELL = "kinesthetic"
NODES = ["sim_robot", "depth_camera", "hole_estimator", "tracker", "global_planner", "local_replanner", "master"]


def _state(states, smp):
    m = schemas.decode(smp.payload.to_bytes())
    states.append(m)
    print(f"sim {m.header.stamp_ns * 1e-9:7.2f} {m.previous:>12} -> {m.state:<12} {m.reason}", flush=True)


def _run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("e2e_kinesthetic")
    skill_path = tmp / "peg.skill.json"
    taught_skill({"name": CELL, "seed": 0, "overrides": TEACH_OVERRIDES}, skill_path)
    states = []
    # rtf 0.5 and a longer start-up grace: nothing paces the sim on this branch, and 2 shared cores render and
    # register slower than real time; sim_robot seed 1: its first random disk angle differs from the cell's
    with Launch("pipelines/kinesthetic.yaml", "--record", tmp / "run", "--rerun", "none",
                "--set", f"master.skill_file={skill_path}", "--set", "master.startup_grace_s=4.0",
                "--set", "sim_robot.rtf=0.5", "--set", "sim_robot.seed=1") as la:
        la.wait_alive(NODES, timeout=180)
        s = client(la.endpoint)
        sub = s.declare_subscriber(f"pbd/{CELL}/master/task_state",
                                   lambda smp: _state(states, smp))
        time.sleep(1.0)
        s.put(f"pbd/{CELL}/e2e/command", schemas.encode(TaskCommand(header=Header(), command="execute", id="e2e")),
              attachment=bus.pack_attachment("pbd.TaskCommand/1", 1, 0))
        deadline = time.monotonic() + 400
        while time.monotonic() < deadline and not any(m.state in ("done", "failed") for m in states):
            time.sleep(0.2)
        time.sleep(1.5)  # the stop and the robot at rest reach the recorder
        sub.undeclare()
        s.close()
    msgs = {}
    for m in read_messages(tmp / "run" / "run.mcap"):
        msgs.setdefault(m.key.split("/", 2)[2], []).append(schemas.decode(m.payload))
    return states, msgs


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return _run(tmp_path_factory)


@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason="issue 14 in progress: 2 of 3 runs pass; in the third the unpaced sim "
                                        "(rtf 0.5) and the master's timing let the Z start from a hole estimate "
                                        "that kept the demonstrated target, and the contact stop that follows "
                                        "does not always leave the arm at rest within 0.5 s")
def test_the_master_runs_the_skill_through_the_real_nodes_and_ends_safely(run):
    states, msgs = run
    final = [m for m in states if m.state in ("done", "failed")]
    assert final, [(m.state, m.reason) for m in states]
    end = final[0]
    assert end.reason and end.command_id == "e2e"
    # the cycle's start: a new disk angle, the plan to the local replanner, the taught hole to the estimator, the
    # path accepted by the robot (its planned velocities within the sim's limits), the grasp confirmed
    angles = {round(m.value, 6) for m in msgs["sim_robot/truth/disk_angle"]}
    assert len(angles) == 2
    assert msgs["master/plan"] and all("transport" in p.segment_kinds for p in msgs["master/plan"])
    target = msgs["master/hole_target"][0].pose.position
    st = msgs["sim_robot/status"]
    assert any(s.last_command == "trajectory" and s.accepted for s in st)
    assert not any(s.last_command == "trajectory" and not s.accepted for s in st), \
        [s.detail for s in st if not s.accepted]
    assert any(m.reason.startswith("grasped") for m in states)
    # camera and perception only from the grasp on: nothing rendered before the master switched the camera on
    on = min(e.header.stamp_ns for e in msgs["master/enable"] if e.node == "depth_camera" and e.enabled)
    assert min(p.header.stamp_ns for p in msgs["depth_camera/points"]) >= on
    # the hole estimator crops around the taught hole: an estimate that found none hands it back
    assert all(np.allclose(h.pose.position, target) for h in msgs["hole_estimator/hole"] if not h.found)
    if end.state == "failed":  # stopped in place, with the reason, and at rest soon after
        [stop] = msgs["master/stop"]
        assert end.reason.split(" (in ")[0] in stop.reason
        after = [j for j in msgs["sim_robot/joint_states"] if j.header.stamp_ns > stop.header.stamp_ns + 500_000_000]
        assert after and max(np.abs(j.velocity).max() for j in after) < 0.01


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="the hole estimator finds no hole in the sim's views: empty_crop during the "
                                       "transport, no_plane at rest above the taught hole (the tracker does track "
                                       "the held sample: ICP fitness 0.8-1.0), so the master stops before the Z "
                                       "(not guessing the hole)")
def test_the_skill_inserts_the_sample_in_the_turned_disk(run):
    states, msgs = run
    assert [m.state for m in states if m.state in ("done", "failed")][:1] == ["done"], states[-1].reason
    holes, samples = msgs["sim_robot/truth/holes"][-1], msgs["sim_robot/truth/samples"][-1]
    name = msgs["master/plan"][0].held_object
    p = samples.positions[samples.names.index(name)]
    d = np.linalg.norm(holes.positions[:, :2] - p[:2], axis=1)
    assert d.min() < 0.0005 and p[2] < holes.positions[int(np.argmin(d)), 2]
