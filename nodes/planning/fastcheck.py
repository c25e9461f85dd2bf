"""A fast, vectorized, *conservative* collision filter for the planners (the broad phase in front of the exact
`sim.collision.CollisionModel`).

Geometry (all from the cell's own MuJoCo model, as `CollisionModel` collides it):

* every robot geom (convex hull of a link mesh, box, cylinder) and the held sample (a cylinder) is covered by
  spheres: the convex shape is cut into slabs along its main axis, and each slab's piece (a convex polytope: the
  hull's vertices inside the slab plus its edges' crossings of the slab planes) lies inside the ball around those
  points (a ball is convex), enlarged by ``FastCheckParams.margin``. Cylinders are replaced by a circumscribed
  prism first. So the spheres contain the exact geometry;
* spheres are posed by batched forward kinematics of the model's own body tree (numpy, many configurations at
  once, hinge/slide joints as MuJoCo defines them);
* the static environment (table, tray, machine, carrier disk pieces) is voxelised conservatively (a grid node is
  occupied when the geometry comes within half a cell diagonal of it) on a grid of ``grid`` [m] and turned into a
  distance grid (`scipy.ndimage.distance_transform_edt`); a lower bound of a point's distance to the environment is
  ``D[g] - |p - g| - h sqrt(3) / 2`` at its nearest node g (1-Lipschitz), -inf outside the grid; the floor plane
  is analytic;
* the samples that are not held: exact point-to-cylinder distances;
* the robot against itself: sphere pairs of the geom pairs MuJoCo can generate (not the same or parent/child weld
  bodies, no ``<exclude>``), between parts that move relative to each other; pairs rigidly attached to each other
  (wrist 3, flange, camera, fingers at a fixed opening, the held sample) are decided once per attachment with the
  exact model; the held sample against the fingers/pads is allowed (the grasp);
* the obstacle map (occupied voxel centres, `set_obstacles`): a distance grid on the map's own lattice.

`FastChecker.check(Q)` returns, per configuration, whether it is *certainly* free in the cell (``cell_free``:
every sphere clear by its radius, plus ``clearance`` [m] from the world) and clear of the obstacle map
(``voxel_free``). cell_free False means "maybe in collision": the caller asks the exact model. The voxel test is
decided by the spheres alone (the map is itself a voxel approximation). Frames: base; units m, rad.

* pairs whose relative pose depends on one or two arm joints only (base/shoulder, base/upper arm, wrist 1/wrist 3,
  forearm/wrist 2, ...; and the shoulder and upper arm against the world) are not sphere-checked: their exact
  MuJoCo distance is tabulated once per cell over those joints (`JointTable`, periodic grid, a model copy in which
  only that pair collides, contact margin ``table_margin``), and looked up with a Lipschitz bound
  (``T[node] - sum_j L_j |q_j - node_j|``, L_j from the joint anchors' chain): these pairs sit a few millimetres
  apart by construction, below any sphere cover's inflation.

Status (`nodes.planning.bench.bench_fastcheck`, 1000 states per attachment): no missed collision; it clears
about 72 % of the exactly free states (false-positive rate about 28 %). Cost: building the tables and grids takes
about 10 s per cell (cached per process); a call costs about 0.5-1 ms for one state and about 100 us per state in
batches of 20, i.e. more than MuJoCo's exact check here (50-80 us per state), so `PlanningScene` leaves it off by
default (``SceneParams.fast_filter``). What remains to make it pay: fewer numpy calls per query (the FK loop over
bodies and the per-part gathers dominate), tighter sphere covers for the remaining 3-joint pairs
(forearm/camera, forearm/flange).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull

from sim.collision import CollisionModel, HeldObject


@dataclass(frozen=True)
class FastCheckParams:
    """slab: thickness [m] of the slabs each convex geom is cut into (one sphere per slab). margin: added to every
    sphere radius [m]. grid: spacing [m] of the environment's distance grid. grid_lo / grid_hi: its box [m] in the
    base frame (spheres outside it are "maybe in collision"). prism_sides: sides of the prism that replaces a
    cylinder. table_slack: target Lipschitz slack [m] of the joint-space distance tables (sets their step, between
    0.005 and 0.05 rad); table_margin: distances tabulated up to this [m]; max_table_joints: pairs whose relative
    pose depends on at most this many arm joints (1 or 2) are tabulated instead of sphere-checked."""

    slab: float = 0.035
    margin: float = 1e-3
    grid: float = 0.01
    grid_lo: tuple[float, float, float] = (-1.1, -1.1, -0.3)
    grid_hi: tuple[float, float, float] = (1.1, 1.1, 1.2)
    prism_sides: int = 16
    table_slack: float = 0.004
    table_margin: float = 0.05
    max_table_joints: int = 2


# ---------------------------------------------------------------------------------------------------------------
# sphere covers of convex shapes
# ---------------------------------------------------------------------------------------------------------------

def cover_convex(V: np.ndarray, slab: float, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Spheres (centres (n, 3), radii (n,)) [m] whose union contains the convex hull of the points ``V`` (k, 3):
    one per slab of thickness <= ``slab`` along the main axis, each around the slab's piece of the hull."""
    V = np.asarray(V, dtype=float)
    c0 = V.mean(0)
    _, _, Vt = np.linalg.svd(V - c0, full_matrices=False)
    u = Vt[0]
    s = (V - c0) @ u
    try:
        simp = ConvexHull(V).simplices
        E = np.unique(np.sort(np.vstack([simp[:, [0, 1]], simp[:, [1, 2]], simp[:, [0, 2]]]), axis=1), axis=0)
    except Exception:  # degenerate (flat) point set: every pair is an edge candidate
        i, j = np.triu_indices(len(V), 1)
        E = np.stack([i, j], 1)
    a, b = float(s.min()), float(s.max())
    n = max(1, int(np.ceil((b - a) / slab - 1e-9)))
    cuts = np.linspace(a, b, n + 1)
    sa, sb = s[E[:, 0]], s[E[:, 1]]
    centres, radii = [], []
    for k in range(n):
        lo, hi = cuts[k], cuts[k + 1]
        pts = [V[(s >= lo - 1e-12) & (s <= hi + 1e-12)]]
        for plane in (lo, hi):
            m = (sa - plane) * (sb - plane) < 0
            t = (plane - sa[m]) / (sb[m] - sa[m])
            pts.append(V[E[m, 0]] + t[:, None] * (V[E[m, 1]] - V[E[m, 0]]))
        P = np.vstack(pts)
        c = (P.min(0) + P.max(0)) / 2
        centres.append(c)
        radii.append(float(np.max(np.linalg.norm(P - c, axis=1))) + margin)
    return np.array(centres), np.array(radii)


