"""The cell description (sim.cell / sim.mjcf): seeded quantities, frames, stepping without warnings, holes."""

import mujoco
import numpy as np
import pytest

from sim.cell import CellParams, build_cell, disk_angle_of, set_disk_angle
from sim.kinematics import inv_T, make_T, rotation_angle


@pytest.fixture(scope="module")
def cell():
    return build_cell(seed=0)


def test_seed_draws_disk_angle_and_sample_heights():
    cells = [build_cell(seed=s) for s in range(5)]
    angles = [c.disk_angle for c in cells]
    assert len(set(np.round(angles, 9))) == 5
    assert all(0.0 <= a < 2 * np.pi for a in angles)
    for c in cells:
        assert np.all((c.sample_heights >= 0.020) & (c.sample_heights <= 0.040))
    assert not np.allclose(cells[0].sample_heights, cells[1].sample_heights)
    again = build_cell(seed=2)
    assert again.disk_angle == cells[2].disk_angle and again.xml == cells[2].xml


def test_hole_poses_follow_the_disk_angle():
    for seed in (0, 1):
        c = build_cell(seed=seed)
        m = c.model()
        d = mujoco.MjData(m)
        c.reset_data(m, d)
        assert disk_angle_of(m, d, c) == pytest.approx(c.disk_angle)
        T = c.hole_poses()
        for i, name in enumerate(c.hole_site_names):
            s = m.site(name).id
            np.testing.assert_allclose(d.site_xpos[s], T[i, :3, 3], atol=1e-9)
            np.testing.assert_allclose(d.site_xmat[s].reshape(3, 3), T[i, :3, :3], atol=1e-9)
            assert T[i, 2, 3] == pytest.approx(c.disk_top_z)
    # the first hole of two seeds sits at different places
    a, b = build_cell(seed=0).hole_poses()[0], build_cell(seed=1).hole_poses()[0]
    assert np.linalg.norm(a[:3, 3] - b[:3, 3]) > 1e-3


def test_set_disk_angle_moves_holes_and_carries_samples(cell):
    m = cell.model()
    d = mujoco.MjData(m)
    cell.reset_data(m, d)
    name = cell.sample_body_names[0]
    a = m.joint(f"{name}_free").qposadr[0]
    T_h = cell.hole_poses()[1]
    d.qpos[a:a + 3] = T_h[:3, 3] + np.array([0, 0, cell.platen_top_z - cell.disk_top_z + cell.sample_heights[0] / 2])
    mujoco.mj_forward(m, d)
    new = cell.disk_angle + 0.7
    set_disk_angle(m, d, cell, new)
    T_new = cell.hole_poses(new)
    s = m.site(cell.hole_site_names[1]).id
    np.testing.assert_allclose(d.site_xpos[s], T_new[1, :3, 3], atol=1e-9)
    np.testing.assert_allclose(d.xpos[m.body(name).id][:2], T_new[1, :2, 3], atol=1e-9)
    # a sample on the tray stays where it is
    other = m.body(cell.sample_body_names[1]).id
    np.testing.assert_allclose(d.xpos[other][:2], cell.sample_xy[1], atol=1e-9)


def test_scene_steps_two_seconds_without_warnings(cell):
    m = cell.model()
    d = mujoco.MjData(m)
    cell.reset_data(m, d)
    mujoco.mj_step(m, d, nstep=int(2.0 / m.opt.timestep))
    assert [w.number for w in d.warning] == [0] * len(d.warning)
    # samples settled upright on the tray
    for name, h, xy in zip(cell.sample_body_names, cell.sample_heights, cell.sample_xy):
        b = m.body(name).id
        assert d.xpos[b][2] == pytest.approx(cell.params.tray.plate_size[2] + h / 2, abs=2e-4)
        np.testing.assert_allclose(d.xpos[b][:2], xy, atol=1e-4)
        assert d.xmat[b][8] > 0.9999


def test_camera_is_the_documented_d435_mount(cell):
    m = cell.model()
    d = mujoco.MjData(m)
    cell.reset_data(m, d)
    cam = m.camera(cell.camera_name)
    assert m.cam_fovy[cam.id] == pytest.approx(58.0)  # MuJoCo stores fovy in degrees
    assert m.vis.global_.offwidth >= 848 and m.vis.global_.offheight >= 480
    s = m.site(cell.flange_site).id
    T_bf = make_T(d.site_xmat[s].reshape(3, 3), d.site_xpos[s])
    T_bc = make_T(d.cam_xmat[cam.id].reshape(3, 3), d.cam_xpos[cam.id])
    np.testing.assert_allclose(inv_T(T_bf) @ T_bc, cell.T_flange_camera, atol=1e-9)
    # the optical axis (+z optical = -z MuJoCo) points roughly along the tool (+z flange), tilted by the mount
    z_opt = cell.T_flange_optical[:3, 2]
    assert np.degrees(np.arccos(z_opt[2])) == pytest.approx(np.degrees(cell.params.camera.tilt))
    np.testing.assert_allclose(cell.T_flange_optical[:3, :3], cell.T_flange_camera[:3, :3] @ np.diag([1, -1, -1]))
    # off-centre mount
    assert cell.T_flange_camera[0, 3] > 0.05


