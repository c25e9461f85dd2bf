"""Synthetic sub-optimal demonstrations in the cell, for the benchmarks and tests.

One demonstration: from the home pose, reach over a detour to above a tray sample, descend, grasp (close event),
lift, transport over another detour to above a machine hole, descend into it (alignment with a little hesitation),
release (open event), lift. The TCP points down (the tool vertical, as in the paper's demonstrations; tilted a
little only where no vertical pose fits); the operator's hand adds smooth jitter (a few mm, a few degrees)
and hesitations (short back-and-forth pauses) to the non-functional parts, and the detour via points are drawn
from ``rng``. Joint positions come from IK along the TCP path (seeded with the previous sample); a demonstration
that collides with the cell is drawn again. Units: m, rad, s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nodes.planning.scene import PlanningScene
from nodes.planning.segment import Demonstration
from nodes.planning.tcp_shortcut import exp_so3
from schemas.geometry import inv_T, log_SO3, make_T, rot_y, rot_z
from sim.collision import HeldObject

R_DOWN = np.diag([1.0, -1.0, -1.0])  # tool pointing down


@dataclass(frozen=True)
class DemoParams:
    """Shape of the synthetic demonstrations.

    approach_height: pre-grasp / pre-insertion height above the grasp / target [m].
    detour_lift: (min, max) extra height of a detour via point [m]; detour_side: (min, max) sideways offset [m].
    jitter: std of the hand's smooth position jitter [m]; jitter_rot: of its yaw jitter [rad].
    hesitations: number of back-and-forth pauses per non-functional part; hesitation_size [m].
    step: TCP distance between samples [m]; speed: TCP speed for the time stamps [m/s].
    insert_depth: how far the sample's bottom goes below the disk top [m].
    tilts: tool tilts [rad] from vertical about the closing axis to try, in order (the sample is held at this
        angle to the tool axis and stays upright). The paper's demonstrations keep the tool roughly vertical
        while carrying the peg: vertical first, small tilts only where the vertical tool finds no pose.
    yaws: number of tool headings about the vertical to try at the tray and at the hole.
    opening_free / opening_grasp: gripper opening [m] before the grasp / on the sample.
    """

    approach_height: float = 0.05
    detour_lift: tuple[float, float] = (0.05, 0.18)
    detour_side: tuple[float, float] = (0.03, 0.12)
    jitter: float = 0.004
    jitter_rot: float = 0.03
    hesitations: int = 2
    hesitation_size: float = 0.02
    step: float = 0.005
    speed: float = 0.15
    insert_depth: float = 0.004
    tilts: tuple[float, ...] = (0.0, 0.15, 0.3)
    yaws: int = 16
    opening_free: float = 0.05
    opening_grasp: float = 0.0341


class DemoGenerator:
    """Draws demonstrations in ``scene`` (its cell); ``rng``: numpy Generator."""

    def __init__(self, scene: PlanningScene, params: DemoParams = DemoParams()):
        self.scene, self.params = scene, params
        self.cell = scene.cell
        self.home = np.array(self.cell.params.robot.home_q, dtype=float)

    def _grasp_pose(self, i: int, heading: float, tilt: float) -> np.ndarray:
        """TCP pose grasping sample ``i`` upright on the tray: the tool tilted by ``tilt`` about its closing axis,
        heading ``heading`` about the vertical, the pads' centre 12 mm below the sample top on its axis."""
        c = self.cell
        h = float(c.sample_heights[i])
        x, y = c.sample_xy[i]
        z = c.params.tray.plate_size[2] + h - min(0.012, h - 0.0165)
        return make_T(rot_z(heading) @ R_DOWN @ rot_y(tilt), (x, y, z))

    def _chain(self, poses: list, q0: np.ndarray, attach: tuple) -> np.ndarray | None:
        """IK through ``poses`` from ``q0`` (each seeded with the previous), all valid with ``attach``."""
        sc = self.scene
        sc.set_attachment(*attach)
        out, q = [], q0
        for T in poses:
            r = sc.kin.ik(T, q)
            if not r.success or not sc.valid(r.q):
                return None
            out.append(r.q)
            q = r.q
        return np.array(out)

    def _polyline(self, P: np.ndarray, rng, noisy: bool) -> np.ndarray:
        """Sample the TCP polyline ``P`` (k, 3) every ``step`` m, adding smooth jitter and hesitations if
        ``noisy``; the end points are kept exact."""
        p = self.params
        seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
        s = np.concatenate([[0], np.cumsum(seg)])
        n = max(2, int(np.ceil(s[-1] / p.step)) + 1)
        u = np.linspace(0, s[-1], n)
        out = np.stack([np.interp(u, s, P[:, k]) for k in range(3)], -1)
        if noisy and n > 8:
            noise = rng.normal(0, 1, (n, 3))
            kern = np.hanning(15)
            kern /= np.sqrt(np.sum(kern**2))
            noise = np.stack([np.convolve(noise[:, k], kern, "same") for k in range(3)], -1) * p.jitter
            env = np.sin(np.linspace(0, np.pi, n))[:, None]
            out = out + noise * env
            for _ in range(p.hesitations):
                k = int(rng.integers(n // 5, 4 * n // 5))
                d = rng.normal(0, 1, 3)
                d *= p.hesitation_size / np.linalg.norm(d)
                m = int(np.ceil(p.hesitation_size / p.step))
                back = out[k] + np.outer(np.concatenate([np.linspace(0, 1, m), np.linspace(1, 0, m)]), d)
                out = np.vstack([out[:k + 1], back, out[k + 1:]])
        return out

    def _part(self, T_from: np.ndarray, T_to: np.ndarray, q0: np.ndarray, rng, via: list,
              noisy: bool) -> np.ndarray | None:
        """Joint path along a TCP polyline from T_from through ``via`` to T_to, the orientation turning
        uniformly (axis-angle) from T_from's to T_to's, with jitter if ``noisy``."""
        P = np.vstack([T_from[:3, 3]] + via + [T_to[:3, 3]])
        X = self._polyline(P, rng, noisy)
        X[0], X[-1] = T_from[:3, 3], T_to[:3, 3]
        w = log_SO3(T_from[:3, :3].T @ T_to[:3, :3])
        u = np.linspace(0, 1, len(X))
        yaw = np.zeros(len(X))
        if noisy and len(X) > 8:
            k = np.hanning(21) / np.sqrt(np.sum(np.hanning(21) ** 2))
            yaw = np.convolve(rng.normal(0, 1, len(X)), k, "same") * self.params.jitter_rot * np.sin(np.pi * u)
        Q = [q0]
        for n in range(1, len(X)):
            R = T_from[:3, :3] @ exp_so3(w * u[n]) @ rot_z(yaw[n])
            r = self.scene.kin.ik(make_T(R, X[n]), Q[-1])
            if not r.success or np.max(np.abs(r.q - Q[-1])) > 0.2:
                return None
            Q.append(r.q)
        return np.array(Q)

    def _via(self, a: np.ndarray, b: np.ndarray, rng) -> list:
        p = self.params
        k = int(rng.integers(1, 3))
        out = []
        d = b - a
        side = np.cross(d, [0, 0, 1.0])
        side /= max(np.linalg.norm(side), 1e-9)
        for i in range(k):
            f = (i + 1) / (k + 1) + rng.uniform(-0.1, 0.1)
            v = a + f * d
            v[2] = max(a[2], b[2]) + rng.uniform(*p.detour_lift)
            v = v + side * rng.choice([-1, 1]) * rng.uniform(*p.detour_side)
            out.append(v)
        return out

    def generate(self, rng, sample: int | None = None, hole: int | None = None, tries: int = 20) -> Demonstration:
        """One collision-free demonstration (draws again, up to ``tries`` times, if one collides)."""
        for _ in range(tries):
            d = self._try(rng, sample, hole)
            if d is not None:
                return d
        raise RuntimeError(f"no collision-free demonstration in {tries} tries")

    def _try(self, rng, sample, hole) -> Demonstration | None:
        c, p, sc = self.cell, self.params, self.scene
        i = int(rng.integers(len(c.sample_heights))) if sample is None else sample
        name = c.sample_body_names[i]
        holes = list(range(len(c.hole_site_names))) if hole is None else [hole]
        rng.shuffle(holes)
        up = make_T(None, (0, 0, p.approach_height))
        free, holding = (p.opening_free, None), None
        found = None
        headings = np.linspace(-np.pi, np.pi, p.yaws, endpoint=False) + rng.uniform(0, 2 * np.pi / p.yaws)
        for tilt in p.tilts:
            for hd in headings:
                T_g = self._grasp_pose(i, hd, tilt)
                qg = self._chain([up @ T_g, T_g], self.home, free)
                if qg is None:
                    continue
                held = HeldObject(name, inv_T(T_g) @ sc.cm.T_base_object(name))
                holding = (p.opening_grasp, held)
                if self._chain([up @ T_g], qg[1], holding) is None:
                    continue
                h = float(c.sample_heights[i])
                for hi in holes:
                    T_hole = c.hole_poses()[hi]
                    pos = T_hole[:3, 3] + [0, 0, h / 2 - p.insert_depth]
                    for phi in headings:
                        T_t = make_T(rot_z(phi), pos) @ inv_T(held.T_tcp_object)
                        qt = self._chain([up @ T_t, make_T(None, (0, 0, 0.012)) @ T_t, T_t], qg[0], holding)
                        if qt is not None:
                            found = (T_g, qg, held, T_t, qt)
                            break
                    if found:
                        break
                if found:
                    break
            if found:
                break
        if found is None:
            return None
        T_g, qg, held, T_t, qt = found
        holding = (p.opening_grasp, held)
        T_tpre = up @ T_t
        T_pre = up @ T_g
        T_home = sc.kin.T_base_tcp(self.home)
        parts, events = [], {}
        q = self.home
        spec = [("reach", T_home, T_pre, True, free), ("approach", T_pre, T_g, False, free),
                ("lift", T_g, T_pre, False, holding), ("transport", T_pre, T_tpre, True, holding),
                ("insert", T_tpre, T_t, False, holding), ("retreat", T_t, T_tpre, False, free)]
        for kind, A, B, noisy, attach in spec:
            via = self._via(A[:3, 3], B[:3, 3], rng) if noisy else []
            if kind == "insert":
                # alignment hesitation: stop 12 mm above, wiggle, then go in
                mid = B[:3, 3] + [0, 0, 0.012]
                via = [mid, mid + np.r_[rng.normal(0, 0.002, 2), 0], mid]
            Q = self._part(A, B, q, rng, via, noisy)
            if Q is None:
                return None
            if kind != "retreat":  # after the release the sample is in the hole (not modelled in the scene)
                sc.set_attachment(*attach)
                if sc.first_invalid(sc.densify(Q, 0.01)) >= 0:
                    return None
            parts.append(Q if not parts else Q[1:])
            q = Q[-1]
            if kind == "approach":
                events["close"] = sum(len(x) for x in parts) - 1
            if kind == "insert":
                events["open"] = sum(len(x) for x in parts) - 1
        Qall = np.vstack(parts)
        ic, io = events["close"], events["open"]
        X = sc.tcp_positions(Qall)
        dt = np.maximum(np.linalg.norm(np.diff(X, axis=0), axis=1), 1e-4) / p.speed
        t = np.concatenate([[0], np.cumsum(dt)])
        t[ic + 1:] += 0.5  # the gripper closes
        t[io + 1:] += 0.5  # and opens
        return Demonstration(times=t, q=Qall, t_close=float(t[ic]), t_open=float(t[io]), T_base_grasp=T_g,
                             T_base_target=T_t, held=held, opening_free=p.opening_free,
                             opening_grasp=p.opening_grasp)
