"""Shortcutting in the TCP's space: the planners minimise a (weighted) joint-space length, but Table I measures the
TCP's path in metres, and a straight joint segment is a curve for the TCP. This pass replaces stretches of a
planned path by the straight TCP line between their ends (position linear, orientation along the shortest
rotation), followed by IK seeded with the previous state, when that is continuous, collision free and shorter for
the TCP. The path's end points stay bit for bit.

Two passes: a deterministic string pull (from the start, the farthest state of the path the straight TCP line
reaches validly, then on from there: around an obstacle's edge, such as the splash guard's rim, the path becomes a
few straight lines over the edge, where random pairs of states rarely hit the right ones), then ``attempts``
random shortcuts between pairs of states (``rng``) that smooth what is left.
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
    shortcut only if it shortens the TCP path by at least this much [m]; string_pull: run the string pull first;
    pull_fractions: from state i of n, the states it tries to reach after the last one, at these fractions of
    the rest of the path (then the next state: the path itself) [1]; pull_attempts: at most this many lines
    tried by the string pull (then the rest of the path is kept) [count]; tighten_rounds / tighten_fractions: passes
    over the pulled corners, and how far towards the line past a corner it is tried to move [1]."""

    attempts: int = 25
    step: float = 0.01
    max_joint_step: float = 0.1
    end_tolerance: float = 1e-3
    min_gain: float = 0.002
    string_pull: bool = True
    pull_fractions: tuple[float, ...] = (0.85, 0.7, 0.55, 0.4, 0.28, 0.18, 0.1, 0.05)
    pull_attempts: int = 60
    tighten_rounds: int = 2
    tighten_fractions: tuple[float, ...] = (1.0, 0.6, 0.35, 0.2, 0.1)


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


def _valid_line(scene: PlanningScene, q_a: np.ndarray, q_b: np.ndarray,
                params: TcpShortcutParams) -> tuple[np.ndarray, np.ndarray] | None:
    """(joint states, TCP positions) of the straight TCP line q_a -> q_b if it is continuous and collision free
    (with the search's clearance, then exactly at fine resolution), else None."""
    seg = straight_tcp_segment(scene, q_a, q_b, params)
    if seg is None:
        return None
    scene.planning_clearance(True)  # keep the search's clearance from the world (room for later deformation)
    try:
        clear = bool(np.all(scene.valid_batch(seg[1:-1]))) if len(seg) > 2 else True
    finally:
        scene.planning_clearance(False)
    if not clear or not scene.check_path(seg)[0]:
        return None
    return seg, scene.tcp_positions(seg)


def _pull_pieces(scene: PlanningScene, Q: np.ndarray, X: np.ndarray,
                 params: TcpShortcutParams) -> list[tuple[np.ndarray, np.ndarray, bool]]:
    """The string pull (see `string_pull`) as consecutive pieces (states, TCP positions, is a new straight line),
    each starting where the one before ends."""
    n = len(Q)
    pieces, i, tried = [], 0, 0
    while i < n - 1:
        if tried >= params.pull_attempts:
            pieces.append((Q[i:], X[i:], False))
            break
        rest = n - 1 - i
        cand = sorted({n - 1, *(i + int(round(f * rest)) for f in params.pull_fractions)}, reverse=True)
        got, j, line = None, i + 1, False
        for j in (c for c in cand if c > i + 1):
            if _tcp_len(X[i:j + 1]) - float(np.linalg.norm(X[j] - X[i])) < params.min_gain:
                got, line = (Q[i:j + 1], X[i:j + 1]), True  # already straight enough: the path itself
            else:
                got = _valid_line(scene, Q[i], Q[j], params)
                line = got is not None
                tried += 1
            if got is not None:
                break
        if got is None:  # no line from i: the path's own next step
            j = i + 1
            got = (Q[i:j + 1], X[i:j + 1])
        if not line and pieces and not pieces[-1][2]:  # own steps in a row: one piece
            pieces[-1] = (np.vstack([pieces[-1][0], got[0][1:]]), np.vstack([pieces[-1][1], got[1][1:]]), False)
        else:
            pieces.append((got[0], got[1], line))
        i = j
    return pieces


