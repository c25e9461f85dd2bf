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
    grid = np.linspace(0, s[-1], max(params.min_gridpoints, int(s[-1] * params.gridpoints_per_rad)))
    return _toppra(spline, grid, path[0], path[-1], vmax, amax, params, v_start, sd0)


def _toppra(spline, grid: np.ndarray, first: np.ndarray, last: np.ndarray, vmax: np.ndarray, amax: np.ndarray,
            params: TimingParams, v_start: np.ndarray | None = None, sd0: float = 0.0) -> TimedPath:
    """toppra along ``spline`` on the grid ``grid`` (path parameters), ending exactly at ``first`` / ``last``,
    from speed ``sd0`` (velocity ``v_start``) to rest; the limits are tightened until the knots pass."""
    vs, as_ = params.velocity_scale, params.acceleration_scale
    why = ""
    for _ in range(params.tries):
        v, a = vmax * vs, amax * as_
        inst = talgo.TOPPRA(list(_constraints(tuple(map(float, v)), tuple(map(float, a)))), spline,
                            gridpoints=grid, parametrizer="ParametrizeConstAccel")
        traj = inst.compute_trajectory(sd0, 0.0)
        if traj is None:
            raise ValueError("toppra found no time parameterisation (start velocity infeasible on this path?)")
        T = traj.duration
        m = max(2, int(np.ceil(T / params.knot_dt)) + 1)
        t = np.linspace(0.0, T, m)
        P, V = traj(t), traj(t, 1)
        P[0], P[-1] = first, last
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


# ---------------------------------------------------------------- functional parts: a timing path fitted to the
# demonstration

@dataclass(frozen=True)
class FitParams:
    """How the timing path of a functional part is fitted to its demonstrated samples (`fit_path`).

    tolerance: [m] the fitted curve passes within this distance of every demonstrated sample, and every point
        of it lies within this distance of the demonstrated polyline, in feature space (the caller's features:
        `nodes.planning.optimize.tool_points`, the TCP and two points ``tool_lever`` along its axes, stacked; so
        each of those points keeps within it, and the tool's orientation within about tolerance / tool_lever
        [rad]). Tremor and jitter below it are smoothed away; hesitations (dwell, hovering) cost no time since
        toppra times the geometry, not the demonstration's clock; corrective motions larger than it are kept.
    tool_lever: [m] distance of the two orientation points from the TCP (see tolerance).
    smoothing: the spline's vertices are the samples smoothed by a Gaussian of this many samples (sigma; 0: the
        raw samples), so the sensor and hand noise between samples does not become curvature; wherever that
        leaves the tolerance the raw samples are used.
    check_step: the fitted curve is checked at samples whose features lie at most check_step * tolerance
        apart (a fraction, 0..1).
    max_rounds: refinement rounds (each inserts the worst demonstrated sample of every interval out of
        tolerance) before the fit gives up (`fit_path` raises ValueError).
    knots_per_interval: toppra grid points per interval between the fitted curve's vertices (besides the
        uniform ``TimingParams.gridpoints_per_rad`` grid), so its curvature is resolved where vertices are dense.
    """

    tolerance: float = 5e-4
    tool_lever: float = 0.05
    smoothing: float = 5.0
    check_step: float = 0.25
    max_rounds: int = 40
    knots_per_interval: int = 3

    def __post_init__(self):
        if not (self.tolerance > 0 and self.tool_lever > 0 and 0 < self.check_step <= 1 and self.smoothing >= 0
                and self.max_rounds >= 1 and self.knots_per_interval >= 1):
            raise ValueError(f"FitParams: need tolerance > 0 m, tool_lever > 0 m, 0 < check_step <= 1, smoothing >= 0 "
                             f"samples, max_rounds >= 1, knots_per_interval >= 1; got {self}")


@dataclass
class FittedPath:
    """A cubic spline (toppra's) by joint-space chord length ``s`` [rad] through ``vertices`` (K, 6) [rad]: the
    part's samples ``indices``, smoothed (`smooth_samples`; the first and last raw, bit for bit); ``deviation``
    [m]: the largest feature distance between the checked curve and the demonstrated polyline (both ways);
    ``rounds``: refinement rounds used."""

    spline: object
    s: np.ndarray
    indices: np.ndarray
    vertices: np.ndarray
    deviation: float
    rounds: int