def prism(radius: float, half_height: float, sides: int) -> np.ndarray:
    """Vertices (2 sides, 3) of a prism about the z axis that contains the cylinder (radius, half height) [m]."""
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    R = radius / np.cos(np.pi / sides)
    ring = np.stack([R * np.cos(a), R * np.sin(a)], 1)
    return np.vstack([np.c_[ring, np.full(sides, -half_height)], np.c_[ring, np.full(sides, half_height)]])


def geom_vertices(model: mujoco.MjModel, g: int, sides: int = 16) -> np.ndarray | None:
    """Vertices (k, 3) in geom ``g``'s frame whose convex hull contains the geom (mesh: its vertices, MuJoCo
    collides their hull; box: corners; cylinder/capsule: a circumscribed prism/box), None for other types."""
    t = model.geom_type[g]
    size = model.geom_size[g]
    if t == mujoco.mjtGeom.mjGEOM_MESH:
        mid = model.geom_dataid[g]
        v0, nv = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        return model.mesh_vert[v0:v0 + nv].astype(float)
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        return np.array([(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * size
    if t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return prism(size[0], size[1], sides)
    if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return prism(size[0], size[1] + size[0], sides)
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return prism(size[0], size[0], sides)
    return None


# ---------------------------------------------------------------------------------------------------------------
# batched kinematics of the model's body tree
# ---------------------------------------------------------------------------------------------------------------

def _quat_R(q: np.ndarray) -> np.ndarray:
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, dtype=float))
    return R.reshape(3, 3)


_EYE3 = np.eye(3)


def _axis_angle(axis: np.ndarray, th: np.ndarray) -> np.ndarray:
    """Rotation matrices (K, 3, 3) about the unit ``axis`` by the angles ``th`` (K,)."""
    x, y, z = axis
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    KK = K @ K
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return _EYE3 + s * K + (1 - c) * KK


class BodyTreeFK:
    """Forward kinematics of the bodies ``bodies`` (a subtree hanging from a static body, parents first) of a
    MuJoCo model for many configurations at once: ``pose(qpos_of_joint) -> (R (K, B, 3, 3), p (K, B, 3))``."""

    def __init__(self, model: mujoco.MjModel, bodies: list[int], xpos0: np.ndarray, xmat0: np.ndarray):
        self.bodies = list(bodies)
        self.index = {b: i for i, b in enumerate(self.bodies)}
        self.parent = [model.body_parentid[b] for b in self.bodies]
        self.static = {}  # poses of static parents (world-welded), from a reference kinematics pass
        for p in self.parent:
            if p not in self.index:
                self.static[p] = (xmat0[p].reshape(3, 3).copy(), xpos0[p].copy())
        self.off_R = [_quat_R(model.body_quat[b]) for b in self.bodies]
        self.off_p = [model.body_pos[b].copy() for b in self.bodies]
        self.joint = []
        for b in self.bodies:
            n = model.body_jntnum[b]
            if n == 0:
                self.joint.append(None)
                continue
            if n > 1:
                raise ValueError(f"body {model.body(b).name} has {n} joints; one is supported")
            j = model.body_jntadr[b]
            self.joint.append((int(j), int(model.jnt_type[j]), model.jnt_axis[j].copy(), model.jnt_pos[j].copy()))

    def pose(self, joint_values: dict[int, np.ndarray], K: int) -> tuple[np.ndarray, np.ndarray]:
        """World rotations (K, B, 3, 3) and positions (K, B, 3) of the bodies for joint values (joint id ->
        (K,) array, rad or m)."""
        B = len(self.bodies)
        Rs = np.empty((K, B, 3, 3))
        ps = np.empty((K, B, 3))
        for i, b in enumerate(self.bodies):
            p = self.parent[i]
            if p in self.index:
                Rp, pp = Rs[:, self.index[p]], ps[:, self.index[p]]
            else:
                Rs0, ps0 = self.static[p]
                Rp, pp = np.broadcast_to(Rs0, (K, 3, 3)), np.broadcast_to(ps0, (K, 3))
            R = Rp @ self.off_R[i]
            pos = pp + Rp @ self.off_p[i]
            jt = self.joint[i]
            if jt is not None:
                j, typ, axis, jpos = jt
                v = joint_values[j]
                if typ == mujoco.mjtJoint.mjJNT_HINGE:
                    Rj = _axis_angle(axis, v)
                    # rotation about the axis through jpos: x -> jpos + Rj (x - jpos)
                    if np.any(jpos):
                        pos = pos + np.einsum("kij,kj->ki", R, jpos - np.einsum("kij,j->ki", Rj, jpos))
                    R = R @ Rj
                elif typ == mujoco.mjtJoint.mjJNT_SLIDE:
                    pos = pos + np.einsum("kij,j->ki", R, axis) * v[:, None]
                else:
                    raise ValueError("only hinge and slide joints are supported")
            Rs[:, i], ps[:, i] = R, pos
        return Rs, ps


# ---------------------------------------------------------------------------------------------------------------
# distance grids
# ---------------------------------------------------------------------------------------------------------------

class DistanceGrid:
    """Unsigned distance [m] from grid nodes to the nearest occupied node, with the conservative point lookup
    ``lower_bound(P) = D[g] - |P - g| - slack`` (``slack``: how far an obstacle point may lie from its occupied
    node); for points outside the grid -inf, unless ``complete`` (every obstacle lies in the grid: then the bound
    at the nearest node holds there too)."""

    def __init__(self, occupied: np.ndarray, lo: np.ndarray, h: float, slack: float, complete: bool = False):
        self.lo, self.h, self.slack = np.asarray(lo, dtype=float), float(h), float(slack)
        self.complete = bool(complete)
        occ_idx = np.argwhere(occupied)
        self.occ_lo = self.lo + h * (occ_idx.min(0) if len(occ_idx) else 0)
        self.occ_hi = self.lo + h * (occ_idx.max(0) if len(occ_idx) else 0)
        self.shape = np.array(occupied.shape)
        if occupied.any():
            self.D = ndimage.distance_transform_edt(~occupied, sampling=h).astype(np.float32)
        else:
            self.D = np.full(occupied.shape, np.float32(1e3))

    def lower_bound(self, P: np.ndarray) -> np.ndarray:
        """Lower bounds (...,) of the distance [m] from the points ``P`` (..., 3) to the occupied geometry."""
        f = (P - self.lo) / self.h
        idx = np.rint(f).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < self.shape), axis=-1)
        idx = np.clip(idx, 0, self.shape - 1)
        d = self.D[idx[..., 0], idx[..., 1], idx[..., 2]].astype(float)
        d -= np.linalg.norm(f - idx, axis=-1) * self.h + self.slack
        if not self.complete:
            return np.where(inside, d, -np.inf)
        # every obstacle lies in the box of the occupied nodes (within the slack): a bound far from the grid
        box = np.linalg.norm(np.maximum(np.maximum(self.occ_lo - P, P - self.occ_hi), 0.0), axis=-1) - self.slack
        return np.maximum(d, box)


