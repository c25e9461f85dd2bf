"""hole_estimator: the assembly target (the hole) from the gripper camera, Algorithm 1 of the paper.

Consumes the depth camera's ``points`` (pbd.PointCloud, d435_optical) and ``pose`` (T_base_d435_optical), paired
by stamp; the demonstrated ``target`` (pbd.PoseStamped, T_base_target, from the master); the ``gripper`` state
(opening, for the gripper filter; the held sample, for the object model's height); ``camera_info`` (the image's
footprint on the disk).
Produces ``hole`` (pbd.HoleEstimate/2, base): per camera frame, the fusion of the views since the target was set
(`nodes.perception.hole.HoleFusion`), or, while no view has found a candidate, the demonstrated target with the
reason (``empty_crop``, ``no_plane``, ``no_contour`` within rho, ``occluded``: the hole's far rim hidden by the
fingers or the held sample, ``out_of_view``: at the image's edge) and, in ``message``, what was seen and from
where (camera distance to the target and angle off its axis), with the viewpoint that would do.

Viewpoints (`pbd bench hole`, viewpoint classes): the camera sits 64 mm to the side of the tool axis and 78 mm
above the TCP, looking 15 deg back towards the axis, so the held sample hides the disk below and behind the
tool. With the tool vertical, the hole is seen when the TCP is above it at >= 0.12 m (the camera >= 0.2 m from
it), or when the TCP is 30-60 mm off the hole towards the camera's side (from 0.05 m above the disk at
424x240); 848x480 sees nothing nearer than 0.195 m (TCP >= 0.12 m above the disk). A new target (moved by more than ``retarget_m``) restarts
the fusion, and so does switching the node on (``enable``: the master's next observation phase). The algorithm
is `nodes.perception.hole.HoleEstimator`; this module is its shell.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pbd.contract import Input, Logic, NodeSpec, Output, param
from nodes.switch import Switch
from schemas import CameraInfo, Enable, GripperState, HoleEstimate, PointCloud, PoseStamped


@dataclasses.dataclass(frozen=True)
class HoleEstimatorParams:
    crop_side: float = param(0.13, unit="m", doc="side l of the crop around the target in its x, y (Algorithm 1): "
                             "max_offset + the hole radius + a margin, so the hole the disk brought is inside", gt=0)
    crop_height: float = param(0.012, unit="m", doc="extent of the crop along the target's z: a slab about the top "
                               "face (walls and the platen out of the plane fit)", gt=0)
    max_offset: float = param(0.045, unit="m", doc="a hole farther than this from the target is not a candidate "
                              "(the nearest hole is at most 41 mm away after any disk turn in the default cell)", gt=0)
    alpha: float = param(0.003, unit="m", doc="alpha-shape radius (at least 2.5 x the point spacing)", gt=0)
    area_ratio_min: float = param(0.6, unit="1", doc="rho: min(A, A_obj) / max(A, A_obj) of a candidate",
                                  gt=0, lt=1)
    plane_distance: float = param(0.0015, unit="m", doc="RANSAC plane inlier distance", gt=0)
    ransac_iterations: int = param(200, unit="1", doc="RANSAC plane hypotheses", ge=1)
    max_plane_tilt_deg: float = param(30.0, unit="deg", doc="max angle of the plane normal from the target's z",
                                      gt=0, le=90)
    hull: str = param("raster", unit="", doc="concave hull: 'raster' (the alpha hull of an alpha-closed occupancy "
                      "raster, each candidate hole's contour the points an empty alpha disk touches), 'traced' "
                      "(the same regions traced by the exact alpha shape, slower) or 'delaunay' (alpha shape of "
                      "all points, slowest)", choices=("raster", "traced", "delaunay"))
    refine_circle: bool = param(True, unit="", doc="refine the centre by a robust circle fit")
    fuse: bool = param(True, unit="", doc="publish the fusion of the views since the target was set")
    gate_chi2: float = param(16.27, unit="1", doc="fusion outlier gate (Mahalanobis^2)", gt=0)
    retarget_m: float = param(0.001, unit="m", doc="a target moved by more than this restarts the fusion", gt=0)
    object_radius: float = param(0.0, unit="m", doc="grasped object's radius (0: the cell's sample radius)", ge=0)
    seed: int = param(0, unit="1", doc="RANSAC seed", ge=0)
    start_enabled: bool = param(True, doc="work before the first pbd.Enable for this node (the master switches "
                                          "it per phase; True: a pipeline without a master works as before)")


class HoleEstimatorLogic(Logic):
    def __init__(self, params: HoleEstimatorParams):
        super().__init__(params)
        from nodes.perception.camera_frames import FramePairer
        from nodes.perception.hole import FusionParams, HoleFusion, HoleParams
        from sim.camera import D435Params

        p = params
        m, tr = self.cell.params.machine, self.cell.params.tray
        self.hole_params = HoleParams(crop_side=p.crop_side, crop_height=p.crop_height, max_offset=p.max_offset,
                                      alpha=p.alpha, area_ratio_min=p.area_ratio_min,
                                      hole_clearance=max(0.0, (m.hole_diameter - tr.sample_diameter) / 2),
                                      plane_distance=p.plane_distance, ransac_iterations=p.ransac_iterations,
                                      max_plane_tilt=math.radians(p.max_plane_tilt_deg),
                                      refine_circle=p.refine_circle, hull=p.hull, seed=p.seed)
        self.fusion = HoleFusion(FusionParams(gate_chi2=p.gate_chi2))
        self.frames = FramePairer()
        self._filters: dict = {}
        self.T_base_target: np.ndarray | None = None
        self.opening = self.cell.params.gripper.opening_range[1]
        self.object = ""
        self.intrinsics = None
        self.baseline = D435Params().baseline_m
        self._estimators: dict[tuple[float, float], object] = {}
        self.switch = Switch(self.node_name, params.start_enabled)

    def _estimator(self):
        from nodes.perception.hole import HoleEstimator
        from nodes.perception.tracker import cylinder_model

        c = self.cell
        r = self.params.object_radius or c.params.tray.sample_diameter / 2
        names = c.sample_body_names
        h = float(c.sample_heights[names.index(self.object)]) if self.object in names else float(
            np.mean(c.params.tray.sample_height_range))
        key = (r, h)
        if key not in self._estimators:  # the projection along the axis only needs the radius; keep it per model
            self._estimators[key] = HoleEstimator(cylinder_model(r, h, 0.002)[0], self.hole_params)
        return self._estimators[key]

    def _filter(self):
        """The gripper filter for the held sample (`held_sample_filter`), one per sample."""
        from nodes.perception.gripper_filter import held_sample_filter

        if self.object not in self._filters:
            self._filters[self.object] = held_sample_filter(self.cell, self.object)
        return self._filters[self.object]

    def on_target(self, msg: PoseStamped):
        T = msg.pose.matrix()
        if self.T_base_target is None or np.linalg.norm(T[:3, 3] - self.T_base_target[:3, 3]) > self.params.retarget_m:
            self.fusion.reset()
        self.T_base_target = T
        return None

    def on_gripper(self, msg: GripperState):
        self.opening = float(msg.opening)
        self.object = msg.object if msg.grasped else ""
        return None

    def on_camera_info(self, msg: CameraInfo):
        self.intrinsics = (msg.fx, msg.fy, msg.cx, msg.cy, msg.width, msg.height)
        return None

    def on_enable(self, msg: Enable):
        if self.switch.update(msg) and self.switch.on:
            self.fusion.reset()  # a new observation phase (the next cycle's hole): fuse its views only
        return None

    def on_points(self, msg: PointCloud):
        return self._frame(self.frames.add_points(msg)) if self.switch.on else None

    def on_pose(self, msg: PoseStamped):
        return self._frame(self.frames.add_pose(msg)) if self.switch.on else None

    def _frame(self, frame):
        from nodes.perception.convert import hole_estimate_msg

        if frame is None or self.T_base_target is None:
            return None
        pts, T_bo, stamp = frame
        gf, est = self._filter(), self._estimator()
        pts = np.asarray(pts)
        pts = pts[est.precut(pts, self.T_base_target, T_bo)]  # only the points near the target: the filter's
        kept = gf(pts, self.opening)                           # work, and the result the same (both point-wise)
        cam = T_bo[:3, 3]
        # what hides the disk (optical frame): the fingers, pads and held sample, seen from both imagers (a valid
        # pixel needs both)
        res = est.estimate(kept, self.T_base_target, T_bo, cam,
                                         occluders=gf.occluders(self.opening),
                                         viewpoints=[cam, cam + self.baseline * T_bo[:3, 0]],
                                         intrinsics=self.intrinsics, precut_done=True)
        if self.params.fuse:
            self.fusion.update(res)
            return [("hole", hole_estimate_msg(res, stamp, self.fusion))]
        return [("hole", hole_estimate_msg(res, stamp))]


NODE = NodeSpec(
    name="hole_estimator", logic=HoleEstimatorLogic, params=HoleEstimatorParams, needs_cell=True,
    inputs={
        "points": Input(PointCloud, source="depth_camera/points", policy="latest", queue=2,
                        doc="camera cloud, d435_optical"),
        "pose": Input(PoseStamped, source="depth_camera/pose", policy="latest", queue=2, doc="T_base_d435_optical"),
        "target": Input(PoseStamped, source="master/hole_target", policy="latest", required=False,
                        doc="the demonstrated target T_base_target"),
        "camera_info": Input(CameraInfo, source="depth_camera/camera_info", policy="latest", required=False,
                             doc="intrinsics: the plane outside the image is treated as unseen (a hole at the "
                                 "image's edge is reported out_of_view, not missing)"),
        "gripper": Input(GripperState, source="sim_robot/gripper_state", policy="latest", required=False,
                         doc="opening and held object"),
        "enable": Input(Enable, policy="all", required=False,
                        doc="on/off per phase: wire to master/enable (pbd.Enable for this instance name; nodes.switch)"),
    },
    outputs={"hole": Output(HoleEstimate, tolerance=1e-6, doc="fused hole pose in base, candidates, reason")},
)
