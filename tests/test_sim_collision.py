"""The planners' collision model (sim.collision) against a full MuJoCo MjData of the same cell."""

import mujoco
import numpy as np
import pytest

from sim.cell import build_cell
from sim.collision import CollisionModel, HeldObject, geom_sets, unexpected_contacts
from sim.kinematics import Kinematics, inv_T, make_T


@pytest.fixture(scope="module")
def cell():
    return build_cell(seed=3)


def _reference_collisions(cell, q, opening=None, held=None, tol=2e-4):
    """Independent reference: full mj_forward on a fresh MjData, the documented filter written out per contact."""
    m = cell.model()
    d = mujoco.MjData(m)
    cell.reset_data(m, d)
    qadr = [m.joint(j).qposadr[0] for j in cell.arm_joint_names]
    d.qpos[qadr] = q
    if opening is not None:
        for j in cell.finger_joint_names:
            d.qpos[m.joint(j).qposadr[0]] = opening / 2
    for j in cell.pad_joint_names:
        d.qpos[m.joint(j).qposadr[0]] = 0.0
    if held is not None:
        mujoco.mj_kinematics(m, d)
        s = m.site(cell.tcp_site).id
        T = make_T(d.site_xmat[s].reshape(3, 3), d.site_xpos[s]) @ held.T_tcp_object
        a = m.joint(f"{held.name}_free").qposadr[0]
        q_wxyz = np.empty(4)
        mujoco.mju_mat2Quat(q_wxyz, T[:3, :3].reshape(-1))
        d.qpos[a:a + 3], d.qpos[a + 3:a + 7] = T[:3, 3], q_wxyz
    mujoco.mj_forward(m, d)
    body = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g])  # noqa: E731
    robot = set(cell.robot_body_names) | {"base_link"}
    grip = set(cell.gripper_body_names)
    pairs = set()
    for i in range(d.ncon):
        c = d.contact[i]
        b1, b2 = body(c.geom1), body(c.geom2)
        h1 = held is not None and b1 == held.name
        h2 = held is not None and b2 == held.name
        if not (b1 in robot or b2 in robot or h1 or h2):
            continue
        if (b1 in grip and h2) or (b2 in grip and h1):
            continue
        if c.dist < -tol:
            pairs.add(tuple(sorted((b1, b2))))
    return pairs


def test_agrees_with_full_mujoco_on_random_configurations(cell):
    cm = CollisionModel(cell)
    rng = np.random.default_rng(7)
    home = np.array(cell.params.robot.home_q)
    # half uniform over the joint ranges (mostly colliding), half near home (mostly free)
    Q = np.vstack([rng.uniform(cell.joint_position_lower, cell.joint_position_upper, size=(150, 6)),
                   home + rng.uniform(-0.8, 0.8, size=(150, 6))])
    got = cm.in_collision_batch(Q)
    n_coll = 0
    for q, g in zip(Q, got):
        ref = _reference_collisions(cell, q)
        assert g == bool(ref), (q, ref)
        assert {tuple(sorted((c.body1, c.body2))) for c in cm.contacts(q)} == ref
        n_coll += bool(ref)
    assert 60 < n_coll < 290, n_coll  # both outcomes well represented
    single = np.array([cm.in_collision(q) for q in Q])
    np.testing.assert_array_equal(single, got)
    np.testing.assert_array_equal(CollisionModel(cell, n_threads=2).in_collision_batch(Q), got)


def test_held_object_contacts_with_pads_are_allowed_but_not_with_the_world(cell):
    cm = CollisionModel(cell)
    name = cell.sample_body_names[0]
    home = np.array(cell.params.robot.home_q)
    # object centred between the pads, gripper closed onto it (pads touch/penetrate it): allowed
    held = HeldObject(name, make_T(np.diag([1.0, -1.0, -1.0]), (0.0, 0.0, 0.0)))
    opening = 2 * (cell.params.tray.sample_diameter / 2) / np.sin(cell.params.gripper.pad_half_angle) - 0.001
    assert not cm.in_collision(home, gripper_opening=opening, held_object=held)
    assert _reference_collisions(cell, home, opening, held) == set()
    # without the object attached nothing touches the pads either
    assert not cm.in_collision(home, gripper_opening=opening)
    # the same object hanging far below the TCP hits the table: counted
    low = HeldObject(name, make_T(np.eye(3), (0.0, 0.0, 0.30)))  # TCP at home is ~0.297 m above the table
    hits = cm.contacts(home, gripper_opening=opening, held_object=low)
    assert any({c.body1, c.body2} == {name, "table"} for c in hits), hits
    assert _reference_collisions(cell, home, opening, low) == {tuple(sorted((name, "table")))}


def test_known_configurations(cell):
    cm = CollisionModel(cell)
    home = np.array(cell.params.robot.home_q)
    assert not cm.in_collision(home)
    # shoulder lift pointing the arm down into the table
    q = home.copy()
    q[1] = 0.6
    hits = cm.contacts(q)
    assert any("table" in (c.body1, c.body2) for c in hits)
    assert all(c.distance < -cm.penetration_tolerance for c in hits)