def _lowering_model(cell, sample):
    """The cell plus a mocap 'hand' welded to ``sample``: stiff in rotation, compliant in translation, so the
    sample is held upright and pushed down with a bounded force."""
    spec = mujoco.MjSpec.from_string(cell.xml)
    spec.worldbody.add_body(name="hand", mocap=True)
    e = spec.add_equality(type=mujoco.mjtEq.mjEQ_WELD, name1="hand", name2=sample, objtype=mujoco.mjtObj.mjOBJ_BODY)
    e.solref = [0.03, 1.0]
    data = np.array(e.data)
    data[:11] = [0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 100.0]  # anchor, relpos, relquat (identity), torquescale
    e.data = data
    return spec.compile()


def _lower_into_hole(cell, offset):
    """Hold the shortest sample upright 3 mm above hole 2, offset radially by ``offset`` [m], and lower it at
    20 mm/s to 20 mm below the disk top; returns (bottom height - disk top [m], sample height [m], warnings)."""
    i = int(np.argmin(cell.sample_heights))
    name, h = cell.sample_body_names[i], cell.sample_heights[i]
    m = _lowering_model(cell, name)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    T = cell.hole_poses()[2]
    p0 = T[:3, 3] + T[:3, 0] * offset + np.array([0, 0, h / 2 + 0.003])
    a = m.joint(f"{name}_free").qposadr[0]
    d.qpos[a:a + 3], d.qpos[a + 3:a + 7] = p0, (1, 0, 0, 0)
    d.mocap_pos[0], d.mocap_quat[0] = p0, (1, 0, 0, 0)
    mujoco.mj_forward(m, d)
    z_end = cell.disk_top_z - 0.020 + h / 2
    while d.time < 2.0:
        d.mocap_pos[0, 2] = max(p0[2] - 0.02 * d.time, z_end)
        mujoco.mj_step(m, d)
    b = m.body(name).id
    return d.xpos[b][2] - h / 2 - cell.disk_top_z, h, [w.number for w in d.warning]


@pytest.mark.parametrize("offset", [0.0, 0.00025])
def test_aligned_sample_goes_into_the_hole(cell, offset):
    depth, h, warn = _lower_into_hole(cell, offset)
    assert warn == [0] * len(warn)
    # it goes down to the platen: bottom below the disk top by the disk thickness + gap, most of its height
    assert depth < -0.8 * h
    assert depth == pytest.approx(cell.platen_top_z - cell.disk_top_z, abs=5e-4)


@pytest.mark.parametrize("offset", [0.001, -0.001])
def test_sample_one_mm_off_axis_rests_on_the_rim(cell, offset):
    depth, h, warn = _lower_into_hole(cell, offset)
    assert warn == [0] * len(warn)
    assert -2e-4 < depth < 1e-3  # on the top surface, no false penetration


def test_params_are_plain_frozen_dataclasses():
    p = CellParams()
    with pytest.raises(Exception):
        p.timestep = 0.001  # type: ignore[misc]
    c = build_cell(CellParams(machine=CellParams().machine.__class__(n_holes=5)), seed=0)
    assert len(c.hole_site_names) == 5 and c.hole_poses().shape == (5, 4, 4)
    T = c.hole_poses()
    ang = np.arctan2(T[:, 1, 3] - c.params.machine.center_xy[1], T[:, 0, 3] - c.params.machine.center_xy[0])
    np.testing.assert_allclose(np.mod(np.diff(ang), 2 * np.pi), 2 * np.pi / 5, atol=1e-12)
    assert rotation_angle(T[1, :3, :3], T[0, :3, :3]) == pytest.approx(2 * np.pi / 5)


def test_cell_id_does_not_depend_on_where_the_meshes_are_installed():
    """A recording made in another checkout (another venv path) must still match this description."""
    import re

    from sim.cell import mjcf_digest

    cell = build_cell(seed=0)
    here = re.search(r'meshdir="([^"]*)"', cell.xml).group(1)
    assert here and mjcf_digest(cell.xml) == mjcf_digest(cell.xml.replace(here, "/elsewhere/robot_meshes"))
    assert mjcf_digest(cell.xml) != mjcf_digest(cell.xml.replace('timestep="0.002"', 'timestep="0.001"'))
    assert cell.id == f"seed=0;mjcf={mjcf_digest(cell.xml)}" and build_cell(seed=0).id == cell.id
