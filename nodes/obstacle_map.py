"""obstacle_map: voxel occupancy of what the gripper camera sees, for the planners' collision check.

Consumes the depth camera's ``points`` and ``pose`` (paired by stamp) and the ``gripper`` state (opening: the
gripper filter removes the gripper, fingers and held sample first). Merges every frame into a sparse voxel map
(`nodes.perception.occupancy.OccupancyMap`) and publishes ``occupancy`` (pbd.OccupancyGrid/1, base: occupied
voxel centres and size) at ``publish_hz`` of sim time. ``clear`` (any message) empties the map.
"""

from __future__ import annotations

import dataclasses

from pbd.contract import Input, Logic, NodeSpec, Output, RateGate, param
from schemas import GripperState, OccupancyGrid, PointCloud, PoseStamped, Scalar


@dataclasses.dataclass(frozen=True)
class ObstacleMapParams:
    voxel_size: float = param(0.01, unit="m", doc="voxel side", gt=0)
    min_hits: int = param(2, unit="1", doc="views with a point in a voxel before it is occupied", ge=1)
    max_range: float = param(1.5, unit="m", doc="points farther from the camera are ignored", gt=0)
    publish_hz: float = param(2.0, unit="Hz", doc="publication rate in sim time", gt=0)


class ObstacleMapLogic(Logic):
    def __init__(self, params: ObstacleMapParams):
        super().__init__(params)
        from nodes.perception.camera_frames import FramePairer
        from nodes.perception.gripper_filter import GripperFilter
        from nodes.perception.occupancy import OccupancyMap, OccupancyParams

        self.map = OccupancyMap(OccupancyParams(voxel_size=params.voxel_size, min_hits=params.min_hits,
                                                max_range=params.max_range))
        self.frames = FramePairer()
        self.filter = GripperFilter(self.cell)
        self.opening = self.cell.params.gripper.opening_range[1]
        self.gate = RateGate(params.publish_hz)

    def on_gripper(self, msg: GripperState):
        self.opening = float(msg.opening)
        return None

    def on_clear(self, msg: Scalar):
        self.map.clear()
        return None

    def on_points(self, msg: PointCloud):
        return self._frame(self.frames.add_points(msg))

    def on_pose(self, msg: PoseStamped):
        return self._frame(self.frames.add_pose(msg))

    def _frame(self, frame):
        from nodes.perception.convert import occupancy_msg
        from nodes.perception.hole import transform_points

        if frame is None:
            return None
        pts, T_bo, stamp = frame
        self.map.integrate(transform_points(T_bo, self.filter(pts, self.opening)), T_bo[:3, 3])
        if self.gate.due(stamp):
            return [("occupancy", occupancy_msg(self.map, stamp))]
        return None


NODE = NodeSpec(
    name="obstacle_map", logic=ObstacleMapLogic, params=ObstacleMapParams, needs_cell=True,
    inputs={
        "points": Input(PointCloud, source="depth_camera/points", policy="latest", queue=2,
                        doc="camera cloud, d435_optical"),
        "pose": Input(PoseStamped, source="depth_camera/pose", policy="latest", queue=2, doc="T_base_d435_optical"),
        "gripper": Input(GripperState, source="sim_robot/gripper_state", policy="latest", required=False,
                         doc="opening (gripper filter)"),
        "clear": Input(Scalar, source="master/clear_map", policy="latest", required=False, doc="empty the map"),
    },
    outputs={"occupancy": Output(OccupancyGrid, express=False, tolerance=1e-6, doc="occupied voxels in base")},
)