def _box_distance(P: np.ndarray, R: np.ndarray, c: np.ndarray, half: np.ndarray) -> np.ndarray:
    L = (P - c) @ R
    return np.linalg.norm(np.maximum(np.abs(L) - half, 0.0), axis=-1)


def _cylinder_distance(P: np.ndarray, R: np.ndarray, c: np.ndarray, radius: float, half: float) -> np.ndarray:
    """Distance (>= 0 outside, <= 0 inside) from points P (..., 3) to a cylinder (axis R[:, 2], centre c)."""
    L = (P - c) @ R
    dr = np.linalg.norm(L[..., :2], axis=-1) - radius
    dz = np.abs(L[..., 2]) - half
    out = np.sqrt(np.maximum(dr, 0) ** 2 + np.maximum(dz, 0) ** 2)
    return out + np.minimum(np.maximum(dr, dz), 0.0)


def _hull_planes(V: np.ndarray) -> np.ndarray:
    """Outward facet planes (F, 4) (n, -b with n.x <= b inside) of the convex hull of V."""
    eq = ConvexHull(V).equations  # n.x + d <= 0 inside, n unit
    return eq


def voxelise_environment(model: mujoco.MjModel, geoms: np.ndarray, xpos: np.ndarray, xmat: np.ndarray,
                         lo: np.ndarray, h: float, shape: tuple[int, int, int]) -> np.ndarray:
    """Occupancy (shape) of the grid nodes ``lo + h * index`` within ``h sqrt(3) / 2`` of the geoms (boxes,
    cylinders, convex meshes; for a mesh a lower bound of the distance is used, so the set is a superset)."""
    occ = np.zeros(shape, dtype=bool)
    thr = h * np.sqrt(3) / 2
    for g in geoms:
        t = model.geom_type[g]
        R, c = xmat[g], xpos[g]
        V = geom_vertices(model, g)
        if V is None:
            continue
        W = V @ R.T + c
        a = np.maximum(np.floor((W.min(0) - thr - lo) / h).astype(int), 0)
        b = np.minimum(np.ceil((W.max(0) + thr - lo) / h).astype(int) + 1, np.array(shape))
        if np.any(b <= a):
            continue
        axes = [lo[i] + h * np.arange(a[i], b[i]) for i in range(3)]
        P = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
        size = model.geom_size[g]
        if t == mujoco.mjtGeom.mjGEOM_BOX:
            d = _box_distance(P, R, c, size)
        elif t == mujoco.mjtGeom.mjGEOM_CYLINDER:
            d = _cylinder_distance(P, R, c, size[0], size[1])
        else:
            eq = _hull_planes(W)
            d = np.max(P @ eq[:, :3].T + eq[:, 3], axis=-1)
        occ[a[0]:b[0], a[1]:b[1], a[2]:b[2]] |= d <= thr
    return occ