def test_the_contact_rule(cell):
    """`unexpected_contacts`, the one rule shared by the collision model and the sim's protective stop."""
    m = cell.model()
    sets = geom_sets(m, cell)
    g = lambda name: m.geom(name).id  # noqa: E731
    pad, finger, link = g("pad_left_0"), g("finger_right_plate"), m.body("wrist_3_link").id
    link = int(np.nonzero(m.geom_bodyid == link)[0][0])
    s0, s1 = g("sample_0"), g("sample_1")
    table = int(np.nonzero(m.geom_bodyid == m.body("table").id)[0][0])
    g1 = np.array([pad, s0, pad, finger, s0, s1, link, s0, table])
    g2 = np.array([s0, finger, s1, s1, table, table, s0, s1, s1])
    #             held  held  other other held-world free-world link-held held-other free
    np.testing.assert_array_equal(unexpected_contacts(g1, g2, sets, held_index=0),
                                  [False, False, True, True, True, False, True, True, False])
    # nothing held: fingers/pads on any sample count, samples on the world do not
    np.testing.assert_array_equal(unexpected_contacts(g1, g2, sets, held_index=-1),
                                  [True, True, True, True, False, False, True, False, False])


def test_fingers_on_a_sample_that_is_not_held_collide(cell):
    cm = CollisionModel(cell)
    kin = Kinematics(cell)
    i = 4
    name, h, xy = cell.sample_body_names[i], cell.sample_heights[i], cell.sample_xy[i]
    top = cell.params.tray.plate_size[2] + h
    # closed gripper with its pads 5 mm down into the sample's top
    T = make_T(np.diag([1.0, -1.0, -1.0]), (xy[0], xy[1], top + cell.params.gripper.pad_height / 2 - 0.005))
    res = kin.ik(T, np.array(cell.params.robot.home_q))
    assert res.success
    closed = cell.params.gripper.opening_range[0]
    hits = cm.contacts(res.q, gripper_opening=closed)
    assert hits and all(name in (c.body1, c.body2) for c in hits)
    assert all({c.body1, c.body2} & set(cell.gripper_body_names) for c in hits)
    # the same contacts with that sample declared held are the grasp (the sample stays where it is)
    held = HeldObject(name, inv_T(kin.T_base_tcp(res.q)) @ cm.T_base_object(name))
    assert not cm.in_collision(res.q, gripper_opening=closed, held_object=held)


def test_clearance_and_geom_poses_are_public_and_consistent(cell):
    """`in_collision(..., clearance=c)` counts world contacts closer than c (not the robot's own), leaves the exact
    answer unchanged afterwards; `geom_poses` is the pose the query collides."""
    cm = CollisionModel(cell)
    home = np.array(cell.params.robot.home_q)
    assert not cm.in_collision(home)
    # lower the arm towards the table until it collides exactly, then step back: free, but near the table
    rng = np.random.default_rng(3)
    robot = set(cell.robot_body_names) | {"base_link"}
    found = False
    for _ in range(500):
        q = home + rng.uniform(-1.0, 1.0, 6)
        hits = cm.contacts(q)
        if not hits or not all({c.body1, c.body2} - robot for c in hits):  # only contacts with the world
            continue
        lo, hi = home, q  # free .. colliding
        if cm.in_collision(lo):
            continue
        for _ in range(30):
            mid = (lo + hi) / 2
            lo, hi = (lo, mid) if cm.in_collision(mid) else (mid, hi)
        found = True
        break
    assert found
    assert not cm.in_collision(lo)
    assert cm.in_collision(lo, clearance=0.005)  # within 5 mm of whatever it hit
    assert all(c.distance < 0.005 for c in cm.contacts(lo, clearance=0.005))
    assert not cm.in_collision(lo)  # the clearance does not stick
    np.testing.assert_array_equal(cm.in_collision_batch(np.vstack([lo, hi]), clearance=0.005), [True, True])
    with pytest.raises(ValueError):
        cm.in_collision(home, clearance=-1.0)
    xpos, xmat = cm.geom_poses(lo)
    m = cm.model
    d = mujoco.MjData(m)
    d.qpos[:] = cm.scene_qpos
    d.qpos[[m.joint(j).qposadr[0] for j in cell.arm_joint_names]] = lo
    mujoco.mj_kinematics(m, d)
    robot_geoms = cm.sets["robot"]
    np.testing.assert_allclose(xpos[robot_geoms], d.geom_xpos[robot_geoms], atol=1e-12)
    np.testing.assert_allclose(xmat[robot_geoms], d.geom_xmat.reshape(-1, 3, 3)[robot_geoms], atol=1e-12)


def test_holding_agrees_with_full_mujoco_near_contact(cell):
    """While holding a sample (pads closed on it: the grasp's contacts are always allowed and the model does not
    even generate them), every counted contact of the full MuJoCo reference is found and nothing else, over
    states around home where the held sample, fingers and arm meet the world and each other."""
    cm = CollisionModel(cell)
    name = cell.sample_body_names[1]
    held = HeldObject(name, make_T(np.diag([1.0, -1.0, -1.0]), (0.0, 0.0, 0.02)))
    opening = 2 * (cell.params.tray.sample_diameter / 2) / np.sin(cell.params.gripper.pad_half_angle) - 0.001
    rng = np.random.default_rng(11)
    home = np.array(cell.params.robot.home_q)
    Q = home + rng.uniform(-1.2, 1.2, size=(160, 6))
    got = cm.in_collision_batch(Q, opening, held)
    kinds = set()
    for q, g in zip(Q, got):
        ref = _reference_collisions(cell, q, opening, held)
        assert g == bool(ref), (q, ref)
        assert {tuple(sorted((c.body1, c.body2))) for c in cm.contacts(q, opening, held)} == ref
        kinds |= {"held" if name in p else "robot" for p in ref}
    assert kinds == {"held", "robot"}, kinds  # the held sample's own collisions are exercised
    assert 20 < int(got.sum()) < 150, int(got.sum())
    np.testing.assert_array_equal(np.array([cm.in_collision(q, opening, held) for q in Q]), got)
