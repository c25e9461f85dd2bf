"""The data-glove driver emulator: what the Synertial Cobra IMUs and the Polhemus Liberty publish, in sim time.

`HandMotion` is the operator's true arm-hand motion (joint angles of the shared `ArmHandModel` at the tracker rate):
the hand follows a pose path in the transmitter frame (from the operator model through the inverse of the
teleoperation mapping, or any pose path), the arm by IK (the torso leans and steps with part of the hand's
displacement, so long transports stay within reach), the fingers along a pinch synergy set by the intended
thumb-index aperture, with slow natural variation and a small joint tremor.

`GloveEmulator` turns it into device frames, as a driver would publish them, with `poll(t_ns)`:

* ``imu`` (`GloveImu`, ``imu_rate``): the 18 segment orientations (`IMU_SEGMENTS`) in the inertial frame (aligned
  with the transmitter's at calibration). Each segment's orientation error is the integral of a gyro bias that
  starts at a random value and random-walks, so drift grows over minutes; plus white noise.
* ``liberty`` (`TrackerFrame`, 240 Hz): the wrist sensor and the five fingertip micro-sensors in the transmitter
  frame. Position error: 3-D RMS ``liberty_pos_rms`` (the datasheet's 0.03 in = 0.76 mm), half its variance white,
  half a slowly varying (first-order, ``liberty_bias_tau``) field-distortion term; orientation likewise with
  ``liberty_rot_rms`` (0.15 deg).

Dropouts: a single sensor drops out (marked ``valid = 0``, its last good value held) at a Poisson rate; the whole
device drops out (no frames at all for a while: the stream goes stale) at a lower rate. All draws come from the
seed, so an emulator replays bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.spatial.transform import Rotation

from schemas import GloveImu, Header, TrackerFrame
from schemas.geometry import rot_z

from .hand_model import FINGERS, IMU_SEGMENTS, LIBERTY_SENSORS, ArmHandModel, shared_model


@dataclass(frozen=True)
class GloveParams:
    """Device model. Rates [Hz]; angles in the names' units; probabilities as rates [1/s], durations [s].

    imu_rate: Cobra frame rate [Hz] (a divisor of tracker_rate). tracker_rate: Liberty rate [Hz] (240).
    imu_noise_deg: white orientation noise per axis [deg]. gyro_bias_deg_s: std of each segment's initial
        residual gyro bias per axis [deg/s]. gyro_bias_walk: bias random walk [deg/s/sqrt(s)].
    liberty_pos_rms: 3-D RMS position error [m] (datasheet 0.76 mm). liberty_rot_rms_deg: RMS orientation
        error [deg] (0.15). liberty_bias_tau: correlation time of the distortion half of the error [s].
    sensor_dropout_rate: per-sensor dropout rate [1/s], sensor_dropout_s: (min, max) duration [s].
    device_dropout_rate: whole-device dropout rate [1/s] (both devices, independently),
        device_dropout_s: (min, max) duration [s].
    tx_frame / imu_frame: frame ids of the published messages.
    """

    imu_rate: float = 120.0
    tracker_rate: float = 240.0
    imu_noise_deg: float = 0.3
    gyro_bias_deg_s: float = 0.05
    gyro_bias_walk: float = 0.004
    liberty_pos_rms: float = 0.00076
    liberty_rot_rms_deg: float = 0.15
    liberty_bias_tau: float = 2.0
    sensor_dropout_rate: float = 0.02
    sensor_dropout_s: tuple[float, float] = (0.02, 0.3)
    device_dropout_rate: float = 0.005
    device_dropout_s: tuple[float, float] = (0.1, 0.5)
    tx_frame: str = "liberty_tx"
    imu_frame: str = "liberty_tx"

    def __post_init__(self):
        ratio = self.tracker_rate / self.imu_rate
        if not (self.imu_rate > 0 and self.tracker_rate > 0 and abs(ratio - round(ratio)) < 1e-9):
            raise ValueError(f"imu_rate {self.imu_rate} Hz must divide tracker_rate {self.tracker_rate} Hz")
        for nm in ("imu_noise_deg", "gyro_bias_deg_s", "gyro_bias_walk", "liberty_pos_rms", "liberty_rot_rms_deg",
                   "sensor_dropout_rate", "device_dropout_rate"):
            if not getattr(self, nm) >= 0:
                raise ValueError(f"{nm} must be >= 0, got {getattr(self, nm)}")
        if not self.liberty_bias_tau > 0:
            raise ValueError("liberty_bias_tau must be > 0 s")


# ---------------------------------------------------------------------------------------------------------------
# the true motion
# ---------------------------------------------------------------------------------------------------------------


def _finger_postures(m: ArmHandModel) -> tuple[np.ndarray, np.ndarray]:
    """(open, pinch) finger postures (20,) [rad]: a relaxed open hand, and the thumb and index nails ~20 mm apart
    (pads touching) with the other fingers curled; the pinch is solved once on the model."""
    from scipy.optimize import least_squares

    q_open = np.array([0.55, 0.05, 0.10, 0.10] + [0.0, 0.15, 0.20, 0.10] * 4)
    q_pinch = np.array([0.30, 0.45, 0.35, 0.30] + [0.0, 0.70, 0.70, 0.35] + [0.0, 0.9, 1.2, 0.6] * 3)
    lo, hi = m.hand_lower, m.hand_upper

    def res(x):
        q = q_pinch.copy()
        q[0:8] = x
        T = m.hand_tips(q)
        return np.concatenate([[(np.linalg.norm(T[0, :3, 3] - T[1, :3, 3]) - 0.020) * 100.0],
                               0.05 * (x - q_pinch[0:8])])

    sol = least_squares(res, q_pinch[0:8], bounds=(lo[0:8], hi[0:8]))
    q_pinch[0:8] = sol.x
    return np.clip(q_open, lo, hi), np.clip(q_pinch, lo, hi)


@dataclass
class HandMotion:
    """True arm-hand motion at the tracker rate: times t (m,) [s], joint angles q (m, 27) [rad] of the shared model,
    shoulder positions (m, 3) [m] and torso yaw (m,) [rad] (the operator leans, steps and turns: the shoulder's
    placement in the transmitter frame is make_T(rot_z(yaw), shoulder)), and the pinch synergy s (m,) in [0, 1]."""

    t: np.ndarray
    q: np.ndarray
    shoulder: np.ndarray
    s: np.ndarray
    torso_yaw: np.ndarray | None = None

    def placement(self, i: int):
        """The shoulder's placement (pinocchio SE3) in the transmitter frame at frame ``i``."""
        import pinocchio as pin

        yaw = 0.0 if self.torso_yaw is None else float(self.torso_yaw[i])
        return pin.SE3(rot_z(yaw), self.shoulder[i].copy())

    @staticmethod
    def from_hand_poses(t, T_tx_hand, pinch, seed: int = 0, model: ArmHandModel | None = None,
                        lean: float = 0.7, finger_wobble: float = 0.03, finger_tremor: float = 0.004,
                        tremor_hz: float = 10.0) -> "HandMotion":
        """The arm follows the hand poses ``T_tx_hand`` (m, 4, 4) by IK (warm-started, the torso following
        ``lean`` of the hand displacement (stepping, bending) and turning by ``lean`` of the hand's yaw); the fingers follow the pinch synergy ``pinch`` (m,) in
        [0, 1] with smooth per-joint wobble (``finger_wobble`` rad) and tremor (``finger_tremor`` rad at about
        ``tremor_hz`` Hz), clipped to the joint limits."""
        m = model or shared_model()
        rng = np.random.default_rng(seed)
        t = np.asarray(t, float)
        n = len(t)
        q_open, q_pinch = _finger_postures(m)
        s = np.clip(np.asarray(pinch, float), 0.0, 1.0)
        # smooth wobble: low-pass filtered noise (~0.3 Hz) per joint; tremor: a narrow-band sine per joint
        wob = rng.normal(0, 1, (n, 20))
        k = max(1, int(round(0.5 / (t[1] - t[0])))) if n > 1 else 1  # half-width of a 1 s Hann window
        kern = np.hanning(2 * k + 1)
        kern /= np.sqrt(np.sum(kern**2))
        wob = np.stack([np.convolve(wob[:, j], kern, mode="same") for j in range(20)], axis=1) * finger_wobble
        f = tremor_hz * rng.uniform(0.9, 1.1, 20)
        trem = finger_tremor * np.sin(2 * np.pi * t[:, None] * f + rng.uniform(0, 2 * np.pi, 20))
        qf = q_open + s[:, None] * (q_pinch - q_open) + wob + trem
        qf = np.clip(qf, m.hand_lower, m.hand_upper)
        # arm: IK frame by frame on a private model copy whose shoulder placement follows the lean
        geo = m.geometry
        priv = ArmHandModel(geo)
        sh0 = np.array(geo.T_tx_shoulder, float)
        d = T_tx_hand[:, :3, 3] - T_tx_hand[0, :3, 3]
        hx = T_tx_hand[:, :3, 0]
        hyaw = np.unwrap(np.arctan2(hx[:, 1], hx[:, 0]))
        torso_yaw = lean * (hyaw - hyaw[0])
        # the body carries the hand's starting offset round with it; the arm makes (1 - lean) of the displacement
        c, sn = np.cos(torso_yaw), np.sin(torso_yaw)
        off = T_tx_hand[0, :3, 3] - sh0
        off_t = np.column_stack([c * off[0] - sn * off[1], sn * off[0] + c * off[1], np.full(n, off[2])])
        shoulder = T_tx_hand[:, :3, 3] - off_t - (1.0 - lean) * d
        q = np.zeros((n, 27))
        qc = np.zeros(27)
        qc[:7] = (0.6, 0.5, 0.0, 0.9, 0.0, 0.0, 0.0)
        qc[7:] = qf[0]
        motion = HandMotion(t=t, q=q, shoulder=shoulder, s=s, torso_yaw=torso_yaw)
        for i in range(n):
            priv.model.jointPlacements[1] = motion.placement(i)
            qc[7:] = qf[i]
            qc = priv.arm_ik(T_tx_hand[i], qc, iterations=12 if i == 0 else 3)
            q[i] = qc
        return motion


