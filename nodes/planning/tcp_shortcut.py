"""Shortcutting in the TCP's space: the planners minimise a (weighted) joint-space length, but Table I measures the
TCP's path in metres, and a straight joint segment is a curve for the TCP. This pass replaces stretches of a
planned path by the straight TCP line between their ends (position linear, orientation along the shortest
rotation), followed by IK seeded with the previous state, when that is continuous, collision free and shorter for
the TCP. The path's end points stay bit for bit. Randomised (``rng``), bounded by ``attempts``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nodes.planning.scene import PlanningScene
from schemas.geometry import log_SO3, make_T


@dataclass(frozen=True)
class TcpShortcutParams:
    """attempts: shortcut attempts (the first is the whole path); step: TCP spacing of the straight line [m];
    max_joint_step: largest joint change [rad] between two IK states (else the IK jumped branches);
    end_tolerance: the IK chain must end within this of the stretch's end state [rad]; min_gain: accept a
    shortcut only if it shortens the TCP path by at least this much [m]."""

    attempts: int = 25
    step: float = 0.01
    max_joint_step: float = 0.1
    end_tolerance: float = 1e-3
    min_gain: float = 0.002


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` [rad] (Rodrigues; the inverse of ``log_SO3``)."""
    a = float(np.linalg.norm(w))
    if a < 1e-12:
        return np.eye(3)
    k = w / a
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def straight_tcp_segment(scene: PlanningScene, q_a: np.ndarray, q_b: np.ndarray,
                         params: TcpShortcutParams = TcpShortcutParams()) -> np.ndarray | None:
    """Joint states (n, 6) along the straight TCP line from FK(q_a) to FK(q_b), from exactly q_a to exactly q_b,
    or None (IK failed, jumped, or ended on another branch). Not collision checked."""
    kin = scene.kin
    Ta, Tb = kin.T_base_tcp(q_a), kin.T_base_tcp(q_b)
    d = float(np.linalg.norm(Tb[:3, 3] - Ta[:3, 3]))
    w = log_SO3(Ta[:3, :3].T @ Tb[:3, :3])
    n = max(2, int(np.ceil(max(d / params.step, np.linalg.norm(w) / (params.step * 10)))) + 1)
    out = [np.asarray(q_a, dtype=float)]
    for u in np.linspace(0, 1, n)[1:]:
        T = make_T(Ta[:3, :3] @ exp_so3(w * u), Ta[:3, 3] + u * (Tb[:3, 3] - Ta[:3, 3]))
        r = kin.ik(T, out[-1], max_iterations=50)
        if not r.success or np.max(np.abs(r.q - out[-1])) > params.max_joint_step:
            return None
        out.append(r.q)
    if np.max(np.abs(out[-1] - q_b)) > params.end_tolerance:
        return None
    out[-1] = np.asarray(q_b, dtype=float)
    return np.array(out)


def _tcp_len(P: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1)))


def tcp_shortcut(scene: PlanningScene, path: np.ndarray, rng: np.random.Generator,
                 params: TcpShortcutParams = TcpShortcutParams()) -> tuple[np.ndarray, dict]:
    """``path`` (K, 6) with stretches replaced by straight TCP lines where valid and shorter; (path, info)."""
    Q = scene.densify(np.asarray(path, dtype=float), params.step)
    X = scene.tcp_positions(Q)
    info = {"accepted": 0, "tried": 0}
    for k in range(params.attempts):
        n = len(Q)
        if n < 3:
            break
        if k == 0:
            i, j = 0, n - 1
        else:
            i, j = sorted(rng.choice(n, 2, replace=False))
            if j - i < 2:
                continue
        info["tried"] += 1
        old = _tcp_len(X[i:j + 1])
        if old - float(np.linalg.norm(X[j] - X[i])) < params.min_gain:
            continue
        seg = straight_tcp_segment(scene, Q[i], Q[j], params)
        if seg is None:
            continue
        Xs = scene.tcp_positions(seg)
        if _tcp_len(Xs) > old - params.min_gain:
            continue
        scene.planning_clearance(True)  # keep the search's clearance from the world (room for later deformation)
        clear = all(scene.valid(q, check_limits=False) for q in seg[1:-1])
        scene.planning_clearance(False)
        if not clear or not scene.check_path(seg)[0]:
            continue
        Q = np.vstack([Q[:i], seg, Q[j + 1:]])
        X = np.vstack([X[:i], Xs, X[j + 1:]])
        info["accepted"] += 1
    Q[0], Q[-1] = path[0], path[-1]
    return Q, info
