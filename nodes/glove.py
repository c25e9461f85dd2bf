"""glove: the data-glove driver emulator (Synertial Cobra IMUs + Polhemus Liberty), paced by the sim clock.

A synthetic operator (`nodes.demonstration.operator`: a subject of ``SUBJECTS`` teaching by teleoperation) does
the peg-in-hole task of the pipeline's cell; the glove publishes what the real devices would, stamped in sim time:

  ``imu``     pbd.GloveImu/2     18 segment orientations (16 hand IMUs, forearm, upper arm) at 120 Hz, with gyro-bias
                                  drift that grows over minutes and noise; ``valid`` marks sensor dropouts
  ``liberty`` pbd.TrackerFrame/2 wrist sensor + five fingertip micro-sensors in ``liberty_tx`` at 240 Hz, with the
                                  datasheet noise (0.76 mm, 0.15 deg RMS); ``valid`` marks sensor dropouts; a
                                  whole-device dropout publishes nothing for a while (the stream goes stale)

Consumes the sim's ``clock`` (pbd.Scalar, sim time): every frame due by that time is published, in stamp order.
The operator starts ``start_s`` of sim time after the first clock sample the glove receives (building the
operator's motion takes a few seconds at start-up; starting then means no burst of overdue frames). Logic: `nodes.demonstration.glove.GloveEmulator`.
"""

from __future__ import annotations

import dataclasses

from pbd.contract import Input, Logic, NodeSpec, Output, param
from schemas import GloveImu, Scalar, TrackerFrame

from nodes.demonstration.operator import SUBJECTS

_SUBJECT_NAMES = tuple(s.name for s in SUBJECTS)


@dataclasses.dataclass(frozen=True)
class GloveNodeParams:
    subject: str = param("s1_steady", doc="the synthetic operator (nodes.demonstration.operator.SUBJECTS)",
                         choices=_SUBJECT_NAMES)
    seed: int = param(0, unit="1", doc="seed of the operator's motion and of the devices' noise", ge=0)
    sample: int = param(4, unit="1", doc="tray sample the operator moves", ge=0)
    start_s: float = param(0.0, unit="s", doc="sim time from the first clock sample to the operator's start", ge=0)
    max_duration_s: float = param(0.0, unit="s", doc="cut the demonstration after this long; 0: all of it", ge=0)
    gyro_bias_deg_s: float = param(0.05, unit="deg/s", doc="std of each IMU's initial residual gyro bias", ge=0)
    imu_noise_deg: float = param(0.3, unit="deg", doc="white IMU orientation noise per axis", ge=0)
    liberty_pos_rms: float = param(0.00076, unit="m", doc="Liberty 3-D RMS position error (datasheet 0.03 in)",
                                   ge=0)
    liberty_rot_rms_deg: float = param(0.15, unit="deg", doc="Liberty RMS orientation error", ge=0)
    sensor_dropout_rate: float = param(0.02, unit="1/s", doc="per-sensor dropout rate (marked valid = 0)", ge=0)
    device_dropout_rate: float = param(0.005, unit="1/s", doc="whole-device dropout rate (no frames)", ge=0)


class GloveLogic(Logic):
    def __init__(self, params: GloveNodeParams):
        super().__init__(params)
        import numpy as np

        from nodes.demonstration.glove import GloveEmulator, GloveParams
        from nodes.demonstration.operator import OperatorModel, TaskGeometry
        from nodes.demonstration.teaching import teleop_hand_motion

        p = params
        if p.sample >= len(self.cell.sample_body_names):
            raise ValueError(f"sample {p.sample}: the cell has {len(self.cell.sample_body_names)} samples")
        subject = SUBJECTS[_SUBJECT_NAMES.index(p.subject)]
        task = TaskGeometry.from_cell(self.cell, sample=p.sample)
        ip = OperatorModel(subject, "teleoperation", seed=p.seed).intended_path(task)
        if p.max_duration_s > 0:
            keep = ip.t <= p.max_duration_s
            ip.t, ip.p, ip.yaw = ip.t[keep], ip.p[keep], ip.yaw[keep]
            ip.events = [e for e in ip.events if e[0] <= p.max_duration_s]
        motion = teleop_hand_motion(ip, seed=p.seed)
        gp = GloveParams(gyro_bias_deg_s=p.gyro_bias_deg_s, imu_noise_deg=p.imu_noise_deg,
                         liberty_pos_rms=p.liberty_pos_rms, liberty_rot_rms_deg=p.liberty_rot_rms_deg,
                         sensor_dropout_rate=p.sensor_dropout_rate, device_dropout_rate=p.device_dropout_rate)
        self.emulator = GloveEmulator(motion, gp, seed=p.seed + 1)
        self.intended = ip
        self._start_ns = int(np.round(p.start_s * 1e9))
        self._t0_set = False

    def on_clock(self, msg: Scalar):
        t = int(msg.header.stamp_ns)
        if not self._t0_set:  # the operator starts start_s after the first clock the glove sees
            self.emulator.t0_ns = t + self._start_ns
            self._t0_set = True
        return self.emulator.poll(t)


NODE = NodeSpec(
    name="glove", logic=GloveLogic, params=GloveNodeParams, needs_cell=True,
    inputs={"clock": Input(Scalar, source="sim_robot/clock", policy="latest", queue=1,
                           doc="sim time: publish what is due (the newest time is all that matters)")},
    outputs={"imu": Output(GloveImu, doc="Cobra segment orientations, 120 Hz, valid flags"),
             "liberty": Output(TrackerFrame, doc="Liberty wrist + fingertip sensors in liberty_tx, 240 Hz")},
)
