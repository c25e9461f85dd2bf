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
    assert names == ["cycle", "plan", "hole_target", "task_state", "gripper", "trajectory"]  # camera: once grasped
    tr = out[-1][1]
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


def test_a_taught_demonstration_message_becomes_a_skill(tmp_path):
    """A synthetic subject's kinesthetic demonstration (pbd.Demonstration, as the teacher records it) through the
    master's demonstration input, optimised by the real global planner, saved and read back."""
    from nodes.master import load
    from tests.master_skills import TEACH_OVERRIDES, taught_skill

    path = tmp_path / "peg.skill.json"
    sk, msg = taught_skill({"name": "kinesthetic", "seed": 0, "overrides": TEACH_OVERRIDES}, path)
    assert sk.method == "kinesthetic" and sk.demonstration.object == msg.object
    assert sk.teach_time_s == msg.teach_time_s and sk.tcp_length < sk.demo_tcp_length
    assert [g.kind for g in sk.segments][:5] == ["reach", "grasp_approach", "grasp_retreat", "transport",
                                                 "alignment_insertion"]
    close = next(e for e in msg.gripper_events if e.action == "close")
    assert sk.t_close < sk.t_open and sk.demonstration.t_close == close.time_s
    back = load(path)
    assert np.array_equal(back.positions, sk.positions) and np.array_equal(back.velocities, sk.velocities)


def _wire(m):
    import schemas

    return schemas.decode(schemas.encode(m))


