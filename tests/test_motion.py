"""sim.motion: the joint-space trajectory code the sim, the planners, the replanner and the master share."""

import numpy as np
import pytest

from sim.motion import HermiteTrajectory, from_message, limit_violation, pchip_velocities, to_message


def test_hermite_extremes_match_dense_sampling():
    rng = np.random.default_rng(4)
    t = np.cumsum(np.r_[0.0, rng.uniform(0.1, 0.5, size=7)])
    tr = HermiteTrajectory(t, rng.normal(size=(8, 6)), rng.normal(size=(8, 6)) * 3)
    ex = tr.extremes()
    ts = np.linspace(t[0], t[-1], 20001)
    samples = np.array([tr.evaluate(x) for x in ts[1:-1]], dtype=object)
    P = np.stack(samples[:, 0]).astype(float)
    V = np.stack(samples[:, 1]).astype(float)
    A = np.stack(samples[:, 2]).astype(float)
    np.testing.assert_allclose(ex["pmax"][0].max(0), P.max(0), atol=1e-5)
    np.testing.assert_allclose(ex["pmin"][0].min(0), P.min(0), atol=1e-5)
    np.testing.assert_allclose(ex["vabs"][0].max(0), np.abs(V).max(0), atol=1e-3)
    np.testing.assert_allclose(ex["aabs"][0].max(0), np.abs(A).max(0), rtol=1e-2)
    # knots are interpolated exactly
    for k in range(len(t) - 1):
        p, v, _ = tr.evaluate(t[k])
        np.testing.assert_allclose(p, tr.p[k], atol=1e-12)
        np.testing.assert_allclose(v, tr.v[k], atol=1e-9)


def test_sample_is_evaluate_vectorized_and_messages_round_trip():
    rng = np.random.default_rng(5)
    t = np.cumsum(np.r_[1.0, rng.uniform(0.1, 0.5, size=5)])
    tr = HermiteTrajectory(t, rng.normal(size=(6, 6)), rng.normal(size=(6, 6)))
    ts = np.r_[t[0] - 1, np.linspace(t[0], t[-1], 101), t[-1] + 1]
    P, V, A = tr.sample(ts)
    for i, x in enumerate(ts):
        p, v, a = tr.evaluate(x)
        np.testing.assert_allclose(P[i], p, atol=1e-12)
        np.testing.assert_allclose(V[i], v, atol=1e-12)
        np.testing.assert_allclose(A[i], a, atol=1e-9)
    msg = to_message(tr, [f"j{k}" for k in range(6)], start_ns=7)
    assert msg.times[0] == 0 and msg.start_ns == 7
    back = from_message(msg, t0=t[0])
    np.testing.assert_allclose(back.sample(ts)[0], P, atol=1e-12)
    msg.velocities = None  # then monotone PCHIP velocities, at rest at both ends
    mono = from_message(msg, t0=t[0])
    np.testing.assert_allclose(mono.v[[0, -1]], 0.0)
    assert tr.duration == pytest.approx(t[-1] - t[0])


def test_limit_violation_names_joint_value_and_time():
    t = np.array([0.0, 1.0])
    p = np.array([[0.0, 0.0], [1.0, 0.0]])
    tr = HermiteTrajectory(t, p, pchip_velocities(t, p, np.zeros(2), np.zeros(2)))
    names, big = ["a", "b"], np.full(2, 100.0)
    assert limit_violation(tr, names, -big, big, big, big) is None
    kind, text = limit_violation(tr, names, -big, big, np.array([1.0, 1.0]), big)
    assert kind == "velocity" and text.startswith("a velocity 1.5000 rad/s exceeds limit 1.0000 rad/s at t=0.5000 s")
    kind, text = limit_violation(tr, names, -big, np.array([0.5, 1.0]), big, big)
    assert kind == "position" and text.startswith("a position 1.000000 rad is above upper limit 0.500000 rad")