# ---------------------------------------------------------------------------------------------------------------
# the devices
# ---------------------------------------------------------------------------------------------------------------


def _dropout_mask(rng, n: int, k: int, rate: float, dur, dt: float) -> np.ndarray:
    """(n, k) True where sensor k is out: Poisson starts at ``rate`` [1/s], durations uniform in ``dur`` [s]."""
    out = np.zeros((n, k), bool)
    T = n * dt
    for j in range(k):
        for t0 in np.cumsum(rng.exponential(1.0 / rate, size=int(rate * T * 3) + 5)) if rate > 0 else ():
            if t0 >= T:
                break
            i0 = int(t0 / dt)
            out[i0:i0 + max(1, int(rng.uniform(*dur) / dt)), j] = True
    return out


def _hold_last_good(values: np.ndarray, bad: np.ndarray) -> np.ndarray:
    """values (n, k, ...) with bad (n, k) entries replaced by the last good one along axis 0 (the first good one
    before any)."""
    n, k = bad.shape
    idx = np.where(~bad, np.arange(n)[:, None], -1)
    idx = np.maximum.accumulate(idx, axis=0)
    first_good = np.argmax(~bad, axis=0)
    idx = np.where(idx < 0, first_good[None, :], idx)
    return values[idx, np.arange(k)[None, :]]


