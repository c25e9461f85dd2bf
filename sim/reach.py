"""Is the task feasible in a cell? The vertical insertion of a held sample into each hole of the carrier disk.

Ground truth for the cell's geometry (used by its tests and to size `sim.cell.MachineParams`): for a hole at a
disk angle, the tool pointing straight down at ``n_yaws`` yaws about the vertical, the arm configuration found by
`sim.kinematics.Kinematics.ik` from the home pose (the wrist's last joint started at quarter turns, the first
start that converges is taken: "the configuration the IK picks"), holding the tallest sample so that its bottom
is ``release_height`` above the platen (the release pose of the demonstrations, `TaskGeometry`), the clearance
is the smallest distance [m] (MuJoCo ``mj_geomDistance``) between any robot geom or the held sample and the
machine's head (arm, motor, spindle, column). Negative = penetration.

Units: m, rad. Frames: base (= MuJoCo world).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from schemas.geometry import make_T, pose_from_T, rot_z
from sim.cell import Cell, set_disk_angle

HEAD_GEOMS = ("machine_arm", "machine_motor", "machine_spindle", "machine_column")
R_DOWN = np.diag([1.0, -1.0, -1.0])  # tool pointing down, TCP y along base -y at zero yaw


@dataclass(frozen=True)
class InsertionClearance:
    """Best vertical insertion into one hole: ``clearance`` [m] to the head (max over the yaws tried; -inf if IK
    failed at every yaw), the ``yaw`` [rad] it was reached at (T_base_tcp = make_T(R_DOWN @ rot_z(yaw), p)),
    the joints ``q`` [rad] and whether that pose is also free of any other counted contact (``collision_free``:
    `sim.collision.CollisionModel.in_collision`)."""

    hole: int
    disk_angle: float
    clearance: float
    yaw: float
    q: np.ndarray | None
    collision_free: bool


def release_tcp_height(cell: Cell, sample_height: float, release_height: float = 0.004) -> float:
    """TCP height [m] at the release of a sample of ``sample_height`` [m] gripped with the pads' centre 12 mm
    below its top (the demonstrations' grasp), its bottom ``release_height`` [m] above the platen."""
    below = sample_height - min(0.012, sample_height - 0.0165)
    return max(cell.platen_top_z + release_height + below,
               cell.disk_top_z + cell.params.gripper.pad_height / 2 + 0.002)


def held_sample_offset(sample_height: float) -> np.ndarray:
    """T_tcp_sample of the demonstrations' grasp: sample axis along the tool, its top 12 mm above the TCP."""
    below = sample_height - min(0.012, sample_height - 0.0165)
    return make_T(None, (0.0, 0.0, below - sample_height / 2))  # TCP z points down: the centre is above = -z


class InsertionChecker:
    """Computes `InsertionClearance` for the holes of ``cell`` (see the module docstring)."""

    def __init__(self, cell: Cell, n_yaws: int = 24, release_height: float = 0.004):
        from sim.collision import CollisionModel
        from sim.kinematics import Kinematics

        self.cell = cell
        self.kin = Kinematics(cell)
        self.cm = CollisionModel(cell)
        self.model = cell.model()
        self.data = mujoco.MjData(self.model)
        cell.reset_data(self.model, self.data)
        self.qpos0 = self.data.qpos.copy()
        m = self.model
        self.yaws = 2 * np.pi * np.arange(n_yaws) / n_yaws
        self.sample = cell.sample_body_names[int(np.argmax(cell.sample_heights))]
        h = float(cell.params.tray.sample_height_range[1])
        self.T_tcp_sample = held_sample_offset(h)
        self.z_tcp = release_tcp_height(cell, h, release_height)
        robot_bodies = {m.body(b).id for b in cell.robot_body_names}
        self.robot_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] in robot_bodies]
        self.sample_geom = m.geom(self.sample).id
        self.head_geoms = [m.geom(n).id for n in HEAD_GEOMS]
        self._arm = np.array([m.joint(j).qposadr[0] for j in cell.arm_joint_names])
        self._fing = np.array([m.joint(j).qposadr[0] for j in cell.finger_joint_names])
        self._free = m.joint(f"{self.sample}_free").qposadr[0]
        r = cell.params.tray.sample_diameter / 2
        self.opening = 2 * r / np.sin(cell.params.gripper.pad_half_angle)
        home = np.array(cell.params.robot.home_q)
        self.starts = [home + np.array([0, 0, 0, 0, 0, k * np.pi / 2 - np.pi / 2]) for k in range(4)]

    def ik(self, T_base_tcp: np.ndarray) -> np.ndarray | None:
        for s in self.starts:
            r = self.kin.ik(T_base_tcp, s, frame="tcp", max_iterations=300)
            if r.success:
                return r.q
        return None

    def head_distance(self, q: np.ndarray, disk_angle: float) -> float:
        """Smallest distance [m] between the robot (and the held sample) at ``q`` and the head's geoms."""
        m, d = self.model, self.data
        d.qpos[:] = self.qpos0
        set_disk_angle(m, d, self.cell, disk_angle, carry_samples=False)
        d.qpos[self._arm] = q
        d.qpos[self._fing] = self.opening / 2
        d.qpos[self._free:self._free + 7] = pose_from_T(self.kin.T_base_tcp(q) @ self.T_tcp_sample)
        mujoco.mj_kinematics(m, d)
        best = np.inf
        for g in self.robot_geoms + [self.sample_geom]:
            for h in self.head_geoms:
                best = min(best, mujoco.mj_geomDistance(m, d, g, h, 0.2, None))
        return float(best)

    def hole(self, hole: int, disk_angle: float) -> InsertionClearance:
        H = self.cell.hole_poses(disk_angle)[hole]
        best = (-np.inf, 0.0, None)
        for yaw in self.yaws:
            T = make_T(R_DOWN @ rot_z(yaw), (H[0, 3], H[1, 3], self.z_tcp))
            q = self.ik(T)
            if q is None:
                continue
            c = self.head_distance(q, disk_angle)
            if c > best[0]:
                best = (c, float(yaw), q)
        free = False
        if best[2] is not None:
            self.cm.set_disk_angle(disk_angle)
            free = not self.cm.in_collision(best[2], self.opening, (self.sample, self.T_tcp_sample))
        return InsertionClearance(hole, float(disk_angle), float(best[0]), best[1], best[2], free)

    def sweep(self, disk_angles) -> list[InsertionClearance]:
        """`hole` for every hole at every angle of ``disk_angles`` [rad]."""
        return [self.hole(i, a) for a in disk_angles for i in range(self.cell.params.machine.n_holes)]
