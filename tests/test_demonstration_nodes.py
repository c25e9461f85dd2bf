"""The glove and fusion_ik node shells driven with messages through their specs (no bus): the glove publishes
what is due by the sim clock, fusion_ik turns it into hand joints, fingertips and robot commands, reproduces the
pure logic's outputs, and stops the robot when the glove stream goes stale."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.demonstration.fusion import FusionIK
from nodes.fusion_ik import NODE as FUSION
from nodes.glove import NODE as GLOVE
from schemas import GloveImu, Header, JointState, Scalar, TrackerFrame, encode
from sim.cell import build_cell

MS = 1_000_000


@pytest.fixture(scope="module")
def cell():
    return build_cell(seed=0)


@pytest.fixture(scope="module")
def glove_frames(cell):
    glove = GLOVE.make_logic({"seed": 3, "max_duration_s": 3.0, "start_enabled": True}, cell=cell)
    frames = []
    for k in range(0, 1600):  # 2 ms clock ticks, 3.2 s
        frames += glove.handle("clock", Scalar(header=Header(stamp_ns=k * 2 * MS), value=k * 0.002, unit="s"))
    return frames


def _js(cell, t_ns):
    q = np.array(cell.params.robot.home_q)
    return JointState(header=Header(stamp_ns=t_ns, frame_id="base"), name=list(cell.arm_joint_names), position=q,
                      velocity=np.zeros(6), effort=np.zeros(6))


def test_glove_publishes_both_devices_at_their_rates_in_stamp_order(glove_frames):
    lib = [m for s, m in glove_frames if s == "liberty"]
    imu = [m for s, m in glove_frames if s == "imu"]
    assert all(isinstance(m, TrackerFrame) for m in lib) and all(isinstance(m, GloveImu) for m in imu)
    assert 650 < len(lib) <= 721 and 325 < len(imu) <= 361  # 3 s at 240 / 120 Hz, minus dropouts
    stamps = [m.header.stamp_ns for _, m in glove_frames]
    assert stamps == sorted(stamps)
    assert lib[0].header.frame_id == "liberty_tx" and lib[0].valid is not None


def _feed(node, cell, glove_frames, js_every=4, js_lag=0):
    """glove frames in order, a joint_states sample stamped like every ``js_every``-th frame, arriving
    ``js_lag`` samples late; outputs by name."""
    outs, pending = {}, []
    for k, (stream, msg) in enumerate(glove_frames):
        if k % js_every == 0:
            pending.append(_js(cell, msg.header.stamp_ns))
        if len(pending) > js_lag:
            for name, m in node.handle("joint_states", pending.pop(0)):
                outs.setdefault(name, []).append(m)
        for name, m in node.handle(stream, msg):
            outs.setdefault(name, []).append(m)
    for js in pending:
        for name, m in node.handle("joint_states", js):
            outs.setdefault(name, []).append(m)
    return outs


def test_fusion_ik_node_reproduces_the_logic_and_stops_on_a_stale_stream(cell, glove_frames):
    node = FUSION.make_logic({}, cell=cell)
    ref = FusionIK()
    want = []
    for stream, msg in glove_frames:
        want += (ref.on_imu(msg) if stream == "imu" else ref.on_liberty(msg)) or []
    outs = _feed(node, cell, glove_frames)
    last = glove_frames[-1][1].header.stamp_ns
    tail = node.handle("joint_states", _js(cell, last + 50 * MS))  # releases what waited for the robot's state
    for name, m in tail:
        outs.setdefault(name, []).append(m)
    got = [(n, m) for n, m in sum(([(n, m) for m in ms] for n, ms in outs.items() if n in ("hand_joints",
                                                                                         "fingertips")), [])]
    assert sorted(encode(m) for _, m in got) == sorted(encode(m) for _, m in want)  # the pure logic's outputs
    assert outs.get("stop", []) == []  # the stream was fresh throughout (a device dropout shorter than stale_s)
    assert len(outs["hand_joints"]) > 600 and len(outs["fingertips"]) == len(outs["hand_joints"])
    assert len(outs["servo"]) > 600 and len(outs["gripper"]) >= 1
    q = np.array([m.position for m in outs["servo"]])
    assert np.all(q >= cell.joint_position_lower) and np.all(q <= cell.joint_position_upper)
    # the glove goes quiet: the joint_states past stale_s stops the robot, once, handled reorder_s later (it
    # waited for the glove to catch up)
    assert node.handle("joint_states", _js(cell, last + 150 * MS)) == []
    stop = node.handle("joint_states", _js(cell, last + 175 * MS))
    assert [n for n, _ in stop] == ["stop"] and "stale" in stop[0][1].reason
    assert stop[0][1].header.stamp_ns == last + 150 * MS
    assert node.handle("joint_states", _js(cell, last + 250 * MS)) == []


def test_fusion_ik_outputs_do_not_depend_on_the_arrival_order(cell, glove_frames):
    """The same streams arriving interleaved otherwise (each IMU frame after the Liberty frame of its stamp, the
    robot's state one sample, about 10 ms of sim time, late) give the same outputs: inputs are handled in stamp
    order."""
    frames = list(glove_frames)
    for k in range(len(frames) - 1):
        a, b = frames[k], frames[k + 1]
        if a[0] == "imu" and b[0] == "liberty" and a[1].header.stamp_ns == b[1].header.stamp_ns:
            frames[k], frames[k + 1] = b, a
    assert frames != list(glove_frames)
    one = _feed(FUSION.make_logic({}, cell=cell), cell, glove_frames)
    two = _feed(FUSION.make_logic({}, cell=cell), cell, frames, js_lag=1)
    assert one.keys() == two.keys()
    for name in one:
        assert [encode(m) for m in one[name]] == [encode(m) for m in two[name]], name


def test_fusion_ik_params_check_the_weights():
    with pytest.raises(ValueError, match="must be 1"):
        FUSION.make_params({"w_x": 0.5, "w_r": 0.2, "w_s": 0.2})


def test_glove_waits_for_the_masters_enable_and_stops_when_switched_off(cell):
    from schemas import Enable

    glove = GLOVE.make_logic({"seed": 3, "max_duration_s": 3.0, "start_s": 0.1}, cell=cell, node_name="glove")

    def clock(k):
        return glove.handle("clock", Scalar(header=Header(stamp_ns=k * 2 * MS), value=k * 0.002, unit="s"))

    def enable(k, on, node="glove"):
        return glove.handle("enable", Enable(header=Header(stamp_ns=k * 2 * MS), node=node, enabled=on,
                                             mode="teleoperation", reason="test"))

    assert sum(len(clock(k)) for k in range(200)) == 0  # start_enabled false: the operator waits
    assert enable(200, True, node="teacher") == [] and clock(200) == []  # meant for another node
    enable(250, True)
    out = [f for k in range(250, 750) for f in clock(k)]
    stamps = [m.header.stamp_ns for _, m in out]
    assert out and min(stamps) >= (250 * 2 + 100) * MS  # starts start_s after the enable
    assert {s for s, _ in out} == {"imu", "liberty"}
    enable(750, False)
    assert sum(len(clock(k)) for k in range(750, 900)) == 0  # off: the stream stops (fusion_ik stops the robot)
    enable(900, True)  # a new demonstration from the start, stamped from the new enable
    again = [f for k in range(900, 1000) for f in clock(k)]
    assert again and again[0][1].header.stamp_ns >= (900 * 2 + 100) * MS
    first = [m for s, m in out if s == "liberty"][0]
    np.testing.assert_allclose([m for s, m in again if s == "liberty"][0].positions, first.positions)


def test_glove_eyes_shift_the_hand_towards_the_sample_seen_in_the_scene(cell):
    """With the scene in view, near the grasp the operator moves their hand so the tool meets the sample: a tool
    seen 5 mm beyond the intended grasp (base x) shifts the hand (every Liberty sensor) towards -x, gradually."""
    from nodes.demonstration.operator import TaskGeometry
    from nodes.demonstration.teleop import TeleopParams
    from schemas import SceneState
    from sim.robot import SimRobot

    glove = GLOVE.make_logic({"seed": 3, "start_enabled": True}, cell=cell, node_name="glove")
    ip = glove.intended
    task = TaskGeometry.from_cell(cell)
    robot = SimRobot(cell, seed=0)
    st = robot.state()
    # a robot whose tool stands 5 mm beyond the intended grasp in x
    T = task.T_grasp.copy()
    T[0, 3] += 0.005
    q = robot.kinematics.ik(T, robot.q(), max_iterations=100).q
    qpos = st.qpos.copy()
    m = cell.model()
    for j, name in enumerate(cell.arm_joint_names):
        qpos[m.joint(name).qposadr[0]] = q[j]
    scene = SceneState(header=st.header, cell=st.cell, qpos=qpos, body_names=st.body_names, positions=st.positions,
                       orientations=st.orientations)
    k0 = int(round((ip.t_grasp - 1.0) / 0.002))
    glove.handle("clock", Scalar(header=Header(stamp_ns=0), value=0.0, unit="s"))
    glove.handle("scene", scene)
    before = glove.emulator.hand_shift.copy()
    for k in range(k0, int((ip.t_grasp - 0.01) / 0.002), 5):  # the last second before the grasp, 10 ms clocks
        glove.handle("clock", Scalar(header=Header(stamp_ns=k * 2 * MS), value=k * 0.002, unit="s"))
    shift_base = TeleopParams().T_base_tx[:3, :3] @ glove.emulator.hand_shift
    assert np.allclose(before, 0.0)
    # 7-8 corrections of gain x period = 0.15 of the seen 5 mm each (the scene does not follow them here)
    assert -0.01 < shift_base[0] < -0.003 and abs(shift_base[1]) < 0.0025


def test_fusion_ik_follows_the_gloves_switch_and_does_not_stop_the_master_after_teaching(cell, glove_frames):
    """pipelines/teleop.yaml: when the master switches the glove off (the demonstration is in), the glove's silence
    is no fault: fusion_ik must not stop the robot the master now moves (it did, 0.1 s into the execution); it
    publishes nothing until the glove is switched on again, then maps afresh."""
    from schemas import Enable

    node = FUSION.make_logic({"start_enabled": False}, cell=cell)

    def enable(t_ns, on, who="glove"):
        return node.handle("enable", Enable(header=Header(stamp_ns=t_ns), node=who, enabled=on,
                                            mode="teleoperation", reason="test"))

    half = len(glove_frames) // 2
    assert _feed(node, cell, glove_frames[:50]) == {}  # not switched on yet: nothing drives the robot
    enable(0, True, who="depth_camera")  # meant for another node
    assert _feed(node, cell, glove_frames[50:100]) == {}
    enable(0, True)
    on = _feed(node, cell, glove_frames[100:half])
    assert len(on["servo"]) > 100 and "stop" not in on
    last = glove_frames[half - 1][1].header.stamp_ns
    enable(last, False)  # teaching over
    quiet = [o for k in range(1, 100) for o in node.handle("joint_states", _js(cell, last + k * 4 * MS))]
    assert quiet == []  # 0.4 s without a frame: no stop, no servo
    assert _feed(node, cell, glove_frames[half:half + 50]) == {}  # frames while off drive nothing
    enable(last + 400 * MS, True)
    again = _feed(node, cell, glove_frames[half + 50:])
    assert len(again["servo"]) > 100
    t = glove_frames[-1][1].header.stamp_ns  # switched on, the stale stream stops the robot again
    tail = [n for k in range(1, 60) for n, _ in node.handle("joint_states", _js(cell, t + k * 4 * MS))]
    assert tail.count("stop") == 1 and tail[-1] == "stop"  # the frames it released, then the stop
