"""tracker: the grasped sample's pose in the gripper, from the gripper camera (paper, section IV.B).

Consumes the depth camera's ``points`` (pbd.PointCloud, d435_optical; the hand-eye transform is the cell's),
``camera_info`` (its focal length, for the axial fix), and the ``gripper`` state (opening, whether and which sample
is held). Produces ``object_pose`` (pbd.ObjectPose/2, frame tcp) for every frame while a sample is held: global
registration (FPFH + RANSAC) at the start or when the track is lost, point-to-plane ICP otherwise, with fitness
and RMSE. Released, the track is forgotten. The algorithm is `nodes.perception.tracker.InHandTracker`.

The D435 sees nothing nearer than its Min-Z (195 mm at 848x480, 105 mm at 424x240) and the held sample is about
90-130 mm from the lens: only the 424x240 mode sees the part of a sample below the fingertips.
"""

from __future__ import annotations

import dataclasses

from pbd.contract import Input, Logic, NodeSpec, Output, param
from nodes.switch import Switch
from schemas import CameraInfo, Enable, GripperState, ObjectPose, PointCloud


@dataclasses.dataclass(frozen=True)
class TrackerNodeParams:
    icp_distance: float = param(0.003, unit="m", doc="ICP correspondence distance", gt=0)
    fitness_min: float = param(0.6, unit="1", doc="below this ICP fitness: re-initialise globally", gt=0, le=1)
    rmse_max: float = param(0.0015, unit="m", doc="above this ICP inlier RMSE: re-initialise globally", gt=0)
    voxel: float = param(0.002, unit="m", doc="voxel size for the FPFH features", gt=0)
    icp_stride: int = param(1, unit="1", doc="ICP aligns to every n-th point of the model (1: all of it)", ge=1)
    model_spacing: float = param(0.001, unit="m", doc="point spacing of the cylinder model", gt=0)
    seed: int = param(0, unit="1", doc="Open3D RANSAC seed", ge=0)
    start_enabled: bool = param(True, doc="work before the first pbd.Enable for this node (the master switches "
                                          "it per phase; True: a pipeline without a master works as before)")


class TrackerLogic(Logic):
    def __init__(self, params: TrackerNodeParams):
        super().__init__(params)
        self.opening = self.cell.params.gripper.opening_range[1]
        self.object = ""
        self.focal_px = None
        self.tracker = None
        self.switch = Switch(self.node_name, params.start_enabled)

    def _make(self, name: str):
        from nodes.perception.tracker import InHandTracker, TrackerParams, cylinder_model

        c, p = self.cell, self.params
        h = float(c.sample_heights[c.sample_body_names.index(name)])
        mp, mn = cylinder_model(c.params.tray.sample_diameter / 2, h, p.model_spacing)
        tp = TrackerParams(icp_distance=p.icp_distance, fitness_min=p.fitness_min, rmse_max=p.rmse_max,
                           voxel=p.voxel, icp_stride=p.icp_stride, object_height=h, seed=p.seed,
                           **({} if self.focal_px is None else {"focal_px": self.focal_px}))
        return InHandTracker(c, mp, mn, tp)

    def on_camera_info(self, msg: CameraInfo):
        fx = float(msg.fx)
        if self.tracker is not None and fx != self.focal_px:  # the camera switched mode: keep the track, new focal
            self.tracker.params = dataclasses.replace(self.tracker.params, focal_px=fx)
        self.focal_px = fx
        return None

    def on_gripper(self, msg: GripperState):
        self.opening = float(msg.opening)
        name = msg.object if msg.grasped and msg.object in self.cell.sample_body_names else ""
        if name != self.object:
            self.object = name
            self.tracker = self._make(name) if name else None
        return None

    def on_enable(self, msg: Enable):
        self.switch.update(msg)
        return None

    def on_points(self, msg: PointCloud):
        from nodes.perception.convert import object_pose_msg

        if self.tracker is None or not self.switch.on:
            return None
        r = self.tracker.update(msg.points, self.opening)
        return [("object_pose", object_pose_msg(r, msg.header.stamp_ns, self.object))]


NODE = NodeSpec(
    name="tracker", logic=TrackerLogic, params=TrackerNodeParams, needs_cell=True,
    inputs={
        "points": Input(PointCloud, source="depth_camera/points", policy="latest", doc="camera cloud, d435_optical"),
        "camera_info": Input(CameraInfo, source="depth_camera/camera_info", policy="latest", required=False,
                             doc="intrinsics (focal length)"),
        "gripper": Input(GripperState, source="sim_robot/gripper_state", policy="latest",
                         doc="opening, held sample"),
        "enable": Input(Enable, policy="all", required=False,
                        doc="on/off per phase: wire to master/enable (pbd.Enable for this instance name; nodes.switch)"),
    },
    outputs={"object_pose": Output(ObjectPose, tolerance=1e-6, doc="held sample in tcp, fitness, RMSE")},
)