def _tighten(scene: PlanningScene, pieces: list, params: TcpShortcutParams) -> int:
    """Move each corner between two straight pieces towards the straight line between their far ends (by the
    ``tighten_fractions`` of the way, the largest that keeps both new lines valid and the path shorter), in place:
    a corner the string pull left at a state of the path, above an edge it clears, comes down onto it. Returns
    how many corners moved."""
    moved = 0
    for _ in range(params.tighten_rounds):
        for k in range(1, len(pieces)):
            (Qa, Xa, la), (Qb, Xb, lb) = pieces[k - 1], pieces[k]
            if not (la and lb):
                continue
            xa, xv, xb = Xa[0], Xb[0], Xb[-1]
            d = xb - xa
            u = float(np.clip(np.dot(xv - xa, d) / max(float(np.dot(d, d)), 1e-12), 0.0, 1.0))
            proj = xa + u * d
            old = _tcp_len(Xa) + _tcp_len(Xb)
            T = scene.kin.T_base_tcp(Qb[0])
            for f in params.tighten_fractions:
                T2 = T.copy()
                T2[:3, 3] = xv + f * (proj - xv)
                r = scene.kin.ik(T2, Qb[0], max_iterations=50)
                if not r.success or np.max(np.abs(r.q - Qb[0])) > 0.5:
                    continue
                l1 = _valid_line(scene, Qa[0], r.q, params)
                l2 = _valid_line(scene, r.q, Qb[-1], params) if l1 is not None else None
                if l2 is None or _tcp_len(l1[1]) + _tcp_len(l2[1]) > old - params.min_gain:
                    continue
                pieces[k - 1], pieces[k] = (l1[0], l1[1], True), (l2[0], l2[1], True)
                moved += 1
                break
    return moved


def string_pull(scene: PlanningScene, Q: np.ndarray, X: np.ndarray,
                params: TcpShortcutParams = TcpShortcutParams()) -> tuple[np.ndarray, np.ndarray, int]:
    """The densified path ``Q`` (n, 6) with TCP positions ``X`` pulled taut: from state i, the straight TCP line
    to the farthest of the tried states (the last, then ``pull_fractions`` of the rest) that is valid, else the
    path's own next step; then the corners between two lines tightened towards the line past them (`_tighten`);
    (states, TCP positions, lines used + corners moved). End points bit for bit."""
    pieces = _pull_pieces(scene, Q, X, params)
    lines = sum(1 for p in pieces if p[2] and len(p[0]) > 1)
    moved = _tighten(scene, pieces, params) if lines else 0
    Qp = np.vstack([pieces[0][0]] + [p[0][1:] for p in pieces[1:]])
    Xp = np.vstack([pieces[0][1]] + [p[1][1:] for p in pieces[1:]])
    Qp[0], Qp[-1] = Q[0], Q[-1]
    return Qp, Xp, lines + moved


def tcp_shortcut(scene: PlanningScene, path: np.ndarray, rng: np.random.Generator,
                 params: TcpShortcutParams = TcpShortcutParams()) -> tuple[np.ndarray, dict]:
    """``path`` (K, 6) with stretches replaced by straight TCP lines where valid and shorter; (path, info)."""
    Q = scene.densify(np.asarray(path, dtype=float), params.step)
    X = scene.tcp_positions(Q)
    info = {"accepted": 0, "tried": 0, "pulled": 0}
    if params.string_pull and len(Q) > 2:
        Qp, Xp, lines = string_pull(scene, Q, X, params)
        if lines and _tcp_len(Xp) < _tcp_len(X) - params.min_gain:
            Q, X = Qp, Xp
            info["pulled"] = lines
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
        got = _valid_line(scene, Q[i], Q[j], params)
        if got is None or _tcp_len(got[1]) > old - params.min_gain:
            continue
        seg, Xs = got
        Q = np.vstack([Q[:i], seg, Q[j + 1:]])
        X = np.vstack([X[:i], Xs, X[j + 1:]])
        info["accepted"] += 1
    Q[0], Q[-1] = path[0], path[-1]
    return Q, info
