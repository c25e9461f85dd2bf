"""Where the master looks at the hole from: an observation pose on the way to the hole (paper IV.D, x_observ).

At the transport's end the sample hangs right above the taught hole and hides it from the wrist camera (the
hole sits at the bottom of the image, behind the held sample and the fingers), so the hole estimator sees only
the crop's edge: "no_plane". The master therefore sends the robot, after the transport, to an *observation
pose*: the tool vertical, the taught hole seen in the upper middle of the image (the fingers and the sample fill
its lower part) at ``distance`` along the line of sight (farther than the D435's Min-Z at the mode the tracker
needs, near enough for a fine point spacing), collision-free with the sample held and with a free line of sight
(the described cell's head and the robot's own links do not hide the hole's rim). It dwells there while the
hole estimator fuses views; the local replanner then splices the tail from there to above the observed hole.

Everything here uses the cell *description* (the machine, the robot, the disk at its described angle: the
taught hole), never the sim's state. Units: m, rad, s. Frames: ``base``, ``tcp``, ``camera_optical``
(D435 optical: z forward, x right, y down).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.geometry import make_T, rot_z

R_DOWN = np.diag([1.0, -1.0, -1.0])  # the tool pointing down (TCP z along base -z)


@dataclass(frozen=True)
class ViewSpec:
    """distances [m] along the line of sight to the taught hole, tried in order; v_fracs: the hole's image row
    as a fraction of the height (0 top), tried in order; n_yaws: tool yaws about the vertical tried (nearest to
    the transport end's yaw first); ring [m]: the rim ring outside the hole whose points must all be in sight
    (left and right imager); width, height, fy, cy: the depth mode's image size [px] and intrinsics [px]."""

    distances: tuple = (0.22, 0.26, 0.18, 0.30)
    v_fracs: tuple = (0.3, 0.38, 0.22)
    n_yaws: int = 24
    ring: float = 0.006
    width: int = 424
    height: int = 240
    fy: float = 216.486
    cy: float = 119.5
    baseline: float = 0.05


@dataclass
class Viewpoint:
    """The chosen observation pose: joints ``q`` [rad], ``T_base_optical``, its ``distance`` [m], image row
    fraction ``v_frac``, ``yaw`` [rad] and the number of candidates tried."""

    q: np.ndarray
    T_base_optical: np.ndarray
    distance: float
    v_frac: float
    yaw: float
    tried: int


class SightCheck:
    """Free line of sight in the described cell (MuJoCo rays on the cell's model, the disk at its described
    angle, the robot at ``q``): every point of a ring just outside the hole's rim on the disk top is the first
    surface hit from the camera (and from the right imager, ``baseline`` along optical +x)."""

    def __init__(self, cell):
        import mujoco

        self.mj = mujoco
        self.cell = cell
        self.model = cell.model()
        self.data = mujoco.MjData(self.model)
        cell.reset_data(self.model, self.data)
        self.qadr = np.array([self.model.joint(j).qposadr[0] for j in cell.arm_joint_names])
        self.cam_body = self.model.body(cell.camera_body).id

    def visible(self, q, T_base_optical: np.ndarray, T_base_hole: np.ndarray, radius: float, ring: float,
                baseline: float, n: int = 16) -> bool:
        mj, m, d = self.mj, self.model, self.data
        d.qpos[self.qadr] = q
        mj.mj_kinematics(m, d)
        a = 2 * np.pi * np.arange(n) / n
        loc = np.column_stack([(radius + ring) * np.cos(a), (radius + ring) * np.sin(a), np.full(n, 1e-4)])
        pts = loc @ T_base_hole[:3, :3].T + T_base_hole[:3, 3]
        group = np.array([1, 1, 1, 0, 0, 0], np.uint8)
        for origin in (T_base_optical[:3, 3], T_base_optical[:3, 3] + baseline * T_base_optical[:3, 0]):
            v = pts - origin
            dist_true = np.linalg.norm(v, axis=1)
            vec = (v / dist_true[:, None]).reshape(-1)
            gid = np.full(n, -1, np.int32)
            dist = np.full(n, -1.0)
            mj.mj_multiRay(m, d, np.asarray(origin, float), vec, group, 1, self.cam_body, gid, dist, None, n, 10.0)
            if not np.all(np.abs(dist - dist_true) < 2e-3):
                return False
        return True


def observation_pose(kin, valid, sight: SightCheck | None, T_base_hole: np.ndarray, q_ref: np.ndarray,
                     hole_radius: float, spec: ViewSpec = ViewSpec()) -> Viewpoint | None:
    """The observation pose nearest (in joints) to ``q_ref`` (the transport's end) among the candidates: tool
    vertical at ``spec.n_yaws`` yaws (the one of ``q_ref`` first), each distance and image row of ``spec``; the
    first (distance, row) with a valid (``valid(q) -> bool``: limits and collisions, the sample held) and
    visible (``sight``; None: not checked) candidate wins, the yaw nearest ``q_ref``'s among them. None: none."""
    T_ref = kin.T_base_tcp(q_ref)
    yaw_ref = float(np.arctan2(-T_ref[1, 0], T_ref[0, 0]))  # R_DOWN @ rot_z(yaw): x axis (cos, -sin, 0)
    dy = np.r_[0.0, np.ravel([[k, -k] for k in range(1, spec.n_yaws // 2 + 1)])] * (2 * np.pi / spec.n_yaws)
    R_tcp_opt = (np.linalg.inv(kin.frame_pose(q_ref, "tcp")) @ kin.frame_pose(q_ref, "camera_optical"))[:3, :3]
    tried = 0
    for dist in spec.distances:
        for vf in spec.v_fracs:
            ray = np.array([0.0, (vf * spec.height - spec.cy) / spec.fy, 1.0])
            ray /= np.linalg.norm(ray)
            best = None
            for d_yaw in dy:
                yaw = yaw_ref + d_yaw
                R_bo = R_DOWN @ rot_z(yaw) @ R_tcp_opt
                p = T_base_hole[:3, 3] - dist * (R_bo @ ray)
                T_bo = make_T(R_bo, p)
                tried += 1
                r = kin.ik(T_bo, q_ref, frame="camera_optical", max_iterations=200)
                if not r.success or not valid(r.q):
                    continue
                if sight is not None and not sight.visible(r.q, T_bo, T_base_hole, hole_radius, spec.ring,
                                                           spec.baseline):
                    continue
                cost = float(np.max(np.abs(r.q - q_ref)))
                if best is None or cost < best[0]:
                    best = (cost, Viewpoint(r.q.copy(), T_bo, dist, vf, float(yaw), 0))
                if abs(d_yaw) > np.pi / 3 and best is not None:
                    break  # far yaws only when the near ones all failed
            if best is not None:
                best[1].tried = tried
                return best[1]
    return None


def joint_leg(q0: np.ndarray, q1: np.ndarray, max_speed: float = 0.6, rate_hz: float = 50.0,
              min_s: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A minimum-jerk joint move from rest at ``q0`` to rest at ``q1`` [rad]: ``(times (k,) s from 0, positions
    (k, n) rad, velocities (k, n) rad/s)``, its duration such that no joint exceeds ``max_speed`` [rad/s] (the
    peak of a minimum-jerk move is 1.875 x the mean), at least ``min_s`` [s], knots at ``rate_hz`` [Hz]."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    T = max(min_s, 1.875 * float(np.max(np.abs(q1 - q0))) / max_speed)
    k = max(2, int(np.ceil(T * rate_hz)) + 1)
    t = np.linspace(0.0, T, k)
    tau = t / T
    s = tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)
    ds = 30 * tau ** 2 * (1 - tau) ** 2 / T
    dq = q1 - q0
    return t, q0 + s[:, None] * dq, ds[:, None] * dq


def leg_valid(valid_batch, positions: np.ndarray, step: float = 0.01) -> bool:
    """Every state of the joint path (and states between its knots, at most ``step`` [rad] apart) valid."""
    P = np.asarray(positions, float)
    out = [P[:1]]
    for a, b in zip(P[:-1], P[1:]):
        n = max(1, int(np.ceil(np.max(np.abs(b - a)) / step)))
        out.append(a + np.linspace(0, 1, n + 1)[1:, None] * (b - a))
    return bool(np.all(valid_batch(np.vstack(out))))


class Observer:
    """The master's observation leg over the described cell: ``__call__(q_ref, T_base_hole, held, T_tcp_object,
    opening)`` -> ``(viewpoint, times, positions, velocities)`` of the minimum-jerk joint move from ``q_ref``
    (the transport's end, at rest) to the observation pose, checked collision-free with ``held`` (the sample's
    body name, at ``T_tcp_object``) in the gripper open at ``opening`` [m]; raises ValueError saying why there is
    none. Built on `sim.kinematics.Kinematics` and `nodes.planning.scene.PlanningScene` of the cell."""

    def __init__(self, cell, spec: ViewSpec = ViewSpec(), max_speed: float = 1.0, rate_hz: float = 50.0):
        from nodes.planning.scene import PlanningScene
        from sim.kinematics import Kinematics

        self.cell, self.spec, self.max_speed, self.rate_hz = cell, spec, max_speed, rate_hz
        self.kin = Kinematics(cell)
        self.scene = PlanningScene(cell)
        self.sight = SightCheck(cell)
        self.hole_radius = cell.params.machine.hole_diameter / 2

    def free(self, positions, opening: float) -> bool:
        """Every state of the joint path ``positions`` (K, 6) [rad], and between its knots, collision free in the
        described cell with the gripper open at ``opening`` [m] and nothing held."""
        self.scene.set_attachment(opening, None)
        return leg_valid(self.scene.valid_batch, positions)

    def __call__(self, q_ref, T_base_hole, held: str, T_tcp_object, opening: float):
        from sim.collision import HeldObject

        self.scene.set_attachment(opening, HeldObject(held, np.asarray(T_tcp_object, float)) if held else None)
        vp = observation_pose(self.kin, self.scene.valid, self.sight, np.asarray(T_base_hole, float),
                              np.asarray(q_ref, float), self.hole_radius, self.spec)
        if vp is None:
            raise ValueError(f"no collision-free observation pose with the hole in sight ({self.spec.distances} m, "
                             f"rows {self.spec.v_fracs}, {self.spec.n_yaws} yaws)")
        t, P, V = joint_leg(q_ref, vp.q, self.max_speed, self.rate_hz)
        if not leg_valid(self.scene.valid_batch, P):
            raise ValueError(f"the move to the observation pose ({vp.distance:.2f} m, yaw {vp.yaw:.2f} rad) "
                             f"collides")
        return vp, t, P, V
