"""depth_camera: the eye-in-hand RealSense D435, rendered from this node's own copy of the cell.

Consumes ``state`` (pbd.SceneState from sim_robot, latest wins): the scene is posed from its qpos and a frame
is rendered whenever ``1 / fps`` seconds of *sim* time have passed since the last one, so frames follow the
sim clock whatever the real-time factor.
Produces, each stamped with the sim time of the rendered state:
  ``depth``       pbd.DepthImage  uint16 mm along the optical axis, 0 = invalid (D435 error model: RMS growing
                                  with z^2, edges, stereo shadows, min range, dropouts)
  ``camera_info`` pbd.CameraInfo  pinhole intrinsics of the mode
  ``points``      pbd.PointCloud  float32 XYZ (m) in the optical frame ``d435_optical`` (z forward, x right,
                                  y down), every ``points_stride``-th pixel of each row and column
  ``pose``        pbd.PoseStamped T_base_d435_optical
Noise is seeded from ``seed`` and the rendered state's stamp: same inputs and seed give the same frames.
"""

from __future__ import annotations

import logging

import numpy as np

from pbd.node import Input, Logic, NodeSpec, Output, Param
from schemas import CameraInfo, DepthImage, Header, PointCloud, Pose, PoseStamped, SceneState

log = logging.getLogger("depth_camera")

OPTICAL_FRAME = "d435_optical"


class DepthCameraLogic(Logic):
    def __init__(self, params):
        super().__init__(params)
        from sim.camera import D435Params
        from sim.cell import CellParams, build_cell

        self.cell = build_cell(CellParams(), seed=params.cell_seed)
        self.cam = D435Params()
        self.intr = self.cam.intrinsics(params.mode)
        self.period_ns = int(round(1e9 / params.fps))
        self.renderer = None  # made on first use, on the thread that renders (OpenGL contexts are per thread)
        self.frame = 0
        self.next_due: int | None = None
        self._warned_cell = False

    def _renderer(self):
        if self.renderer is None:
            from sim.camera import DepthRenderer

            self.renderer = DepthRenderer(self.cell.model(), self.cell.camera_name, mode=self.params.mode,
                                          params=self.cam)
        return self.renderer

    def on_message(self, input, msg: SceneState):
        if msg.cell != self.cell.id:
            if not self._warned_cell:
                self._warned_cell = True
                log.error("scene state is of cell %r but this camera renders cell %r: set the same cell_seed on "
                          "sim_robot and depth_camera; frames are not rendered", msg.cell, self.cell.id)
            return None
        stamp = msg.header.stamp_ns
        if self.next_due is not None and stamp < self.next_due:
            return None
        self.next_due = (stamp if self.next_due is None or stamp - self.next_due > self.period_ns
                         else self.next_due) + self.period_ns
        return self.render(msg)

    def render(self, msg: SceneState):
        from sim.camera import depth_to_points

        r = self._renderer()
        if len(msg.qpos) != r.data.qpos.shape[0]:
            log.error("scene state has %d qpos, the model %d", len(msg.qpos), r.data.qpos.shape[0])
            return None
        r.set_qpos(msg.qpos)
        rng = np.random.default_rng([self.params.seed, msg.header.stamp_ns])  # a function of the input only
        self.frame += 1
        depth = r.render(rng)
        T = r.camera_pose()
        fx, fy, cx, cy, w, h = self.intr
        hdr = lambda frame: Header(stamp_ns=msg.header.stamp_ns, frame_id=frame)  # noqa: E731
        pts = depth_to_points(depth, self.intr, stride=self.params.points_stride, depth_unit=self.cam.depth_unit_m)
        return [
            ("depth", DepthImage(header=hdr(OPTICAL_FRAME), depth_unit=self.cam.depth_unit_m, data=depth)),
            ("camera_info", CameraInfo(header=hdr(OPTICAL_FRAME), width=w, height=h, fx=fx, fy=fy, cx=cx, cy=cy,
                                       distortion_model="none", distortion=np.zeros(0))),
            ("points", PointCloud(header=hdr(OPTICAL_FRAME), points=pts)),
            ("pose", PoseStamped(header=hdr("base"), child_frame_id=OPTICAL_FRAME, pose=Pose.from_matrix(T))),
        ]

    def close(self):
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


NODE = NodeSpec(
    name="depth_camera", logic=DepthCameraLogic, role="renderer",
    inputs={"state": Input(SceneState, source="sim_robot/state", policy="latest", queue=1, timeout_s=2.0)},
    outputs={
        "depth": Output(DepthImage, express=False),
        "camera_info": Output(CameraInfo),
        "points": Output(PointCloud, express=False, tolerance=1e-6),
        "pose": Output(PoseStamped, tolerance=1e-9),
    },
    params={
        "mode": Param("848x480", "px", "depth stream resolution", choices=("848x480", "424x240")),
        "fps": Param(30.0, "Hz", "frame rate in sim time"),
        "points_stride": Param(2, "px", "point cloud decimation (every n-th pixel per row and column)"),
        "cell_seed": Param(0, "1", "seed of the cell description; must match sim_robot's"),
        "seed": Param(0, "1", "noise seed"),
    },
)
