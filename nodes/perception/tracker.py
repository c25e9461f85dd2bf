"""In-hand tracking of the grasped sample (paper, section IV.B): a global pose estimate by FPFH features and
RANSAC with pre-rejecting correspondence checkers (Open3D ``registration_ransac_based_on_feature_matching``), then
point-to-plane ICP (`PointToPlaneICP`: numpy steps on a scipy KD-tree of the model built once) on every frame
from the last pose, re-initialised globally when the ICP fitness drops or the RMSE grows. Once a pose is known,
ICP and the axial fix use only the points on the model's surface there (`InHandTracker.near_model`), so that a
surface next to the held sample (the carrier disk just below it) does not pull the pose.

The registration aligns the *observed* points (source, in the tcp frame) to the object model (target, in the
object frame, with its normals), so the fitness is the fraction of observed points (in the model's axial span)
that lie on the model and the result is T_object_tcp; the tracker returns its inverse, T_tcp_object.

The samples are cylinders: rotation about their axis is unobservable, and ICP on the side of a cylinder cannot fix
the translation along the axis either (this camera sees only the part below the fingertips, the bottom face
never): `InHandTracker.axial_from_edge` sets it from the visible bottom rim instead, and the published pose is
the canonical representative of the symmetric ones (`canonical_cylinder_pose`).

Frames: ``d435_optical`` (input points), ``tcp`` (output), ``object`` (model: origin at the cylinder's centre, z
along its axis). Units: m, rad. Deterministic for a seed: Open3D's RANSAC is seeded with
``open3d.utility.random.seed`` before every global registration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nodes.perception.gripper_filter import FilterParams, gripper_primitives, inside_primitives
from nodes.perception.hole import box_precut, transform_points
from sim.cell import Cell
from sim.kinematics import inv_T


@dataclass(frozen=True)
class TrackerParams:
    """Parameters of the in-hand tracker (units in brackets).

    voxel: voxel size of the down-sampled clouds for features [m]. normal_radius, feature_radius: search radii
        of the normals and of FPFH [m]. ransac_distance: RANSAC inlier distance [m]; ransac_iterations,
        ransac_confidence: its convergence criteria [1]; edge_length_check: similarity of correspondence edge
        lengths for the pre-rejection [1]. global_attempts: global registrations tried per initialisation, each
        with the next seed, until one passes the acceptance tests [1].
    icp_distance: ICP correspondence distance [m]; icp_iterations: at most this many iterations [1], fewer when
        one moves the pose by less than icp_step_translation [m] and icp_step_rotation [rad] (converged; the
        ICP is `PointToPlaneICP`, with the model's KD-tree built once), or when one keeps the pairs and lowers
        their RMSE by less than the share icp_rmse_gain [1]. icp_stride: ICP aligns to every
        icp_stride-th point of the model [1] (1: all of it);
        the points kept are the model's own, with their exact normals (a voxel down-sampling blends the
        side's and the caps' normals at the rim, the edge that fixes the pose, and cost accuracy: 0.95 -> 1.3
        deg p95 on `bench_track` seed 0; with Open3D's ICP, which built the model's KD-tree on every call, 2 made
        a frame about 25 % cheaper). ICP alone takes back an 8 mm / 20 deg wrong start
        (tests/test_perception_tracker.py), a 25 mm / 45 deg one needs the global registration.
    fitness_min: below this ICP fitness the track is lost and re-initialised globally [1]; rmse_max: likewise
        for the inlier RMSE [m].
    roi_radius: observed points farther than this from the tool axis are not the held object [m];
        roi_z: (min, max) of the region along the tool axis in the tcp frame [m].
    max_offset: a pose whose object centre is farther than this from the TCP is rejected [m]; max_tilt: one
        whose axis is farther than this from the tool axis [rad].
    min_points: fewer observed points: nothing to track [1]. seed: Open3D RANSAC seed [1].
    side_margin, end_margin: once a pose is known (the last frame's, or the global registration's), only the
        observed points within side_margin [m] of the model's side (radially about its axis) and end_margin [m]
        of its ends (axially) are the object (`InHandTracker.near_model`): a surface just beside or below the
        held sample, like the carrier disk around a hole during an insertion, then pulls neither ICP nor the
        axial fix (before this, the disk a few millimetres below the sample gave poses 10-20 mm off, reported
        as tracked). 0: no such cut.
    deterministic: run the global registration on one thread (Open3D's parallel RANSAC does not reproduce its
        result for a seed otherwise).
    object_height: the cylinder's height [m]; > 0 turns on the axial fix (`axial_from_edge`): the position along
        the axis, which ICP on the cylinder's side cannot fix, is set from the visible bottom edge, the
        edge_percentile-th percentile [1] of the observed points' axial coordinates, pushed out by the
        edge_erosion_px [px] the D435's edge filter takes off a silhouette (its footprint along the axis at the
        edge's depth and viewing angle, with the focal length focal_px [px]: 216.5 at 424x240, 433 at 848x480).
    """

    voxel: float = 0.002
    normal_radius: float = 0.004
    feature_radius: float = 0.008
    ransac_distance: float = 0.002
    ransac_iterations: int = 20000
    ransac_confidence: float = 0.999
    edge_length_check: float = 0.9
    global_attempts: int = 5
    icp_distance: float = 0.003
    icp_iterations: int = 30
    icp_stride: int = 1
    icp_step_translation: float = 1e-5
    icp_step_rotation: float = 1e-4
    icp_rmse_gain: float = 1e-3
    fitness_min: float = 0.6
    rmse_max: float = 0.0015
    roi_radius: float = 0.022
    roi_z: tuple[float, float] = (-0.020, 0.045)
    max_offset: float = 0.030
    max_tilt: float = math.radians(30.0)
    min_points: int = 20
    object_height: float = 0.0
    edge_percentile: float = 99.0
    edge_erosion_px: float = 1.0
    focal_px: float = 216.5
    deterministic: bool = True
    seed: int = 0
    side_margin: float = 0.0003
    end_margin: float = 0.001


def cylinder_model(radius: float, height: float, spacing: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
    """Surface points and outward normals (M, 3) of a cylinder (origin at its centre, z along the axis) on a
    regular grid of about ``spacing`` [m]: the side and both caps."""
    na = max(8, int(round(2 * math.pi * radius / spacing)))
    nz = max(2, int(round(height / spacing)) + 1)
    a = 2 * math.pi * np.arange(na) / na
    z = np.linspace(-height / 2, height / 2, nz)
    A, Z = np.meshgrid(a, z)
    side = np.column_stack([radius * np.cos(A.ravel()), radius * np.sin(A.ravel()), Z.ravel()])
    n_side = np.column_stack([np.cos(A.ravel()), np.sin(A.ravel()), np.zeros(A.size)])
    g = np.arange(-radius, radius + spacing / 2, spacing)
    X, Y = np.meshgrid(g, g)
    disk = np.column_stack([X.ravel(), Y.ravel()])
    disk = disk[np.hypot(disk[:, 0], disk[:, 1]) < radius - spacing / 4]
    caps, n_caps = [], []
    for s in (1.0, -1.0):
        caps.append(np.column_stack([disk, np.full(len(disk), s * height / 2)]))
        n_caps.append(np.tile([0.0, 0.0, s], (len(disk), 1)))
    return np.vstack([side, *caps]), np.vstack([n_side, *n_caps])


@dataclass
class TrackResult:
    """One frame: ok (a pose was estimated and passed the tests), T_tcp_object (4x4, the last good pose when not
    ok, None before the first), fitness [1], rmse [m], mode "icp" | "global" | "lost" | "no_points",
    n_points (observed points used), reinitialised (a global registration ran this frame)."""

    ok: bool
    T_tcp_object: np.ndarray | None
    fitness: float
    rmse: float
    mode: str
    n_points: int
    reinitialised: bool = False


class InHandTracker:
    """Tracks the held object's pose in the tcp frame from clouds of the gripper's camera.

    cell: the cell description (hand-eye transform, TCP, gripper geometry for the finger filter).
    model_points, model_normals: the object model (M, 3) in its own frame [m], e.g. from `cylinder_model`.
    """

    def __init__(self, cell: Cell, model_points: np.ndarray, model_normals: np.ndarray,
                 params: TrackerParams = TrackerParams()):
        import open3d as o3d

        self._o3d = o3d
        self.params = params
        self.cell = cell
        self.T_tcp_optical = inv_T(cell.T_flange_tcp) @ cell.T_flange_optical
        self.T_optical_tcp = inv_T(self.T_tcp_optical)
        self.T_flange_tcp = np.asarray(cell.T_flange_tcp, float)
        P = np.asarray(model_points, float)
        N = np.asarray(model_normals, float)
        if P.shape != N.shape or P.ndim != 2 or P.shape[1] != 3 or len(P) < 10:
            raise ValueError("model points and normals must be matching (M >= 10, 3) arrays")
        self.model = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
        self.model.normals = o3d.utility.Vector3dVector(N / np.linalg.norm(N, axis=1, keepdims=True))
        self.model_down = self.model.voxel_down_sample(params.voxel)
        self.model_radius = float(np.max(np.hypot(P[:, 0], P[:, 1])))  # the cylinder about the model's z
        self.model_half_height = float(np.max(np.abs(P[:, 2])))
        keep = np.arange(0, len(P), max(1, int(params.icp_stride)))
        self._icp = PointToPlaneICP(P[keep], N[keep] / np.linalg.norm(N[keep], axis=1, keepdims=True),
                                    axisymmetric=True)  # the samples are cylinders about the model's z
        self.model_fpfh = self._fpfh(self.model_down)
        self.T_tcp_object: np.ndarray | None = None
        self._seed = int(params.seed)
        self._prims = None

    # -- pieces ----------------------------------------------------------------------------------------------
    def _fpfh(self, pc):
        o3d = self._o3d
        return o3d.pipelines.registration.compute_fpfh_feature(
            pc, o3d.geometry.KDTreeSearchParamHybrid(radius=self.params.feature_radius, max_nn=100))

    def observed(self, points_optical: np.ndarray, opening: float) -> np.ndarray:
        """The observed points (K, 3) of the held object in the tcp frame: the cloud in tcp, cropped to the region
        around the tool axis, finger and pad points removed."""
        p = self.params
        P = np.asarray(points_optical, np.float32)
        r = p.roi_radius
        P = P[box_precut(P, self.T_optical_tcp, (-r, -r, p.roi_z[0]), (r, r, p.roi_z[1]))]
        P = transform_points(self.T_tcp_optical.astype(np.float32), P)
        roi = (np.hypot(P[:, 0], P[:, 1]) <= p.roi_radius) & (P[:, 2] >= p.roi_z[0]) & (P[:, 2] <= p.roi_z[1])
        P = P[roi]
        if len(P):
            if self._prims is None or self._prims[0] != opening:  # the fingers' primitives, per opening
                self._prims = (opening, gripper_primitives(self.cell, opening, params=FilterParams(held=False)))
            prims = self._prims[1]
            Pf = transform_points(self.T_flange_tcp.astype(np.float32), P)
            P = P[~inside_primitives(Pf, prims, FilterParams().margin / 2)]
        return P.astype(np.float64)

    def _scene(self, P: np.ndarray, normals: bool):
        """The observed points as an Open3D cloud; with normals (oriented to the camera) for the features only:
        point-to-plane ICP takes the model's (and works on the numpy points)."""
        o3d = self._o3d
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
        if normals:
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=self.params.normal_radius, max_nn=30))
            pc.orient_normals_towards_camera_location(self.T_tcp_optical[:3, 3])
        return pc

    def axial_from_edge(self, P: np.ndarray, T_tcp_object: np.ndarray) -> np.ndarray:
        """T_tcp_object moved along its axis so that its bottom cap (the end away from the flange) lies at the
        lowest observed points (the silhouette of the bottom rim); unchanged without object_height."""
        h = self.params.object_height
        if h <= 0 or len(P) == 0:
            return T_tcp_object
        T = T_tcp_object.copy()
        a = T[:3, 2] if T[2, 2] >= 0 else -T[:3, 2]  # axis pointing away from the flange
        t = (P - T[:3, 3]) @ a
        t_edge = float(np.percentile(t, self.params.edge_percentile))
        edge = P[t >= t_edge]
        ray = edge - self.T_tcp_optical[:3, 3]
        depth = np.linalg.norm(ray, axis=1)
        sin_view = np.linalg.norm(np.cross(ray / depth[:, None], a), axis=1)
        pushed = self.params.edge_erosion_px * depth / self.params.focal_px / np.maximum(sin_view, 0.2)
        T[:3, 3] += (t_edge + float(np.median(pushed)) - h / 2) * a
        return T

    def near_model(self, P: np.ndarray, T_tcp_object: np.ndarray, side: float | None = None,
                   end: float | None = None) -> np.ndarray:
        """The observed points ``P`` (K, 3) [m, tcp] within ``side`` [m] (default ``side_margin``) of the
        model's side, radially, and ``end`` [m] (default ``end_margin``) of its ends at the pose ``T_tcp_object``
        (all of them when side_margin is 0)."""
        p = self.params
        if p.side_margin <= 0:
            return P
        side = p.side_margin if side is None else side
        end = p.end_margin if end is None else end
        Q = (P - T_tcp_object[:3, 3]) @ T_tcp_object[:3, :3]
        keep = (np.hypot(Q[:, 0], Q[:, 1]) <= self.model_radius + side) & (
            np.abs(Q[:, 2]) <= self.model_half_height + end)
        return P[keep]

    def _acceptable(self, T_tcp_object: np.ndarray) -> bool:
        p = self.params
        tilt = math.acos(min(1.0, abs(float(T_tcp_object[2, 2]))))
        return float(np.linalg.norm(T_tcp_object[:3, 3])) <= p.max_offset and tilt <= p.max_tilt

    def icp(self, P: np.ndarray, T_object_tcp_init: np.ndarray, evaluate: bool = True) -> "IcpResult":
        """Point-to-plane ICP of the observed points ``P`` (K, 3) [m, tcp] to the model from an initial
        T_object_tcp (`PointToPlaneICP`; ``evaluate``: its fitness and RMSE at the result)."""
        p = self.params
        return self._icp.align(P, T_object_tcp_init, p.icp_distance, p.icp_iterations, p.icp_step_translation,
                               p.icp_step_rotation, p.icp_rmse_gain, evaluate)

    def global_registration(self, P: np.ndarray):
        """FPFH + RANSAC with edge-length and distance checkers on the observed points ``P`` (K, 3) [m, tcp],
        refined by ICP; tries global_attempts seeds. Returns (T_tcp_object or None, the ICP result)."""
        o3d = self._o3d
        p = self.params
        down = self._scene(P, normals=True).voxel_down_sample(p.voxel)
        if len(down.points) < 5:
            return None, None
        fpfh = self._fpfh(down)
        best = (None, None)
        threads = o3d.utility.get_max_threads()
        if p.deterministic:
            o3d.utility.set_max_threads(1)  # Open3D's RANSAC is only reproducible for a seed on one thread
        try:
            best = self._ransac_attempts(P, down, fpfh)
        finally:
            o3d.utility.set_max_threads(threads)
        return best

    def _ransac_attempts(self, P, down, fpfh):
        o3d = self._o3d
        reg = o3d.pipelines.registration
        p = self.params
        best = (None, None)
        for _ in range(p.global_attempts):
            o3d.utility.random.seed(self._seed)
            self._seed += 1
            r = reg.registration_ransac_based_on_feature_matching(
                down, self.model_down, fpfh, self.model_fpfh, False, p.ransac_distance,
                reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(p.edge_length_check),
                 reg.CorrespondenceCheckerBasedOnDistance(p.ransac_distance)],
                reg.RANSACConvergenceCriteria(p.ransac_iterations, p.ransac_confidence))
            fine = self.icp(P, np.asarray(r.transformation))
            T = canonical_cylinder_pose(inv_T(np.asarray(fine.transformation)))
            if self._acceptable(T) and (best[1] is None or fine.fitness > best[1].fitness):
                best = (T, fine)
                if fine.fitness >= p.fitness_min and fine.inlier_rmse <= p.rmse_max:
                    break
        return best

    # -- API -------------------------------------------------------------------------------------------------
    def reset(self, T_tcp_object: np.ndarray | None = None) -> None:
        """Forget the track (next frame registers globally), or start it from a given pose."""
        self.T_tcp_object = None if T_tcp_object is None else np.asarray(T_tcp_object, float).copy()

    def update(self, points_optical: np.ndarray, opening: float) -> TrackResult:
        """One frame of the gripper camera (points in d435_optical, gripper opening [m])."""
        p = self.params
        P = self.observed(points_optical, opening)
        if len(P) < p.min_points:
            return TrackResult(False, self.T_tcp_object, 0.0, float("nan"), "no_points", len(P))
        if self.T_tcp_object is not None:
            T, r = self._refine(P, self.T_tcp_object)
            if T is not None and r.fitness >= p.fitness_min and r.inlier_rmse <= p.rmse_max and self._acceptable(T):
                self.T_tcp_object = T
                return TrackResult(True, T, float(r.fitness), float(r.inlier_rmse), "icp", len(P))
        T, r = self.global_registration(P)
        if T is not None:
            T, r = self._refine(P, T)
        if T is None or r.fitness < p.fitness_min or r.inlier_rmse > p.rmse_max or not self._acceptable(T):
            fit = 0.0 if r is None else float(r.fitness)
            rmse = float("nan") if r is None else float(r.inlier_rmse)
            self.T_tcp_object = None
            return TrackResult(False, None, fit, rmse, "lost", len(P), True)
        self.T_tcp_object = T
        return TrackResult(True, T, float(r.fitness), float(r.inlier_rmse), "global", len(P), True)

    def _refine(self, P: np.ndarray, T_tcp_object: np.ndarray):
        """ICP from ``T_tcp_object`` on the observed points near the model there (`near_model`), then the axial
        fix on those near the result: (T_tcp_object, the ICP result), or (None, None) with too few points. The
        result's fitness and inlier RMSE are those of all observed points within the model's axial span
        (``end_margin`` beyond its ends, any distance from its axis): the cut must not hide that a wrong pose
        leaves most of the object's points unexplained."""
        p = self.params
        d = p.icp_distance
        Pc = self.near_model(P, T_tcp_object, d, d)  # ICP's own reach first: its basin
        if len(Pc) < p.min_points:
            return None, None
        r = self.icp(Pc, inv_T(T_tcp_object), evaluate=p.side_margin <= 0)
        if p.side_margin > 0:  # then only the points on the model's surface there
            T = inv_T(np.asarray(r.transformation))
            Pc = self.near_model(P, T)
            if len(Pc) < p.min_points:
                return None, None
            r = self.icp(Pc, r.transformation, evaluate=False)
        T = canonical_cylinder_pose(inv_T(np.asarray(r.transformation)))
        if p.side_margin > 0:  # fitness and inlier RMSE of the points in the axial span
            z = (P - T[:3, 3]) @ T[:3, 2]
            span = P[np.abs(z) <= self.model_half_height + p.end_margin]
            (dist, _), m = self._icp.pairs(span @ r.transformation[:3, :3].T + r.transformation[:3, 3], d)
            r.fitness = float(np.mean(m)) if len(m) else 0.0
            r.inlier_rmse = float(np.sqrt(np.mean(dist**2))) if len(dist) else 0.0
        return self.axial_from_edge(self.near_model(P, T), T), r


