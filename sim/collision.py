"""The planners' collision model, built from the same cell as the sim (DESIGN.md rule 5).

`CollisionModel(cell)` owns a private ``MjModel``/``MjData`` copy of the cell and answers "is the robot in
collision at joint positions q?" with ``mj_kinematics`` + ``mj_collision`` (no dynamics), i.e. with exactly the
geometry MuJoCo simulates (robot links: the convex hulls of the URDF collision meshes; the carrier disk: the convex
tiling with its holes, see `sim.mjcf`).

The contact rule (`unexpected_contacts`; the one place it is written down, used by this collision model *and* by
the sim's protective stop in `sim.robot.SimRobot`, so that the planner and the sim agree):

* only contacts that involve the robot (arm links, flange/gripper housing, camera housing, fingers, pads) or the
  held object count; contacts among the environment and free samples (samples resting on the tray) are ignored;
* minus the *allowed* contacts: finger/pad geoms against the held object, i.e. the one sample held between both
  pads (that is the grasp). Fingers/pads against any other sample count, and so do the held sample's contacts
  with anything but the fingers/pads (the world, other samples, the rest of the robot);
* pairs MuJoCo never generates (parent/child links, bodies welded together, the ``<exclude>`` pairs of the MJCF)
  cannot count.

This model's private copy does not even generate the pairs that can never count (environment and free samples
among themselves; fingers/pads against the held sample: collision bits set in `CollisionModel.__init__`), and it
applies the rule only to contacts deep enough to count (a cached table over geom pairs): a query costs MuJoCo's
kinematics and narrowphase plus little Python.

What an unexpected contact *is* then differs only in the measure each user has: the collision model counts one
when it penetrates by more than ``penetration_tolerance`` [m] (touching is not colliding, `contact_counts`); the
sim stops the robot when its normal force exceeds ``RobotParams.contact_force_threshold`` [N] (light touches,
e.g. a held sample seated in a hole, are tolerated below it).

The scene state the planner believes in (where the other samples are, the disk angle) is set explicitly with
`set_scene_qpos`, `set_object_pose` and `set_disk_angle`; by default it is the cell's initial keyframe. A held
object is attached rigidly at ``T_tcp_object`` for the query.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import mujoco
import numpy as np

from sim.cell import Cell, set_disk_angle
from schemas.geometry import T_from_pose, pose_from_T


@dataclass(frozen=True)
class HeldObject:
    """A sample attached rigidly to the TCP: ``name`` (sample body) at ``T_tcp_object`` (4x4, object in TCP)."""

    name: str
    T_tcp_object: np.ndarray


@dataclass(frozen=True)
class Contact:
    """One counted contact: geom and body names and the signed distance [m] (negative = penetration depth)."""

    geom1: str
    geom2: str
    body1: str
    body2: str
    distance: float


def geom_sets(model: mujoco.MjModel, cell: Cell) -> dict[str, np.ndarray]:
    """Boolean masks over the model's geoms: ``robot`` (all robot bodies incl. the static base), ``grip``
    (fingers and pads), ``sample`` (every sample), plus ``sample_index`` (int, -1 for non-samples)."""
    body_of = model.geom_bodyid
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(model.nbody)]
    robot_bodies = set(cell.robot_body_names) | {"base_link"}
    grip_bodies = set(cell.gripper_body_names)
    robot = np.array([names[b] in robot_bodies for b in body_of])
    grip = np.array([names[b] in grip_bodies for b in body_of])
    sidx = np.full(model.ngeom, -1)
    for i, s in enumerate(cell.sample_body_names):
        sidx[body_of == model.body(s).id] = i
    return {"robot": robot, "grip": grip, "sample": sidx >= 0, "sample_index": sidx}


def unexpected_contacts(g1: np.ndarray, g2: np.ndarray, sets: dict, held_index: int) -> np.ndarray:
    """The contact rule (module docstring), vectorized: which of the contacts between geoms ``g1`` and ``g2``
    (int arrays) are unexpected, given the masks of `geom_sets` and the index of the sample held between both pads
    (into ``Cell.sample_body_names``; -1 for none). Returns a bool array; how deep or how hard a contact must be
    to matter is up to the caller."""
    robot, grip, sidx = sets["robot"], sets["grip"], sets["sample_index"]
    held1 = (sidx[g1] == held_index) & (held_index >= 0)
    held2 = (sidx[g2] == held_index) & (held_index >= 0)
    involved = robot[g1] | robot[g2] | held1 | held2
    allowed = (grip[g1] & held2) | (grip[g2] & held1)
    return involved & ~allowed


def contact_counts(g1: np.ndarray, g2: np.ndarray, dist: np.ndarray, sets: dict, held_index: int,
                   penetration_tolerance: float, clearance: float = 0.0) -> np.ndarray:
    """Vectorized collision filter: which of the contacts (geom ids ``g1``, ``g2``, distances ``dist`` [m]) are
    collisions, i.e. `unexpected_contacts` that penetrate by more than ``penetration_tolerance`` [m]; with a
    ``clearance`` [m] > 0 also those closer than it between the robot (or held object) and the world (anything
    else: environment, other samples); the robot's own contacts (self, held object against the arm) only count
    when they penetrate."""
    u = unexpected_contacts(g1, g2, sets, held_index)
    hit = dist < -penetration_tolerance
    if clearance > 0:
        mine = sets["robot"] | ((sets["sample_index"] == held_index) & (held_index >= 0))
        hit = hit | ((~mine[g1] | ~mine[g2]) & (dist < clearance))
    return u & hit


class CollisionModel:
    """Collision checker for the planners; see the module docstring for what counts.

    penetration_tolerance: contacts shallower than this [m] are not collisions.
    n_threads: worker threads for `in_collision_batch` (each with its own MjData; MuJoCo releases the GIL).

    Every query takes an optional ``clearance`` [m] (default 0: exact): contacts closer than it between the robot
    (or held object) and the world count too (see `contact_counts`; MuJoCo contact margins on the robot's and the
    samples' geoms of this model's private copy while the query runs).
    """

    def __init__(self, cell: Cell, penetration_tolerance: float = 2e-4, n_threads: int = 1):
        self.cell = cell
        self.penetration_tolerance = float(penetration_tolerance)
        self.model = cell.model()
        self.data = mujoco.MjData(self.model)
        cell.reset_data(self.model, self.data)
        m = self.model
        self.sets = geom_sets(m, cell)
        self._arm_qadr = np.array([m.joint(j).qposadr[0] for j in cell.arm_joint_names])
        if np.array_equal(self._arm_qadr, np.arange(self._arm_qadr[0], self._arm_qadr[0] + 6)):
            self._arm_qadr = slice(int(self._arm_qadr[0]), int(self._arm_qadr[0]) + 6)  # a view, not a gather
        self._finger_qadr = np.array([m.joint(j).qposadr[0] for j in cell.finger_joint_names])
        self._pad_qadr = np.array([m.joint(j).qposadr[0] for j in cell.pad_joint_names])
        self._free_qadr = {s: m.joint(f"{s}_free").qposadr[0] for s in cell.sample_body_names}
        self._tcp_site = m.site(cell.tcp_site).id
        self.lower, self.upper = cell.joint_position_lower, cell.joint_position_upper
        # Prune pairs the filter can never count (environment or free samples among themselves): environment
        # geoms only test robot geoms, samples only robot geoms; the held sample is re-enabled per query.
        env = ~self.sets["robot"] & ~self.sets["sample"]
        m.geom_conaffinity[env] = 1
        # Fingers and pads get their own bit (contype 8): the held sample (4, 7 while held) then never meets them,
        # so MuJoCo does not compute the grasp's contacts (always allowed) on every query; free samples (4, 9)
        # and the environment (2, 1) still meet them, and so does the rest of the robot (1, 7).
        grip = self.sets["grip"]
        m.geom_contype[grip] = 8
        m.geom_conaffinity[grip] = 1 | 2 | 8
        m.geom_conaffinity[self.sets["sample"]] = 1 | 8
        self._sample_geoms = {s: np.nonzero(self.sets["sample_index"] == i)[0]
                              for i, s in enumerate(cell.sample_body_names)}
        self._aff_default = m.geom_conaffinity.copy()
        self.n_threads = max(1, int(n_threads))
        self._scene_qpos = self.data.qpos.copy()
        self._pool = None
        self._clearance = 0.0
        self._movable = self.sets["robot"] | self.sets["sample"]
        self._sample_names = tuple(cell.sample_body_names)  # (a property that builds the tuple on every call)
        self._rules: dict[int, np.ndarray] = {}

    # ---------------------------------------------------------------- scene the planner believes in
    def set_scene_qpos(self, qpos: np.ndarray) -> None:
        """Take the whole scene (sample poses, disk angle, ...) from a full ``qpos`` (e.g. the sim's state)."""
        qpos = np.asarray(qpos, dtype=float)
        if qpos.shape != (self.model.nq,):
            raise ValueError(f"qpos needs shape ({self.model.nq},), got {qpos.shape}")
        self._scene_qpos = qpos.copy()

    def set_object_pose(self, name: str, T_base_object: np.ndarray) -> None:
        """Place sample ``name`` at ``T_base_object`` (4x4) in the scene."""
        a = self._free_qadr[name]
        self._scene_qpos[a:a + 7] = pose_from_T(np.asarray(T_base_object, dtype=float))

    def set_disk_angle(self, angle: float) -> None:
        """Turn the carrier disk to ``angle`` [rad] (samples in its holes turn with it)."""
        self.data.qpos[:] = self._scene_qpos
        set_disk_angle(self.model, self.data, self.cell, angle)
        self._scene_qpos = self.data.qpos.copy()

    # ---------------------------------------------------------------- queries
    def _held(self, held_object) -> HeldObject | None:
        if held_object is None:
            return None
        if isinstance(held_object, HeldObject):
            return held_object
        name, T = held_object
        return HeldObject(str(name), np.asarray(T, dtype=float))

    def _check_q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape[-1] != 6 or not np.all(np.isfinite(q)):
            raise ValueError(f"q must be finite with 6 joint values, got shape {q.shape}")
        return q

    def _pose(self, data: mujoco.MjData, q, gripper_opening, held: HeldObject | None) -> int:
        """Write the query into ``data`` and run kinematics + collision; returns the held sample index or -1."""
        m = self.model
        qpos = data.qpos  # one view of the buffer (each attribute access makes a new one)
        qpos[:] = self._scene_qpos
        qpos[self._arm_qadr] = q
        if gripper_opening is not None:
            qpos[self._finger_qadr] = float(gripper_opening) / 2.0
        qpos[self._pad_qadr] = 0.0
        held_index = -1
        if held is not None:
            mujoco.mj_kinematics(m, data)
            R_tcp = data.site_xmat[self._tcp_site].reshape(3, 3)
            T = held.T_tcp_object
            a = self._free_qadr[held.name]
            qpos[a:a + 3] = R_tcp @ T[:3, 3] + data.site_xpos[self._tcp_site]
            quat = np.empty(4)  # per call: the batch's threads share this model
            mujoco.mju_mat2Quat(quat, (R_tcp @ T[:3, :3]).ravel())
            qpos[a + 3:a + 7] = quat
            held_index = self._sample_names.index(held.name)
        mujoco.mj_kinematics(m, data)
        mujoco.mj_collision(m, data)
        return held_index

    def _enable_held(self, held: HeldObject | None) -> None:
        self.model.geom_conaffinity[:] = self._aff_default
        if held is not None:
            if held.name not in self._free_qadr:
                raise ValueError(f"unknown held object {held.name!r}; samples are {self.cell.sample_body_names}")
            self.model.geom_conaffinity[self._sample_geoms[held.name]] = 7

    def _set_clearance(self, clearance: float) -> None:
        clearance = float(clearance)
        if not (np.isfinite(clearance) and clearance >= 0):
            raise ValueError(f"clearance must be >= 0 m, got {clearance}")
        if clearance != self._clearance:
            self.model.geom_margin[self._movable] = clearance
            self._clearance = clearance

    def _counted(self, data: mujoco.MjData, held_index: int) -> np.ndarray:
        n = data.ncon
        c = data.contact
        return contact_counts(c.geom1[:n], c.geom2[:n], c.dist[:n], self.sets, held_index,
                              self.penetration_tolerance, self._clearance)

    def _any_counted(self, data: mujoco.MjData, held_index: int) -> bool:
        """``np.any(self._counted(data, held_index))`` without the rule's array work when no contact is deep
        enough to count (the common case of a free state): without a clearance only contacts penetrating by more
        than the tolerance can count, so the rule runs on those alone."""
        n = data.ncon
        if n == 0:
            return False
        c = data.contact
        if self._clearance > 0:
            return bool(np.any(contact_counts(c.geom1[:n], c.geom2[:n], c.dist[:n], self.sets, held_index,
                                              self.penetration_tolerance, self._clearance)))
        deep = np.flatnonzero(c.dist[:n] < -self.penetration_tolerance)
        if not len(deep):
            return False
        return bool(self._rule(held_index)[c.geom1[deep], c.geom2[deep]].any())

    def _rule(self, held_index: int) -> np.ndarray:
        """`unexpected_contacts` for every geom pair (ngeom, ngeom) given the held sample index, cached: one
        table look-up per contact instead of the rule's array expressions on a handful of contacts."""
        tab = self._rules.get(held_index)
        if tab is None:
            g = np.arange(self.model.ngeom)
            G1, G2 = np.meshgrid(g, g, indexing="ij")
            tab = unexpected_contacts(G1.ravel(), G2.ravel(), self.sets, held_index).reshape(G1.shape)
            self._rules[held_index] = tab
        return tab

    def in_collision(self, q, gripper_opening: float | None = None, held_object=None,
                     clearance: float = 0.0) -> bool:
        """True if the robot at ``q`` [rad] (gripper ``gripper_opening`` [m], default: as in the scene; holding
        ``held_object`` = `HeldObject` or (name, T_tcp_object)) has a counted contact (within ``clearance`` [m]
        of the world, see the class docstring)."""
        q = self._check_q(q)
        held = self._held(held_object)
        self._enable_held(held)
        self._set_clearance(clearance)
        hi = self._pose(self.data, q, gripper_opening, held)
        return self._any_counted(self.data, hi)

    def geom_poses(self, q=None, gripper_opening: float | None = None,
                   held_object=None) -> tuple[np.ndarray, np.ndarray]:
        """World (= base) poses of every geom of the model in the scene the model believes in, with the robot at
        ``q`` [rad] (None: as in the scene) and the given gripper opening / held object: positions (ngeom, 3) [m]
        and rotation matrices (ngeom, 3, 3). For fast approximate checkers that need the same geometry."""
        held = self._held(held_object)
        if q is None:
            self.data.qpos[:] = self._scene_qpos
            mujoco.mj_kinematics(self.model, self.data)
        else:
            self._enable_held(held)
            self._pose(self.data, self._check_q(q), gripper_opening, held)
        return self.data.geom_xpos.copy(), self.data.geom_xmat.reshape(-1, 3, 3).copy()

    @property
    def scene_qpos(self) -> np.ndarray:
        """A copy of the full ``qpos`` of the scene the model believes in (see `set_scene_qpos`)."""
        return self._scene_qpos.copy()

    def contacts(self, q, gripper_opening: float | None = None, held_object=None,
                 clearance: float = 0.0) -> list[Contact]:
        """The counted contacts at ``q`` (see `in_collision`), with geom/body names and signed distance [m]."""
        q = self._check_q(q)
        held = self._held(held_object)
        self._enable_held(held)
        self._set_clearance(clearance)
        hi = self._pose(self.data, q, gripper_opening, held)
        mask = self._counted(self.data, hi)
        m = self.model
        out = []
        for i in np.nonzero(mask)[0]:
            g1, g2 = int(self.data.contact.geom1[i]), int(self.data.contact.geom2[i])
            out.append(Contact(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g1),
                               mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g2),
                               mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g1]),
                               mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g2]),
                               float(self.data.contact.dist[i])))
        return out

    def in_collision_batch(self, Q, gripper_opening: float | None = None, held_object=None,
                           clearance: float = 0.0) -> np.ndarray:
        """`in_collision` for every row of ``Q`` (N, 6) [rad]; returns a bool array (N,). With ``n_threads`` > 1
        the rows are split over threads, each with its own MjData (results are identical)."""
        Q = self._check_q(np.atleast_2d(Q))
        held = self._held(held_object)
        self._enable_held(held)
        self._set_clearance(clearance)
        out = np.zeros(len(Q), dtype=bool)

        def run(data: mujoco.MjData, rows: np.ndarray) -> None:
            for r in rows:
                hi = self._pose(data, Q[r], gripper_opening, held)
                out[r] = self._any_counted(data, hi)

        if self.n_threads == 1 or len(Q) < 2 * self.n_threads:
            run(self.data, np.arange(len(Q)))
            return out
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.n_threads)
            self._datas = [mujoco.MjData(self.model) for _ in range(self.n_threads)]
        chunks = np.array_split(np.arange(len(Q)), self.n_threads)
        list(self._pool.map(run, self._datas, chunks))
        return out

    def T_base_object(self, name: str) -> np.ndarray:
        """Pose of sample ``name`` in the scene the model believes in (4x4)."""
        a = self._free_qadr[name]
        return T_from_pose(self._scene_qpos[a:a + 7])
