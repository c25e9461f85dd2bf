"""The conservative sphere filter (nodes.planning.fastcheck) against the exact CollisionModel (which agrees with
MuJoCo): batched FK equals MuJoCo's, the spheres contain the collision geometry, and every configuration the exact
model calls in collision (random ones and ones within millimetres of a contact) the filter flags too."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from nodes.planning.demos import DemoGenerator
from nodes.planning.fastcheck import FastChecker, cover_convex, geom_vertices
from nodes.planning.scene import PlanningScene
from sim.cell import build_cell
from sim.collision import CollisionModel


@pytest.fixture(scope="module")
def cell():
    return build_cell(seed=0)


@pytest.fixture(scope="module")
def cm(cell):
    return CollisionModel(cell)


@pytest.fixture(scope="module")
def fc(cm):
    return FastChecker(cm)


@pytest.fixture(scope="module")
def demo(cell):
    return DemoGenerator(PlanningScene(cell)).generate(np.random.default_rng(0))


def _random_q(cell, rng, n):
    lo, hi = np.array(cell.joint_position_lower), np.array(cell.joint_position_upper)
    return rng.uniform(np.maximum(lo, -np.pi), np.minimum(hi, np.pi), (n, 6))


def test_cover_contains_the_convex_hull():
    rng = np.random.default_rng(0)
    V = rng.normal(size=(40, 3)) * [0.2, 0.05, 0.03]
    c, r = cover_convex(V, 0.03)
    w = rng.dirichlet(np.ones(len(V)), 5000)  # random points of the hull
    P = w @ V
    assert np.all(np.min(np.linalg.norm(P[:, None] - c[None], axis=2) - r[None], axis=1) <= 1e-12)


def test_batched_fk_and_spheres_contain_the_geometry(cell, cm, fc, demo):
    rng = np.random.default_rng(1)
    Q = _random_q(cell, rng, 20)
    for opening, held in ((demo.opening_free, None), (demo.opening_grasp, demo.held)):
        fc.set_attachment(opening, held)
        C, r = fc.spheres(Q)
        m = cm.model
        for k, q in enumerate(Q):
            xpos, xmat = cm.geom_poses(q, opening, held)
            geoms = list(fc.geoms) + ([] if held is None else list(np.nonzero(
                cm.sets["sample_index"] == cell.sample_body_names.index(held.name))[0]))
            for g in geoms:
                V = geom_vertices(m, g) @ xmat[g].T + xpos[g]   # the geometry's hull vertices
                inside = np.min(np.linalg.norm(V[:, None] - C[k][None], axis=2) - r[None], axis=1)
                assert np.all(inside <= 1e-9), (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g), inside.max())


def _near_contacts(cm, q_free, q_coll, opening, held, steps=25):
    """Bisect the segment from a free to a colliding state: the last free and first colliding states (within
    about |dq| / 2^steps of the contact)."""
    lo, hi = q_free, q_coll
    for _ in range(steps):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if cm.in_collision(mid, opening, held) else (mid, hi)
    return lo, hi


@pytest.mark.parametrize("clearance", [0.0, 0.01])
def test_every_exact_collision_is_flagged(cell, cm, fc, demo, clearance):
    rng = np.random.default_rng(2)
    for opening, held in ((demo.opening_free, None), (demo.opening_grasp, demo.held)):
        fc.set_attachment(opening, held)
        Q = np.vstack([_random_q(cell, rng, 1500),
                       np.clip(demo.q[rng.integers(0, len(demo.q), 1500)] + rng.normal(0, 0.2, (1500, 6)),
                               cell.joint_position_lower, cell.joint_position_upper)])
        exact = cm.in_collision_batch(Q, opening, held, clearance=clearance)
        assert 0.1 < exact.mean() < 0.95
        near = []
        free_idx, coll_idx = np.nonzero(~exact)[0], np.nonzero(exact)[0]
        for a, b in zip(rng.choice(free_idx, 60), rng.choice(coll_idx, 60)):
            near.extend(_near_contacts(cm, Q[a], Q[b], opening, held))
        N = np.array(near)
        Q = np.vstack([Q, N])
        exact = np.concatenate([exact, cm.in_collision_batch(N, opening, held, clearance=clearance)])
        got = fc.check(Q, clearance=clearance)
        assert not np.any(exact & got.cell_free), "a configuration in collision was called free"
        assert got.voxel_free.all()  # no obstacle map


def test_the_obstacle_map_is_checked_with_the_spheres(cell, fc, demo):
    fc.set_attachment(demo.opening_free, None)
    q = demo.q[0]
    C, r = fc.spheres(q[None])
    k = int(np.argmax(r))
    vox = C[0, k] + [0.0, 0.0, r[k] + 0.005]   # 5 mm above the largest sphere
    fc.set_obstacles(vox[None], 0.01)
    try:
        assert not fc.check(q[None]).voxel_free[0]
        fc.set_obstacles(vox[None] + [0.0, 0.0, 1.0], 0.01)
        d = np.min(np.linalg.norm(C[0] - (vox + [0, 0, 1.0]), axis=1) - r)
        assert fc.check(q[None]).voxel_free[0] == (d > 0.01 * np.sqrt(3) / 2 + 0.011)
    finally:
        fc.set_obstacles(None)


def test_a_scene_with_the_filter_answers_exactly(cell, demo):
    """PlanningScene(fast_filter=True): the filter only skips exact checks; every verdict is the exact model's."""
    from nodes.planning.scene import SceneParams

    sc = PlanningScene(cell, SceneParams(fast_filter=True))
    cm = CollisionModel(cell)
    rng = np.random.default_rng(4)
    Q = np.clip(demo.q[rng.integers(0, len(demo.q), 400)] + rng.normal(0, 0.15, (400, 6)),
                cell.joint_position_lower, cell.joint_position_upper)
    for opening, held in ((demo.opening_free, None), (demo.opening_grasp, demo.held)):
        sc.set_attachment(opening, held)
        e0 = sc.exact_checks
        got = sc.valid_batch(Q)
        np.testing.assert_array_equal(got, ~cm.in_collision_batch(Q, opening, held))
        assert sc.exact_checks - e0 < len(Q)  # some states were cleared without the exact model
        np.testing.assert_array_equal([sc.valid(q) for q in Q[:50]], got[:50])
        sc.planning_clearance(True)
        np.testing.assert_array_equal(sc.valid_batch(Q), ~cm.in_collision_batch(Q, opening, held, clearance=0.01))
        sc.planning_clearance(False)