class GloveEmulator:
    """Device frames of a `HandMotion`, stamped in sim time (``t0_ns`` + the motion's times).

    ``poll(t_ns)`` returns every (stream, message) due at or before ``t_ns`` not yet returned, in stamp order:
    streams "imu" (`GloveImu`) and "liberty" (`TrackerFrame`). ``truth(i)`` is the true state of tracker frame i
    (joint angles, sensor poses) for evaluation only."""

    def __init__(self, motion: HandMotion, params: GloveParams = GloveParams(), seed: int = 0, t0_ns: int = 0,
                 model: ArmHandModel | None = None):
        self.motion, self.params, self.t0_ns = motion, params, int(t0_ns)
        self.model = model or shared_model()
        rng = np.random.default_rng(seed)
        p = params
        n = len(motion.t)
        dt = 1.0 / p.tracker_rate
        self.every = int(round(p.tracker_rate / p.imu_rate))
        m = ArmHandModel(self.model.geometry)  # private: the shoulder's placement follows the torso
        # true sensor poses and segment orientations
        ids = [int(f) for f in (m.wrist_sensor_id, *m.tip_ids, *m.imu_ids)]  # the 6 sensors, then 18 segments
        T_all = np.empty((n, len(ids), 4, 4))
        oMf, placements, fk = m.data.oMf, m.model.jointPlacements, pin.framesForwardKinematics
        for i in range(n):
            placements[1] = motion.placement(i)
            fk(m.model, m.data, motion.q[i])
            T_all[i] = [oMf[f].homogeneous for f in ids]
        self.T_true = T_all[:, :6].copy()
        R_seg = T_all[:, 6:, :3, :3].copy()
        self.R_seg_true = R_seg
        # --- IMU: drift = integral of a random-walk bias, plus white noise (body-frame errors)
        ni = (n + self.every - 1) // self.every
        dti = 1.0 / p.imu_rate
        b0 = rng.normal(0, np.radians(p.gyro_bias_deg_s), (18, 3))
        walk = np.cumsum(rng.normal(0, np.radians(p.gyro_bias_walk) * np.sqrt(dti), (ni, 18, 3)), axis=0)
        drift = np.cumsum((b0[None] + walk) * dti, axis=0)
        err = drift + rng.normal(0, np.radians(p.imu_noise_deg), (ni, 18, 3))
        Ri = R_seg[:: self.every]
        R_meas = Ri @ Rotation.from_rotvec(err.reshape(-1, 3)).as_matrix().reshape(ni, 18, 3, 3)
        q_imu = Rotation.from_matrix(R_meas.reshape(-1, 3, 3)).as_quat().reshape(ni, 18, 4)
        q_imu = np.concatenate([q_imu[..., 3:], q_imu[..., :3]], axis=-1)  # xyzw -> wxyz
        q_imu *= np.where(q_imu[..., :1] < 0, -1.0, 1.0)
        bad_i = _dropout_mask(rng, ni, 18, p.sensor_dropout_rate, p.sensor_dropout_s, dti)
        self.imu_quat = _hold_last_good(q_imu, bad_i)
        self.imu_valid = ~bad_i
        self.imu_drift = drift
        # --- Liberty: white + first-order (distortion) errors, half the variance each
        sp = p.liberty_pos_rms / np.sqrt(3.0) / np.sqrt(2.0)  # per axis, per half
        sr = np.radians(p.liberty_rot_rms_deg) / np.sqrt(3.0) / np.sqrt(2.0)
        a = np.exp(-dt / p.liberty_bias_tau)

        def ar1(shape, sigma):
            e = rng.normal(0, sigma * np.sqrt(1 - a * a), shape)
            e[0] = rng.normal(0, sigma, shape[1:])
            return _ar1_filter(e, a)

        pe = rng.normal(0, sp, (n, 6, 3)) + ar1((n, 6, 3), sp)
        re = rng.normal(0, sr, (n, 6, 3)) + ar1((n, 6, 3), sr)
        T_meas = self.T_true.copy()
        T_meas[:, :, :3, 3] += pe
        T_meas[:, :, :3, :3] = self.T_true[:, :, :3, :3] @ Rotation.from_rotvec(re.reshape(-1, 3)).as_matrix() \
            .reshape(n, 6, 3, 3)
        quat = Rotation.from_matrix(T_meas[:, :, :3, :3].reshape(-1, 3, 3)).as_quat().reshape(n, 6, 4)
        quat = np.concatenate([quat[..., 3:], quat[..., :3]], axis=-1)
        quat *= np.where(quat[..., :1] < 0, -1.0, 1.0)
        bad_t = _dropout_mask(rng, n, 6, p.sensor_dropout_rate, p.sensor_dropout_s, dt)
        self.lib_pos = _hold_last_good(T_meas[:, :, :3, 3], bad_t)
        self.lib_quat = _hold_last_good(quat, bad_t)
        self.lib_valid = ~bad_t
        # --- whole-device dropouts: frames not published at all
        self.lib_present = ~_dropout_mask(rng, n, 1, p.device_dropout_rate, p.device_dropout_s, dt)[:, 0]
        self.imu_present = ~_dropout_mask(rng, ni, 1, p.device_dropout_rate, p.device_dropout_s, dti)[:, 0]
        self._next_lib, self._next_imu = 0, 0
        self.hand_shift = np.zeros(3)  # a live translation of the whole hand [m, transmitter axes], see tracker_message

    # ------------------------------------------------------------------ publishing
    def stamp_ns(self, i: int) -> int:
        """Stamp [ns] of tracker frame ``i``."""
        return self.t0_ns + int(round(self.motion.t[i] * 1e9))

    def imu_message(self, j: int) -> GloveImu:
        """The IMU frame ``j`` (at tracker frame ``j * every``)."""
        return GloveImu(header=Header(stamp_ns=self.stamp_ns(j * self.every), frame_id=self.params.imu_frame),
                        sensor_names=list(IMU_SEGMENTS), orientations=self.imu_quat[j].copy(),
                        valid=self.imu_valid[j].astype(np.uint8))

    def tracker_message(self, i: int) -> TrackerFrame:
        """The Liberty frame ``i``. ``hand_shift`` (set live by the caller: an operator's visual corrections of a
        few mm, made by moving the whole hand) is added to every sensor position; orientations, and so the IMUs,
        are unchanged by a translation."""
        return TrackerFrame(header=Header(stamp_ns=self.stamp_ns(i), frame_id=self.params.tx_frame),
                            sensor_names=list(LIBERTY_SENSORS), positions=self.lib_pos[i] + self.hand_shift,
                            orientations=self.lib_quat[i].copy(), valid=self.lib_valid[i].astype(np.uint8))

    def poll(self, t_ns: int) -> list:
        """Every ("imu" | "liberty", message) stamped at or before ``t_ns`` and not yet returned, in stamp order
        (an IMU frame before the tracker frame of the same stamp); device dropouts publish nothing."""
        out = []
        n = len(self.motion.t)
        while self._next_lib < n and self.stamp_ns(self._next_lib) <= t_ns:
            i = self._next_lib
            if i % self.every == 0:
                j = i // self.every
                if self.imu_present[j]:
                    out.append(("imu", self.imu_message(j)))
            if self.lib_present[i]:
                out.append(("liberty", self.tracker_message(i)))
            self._next_lib += 1
        return out

    def frames(self) -> list:
        """All frames of the recording (poll to the end)."""
        return self.poll(self.stamp_ns(len(self.motion.t) - 1))

    def restart(self, t0_ns: int) -> None:
        """Start the recording over, its first frame stamped ``t0_ns`` (a new demonstration by the same operator)."""
        self.t0_ns = int(t0_ns)
        self._next_lib = self._next_imu = 0
        self.hand_shift = np.zeros(3)

    @property
    def finished(self) -> bool:
        """True once every frame has been returned."""
        return self._next_lib >= len(self.motion.t)

    def true_tips(self, i: int) -> np.ndarray:
        """(5, 4, 4) true fingertip sensor poses of tracker frame ``i`` (transmitter frame; evaluation only)."""
        return self.T_true[i, 1:]


def _ar1_filter(e: np.ndarray, a: float) -> np.ndarray:
    """x[k] = a x[k-1] + e[k] along axis 0 (e[0] already stationary), vectorized over the other axes."""
    from scipy.signal import lfilter

    x0 = e[0]
    rest = lfilter([1.0], [1.0, -a], e[1:], axis=0, zi=(a * x0)[None])[0]
    return np.concatenate([x0[None], rest], axis=0)


__all__ = ["GloveParams", "HandMotion", "GloveEmulator", "FINGERS"]