def rdp(Y: np.ndarray, tolerance: float) -> np.ndarray:
    """Ramer-Douglas-Peucker decimation of the polyline ``Y`` (N, F): indices (sorted, first and last included)
    of the vertices kept so that every dropped point is within ``tolerance`` of the chord between the kept
    vertices around it (vectorised per chord)."""
    n = len(Y)
    keep = np.zeros(n, dtype=bool)
    keep[[0, n - 1]] = True
    stack = [(0, n - 1)]
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        P, A = Y[a + 1:b], Y[a]
        AB = Y[b] - A
        L2 = float(AB @ AB)
        t = np.clip((P - A) @ AB / L2, 0.0, 1.0) if L2 > 0 else np.zeros(len(P))
        d = np.linalg.norm(P - A - t[:, None] * AB, axis=1)
        i = int(np.argmax(d))
        if d[i] > tolerance:
            m = a + 1 + i
            keep[m] = True
            stack += [(a, m), (m, b)]
    return np.flatnonzero(keep)


def polyline_distance(Y: np.ndarray, Z: np.ndarray, tree=None) -> np.ndarray:
    """Distance (M,) of each point of ``Z`` (M, F) to the polyline ``Y`` (N, F), N >= 2: to the two segments
    around its nearest vertex (an upper bound of the true distance, exact but for rare folds)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(Y) if tree is None else tree
    _, j = tree.query(Z)
    best = np.full(len(Z), np.inf)
    for a in (np.clip(j - 1, 0, len(Y) - 2), np.clip(j, 0, len(Y) - 2)):
        A, AB = Y[a], Y[a + 1] - Y[a]
        L2 = np.einsum("ij,ij->i", AB, AB)
        t = np.clip(np.einsum("ij,ij->i", Z - A, AB) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(Z - A - t[:, None] * AB, axis=1))
    return best


def curve_deviation(Y: np.ndarray, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance (N,) of each demonstrated feature ``Y`` (N, F) to the nearest curve sample ``Z`` (M, F),
    distance (M,) of each curve sample to the demonstrated polyline): both upper bounds of the true distances
    (the first exceeds it by at most half the curve's sample spacing)."""
    from scipy.spatial import cKDTree

    d_demo, _ = cKDTree(Z).query(Y)
    return d_demo, polyline_distance(Y, Z)


