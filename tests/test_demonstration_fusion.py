"""Fusion IK (Eq. 1-3) and the glove emulator, against the emulator's true hand.

Fast: short sessions (10-40 s of glove data at 240 Hz) built once per module."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nodes.demonstration.bench import session_motion
from nodes.demonstration.fusion import FingerIK, FusionIK, FusionParams, rotation_angle
from nodes.demonstration.glove import GloveEmulator, GloveParams
from nodes.demonstration.hand_model import LIBERTY_SENSORS, shared_model
from schemas import decode, encode


def _run(emu: GloveEmulator, fus: FusionIK):
    """Replay every frame; per Liberty frame with an output: (index, valid (5,), fused (5,3), imu-only (5,3))."""
    rows = []
    for stream, msg in emu.frames():
        if stream == "imu":
            fus.on_imu(msg)
            continue
        out = fus.on_liberty(msg)
        if out is None:
            continue
        i = int(round((msg.header.stamp_ns - emu.t0_ns) * 1e-9 * emu.params.tracker_rate))
        p_imu, _ = fus.ik.tips(fus.q_imu[7:])
        imu = p_imu @ fus.T_tx_hand[:3, :3].T + fus.T_tx_hand[:3, 3]
        rows.append((i, np.asarray(msg.valid[1:]) != 0, out[1][1].positions.copy(), imu, out))
    return rows


@pytest.fixture(scope="module")
def drifting():
    """25 s with a fast-drifting Cobra (10x the default gyro bias) so the IMU-only hand is far off by the end."""
    motion = session_motion(25.0, seed=3)
    emu = GloveEmulator(motion, GloveParams(gyro_bias_deg_s=0.5, sensor_dropout_rate=0.08), seed=4)
    rows = _run(emu, FusionIK())
    return emu, rows


def test_eq1_angle_of_a_rotation_of_known_angle():
    rng = np.random.default_rng(0)
    for angle in (0.0, 1e-4, 0.01, 0.3, 1.0, 2.0, 3.1):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
        R_goal = R @ Rotation.from_rotvec(axis * angle).as_matrix()
        assert rotation_angle(R, R_goal) == pytest.approx(angle, abs=2e-6)
        assert rotation_angle(R_goal, R) == pytest.approx(angle, abs=2e-6)
    # batched, as the solver uses it
    Rs = Rotation.from_rotvec(rng.normal(size=(7, 3))).as_matrix()
    angles = np.linspace(0.1, 2.5, 7)
    goals = Rs @ Rotation.from_rotvec(np.outer(angles, [0.0, 0.0, 1.0])).as_matrix()
    np.testing.assert_allclose(rotation_angle(Rs, goals), angles, atol=1e-9)


def test_weights_must_be_nonnegative_and_sum_to_one():
    with pytest.raises(ValueError, match="sum to one"):
        FusionParams(w_x=0.5, w_r=0.5, w_s=0.5)
    with pytest.raises(ValueError, match=">= 0"):
        FusionParams(w_x=1.2, w_r=-0.2, w_s=0.0)
    FusionParams(w_x=1.0, w_r=0.0, w_s=0.0)


def test_fused_hand_beats_imu_only_on_a_drifting_recording(drifting):
    emu, rows = drifting
    idx = np.array([r[0] for r in rows])
    true = emu.T_true[idx, 1:, :3, 3]
    valid = np.array([r[1] for r in rows])
    fused = np.linalg.norm(np.array([r[2] for r in rows]) - true, axis=2)[valid] * 1e3
    late = emu.motion.t[idx] > 20.0
    imu = np.linalg.norm(np.array([r[3] for r in rows]) - true, axis=2)[late] * 1e3
    fused_late = np.linalg.norm(np.array([r[2] for r in rows]) - true, axis=2)[late & valid.all(1)] * 1e3
    assert np.percentile(imu, 50) > 8.0, "the drifting recording should drift"
    assert np.percentile(fused, 95) < 2.0
    assert np.percentile(fused_late, 95) < np.percentile(imu, 50) / 4


def test_joint_limits_hold_for_unreachable_goals_and_wild_imu_angles():
    m = shared_model()
    ik = FingerIK(FusionParams())
    rng = np.random.default_rng(1)
    for _ in range(20):
        q_imu = rng.uniform(m.hand_lower - 0.5, m.hand_upper + 0.5)  # IMU angles beyond the limits
        p_goal = rng.uniform(-0.3, 0.3, (5, 3))  # mostly out of reach
        R_goal = Rotation.from_rotvec(rng.normal(size=(5, 3))).as_matrix()
        q = ik.solve(p_goal, R_goal, q_imu, q_imu, iterations=6)
        assert np.all(q >= m.hand_lower - 1e-12) and np.all(q <= m.hand_upper + 1e-12)
    R = Rotation.from_rotvec(rng.normal(size=(18, 3)) * 2).as_matrix()
    q = m.joints_from_segments(R)
    assert np.all(q >= m.lower) and np.all(q <= m.upper)


def test_solution_is_a_local_minimum_of_eq2(drifting):
    emu, rows = drifting
    m = shared_model()
    ik = FingerIK(FusionParams())
    rng = np.random.default_rng(2)
    i = rows[len(rows) // 2][0]
    T_h = emu.T_true[i, 0] @ np.linalg.inv(m.T_hand_wrist_sensor)
    goal = np.linalg.inv(T_h)[None] @ emu.T_true[i, 1:]
    q_true = emu.motion.q[i, 7:]
    q_imu = np.clip(q_true + rng.normal(0, 0.08, 20), m.hand_lower, m.hand_upper)
    q = ik.solve(goal[:, :3, 3], goal[:, :3, :3], q_imu, q_imu, iterations=30)
    c = ik.cost(q, goal[:, :3, 3], goal[:, :3, :3], q_imu)
    assert np.all(c < ik.cost(q_imu, goal[:, :3, 3], goal[:, :3, :3], q_imu))
    for _ in range(30):
        qp = np.clip(q + rng.normal(0, 0.01, 20), m.hand_lower, m.hand_upper)
        assert np.all(ik.cost(qp, goal[:, :3, 3], goal[:, :3, :3], q_imu) > c - 2e-5)


def test_tip_dropouts_are_bridged_never_a_jump(drifting):
    emu, rows = drifting
    valid = np.array([r[1] for r in rows])
    fused = np.array([r[2] for r in rows])
    idx = np.array([r[0] for r in rows])
    true = emu.T_true[idx, 1:, :3, 3]
    edges = valid[1:] != valid[:-1]  # (frame k+1 vs k, finger) where a dropout starts or ends
    assert edges.sum() >= 4, "the recording should contain dropouts"
    step_err = np.linalg.norm(np.diff(fused, axis=0) - np.diff(true, axis=0), axis=2)  # (k, finger) [m]
    normal = step_err[~edges & valid[1:] & valid[:-1]]
    # a dropout edge moves the fused tip no more than the frame-to-frame sensor jitter does
    assert step_err[edges].max() < max(np.percentile(normal, 99.9), 1e-3) * 1.5, \
        (step_err[edges].max(), np.percentile(normal, 99.9))
    assert step_err[edges].max() < 3e-3  # falling back to the IMU alone would jump by its drift (> 8 mm here)
    # and every held (invalid) sample is published as such: the message carries valid = 0
    assert (~valid).sum() > 0


def test_glove_rates_noise_drift_and_device_dropouts():
    motion = session_motion(30.0, seed=5)
    emu = GloveEmulator(motion, GloveParams(device_dropout_rate=0.05), seed=6)
    frames = emu.frames()
    lib = [m for s, m in frames if s == "liberty"]
    imu = [m for s, m in frames if s == "imu"]
    st = np.array([m.header.stamp_ns for m in lib])
    dts = np.diff(st)
    assert np.median(dts) == pytest.approx(1e9 / 240, abs=1)
    assert dts.max() > 0.09e9, "device dropouts leave gaps in the stream"
    assert len(imu) == pytest.approx(len(lib) / 2, rel=0.05)
    assert [n for n in lib[0].sensor_names] == list(LIBERTY_SENSORS)
    err = np.linalg.norm(emu.lib_pos - emu.T_true[:, :, :3, 3], axis=2)[emu.lib_valid]
    assert np.sqrt(np.mean(err**2)) == pytest.approx(0.76e-3, rel=0.2)
    drift = np.degrees(np.linalg.norm(emu.imu_drift, axis=2)).mean(axis=1)
    assert drift[int(28 * 120)] > 2 * drift[int(5 * 120)] > 0


def test_glove_frames_replayed_through_fusion_reproduce_its_outputs():
    """A fixture made of the glove's encoded frames, decoded and replayed through a fresh FusionIK, gives the
    outputs of the live run bit for bit (and the emulator is deterministic in its seed)."""
    motion = session_motion(5.0, seed=7)
    a = GloveEmulator(motion, GloveParams(), seed=8).frames()
    b = GloveEmulator(motion, GloveParams(), seed=8).frames()
    assert [encode(m) for _, m in a] == [encode(m) for _, m in b]
    blob = [(s, encode(m)) for s, m in a]
    live, replayed = FusionIK(), FusionIK()
    outs_live, outs_rep = [], []
    for (s, m), (_, raw) in zip(a, blob):
        h_live = live.on_imu if s == "imu" else live.on_liberty
        h_rep = replayed.on_imu if s == "imu" else replayed.on_liberty
        o1, o2 = h_live(m), h_rep(decode(raw))
        if o1 is not None:
            outs_live += [encode(x) for _, x in o1]
            outs_rep += [encode(x) for _, x in o2]
    assert len(outs_live) > 1000 and outs_live == outs_rep


def test_a_live_hand_shift_moves_every_liberty_sensor_and_nothing_else():
    emu = GloveEmulator(session_motion(1.0, seed=9), GloveParams(), seed=10)
    a, imu_a = emu.tracker_message(5), emu.imu_message(2)
    emu.hand_shift = np.array([0.003, -0.002, 0.001])
    b = emu.tracker_message(5)
    np.testing.assert_allclose(b.positions - a.positions, np.tile(emu.hand_shift, (6, 1)), atol=1e-15)
    np.testing.assert_array_equal(a.orientations, b.orientations)
    np.testing.assert_array_equal(emu.imu_message(2).orientations, imu_a.orientations)
