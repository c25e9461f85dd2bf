"""Results of the perception algorithms as pbd messages (what the node shells publish)."""

from __future__ import annotations

import numpy as np

from nodes.perception.hole import HoleFusion, HoleResult
from nodes.perception.occupancy import OccupancyMap
from nodes.perception.tracker import TrackResult
from schemas import Header, HoleEstimate, ObjectPose, OccupancyGrid, Pose


def hole_estimate_msg(result: HoleResult, stamp_ns: int, fusion: HoleFusion | None = None) -> HoleEstimate:
    """pbd.HoleEstimate/2 in base: the fused estimate when `fusion` holds views, else the view's own."""
    cands = np.array([c.centroid_base for c in result.candidates], float).reshape(-1, 3)
    ratios = np.array([c.ratio for c in result.candidates], float)
    fused = fusion is not None and fusion.views > 0
    T = fusion.T_base_hole if fused else result.T_base_hole
    cov = fusion.covariance if fused else result.covariance
    views = fusion.views if fused else int(result.found)
    text = (result.detail or "found") if result.found else (
        f"no candidate ({result.reason}): {result.detail + '; ' if result.detail else ''}the demonstrated target stands")
    return HoleEstimate(header=Header(stamp_ns=int(stamp_ns), frame_id="base"), found=bool(result.found or fused),
                        pose=Pose.from_matrix(T), candidates=cands, area_ratios=ratios, inliers=int(result.n_inliers),
                        message=text, reason=result.reason, covariance=np.asarray(cov, float), views=int(views),
                        fused=bool(fused))


def object_pose_msg(result: TrackResult, stamp_ns: int, object_name: str) -> ObjectPose:
    """pbd.ObjectPose/2 in tcp."""
    T = np.eye(4) if result.T_tcp_object is None else result.T_tcp_object
    rmse = float(result.rmse) if np.isfinite(result.rmse) else 0.0
    return ObjectPose(header=Header(stamp_ns=int(stamp_ns), frame_id="tcp"), object=object_name,
                      pose=Pose.from_matrix(T), fitness=float(result.fitness), rmse=rmse, tracking=bool(result.ok),
                      mode=result.mode, points=int(result.n_points))


def occupancy_msg(m: OccupancyMap, stamp_ns: int) -> OccupancyGrid:
    """pbd.OccupancyGrid/1 in base."""
    occ = m.hits >= m.params.min_hits
    return OccupancyGrid(header=Header(stamp_ns=int(stamp_ns), frame_id="base"), voxel_size=m.params.voxel_size,
                         centers=m.centers(), hits=np.minimum(m.hits[occ], 65535).astype(np.uint16), views=m.views)