@lru_cache(maxsize=4)
def _environment_grid(key: str, model_bytes_holder, lo: tuple, hi: tuple, h: float) -> DistanceGrid:
    model, geoms, xpos, xmat = model_bytes_holder.value
    lo_a = np.asarray(lo, dtype=float)
    shape = tuple(int(np.floor((hi[i] - lo[i]) / h)) + 1 for i in range(3))
    occ = voxelise_environment(model, geoms, xpos, xmat, lo_a, h, shape)
    return DistanceGrid(occ, lo_a, h, h * np.sqrt(3) / 2)


def _stacks(tables: list) -> list[TableStack]:
    by = {}
    for t in tables:
        by.setdefault((len(t.joints), t.step, t.n), []).append(t)
    return [TableStack(v) for v in by.values()]


@lru_cache(maxsize=64)
def _cached_table(key: str, holder) -> JointTable:
    cell, ga, gb, joints, scene_qpos, p, step = holder.value
    return build_joint_table(cell, ga, gb, joints, scene_qpos, step, p.table_margin, key)


class _Holder:
    """Carries unhashable arguments through the cache (hashed by the key only)."""

    def __init__(self, value):
        self.value = value

    def __hash__(self):
        return 0

    def __eq__(self, other):
        return isinstance(other, _Holder)


# ---------------------------------------------------------------------------------------------------------------
# joint-space distance tables (pairs whose relative pose depends on one or two arm joints)
# ---------------------------------------------------------------------------------------------------------------

class TableStack:
    """Tables of one dimension with the same step, looked up together: a state passes when every table's lower
    bound exceeds ``threshold`` [m]."""

    def __init__(self, tables: list["JointTable"]):
        self.tables = tables
        self.n = tables[0].n if tables else 0
        self.step = tables[0].step if tables else 1.0
        self.J = np.array([t.joints for t in tables], dtype=int).reshape(len(tables), -1)  # (T, dim)
        self.L = np.array([t.L for t in tables]).reshape(len(tables), -1)
        self.V = np.stack([t.values.reshape(-1) for t in tables]) if tables else np.zeros((0, 1))
        self.dim = self.J.shape[1] if tables else 0

    def passes(self, Q: np.ndarray, threshold: float) -> np.ndarray:
        if not self.tables:
            return np.ones(len(Q), dtype=bool)
        x = Q[:, self.J]                      # (K, T, dim)
        f = (x + np.pi) / self.step
        idx = np.rint(f).astype(np.int64)
        delta = np.abs(f - idx) * self.step
        idx %= self.n
        flat = idx[..., 0] if self.dim == 1 else idx[..., 0] * self.n + idx[..., 1]
        v = self.V[np.arange(len(self.tables))[None, :], flat]   # (K, T)
        lb = v - np.sum(delta * self.L[None], axis=2)
        return np.all(lb > threshold, axis=1)


class JointTable:
    """Exact (MuJoCo) distance between two geom sets tabulated over the arm joints ``joints`` (1 or 2, periodic
    over [-pi, pi)), with Lipschitz constants ``L`` [m/rad] (how fast any point of one set can move relative to the
    other per radian of each joint): ``lower_bound(Q) = T[nearest node] - sum_j L_j |q_j - node_j|``. Values are
    capped at the tabulation margin (no contact within it)."""

    def __init__(self, joints: tuple[int, ...], step: float, values: np.ndarray, L: np.ndarray, name: str):
        self.joints, self.step, self.values, self.L, self.name = tuple(joints), float(step), values, L, name
        self.n = values.shape[0]

    def lower_bound(self, Q: np.ndarray) -> np.ndarray:
        x = Q[:, self.joints]
        f = (x + np.pi) / self.step
        idx = np.rint(f).astype(np.int64)
        delta = np.abs(f - idx) * self.step
        idx %= self.n
        v = self.values[tuple(idx.T)]
        return v - delta @ self.L


def _anchor_chain_L(model: mujoco.MjModel, d: mujoco.MjData, joints: list[int], far_body: int,
                    points: np.ndarray) -> np.ndarray:
    """Per joint of the serial chain ``joints`` (model joint ids, proximal first, ending at or above
    ``far_body``): an upper bound [m/rad] of the speed of ``points`` (world, rigid with ``far_body``) relative to
    the chain's base per unit joint rate: |p - a_j| <= |p - a_last| + sum |a_{k+1} - a_k| (anchor distances are
    configuration independent along a serial chain)."""
    a = d.xanchor[joints]
    tail = float(np.max(np.linalg.norm(points - a[-1], axis=1)))
    L = np.empty(len(joints))
    for i in range(len(joints)):
        L[i] = tail + float(np.sum(np.linalg.norm(np.diff(a[i:], axis=0), axis=1)))
    return L


