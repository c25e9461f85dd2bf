"""Time parameterisation of joint paths under the UR5's joint velocity and acceleration limits (toppra), and the
conversion to the ``pbd.JointTrajectory`` the sim executes.

The polyline is first sampled densely (``knot_spacing`` [rad]) and interpolated by a cubic spline through those
samples (so the curve stays within a small fraction of that spacing of the checked polyline and rounds its
corners); toppra finds the time-optimal speed profile under the (scaled) limits; the result is sampled every
``knot_dt`` [s] as knots with positions and velocities. The sim interpolates those knots by cubic Hermite
segments and checks them exactly; so does `check_limits` here, with `sim.motion` (the same code), and the
limits are tightened until the knots pass.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import toppra as ta
import toppra.algorithm as talgo
import toppra.constraint as tcon

from schemas import JointTrajectory
from sim.motion import HermiteTrajectory, limit_violation, to_message

logging.getLogger("toppra").setLevel(logging.ERROR)


@dataclass(frozen=True)
class TimingParams:
    """velocity_scale / acceleration_scale: fraction of the joint limits used (0..1].
    knot_spacing: joint-space spacing [rad] of the spline's samples along the path.
    knot_dt: time between output knots [s]. gridpoints_per_rad: toppra grid density [1/rad] (at least min_gridpoints).
    shrink: factor applied to the limits when the sampled Hermite knots exceed them, tries: how often."""

    velocity_scale: float = 0.95
    acceleration_scale: float = 0.9
    knot_spacing: float = 0.02
    knot_dt: float = 0.01
    gridpoints_per_rad: float = 60.0
    min_gridpoints: int = 50
    shrink: float = 0.85
    tries: int = 4


@dataclass
class TimedPath:
    """times (M,) [s] from 0, positions (M, 6) [rad], velocities (M, 6) [rad/s]; duration [s]."""

    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def hermite(self, t0: float = 0.0) -> HermiteTrajectory:
        return HermiteTrajectory(self.times + t0, self.positions, self.velocities)


def _dense(path: np.ndarray, spacing: float) -> np.ndarray:
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(1, int(np.ceil(np.max(np.abs(b - a)) / spacing)))
        out.append(a + (np.arange(1, n + 1) / n)[:, None] * (b - a))
    return np.vstack(out)


@lru_cache(maxsize=64)
def _constraints(v: tuple[float, ...], a: tuple[float, ...]) -> tuple:
    """toppra's velocity and acceleration constraints for the limits ``v`` [rad/s], ``a`` [rad/s^2] (cached:
    building them formats the limit arrays into messages, a large share of a short tail's timing)."""
    v, a = np.asarray(v), np.asarray(a)
    return (tcon.JointVelocityConstraint(np.stack([-v, v], 1)), tcon.JointAccelerationConstraint(np.stack([-a, a], 1)))


def check_limits(tp: TimedPath, vmax: np.ndarray, amax: np.ndarray, lower=None, upper=None) -> str:
    """"" if the Hermite interpolation of ``tp`` respects the limits exactly as the sim checks them
    (`sim.motion.limit_violation`; position limits ``lower``/``upper`` [rad] if given), else why not."""
    lo = np.full(6, -np.inf) if lower is None else lower
    hi = np.full(6, np.inf) if upper is None else upper
    bad = limit_violation(tp.hermite(), [f"joint {j}" for j in range(6)], lo, hi, vmax, amax)
    return "" if bad is None else bad[1]


