"""Rerun mappings of the perception family's messages (registered with the mirror by ``nodes``).

How the paper draws them: the hole candidates the estimator considered, coloured by their area ratio (red 0 ..
green 1, ratios on hover), and the chosen estimate as a ring of the hole's diameter with its axes (green: found;
orange: the demonstrated target kept); the tracked object's pose against the gripper, with a line from the
gripper frame to the object. Poses are given in their header's frame; one the mirror has seen a pose stream for
(the TCP's ``ee_pose``, the camera's ``pose``: :meth:`pbd.rerun_mirror.Mirror.set_frame`) is drawn in the base
frame, at the latest pose of that frame.

The estimate's uncertainty (``HoleEstimate.covariance``, m^2, in the message's frame) is drawn as its 3-sigma
ellipsoid at ``.../uncertainty`` when the estimate was found (a kept target states no covariance).

===================================  ==========================================================
HoleEstimate                         ``.../pose`` Transform3D + axes + ring (LineStrips3D) + one label;
                                     ``.../uncertainty`` Ellipsoids3D (3 sigma of the position covariance);
                                     ``.../candidates`` Points3D; Scalars ``.../found``, ``.../inliers``;
                                     a line at ``.../message`` when the estimator's message changes
ObjectPose                           Transform3D + axes + label (the object), ``.../link`` line from the
                                     gripper frame; Scalars ``.../fitness``, ``.../rmse``; a line at
                                     ``.../events`` when tracking starts or stops
===================================  ==========================================================
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from pbd.rerun_blueprint import LOG, SIGNALS
from pbd.rerun_mirror import MARKER_RADIUS_M, Mirror, child, mapper
from schemas import HoleEstimate, ObjectPose

HOLE_RADIUS_M = 0.0151  # the ring drawn at the estimate: the carrier disk's hole (30.2 mm) [m]
FOUND_RGB, KEPT_RGB = (60, 220, 90), (255, 160, 40)
TRACKING_RGB, LOST_RGB = (60, 220, 90), (150, 150, 150)
RING_SEGMENTS = 48


def ring(radius: float, n: int = RING_SEGMENTS) -> np.ndarray:
    """A closed circle of ``radius`` in the xy plane (n + 1, 3)."""
    a = np.linspace(0.0, 2 * np.pi, n + 1)
    return np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros_like(a)], 1)


def ratio_colors(ratios) -> np.ndarray:
    """Red (0) .. green (1) per area ratio, (k, 3) uint8."""
    r = np.clip(np.asarray(ratios, float), 0.0, 1.0)[:, None]
    return ((1 - r) * [230, 60, 60] + r * [60, 220, 90]).astype(np.uint8)


SIGMAS = 3.0  # the uncertainty ellipsoid's half sizes, in standard deviations


def covariance_ellipsoid(cov: np.ndarray, R_base_frame: np.ndarray, sigmas: float = SIGMAS):
    """(half_sizes (3,), quaternion xyzw (4,)) of the ``sigmas`` ellipsoid of a 3x3 position covariance given in a
    frame rotated by ``R_base_frame`` from base: the covariance's principal axes and their standard deviations."""
    c = R_base_frame @ (0.5 * (cov + cov.T)) @ R_base_frame.T
    w, V = np.linalg.eigh(c)
    if np.linalg.det(V) < 0:
        V[:, 0] = -V[:, 0]
    from schemas.geometry import mat_to_quat  # (w, x, y, z)

    q = mat_to_quat(V)
    return sigmas * np.sqrt(np.clip(w, 0.0, None)), np.array([q[1], q[2], q[3], q[0]])


def matrix_transform(T: np.ndarray) -> rr.Transform3D:
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def placed(m: Mirror, ent: str, frame: str, T_frame_x: np.ndarray) -> np.ndarray:
    """T_base_x of a pose in ``frame``; if the frame was never seen, the pose as given, with one warning line at
    ``<ent>/message``."""
    T = m.to_base(frame, T_frame_x)
    if T is None:
        if m.once(child(ent, "unplaced")):
            m.log(child(ent, "message"), rr.TextLog(f"frame {frame!r} unknown to the mirror: drawn as if in base",
                                                    level=rr.TextLogLevel.WARN))
        return T_frame_x
    return T


