"""glove: the data-glove driver emulator (Synertial Cobra IMUs + Polhemus Liberty), paced by the sim clock.

A synthetic operator (`nodes.demonstration.operator`: a subject of ``SUBJECTS`` teaching by teleoperation) does
the peg-in-hole task of the pipeline's cell; the glove publishes what the real devices would, stamped in sim time:

  ``imu``     pbd.GloveImu/2     18 segment orientations (16 hand IMUs, forearm, upper arm) at 120 Hz, with gyro-bias
                                  drift that grows over minutes and noise; ``valid`` marks sensor dropouts
  ``liberty`` pbd.TrackerFrame/2 wrist sensor + five fingertip micro-sensors in ``liberty_tx`` at 240 Hz, with the
                                  datasheet noise (0.76 mm, 0.15 deg RMS); ``valid`` marks sensor dropouts; a
                                  whole-device dropout publishes nothing for a while (the stream goes stale)

Consumes the sim's ``clock`` (pbd.Scalar, sim time): every frame due by that time is published, in stamp order.
``enable`` (pbd.Enable from ``master/enable`` for this instance, `nodes.switch`): switching on starts the
operator's demonstration ``start_s`` of sim time later (from the start of the task, every time); switching off
ends it (nothing more is published, so fusion_ik's stale-stream stop holds the robot). ``start_enabled`` starts at
the first clock sample (the teaching-only pipeline). ``scene`` (pbd.SceneState from ``sim_robot/state``, a
renderer's privilege: the node stands for the operator's eyes) closes the operator's visual loop near the grasp and
the release (`operator.OperatorEyes`: they move their hand a few mm to put the tool on the sample and the sample
over the hole); without it the operator is blind and open loop. Building the operator's motion takes a few
seconds at start-up, before the first clock. Logic: `nodes.demonstration.glove.GloveEmulator`.
"""

from __future__ import annotations

import dataclasses

from pbd.contract import Input, Logic, NodeSpec, Output, param
from schemas import Enable, GloveImu, Scalar, SceneState, TrackerFrame

from nodes.demonstration.operator import SUBJECTS
from nodes.switch import Switch

_SUBJECT_NAMES = tuple(s.name for s in SUBJECTS)


@dataclasses.dataclass(frozen=True)
class GloveNodeParams:
    subject: str = param("s1_steady", doc="the synthetic operator (nodes.demonstration.operator.SUBJECTS)",
                         choices=_SUBJECT_NAMES)
    seed: int = param(0, unit="1", doc="seed of the operator's motion and of the devices' noise", ge=0)
    sample: int = param(4, unit="1", doc="tray sample the operator moves", ge=0)
    start_s: float = param(0.0, unit="s", doc="sim time from the enable (or the first clock) to the operator's "
                                              "start", ge=0)
    start_enabled: bool = param(False, doc="demonstrate from the first clock, before any pbd.Enable for this node")
    max_duration_s: float = param(0.0, unit="s", doc="cut the demonstration after this long; 0: all of it", ge=0)
    gyro_bias_deg_s: float = param(0.05, unit="deg/s", doc="std of each IMU's initial residual gyro bias", ge=0)
    imu_noise_deg: float = param(0.3, unit="deg", doc="white IMU orientation noise per axis", ge=0)
    liberty_pos_rms: float = param(0.00076, unit="m", doc="Liberty 3-D RMS position error (datasheet 0.03 in)",
                                   ge=0)
    liberty_rot_rms_deg: float = param(0.15, unit="deg", doc="Liberty RMS orientation error", ge=0)
    sensor_dropout_rate: float = param(0.02, unit="1/s", doc="per-sensor dropout rate (marked valid = 0)", ge=0)
    device_dropout_rate: float = param(0.005, unit="1/s", doc="whole-device dropout rate (no frames)", ge=0)
    visual_gain: float = param(1.5, unit="1/s", doc="the operator's visual correction gain (OperatorEyes)", ge=0)
    visual_delay: float = param(0.25, unit="s", doc="how late the operator sees the robot", ge=0)
    visual_period: float = param(0.1, unit="s", doc="how often the operator looks and corrects", gt=0)
    visual_zone: float = param(0.06, unit="m", doc="they correct within this distance of the grasp and release",
                               ge=0)
    translation_scale: float = param(1.0, unit="1", doc="fusion_ik's robot displacement per hand displacement "
                                                        "(the operator's corrections are made by hand)", gt=0)


