"""Segmentation of a recorded demonstration into functional and non-functional parts (paper IV.C).

A demonstration is a joint path sampled at ``times`` with the gripper's close (grasp) and open (release) events,
the TCP pose at the grasp and at the target (the inserted pose). Functional parts carry the task and are kept
exactly as demonstrated (the same float values, bit for bit): the grasp approach and retreat (the stretch around
the close event during which the TCP stays within ``grasp_radius`` of the grasp pose) and the alignment and
insertion (the stretch before the release during which the TCP stays within ``target_radius`` of the target),
plus the retreat after the release. Everything else (the reach to the grasp, the transport, a return) is
non-functional: free to change, between its demonstrated end points, which it shares with its neighbours.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.collision import HeldObject


@dataclass(frozen=True)
class SegmentParams:
    """Thresholds of the segmentation.

    grasp_radius: the grasp approach / retreat is where the TCP is within this distance [m] of the grasp pose
        around the close event.
    target_radius: the alignment / insertion is where the TCP is within this distance [m] of the target pose
        before the release event (and the release retreat after it).
    min_segment_samples: a non-functional part shorter than this many samples is merged into its functional
        neighbour (nothing to optimise).
    """

    grasp_radius: float = 0.06
    target_radius: float = 0.06
    min_segment_samples: int = 3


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


def _zone(d: np.ndarray, i: int, radius: float, direction: int, limit: int) -> int:
    """From sample ``i``, walk in ``direction`` (-1/+1) while the next sample's ``d`` <= radius, stopping at
    ``limit``; returns the last index inside."""
    j = i
    while j != limit and d[j + direction] <= radius:
        j += direction
    return j


def segment_demonstration(demo: Demonstration, tcp_positions: np.ndarray,
                          params: SegmentParams = SegmentParams()) -> list[Segment]:
    """Split ``demo`` into consecutive segments (neighbours share their boundary sample). ``tcp_positions``
    (N, 3) [m]: the TCP at each sample (forward kinematics of ``demo.q``)."""
    t = np.asarray(demo.times)
    n = len(t)
    i_close = int(np.searchsorted(t, demo.t_close))
    i_open = min(int(np.searchsorted(t, demo.t_open)), n - 1)
    dg = np.linalg.norm(tcp_positions - demo.T_base_grasp[:3, 3], axis=1)
    dt = np.linalg.norm(tcp_positions - demo.T_base_target[:3, 3], axis=1)
    if dg[i_close] > params.grasp_radius:
        raise ValueError(f"the TCP at the close event is {dg[i_close]:.3f} m from the grasp pose "
                         f"(> grasp_radius {params.grasp_radius} m)")
    if dt[i_open] > params.target_radius:
        raise ValueError(f"the TCP at the open event is {dt[i_open]:.3f} m from the target pose "
                         f"(> target_radius {params.target_radius} m)")
    a1 = _zone(dg, i_close, params.grasp_radius, -1, 0)
    b1 = _zone(dg, i_close, params.grasp_radius, +1, i_open)
    a2 = _zone(dt, i_open, params.target_radius, -1, b1)
    b2 = _zone(dt, i_open, params.target_radius, +1, n - 1)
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
