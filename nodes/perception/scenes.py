"""Simulated views for the perception benchmarks and tests (the sim side: this module reads ground truth).

Nothing here is used by the perception algorithms themselves; `nodes.perception.bench` and the tests use it to
pose the cell (arm by IK, held sample, disk angle), render D435 frames with the real `sim.camera.DepthRenderer`
and noise model, and return the truth they are judged against.

Frames: ``base`` (MuJoCo world), ``d435_optical`` (z forward, x right, y down), ``tcp``. Units: m, rad.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from sim.camera import D435Params, DepthRenderer, depth_to_points
from sim.cell import Cell, set_disk_angle
from sim.kinematics import Kinematics, inv_T, make_T, pose_from_T, rot_x, rot_y, rot_z


@dataclass
class Frame:
    """One rendered view: points (N, 3) float32 in d435_optical, T_base_optical, the depth image, and the
    scene's truth (qpos) it was rendered from."""

    points: np.ndarray
    T_base_optical: np.ndarray
    depth: np.ndarray
    qpos: np.ndarray
    q: np.ndarray


class SimViews:
    """Poses the cell and renders D435 frames of it. One OpenGL context; use from one thread.

    mode: D435 mode ("848x480" or "424x240"); stride: point decimation as the depth camera node's
    ``points_stride``.
    """

    def __init__(self, cell: Cell, mode: str = "848x480", stride: int = 2):
        self.cell = cell
        self.model = cell.model()
        self.data = mujoco.MjData(self.model)
        cell.reset_data(self.model, self.data)
        self.qpos0 = self.data.qpos.copy()
        self.kin = Kinematics(cell)
        self.cam = D435Params()
        self.mode = mode
        self.stride = stride
        self.renderer = DepthRenderer(self.model, cell.camera_name, mode=mode, params=self.cam)
        m = self.model
        self.arm_qadr = np.array([m.joint(j).qposadr[0] for j in cell.arm_joint_names])
        self.finger_qadr = np.array([m.joint(j).qposadr[0] for j in cell.finger_joint_names])
        self.free_qadr = {s: m.joint(f"{s}_free").qposadr[0] for s in cell.sample_body_names}
        self.intrinsics = self.cam.intrinsics(mode)

    def close(self) -> None:
        self.renderer.close()

    # -- scene -----------------------------------------------------------------------------------------------
    def scene_qpos(self, q, opening: float, disk_angle: float | None = None,
                   held: tuple[str, np.ndarray] | None = None) -> np.ndarray:
        """Full qpos: arm at q [rad], gripper opening [m], disk at disk_angle [rad] (default: the cell's), and
        optionally held = (sample name, T_tcp_sample) placed rigidly at the TCP."""
        d = self.data
        d.qpos[:] = self.qpos0
        if disk_angle is not None:
            set_disk_angle(self.model, d, self.cell, disk_angle)
        d.qpos[self.arm_qadr] = q
        d.qpos[self.finger_qadr] = opening / 2.0
        if held is not None:
            name, T_tcp_s = held
            T = self.kin.T_base_tcp(q) @ T_tcp_s
            a = self.free_qadr[name]
            d.qpos[a:a + 7] = pose_from_T(T)
        return d.qpos.copy()

    def ik_optical(self, T_base_optical: np.ndarray, q0=None):
        """Arm joints putting the optical frame at T_base_optical, or None if IK fails."""
        home = np.array(self.cell.params.robot.home_q)
        starts = [] if q0 is None else [np.asarray(q0, float)]
        for k in range(4):  # the wrist's last joint turned by quarter turns: IK from home misses some yaws
            starts.append(home + np.array([0, 0, 0, 0, 0, k * np.pi / 2 - np.pi / 2]))
        for s in starts:
            r = self.kin.ik(T_base_optical, s, frame="camera_optical", max_iterations=300)
            if r.success:
                return r.q
        return None

    def render(self, qpos: np.ndarray, rng: np.random.Generator) -> Frame:
        """Render a D435 frame of the scene at qpos (noise drawn from rng)."""
        r = self.renderer
        r.set_qpos(qpos)
        depth = r.render(rng)
        pts = depth_to_points(depth, self.intrinsics, stride=self.stride, depth_unit=self.cam.depth_unit_m)
        return Frame(pts, r.camera_pose(), depth, qpos.copy(), qpos[self.arm_qadr].copy())

    def ray_hits(self, origin: np.ndarray, targets: np.ndarray, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(geom id, distance [m]) of the first visible geom (groups 0-2) along rays origin -> each target."""
        d = self.data
        d.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, d)
        v = np.asarray(targets, float) - origin
        n = np.linalg.norm(v, axis=1)
        vec = (v / n[:, None]).reshape(-1)
        gid = np.full(len(v), -1, np.int32)
        dist = np.full(len(v), -1.0)
        group = np.array([1, 1, 1, 0, 0, 0], np.uint8)
        cam_body = self.model.body(self.cell.camera_body).id  # rays start on the lens, inside its housing
        mujoco.mj_multiRay(self.model, d, np.asarray(origin, float), vec, group, 1, cam_body, gid, dist, None,
                           len(v), 10.0)
        return gid, dist


def tool_down_R(yaw: float, tilt_x: float = 0.0, tilt_y: float = 0.0) -> np.ndarray:
    """R_base_flange with the tool axis pointing down, turned by yaw about base z and tilted [rad]."""
    return rot_z(yaw) @ rot_x(np.pi) @ rot_x(tilt_x) @ rot_y(tilt_y)


def optical_pose_looking_at(cell: Cell, aim: np.ndarray, distance: float, R_base_flange: np.ndarray) -> np.ndarray:
    """T_base_optical with the flange orientation R_base_flange whose optical axis passes through aim at the
    given distance [m] along it."""
    R = R_base_flange @ cell.T_flange_optical[:3, :3]
    p = np.asarray(aim, float) - distance * R[:, 2]
    return make_T(R, p)


def point_bodies(sv: SimViews, frame: Frame) -> np.ndarray:
    """Truth label of every point of a frame: the MuJoCo body id of the geom its pixel ray hits first (-1 none),
    from rays cast from the optical centre through each point."""
    T = frame.T_base_optical
    P = frame.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    gid, dist = sv.ray_hits(T[:3, 3], P, frame.qpos)
    # what lies nearer than the near clip plane (the bracket by the lens) the renderer never sees: cast those rays
    # again from the clip distance on along each ray (truth labelling only, a loop over few rays)
    near = np.nonzero((gid >= 0) & (dist < sv.renderer.clip_near_m * 1.5))[0]
    g1 = np.zeros(1, np.int32)
    group = np.array([1, 1, 1, 0, 0, 0], np.uint8)
    for i in near:
        v = P[i] - T[:3, 3]
        v /= np.linalg.norm(v)
        start = T[:3, 3] + v * sv.renderer.clip_near_m * 1.5
        dd = mujoco.mj_ray(sv.model, sv.data, start, v, group, 1, -1, g1)
        gid[i] = g1[0] if dd >= 0 else -1
    body = np.where(gid >= 0, sv.model.geom_bodyid[np.maximum(gid, 0)], -1)
    return body


def gripper_body_ids(sv: SimViews, held: str | None = None) -> np.ndarray:
    """Body ids of the gripper (flange/housing, camera housing, fingers, pads) and of the held sample."""
    names = ["flange", sv.cell.camera_body, *sv.cell.gripper_body_names] + ([held] if held else [])
    return np.array([sv.model.body(n).id for n in names])


@dataclass
class Approach:
    """One approach toward a hole: the target hole index, its true pose, the demonstrated target, and the
    views (T_base_optical, joints q) from far to near."""

    hole: int
    T_base_hole_true: np.ndarray
    T_base_target: np.ndarray
    views: list
    tries: int


def hole_visible(sv: SimViews, qpos: np.ndarray, cam: np.ndarray, T_base_hole: np.ndarray, radius: float,
                 ring: float = 0.006, n: int = 16) -> bool:
    """Truth check that the camera at cam sees the hole: the rays to n points on a circle ring [m] outside the
    hole rim on the top face hit there (nothing in between), and the ray to the centre passes through."""
    a = 2 * np.pi * np.arange(n) / n
    loc = np.column_stack([(radius + ring) * np.cos(a), (radius + ring) * np.sin(a), np.full(n, 1e-4)])
    pts = loc @ T_base_hole[:3, :3].T + T_base_hole[:3, 3]
    pts = np.vstack([pts, T_base_hole[:3, 3]])
    _, dist = sv.ray_hits(cam, pts, qpos)
    expect = np.linalg.norm(pts - cam, axis=1)
    ok_ring = np.all(np.abs(dist[:n] - expect[:n]) < 2e-3)
    return bool(ok_ring and dist[n] > expect[n] + 5e-3)


def draw_approach(sv: SimViews, rng: np.random.Generator, hole: int, n_views: int = 5,
                  distances=(0.45, 0.25), target_angle_deg: float = 10.0, target_xy_sigma: float = 0.001,
                  opening: float = 0.0341, held: tuple[str, np.ndarray] | None = None,
                  max_tries: int = 40) -> Approach | None:
    """An approach like the master's toward hole ``hole``: the demonstrated target is the true hole turned about
    the disk axis by U(+-target_angle_deg) plus N(0, target_xy_sigma) in xy (the disk stopped elsewhere than in
    the demonstration); the camera aims at the *target* (it does not know the truth), the target seen in the
    upper middle of the image (the fingers fill its lower part), from distances[0] to distances[1] along the
    optical axis [m], tool pointing down with a random yaw and +-8 deg tilts. Views where the truth says the
    hole is occluded, or IK fails, make the approach be drawn again (up to max_tries; None if all fail)."""
    cell = sv.cell
    T_true = cell.hole_poses()[hole]
    r_hole = cell.params.machine.hole_diameter / 2
    cx, cy = cell.params.machine.center_xy
    fx, fy, ccx, ccy, w, h = sv.intrinsics
    for tries in range(1, max_tries + 1):
        da = np.radians(rng.uniform(-target_angle_deg, target_angle_deg))
        Rz = rot_z(da)
        c = np.array([cx, cy, cell.disk_top_z])
        T_tg = np.eye(4)
        T_tg[:3, :3] = Rz @ T_true[:3, :3]
        T_tg[:3, 3] = c + Rz @ (T_true[:3, 3] - c)
        T_tg[:2, 3] += rng.normal(0.0, target_xy_sigma, 2)
        yaw = rng.uniform(-np.pi, np.pi)
        tilt = np.radians(rng.uniform(-8, 8, 2))
        R_bf = tool_down_R(yaw, *tilt)
        R_bo = R_bf @ cell.T_flange_optical[:3, :3]
        u0, v0 = rng.uniform(0.35 * w, 0.65 * w), rng.uniform(0.18 * h, 0.35 * h)
        views, q = [], None
        for d in np.linspace(distances[0], distances[1], n_views):
            u, v = u0 + rng.normal(0, 0.02 * w), v0 + rng.normal(0, 0.02 * h)
            ray = np.array([(u - ccx) / fx, (v - ccy) / fy, 1.0])
            p = T_tg[:3, 3] - d * (R_bo @ ray)
            T_bo = make_T(R_bo, p)
            q = sv.ik_optical(T_bo, q)
            if q is None:
                break
            qpos = sv.scene_qpos(q, opening, held=held)
            # both imagers must see it (the right one, 50 mm along optical +x, makes the stereo shadows)
            right = p + T_bo[:3, 0] * sv.cam.baseline_m
            if not (hole_visible(sv, qpos, p, T_true, r_hole) and hole_visible(sv, qpos, right, T_true, r_hole)):
                break
            views.append((T_bo, q.copy()))
        if len(views) == n_views:
            return Approach(hole, T_true, T_tg, views, tries)
    return None


def held_pose(rng: np.random.Generator, z_range=(-0.004, 0.006), tilt_deg: float = 2.0,
              xy_sigma: float = 0.0005) -> np.ndarray:
    """A grasp-like T_tcp_sample: the sample axis along the tool, centre shifted along it by U(z_range) [m],
    tilted by up to tilt_deg, xy offset N(0, xy_sigma) [m], turned about its axis at random."""
    t = np.radians(rng.uniform(-tilt_deg, tilt_deg, 2))
    R = rot_x(t[0]) @ rot_y(t[1]) @ rot_z(rng.uniform(-np.pi, np.pi))
    p = np.array([*rng.normal(0, xy_sigma, 2), rng.uniform(*z_range)])
    return make_T(R, p)


def tool_vertical_q(sv: SimViews, T_base_target: np.ndarray, height: float, offset: float, yaw: float,
                    q0=None):
    """Arm joints with the tool vertical (pointing down, turned by yaw about base z [rad]) and the TCP ``height``
    [m] above the target's origin, moved ``offset`` [m] against the tool's x axis (+: the camera, which sits
    64 mm along it, towards the target: 0.064 puts the camera over the target); (q, T_base_tcp), or None if IK fails. The
    master's observation poses above the taught hole are of this kind."""
    cell = sv.cell
    R = tool_down_R(yaw) @ cell.T_flange_tcp[:3, :3]
    p = np.asarray(T_base_target, float)[:3, 3] - offset * R[:, 0]
    p[2] = T_base_target[2, 3] + height
    T = make_T(R, p)
    home = np.array(cell.params.robot.home_q)
    starts = ([] if q0 is None else [np.asarray(q0, float)]) + [
        home + np.array([0, 0, 0, 0, 0, k * np.pi / 2 - np.pi / 2]) for k in range(4)]
    for s in starts:
        r = sv.kin.ik(T, s, frame="tcp", max_iterations=300)
        if r.success:
            return r.q, T
    return None


def turned_target(cell: Cell, T_base_hole: np.ndarray, angle: float, xy_noise=(0.0, 0.0)) -> np.ndarray:
    """The hole pose turned by ``angle`` [rad] about the disk axis, shifted by xy_noise [m] in base xy: a taught
    target when the disk has stopped ``-angle`` away from the demonstration's."""
    cx, cy = cell.params.machine.center_xy
    c = np.array([cx, cy, cell.disk_top_z])
    Rz = rot_z(angle)
    T = np.eye(4)
    T[:3, :3] = Rz @ T_base_hole[:3, :3]
    T[:3, 3] = c + Rz @ (T_base_hole[:3, 3] - c)
    T[:2, 3] += np.asarray(xy_noise, float)
    return T
