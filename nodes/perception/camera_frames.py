"""Pairing the depth camera's ``points`` and ``pose`` messages of one frame (same stamp) for the perception nodes.

The camera publishes a frame's streams one after the other with the same stamp; a node's inputs are handled on one
thread in publish order, but on separate streams, so either may come first. `FramePairer` keeps the last few of
each and hands back (points, T_base_optical, stamp_ns) once both halves of a stamp are in.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np


class FramePairer:
    """Pairs PointCloud and PoseStamped messages by stamp (keeps ``depth`` of each, oldest dropped)."""

    def __init__(self, depth: int = 4):
        self.depth = depth
        self.points: OrderedDict[int, np.ndarray] = OrderedDict()
        self.poses: OrderedDict[int, np.ndarray] = OrderedDict()

    def _put(self, d: OrderedDict, stamp: int, value) -> None:
        d[stamp] = value
        while len(d) > self.depth:
            d.popitem(last=False)

    def add_points(self, msg):
        """A pbd.PointCloud (d435_optical); returns the frame if its pose is in."""
        s = msg.header.stamp_ns
        self._put(self.points, s, msg.points)
        return self._take(s)

    def add_pose(self, msg):
        """A pbd.PoseStamped (T_base_d435_optical); returns the frame if its points are in."""
        s = msg.header.stamp_ns
        self._put(self.poses, s, msg.pose.matrix())
        return self._take(s)

    def _take(self, s: int):
        if s in self.points and s in self.poses:
            return self.points.pop(s), self.poses.pop(s), s
        return None
