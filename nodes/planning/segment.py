"""Segmentation of a recorded demonstration into functional and non-functional parts (paper IV.C).

A demonstration is a joint path sampled at ``times`` with the gripper's close (grasp) and open (release) events,
the TCP pose at the grasp and at the target (the inserted pose). Functional parts carry the task and are kept
exactly as demonstrated (the same float values, bit for bit): the grasp approach and retreat (the stretch around
the close event during which the TCP stays in the grasp's *approach region*) and the alignment and insertion (the
stretch before the release during which the TCP stays in the target's approach region), plus the retreat after the
release. Everything else (the reach to the grasp, the transport, a return) is non-functional: free to change,
between its demonstrated end points, which it shares with its neighbours.

An approach region is either a sphere of ``*_radius`` around the event's TCP position (the default, 60 mm) or, with
``*_height`` > 0, a cylinder along the approach axis through it (the base's vertical by default: the samples stand
upright on the tray and the holes' axes are vertical): within ``*_radius`` of that axis, from ``below`` under the
pose to ``*_height`` above it. The cylinder holds only what carries the task, the final descent onto the sample
or into the hole and the lift out along the same axis; the operator's hover, their corrective sub-movements off
the axis and their way in from the side lie outside it and are re-planned (the 60 mm sphere keeps them all as
demonstrated). It is not the default yet: a skill whose transport then ends just over the hole fails in the
master's execution (the wrist meets the machine's head in the align / verify moves, or the sample is released
beside the hole), which the master's legs after the transport must learn first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.collision import HeldObject


@dataclass(frozen=True)
class SegmentParams:
    """Thresholds of the segmentation (the approach regions, see the module's doc).

    grasp_radius: the grasp approach / retreat is where the TCP is within this distance [m] of the grasp's
        approach axis (through the TCP at the grasp, along ``approach_axis``) around the close event; with a
        ``grasp_height`` of 0, within this distance of the grasp pose (a sphere: the default, 60 mm).
    grasp_height: if > 0, the region is the cylinder up to this far [m] above the grasp along the axis (e.g.
        5 mm radius, 50 mm: the lift out of the tray; the operators' off-axis tries are then re-planned).
    target_radius / target_height: the same for the alignment / insertion before the release event (and the
        release retreat after it) around the target pose (a cylinder of e.g. 5 mm and 25 mm: 13 mm in the hole,
        12 mm over its mouth, re-plans the operators' hover and corrections over the hole; the master's
        execution does not yet cope with a transport that ends over the hole: see the module doc).
    below: how far [m] below the grasp / target pose along the axis a cylinder reaches.
    approach_axis: the approach direction in the base frame (away from the grasp / target; normalised) [1].
    min_segment_samples: a non-functional part shorter than this many samples is merged into its functional
        neighbour (nothing to optimise).
    """

    grasp_radius: float = 0.06
    grasp_height: float = 0.0
    target_radius: float = 0.06
    target_height: float = 0.0
    below: float = 0.01
    approach_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    min_segment_samples: int = 3

    def __post_init__(self):
        if not (self.grasp_radius > 0 and self.target_radius > 0 and self.grasp_height >= 0
                and self.target_height >= 0 and self.below >= 0):
            raise ValueError("segmentation radii must be > 0 m, heights and below >= 0 m")
        a = np.asarray(self.approach_axis, dtype=float)
        if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-9:
            raise ValueError(f"approach_axis must be a non-zero 3-vector, got {self.approach_axis}")
        if self.min_segment_samples < 1:
            raise ValueError("min_segment_samples must be >= 1")


def approach_region(P: np.ndarray, p0: np.ndarray, axis: np.ndarray, radius: float, height: float,
                    below: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For points ``P`` (N, 3) [m]: (inside (N,) bool, lateral distance to the axis through ``p0`` along the unit
    ``axis`` (N,) [m], height along it above ``p0`` (N,) [m]); inside: lateral <= radius, -below <= height <=
    height; a ``height`` of 0: the sphere of ``radius`` around ``p0`` instead."""
    d = np.asarray(P, dtype=float) - np.asarray(p0, dtype=float)
    h = d @ axis
    lat = np.linalg.norm(d - h[:, None] * axis, axis=1)
    if height <= 0:
        return np.linalg.norm(d, axis=1) <= radius, lat, h
    return (lat <= radius) & (h >= -below) & (h <= height), lat, h


@dataclass(frozen=True)
class Demonstration:
    """A recorded demonstration.

    times (N,) [s], q (N, 6) [rad]; t_close / t_open: the gripper's close (grasp) and open (release) events [s];
    T_base_grasp / T_base_target: TCP pose (4x4) at the grasp and at the target; held: the sample held between the
    events at its in-hand pose; opening_free / opening_grasp: the gripper opening [m] before the grasp and while
    holding (None: as the scene has it).
    """

    times: np.ndarray
    q: np.ndarray
    t_close: float
    t_open: float
    T_base_grasp: np.ndarray
    T_base_target: np.ndarray
    held: HeldObject | None = None
    opening_free: float | None = None
    opening_grasp: float | None = None

    def __post_init__(self):
        t, q = np.asarray(self.times), np.asarray(self.q)
        if q.ndim != 2 or q.shape[1] != 6 or t.shape != (len(q),) or len(q) < 2:
            raise ValueError(f"demonstration needs times (N,) and q (N, 6), got {t.shape} and {q.shape}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)):
            raise ValueError("demonstration times must be finite and strictly increasing, q finite")
        if not (t[0] <= self.t_close < self.t_open <= t[-1]):
            raise ValueError(f"need times[0] <= t_close < t_open <= times[-1], got {self.t_close}, {self.t_open}")


@dataclass(frozen=True)
class Segment:
    """Samples ``start`` .. ``end`` (inclusive) of the demonstration; ``kind`` names it; ``functional`` ones are
    kept as demonstrated; ``holding``: the sample is in the gripper."""

    kind: str
    start: int
    end: int
    functional: bool
    holding: bool


def _zone(inside: np.ndarray, i: int, direction: int, limit: int) -> int:
    """From sample ``i``, walk in ``direction`` (-1/+1) while the next sample is ``inside``, stopping at
    ``limit``; returns the last index inside."""
    if direction < 0:
        out = np.flatnonzero(~inside[limit:i])
        return limit if len(out) == 0 else limit + int(out[-1]) + 1
    out = np.flatnonzero(~inside[i + 1:limit + 1])
    return limit if len(out) == 0 else i + int(out[0])


def segment_demonstration(demo: Demonstration, tcp_positions: np.ndarray,
                          params: SegmentParams = SegmentParams()) -> list[Segment]:
    """Split ``demo`` into consecutive segments (neighbours share their boundary sample). ``tcp_positions``
    (N, 3) [m]: the TCP at each sample (forward kinematics of ``demo.q``)."""
    t = np.asarray(demo.times)
    n = len(t)
    i_close = int(np.searchsorted(t, demo.t_close))
    i_open = min(int(np.searchsorted(t, demo.t_open)), n - 1)
    P = np.asarray(tcp_positions, dtype=float)
    if P.shape != (n, 3):
        raise ValueError(f"tcp_positions must be ({n}, 3), got {P.shape}")
    axis = np.asarray(params.approach_axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    ing, latg, hg = approach_region(P, demo.T_base_grasp[:3, 3], axis, params.grasp_radius, params.grasp_height,
                                    params.below)
    int_, latt, ht = approach_region(P, demo.T_base_target[:3, 3], axis, params.target_radius,
                                     params.target_height, params.below)
    if not ing[i_close]:
        raise ValueError(f"the TCP at the close event is outside the grasp's approach region ({latg[i_close]:.4f} m "
                         f"off its axis, {hg[i_close]:.4f} m above it; grasp_radius {params.grasp_radius} m)")
    if not int_[i_open]:
        raise ValueError(f"the TCP at the open event is outside the target's approach region ({latt[i_open]:.4f} m "
                         f"off its axis, {ht[i_open]:.4f} m above it; target_radius {params.target_radius} m)")
    a1 = _zone(ing, i_close, -1, 0)
    b1 = _zone(ing, i_close, +1, i_open)
    a2 = _zone(int_, i_open, -1, b1)
    b2 = _zone(int_, i_open, +1, n - 1)
    m = params.min_segment_samples
    if a1 < m - 1:
        a1 = 0
    if a2 - b1 < m - 1:
        a2 = b1
    if n - 1 - b2 < m - 1:
        b2 = n - 1
    raw = [("reach", 0, a1, False, False), ("grasp_approach", a1, i_close, True, False),
           ("grasp_retreat", i_close, b1, True, True), ("transport", b1, a2, False, True),
           ("alignment_insertion", a2, i_open, True, True), ("release_retreat", i_open, b2, True, False),
           ("return", b2, n - 1, False, False)]
    return [Segment(k, s, e, f, h) for k, s, e, f, h in raw if e > s]


def assemble(demo_q: np.ndarray, segments: list[Segment], replacement: dict[int, np.ndarray]) -> np.ndarray:
    """The demonstration's joint path with segment ``k``'s samples replaced by ``replacement[k]`` (which must
    start and end at that segment's demonstrated end points); functional segments are copied unchanged."""
    parts = []
    for k, s in enumerate(segments):
        seg = replacement.get(k, demo_q[s.start:s.end + 1])
        if not (np.array_equal(seg[0], demo_q[s.start]) and np.array_equal(seg[-1], demo_q[s.end])):
            raise ValueError(f"replacement of segment {k} ({s.kind}) does not keep its end points")
        parts.append(seg if not parts else seg[1:])
    return np.vstack(parts)
