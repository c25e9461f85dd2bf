"""The master's node shell without a bus: spec, skill file at start, commands through the checked handlers."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.master import NODE, SkillError, save
from nodes.master.machine import MasterParams, TaskMachine
from pbd.contract import header
from schemas import JointState, RobotStatus, TaskCommand
from tests.master_world import World, point_ik


@pytest.fixture(scope="module")
def cell():
    from sim.cell import build_cell

    return build_cell()


@pytest.fixture(scope="module")
def skill():
    w = World(TaskMachine(MasterParams(), ik=point_ik))
    w.step()
    w.command("teach", method="kinesthetic")
    w.deliver_demo()
    assert w.run_until(lambda: w.m.state == "ready", 5.0)
    return w.skills[0]


def _js(t_ns, q):
    return JointState(header=header(t_ns, "base"), name=[f"j{i}" for i in range(6)], position=np.asarray(q, float),
                      velocity=np.zeros(6), effort=np.zeros(6))


def test_teach_command_through_the_shell(cell):
    logic = NODE.make_logic({}, cell=cell)
    assert logic.m.ik is not None  # the UR5's kinematics from the cell
    logic.handle("joint_states", _js(1_000_000, np.zeros(6)))
    out = logic.handle("command", TaskCommand(header=header(2_000_000), command="teach", method="pendant", id="x"))
    names = [n for n, _ in out]
    assert names == ["task_state", "enable"]
    st, en = out[0][1], out[1][1]
    assert (st.state, st.previous, st.phase, st.command_id) == ("teach", "idle", "teaching", "x")
    assert (en.node, en.enabled, en.mode) == ("demonstration", True, "pendant")
    # the robot process dies while teaching: stopped, failed, with the reason
    out = logic.handle_stale("joint_states")
    assert [n for n, _ in out] == ["stop", "enable", "task_state"]
    assert "robot stale" in out[-1][1].reason and out[-1][1].state == "failed"


def test_skill_file_loaded_at_start_and_run(cell, skill, tmp_path):
    path = tmp_path / "peg.skill.json"
    save(skill, path)
    logic = NODE.make_logic({"skill_file": str(path)}, cell=cell)
    assert logic.m.state == "ready"
    logic.handle("joint_states", _js(1_000_000, skill.positions[0]))
    logic.handle("status", RobotStatus(header=header(1_000_000), mode="hold"))
    out = logic.handle("command", TaskCommand(header=header(2_000_000), command="execute"))
    names = [n for n, _ in out]
    assert names == ["task_state", "trajectory", "enable", "enable"]
    tr = out[1][1]
    assert tr.start_ns == 2_000_000 + 50_000_000 and np.array_equal(tr.positions[0], skill.positions[0])
    # an abort mid-execution: failed (the stop is checked in test_master_machine)
    out = logic.handle("command", TaskCommand(header=header(3_000_000), command="abort"))
    assert out[-1][1].state == "failed"


def test_damaged_skill_refused(cell, skill, tmp_path):
    path = tmp_path / "peg.skill.json"
    save(skill, path)
    text = path.read_text()
    path.write_text(text.replace('"method": "kinesthetic"', '"method": "kinesthetik"', 1))
    with pytest.raises(SkillError, match="sha256"):
        NODE.make_logic({"skill_file": str(path)}, cell=cell)
    logic = NODE.make_logic({}, cell=cell)
    out = logic.handle("command", TaskCommand(header=header(1), command="run", skill=str(path)))
    assert out[-1][1].state == "idle" and "run refused" in out[-1][1].reason and "sha256" in out[-1][1].reason


def test_missing_planner_interface_fails_safely(cell):
    from nodes.master import _PlanRequest
    from tests.master_world import demonstration

    if _PlanRequest is not None:
        pytest.skip("the planners' messages are in this build")
    logic = NODE.make_logic({}, cell=cell)
    logic.handle("joint_states", _js(1_000_000, np.zeros(6)))
    logic.handle("command", TaskCommand(header=header(2_000_000), command="teach", method="kinesthetic"))
    out = logic._publish(logic.m.on_demonstration(demonstration()))
    assert out[-1][1].state == "failed" and "no pbd.PlanRequest message type" in out[-1][1].reason


def test_adapters_map_to_messages_by_field_name():
    """The planners' messages are not in this build: the by-name mapping, on types that are."""
    from types import SimpleNamespace

    from nodes.master.interfaces import PlanResult, from_message, to_message
    from schemas import HoleEstimate

    T = np.eye(4)
    T[:3, 3] = [0.5, -0.2, 0.1]
    obj = SimpleNamespace(stamp_ns=42, found=True, pose=T, message="x", unknown_field=3)
    msg = to_message(obj, HoleEstimate)
    assert msg.header.stamp_ns == 42 and msg.found and np.allclose(msg.pose.matrix(), T) and msg.message == "x"
    seg = SimpleNamespace(kind="reach", start=0, end=9, functional=False, holding=False)
    ev = SimpleNamespace(time_s=1.5, action="close", opening=0.034)
    res = from_message(SimpleNamespace(request_id="optimise-2", kind="optimise", success=True, reason="",
                                       segments=[seg], events=[ev], tcp_length=0.8), PlanResult)
    assert res.request_id == "optimise-2" and res.segments[0].end == 9 and res.events[0].time_s == 1.5
    assert res.tcp_length == 0.8 and res.trajectory is None