class GloveLogic(Logic):
    def __init__(self, params: GloveNodeParams):
        super().__init__(params)
        import numpy as np

        from nodes.demonstration.glove import GloveEmulator, GloveParams
        from nodes.demonstration.operator import OperatorModel, TaskGeometry
        from nodes.demonstration.teaching import teleop_hand_motion
        from nodes.demonstration.teleop import TeleopParams
        from sim.kinematics import Kinematics

        p = params
        if p.sample >= len(self.cell.sample_body_names):
            raise ValueError(f"sample {p.sample}: the cell has {len(self.cell.sample_body_names)} samples")
        subject = SUBJECTS[_SUBJECT_NAMES.index(p.subject)]
        self.task = TaskGeometry.from_cell(self.cell, sample=p.sample)
        ip = OperatorModel(subject, "teleoperation", seed=p.seed).intended_path(self.task)
        if p.max_duration_s > 0:
            keep = ip.t <= p.max_duration_s
            ip.t, ip.p, ip.yaw = ip.t[keep], ip.p[keep], ip.yaw[keep]
            ip.events = [e for e in ip.events if e[0] <= p.max_duration_s]
        tp = TeleopParams(translation_scale=p.translation_scale)
        motion = teleop_hand_motion(ip, tp, seed=p.seed)
        gp = GloveParams(gyro_bias_deg_s=p.gyro_bias_deg_s, imu_noise_deg=p.imu_noise_deg,
                         liberty_pos_rms=p.liberty_pos_rms, liberty_rot_rms_deg=p.liberty_rot_rms_deg,
                         sensor_dropout_rate=p.sensor_dropout_rate, device_dropout_rate=p.device_dropout_rate)
        self.emulator = GloveEmulator(motion, gp, seed=p.seed + 1)
        self.intended = ip
        self._R_hand = tp.T_base_tx[:3, :3].T / tp.translation_scale  # base-axes correction -> hand shift (tx)
        self._start_ns = int(np.round(p.start_s * 1e9))
        self.switch = Switch(self.node_name, p.start_enabled)
        self._running = False  # the operator's demonstration is under way (t0 set)
        self._last_clock: int | None = None
        self._eyes = None
        self._seen = None  # (tcp (3,), sample (3,)) from the newest scene state
        self._kin = Kinematics(self.cell)
        m = self.cell.model()
        self._qadr = np.array([m.joint(j).qposadr[0] for j in self.cell.arm_joint_names])
        self._sample_body = self.cell.sample_body_names[p.sample]

    def _start(self, t_ns: int) -> None:
        from nodes.demonstration.operator import OperatorEyes

        p = self.params
        self.emulator.restart(t_ns + self._start_ns)
        self._eyes = OperatorEyes(self.intended, self.task, gain=p.visual_gain, delay=p.visual_delay,
                                  period=p.visual_period, zone=p.visual_zone)
        self._running = True

    def on_enable(self, msg: Enable):
        if self.switch.update(msg):
            self._running = False  # on: the demonstration starts at the next clock sample; off: it ends
        return None

    def on_scene(self, msg: SceneState):
        import numpy as np

        names = list(msg.body_names)
        if self._sample_body not in names or len(msg.qpos) <= int(self._qadr.max()):
            return None
        q = np.asarray(msg.qpos)[self._qadr]
        self._seen = (self._kin.T_base_tcp(q)[:3, 3], np.asarray(msg.positions)[names.index(self._sample_body)])
        return None

    def on_clock(self, msg: Scalar):
        t = int(msg.header.stamp_ns)
        self._last_clock = t
        if not self.switch.on:
            return None
        if not self._running:
            self._start(t)
        em = self.emulator
        t_rel = (t - em.t0_ns) * 1e-9
        if self._seen is not None and t_rel >= self._eyes.t_next:
            corr = self._eyes.look(t_rel, *self._seen)
            if corr is not None:
                em.hand_shift = self._R_hand @ corr
        return em.poll(t)


NODE = NodeSpec(
    name="glove", logic=GloveLogic, params=GloveNodeParams, needs_cell=True, role="renderer",
    inputs={"clock": Input(Scalar, source="sim_robot/clock", policy="latest", queue=1,
                           doc="sim time: publish what is due (the newest time is all that matters)"),
            "enable": Input(Enable, policy="all", required=False,
                            doc="wire to master/enable: demonstrate now / stop (nodes.switch)"),
            "scene": Input(SceneState, source="sim_robot/state", policy="latest", queue=1, required=False,
                           doc="the operator's eyes: where the tool and the sample are (privileged scene state)")},
    outputs={"imu": Output(GloveImu, doc="Cobra segment orientations, 120 Hz, valid flags"),
             "liberty": Output(TrackerFrame, doc="Liberty wrist + fingertip sensors in liberty_tx, 240 Hz")},
)