def test_master_drives_the_real_planners_through_their_messages(cell):
    """The master shell, the global planner and the local replanner handing each other their real messages
    (through the codec, no bus): a UR5 demonstration optimised into a skill, its execution started, the plan
    and the running path taken by the local replanner, a moved hole estimate spliced and the tail relayed."""
    from nodes.global_planner import NODE as GLOBAL
    from nodes.local_replanner import NODE as LOCAL
    from nodes.master.interfaces import DemoView, GripperEventView
    from nodes.planning.demos import DemoGenerator
    from nodes.planning.scene import PlanningScene
    from schemas import GripperState, HoleEstimate, Pose, PoseStamped, ReplanResult

    scene = PlanningScene(cell)
    d = DemoGenerator(scene).generate(np.random.default_rng(0))
    T_obj = d.T_base_target @ d.held.T_tcp_object  # planning's T_base_target is the TCP at the target
    tcp = np.array([scene.kin.T_base_tcp(q)[:3, 3] for q in d.q])
    demo = DemoView(method="kinesthetic", joint_names=list(cell.arm_joint_names), times=d.times, positions=d.q,
                    tcp_positions=tcp, gripper_events=[GripperEventView(d.t_close, "close", d.opening_grasp),
                                                       GripperEventView(d.t_open, "open", d.opening_free)],
                    T_base_grasp=d.T_base_grasp, T_base_release=d.T_base_target, T_base_target=T_obj,
                    teach_time_s=float(d.times[-1]), object=d.held.name, stamp_ns=3_000_000)
    master = NODE.make_logic({}, cell=cell)
    demo.T_base_hole = master.taught_hole(T_obj)
    master.handle("joint_states", _js(1_000_000, d.q[0]))
    master.handle("status", RobotStatus(header=header(1_000_000), mode="hold"))
    master.handle("command", TaskCommand(header=header(2_000_000), command="teach", method="kinesthetic"))
    out = dict(master._publish(master.m.on_demonstration(demo)))
    req = _wire(out["plan_request"])
    assert req.held_object == d.held.name and np.allclose(req.object_in_tcp.matrix(), d.held.T_tcp_object)
    assert np.allclose(req.hole_pose.matrix()[:2, 3], T_obj[:2, 3], atol=0.003)  # the hole it was put in
    planner = GLOBAL.make_logic({"check_budget": 1200}, cell=cell)
    [(_, res)] = planner.handle("request", req)
    assert res.success, res.reason
    out = master.handle("plan_result", _wire(res))
    assert master.m.state == "ready", out[-1][1].reason
    sk = master.m.skill
    k = [g.kind for g in sk.segments].index("transport")
    assert sk.tcp_length == res.path.tcp_length and sk.segments[k].kind == "transport"
    # the chained trajectory keeps every segment's samples, with a rest at the grasp
    assert np.array_equal(sk.positions[sk.segments[k].end], res.trajectories[k].positions[-1])
    assert sk.t_close + master.params.grasp_dwell_s <= sk.times[sk.segments[2].start] + 1e-12
    out = master.handle("command", TaskCommand(header=header(4_000_000), command="execute"))
    o = {n: m for n, m in out}
    assert [n for n, _ in out if n != "task_state"] == ["cycle", "plan", "hole_target", "gripper", "trajectory"]
    assert o["gripper"].action == "position" and o["gripper"].position == d.opening_free  # as planned
    tr = o["trajectory"]
    assert np.array_equal(tr.positions[-1], res.trajectories[k].positions[-1])  # up to the transport's end
    replanner = LOCAL.make_logic({}, cell=cell)
    assert replanner.handle("plan", _wire(o["plan"])) == []
    assert replanner.handle("trajectory", _wire(tr)) == []
    # grasped: camera and perception switched on, the moved hole estimate found during the transport
    t_grasp = tr.start_ns + int(sk.t_close * 1e9) + 300_000_000
    master.handle("joint_states", _js(t_grasp, sk.positions[sk.segments[1].end]))
    out = master.handle("gripper_state", GripperState(header=header(t_grasp), opening=0.034, grasped=True,
                                                      object=d.held.name))
    assert not [m for n, m in out if n == "enable"]  # nothing to see yet: the camera stays off
    # after the transport the robot goes to the observation pose (the sample over the hole would hide it), rests
    # there and comes back to the transport's end: camera and perception on from the transport's end
    kt = sk.segments[k].end
    assert np.array_equal(tr.positions[kt], sk.positions[kt]) and len(tr.times) > kt + 10
    j = kt + int(np.argmax(np.abs(tr.positions[kt:] - tr.positions[kt]).max(axis=1)))
    T_obs = scene.kin.frame_pose(tr.positions[j], "camera_optical")
    hole = o["hole_target"].pose.matrix()
    sight = np.linalg.norm(hole[:3, 3] - T_obs[:3, 3])
    assert 0.17 < sight < 0.32 and (T_obs[:3, :3].T @ (hole[:3, 3] - T_obs[:3, 3]))[2] > 0.15  # in front, beyond Min-Z
    t_look = tr.start_ns + int(round(tr.times[kt] * 1e9))
    out = master.handle("joint_states", _js(t_look + 1_000_000, sk.positions[kt]))
    assert {m.node for n, m in out if n == "enable" and m.enabled} == {"depth_camera", "hole_estimator", "tracker"}
    t_obs = tr.start_ns + int(round(tr.times[j] * 1e9)) + 200_000_000  # in the dwell
    hole[:2, 3] += [0.006, -0.004]
    est = HoleEstimate(header=header(t_obs, "base"), found=True, pose=Pose.from_matrix(hole), views=1)
    master.handle("joint_states", _js(t_obs, tr.positions[j]))
    master.handle("hole", est)
    assert master.m.state == "observe_hole"
    rep = dict(replanner.handle("hole", _wire(est)))
    assert isinstance(rep["result"], ReplanResult) and rep["result"].success, rep["result"].reason
    master.handle("replan_trajectory", _wire(rep["trajectory"]))
    out = master.handle("replan_result", _wire(rep["result"]))
    sent = [m for n, m in out if n == "trajectory"]
    assert len(sent) == 1 and sent[0].start_ns == rep["result"].start_ns
    assert np.array_equal(sent[0].positions, rep["trajectory"].positions)
    assert master.m.state == "execute" and master.m.run.spliced
    assert [s.state for n, s in out if n == "task_state"] == ["replan", "execute"]
    # the relayed tail is what the replanner now takes as the running trajectory
    assert replanner.handle("trajectory", _wire(sent[0])) == []
