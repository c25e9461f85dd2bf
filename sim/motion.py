"""Joint-space motion shared by the sim, the planners, the replanner and the master: piecewise cubic Hermite
trajectories (sampling, exact per-segment extremes), monotone knot velocities, limit checks, and the conversion to
and from the ``pbd.JointTrajectory`` message.

Units: s, rad, rad/s, rad/s^2. Times in a :class:`HermiteTrajectory` are absolute (sim time); in a
``JointTrajectory`` message they are relative to its ``start_ns`` (0 = as soon as it arrives).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas import Header, JointTrajectory




def pchip_velocities(t: np.ndarray, p: np.ndarray, v0: np.ndarray, vN: np.ndarray) -> np.ndarray:
    """Monotone (Fritsch-Butland) knot velocities for knots ``t`` (K,) and positions ``p`` (K, n) with given end
    velocities; the interpolant does not overshoot the waypoints."""
    h = np.diff(t)[:, None]
    d = np.diff(p, axis=0) / h
    v = np.zeros_like(p)
    v[0], v[-1] = v0, vN
    if len(t) > 2:
        d0, d1 = d[:-1], d[1:]
        h0, h1 = h[:-1], h[1:]
        same = (d0 * d1) > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            hm = 3 * (h0 + h1) / ((2 * h1 + h0) / d0 + (h1 + 2 * h0) / d1)
        v[1:-1] = np.where(same, hm, 0.0)
    return v


@dataclass
class HermiteTrajectory:
    """Piecewise cubic Hermite joint trajectory: absolute knot times ``t`` (K,) [s], positions ``p`` (K, 6) [rad],
    velocities ``v`` (K, 6) [rad/s]."""

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray

    def coefficients(self) -> tuple[np.ndarray, ...]:
        """(h (S,1), a0, a1, a2, a3 (S, 6)): p(s) = a0 + a1 s + a2 s^2 + a3 s^3 on each segment, s in [0, h]."""
        h = np.diff(self.t)[:, None]
        p0, p1, v0, v1 = self.p[:-1], self.p[1:], self.v[:-1], self.v[1:]
        a2 = (3 * (p1 - p0) / h - 2 * v0 - v1) / h
        a3 = (2 * (p0 - p1) / h + v0 + v1) / h**2
        return h, p0, v0, a2, a3

    def evaluate(self, time: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, acceleration) at absolute ``time``, clamped to the trajectory's span."""
        if time <= self.t[0]:
            return self.p[0].copy(), self.v[0].copy(), np.zeros(self.p.shape[1])
        if time >= self.t[-1]:
            return self.p[-1].copy(), self.v[-1].copy(), np.zeros(self.p.shape[1])
        k = int(np.searchsorted(self.t, time, side="right") - 1)
        h = self.t[k + 1] - self.t[k]
        s = time - self.t[k]
        p0, p1, v0, v1 = self.p[k], self.p[k + 1], self.v[k], self.v[k + 1]
        a2 = (3 * (p1 - p0) / h - 2 * v0 - v1) / h
        a3 = (2 * (p0 - p1) / h + v0 + v1) / h**2
        return (p0 + v0 * s + a2 * s**2 + a3 * s**3, v0 + 2 * a2 * s + 3 * a3 * s**2, 2 * a2 + 6 * a3 * s)

    def extremes(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Exact per-segment extremes: 'pmin', 'pmax', 'vabs', 'aabs' as (value (S, 6), time (S, 6)) arrays."""
        h, a0, a1, a2, a3 = self.coefficients()
        t0 = self.t[:-1, None]
        # acceleration is linear on a segment: extremes at the ends
        acc0, acc1 = 2 * a2, 2 * a2 + 6 * a3 * h
        aabs = np.maximum(np.abs(acc0), np.abs(acc1))
        a_t = np.where(np.abs(acc0) >= np.abs(acc1), t0, t0 + h)
        # velocity is quadratic: ends and the vertex s* = -a2 / (3 a3)
        vel = lambda s: a1 + 2 * a2 * s + 3 * a3 * s**2  # noqa: E731
        with np.errstate(divide="ignore", invalid="ignore"):
            sv = np.where(np.abs(a3) > 1e-15, -a2 / (3 * a3), 0.0)
        sv = np.where((sv > 0) & (sv < h), sv, 0.0)
        cand_v = np.stack([np.abs(vel(np.zeros_like(h))), np.abs(vel(h + 0 * a1)), np.abs(vel(sv))])
        cand_vs = np.stack([np.zeros_like(a1), h + 0 * a1, sv])
        iv = np.argmax(cand_v, axis=0)
        vabs = np.take_along_axis(cand_v, iv[None], 0)[0]
        v_t = t0 + np.take_along_axis(cand_vs, iv[None], 0)[0]
        # position: ends and roots of the velocity quadratic
        pos = lambda s: a0 + a1 * s + a2 * s**2 + a3 * s**3  # noqa: E731
        disc = (2 * a2) ** 2 - 4 * (3 * a3) * a1
        sq = np.sqrt(np.clip(disc, 0, None))
        with np.errstate(divide="ignore", invalid="ignore"):
            r1 = np.where(np.abs(a3) > 1e-15, (-2 * a2 + sq) / (6 * a3),
                          np.where(np.abs(a2) > 1e-15, -a1 / (2 * a2), 0.0))
            r2 = np.where(np.abs(a3) > 1e-15, (-2 * a2 - sq) / (6 * a3), r1)
        cands = [np.zeros_like(a1), h + 0 * a1]
        for r in (r1, r2):
            cands.append(np.where((disc >= 0) & (r > 0) & (r < h), r, 0.0))
        S = np.stack(cands)
        P = pos(S)
        imin, imax = np.argmin(P, axis=0), np.argmax(P, axis=0)
        pmin = np.take_along_axis(P, imin[None], 0)[0]
        pmax = np.take_along_axis(P, imax[None], 0)[0]
        return {"pmin": (pmin, t0 + np.take_along_axis(S, imin[None], 0)[0]),
                "pmax": (pmax, t0 + np.take_along_axis(S, imax[None], 0)[0]),
                "vabs": (vabs, v_t), "aabs": (aabs, a_t)}

    def sample(self, times) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions, velocities, accelerations), each (len(times), n), at absolute ``times`` (clamped to the
        span; at and beyond the ends: the end knot at rest in acceleration), vectorized."""
        ts = np.clip(np.asarray(times, dtype=float).reshape(-1), self.t[0], self.t[-1])
        h, a0, a1, a2, a3 = self.coefficients()
        k = np.clip(np.searchsorted(self.t, ts, side="right") - 1, 0, len(self.t) - 2)
        s = (ts - self.t[k])[:, None]
        a0, a1, a2, a3 = a0[k], a1[k], a2[k], a3[k]
        p = a0 + a1 * s + a2 * s**2 + a3 * s**3
        v = a1 + 2 * a2 * s + 3 * a3 * s**2
        a = 2 * a2 + 6 * a3 * s
        ends = (ts <= self.t[0]) | (ts >= self.t[-1])
        a[ends] = 0.0
        return p, v, a

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])


