"""Commands the sim cannot take safely are refused up front with the reason, and the sim never resets
itself behind the user's back (issue 10, items 1-3)."""

import numpy as np
import pytest

import schemas
from nodes.sim_robot import NODE as SIM
from pbd.contract import FatalError
from schemas import JointServo, JointTrajectory, Scalar
from sim.robot import MAX_DISK_ANGLE, MAX_TRAJECTORY_POINTS, CommandRejected, SimUnstable


@pytest.fixture(scope="module")
def sim():
    return SIM.make_logic({"truth_hz": 10.0})


def _status(res):
    (name, st), = res
    assert name == "status"
    return st


@pytest.mark.parametrize("angle", [1e12, -1e12, MAX_DISK_ANGLE * 1.01])
def test_huge_cycle_angle_is_refused_and_the_sim_goes_on(sim, angle):
    t0 = sim.robot.time
    q0 = sim.robot.q().copy()
    st = _status(sim.on_message("cycle", Scalar(value=angle, unit="rad")))
    assert not st.accepted and "disk angle" in st.detail and "outside" in st.detail
    for _ in range(50):
        sim.on_tick()
    assert sim.robot.time > t0  # time went on, never back
    assert np.allclose(sim.robot.q(), q0, atol=1e-3)  # no teleport
    assert not sim.robot.warnings()


def test_a_large_but_safe_cycle_angle_is_taken(sim):
    st = _status(sim.on_message("cycle", Scalar(value=MAX_DISK_ANGLE, unit="rad")))
    assert st.accepted
    sim.on_tick()
    assert not sim.robot.warnings()


def test_a_trajectory_over_the_point_limit_is_refused_before_any_work(sim):
    k = MAX_TRAJECTORY_POINTS + 1
    names = list(sim.cell.arm_joint_names)
    msg = JointTrajectory(joint_names=names, times=np.arange(k) * 0.01, positions=np.tile(sim.robot.q(), (k, 1)))
    st = _status(sim.on_message("trajectory", schemas.decode(schemas.encode(msg))))
    assert not st.accepted and f"more than the {MAX_TRAJECTORY_POINTS}" in st.detail
    with pytest.raises(CommandRejected, match="one command may hold"):
        sim.robot.set_trajectory(msg.times, msg.positions)


def test_servo_with_6_names_and_3_positions_is_rejected_at_decoding(sim):
    body = schemas.core.msgpack.unpackb(schemas.encode(JointServo(joint_names=list(sim.cell.arm_joint_names),
                                                                  position=sim.robot.q())))
    body["position"] = {"d": "<f8", "s": [3], "b": np.zeros(3).tobytes()}
    with pytest.raises(schemas.SchemaError, match="joint_names has 6 entries but position has 3"):
        schemas.decode(schemas.core.msgpack.packb(body, use_bin_type=True), JointServo)


def test_mujoco_reset_is_loud_not_silent(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warnings to MUJOCO_LOG.TXT in the working directory
    logic = SIM.make_logic({})
    logic.on_tick()
    r = logic.robot
    j = r.model.joint(logic.cell.disk_joint)
    r.data.qpos[j.qposadr[0]] = 1e12  # what the huge cycle angle did before it was refused
    with pytest.raises(FatalError, match="reset the simulation"):
        logic.on_tick()
    with pytest.raises(SimUnstable):
        r.data.qvel[:] = np.inf
        r.step(1)