def _sample_spline(s: np.ndarray, Y: np.ndarray, K: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Path parameters (M,) along a spline through the vertices ``K`` at ``s`` with at least 4 per interval and
    about ``step`` of feature chord (``Y[K]``) between them, and the interval each lies in."""
    chord = np.linalg.norm(np.diff(Y[K], axis=0), axis=1)
    n = np.maximum(4, np.ceil(chord / step).astype(int))
    seg = np.repeat(np.arange(len(n)), n)
    u = (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)) / n[seg]
    ss = np.concatenate([s[seg] + u * np.diff(s)[seg], s[-1:]])
    return ss, np.concatenate([seg, [len(n) - 1]])


def smooth_samples(Q: np.ndarray, sigma: float) -> np.ndarray:
    """``Q`` (N, 6) smoothed along the samples by a Gaussian of ``sigma`` samples, blended back to the raw samples
    over 3 sigma at both ends (the end points bit for bit); ``sigma`` <= 0: a copy."""
    Q = np.asarray(Q, dtype=float)
    if sigma <= 0 or len(Q) < 3:
        return Q.copy()
    from scipy.ndimage import gaussian_filter1d

    i = np.arange(len(Q), dtype=float)
    w = np.clip(np.minimum(i, len(Q) - 1 - i) / (3.0 * sigma), 0.0, 1.0)[:, None]
    out = Q + w * (gaussian_filter1d(Q, sigma, axis=0, mode="nearest") - Q)
    out[[0, -1]] = Q[[0, -1]]
    return out


def fit_path(Q: np.ndarray, features, params: FitParams = FitParams(), keep_raw: np.ndarray | None = None
             ) -> FittedPath:
    """A smooth timing path for the demonstrated samples ``Q`` (N, 6) [rad]: a cubic spline by joint-space chord
    length through a subset of the samples smoothed (`smooth_samples`, ``params.smoothing``; the first and last
    raw, bit for bit), within ``params.tolerance`` of the raw demonstration both ways in the space of
    ``features`` ((M, 6) -> (M, F) [m], e.g. the tool's points). Starts from a Ramer-Douglas-Peucker decimation at
    half the tolerance, then inserts, in every interval of the spline out of tolerance, the sample where the
    demonstration is farthest from it; where consecutive samples are still out of tolerance, the raw samples
    replace the smoothed ones around them (over a stretch doubled each time that is not enough). ``keep_raw``
    (N,) bool: samples that are vertices, raw, from the start. Raises ValueError after ``max_rounds``."""
    Q = np.atleast_2d(np.asarray(Q, dtype=float))
    Y = np.asarray(features(Q), dtype=float)
    C = smooth_samples(Q, params.smoothing)
    YC = np.asarray(features(C), dtype=float) if params.smoothing > 0 else Y.copy()
    raw = np.zeros(len(Q), dtype=bool) if params.smoothing > 0 else np.ones(len(Q), dtype=bool)
    K = np.arange(0)
    if keep_raw is not None and np.any(keep_raw):
        k = np.asarray(keep_raw, dtype=bool)
        C[k], YC[k], raw[k] = Q[k], Y[k], True
        K = np.flatnonzero(k)
    tol = params.tolerance
    K = np.union1d(rdp(YC, 0.5 * tol), K)
    width = np.full(len(Q), 3)
    for rounds in range(1, params.max_rounds + 1):
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C[K], axis=0), axis=1))])
        if np.any(np.diff(s) <= 0):  # the same configuration twice: keep the first
            K = K[np.concatenate([[True], np.diff(s) > 0])]
            continue
        spline = ta.SplineInterpolator(s, C[K], bc_type="not-a-knot" if len(K) >= 4 else "natural")
        ss, seg = _sample_spline(s, YC, K, params.check_step * tol)
        Z = np.asarray(features(spline(ss)), dtype=float)
        d_demo, d_curve = curve_deviation(Y, Z)
        worst = max(float(d_demo.max()), float(d_curve.max()))
        if worst <= tol:
            return FittedPath(spline, s, K, C[K], worst, rounds)
        bad = np.zeros(len(K) - 1, dtype=bool)
        seg_demo = np.clip(np.searchsorted(K, np.arange(len(Y)), side="right") - 1, 0, len(K) - 2)
        bad[seg_demo[d_demo > tol]] = True
        bad[seg[d_curve > tol]] = True
        # in every interval out of tolerance with samples inside: the inner sample farthest from the curve
        # (the middle one when only the curve is out); intervals of consecutive samples: raw samples there
        inner = np.ones(len(Y), dtype=bool)
        inner[K] = False
        cand = np.flatnonzero(inner & bad[seg_demo])
        order = cand[np.lexsort((-d_demo[cand], seg_demo[cand]))]
        first = order[np.r_[True, np.diff(seg_demo[order]) > 0]] if len(order) else order
        worst_in = np.full(len(K) - 1, -1)
        worst_in[seg_demo[first]] = first
        mid = (K[:-1] + K[1:]) // 2
        far = worst_in >= 0
        far[far] = d_demo[worst_in[far]] > tol
        add = list(np.where(far, worst_in, mid)[bad & (np.diff(K) >= 2)])
        for j in np.flatnonzero(bad & (np.diff(K) < 2)):  # the smoothing is too coarse here: raw samples
            a = K[j]
            while True:
                lo, hi = max(0, a - width[a]), min(len(Q), a + 2 + width[a])
                if not (raw[lo:hi].all() and np.isin(np.arange(lo, hi), K).all()):
                    break
                if lo == 0 and hi == len(Q):
                    raise ValueError(f"the spline through the demonstrated samples deviates {worst * 1e3:.3f} mm "
                                     f"(> {tol * 1e3:.3f} mm) between consecutive samples")
                width[a] *= 2
            C[lo:hi], YC[lo:hi], raw[lo:hi] = Q[lo:hi], Y[lo:hi], True
            add += list(range(lo, hi))
        K = np.union1d(K, add)
    raise ValueError(f"no timing path within {tol * 1e3:.3f} mm of the demonstration after {params.max_rounds} "
                     f"rounds ({len(K)} of {len(Q)} samples)")


def time_parameterize_fitted(fit: FittedPath, vmax: np.ndarray, amax: np.ndarray,
                             params: TimingParams = TimingParams(), knots_per_interval: int = 3) -> TimedPath:
    """Rest-to-rest time-optimal trajectory along the fitted spline ``fit`` under ``vmax`` [rad/s] and ``amax``
    [rad/s^2]: its first and last knots are the spline's end vertices (the demonstrated end points, bit for
    bit). The toppra grid is uniform (``gridpoints_per_rad``) plus ``knots_per_interval`` points in every
    interval between the spline's vertices."""
    s = fit.s
    k = max(1, int(knots_per_interval))
    inner = (s[:-1, None] + np.diff(s)[:, None] * (np.arange(k) / k)[None]).ravel()
    uniform = np.linspace(0, s[-1], max(params.min_gridpoints, int(s[-1] * params.gridpoints_per_rad)))
    grid = np.unique(np.concatenate([inner, uniform, s[-1:]]))
    return _toppra(fit.spline, grid, fit.vertices[0], fit.vertices[-1], vmax, amax, params)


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
