"""Global optimisation of a demonstration (paper IV.C): segment it, re-plan every non-functional part between its
demonstrated end points, keep the functional parts bit for bit, time-parameterise everything, re-check every
planned part at fine resolution (as it will be executed).

A functional part keeps its demonstrated samples (``q``, ``parts``: bit for bit); only its timing path is fitted:
a spline through a subset of those samples, smoothed over a few samples, within ``FitParams.tolerance`` of the
demonstration both ways on the tool's points (`nodes.planning.timing.fit_path`), timed by toppra at
``functional_speed``. Timing the raw samples instead lets their tremor's curvature bind the acceleration limit
(minutes for a teleoperated grasp approach); the time-optimal profile of the geometry also drops the
demonstration's hesitations (dwell, hovering). The executed curve is re-checked against the cell: a contact is
accepted only where the demonstration itself makes one within the tolerance (a held sample touching its holder or
the disk as demonstrated); elsewhere the demonstrated samples there are kept raw and the part fitted again, then at
half the tolerance, and failing that the part is timed through its raw samples (``info["fit_failed"]`` says why;
`time_functional`)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from nodes.planning.plan import PlannerParams, plan_between
from nodes.planning.scene import PlanningScene
from nodes.planning.segment import Demonstration, Segment, SegmentParams, assemble, segment_demonstration
from nodes.planning.tcp_shortcut import TcpShortcutParams, tcp_shortcut
from nodes.planning.timing import (FitParams, TimedPath, TimingParams, concatenate, fit_path, time_parameterize,
                                   time_parameterize_fitted)


@dataclass(frozen=True)
class OptimizeParams:
    """functional_speed: fraction of the joint limits for the functional parts (grasp, insertion) [0..1].
    transport_velocity_headroom / transport_acceleration_headroom: fractions of the velocity / acceleration
    limits the transport is timed with, leaving the local replanner room to bend its tail at speed [0..1].
    gripper_dwell_s: standing still at a gripper event [s]. keep_if_not_shorter: keep a demonstrated part whose
    re-planned TCP path would not be shorter. tcp_shortcut: straighten the planned parts in the TCP's space
    (`nodes.planning.tcp_shortcut`; None: off). keep_demonstration_on_failure: when the planner finds no path
    in its budget, keep the demonstrated part (if it passes the re-check; counted in ``planner_failures``).
    functional_fit: how the functional parts' timing path is fitted to their samples (see the module docstring;
    None: toppra through the raw samples, as before the fit existed)."""

    functional_speed: float = 0.2
    transport_velocity_headroom: float = 0.85
    transport_acceleration_headroom: float = 0.7
    gripper_dwell_s: float = 0.5
    keep_if_not_shorter: bool = True
    tcp_shortcut: TcpShortcutParams | None = TcpShortcutParams()
    keep_demonstration_on_failure: bool = True
    functional_fit: FitParams | None = FitParams()


@dataclass
class OptimizedDemonstration:
    """success / reason; q (M, 6) [rad]: the joint path with the non-functional parts replaced; segments and, per
    segment, the path used; trajectory: the time-parameterised whole (rest at every segment boundary);
    demo_tcp_length / tcp_length [m] (Table I's measure); planning_time_s [s]; checks; planner_failures: parts
    where the planner found nothing and the demonstration was kept; per-segment info."""

    success: bool
    reason: str = ""
    q: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    segments: list[Segment] = field(default_factory=list)
    parts: list[np.ndarray] = field(default_factory=list)
    timed: list[TimedPath] = field(default_factory=list)
    trajectory: TimedPath | None = None
    demo_tcp_length: float = 0.0
    tcp_length: float = 0.0
    planning_time_s: float = 0.0
    checks: int = 0
    planner_failures: int = 0
    info: list[dict] = field(default_factory=list)

    @property
    def exec_time_s(self) -> float:
        return self.trajectory.duration if self.trajectory is not None else float("nan")


def _attach(scene: PlanningScene, demo: Demonstration, seg: Segment) -> None:
    if seg.holding:
        scene.set_attachment(demo.opening_grasp, demo.held)
    else:
        scene.set_attachment(demo.opening_free, None)


def optimize_demonstration(scene: PlanningScene, demo: Demonstration, planner: PlannerParams = PlannerParams(),
                           segmentation: SegmentParams = SegmentParams(), timing: TimingParams = TimingParams(),
                           params: OptimizeParams = OptimizeParams(), seed: int = 0) -> OptimizedDemonstration:
    """The demonstration with its non-functional parts re-planned by ``planner`` (seeded), or a failure with the
    reason (nothing is returned that failed the fine re-check)."""
    t0 = time.perf_counter()
    out = OptimizedDemonstration(False)
    X = scene.tcp_positions(demo.q)
    segs = segment_demonstration(demo, X, segmentation)
    out.segments = segs
    out.demo_tcp_length = float(np.sum(np.linalg.norm(np.diff(X, axis=0), axis=1)))
    repl: dict[int, np.ndarray] = {}
    vmax, amax = scene.cell.joint_velocity_limit, scene.cell.joint_acceleration_limit
    timed, parts = [], []
    for k, s in enumerate(segs):
        seg_q = demo.q[s.start:s.end + 1]
        info = {"kind": s.kind, "functional": s.functional, "samples": len(seg_q)}
        if s.functional:
            path = seg_q
            _attach(scene, demo, s)
            tp, fit_info = time_functional(scene, seg_q, vmax * params.functional_speed,
                                           amax * params.functional_speed, timing, params.functional_fit)
            info.update(fit_info, demo_duration_s=float(demo.times[s.end] - demo.times[s.start]),
                        duration_s=tp.duration)
        else:
            _attach(scene, demo, s)
            demo_len = scene.tcp_length(seg_q)
            res = plan_between(scene, seg_q[0], seg_q[-1], planner, seed=seed * 1000 + k, extra_states=seg_q)
            out.checks += res.checks
            info.update(planner=res.planner, planning_time_s=res.planning_time_s, checks=res.checks,
                        demo_tcp_length=demo_len)
            if not res.success:
                # the planner found nothing in its budget: the demonstrated part, if it passes the re-check, is
                # still a valid path (it was executed), shortened in the TCP's space where possible
                ok, why = scene.check_path(seg_q) if params.keep_demonstration_on_failure else (False, "")
                if not ok:
                    out.reason = f"segment {k} ({s.kind}): {res.reason}" + (f"; the demonstrated part fails "
                                                                            f"the re-check: {why}" if why else "")
                    out.info.append(info)
                    out.planning_time_s = time.perf_counter() - t0
                    return out
                info["planner_failed"] = res.reason
                res.path = seg_q
                out.planner_failures += 1
            path = res.path
            if params.tcp_shortcut is not None:
                path, sc_info = tcp_shortcut(scene, path, np.random.default_rng(seed * 1000 + k), params.tcp_shortcut)
                res.tcp_length = scene.tcp_length(path)
                info["tcp_shortcuts"] = sc_info["accepted"]
            if params.keep_if_not_shorter and res.tcp_length >= demo_len:
                path = seg_q
                info["kept_demonstration"] = True
            info["tcp_length"] = min(res.tcp_length, demo_len) if params.keep_if_not_shorter else res.tcp_length
            tr = s.kind == "transport"
            vel = vmax * (params.transport_velocity_headroom if tr else 1.0)
            acc = amax * (params.transport_acceleration_headroom if tr else 1.0)
            try:
                tp = time_parameterize(path, vel, acc, timing)
            except ValueError as exc:
                out.reason = f"segment {k} ({s.kind}): {exc}"
                return out
            ok, why = scene.check_path(tp.positions)  # as executed: the spline through the knots
            if not ok:
                out.reason = f"segment {k} ({s.kind}): the time-parameterised path failed the re-check: {why}"
                out.info.append(info)
                return out
            if path is not seg_q:
                repl[k] = path
        parts.append(path)
        timed.append(tp)
        out.info.append(info)
    dwell = [params.gripper_dwell_s if segs[k].end in _event_indices(demo) else 0.0 for k in range(len(segs) - 1)]
    out.q = assemble(demo.q, segs, repl)
    out.parts = parts
    out.timed = timed
    out.trajectory = concatenate(timed, dwell)
    out.tcp_length = float(np.sum(np.linalg.norm(np.diff(scene.tcp_positions(out.q), axis=0), axis=1)))
    if repl:  # the planned parts' TCP length at the fine sampling (straight joint segments curve in Cartesian space)
        out.tcp_length = sum(scene.tcp_length(p) if k in repl else
                             float(np.sum(np.linalg.norm(np.diff(scene.tcp_positions(p), axis=0), axis=1)))
                             for k, p in enumerate(parts))
    out.success = True
    out.planning_time_s = time.perf_counter() - t0
    return out


def tool_points(scene: PlanningScene, Q: np.ndarray, lever: float = FitParams.tool_lever) -> np.ndarray:
    """Features (N, 9) [m] of the states ``Q`` (N, 6): the TCP and the points ``lever`` [m] along the TCP frame's x
    and y axes, stacked (the distance between two such rows bounds each point's, and the orientation's to about
    that distance / lever [rad])."""
    Q = np.atleast_2d(np.asarray(Q, dtype=float))
    T = np.array([scene.kin.T_base_tcp(q) for q in Q]).reshape(len(Q), 4, 4)
    p = T[:, :3, 3]
    return np.hstack([p, p + lever * T[:, :3, 0], p + lever * T[:, :3, 1]])


def _valid_exact(scene: PlanningScene, D: np.ndarray) -> np.ndarray:
    """`PlanningScene.valid_batch` as the fine re-check runs it (`PlanningScene.check_states`: no search clearance,
    the sphere filter only if ``recheck_filter``)."""
    on, fast = scene._clearance_on, scene.fast
    scene.planning_clearance(False)
    if not scene.params.recheck_filter:
        scene.fast = None
    try:
        return scene.valid_batch(D)
    finally:
        scene.planning_clearance(on)
        scene.fast = fast


def _new_contacts(scene: PlanningScene, seg_q: np.ndarray, tp: TimedPath, tolerance: float,
                  lever: float) -> tuple[np.ndarray, str]:
    """The states (M, 6) of `contacts_as_demonstrated` that fail it (M = 0: none), and why the first fails."""
    D = scene.densify_trajectory(tp.hermite())
    bad = ~_valid_exact(scene, D)
    if not bad.any():
        return D[:0], ""
    Dd = scene.densify(seg_q)
    demo_bad = ~_valid_exact(scene, Dd)
    new = np.ones(int(bad.sum()), dtype=bool)
    if demo_bad.any():
        from scipy.spatial import cKDTree

        F = tool_points(scene, Dd, lever)
        step = float(np.max(np.linalg.norm(np.diff(F, axis=0), axis=1))) if len(F) > 1 else 0.0
        d, _ = cKDTree(F[demo_bad]).query(tool_points(scene, D[bad], lever))
        new = d > tolerance + 0.5 * step
    if not new.any():
        return D[:0], ""
    idx = np.flatnonzero(bad)[new]
    return D[idx], scene.describe_invalid(D[idx[0]], f"state {idx[0]} of {len(D)} (fitted timing path, a contact "
                                                     f"the demonstration does not make)")


def contacts_as_demonstrated(scene: PlanningScene, seg_q: np.ndarray, tp: TimedPath, tolerance: float,
                             lever: float = FitParams.tool_lever) -> tuple[bool, str]:
    """Re-check the executed curve of ``tp`` (its Hermite knots, `PlanningScene.densify_trajectory`) exactly with
    the scene's current attachment: every invalid state must lie within ``tolerance`` [m] (on `tool_points`, plus
    half the demonstration's largest step between checked states) of a state where the demonstrated samples
    ``seg_q`` (densified) are invalid too. Returns (ok, why not)."""
    states, why = _new_contacts(scene, seg_q, tp, tolerance, lever)
    return len(states) == 0, why


def time_functional(scene: PlanningScene, seg_q: np.ndarray, vmax: np.ndarray, amax: np.ndarray,
                    timing: TimingParams = TimingParams(), fit: FitParams | None = FitParams(),
                    contact_rounds: int = 4) -> tuple[TimedPath, dict]:
    """The trajectory of the functional part ``seg_q`` (N, 6) [rad] under ``vmax`` / ``amax``: along its fitted
    timing path (`fit_path` on `tool_points`), re-checked by `contacts_as_demonstrated` with the scene's current
    attachment; where it makes a contact the demonstration does not, the demonstrated samples nearest it (and 3
    either side) become raw vertices and it is fitted again (up to ``contact_rounds`` times); then at half the
    tolerance; failing all that (or with ``fit`` None) through the raw samples. Returns (trajectory, info:
    fit_vertices, fit_deviation_m, fit_tolerance_m, fit_contact_rounds, or fit_failed)."""
    why = "fit off"
    if fit is None:
        return time_parameterize(seg_q, vmax, amax, timing), {"fit_failed": why}
    from scipy.spatial import cKDTree

    tree = None
    for tol in (fit.tolerance, 0.5 * fit.tolerance):
        p = replace(fit, tolerance=tol)
        keep = np.zeros(len(seg_q), dtype=bool)
        for k in range(contact_rounds + 1):
            try:
                fp = fit_path(seg_q, lambda Q: tool_points(scene, Q, p.tool_lever), p, keep_raw=keep)
                tp = time_parameterize_fitted(fp, vmax, amax, timing, p.knots_per_interval)
            except ValueError as exc:
                why = str(exc)
                break
            states, why = _new_contacts(scene, seg_q, tp, tol, p.tool_lever)
            if not len(states):
                return tp, {"fit_vertices": int(len(fp.indices)), "fit_deviation_m": fp.deviation,
                            "fit_tolerance_m": tol, "fit_contact_rounds": k}
            if tree is None:
                tree = cKDTree(tool_points(scene, seg_q, fit.tool_lever))
            _, j = tree.query(tool_points(scene, states, fit.tool_lever))
            near = np.clip(np.unique(j)[:, None] + np.arange(-3, 4)[None], 0, len(seg_q) - 1).ravel()
            if keep[near].all():
                break
            keep[near] = True
    return time_parameterize(seg_q, vmax, amax, timing), {"fit_failed": why}


def _event_indices(demo: Demonstration) -> set[int]:
    t = np.asarray(demo.times)
    return {int(np.searchsorted(t, demo.t_close)), min(int(np.searchsorted(t, demo.t_open)), len(t) - 1)}
