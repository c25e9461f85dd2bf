"""What the planners check against: the cell (`sim.collision.CollisionModel`, which agrees with MuJoCo), an optional
obstacle map from perception, the gripper opening and the held sample; plus the path metrics (TCP length).

Frames and units: joint positions [rad]; the obstacle map is a set of occupied voxel centres (N, 3) [m] in the base
frame with one voxel size [m]. The robot against the voxels: points sampled on the robot's collision geometry (the
same convex hulls and boxes MuJoCo collides, sampled about ``SceneParams.surface_spacing`` apart) and on the held sample;
the points are thinned to one per cell of side ``spacing / 2``, so every point of the geometry lies within
``spacing`` of a kept one, and a voxel counts as hit when its centre is within
``voxel_size * sqrt(3) / 2 + spacing + obstacle_clearance`` of a kept point (conservative).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial import cKDTree

from sim.cell import Cell
from nodes.planning.fastcheck import FastChecker
from sim.collision import CollisionModel, HeldObject
from sim.kinematics import Kinematics


@dataclass(frozen=True)
class SceneParams:
    """Collision settings of a planning scene.

    obstacle_clearance: extra distance [m] kept from occupied voxels (the cell itself is checked exactly).
    surface_spacing: spacing [m] of the points sampled on the robot geometry for the voxel check.
    fine_resolution: the re-check of every path handed out samples it so that no point of the arm moves more
        than about this much [m] between two checked states (joint steps weighted by `lever_arms`).
    densify_safety: factor on the measured point motion when sampling a path for the re-check (see
        `PlanningScene.densify`).
    fast_filter: clear states first with the conservative sphere filter (`nodes.planning.fastcheck`), which
        never calls a colliding state free (tests/test_planning_fastcheck.py); only the states it cannot clear go
        to the exact `CollisionModel` (so every answer equals the exact one). False (default): the exact model for
        all; the filter clears about 70 % of the free states but its numpy cost per call (about 0.5-1 ms for one
        state, 100 us per state in batches) still exceeds MuJoCo's exact check (50-80 us per state) here.
    recheck_filter: the fine re-check (`check_path`) uses the filter too (its verdicts are the exact model's, as
        above); False: MuJoCo on every re-checked state (batched).
    check_threads: threads of the batched exact checks (`PlanningScene.valid_batch`; MuJoCo releases the GIL,
        each thread has its own MjData, results identical) [count].
    planning_clearance: while searching, states closer than this [m] to the cell count as invalid (MuJoCo
        contact margins on the robot and held sample), so that paths keep room for the re-check's finer sampling,
        for the spline of the time parameterisation and for local deformations; the re-check itself is exact
        (penetration only, as `CollisionModel`).
    """

    obstacle_clearance: float = 0.01
    surface_spacing: float = 0.02
    fine_resolution: float = 0.003
    planning_clearance: float = 0.01
    densify_safety: float = 1.5
    check_threads: int = 1
    fast_filter: bool = False
    recheck_filter: bool = True


def lever_arms(kin: Kinematics, q: np.ndarray, floor: float = 0.08) -> np.ndarray:
    """Per joint, how far [m/rad] the TCP moves per radian of that joint at ``q`` (norm of the Jacobian's linear
    column), floored at ``floor`` [m/rad] (the gripper, camera and held sample reach that far off the tool axis)."""
    J = kin.jacobian(q, "tcp", "base")
    return np.maximum(np.linalg.norm(J[:3], axis=0), floor)


def conservative_lever_arms(kin: Kinematics, Q: np.ndarray, extra: float = 0.12) -> np.ndarray:
    """Upper bound [m/rad] of how far any robot point moves per radian of each joint along the states ``Q``: the
    largest TCP lever arm over ``Q`` plus ``extra`` [m] (the gripper, camera housing and held sample around the
    TCP)."""
    Q = np.atleast_2d(Q)
    idx = np.linspace(0, len(Q) - 1, min(len(Q), 16)).round().astype(int)
    return np.max([lever_arms(kin, Q[i], 0.0) for i in idx], axis=0) + extra


def _robot_surface_points(model: mujoco.MjModel, geom_ids: np.ndarray, spacing: float) -> tuple[np.ndarray,
                                                                                                   np.ndarray]:
    """Points (P, 3) in their geom's frame and the geom id of each (P,), sampled on mesh triangles and box faces
    (deterministic: a fixed seed)."""
    rng = np.random.default_rng(0)
    pts, gid = [], []
    for g in geom_ids:
        t = model.geom_type[g]
        if t == mujoco.mjtGeom.mjGEOM_MESH:
            mid = model.geom_dataid[g]
            v0, nv = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
            f0, nf = model.mesh_faceadr[mid], model.mesh_facenum[mid]
            V = model.mesh_vert[v0:v0 + nv].astype(float)
            F = model.mesh_face[f0:f0 + nf]
            A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
            area = 0.5 * np.linalg.norm(np.cross(B - A, C - A), axis=1)
            n = np.ceil(area / (spacing * spacing * 0.5)).astype(int)
            k = np.repeat(np.arange(nf), n)
            r1, r2 = rng.random(len(k)), rng.random(len(k))
            s = np.sqrt(r1)
            P = (1 - s)[:, None] * A[k] + (s * (1 - r2))[:, None] * B[k] + (s * r2)[:, None] * C[k]
            P = np.vstack([V, P])
        elif t == mujoco.mjtGeom.mjGEOM_BOX:
            h = model.geom_size[g]
            n = np.maximum(2, np.ceil(2 * h / spacing).astype(int) + 1)
            axes = [np.linspace(-h[i], h[i], n[i]) for i in range(3)]
            grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
            on_face = np.any(np.isclose(np.abs(grid), h), axis=1)
            P = grid[on_face]
        elif t in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
            P = _cylinder_points(model.geom_size[g][0], model.geom_size[g][1], spacing)
        else:
            continue
        # thin to about one point per (spacing / 2) cell
        _, keep = np.unique(np.floor(P / (spacing / 2)).astype(np.int64), axis=0, return_index=True)
        P = P[np.sort(keep)]
        pts.append(P)
        gid.append(np.full(len(P), g))
    return np.vstack(pts), np.concatenate(gid)


def _cylinder_points(radius: float, half_height: float, spacing: float) -> np.ndarray:
    """Points on a z-axis cylinder's surface (mantle and caps) about its centre [m]."""
    na = max(8, int(np.ceil(2 * np.pi * radius / spacing)))
    nz = max(2, int(np.ceil(2 * half_height / spacing)) + 1)
    a = np.linspace(0, 2 * np.pi, na, endpoint=False)
    z = np.linspace(-half_height, half_height, nz)
    A, Z = np.meshgrid(a, z)
    mantle = np.stack([radius * np.cos(A).ravel(), radius * np.sin(A).ravel(), Z.ravel()], -1)
    caps = np.array([[r * np.cos(t), r * np.sin(t), zz] for zz in (-half_height, half_height)
                     for r in np.linspace(0, radius, 3) for t in a])
    return np.vstack([mantle, caps])


