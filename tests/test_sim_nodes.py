"""The sim_robot and depth_camera node logic (no bus), and the cell pipeline end to end."""

import signal

import numpy as np
import pytest

import schemas
from nodes.depth_camera import NODE as CAMERA
from nodes.sim_robot import NODE as SIM
from schemas import GripperCommand, JointTrajectory, Scalar, Stop
from tests.e2e import ROOT, Launch, client, wait_until


@pytest.fixture(scope="module")
def sim():
    return SIM.make_logic({"truth_hz": 10.0})


def _run(logic, seconds):
    outs = []
    for _ in range(int(round(seconds * logic.params.tick_hz))):
        outs += logic.on_tick()
    return outs


def test_streams_and_rates_in_sim_time(sim):
    t0 = sim.robot.time
    outs = _run(sim, 1.0)
    assert abs(sim.robot.time - t0 - 1.0) < 1e-9
    names = [n for n, _ in outs]
    assert names.count("joint_states") == 125  # >= 125 Hz
    assert 59 <= names.count("state") <= 61
    assert 9 <= names.count("truth/disk_angle") <= 11
    js = [m for n, m in outs if n == "joint_states"]
    stamps = np.array([m.header.stamp_ns for m in js])
    assert np.all(np.diff(stamps) == 8_000_000)
    st = [m for n, m in outs if n == "state"][-1]
    assert st.cell == sim.cell.id and len(st.qpos) == sim.robot.model.nq
    for _, m in outs:
        schemas.decode(schemas.encode(m))  # every output is a valid message


def _traj(q0, q1, T):
    return JointTrajectory(joint_names=list(SIM_JOINTS), times=np.array([0.0, T]), positions=np.stack([q0, q1]))


SIM_JOINTS = ()


def test_trajectory_executes_and_bad_ones_are_refused(sim):
    global SIM_JOINTS
    SIM_JOINTS = sim.cell.arm_joint_names
    q0 = sim.robot.q()
    # beyond the joint limit: refused, robot does not move
    bad = q0.copy()
    bad[1] = sim.cell.joint_position_upper[1] + 0.5
    (name, status), = sim.on_message("trajectory", _traj(q0, bad, 2.0))
    assert name == "status" and not status.accepted and "limit" in status.detail
    # over the velocity limit: refused
    fast = q0.copy()
    fast[0] += 1.0
    (_, status), = sim.on_message("trajectory", _traj(q0, fast, 0.05))
    assert not status.accepted and "veloc" in status.detail.lower()
    _run(sim, 0.2)
    assert np.allclose(sim.robot.q(), q0, atol=2e-3)
    # a good one: executes
    good = q0.copy()
    good[0] += 0.2
    (_, status), = sim.on_message("trajectory", _traj(q0, good, 1.0))
    assert status.accepted, status.detail
    _run(sim, 1.5)
    assert np.allclose(sim.robot.q(), good, atol=5e-3)
    assert status.commands_rejected == 2


def test_wrong_joint_names_and_gripper_and_stop(sim):
    q = sim.robot.q()
    m = JointTrajectory(joint_names=["a", "b", "c", "d", "e", "f"], times=np.array([0.0, 1.0]),
                        positions=np.stack([q, q]))
    (_, status), = sim.on_message("trajectory", m)
    assert not status.accepted and "joint_names" in status.detail
    (_, status), = sim.on_message("gripper", GripperCommand(action="position", position=5.0))
    assert not status.accepted and "opening" in status.detail
    (_, status), = sim.on_message("stop", Stop(reason="operator"))
    assert status.accepted and status.mode == "stopped" and status.reason == "operator"


def test_cycle_moves_the_disk(sim):
    sim.on_message("cycle", Scalar(value=1.0, unit="rad"))
    sim._truth_gate.reset()  # truth on the next tick
    after = [m for n, m in sim.on_tick() if n == "truth/disk_angle"][0]
    assert abs(after.value - 1.0) < 1e-6


def test_camera_renders_at_its_rate_in_sim_time(sim):
    cam = CAMERA.make_logic({"mode": "424x240"})
    frames = []
    for n, m in _run(sim, 1.0):
        if n == "state":
            frames += cam.on_message("state", m) or []
    depth = [m for n, m in frames if n == "depth"]
    assert 29 <= len(depth) <= 31
    d = depth[-1]
    assert d.data.shape == (240, 424) and d.data.dtype == np.uint16
    info = [m for n, m in frames if n == "camera_info"][-1]
    assert (info.width, info.height) == (424, 240) and info.fx > 0
    pts = [m for n, m in frames if n == "points"][-1].points
    assert pts.dtype == np.float32 and pts.shape[1] == 3 and np.all(pts[:, 2] > 0)
    pose = [m for n, m in frames if n == "pose"][-1]
    assert pose.header.frame_id == "base" and pose.child_frame_id == "d435_optical"
    cam.close()


