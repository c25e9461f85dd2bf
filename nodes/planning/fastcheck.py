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

Status (measured with `nodes.planning.bench.bench_fastcheck`): conservative (no exactly colliding configuration
is called free, random and near-contact states, tests/test_planning_fastcheck.py), but not yet selective: it
clears almost no exactly free state, so the planners do not use it yet. What flags every state: pairs of the arm
that sit a few millimetres apart by construction (base/shoulder 3 mm at every pan angle, wrist 1/wrist 3 about
14 mm, base/upper arm and forearm/wrist 2 about 13 mm typically), and the shoulder and upper arm within 2-3 cm of
the table top, below the spheres' inflation (slab balls of the links' convex hulls, up to about 3 cm beyond the
surface near the joint housings) plus the grid's slack (up to h sqrt(3) = 17 mm at h = 1 cm). Next steps: pairs
whose relative pose depends on one or two joints decided by Lipschitz-bounded distance tables over those joints
(built once per cell from the exact model), analytic distances to the large boxes (table top) for the spheres the
grid cannot clear, and tighter covers (balls split further across the link where a slab ball is fat).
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
    cylinder. floor_z: height [m] of the floor plane (None: the cell's table height below the base)."""

    slab: float = 0.035
    margin: float = 1e-3
    grid: float = 0.01
    grid_lo: tuple[float, float, float] = (-1.1, -1.1, -0.3)
    grid_hi: tuple[float, float, float] = (1.1, 1.1, 1.2)
    prism_sides: int = 16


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


def _axis_angle(axis: np.ndarray, th: np.ndarray) -> np.ndarray:
    """Rotation matrices (K, 3, 3) about the unit ``axis`` by the angles ``th`` (K,)."""
    x, y, z = axis
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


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


class _Holder:
    """Carries unhashable arguments through the cache (hashed by the key only)."""

    def __init__(self, value):
        self.value = value

    def __hash__(self):
        return 0

    def __eq__(self, other):
        return isinstance(other, _Holder)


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
        self._pairs_cache: dict = {}
        self.voxel_grid: DistanceGrid | None = None
        self.voxel_threshold = 0.0
        self.set_attachment(None, None)

    # ------------------------------------------------------------------ set-up
    def _scene_body_poses(self):
        d = mujoco.MjData(self.cm.model)
        d.qpos[:] = self.cm.scene_qpos
        mujoco.mj_kinematics(self.cm.model, d)
        return d.xpos.copy(), d.xmat.copy()

    def _refresh_environment(self) -> None:
        """(Re)build the environment grid when the environment's geoms moved (e.g. the disk turned)."""
        xpos, xmat = self.cm.geom_poses()
        g = self.env_geoms
        key = (self.cm.cell.id, np.round(xpos[g], 9).tobytes(), np.round(xmat[g], 9).tobytes())
        key = str(hash(key))
        if key != self._env_key:
            p = self.params
            self.env_grid = _environment_grid(key, _Holder((self.model, g, xpos, xmat)), tuple(p.grid_lo),
                                              tuple(p.grid_hi), p.grid)
            self._env_key = key
        self.plane_z = [(xmat[g][:, 2], float(xmat[g][:, 2] @ xpos[g])) for g in self.planes]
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
                    ii, jj = np.meshgrid(idx_robot[g1], idx_robot[g2], indexing="ij")
                I.append(ii.ravel())
                J.append(jj.ravel())
        self.pair_i = np.concatenate(I) if I else np.zeros(0, int)
        self.pair_j = np.concatenate(J) if J else np.zeros(0, int)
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
        C, r = self.spheres(Q)
        K = len(C)
        mv = np.concatenate([self._moving, np.ones(len(self.held_r), dtype=bool)])
        Cm, rm = C[:, mv], r[mv] + clearance
        free = np.all(self.env_grid.lower_bound(Cm) > rm, axis=1)
        for n, off in self.plane_z:
            free &= np.all(Cm @ n - off > rm, axis=1)
        for R, c, rad, half in self._samples:
            free &= np.all(_cylinder_distance(Cm, R, c, rad, half) > rm, axis=1)
        if len(self.pair_i):
            d = np.linalg.norm(C[:, self.pair_i] - C[:, self.pair_j], axis=2)
            free &= np.all(d > r[self.pair_i] + r[self.pair_j], axis=1)
        if self.rigid_collides:
            free[:] = False
        if self.voxel_grid is not None:
            vfree = np.all(self.voxel_grid.lower_bound(Cm) > r[mv] + self.voxel_threshold, axis=1)
        else:
            vfree = np.ones(K, dtype=bool)
        return FastResult(free, vfree)


__all__ = ["FastCheckParams", "FastChecker", "FastResult", "BodyTreeFK", "DistanceGrid", "cover_convex",
           "geom_vertices", "voxelise_environment"]