def build_joint_table(cell, geoms_a: np.ndarray, geoms_b: np.ndarray, arm_joints: tuple[int, ...],
                      scene_qpos: np.ndarray, step: float, margin: float, name: str) -> JointTable:
    """Tabulate the MuJoCo distance between geom sets A (proximal or static) and B (moved by the arm joints
    ``arm_joints``, indices 0..5) over a periodic grid of ``step`` [rad]: a private model copy in which only A-B
    pairs collide, with contact margin ``margin`` [m] (no contact: distance >= margin)."""
    m = cell.model()
    d = mujoco.MjData(m)
    m.geom_contype[:] = 0
    m.geom_conaffinity[:] = 0
    m.geom_contype[geoms_a] = 1
    m.geom_conaffinity[geoms_b] = 1
    m.geom_margin[:] = 0.0
    m.geom_margin[np.concatenate([geoms_a, geoms_b])] = margin
    m.geom_gap[:] = 0.0
    jids = [m.joint(j).id for j in cell.arm_joint_names]
    qadr = np.array([m.jnt_qposadr[j] for j in jids])
    n = int(round(2 * np.pi / step))
    step = 2 * np.pi / n
    grid = -np.pi + step * np.arange(n)
    vals = np.full((n,) * len(arm_joints), margin)
    d.qpos[:] = scene_qpos
    d.qpos[qadr] = 0.0
    mujoco.mj_kinematics(m, d)
    pts = []
    for g in geoms_b:
        V = geom_vertices(m, g)
        pts.append(V @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g])
    L = _anchor_chain_L(m, d, [jids[j] for j in arm_joints], int(m.geom_bodyid[geoms_b[0]]), np.vstack(pts))
    for idx in np.ndindex(*vals.shape):
        d.qpos[qadr[list(arm_joints)]] = grid[list(idx)]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        if d.ncon:
            vals[idx] = min(margin, float(np.min(d.contact.dist[:d.ncon])))
    return JointTable(arm_joints, step, vals, L, name)


# ---------------------------------------------------------------------------------------------------------------
# the checker
# ---------------------------------------------------------------------------------------------------------------

@dataclass
class FastResult:
    """Per configuration: cell_free (certainly free in the cell, within the clearance), voxel_free (clear of the
    obstacle map)."""

    cell_free: np.ndarray
    voxel_free: np.ndarray


