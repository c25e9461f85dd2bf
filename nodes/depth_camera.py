"""depth_camera: the eye-in-hand RealSense D435, rendered from the pipeline's cell.

The scene is posed from each scene state's qpos and a frame is rendered whenever ``1 / fps`` seconds of *sim*
time have passed since the last one (a :class:`pbd.contract.RateGate`), so frames follow the sim clock whatever
the real-time factor, and a restarted sim (time going backwards) is rendered again at once. Depth is uint16 mm
along the optical axis (0 = invalid) with the D435 error model (RMS growing with z^2, edges, stereo shadows,
min range, dropouts); points are float32 XYZ in the optical frame ``d435_optical`` (z forward, x right, y down).
Noise is seeded from ``seed`` and the rendered state's stamp: same inputs and seed give the same frames.
The master may switch the mode per phase: a ``pbd.Enable`` for this node with ``mode`` "848x480" or "424x240"
(optionally "/<stride>", e.g. "848x480/2", for the points' decimation; without it, the stride that keeps the
parameters' point density: ``points_stride`` x the width ratio) renders in that mode from the next frame on (its
camera_info says so); ``mode`` "" goes back to the parameters' mode and stride. A mode the camera does
not have is refused with an error in the log and the current mode kept.
``pbd describe depth_camera`` lists the streams and parameters.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from pbd.contract import Input, Logic, NodeSpec, Output, RateGate, header, param
from nodes.switch import Switch
from schemas import CameraInfo, DepthImage, Enable, PointCloud, Pose, PoseStamped, SceneState

log = logging.getLogger("depth_camera")

OPTICAL_FRAME = "d435_optical"


@dataclasses.dataclass(frozen=True)
class DepthCameraParams:
    mode: str = param("848x480", unit="px", doc="depth stream resolution", choices=("848x480", "424x240"))
    fps: float = param(30.0, unit="Hz", doc="frame rate in sim time", gt=0)
    points_stride: int = param(2, unit="px", doc="point cloud decimation (every n-th pixel per row and column)",
                               ge=1)
    seed: int = param(0, unit="1", doc="noise seed", ge=0)
    start_enabled: bool = param(True, doc="work before the first pbd.Enable for this node (the master switches "
                                          "it per phase; True: a pipeline without a master works as before)")


class DepthCameraLogic(Logic):
    def __init__(self, params: DepthCameraParams):
        super().__init__(params)
        from sim.camera import D435Params

        self.cam = D435Params()
        self.mode, self.stride = params.mode, params.points_stride
        self.intr = self.cam.intrinsics(params.mode)
        self.gate = RateGate(params.fps)
        self.renderer = None  # made on first use, on the thread that renders (OpenGL contexts are per thread)
        self.frame = 0
        self._warned_cell = False
        self.switch = Switch(self.node_name, params.start_enabled)

    def _renderer(self):
        if self.renderer is None:
            from sim.camera import DepthRenderer

            self.renderer = DepthRenderer(self.cell.model(), self.cell.camera_name, mode=self.mode,
                                          params=self.cam)
        return self.renderer

    def on_enable(self, msg: Enable):
        if msg.node == self.node_name and msg.enabled:
            self.set_mode(msg.mode)
        if self.switch.update(msg) and self.switch.on:
            self.gate = RateGate(self.params.fps)  # render at once when switched on
        return None

    def set_mode(self, mode: str) -> bool:
        """Render in ``mode`` ("WxH" or "WxH/stride"; "" = the parameters' mode and stride) from the next frame on;
        False (logged, the current mode kept) for a mode the D435 model does not have or a bad stride."""
        text = (mode or "").strip()
        if not text:
            new, stride = self.params.mode, self.params.points_stride
        else:
            name, _, st = text.partition("/")
            new = name
            known = {m.name: m.width for m in self.cam.modes}
            try:
                stride = int(st) if st else max(1, round(self.params.points_stride * known.get(new, 0)
                                                         / known[self.params.mode]))
            except ValueError:
                stride = 0
            if new not in known or stride < 1:
                log.error("depth camera mode %r refused (modes %s, optionally '/<stride>' with stride >= 1): "
                          "keeping %s/%d", mode, [m.name for m in self.cam.modes], self.mode, self.stride)
                return False
        if new != self.mode:
            if self.renderer is not None:  # enable is handled on the rendering thread (inputs share one thread)
                self.renderer.close()
                self.renderer = None
            self.mode, self.intr = new, self.cam.intrinsics(new)
        self.stride = stride
        return True

    def on_state(self, msg: SceneState):
        if not self.switch.on:
            return None
        if msg.cell != self.cell.id:
            if not self._warned_cell:
                self._warned_cell = True
                log.error("scene state is of cell %r but this camera renders cell %r (not built from the same "
                          "cell: section); frames are not rendered", msg.cell, self.cell.id)
            return None
        if not self.gate.due(msg.header.stamp_ns):
            return None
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
        optical = header(msg, OPTICAL_FRAME)
        pts = depth_to_points(depth, self.intr, stride=self.stride, depth_unit=self.cam.depth_unit_m)
        return [
            ("depth", DepthImage(header=optical, depth_unit=self.cam.depth_unit_m, data=depth)),
            ("camera_info", CameraInfo(header=header(msg, OPTICAL_FRAME), width=w, height=h, fx=fx, fy=fy, cx=cx,
                                       cy=cy, distortion_model="none", distortion=np.zeros(0))),
            ("points", PointCloud(header=header(msg, OPTICAL_FRAME), points=pts)),
            ("pose", PoseStamped(header=header(msg, "base"), child_frame_id=OPTICAL_FRAME, pose=Pose.from_matrix(T))),
        ]

    def close(self):
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


NODE = NodeSpec(
    name="depth_camera", logic=DepthCameraLogic, params=DepthCameraParams, role="renderer", needs_cell=True,
    inputs={"state": Input(SceneState, source="sim_robot/state", policy="latest", queue=1, timeout_s=2.0,
                           doc="the sim's scene state (qpos + body poses), latest wins"),
            "enable": Input(Enable, policy="all", required=False,
                            doc="on/off per phase: wire to master/enable (pbd.Enable for this instance name; "
                                "nodes.switch); its mode, when set, switches the camera mode (module docstring)")},
    outputs={
        "depth": Output(DepthImage, express=False, rate="fps", doc="uint16 depth, D435 noise model"),
        "camera_info": Output(CameraInfo, rate="fps", doc="pinhole intrinsics of the mode"),
        "points": Output(PointCloud, express=False, rate="fps", tolerance=1e-6,
                         doc="float32 XYZ (m) in d435_optical, every points_stride-th pixel"),
        "pose": Output(PoseStamped, rate="fps", tolerance=1e-9, doc="T_base_d435_optical"),
    },
)
