"""pinocchio kinematics (sim.kinematics) against MuJoCo's model of the same cell."""

import mujoco
import numpy as np
import pytest

from sim.cell import build_cell
from sim.kinematics import Kinematics, R_from_quat_wxyz, make_T, quat_wxyz_from_R, rotation_angle, rpy_to_R


@pytest.fixture(scope="module")
def cell():
    return build_cell()


@pytest.fixture(scope="module")
def kin(cell):
    return Kinematics(cell)


def _site_T(model, data, name):
    s = model.site(name).id
    return make_T(data.site_xmat[s].reshape(3, 3), data.site_xpos[s])


def test_fk_matches_mujoco_over_random_configurations(cell, kin):
    m = cell.model()
    d = mujoco.MjData(m)
    cell.reset_data(m, d)
    qadr = [m.joint(j).qposadr[0] for j in cell.arm_joint_names]
    cam = m.camera(cell.camera_name).id
    rng = np.random.default_rng(1)
    Q = rng.uniform(cell.joint_position_lower, cell.joint_position_upper, size=(200, 6))
    worst_p, worst_r = 0.0, 0.0
    for q in Q:
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)  # camera poses are not part of mj_kinematics
        for site, frame in ((cell.flange_site, "flange"), (cell.tcp_site, "tcp")):
            T_mj = _site_T(m, d, site)
            T_pin = kin.frame_pose(q, frame)
            worst_p = max(worst_p, np.linalg.norm(T_mj[:3, 3] - T_pin[:3, 3]))
            worst_r = max(worst_r, rotation_angle(T_mj[:3, :3], T_pin[:3, :3]))
        T_cam = make_T(d.cam_xmat[cam].reshape(3, 3), d.cam_xpos[cam])
        T_pin = kin.frame_pose(q, "camera")
        worst_p = max(worst_p, np.linalg.norm(T_cam[:3, 3] - T_pin[:3, 3]))
        worst_r = max(worst_r, rotation_angle(T_cam[:3, :3], T_pin[:3, :3]))
    assert worst_p < 1e-4, worst_p
    assert worst_r < 1e-4, worst_r


def test_base_frame_is_mujoco_world_and_fk_is_the_urdf(cell, kin):
    # at q = 0 the UR5 stretches along +x of base_link: tool0 at x = 0.425 + 0.39225,
    # y = 0.13585 - 0.1197 + 0.093 + 0.0823, z = 0.089159 - 0.09465 (URDF joint origins); MuJoCo agrees (test above)
    T = kin.fk(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [0.81725, 0.19145, 0.089159 - 0.09465], atol=1e-6)
    T_tcp = kin.T_base_tcp(np.zeros(6))
    np.testing.assert_allclose(T_tcp, T @ cell.T_flange_tcp, atol=1e-12)


def test_jacobian_matches_finite_differences(cell, kin):
    q = np.array(cell.params.robot.home_q) + np.array([0.1, -0.2, 0.3, 0.1, 0.2, -0.3])
    J = kin.jacobian(q, "tcp", reference="base")
    eps = 1e-6
    T0 = kin.T_base_tcp(q)
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = eps
        T1 = kin.T_base_tcp(q + dq)
        np.testing.assert_allclose((T1[:3, 3] - T0[:3, 3]) / eps, J[:3, i], atol=1e-5)
        dR = T1[:3, :3] @ T0[:3, :3].T
        w = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2 / eps
        np.testing.assert_allclose(w, J[3:, i], atol=1e-5)


def test_ik_reaches_reachable_poses(cell, kin):
    rng = np.random.default_rng(2)
    home = np.array(cell.params.robot.home_q)
    for _ in range(20):
        q_true = home + rng.uniform(-0.4, 0.4, size=6)
        T = kin.T_base_tcp(q_true)
        res = kin.ik(T, home)
        assert res.success, res
        T_got = kin.T_base_tcp(res.q)
        assert np.linalg.norm(T_got[:3, 3] - T[:3, 3]) < 1e-5
        assert rotation_angle(T_got[:3, :3], T[:3, :3]) < 1e-4


def test_quaternion_convention_is_wxyz():
    R = rpy_to_R((0.3, -0.2, 1.1))
    q = quat_wxyz_from_R(R)
    q_mj = np.empty(4)
    mujoco.mju_mat2Quat(q_mj, R.reshape(-1))
    np.testing.assert_allclose(q, q_mj * np.sign(q_mj[0]), atol=1e-12)
    np.testing.assert_allclose(R_from_quat_wxyz(q), R, atol=1e-12)
