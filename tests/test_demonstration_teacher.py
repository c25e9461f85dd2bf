"""The teacher and demo_recorder node shells driven through their specs with the sim_robot node's own streams
(no bus; the teacher's commands reach the sim one tick late, as over the bus): commands stay within what a hand
and a pendant do, kinesthetic teaching puts the sample in the hole, and the one Demonstration is the offline
recorder's."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.demo_recorder import NODE as RECORDER
from nodes.demonstration.operator import TaskGeometry
from nodes.demonstration.teaching import in_hole
from nodes.sim_robot import NODE as SIM
from nodes.teacher import NODE as TEACHER
from schemas import Demonstration, FreeDrive, GripperCommand, Header, Jog, JointState, decode, encode
from sim.cell import build_cell

MS = 1_000_000


@pytest.fixture(scope="module")
def cell():
    return build_cell(seed=0)


def run_nodes(cell, method: str, subject="s2_fast", seed=2, max_sim_s=120.0, tick_hz=250.0):
    """sim_robot (rtf 0, 1 / tick_hz of sim time per tick), teacher and demo_recorder wired as in
    pipelines/teach_<method>.yaml; returns (commands, demonstrations, sim logic)."""
    sim = SIM.make_logic({"rtf": 0.0, "afap_step_s": 1.0 / tick_hz, "tick_hz": tick_hz, "truth_hz": 0.0},
                         cell=cell)
    teacher = TEACHER.make_logic({"method": method, "subject": subject, "seed": seed, "start_enabled": True},
                                 cell=cell)
    rec = RECORDER.make_logic({"method": method, "subject": subject}, cell=cell)
    pending, commands, demos = [], [], []
    while sim.robot.time < max_sim_s and not demos:
        for name, msg in pending:  # last tick's commands, as the bus delivers them
            sim.handle(name, msg)
            if name == "gripper":
                rec.handle("gripper", msg)
        pending = []
        for name, msg in sim.handle_tick():
            if name == "joint_states":
                pending += teacher.handle("joint_states", msg)
                demos += [m for _, m in rec.handle("joint_states", msg)]
        commands += pending
    return commands, demos, sim


def _js(cell, t_ns, q, qd):
    return JointState(header=Header(stamp_ns=t_ns, frame_id="base"), name=list(cell.arm_joint_names),
                      position=np.asarray(q, float), velocity=np.asarray(qd, float), effort=np.zeros(6))


def test_teacher_fed_synthetic_streams_sends_bounded_commands(cell):
    """joint_states that never move (a robot that does not follow): the kinesthetic wrench saturates at what a hand
    exerts and stays finite; the pendant jogs one axis at a time at pendant speeds, 1 s at most."""
    q0 = np.array(cell.params.robot.home_q)
    rng = np.random.default_rng(0)
    for method in ("kinesthetic", "pendant"):
        t = TEACHER.make_logic({"method": method, "start_s": 0.1, "start_enabled": True}, cell=cell)
        p = t.params
        out = []
        for k in range(0, 60_000, 4):  # 60 s at 250 Hz, a little joint noise
            out += t.handle("joint_states", _js(cell, k * MS, q0 + rng.normal(0, 1e-4, 6), rng.normal(0, 1e-3, 6)))
        assert all(m.header.stamp_ns >= 100 * MS for _, m in out)  # nothing before the operator's start
        kinds = {type(m) for _, m in out}
        if method == "kinesthetic":
            assert kinds <= {FreeDrive, GripperCommand} and FreeDrive in kinds
            w = np.array([m.wrench for _, m in out if isinstance(m, FreeDrive)])
            assert np.all(np.isfinite(w))
            assert np.linalg.norm(w[:, :3], axis=1).max() <= p.max_force + 1e-9
            assert np.linalg.norm(w[:, 3:], axis=1).max() <= p.max_torque + 1e-9
            assert np.linalg.norm(w[:, :3], axis=1).max() > 0.5 * p.max_force  # the hand pulls hard at a stuck arm
            stamps = np.array([m.header.stamp_ns for _, m in out if isinstance(m, FreeDrive)])
            assert np.diff(stamps).min() >= 4 * MS - 1  # at most control_hz (250 Hz)
        else:
            assert kinds <= {Jog, GripperCommand} and Jog in kinds
            for _, m in out:
                if isinstance(m, Jog):
                    assert m.frame == "base" and 0 < m.duration_s <= 1.0
                    nz = np.flatnonzero(m.twist)
                    assert len(nz) == 1 and nz[0] in (0, 1, 2, 5)  # one Cartesian axis at a time
                    assert abs(m.twist[nz[0]]) in (0.25, 0.05, 0.01, 0.5)
        assert all(g.action in ("open", "close") for _, g in out if isinstance(g, GripperCommand))
    with pytest.raises(ValueError, match="not the arm's"):
        t.handle("joint_states", JointState(header=Header(stamp_ns=10**12), name=["a"], position=np.zeros(1),
                                            velocity=np.zeros(1), effort=np.zeros(1)))


def _check_demo(cell, sim, demos, method):
    assert len(demos) == 1
    d = demos[0]
    assert isinstance(d, Demonstration) and d.method == method and d.subject == "s2_fast"
    assert decode(encode(d)).teach_time_s == d.teach_time_s
    assert [e.action for e in d.gripper_events] == ["close", "open"]
    task = TaskGeometry.from_cell(cell)
    assert d.object == task.sample and d.target == task.hole
    assert np.linalg.norm(d.release_pose.position[:2] - task.hole_T[:2, 3]) < 3e-3
    tr = sim.robot.truth()
    assert in_hole(cell, tr.sample_poses[4, :3], task.hole_T[:3, 3], 4)
    return d


def test_kinesthetic_nodes_put_the_sample_in_the_hole_and_publish_one_demonstration(cell):
    commands, demos, sim = run_nodes(cell, "kinesthetic")
    assert not sim.robot.status().stopped, sim.robot.status().reason
    assert sim.rejected == 0, sim.last
    d = _check_demo(cell, sim, demos, "kinesthetic")
    assert 5.0 < d.teach_time_s < 40.0
    assert d.object_path_length > np.linalg.norm(d.target_pose.position - d.grasp_pose.position)


@pytest.mark.slow
def test_pendant_nodes_put_the_sample_in_the_hole_and_publish_one_demonstration(cell):
    commands, demos, sim = run_nodes(cell, "pendant", max_sim_s=400.0)
    assert sim.rejected == 0, sim.last
    d = _check_demo(cell, sim, demos, "pendant")
    assert d.teach_time_s > 10.0


def test_demo_recorder_publishes_one_record_end_after_s_past_the_release(cell):
    """fusion_ik-style "position" commands (a change across the middle of the range is one event), joint_states at
    500 Hz sampled at record_hz: one Demonstration, end_after_s after the release, then nothing."""
    rec = RECORDER.make_logic({"method": "teleoperation", "subject": "s", "record_hz": 100.0, "end_after_s": 1.0},
                              cell=cell)
    q0 = np.array(cell.params.robot.home_q)
    out = []
    for k in range(0, 6000, 2):  # 6 s
        ns = (1000 + k) * MS
        q = q0 + np.array([0.1, -0.05, 0.05, 0.0, 0.0, 0.2]) * np.sin(k / 3000 * np.pi)
        out += rec.handle("joint_states", _js(cell, ns, q, np.zeros(6)))
        if k in (1000, 1100, 3000, 3100):  # 0.085 -> 0.03 (close), 0.025, 0.08 (open), 0.088: two events
            pos = {1000: 0.085, 1100: 0.03, 3000: 0.025, 3100: 0.08}[k]
            out += rec.handle("gripper", GripperCommand(header=Header(stamp_ns=ns), action="position", position=pos))
    assert len(out) == 1 and out[0][0] == "demonstration"
    d = out[0][1]
    assert d.header.stamp_ns == 1000 * MS and d.method == "teleoperation"
    assert [(e.action, round(e.opening, 3)) for e in d.gripper_events] == [("close", 0.03), ("open", 0.08)]
    assert d.grasp_time_s == pytest.approx(1.1) and d.teach_time_s == pytest.approx(2.0)
    assert d.times[-1] == pytest.approx(4.1, abs=0.011)  # published 1 s after the release
    assert np.all(np.diff(d.times) > 0) and 0.0095 < np.median(np.diff(d.times)) < 0.0105  # 100 Hz
    assert d.object_path_length > 0.01
    quiet = RECORDER.make_logic({"method": "pendant"}, cell=cell)
    assert sum((quiet.handle("joint_states", _js(cell, k * 4 * MS, q0, np.zeros(6))) for k in range(500)), []) == []
    assert quiet.handle_close() == []


def test_demo_recorder_records_while_the_master_enables_it(cell):
    """start_enabled false: nothing is recorded before the Enable; the Enable's mode names the method; an Enable
    for another node changes nothing; switching off drops the unfinished record."""
    from schemas import Enable

    q0 = np.array(cell.params.robot.home_q)
    rec = RECORDER.make_logic({"start_enabled": False, "end_after_s": 0.5}, cell=cell, node_name="demonstration")

    def feed(k0, k1, close_at=None, open_at=None):
        out = []
        for k in range(k0, k1, 4):
            out += rec.handle("joint_states", _js(cell, k * MS, q0 + 1e-4 * k, np.zeros(6)))
            for at, a in ((close_at, "close"), (open_at, "open")):
                if at == k:
                    out += rec.handle("gripper", GripperCommand(header=Header(stamp_ns=k * MS), action=a))
        return out

    assert feed(0, 1000, close_at=200, open_at=600) == []  # off: nothing
    rec.handle("enable", Enable(node="someone_else", enabled=True))
    assert feed(1000, 2000, close_at=1200, open_at=1600) == []
    rec.handle("enable", Enable(node="demonstration", enabled=True, mode="pendant"))
    assert feed(2000, 2400, close_at=2200) == []
    rec.handle("enable", Enable(node="demonstration", enabled=False, reason="teach cancelled"))
    assert feed(2400, 3000, open_at=2600) == []  # off again: the record without its release is dropped
    rec.handle("enable", Enable(node="demonstration", enabled=True, mode="pendant"))
    out = feed(3000, 5000, close_at=3200, open_at=4000)
    assert len(out) == 1
    d = out[0][1]
    assert d.method == "pendant" and d.header.stamp_ns == 3000 * MS
    assert d.grasp_time_s == pytest.approx(0.2) and d.teach_time_s == pytest.approx(0.8)