@dataclass
class IcpResult:
    """An ICP result, with the fields of Open3D's RegistrationResult that the tracker uses: transformation
    (4x4, T_model_source), fitness (share of the source points with a model point within the correspondence
    distance) [1] and inlier_rmse (RMS distance of those pairs) [m], at the final transformation; iterations
    run [1]."""

    transformation: np.ndarray
    fitness: float
    inlier_rmse: float
    iterations: int


class PointToPlaneICP:
    """Point-to-plane ICP to a fixed model (points and unit normals (M, 3)) whose KD-tree (scipy's cKDTree) is
    built once, here, not on every call (Open3D's ``registration_icp`` builds one of its target per call, most of
    an ICP frame's cost on a model of thousands of points and a frame of a few hundred). Each iteration pairs
    every source point with its nearest model point within the correspondence distance and takes the
    Gauss-Newton step of the linearised point-to-plane error (small rotation angles, as Open3D's
    ``TransformationEstimationPointToPlane``: R = Rz Ry Rx; slightly damped, so what the points cannot fix, like a
    cylinder's slide along its axis, is not moved; ``axisymmetric``: the turn about the model's z
    axis is not solved for), until a step moves the pose by less than the given
    translation [m] and rotation [rad] or the iterations run out. Deterministic."""

    damping = 1e-9  # Levenberg damping of the Gauss-Newton step, relative to the trace of J^T J [1]

    def __init__(self, points: np.ndarray, normals: np.ndarray, axisymmetric: bool = False):
        from scipy.spatial import cKDTree

        self.points = np.asarray(points, float)
        self.normals = np.asarray(normals, float)
        self.tree = cKDTree(self.points)
        # a model symmetric about its z axis (a cylinder): the turn about it is not solved for (it changes no
        # residual; left in, the noise and the model's discrete points make it wander from step to step)
        self._cols = np.array([0, 1, 3, 4, 5] if axisymmetric else [0, 1, 2, 3, 4, 5])

    def pairs(self, S: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
        """(distance, model index) of the source points ``S`` (K, 3) with a model point within ``max_distance``
        [m], and the mask of those."""
        d, i = self.tree.query(S, k=1, distance_upper_bound=max_distance)
        m = np.isfinite(d)
        return (d[m], i[m]), m

    def align(self, source: np.ndarray, T_init: np.ndarray, max_distance: float, iterations: int = 30,
              step_translation: float = 1e-6, step_rotation: float = 1e-5, rmse_gain: float = 0.0,
              evaluate: bool = True) -> IcpResult:
        """ICP of ``source`` (K, 3) from ``T_init`` (4x4, model <- source). ``rmse_gain`` [1]: also stop when
        an iteration keeps the same pairs count and lowers their RMSE by less than this share (0: never; on a
        patch of a cylinder a tilt-and-slide mode is only weakly fixed and ICP creeps along it for many
        iterations for a few micrometres of RMSE). ``evaluate`` False: fitness and inlier_rmse are left NaN (not
        evaluated at the final transformation: one KD-tree query less, for a caller that needs only the pose)."""
        src = np.asarray(source, float)
        T = np.asarray(T_init, float).copy()
        it, last = 0, (-1, np.inf)
        for it in range(1, int(iterations) + 1):
            S = src @ T[:3, :3].T + T[:3, 3]
            (dist, idx), m = self.pairs(S, max_distance)
            if len(idx) < 6:
                break
            rms = float(np.sqrt(np.mean(dist**2)))
            if len(idx) == last[0] and rms > last[1] * (1 - rmse_gain):
                break
            last = (len(idx), rms)
            s, n = S[m], self.normals[idx]
            J = np.empty((len(s), 6))  # d residual / d (rx, ry, rz, tx, ty, tz): (s x n, n)
            J[:, 0] = s[:, 1] * n[:, 2] - s[:, 2] * n[:, 1]
            J[:, 1] = s[:, 2] * n[:, 0] - s[:, 0] * n[:, 2]
            J[:, 2] = s[:, 0] * n[:, 1] - s[:, 1] * n[:, 0]
            J[:, 3:] = n
            r = np.einsum("ij,ij->i", s - self.points[idx], n)
            A = J[:, self._cols]
            H = A.T @ A
            x = np.zeros(6)  # the damped step: what the points cannot fix does not move
            x[self._cols] = np.linalg.solve(H + self.damping * np.trace(H) * np.eye(len(H)), -(A.T @ r))
            T = _small_motion(x) @ T
            if np.linalg.norm(x[3:]) < step_translation and np.linalg.norm(x[:3]) < step_rotation:
                break
        if not evaluate:
            return IcpResult(T, float("nan"), float("nan"), it)
        S = src @ T[:3, :3].T + T[:3, 3]
        (d, _), m = self.pairs(S, max_distance)
        fit = float(m.sum()) / len(src) if len(src) else 0.0
        rmse = float(np.sqrt(np.mean(d**2))) if len(d) else 0.0
        return IcpResult(T, fit, rmse, it)


def _small_motion(x: np.ndarray) -> np.ndarray:
    """4x4 of the step (rx, ry, rz, tx, ty, tz): R = Rz(rz) Ry(ry) Rx(rx), then the translation."""
    cx, cy, cz = np.cos(x[:3])
    sx, sy, sz = np.sin(x[:3])
    T = np.eye(4)
    T[:3, :3] = [[cy * cz, sx * sy * cz - cx * sz, cx * sy * cz + sx * sz],
                 [cy * sz, sx * sy * sz + cx * cz, cx * sy * sz - sx * cz],
                 [-sy, sx * cy, cx * cy]]
    T[:3, 3] = x[3:]
    return T


def canonical_cylinder_pose(T_tcp_object: np.ndarray) -> np.ndarray:
    """The one representative of a cylinder's pose among its symmetric equivalents: axis (z) pointing away
    from the flange (+z of tcp), x the tcp x axis projected normal to the axis."""
    T = np.asarray(T_tcp_object, float).copy()
    z = T[:3, 2] if T[2, 2] >= 0 else -T[:3, 2]
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - z[1] * z
    x /= np.linalg.norm(x)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    return T


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(position error [m], axis angle error [rad]) of a cylinder pose, blind to the symmetries of a cylinder
    (rotation about its axis, and the flip)."""
    e = float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    c = abs(float(T_est[:3, 2] @ T_true[:3, 2]))
    return e, math.acos(min(1.0, c))