class PlanningScene:
    """The planners' view of the world: the cell (exact, through `CollisionModel`), an optional voxel obstacle
    map, the gripper opening and the held sample. ``valid(q)`` is what the planners call; it counts its calls
    (``checks``) so that budgets can be counted in collision checks."""

    def __init__(self, cell: Cell, params: SceneParams = SceneParams(), collision: CollisionModel | None = None,
                 kinematics: Kinematics | None = None):
        self.cell = cell
        self.params = params
        self.cm = collision if collision is not None else CollisionModel(cell, n_threads=params.check_threads)
        self.kin = kinematics if kinematics is not None else Kinematics(cell)
        self.lower = np.array(cell.joint_position_lower, dtype=float)
        self.upper = np.array(cell.joint_position_upper, dtype=float)
        self.gripper_opening: float | None = None
        self.held: HeldObject | None = None
        self.checks = 0
        self.exact_checks = 0  # states the exact model decided (the filter could not clear them)
        self.fast = FastChecker(self.cm) if params.fast_filter else None
        m = self.cm.model
        robot_geoms = np.nonzero(self.cm.sets["robot"] & (m.geom_contype + m.geom_conaffinity > 0))[0]
        robot_geoms = robot_geoms[m.geom_bodyid[robot_geoms] != m.body("base_link").id]
        self._pts_local, self._pts_geom = _robot_surface_points(m, robot_geoms, params.surface_spacing)
        self._tree: cKDTree | None = None
        self._voxel_thr = 0.0
        self._held_pts: np.ndarray | None = None
        self._held_box: np.ndarray | None = None
        gp = cell.params.gripper
        hx, hy = gp.housing_size[0] / 2, gp.opening_range[1] / 2 + gp.finger_thickness
        corners = np.array([(x, y, z) for x in (-hx, hx) for y in (-hy, hy) for z in (-0.12, 0.03)])
        self._tcp_box = corners  # gripper housing down to the finger tips, in the TCP frame
        self._clearance_on = False
        self.set_attachment(None, None)

    # ------------------------------------------------------------------ configuration
    def set_obstacles(self, centres: np.ndarray | None, voxel_size: float = 0.0) -> None:
        """Occupied voxel centres (N, 3) [m] in the base frame and their size [m]; None or empty clears the map."""
        if centres is None or len(centres) == 0:
            self._tree = None
            return
        c = np.asarray(centres, dtype=float)
        if c.ndim != 2 or c.shape[1] != 3 or not np.all(np.isfinite(c)):
            raise ValueError(f"obstacle centres must be a finite (N, 3) array, got shape {c.shape}")
        if not (np.isfinite(voxel_size) and voxel_size > 0):
            raise ValueError(f"voxel_size must be > 0 m, got {voxel_size}")
        self._tree = cKDTree(c)
        p = self.params
        self._voxel_thr = voxel_size * np.sqrt(3) / 2 + p.surface_spacing + p.obstacle_clearance

    def set_attachment(self, gripper_opening: float | None = None, held: HeldObject | None = None) -> None:
        """The gripper opening [m] (None: as in the cell's scene) and the sample held at ``held.T_tcp_object``."""
        self.gripper_opening = None if gripper_opening is None else float(gripper_opening)
        self.held = held
        self._held_pts = None
        if self.fast is not None:
            self.fast.set_attachment(self.gripper_opening, held)
        if held is not None:
            if held.name not in self.cell.sample_body_names:
                raise ValueError(f"unknown held object {held.name!r}; samples are {self.cell.sample_body_names}")
            i = self.cell.sample_body_names.index(held.name)
            h = float(self.cell.sample_heights[i])
            r = self.cell.params.tray.sample_diameter / 2
            P = _cylinder_points(r, h / 2, self.params.surface_spacing)
            self._held_pts = (held.T_tcp_object[:3, :3] @ P.T).T + held.T_tcp_object[:3, 3]
            B = np.array([(x, y, z) for x in (-r, r) for y in (-r, r) for z in (-h / 2, h / 2)])
            self._held_box = (held.T_tcp_object[:3, :3] @ B.T).T + held.T_tcp_object[:3, 3]
        else:
            self._held_box = None

    # ------------------------------------------------------------------ queries
    def in_limits(self, q: np.ndarray) -> bool:
        return bool(np.all(q >= self.lower) and np.all(q <= self.upper))

    def planning_clearance(self, on: bool) -> None:
        """Switch the search clearance (``SceneParams.planning_clearance``) on or off: `CollisionModel.in_collision`
        with ``clearance`` (contacts with the world closer than it count). Off: exact."""
        self._clearance_on = bool(on) and self.params.planning_clearance > 0

    def valid(self, q: np.ndarray, check_limits: bool = True) -> bool:
        """True if ``q`` [rad] is within the joint limits (unless ``check_limits`` is False: the caller's states
        are within them by construction), collision free in the cell and clear of the obstacle map (with the
        current gripper opening and held sample)."""
        self.checks += 1
        if check_limits and not self.in_limits(q):
            return False
        if self._collides(q):
            return False
        return self._tree is None or not self._hits_voxels(q)

    def _clearance(self) -> float:
        return self.params.planning_clearance if self._clearance_on else 0.0

    def _collides(self, q: np.ndarray) -> bool:
        """`CollisionModel.in_collision` for the current attachment (public API only): exact, or with the search
        clearance from the world while `planning_clearance` is on; states the sphere filter clears skip it."""
        if self.fast is not None and self.fast.check(q[None], self._clearance()).cell_free[0]:
            return False
        self.exact_checks += 1
        return self.cm.in_collision(q, self.gripper_opening, self.held, clearance=self._clearance())

    def collides_batch(self, Q: np.ndarray) -> np.ndarray:
        """`_collides` for every row of ``Q`` (N, 6): one filter call, the exact model for the rest in one batch."""
        Q = np.atleast_2d(np.asarray(Q, dtype=float))
        out = np.zeros(len(Q), dtype=bool)
        todo = np.arange(len(Q))
        if self.fast is not None and len(Q):
            todo = np.nonzero(~self.fast.check(Q, self._clearance()).cell_free)[0]
        if len(todo):
            self.exact_checks += len(todo)
            out[todo] = self.cm.in_collision_batch(Q[todo], self.gripper_opening, self.held,
                                                   clearance=self._clearance())
        return out

    def robot_points(self, q: np.ndarray) -> np.ndarray:
        """Surface points (P, 3) [m] of the robot and the held sample at ``q``, as the voxel test uses them."""
        xpos, xmat = self.cm.geom_poses(np.asarray(q, dtype=float), self.gripper_opening, self.held)
        g = self._pts_geom
        P = np.einsum("nij,nj->ni", xmat[g], self._pts_local) + xpos[g]
        if self._held_pts is not None:
            T = self.kin.T_base_tcp(q)
            P = np.vstack([P, self._held_pts @ T[:3, :3].T + T[:3, 3]])
        return P

    def _hits_voxels(self, q: np.ndarray) -> bool:
        """Voxel test at ``q``: a surface point within the threshold of an occupied voxel centre."""
        dist, _ = self._tree.query(self.robot_points(q), k=1, distance_upper_bound=self._voxel_thr)
        return bool(np.any(np.isfinite(dist)))

    def valid_batch(self, Q: np.ndarray) -> np.ndarray:
        """`valid` for every row of ``Q`` (N, 6) [rad], batched: joint limits vectorized, the cell through one
        `collides_batch` (the sphere filter, then the exact model for what it cannot clear; ``check_threads``
        threads), the obstacle map per state. Returns a bool array (N,)."""
        Q = np.atleast_2d(np.asarray(Q, dtype=float))
        self.checks += len(Q)
        ok = np.all((Q >= self.lower) & (Q <= self.upper), axis=1)
        idx = np.nonzero(ok)[0]
        if len(idx):
            ok[idx] = ~self.collides_batch(Q[idx])
        if self._tree is not None:
            for i in np.nonzero(ok)[0]:
                ok[i] = not self._hits_voxels(Q[i])
        return ok

    def first_invalid(self, Q: np.ndarray, chunk: int = 48) -> int:
        """Index of the first invalid row of ``Q`` (N, 6), or -1 if all are valid (checked in batches of
        ``chunk`` states, stopping after the first batch with an invalid state)."""
        Q = np.atleast_2d(Q)
        for a in range(0, len(Q), chunk):
            ok = self.valid_batch(Q[a:a + chunk])
            if not ok.all():
                return a + int(np.argmin(ok))
        return -1

    def key_points(self, q: np.ndarray) -> np.ndarray:
        """Points (k, 3) [m] spanning the moving robot at ``q``: the joint origins, the camera, a box around the
        TCP enclosing gripper and fingers, and the held sample's corners."""
        kin = self.kin
        pin = kin._pin
        pin.forwardKinematics(kin.model, kin.data, np.asarray(q, dtype=float))
        pts = [kin.data.oMi[j].translation.copy() for j in range(2, kin.model.njoints)]
        T_cam = pin.updateFramePlacement(kin.model, kin.data, kin.camera_id).homogeneous
        T_tcp = pin.updateFramePlacement(kin.model, kin.data, kin.tcp_id).homogeneous
        pts.append(T_cam[:3, 3])
        pts.extend((T_tcp[:3, :3] @ self._tcp_box.T).T + T_tcp[:3, 3])
        if self._held_box is not None:
            pts.extend((T_tcp[:3, :3] @ self._held_box.T).T + T_tcp[:3, 3])
        return np.array(pts)

    def _motion(self, path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per segment of the polyline ``path`` (K, 6) (K >= 2): how far [m] the `key_points` move (measured at
        each waypoint pair: for short joint steps the points move almost linearly; a joint step can swing a point
        along an arc whose chord is short, so also bounded by the lever arms); and the lever arms used [m/rad]."""
        P = np.array([self.key_points(q) for q in path])
        seg = np.max(np.linalg.norm(np.diff(P, axis=0), axis=2), axis=1)
        L = conservative_lever_arms(self.kin, path, extra=0.0)
        return np.maximum(seg, np.max(np.abs(np.diff(path, axis=0)) * L, axis=1)), L

    def _steps(self, motion: np.ndarray, res: float) -> np.ndarray:
        """Into how many steps to split segments whose points move ``motion`` [m] so that they move at most
        ``res`` / ``densify_safety`` [m] per step."""
        return np.maximum(1, np.ceil(motion * self.params.densify_safety / res).astype(int))

    def densify(self, path: np.ndarray, resolution: float | None = None) -> np.ndarray:
        """The polyline ``path`` (K, 6) sampled so that no `key_points` point moves more than ``resolution`` [m]
        (default ``fine_resolution``) divided by ``densify_safety`` between consecutive states (`_steps`). Keeps
        every original waypoint (bit for bit)."""
        path = np.atleast_2d(np.asarray(path, dtype=float))
        if len(path) < 2:
            return path.copy()
        n = self._steps(self._motion(path)[0], self.params.fine_resolution if resolution is None else resolution)
        out = [path[:1]]
        for k in range(len(path) - 1):
            s = (np.arange(1, n[k] + 1) / n[k])[:, None]
            pts = path[k] + s * (path[k + 1] - path[k])
            pts[-1] = path[k + 1]
            out.append(pts)
        return np.vstack(out)

    def check_path(self, path: np.ndarray, resolution: float | None = None) -> tuple[bool, str]:
        """Re-check the polyline ``path`` (K, 6) at fine resolution (see `densify`). Returns (ok, reason)."""
        return self.check_states(self.densify(path, resolution), "fine re-check")

    def check_states(self, D: np.ndarray, what: str = "re-check") -> tuple[bool, str]:
        """The states ``D`` checked exactly (no search clearance; the sphere filter only if ``recheck_filter``)."""
        on, fast = self._clearance_on, self.fast
        self.planning_clearance(False)
        if not self.params.recheck_filter:
            self.fast = None
        try:
            i = self.first_invalid(D)
        finally:
            self.planning_clearance(on)
            self.fast = fast
        if i < 0:
            return True, ""
        return False, self.describe_invalid(D[i], f"state {i} of {len(D)} ({what})")

    def densify_trajectory(self, traj, resolution: float | None = None) -> np.ndarray:
        """States (N, 6) on the executed curve of ``traj`` (a `sim.motion.HermiteTrajectory`: the cubic Hermite
        between its knots, as the sim interpolates it), at equal time steps per knot segment, so many that the
        key points move about ``resolution`` [m] (default ``fine_resolution``) divided by ``densify_safety``
        between them (the factor covers uneven speed within a segment): a segment's motion is the knots' (as
        `densify` measures its polyline) plus twice the curve's largest departure from the chord,
        ``h/4 max(|v0 - c|, |v1 - c|)`` per joint (c: the chord's velocity; a bound for a cubic Hermite) times
        the lever arms. Every knot is among them, bit for bit."""
        t = np.asarray(traj.t, dtype=float)
        if len(t) < 2:
            return np.atleast_2d(np.asarray(traj.p, dtype=float)).copy()
        motion, L = self._motion(traj.p)
        h = np.diff(t)[:, None]
        c = np.diff(traj.p, axis=0) / h
        dev = h / 4 * np.maximum(np.abs(traj.v[:-1] - c), np.abs(traj.v[1:] - c))
        n = self._steps(motion + 2 * (dev @ L), self.params.fine_resolution if resolution is None else resolution)
        P, _, _ = traj.sample(subdivide(t, n))
        P[np.concatenate([[0], np.cumsum(n)])] = traj.p
        return P

    def check_trajectory(self, traj, resolution: float | None = None) -> tuple[bool, str]:
        """Re-check the executed curve of ``traj`` (`densify_trajectory`) exactly. Returns (ok, reason)."""
        return self.check_states(self.densify_trajectory(traj, resolution), "fine re-check of the trajectory")

    def describe_invalid(self, q: np.ndarray, where: str) -> str:
        """Why ``q`` is invalid, in words."""
        if not self.in_limits(q):
            return f"{where}: outside the joint limits at q={np.round(q, 4).tolist()}"
        hits = self.cm.contacts(q, self.gripper_opening, self.held)
        if hits:
            c = hits[0]
            return f"{where}: collision {c.body1}/{c.body2} ({c.distance * 1e3:.2f} mm) at q={np.round(q, 4).tolist()}"
        return f"{where}: within {self._voxel_thr * 1e3:.0f} mm of an occupied voxel at q={np.round(q, 4).tolist()}"

    def tcp_positions(self, Q: np.ndarray) -> np.ndarray:
        """TCP positions (N, 3) [m] at the states ``Q`` (N, 6)."""
        return np.array([self.kin.T_base_tcp(q)[:3, 3] for q in np.atleast_2d(Q)])

    def tcp_length(self, path: np.ndarray, resolution: float = 0.005) -> float:
        """Length [m] of the TCP's (= the grasped sample's) path along the polyline ``path`` (Table I's measure),
        sampled at ``resolution`` [m] of arm motion."""
        D = self.densify(path, resolution)
        P = self.tcp_positions(D)
        return float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1)))


def subdivide(t: np.ndarray, n: np.ndarray) -> np.ndarray:
    """The increasing values ``t`` (K,) with interval k split into ``n[k]`` (K-1,) equal parts (vectorized):
    ``t[0]``, then ``n[k]`` values ending at ``t[k+1]`` for each k; the originals stay at the ends bit for bit."""
    t, n = np.asarray(t, dtype=float), np.asarray(n, dtype=int)
    h = np.diff(t)
    seg = np.repeat(np.arange(len(h)), n)
    ends = np.cumsum(n)
    frac = (np.arange(ends[-1] if len(ends) else 0) - np.repeat(ends - n, n) + 1) / np.repeat(n, n)
    out = np.concatenate([t[:1], t[seg] + frac * h[seg]])
    out[np.concatenate([[0], ends])] = t
    return out


def joint_length(path: np.ndarray, weights: np.ndarray | None = None) -> float:
    """Length of the polyline ``path`` (K, 6) in joint space [rad] (weighted: sum of |w * dq|)."""
    d = np.diff(np.atleast_2d(path), axis=0)
    if weights is not None:
        d = d * weights
    return float(np.sum(np.linalg.norm(d, axis=1)))


__all__ = ["SceneParams", "PlanningScene", "lever_arms", "conservative_lever_arms", "joint_length", "subdivide"]