def test_camera_renders_again_at_once_after_the_sim_restarts(sim):
    """A restarted sim starts its clock again: the camera's sim-time gate must not wait for the old time."""
    cam = CAMERA.make_logic({"mode": "424x240", "fps": 30.0})
    st = [m for n, m in _run(sim, 0.1) if n == "state"][-1]
    late, early = schemas.decode(schemas.encode(st)), schemas.decode(schemas.encode(st))
    late.header.stamp_ns, early.header.stamp_ns = 600_000_000_000, 10_000_000  # 600 s up, then restarted
    assert any(n == "depth" for n, _ in cam.handle("state", late))
    assert any(n == "depth" for n, _ in cam.handle("state", early))
    early.header.stamp_ns += 1_000_000  # 1 ms later: not due at 30 Hz
    assert cam.handle("state", early) == []
    cam.close()


def test_camera_refuses_a_state_of_another_cell(sim):
    cam = CAMERA.make_logic({"mode": "424x240"}, cell={"seed": 7})
    st = [m for n, m in sim.outputs() if n == "state"] or [m for n, m in _run(sim, 0.05) if n == "state"]
    assert cam.on_message("state", st[0]) is None
    cam.close()


def test_cell_pipeline_end_to_end(tmp_path):
    """sim_robot + depth_camera (paced) + recorder as real processes. Rates are read from the recording, in sim
    time: joint_states every 8 ms of sim time without a gap; depth_camera is paced, so every scene state its
    30 Hz schedule makes due is rendered (none dropped, however slow the machine); truth published. Wall time
    only bounds liveness."""
    from pbd.contract import RateGate
    from pbd.mcap_io import read_messages

    with Launch(ROOT / "pipelines" / "cell.yaml", "--record", tmp_path / "run", "--rerun", "none") as la:
        la.wait_alive(["sim_robot", "depth_camera", "recorder"], timeout=120)
        s = client(la.endpoint)
        counts = {"joint_states": 0, "depth": 0}
        subs = [s.declare_subscriber(f"pbd/cell/{node}/{name}",
                                     lambda _, name=name: counts.__setitem__(name, counts[name] + 1))
                for node, name in (("sim_robot", "joint_states"), ("depth_camera", "depth"))]
        assert wait_until(lambda: counts["joint_states"] >= 250 and counts["depth"] >= 15, 120), counts
        for x in subs:
            x.undeclare()
        s.close()
        la.signal(signal.SIGINT)
        assert la.wait(60) == 0, la.text()
    by_key: dict[str, list] = {}
    for m in read_messages(tmp_path / "run" / "run.mcap"):
        by_key.setdefault(m.key, []).append(m)
    js = by_key["pbd/cell/sim_robot/joint_states"]
    stamps = np.array([m.publish_time_ns for m in js])
    assert len(js) >= 250 and np.all(np.diff(stamps) == 8_000_000)  # 125 Hz of sim time, no sample missing
    assert [m.seq for m in js] == list(range(js[0].seq, js[0].seq + len(js)))  # no gap
    depth = by_key["pbd/cell/depth_camera/depth"]
    assert len(depth) >= 15 and [m.seq for m in depth] == list(range(depth[0].seq, depth[0].seq + len(depth)))
    # paced: the frames are exactly those the camera's 30 Hz sim-time schedule makes due among the states
    gate = RateGate(30.0)
    due = [m.publish_time_ns for m in by_key["pbd/cell/sim_robot/state"] if gate.due(m.publish_time_ns)]
    got = [m.publish_time_ns for m in depth]
    assert got == due[: len(got)] and len(due) - len(got) <= 1, (got[:5], due[:5])
    assert by_key.get("pbd/cell/sim_robot/truth/disk_angle")
    # honest rates: declared and achieved in sim time (and wall time), in summary.json and pbd info
    import json
    import subprocess
    import sys

    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    d = summary["rates"]["depth_camera"]["streams"]["out:depth"]
    assert d["declared_hz"] == 30.0 and d["paced"] and not d["short"] and abs(d["sim_hz"] - 30.0) < 1.5, d
    j = summary["rates"]["sim_robot"]["streams"]["out:joint_states"]
    assert j["declared_hz"] == 125.0 and j["sim_hz"] == pytest.approx(125.0, rel=1e-6) and j["wall_hz"] > 0
    assert summary["run"]["rtf"] > 0 and summary["run"]["paced"] == ["depth_camera"]
    assert summary["run"]["degraded"] is False, summary["run"]
    text = subprocess.run([sys.executable, "-m", "pbd.cli", "info", str(tmp_path / "run")], cwd=ROOT,
                          capture_output=True, text=True, timeout=120).stdout
    assert "run:      rtf" in text and "depth_camera/out:depth" in text and "not degraded" in text