class FastChecker:
    """Conservative sphere filter over a `CollisionModel`'s geometry (module docstring). ``set_attachment`` and
    ``set_obstacles`` as in `nodes.planning.scene.PlanningScene`; ``check(Q, clearance)``."""

    def __init__(self, cm: CollisionModel, params: FastCheckParams = FastCheckParams()):
        self.cm, self.params = cm, params
        cell, m = cm.cell, cm.model
        self.model = m
        sets = cm.sets
        self.arm_joints = [m.joint(j).id for j in cell.arm_joint_names]
        self.finger_joints = [m.joint(j).id for j in cell.finger_joint_names]
        self.pad_joints = [m.joint(j).id for j in cell.pad_joint_names]
        robot_bodies = sorted({m.body(b).id for b in cell.robot_body_names})
        self.fk = BodyTreeFK(m, robot_bodies, *self._scene_body_poses())
        xpos, xmat = cm.geom_poses()
        self._tcp_site = m.site(cell.tcp_site).id
        self._tcp_body = int(m.site_bodyid[self._tcp_site])
        self._T_body_tcp = np.eye(4)
        self._T_body_tcp[:3, :3] = _quat_R(m.site_quat[self._tcp_site])
        self._T_body_tcp[:3, 3] = m.site_pos[self._tcp_site]
        collides = (m.geom_contype + m.geom_conaffinity) > 0
        # robot geoms: moving ones (posed by FK) and the static base (fixed spheres)
        self.geoms = [int(g) for g in np.nonzero(sets["robot"] & collides)[0] if geom_vertices(m, g) is not None]
        cs, rs, owner, body_slot = [], [], [], []
        for g in self.geoms:
            b = int(m.geom_bodyid[g])
            Rg, pg = _quat_R(m.geom_quat[g]), m.geom_pos[g]
            c, r = cover_convex(geom_vertices(m, g, params.prism_sides), params.slab, params.margin)
            if b in self.fk.index:
                cs.append(c @ Rg.T + pg)   # in the body frame
                body_slot.append(np.full(len(c), self.fk.index[b]))
            else:  # static robot geom (the base): world frame, slot -1
                cs.append(c @ xmat[g].T + xpos[g])
                body_slot.append(np.full(len(c), -1))
            rs.append(r)
            owner.append(np.full(len(c), g))
        self.robot_c = np.vstack(cs)
        self.robot_r = np.concatenate(rs)
        self.robot_geom = np.concatenate(owner)
        self.robot_slot = np.concatenate(body_slot)
        self._moving = self.robot_slot >= 0
        # environment: every geom that is neither robot nor sample, in the grid; the floor plane analytic
        env = ~sets["robot"] & ~sets["sample"] & collides
        self.planes = [int(g) for g in np.nonzero(env)[0] if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE]
        self.env_geoms = np.array([int(g) for g in np.nonzero(env)[0] if geom_vertices(m, g) is not None])
        self._env_key = None
        self.env_grid: DistanceGrid | None = None
        self._sample_geoms = {s: np.nonzero(sets["sample_index"] == i)[0] for i, s in
                              enumerate(cell.sample_body_names)}
        self.voxel_grid: DistanceGrid | None = None
        self.voxel_threshold = 0.0
        self._build_self_tables()
        self.held = None
        self.set_attachment(None, None)

    # ------------------------------------------------------------------ set-up
    def _scene_body_poses(self):
        d = mujoco.MjData(self.cm.model)
        d.qpos[:] = self.cm.scene_qpos
        mujoco.mj_kinematics(self.cm.model, d)
        return d.xpos.copy(), d.xmat.copy()

    def _refresh_environment(self) -> None:
        """(Re)build the environment grid when the environment's geoms moved (e.g. the disk turned)."""
        self._scene_seen = self.cm.scene_qpos
        xpos, xmat = self.cm.geom_poses()
        g = self.env_geoms
        key = (self.cm.cell.id, np.round(xpos[g], 9).tobytes(), np.round(xmat[g], 9).tobytes())
        key = str(hash(key))
        if key != self._env_key:
            p = self.params
            self.env_grid = _environment_grid(key, _Holder((self.model, g, xpos, xmat)), tuple(p.grid_lo),
                                              tuple(p.grid_hi), p.grid)
            self._env_key = key
            m = self.model
            robot_geoms = np.array(self.geoms)
            weld_of = m.body_weldid[m.geom_bodyid[robot_geoms]]
            env_all = np.array(sorted(set(g.tolist()) | set(self.planes)))
            self.env_tables = {wb: self._table(env_all, robot_geoms[weld_of == wb], self._hinges_between(0, wb),
                                               f"world/{m.body(wb).name}", key + "-env-")
                               for wb in self._env_table_welds}
            self._env_stacks = _stacks(list(self.env_tables.values()))
            tabled = np.isin(m.body_weldid[m.geom_bodyid[self.robot_geom]], list(self.env_tables))
            self._grid_spheres = self._moving & ~tabled
        self.plane_z = [(xmat[g][:, 2], float(xmat[g][:, 2] @ xpos[g])) for g in self.planes]
        self._sample_arrays = None
        # samples that are not held: cylinders at their scene poses
        self._samples = []
        held_name = None if self.held is None else self.held.name
        for s, gs in self._sample_geoms.items():
            if s == held_name:
                continue
            for gg in gs:
                if self.model.geom_type[gg] == mujoco.mjtGeom.mjGEOM_CYLINDER:
                    self._samples.append((xmat[gg], xpos[gg], float(self.model.geom_size[gg][0]),
                                          float(self.model.geom_size[gg][1])))
                else:
                    raise ValueError("samples are expected to be cylinders")
        if self._samples:
            R = np.array([a[0] for a in self._samples])
            c = np.array([a[1] for a in self._samples])
            rad = np.array([a[2] for a in self._samples])
            half = np.array([a[3] for a in self._samples])
            ext = np.sqrt(rad ** 2 + half ** 2)[:, None]   # each cylinder lies within this of its centre
            self._sample_arrays = (R, c, rad, half, (c - ext).min(0), (c + ext).max(0))

    def set_attachment(self, gripper_opening: float | None, held: HeldObject | None) -> None:
        """Gripper opening [m] (None: as in the scene) and held sample; decides the rigidly attached pairs once."""
        m, cm = self.model, self.cm
        self.opening = gripper_opening
        self.held = held
        scene_q = cm.scene_qpos
        fq = {j: np.full(1, scene_q[m.jnt_qposadr[j]]) for j in self.finger_joints}
        if gripper_opening is not None:
            fq = {j: np.full(1, float(gripper_opening) / 2) for j in self.finger_joints}
        self._finger_q = {j: float(v[0]) for j, v in fq.items()}
        # held sample spheres in the TCP body frame
        if held is not None:
            i = cm.cell.sample_body_names.index(held.name)
            gs = self._sample_geoms[held.name]
            cs, rs = [], []
            T = self._T_body_tcp @ np.asarray(held.T_tcp_object, dtype=float)
            for gg in gs:
                V = geom_vertices(m, gg, self.params.prism_sides)
                Tg = np.eye(4)
                Tg[:3, :3], Tg[:3, 3] = _quat_R(m.geom_quat[gg]), m.geom_pos[gg]
                # geom frame in the sample body frame, the body at T_tcp_object
                Vb = V @ Tg[:3, :3].T + Tg[:3, 3]
                c, r = cover_convex(Vb, self.params.slab, self.params.margin)
                cs.append(c @ T[:3, :3].T + T[:3, 3])
                rs.append(r)
            self.held_c, self.held_r = np.vstack(cs), np.concatenate(rs)
            self._held_index = i
        else:
            self.held_c, self.held_r = np.zeros((0, 3)), np.zeros(0)
            self._held_index = -1
        self._refresh_environment()
        self._self_pairs()

    def _hinges_between(self, b_anc: int, b_desc: int) -> list[int] | None:
        """Arm joint indices (0..5) moving ``b_desc`` relative to its ancestor ``b_anc``, or None if ``b_anc`` is
        not an ancestor or a slide joint lies between."""
        m = self.model
        arm = {j: i for i, j in enumerate(self.arm_joints)}
        out, b = [], b_desc
        while b != b_anc:
            if b == 0:
                return None
            for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
                if j not in arm:
                    return None
                out.append(arm[j])
            b = m.body_parentid[b]
        return sorted(out)

    def _table(self, ga: np.ndarray, gb: np.ndarray, joints: list[int], name: str, key: str) -> JointTable:
        p = self.params
        step = 0.01 if len(joints) == 1 else 0.03
        return _cached_table(key + name, _Holder((self.cm.cell, ga, gb, tuple(joints), self.cm.scene_qpos, p, step)))

    def _build_self_tables(self) -> None:
        """Tables for the robot's own pairs (weld bodies A ancestor of B, no slide joint between, at most
        ``max_table_joints`` arm joints) and for the links moved by at most that many joints against the world."""
        m = self.model
        robot_geoms = np.array(self.geoms)
        weld_of = m.body_weldid[m.geom_bodyid[robot_geoms]]
        welds = sorted(set(int(w) for w in weld_of))
        self.self_tables: dict[tuple[int, int], JointTable] = {}
        key = f"{self.cm.cell.id}-self-"
        for wa in welds:
            for wb in welds:
                if wa == wb:
                    continue
                J = self._hinges_between(wa, wb)
                if J is None or not (1 <= len(J) <= self.params.max_table_joints):
                    continue
                ga, gb = robot_geoms[weld_of == wa], robot_geoms[weld_of == wb]
                name = f"{m.body(wa).name}/{m.body(wb).name}"
                self.self_tables[(wa, wb)] = self._table(ga, gb, J, name, key)
        self._self_stacks = _stacks(list(self.self_tables.values()))
        # links against the world: the environment geoms (not the samples, not the robot)
        self.env_tables: dict[int, JointTable] = {}
        self._env_table_welds = []
        for wb in welds:
            J = self._hinges_between(0, wb)
            if J is not None and 1 <= len(J) <= self.params.max_table_joints:
                self._env_table_welds.append(wb)

    def _tabled(self, b1: int, b2: int) -> bool:
        w1, w2 = int(self.model.body_weldid[b1]), int(self.model.body_weldid[b2])
        return (w1, w2) in self.self_tables or (w2, w1) in self.self_tables

    def _weld_group(self, b: int) -> int:
        """Rigid group of body ``b`` at a fixed gripper opening: the weld body, with the fingers and pads (moved by
        the opening only) merged into the body they hang from."""
        m = self.model
        slide_bodies = {m.jnt_bodyid[j] for j in self.finger_joints + self.pad_joints}
        while b in slide_bodies:
            b = m.body_parentid[b]
        return int(m.body_weldid[b])

    def _self_pairs(self) -> None:
        """Sphere index pairs to test against each other, and the constant verdict of the rigid pairs."""
        m, sets = self.model, self.cm.sets
        excl = set(int(e) for e in m.exclude_signature)
        weld = m.body_weldid

        def generated(b1: int, b2: int) -> bool:
            w1, w2 = weld[b1], weld[b2]
            if w1 == w2:
                return False
            # MuJoCo's parent filter (not for bodies welded to the world)
            if w1 != 0 and w2 != 0 and (weld[m.body_parentid[w1]] == w2 or weld[m.body_parentid[w2]] == w1):
                return False
            sig = ((min(b1, b2) + 1) << 16) + max(b1, b2) + 1
            return sig not in excl

        grip = sets["grip"]
        held_body = None if self.held is None else m.body(self.held.name).id
        # candidate "parts": robot geoms and the held sample (-1)
        parts = [(g, int(m.geom_bodyid[g])) for g in self.geoms]
        if held_body is not None:
            parts.append((-1, held_body))
        I, J = [], []
        idx_robot = {g: np.nonzero(self.robot_geom == g)[0] for g in self.geoms}
        n_robot = len(self.robot_r)
        self.rigid_pairs = []
        for a in range(len(parts)):
            for b in range(a + 1, len(parts)):
                (g1, b1), (g2, b2) = parts[a], parts[b]
                if g1 == -1 or g2 == -1:  # held sample vs a robot geom: not against fingers/pads (the grasp)
                    g = g2 if g1 == -1 else g1
                    if grip[g]:
                        continue
                    bb = int(m.geom_bodyid[g])
                    rigid = self._weld_group(bb) == self._weld_group(self._tcp_body)
                    hs = n_robot + np.arange(len(self.held_r))
                    if rigid:
                        self.rigid_pairs.append((g, -1))
                        continue
                    ii, jj = np.meshgrid(idx_robot[g], hs, indexing="ij")
                else:
                    if not generated(b1, b2):
                        continue
                    if self._weld_group(b1) == self._weld_group(b2):
                        self.rigid_pairs.append((g1, g2))
                        continue
                    if self._tabled(b1, b2):
                        continue
                    ii, jj = np.meshgrid(idx_robot[g1], idx_robot[g2], indexing="ij")
                I.append(ii.ravel())
                J.append(jj.ravel())
        self.pair_i = np.concatenate(I) if I else np.zeros(0, int)
        self.pair_j = np.concatenate(J) if J else np.zeros(0, int)
        # one bounding ball per part (about one of its spheres, which is rigid with the rest): a block of pairs
        # whose two bounding balls are apart in every state is skipped
        C0, r0 = self.spheres(np.zeros((1, 6)))
        C0 = C0[0]
        rep_a, rep_b, rsum, block = [], [], [], []
        for k, (ii, jj) in enumerate(zip(I, J)):
            out = []
            for idx in (np.unique(ii), np.unique(jj)):
                c = C0[idx].mean(0)
                rep = idx[int(np.argmin(np.linalg.norm(C0[idx] - c, axis=1)))]
                out.append((rep, float(np.max(np.linalg.norm(C0[idx] - C0[rep], axis=1) + r0[idx]))))
            rep_a.append(out[0][0])
            rep_b.append(out[1][0])
            rsum.append(out[0][1] + out[1][1])
            block.append(np.full(len(ii), k))
        self._block_a, self._block_b = np.array(rep_a, dtype=int), np.array(rep_b, dtype=int)
        self._block_r = np.array(rsum)
        self._pair_block = np.concatenate(block) if block else np.zeros(0, int)
        self.rigid_collides = self._rigid_verdict()

    def _rigid_verdict(self) -> bool:
        """True if a rigidly attached pair (constant relative pose) is in collision (then every state is)."""
        if not self.rigid_pairs:
            return False
        rigid = {frozenset((a, b)) for a, b in self.rigid_pairs}
        held_geoms = set(self._sample_geoms[self.held.name]) if self.held is not None else set()
        q = np.asarray(self.cm.cell.params.robot.home_q, dtype=float)
        for c in self.cm.contacts(q, self.opening, self.held):
            g1 = self.model.geom(c.geom1).id
            g2 = self.model.geom(c.geom2).id
            a = -1 if g1 in held_geoms else g1
            b = -1 if g2 in held_geoms else g2
            if frozenset((a, b)) in rigid:
                return True
        return False

    def set_obstacles(self, centres: np.ndarray | None, voxel_size: float = 0.0, clearance: float = 0.0) -> None:
        """Occupied voxel centres (N, 3) [m] and their size [m]; a sphere must keep ``voxel_size sqrt(3) / 2 +
        clearance`` [m] from every centre. None or empty clears the map."""
        if centres is None or len(centres) == 0:
            self.voxel_grid = None
            return
        c = np.asarray(centres, dtype=float)
        h = float(voxel_size)
        lo = c.min(0) - 0.25
        idx = np.rint((c - lo) / h).astype(int)
        err = float(np.max(np.linalg.norm(c - (lo + idx * h), axis=1)))  # centres off the lattice
        shape = tuple(idx.max(0) + int(np.ceil(0.25 / h)) + 2)
        occ = np.zeros(shape, dtype=bool)
        occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
        self.voxel_grid = DistanceGrid(occ, lo, h, err, complete=True)
        self.voxel_threshold = h * np.sqrt(3) / 2 + clearance

    # ------------------------------------------------------------------ queries
    def spheres(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sphere centres (K, S, 3) [m] and radii (S,) of the robot and the held sample at the states Q (K, 6)."""
        Q = np.atleast_2d(np.asarray(Q, dtype=float))
        K = len(Q)
        jv = {j: Q[:, k] for k, j in enumerate(self.arm_joints)}
        for j, v in self._finger_q.items():
            jv[j] = np.full(K, v)
        for j in self.pad_joints:
            jv[j] = np.zeros(K)
        R, p = self.fk.pose(jv, K)
        C = np.empty((K, len(self.robot_r) + len(self.held_r), 3))
        mv = self._moving
        slot = self.robot_slot[mv]
        C[:, :len(self.robot_r)][:, mv] = np.einsum("ksij,sj->ksi", R[:, slot], self.robot_c[mv]) + p[:, slot]
        C[:, :len(self.robot_r)][:, ~mv] = self.robot_c[~mv]
        if len(self.held_r):
            t = self.fk.index[self._tcp_body]
            C[:, len(self.robot_r):] = np.einsum("kij,sj->ksi", R[:, t], self.held_c) + p[:, t][:, None]
        return C, np.concatenate([self.robot_r, self.held_r])

    def check(self, Q: np.ndarray, clearance: float = 0.0) -> FastResult:
        """Conservative verdicts for the states ``Q`` (K, 6) [rad] (module docstring); ``clearance`` [m] from the
        world (environment, other samples) as in `CollisionModel.in_collision`."""
        if not np.array_equal(self._scene_seen, self.cm.scene_qpos):
            self._refresh_environment()  # the collision model's scene changed (samples moved, disk turned)
        C, r = self.spheres(Q)
        K = len(C)
        mv = np.concatenate([self._moving, np.ones(len(self.held_r), dtype=bool)])
        Cm, rm = C[:, mv], r[mv] + clearance
        gs = np.concatenate([self._grid_spheres, np.ones(len(self.held_r), dtype=bool)])
        Cg, rg = C[:, gs], r[gs] + clearance
        free = np.all(self.env_grid.lower_bound(Cg) > rg, axis=1)
        for n, off in self.plane_z:
            free &= np.all(Cg @ n - off > rg, axis=1)
        Q = np.atleast_2d(np.asarray(Q, dtype=float))
        for st in self._env_stacks:
            free &= st.passes(Q, clearance + self.params.margin)
        for st in self._self_stacks:
            free &= st.passes(Q, self.params.margin)
        if self._samples:
            SR, Sc, Srad, Shalf, lo, hi = self._sample_arrays
            box = np.linalg.norm(np.maximum(np.maximum(lo - Cm, Cm - hi), 0.0), axis=-1)   # to the samples' box
            kk, nn = np.nonzero(box <= rm)
            if len(kk):
                P = Cm[kk, nn]
                L = np.einsum("psj,sji->psi", P[:, None] - Sc, SR)    # (P, S, 3) in each sample's frame
                dr = np.sqrt(L[..., 0] ** 2 + L[..., 1] ** 2) - Srad
                dz = np.abs(L[..., 2]) - Shalf
                d = np.sqrt(np.maximum(dr, 0) ** 2 + np.maximum(dz, 0) ** 2) + np.minimum(np.maximum(dr, dz), 0)
                bad = np.any(d <= rm[nn][:, None], axis=1)
                free[kk[bad]] = False
        if len(self.pair_i):
            db = np.linalg.norm(C[:, self._block_a] - C[:, self._block_b], axis=2)
            near = db <= self._block_r                       # (K, blocks)
            active = np.nonzero(near.any(0))[0]
            if len(active):
                sel = np.nonzero(np.isin(self._pair_block, active))[0]
                pi, pj = self.pair_i[sel], self.pair_j[sel]
                d = np.linalg.norm(C[:, pi] - C[:, pj], axis=2)
                free &= np.all(d > r[pi] + r[pj], axis=1)
        if self.rigid_collides:
            free[:] = False
        if self.voxel_grid is not None:
            vfree = np.all(self.voxel_grid.lower_bound(Cm) > r[mv] + self.voxel_threshold, axis=1)
        else:
            vfree = np.ones(K, dtype=bool)
        return FastResult(free, vfree)


__all__ = ["FastCheckParams", "FastChecker", "FastResult", "BodyTreeFK", "DistanceGrid", "cover_convex",
           "geom_vertices", "voxelise_environment"]
