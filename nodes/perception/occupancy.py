"""Obstacle map: voxel occupancy from gripper-filtered clouds, merged over views, for the planners' collision
check beside the known cell description.

Each view's points (base frame) are binned into cubic voxels of ``voxel_size``; a voxel counts as occupied once
``min_hits`` views have put a point in it (single noisy returns do not make obstacles). The map is a sparse set of
integer voxel keys with per-voxel hit counts (numpy only, vectorized); `centers()` gives the occupied voxels'
centres, which is what `pbd.OccupancyGrid` carries and a planner checks (a point-vs-robot-geometry distance test
or boxes of side voxel_size). No free-space carving: a voxel once seen stays (the cell's obstacles are static but
the disk and the samples; clear the map when they move, `clear()`).

Frames: ``base``. Units: m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class OccupancyParams:
    """voxel_size [m]; min_hits: views with a point in a voxel before it is occupied [1]; bounds: (min xyz, max
    xyz) of the mapped volume in base [m] (points outside are ignored); max_range: points farther than this from
    the camera are ignored [m] (the D435's error grows with z^2)."""

    voxel_size: float = 0.01
    min_hits: int = 2
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]] = ((-1.0, -1.0, -0.05), (1.2, 1.0, 1.2))
    max_range: float = 1.5

    def __post_init__(self) -> None:
        if not self.voxel_size > 0 or self.min_hits < 1:
            raise ValueError("OccupancyParams: voxel_size must be > 0 and min_hits >= 1")


class OccupancyMap:
    """Sparse voxel occupancy merged over views (see the module docstring)."""

    _BITS = 21  # per axis: 2^21 voxels of 1 cm = 21 km, far beyond any cell

    def __init__(self, params: OccupancyParams = OccupancyParams()):
        self.params = params
        self.lo = np.asarray(params.bounds[0], float)
        self.hi = np.asarray(params.bounds[1], float)
        self.keys = np.zeros(0, np.int64)
        self.hits = np.zeros(0, np.int64)
        self.views = 0

    def _key(self, idx: np.ndarray) -> np.ndarray:
        b = self._BITS
        return (idx[:, 0] << (2 * b)) | (idx[:, 1] << b) | idx[:, 2]

    def _unkey(self, k: np.ndarray) -> np.ndarray:
        b, m = self._BITS, (1 << self._BITS) - 1
        return np.column_stack([(k >> (2 * b)) & m, (k >> b) & m, k & m])

    def integrate(self, points_base: np.ndarray, camera_position=None) -> int:
        """Add one view's points (N, 3) in base; returns the number of distinct voxels it touched."""
        P = np.asarray(points_base, float)
        if P.ndim != 2 or P.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {P.shape}")
        ok = np.all(np.isfinite(P), axis=1) & np.all(P >= self.lo, axis=1) & np.all(P < self.hi, axis=1)
        if camera_position is not None:
            ok &= np.linalg.norm(P - np.asarray(camera_position, float), axis=1) <= self.params.max_range
        idx = np.floor((P[ok] - self.lo) / self.params.voxel_size).astype(np.int64)
        view_keys = np.unique(self._key(idx))
        allk = np.concatenate([self.keys, view_keys])
        allh = np.concatenate([self.hits, np.ones(len(view_keys), np.int64)])
        self.keys, inv = np.unique(allk, return_inverse=True)
        self.hits = np.bincount(inv, weights=allh).astype(np.int64)
        self.views += 1
        return len(view_keys)

    def occupied_keys(self) -> np.ndarray:
        return self.keys[self.hits >= self.params.min_hits]

    def centers(self) -> np.ndarray:
        """(M, 3) float32 centres [m] of the occupied voxels in base."""
        idx = self._unkey(self.occupied_keys())
        return (self.lo + (idx + 0.5) * self.params.voxel_size).astype(np.float32)

    def occupied(self, points_base: np.ndarray) -> np.ndarray:
        """For query points (K, 3) in base: whether their voxel is occupied (a planner's point check)."""
        P = np.asarray(points_base, float)
        inside = np.all(P >= self.lo, axis=1) & np.all(P < self.hi, axis=1)
        idx = np.floor((np.where(inside[:, None], P, self.lo) - self.lo) / self.params.voxel_size).astype(np.int64)
        occ = self.occupied_keys()
        k = self._key(idx)
        pos = np.clip(np.searchsorted(occ, k), 0, max(len(occ) - 1, 0))
        return inside & (len(occ) > 0) & (occ[pos] == k if len(occ) else False)

    def clear(self) -> None:
        self.keys = np.zeros(0, np.int64)
        self.hits = np.zeros(0, np.int64)
        self.views = 0