def time_parameterize(path: np.ndarray, vmax: np.ndarray, amax: np.ndarray,
                      params: TimingParams = TimingParams(), v_start: np.ndarray | None = None) -> TimedPath:
    """Time-optimal trajectory along ``path`` (K, 6) [rad] under ``vmax`` [rad/s] and ``amax`` [rad/s^2] (6,),
    from velocity ``v_start`` (6,) [rad/s] (default rest; it must be tangent to the path's first segment, as a
    splice into a running trajectory has it) to rest. Raises ValueError if toppra finds no parameterisation."""
    path = np.atleast_2d(np.asarray(path, dtype=float))
    if len(path) < 2 or np.max(np.abs(path[-1] - path[0])) + np.sum(np.abs(np.diff(path, axis=0))) < 1e-9:
        return TimedPath(np.array([0.0, params.knot_dt]), np.vstack([path[0], path[0]]), np.zeros((2, 6)))
    keep = np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-9])
    path = path[keep]
    D = _dense(path, params.knot_spacing)
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(D, axis=0), axis=1))])
    sd0 = 0.0
    bc = "not-a-knot"
    if v_start is not None and np.linalg.norm(v_start) > 1e-9:
        speed = float(np.linalg.norm(v_start))
        bc = ((1, v_start / speed), (2, np.zeros(6)))
        sd0 = speed
    elif len(D) < 4:
        bc = "natural"
    spline = ta.SplineInterpolator(s, D, bc_type=bc)
    n_grid = max(params.min_gridpoints, int(s[-1] * params.gridpoints_per_rad))
    vs, as_ = params.velocity_scale, params.acceleration_scale
    why = ""
    for _ in range(params.tries):
        v, a = vmax * vs, amax * as_
        inst = talgo.TOPPRA(list(_constraints(tuple(map(float, v)), tuple(map(float, a)))), spline,
                            gridpoints=np.linspace(0, s[-1], n_grid), parametrizer="ParametrizeConstAccel")
        traj = inst.compute_trajectory(sd0, 0.0)
        if traj is None:
            raise ValueError("toppra found no time parameterisation (start velocity infeasible on this path?)")
        T = traj.duration
        m = max(2, int(np.ceil(T / params.knot_dt)) + 1)
        t = np.linspace(0.0, T, m)
        P, V = traj(t), traj(t, 1)
        P[0], P[-1] = path[0], path[-1]
        V[-1] = 0.0
        if v_start is not None:
            V[0] = v_start
        tp = TimedPath(t, P, V)
        why = check_limits(tp, vmax, amax)
        if not why:
            return tp
        if v_start is None:
            # rest to rest: stretching time by k divides velocities by k and accelerations by k^2
            ex = tp.hermite().extremes()
            k = max(1.0, float(np.max(ex["vabs"][0] / vmax)), float(np.sqrt(np.max(ex["aabs"][0] / amax))))
            k *= 1.0 + 1e-6
            tp = TimedPath(t * k, P, V / k)
            why = check_limits(tp, vmax, amax)
            if not why:
                return tp
        vs, as_ = vs * params.shrink, as_ * params.shrink
    raise ValueError(f"time parameterisation exceeds the limits after {params.tries} tries: {why}")


def concatenate(parts: list[TimedPath], dwell: list[float] | None = None) -> TimedPath:
    """Rest-to-rest parts one after the other (each starts where the previous ended), with ``dwell[k]`` [s] of
    standing still after part k."""
    t, P, V = [parts[0].times], [parts[0].positions], [parts[0].velocities]
    end = parts[0].duration
    for k, tp in enumerate(parts[1:]):
        pause = dwell[k] if dwell else 0.0
        if pause > 0:
            t.append(np.array([end + pause]))
            P.append(tp.positions[:1])
            V.append(np.zeros((1, 6)))
            end += pause
        t.append(tp.times[1:] + end)
        P.append(tp.positions[1:])
        V.append(tp.velocities[1:])
        end += tp.duration
    return TimedPath(np.concatenate(t), np.vstack(P), np.vstack(V))


def to_joint_trajectory(tp: TimedPath, joint_names, start_ns: int = 0, stamp_ns: int = 0) -> JointTrajectory:
    """The ``pbd.JointTrajectory`` of ``tp`` starting at sim time ``start_ns`` [ns] (0 = on receipt)."""
    return to_message(tp.hermite(), joint_names, start_ns=int(start_ns), stamp_ns=int(stamp_ns))