def limit_violation(traj: HermiteTrajectory, names, lower, upper, vmax, amax,
                    t_ref: float = 0.0) -> tuple[str, str] | None:
    """The first limit the whole interpolated curve breaks (velocity ``vmax``, acceleration ``amax``, position
    ``lower``/``upper`` [rad]), checked exactly per segment: ``(kind, sentence)`` with kind "velocity",
    "acceleration" or "position" and a sentence naming joint, value, limit and the time relative to ``t_ref``;
    None if it stays within them."""
    ex = traj.extremes()
    for key, lim, unit, word in (("vabs", vmax, "rad/s", "velocity"), ("aabs", amax, "rad/s^2", "acceleration")):
        val, tt = ex[key]
        bad = val > np.asarray(lim) * (1 + 1e-9) + 1e-12
        if np.any(bad):
            k, j = np.argwhere(bad)[0]
            return word, (f"{names[j]} {word} {val[k, j]:.4f} {unit} exceeds limit {lim[j]:.4f} {unit} at "
                          f"t={tt[k, j] - t_ref:.4f} s (relative)")
    for key, lim, word, out in (("pmin", lower, "below lower", lambda v, lo: v < lo - 1e-12),
                                ("pmax", upper, "above upper", lambda v, hi: v > hi + 1e-12)):
        val, tt = ex[key]
        bad = out(val, np.asarray(lim))
        if np.any(bad):
            k, j = np.argwhere(bad)[0]
            return "position", (f"{names[j]} position {val[k, j]:.6f} rad is {word} limit {lim[j]:.6f} rad at "
                                f"t={tt[k, j] - t_ref:.4f} s")
    return None


def to_message(traj: HermiteTrajectory, joint_names, start_ns: int = 0, stamp_ns: int = 0) -> JointTrajectory:
    """A ``JointTrajectory`` message of ``traj``: times relative to its first knot, starting at ``start_ns``."""
    return JointTrajectory(header=Header(stamp_ns=stamp_ns, frame_id=""), joint_names=list(joint_names),
                           start_ns=int(start_ns), times=traj.t - traj.t[0], positions=traj.p.copy(),
                           velocities=traj.v.copy())


def from_message(msg: JointTrajectory, t0: float = 0.0) -> HermiteTrajectory:
    """The trajectory of a message, knot times shifted by ``t0`` [s]; without velocities, monotone PCHIP ones at
    rest at both ends."""
    t = np.asarray(msg.times, float) + t0
    p = np.asarray(msg.positions, float)
    v = np.asarray(msg.velocities, float) if msg.velocities is not None else \
        pchip_velocities(t, p, np.zeros(p.shape[1]), np.zeros(p.shape[1]))
    return HermiteTrajectory(t, p, v)
