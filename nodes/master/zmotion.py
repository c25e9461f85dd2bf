"""The "Z" alignment motion at the hole and the insertion check (paper IV.D, last paragraph).

After the spliced tail has brought the sample above the estimated hole, the end effector traces a "Z" in the
estimated hole plane while the tracker follows the sample: the small lateral search compensates minor hole
estimation errors, and a light downward offset lets the sample drop into the hole when it passes over it.
Success is the sample detected within the hole's edges.

Everything here is in the hole frame ``hole`` (origin at the hole centre on the disk's top face, z along the hole
axis, out of the disk) and works on the object's *bottom centre* ``b``: the object frame is assumed at the sample
cylinder's centre with z along its axis, so ``b = p_obj - (h / 2) z_obj`` for a sample of height ``h``.
Units: m, s. Pure functions: no bus, no clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.kinematics import inv_T


@dataclass(frozen=True)
class ZMotionSpec:
    """The Z search, all in the hole frame.

    amplitude [m]: half-width of the Z (the bottom centre stays within +-amplitude in x and y).
    approach_height [m]: height of the bottom centre above the hole plane where the motion starts (the local
        replanner's goal). press_depth [m]: depth below the plane the bottom centre is commanded to during the
        lateral search (light downward compliance: over the disk top the adaptive gripper yields, over the hole the
        sample drops). descent_s [s]: straight descent at the centre, approach_height -> -press_depth.
        pattern_s [s]: the Z itself (centre -> (-a, a) -> (a, a) -> (-a, -a) -> (a, -a) -> centre), each stroke
        minimum-jerk, at rest at its corners. rate_hz [Hz]: knots per second. max_speed [m/s]: refuse a spec whose
        peak speed would exceed it."""

    amplitude: float = 0.003
    approach_height: float = 0.01
    press_depth: float = 0.0006
    descent_s: float = 2.0
    pattern_s: float = 6.0
    rate_hz: float = 25.0
    max_speed: float = 0.05

    def __post_init__(self):
        for k in ("amplitude", "approach_height", "descent_s", "pattern_s", "rate_hz", "max_speed"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"ZMotionSpec.{k} must be finite and > 0, got {v!r}")
        if not (np.isfinite(self.press_depth) and self.press_depth >= 0):
            raise ValueError(f"ZMotionSpec.press_depth must be finite and >= 0, got {self.press_depth!r}")


# corners of the Z in units of the amplitude (x, y)
_Z_CORNERS = np.array([[0.0, 0.0], [-1.0, 1.0], [1.0, 1.0], [-1.0, -1.0], [1.0, -1.0], [0.0, 0.0]])


def _min_jerk(tau: np.ndarray) -> np.ndarray:
    return tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)


@dataclass(frozen=True)
class ZMotion:
    """times (k,) s from the motion's start; bottom (k, 3) m: the object's bottom centre in the hole frame;
    T_hole_obj (k, 4, 4); T_base_tcp (k, 4, 4): the TCP poses that realise it for the measured grasp;
    contact_time_s: when the descent reaches the plane (the search starts after it)."""

    times: np.ndarray
    bottom: np.ndarray
    T_hole_obj: np.ndarray
    T_base_tcp: np.ndarray
    contact_time_s: float


def z_bottom_path(spec: ZMotionSpec) -> tuple[np.ndarray, np.ndarray]:
    """The bottom-centre path of the Z in the hole frame: ``(times (k,), bottom (k, 3))``, knots at ``rate_hz``
    plus every corner; minimum-jerk per stroke (at rest at each corner)."""
    a, h, d = spec.amplitude, spec.approach_height, spec.press_depth
    corners = _Z_CORNERS * a
    lengths = np.linalg.norm(np.diff(corners, axis=0), axis=1)
    stroke_s = spec.pattern_s * lengths / lengths.sum()
    # descent: straight down at the centre; peak speed of a minimum-jerk stroke is 1.875 L / T
    peaks = np.r_[1.875 * (h + d) / spec.descent_s, 1.875 * lengths / stroke_s]
    if peaks.max() > spec.max_speed:
        raise ValueError(f"Z motion: peak speed {peaks.max():.4f} m/s exceeds max_speed {spec.max_speed} m/s "
                         f"(lengthen descent_s / pattern_s or reduce amplitude)")
    segs_t, segs_p = [np.zeros(1)], [np.array([[0.0, 0.0, h]])]
    t0 = 0.0
    starts = [np.array([0.0, 0.0, h])] + [np.r_[c, -d] for c in corners[:-1]]
    ends = [np.array([0.0, 0.0, -d])] + [np.r_[c, -d] for c in corners[1:]]
    durs = np.r_[spec.descent_s, stroke_s]
    for p0, p1, T in zip(starts, ends, durs):
        n = max(2, int(np.ceil(T * spec.rate_hz)))
        tau = np.linspace(0.0, 1.0, n + 1)[1:]
        segs_t.append(t0 + tau * T)
        segs_p.append(p0 + _min_jerk(tau)[:, None] * (p1 - p0))
        t0 += T
    return np.concatenate(segs_t), np.vstack(segs_p)


def up_axis(R_hole_obj: np.ndarray) -> np.ndarray:
    """The sample's axis (the object frame's z, either way: a cylinder's frame may point along the tool, i.e.
    down) turned to point out of the hole (non-negative z in the hole frame)."""
    z = np.asarray(R_hole_obj, float)[:, 2]
    return z if z[2] >= 0 else -z


def z_motion(spec: ZMotionSpec, T_base_hole: np.ndarray, R_hole_obj: np.ndarray, T_tcp_obj: np.ndarray,
             sample_height: float) -> ZMotion:
    """The Z at the hole ``T_base_hole`` for an object held at ``T_tcp_obj`` (the tracker's in-hand pose) with
    orientation ``R_hole_obj`` (3x3) relative to the hole, of height ``sample_height`` [m]."""
    times, bottom = z_bottom_path(spec)
    R = np.asarray(R_hole_obj, float)
    centre = bottom + up_axis(R) * (sample_height / 2.0)  # object origin = bottom centre + h/2 up its axis
    k = len(times)
    T_hole_obj = np.tile(np.eye(4), (k, 1, 1))
    T_hole_obj[:, :3, :3] = R
    T_hole_obj[:, :3, 3] = centre
    T_base_tcp = np.asarray(T_base_hole, float) @ T_hole_obj @ inv_T(np.asarray(T_tcp_obj, float))
    contact = float(times[int(np.argmax(bottom[:, 2] <= 0.0))])
    return ZMotion(times, bottom, T_hole_obj, T_base_tcp, contact)


def approach_pose(spec: ZMotionSpec, T_base_hole: np.ndarray, R_hole_obj: np.ndarray, T_tcp_obj: np.ndarray,
                  sample_height: float) -> np.ndarray:
    """The TCP pose where the Z starts (bottom centre ``approach_height`` above the hole centre): the local
    replanner's final goal, corrected by the measured grasp."""
    T_hole_obj = np.eye(4)
    T_hole_obj[:3, :3] = R_hole_obj
    T_hole_obj[:3, 3] = np.array([0.0, 0.0, spec.approach_height]) + up_axis(R_hole_obj) * sample_height / 2
    return np.asarray(T_base_hole, float) @ T_hole_obj @ inv_T(np.asarray(T_tcp_obj, float))


def straight_line(T_start: np.ndarray, T_end: np.ndarray, speed: float, rate_hz: float,
                  angular_speed: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A straight TCP move from ``T_start`` to ``T_end`` (4x4, base): ``(times (k,) s, T (k, 4, 4))`` from rest to
    rest, minimum-jerk in time, the orientation slerped; peak speeds ``speed`` m/s and ``angular_speed`` rad/s,
    knots at ``rate_hz``. ``times[0] = 0`` and ``T[0] = T_start``."""
    from scipy.spatial.transform import Rotation, Slerp

    T0, T1 = np.asarray(T_start, float), np.asarray(T_end, float)
    dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    rots = Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]]))
    ang = float((rots[0].inv() * rots[1]).magnitude())
    dur = max(1.875 * dist / speed, 1.875 * ang / angular_speed, 2.0 / rate_hz)
    n = max(2, int(np.ceil(dur * rate_hz)))
    tau = np.linspace(0.0, 1.0, n + 1)
    s = _min_jerk(tau)
    T = np.tile(np.eye(4), (n + 1, 1, 1))
    T[:, :3, 3] = T0[:3, 3] + s[:, None] * (T1[:3, 3] - T0[:3, 3])
    T[:, :3, :3] = Slerp([0.0, 1.0], rots)(s).as_matrix()
    T[0], T[-1] = T0, T1
    return tau * dur, T


@dataclass(frozen=True)
class InsertionCheck:
    """inside: the sample is within the hole's edges; lateral [m]: bottom centre off the hole axis; depth [m]:
    bottom centre below the hole plane (> 0: below); tolerance [m]: the lateral bound used; text: why."""

    inside: bool
    lateral: float
    depth: float
    tolerance: float
    text: str


def check_insertion(T_base_obj: np.ndarray, T_base_hole: np.ndarray, hole_radius: float, sample_radius: float,
                    sample_height: float, lateral_margin: float = 0.0005, min_depth: float = 0.002,
                    search_radius: float = 0.0) -> InsertionCheck:
    """Is the sample (object pose ``T_base_obj`` from the tracker) within the edges of the hole ``T_base_hole``?

    Inside when its bottom centre is at least ``min_depth`` [m] below the hole plane (it cannot be, but in a hole)
    and less than ``hole_radius - sample_radius + lateral_margin + search_radius`` [m] off the estimated hole axis:
    the clearance, widened by the tracker's accuracy and by how far the Z search reaches from the estimate (the
    hole found may lie that far from where it was estimated: the search compensates exactly that error)."""
    T_hole_obj = inv_T(np.asarray(T_base_hole, float)) @ np.asarray(T_base_obj, float)
    b = T_hole_obj[:3, 3] - up_axis(T_hole_obj[:3, :3]) * (sample_height / 2.0)
    lateral = float(np.hypot(b[0], b[1]))
    depth = float(-b[2])
    tol = float(hole_radius - sample_radius + lateral_margin + search_radius)
    if lateral >= tol:
        return InsertionCheck(False, lateral, depth, tol, f"sample {lateral * 1e3:.2f} mm off the hole axis "
                                                          f"(>= {tol * 1e3:.2f} mm)")
    if depth < min_depth:
        return InsertionCheck(False, lateral, depth, tol, f"sample bottom {depth * 1e3:.2f} mm below the hole plane "
                                                          f"(< {min_depth * 1e3:.2f} mm): not in the hole")
    return InsertionCheck(True, lateral, depth, tol, f"sample in the hole: {lateral * 1e3:.2f} mm off axis, "
                                                     f"{depth * 1e3:.2f} mm deep")


def released_in_hole(points_base: np.ndarray, T_base_hole: np.ndarray, hole_radius: float, sample_radius: float,
                     sample_height: float, margin: float = 0.0005, min_points: int = 30,
                     above: float = 0.002, below_top: float = 0.003, face_margin: float = 0.003) -> InsertionCheck:
    """Is the released sample in the hole, from the camera's points (base frame) around the estimated hole?

    The points above the hole plane (by more than ``above`` [m]) within ``hole_radius + 5 mm`` of the hole axis
    are the sample standing out of the hole (the disk top is the plane itself). Inside when there are at least
    ``min_points`` of them, their top (the 95th percentile of their height) is at least ``below_top`` [m] lower
    than a sample of ``sample_height`` resting on the disk top would stand (it went into the hole), and the
    centroid of its top face (the points within 2 mm of the top) is within the clearance ``hole_radius -
    sample_radius + margin`` [m] of the axis, widened by ``face_margin`` [m]: seen obliquely, part of the face
    hides behind its near rim and the stereo drops its edge pixels, so the centroid of what is seen drifts
    towards the camera by up to a few mm (a sample sunk into the disk is in a hole anyway: the bound tells this
    hole from its neighbours, 80 mm away). ``depth`` in the result: how far the sample sank in [m]."""
    T_hole_base = inv_T(np.asarray(T_base_hole, float))
    P = np.asarray(points_base, float) @ T_hole_base[:3, :3].T + T_hole_base[:3, 3]
    r = np.hypot(P[:, 0], P[:, 1])
    near = P[(r < hole_radius + 0.005) & (P[:, 2] > above)]
    tol = float(hole_radius - sample_radius + margin + face_margin)
    if len(near) < min_points:
        return InsertionCheck(False, float("nan"), float("nan"), tol,
                              f"{len(near)} points of a sample above the hole (< {min_points}): nothing seen there")
    top = float(np.percentile(near[:, 2], 95))
    face = near[near[:, 2] > top - 0.002]
    lateral = float(np.hypot(*face[:, :2].mean(axis=0)))
    depth = float(sample_height - top)
    if depth < below_top:
        return InsertionCheck(False, lateral, depth, tol, f"sample top {top * 1e3:.1f} mm above the disk: it stands "
                                                          f"on the disk, not in the hole")
    if lateral >= tol:
        return InsertionCheck(False, lateral, depth, tol, f"sample top face {lateral * 1e3:.2f} mm off the hole axis "
                                                          f"(>= {tol * 1e3:.2f} mm)")
    return InsertionCheck(True, lateral, depth, tol, f"released sample in the hole: {depth * 1e3:.1f} mm in, top "
                                                     f"face {lateral * 1e3:.2f} mm off axis ({len(face)} points)")