@mapper(HoleEstimate, views={SIGNALS: ("found", "inliers"), LOG: ("message",)})
def _hole(m: Mirror, ent, msg: HoleEstimate):
    frame = msg.header.frame_id
    T = placed(m, ent, frame, msg.pose.matrix())
    rgb = FOUND_RGB if msg.found else KEPT_RGB
    pose = child(ent, "pose")
    m.log(pose, matrix_transform(T), rr.TransformAxes3D(0.03),
          rr.LineStrips3D([ring(HOLE_RADIUS_M)], radii=0.0015, colors=rgb),
          rr.Points3D([[0.0, 0.0, 0.0]], radii=0.002, colors=rgb, show_labels=True,
                      labels=["hole" if msg.found else "hole (demonstrated)"]))
    if msg.found and msg.views > 0:
        Tf = m.to_base(frame, np.eye(4)) if frame not in ("", "base", "world") else np.eye(4)
        half, q = covariance_ellipsoid(msg.covariance, (np.eye(4) if Tf is None else Tf)[:3, :3])
        m.log(child(ent, "uncertainty"), rr.Ellipsoids3D(
            centers=[T[:3, 3]], half_sizes=[half], quaternions=[rr.Quaternion(xyzw=q)], colors=rgb,
            fill_mode=rr.components.FillMode.MajorWireframe, labels=[f"3 sigma: {1e3 * half.max():.2f} mm"], show_labels=False))
    if len(msg.candidates):
        pts = msg.candidates
        if frame not in ("", "base", "world"):
            Tf = m.to_base(frame, np.eye(4))
            if Tf is not None:
                pts = pts @ Tf[:3, :3].T + Tf[:3, 3]
        m.log(child(ent, "candidates"), rr.Points3D(
            pts, radii=MARKER_RADIUS_M * 0.6, colors=ratio_colors(msg.area_ratios),
            labels=[f"area ratio {r:.2f}" for r in msg.area_ratios.tolist()], show_labels=False))
    m.scalar(child(ent, "found"), float(msg.found))
    m.scalar(child(ent, "inliers"), msg.inliers)
    if msg.message and m.changed(child(ent, "message"), msg.message):
        m.log(child(ent, "message"), rr.TextLog(msg.message, level=rr.TextLogLevel.INFO))


@mapper(ObjectPose, views={SIGNALS: ("fitness", "rmse"), LOG: ("events", "message")})
def _object_pose(m: Mirror, ent, msg: ObjectPose):
    # the object in the gripper frame (header.frame_id): drawn where the gripper is, with a line back to it
    T_g_o = msg.pose.matrix()
    T = placed(m, ent, msg.header.frame_id, T_g_o)
    rgb = TRACKING_RGB if msg.tracking else LOST_RGB
    p_gripper_in_object = -T_g_o[:3, :3].T @ T_g_o[:3, 3]
    m.log(ent, matrix_transform(T), rr.TransformAxes3D(0.03),
          rr.Points3D([[0.0, 0.0, 0.0]], radii=0.003, colors=rgb, labels=[msg.object or "object"], show_labels=True))
    m.log(child(ent, "link"), rr.LineStrips3D([[[0.0, 0.0, 0.0], p_gripper_in_object]], radii=0.001, colors=rgb))
    m.scalar(child(ent, "fitness"), msg.fitness)
    m.scalar(child(ent, "rmse"), msg.rmse)
    if m.changed(child(ent, "events"), msg.tracking):
        m.log(child(ent, "events"), rr.TextLog(f"tracking {msg.object}" if msg.tracking else f"lost {msg.object}",
                                               level=rr.TextLogLevel.INFO))

