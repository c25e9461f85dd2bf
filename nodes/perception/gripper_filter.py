"""Gripper filter: the distance-limit filter that removes the gripper, its fingers and the held sample from a
camera cloud before it reaches the planners, the obstacle map and the hole estimator (paper, section IV.B).

The camera is mounted on the gripper, so the gripper's geometry is fixed in the camera's optical frame except for
the fingers, which move with the opening. The geometry is the cell description's (`sim.cell.GripperParams`,
`CameraMountParams`, the TCP and hand-eye transforms of the `Cell`), as primitives in the flange frame:

* the flange adapter (cylinder) and the gripper housing (box);
* the camera bracket and housing (boxes; they are behind the lens, so only a safeguard);
* each finger plate and each V pad (boxes, at +-opening/2 along the flange y axis);
* the held sample: a cylinder at ``T_tcp_object`` when it is known (the tracker's estimate), or else the
  conservative box between the pads a held sample can fill (`FilterParams.held_below` below the TCP).

A point is removed when it lies within ``margin`` of a primitive (boxes and cylinders inflated by the margin).
All tests are vectorized over the points.
Frames: points in ``d435_optical``; primitives in ``flange``. Units: m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.cell import Cell
from sim.kinematics import inv_T
from sim.mjcf import gripper_geometry


@dataclass(frozen=True)
class FilterParams:
    """margin: distance limit around every primitive [m] (covers pad compliance, calibration and depth noise).
    held: remove the held-object volume. held_below: how far below the TCP the conservative held-object box
    reaches when T_tcp_object is unknown [m] (the longest sample, 40 mm, held at its top). held_radius: radius of
    the held object [m] (the cell's sample radius when 0)."""

    margin: float = 0.004
    held: bool = True
    held_below: float = 0.040
    held_radius: float = 0.0


@dataclass(frozen=True)
class Box:
    """Box: centre and half extents in its own axes R (columns) [m], all in the flange frame."""

    center: np.ndarray
    half: np.ndarray
    R: np.ndarray


@dataclass(frozen=True)
class Cylinder:
    """Cylinder: centre, unit axis, radius and half length [m] in the flange frame."""

    center: np.ndarray
    axis: np.ndarray
    radius: float
    half_length: float


def gripper_primitives(cell: Cell, opening: float, T_tcp_object: np.ndarray | None = None,
                       object_height: float | None = None, params: FilterParams = FilterParams()) -> list:
    """Primitives (Box | Cylinder) of the gripper at ``opening`` [m] in the flange frame (module docstring).
    T_tcp_object (4x4) and object_height [m] place the held cylinder; without them the conservative box."""
    g = cell.params.gripper
    c = cell.params.camera
    geo = gripper_geometry(g)
    I = np.eye(3)
    z = np.array([0.0, 0.0, 1.0])
    prims: list = [
        Cylinder(np.array([0.0, 0.0, g.adapter_length / 2]), z, g.adapter_radius, g.adapter_length / 2),
        Box(np.array([0.0, 0.0, g.adapter_length + g.housing_size[2] / 2]), np.array(g.housing_size) / 2, I),
    ]
    # camera bracket (from the housing side to the camera housing) and camera housing, as boxes
    bx0, bx1 = g.housing_size[0] / 2, c.housing_center[0] - c.housing_size[2] / 2
    prims.append(Box(np.array([(bx0 + bx1) / 2, 0.0, c.housing_center[2]]),
                     np.array([(bx1 - bx0) / 2 + 0.002, c.bracket_half_width, c.housing_size[0] / 4]), I))
    from sim.mjcf import camera_mount_frames

    T_h, _ = camera_mount_frames(c)
    prims.append(Box(T_h[:3, 3].copy(), np.array([c.housing_size[1], c.housing_size[0], c.housing_size[2]]) / 2,
                     T_h[:3, :3].copy()))
    zf = geo["z_finger"]
    zp = zf + g.finger_length - g.pad_height / 2
    psi, L, tp = g.pad_half_angle, g.pad_face_length, g.pad_thickness
    for sgn in (1.0, -1.0):
        y0 = sgn * opening / 2
        prims.append(Box(np.array([0.0, y0 + sgn * (g.finger_thickness / 2 + g.pad_back_offset), zf + g.finger_length / 2]),
                         np.array([g.finger_width / 2, g.finger_thickness / 2, g.finger_length / 2]), I))
        # V pad: faces from the apex line towards the other finger and out to +-x
        x_half = L * np.sin(psi) + tp
        y_in = L * np.cos(psi) + tp
        prims.append(Box(np.array([0.0, y0 - sgn * (y_in - tp) / 2, zp]),
                         np.array([x_half, (y_in + tp) / 2, g.pad_height / 2]), I))
    if params.held:
        r = params.held_radius or cell.params.tray.sample_diameter / 2
        T_ft = cell.T_flange_tcp
        if T_tcp_object is not None:
            h = object_height if object_height is not None else max(cell.params.tray.sample_height_range)
            T_fo = T_ft @ np.asarray(T_tcp_object, float)
            prims.append(Cylinder(T_fo[:3, 3].copy(), T_fo[:3, 2].copy(), r, h / 2))
        else:
            z_tcp = T_ft[2, 3]
            top = zf + g.finger_length / 2
            bot = z_tcp + params.held_below
            prims.append(Box(np.array([0.0, 0.0, (top + bot) / 2]),
                             np.array([max(r, g.finger_width / 2), max(r, opening / 2), (bot - top) / 2]), I))
    return prims


def primitive_corners(prims: list) -> np.ndarray:
    """(8 k, 3) corners of the primitives' bounding boxes in the flange frame (cylinders boxed along their axis)."""
    out = []
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    for pr in prims:
        if isinstance(pr, Box):
            out.append(pr.center + (signs * pr.half) @ pr.R.T)
        else:
            a = pr.axis / np.linalg.norm(pr.axis)
            u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
            u /= np.linalg.norm(u)
            R = np.column_stack([u, np.cross(a, u), a])
            out.append(pr.center + (signs * [pr.radius, pr.radius, pr.half_length]) @ R.T)
    return np.vstack(out)


def primitive_vertices(prims: list, margin: float = 0.0, ring: int = 16) -> list[np.ndarray]:
    """The vertices (k, 3) of each primitive's convex hull in the flange frame, inflated by margin [m]: a box's 8
    corners; a cylinder's two end rings of ``ring`` points, on a polygon circumscribing its (inflated) circle."""
    out = []
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    for pr in prims:
        if isinstance(pr, Box):
            out.append(pr.center + (signs * (pr.half + margin)) @ pr.R.T)
        else:
            a = pr.axis / np.linalg.norm(pr.axis)
            u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
            u /= np.linalg.norm(u)
            v = np.cross(a, u)
            t = 2 * np.pi * np.arange(ring) / ring
            r = (pr.radius + margin) / np.cos(np.pi / ring)
            circ = r * (np.outer(np.cos(t), u) + np.outer(np.sin(t), v))
            L = pr.half_length + margin
            out.append(np.vstack([pr.center + circ + L * a, pr.center + circ - L * a]))
    return out


def inside_primitives(points_flange: np.ndarray, prims: list, margin: float) -> np.ndarray:
    """Boolean mask of the points (N, 3) in the flange frame within ``margin`` [m] of any primitive."""
    P = np.asarray(points_flange, dtype=np.float32)
    hit = np.zeros(len(P), dtype=bool)
    for pr in prims:
        if isinstance(pr, Box):
            local = (P - pr.center.astype(np.float32)) @ pr.R.astype(np.float32)
            hit |= np.all(np.abs(local) <= (pr.half + margin).astype(np.float32), axis=1)
        else:
            d = P - pr.center.astype(np.float32)
            t = d @ pr.axis.astype(np.float32)
            rad2 = np.einsum("ij,ij->i", d, d) - t * t
            hit |= (np.abs(t) <= pr.half_length + margin) & (rad2 <= (pr.radius + margin) ** 2)
    return hit


def held_sample_filter(cell: Cell, sample: str = "") -> "GripperFilter":
    """The gripper filter for a held sample of the cell (its name, "" if unknown): the conservative held box
    reaches the sample's height below the TCP (held at its very top), not the longest sample's, so the TCP may
    come nearer the disk than the longest sample allows."""
    names = cell.sample_body_names
    if sample in names:
        return GripperFilter(cell, FilterParams(held_below=float(cell.sample_heights[names.index(sample)])))
    return GripperFilter(cell)


class GripperFilter:
    """Removes the gripper (and held object) points of clouds in the optical frame of this cell's camera.

    `mask(points_optical, opening, T_tcp_object=None, object_height=None)` -> bool mask of the points to KEEP;
    `__call__` returns the kept points.
    """

    def __init__(self, cell: Cell, params: FilterParams = FilterParams()):
        self.cell = cell
        self.params = params
        self.T_flange_optical = np.asarray(cell.T_flange_optical, float)
        self._R = self.T_flange_optical[:3, :3].astype(np.float32)
        self._t = self.T_flange_optical[:3, 3].astype(np.float32)
        self._cache: dict = {}  # per (what, opening, T_tcp_object, object_height, margin): the frames' constants

    def _cached(self, what: str, opening: float, T_tcp_object, object_height, margin: float, make):
        """The per-opening constants (primitives and their depth bound, occluders), made once per key (the
        opening changes only when the gripper moves; a few keys are kept)."""
        key = (what, float(opening), None if T_tcp_object is None else np.asarray(T_tcp_object, float).tobytes(),
               object_height, float(margin))
        v = self._cache.get(key)
        if v is None:
            if len(self._cache) > 32:
                self._cache.clear()
            v = self._cache[key] = make()
        return v

    def _primitives(self, opening: float, T_tcp_object, object_height):
        """(primitives, z_max: the depth along the optical axis beyond which no primitive reaches [m])."""
        def make():
            prims = gripper_primitives(self.cell, float(opening), T_tcp_object, object_height, self.params)
            corners = (primitive_corners(prims) - self.T_flange_optical[:3, 3]) @ self.T_flange_optical[:3, :3]
            return prims, float(corners[:, 2].max()) + self.params.margin
        return self._cached("prims", opening, T_tcp_object, object_height, 0.0, make)

    def removed(self, points_optical: np.ndarray, opening: float, T_tcp_object: np.ndarray | None = None,
                object_height: float | None = None) -> np.ndarray:
        """Boolean mask of the gripper / held-object points."""
        P = np.asarray(points_optical, dtype=np.float32)
        if P.ndim != 2 or P.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {P.shape}")
        if not np.isfinite(opening) or opening < 0:
            raise ValueError(f"gripper opening must be finite and >= 0, got {opening}")
        # every primitive lies nearer than z_max along the optical axis: only nearer points need the tests
        prims, z_max = self._primitives(opening, T_tcp_object, object_height)
        near = np.nonzero(P[:, 2] <= z_max)[0]
        out = np.zeros(len(P), dtype=bool)
        if len(near):
            Pf = P[near] @ self._R.T + self._t
            out[near] = inside_primitives(Pf, prims, self.params.margin)
        return out

    def occluders(self, opening: float, T_tcp_object: np.ndarray | None = None, object_height: float | None = None,
                  margin: float = 0.001) -> list[np.ndarray]:
        """What of the gripper can hide the scene from the camera: the hull vertices (k, 3) of each finger, pad and
        the held object (at T_tcp_object, or the conservative box) in the optical frame [m], inflated by margin
        (for `nodes.perception.hole.HoleEstimator.estimate`'s shadows). The flange, housing and camera mount
        lie behind the lens and are left out."""
        def make():
            prims = gripper_primitives(self.cell, float(opening), T_tcp_object, object_height, self.params)[4:]
            T = inv_T(self.T_flange_optical)
            return [V @ T[:3, :3].T + T[:3, 3] for V in primitive_vertices(prims, margin)]
        return [V.copy() for V in self._cached("occluders", opening, T_tcp_object, object_height, margin, make)]

    def mask(self, points_optical: np.ndarray, opening: float, T_tcp_object: np.ndarray | None = None,
             object_height: float | None = None) -> np.ndarray:
        """Boolean mask of the points to keep."""
        return ~self.removed(points_optical, opening, T_tcp_object, object_height)

    def __call__(self, points_optical: np.ndarray, opening: float, T_tcp_object: np.ndarray | None = None,
                 object_height: float | None = None) -> np.ndarray:
        return np.asarray(points_optical)[self.mask(points_optical, opening, T_tcp_object, object_height)]
