"""MJCF generation for the cell: the UR5 from example-robot-data's URDF, the gripper, the D435 mount, the table,
the tray with samples and the Rana-3 replica. `sim.cell.build_cell` is the only intended caller.

Geometry notes (all lengths in m, angles in rad, quaternions (w, x, y, z)):

* Robot links use the URDF's collision ``.stl`` meshes for both rendering and contact (MuJoCo cannot load the
  ``.dae`` visuals). MuJoCo collides with each mesh's convex hull and renders the mesh itself.
* The carrier disk is tiled exactly (no gaps) by convex prisms so that MuJoCo's convex collision sees holes:
  every hole lives in an annular-sector "cell" of the disk; the cell minus the hole is cut into
  ``hole_segments`` wedges around the hole centre, each wedge bounded by one edge of the regular polygon
  circumscribed about the hole circle (so every inner face is tangent to the 15.1 mm circle), two rays from the
  hole centre and the cell boundary. A convex hub prism fills the centre and convex quads the rim. Each wedge's
  convex hull stays outside the hole (all its vertices lie beyond the tangent line), and any hull overshoot lies
  inside the hub, so the union is exactly the disk minus the polygonal holes.
* Collision bits: robot (contype 1, conaffinity 1|2|4), environment (2, 1|4), samples (4, 1|2|4), so the static
  environment never tests against itself.
"""

from __future__ import annotations

import sys
import sysconfig
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
import numpy as np

from schemas.geometry import make_T, quat_wxyz_from_R, rot_y, rot_z, rpy_to_R

UR5_URDF_RELATIVE = Path("example-robot-data/robots/ur_description/urdf/ur5_robot.urdf")
ARM_LINKS = ("base_link", "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link",
             "wrist_3_link")
FLANGE_LINK = "tool0"


def find_ur5_urdf() -> Path:
    """Locate the UR5 URDF that the installed ``example-robot-data`` (cmeel wheel) ships.

    Searched in order: the ``example_robot_data`` module's own getter if importable, then
    ``<site-packages>/cmeel.prefix/share`` for every site-packages directory of this interpreter, then
    ``<prefix>/share`` for ``sys.prefix`` and ``sys.base_prefix``.
    """
    rel = "ur_description/urdf/ur5_robot.urdf"
    try:  # the conda/ROS distribution of example-robot-data ships a python module that knows its path
        from example_robot_data.robots_loader import getModelPath  # type: ignore[import-not-found]

        base = Path(getModelPath(rel))
        for p in (base / rel, base / "robots" / rel):
            if p.is_file():
                return p
    except Exception:  # noqa: BLE001 - module absent (cmeel wheel) or unexpected layout: search the prefixes
        pass
    roots: list[Path] = []
    for key in ("purelib", "platlib"):
        roots.append(Path(sysconfig.get_paths()[key]) / "cmeel.prefix" / "share")
    for entry in sys.path:
        if entry.endswith("site-packages"):
            roots.append(Path(entry) / "cmeel.prefix" / "share")
    for prefix in (sys.prefix, sys.base_prefix):
        roots.append(Path(prefix) / "share")
    for root in roots:
        p = root / UR5_URDF_RELATIVE
        if p.is_file():
            return p
    raise FileNotFoundError(
        f"ur5_robot.urdf not found under any of {[str(r) for r in roots]}; install example-robot-data")


@dataclass(frozen=True)
class UrdfJoint:
    """One revolute URDF joint: origin (xyz [m], rpy [rad]) in the parent link, axis in the child link, limits."""

    name: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    axis: tuple[float, float, float]
    lower: float
    upper: float
    velocity: float
    effort: float


@dataclass(frozen=True)
class UrdfLink:
    """One URDF link: mass [kg], COM [m], inertia about the COM in link axes [kg m^2] (3x3), collision mesh."""

    name: str
    mass: float
    com: tuple[float, float, float]
    inertia: np.ndarray
    mesh: Path | None


@dataclass(frozen=True)
class UrdfRobot:
    """The parts of the UR5 URDF the cell needs: chain joints (base to wrist 3), links, and ``T_wrist3_flange``."""

    path: Path
    joints: tuple[UrdfJoint, ...]
    links: dict
    T_wrist3_flange: np.ndarray


def _floats(s: str | None, n: int = 3) -> tuple[float, ...]:
    if s is None:
        return (0.0,) * n
    return tuple(float(v) for v in s.split())


def parse_ur5_urdf(path: Path) -> UrdfRobot:
    """Parse the chain base_link -> wrist_3_link -> tool0 of the UR5 URDF at ``path``."""
    root = ET.parse(path).getroot()
    share = path.parents[4]  # .../share containing example-robot-data/
    links = {}
    for link in root.findall("link"):
        name = link.get("name")
        inert = link.find("inertial")
        mass, com, I = 0.0, (0.0, 0.0, 0.0), np.zeros((3, 3))
        if inert is not None:
            mass = float(inert.find("mass").get("value"))
            o = inert.find("origin")
            com = _floats(o.get("xyz") if o is not None else None)
            rpy = _floats(o.get("rpy") if o is not None else None)
            a = inert.find("inertia").attrib
            I0 = np.array([[float(a["ixx"]), float(a["ixy"]), float(a["ixz"])],
                           [float(a["ixy"]), float(a["iyy"]), float(a["iyz"])],
                           [float(a["ixz"]), float(a["iyz"]), float(a["izz"])]])
            R = rpy_to_R(rpy)
            I = R @ I0 @ R.T
        mesh = None
        col = link.find("collision/geometry/mesh")
        if col is not None:
            fn = col.get("filename")
            fn = fn.replace("package://", "")
            mesh = share / fn
        links[name] = UrdfLink(name, mass, com, I, mesh)
    joints = {}
    for j in root.findall("joint"):
        o = j.find("origin")
        lim = j.find("limit")
        ax = j.find("axis")
        joints[j.get("name")] = (j, o, lim, ax)
    chain: list[UrdfJoint] = []
    T_wrist3_flange = None
    for name, (j, o, lim, ax) in joints.items():
        parent, child = j.find("parent").get("link"), j.find("child").get("link")
        if j.get("type") == "revolute" and parent in ARM_LINKS:
            chain.append(UrdfJoint(name, parent, child, _floats(o.get("xyz")), _floats(o.get("rpy")),
                                   _floats(ax.get("xyz")), float(lim.get("lower")), float(lim.get("upper")),
                                   float(lim.get("velocity")), float(lim.get("effort"))))
        if child == FLANGE_LINK:
            T_wrist3_flange = make_T(rpy_to_R(_floats(o.get("rpy"))), _floats(o.get("xyz")))
    order = {n: i for i, n in enumerate(ARM_LINKS)}
    chain.sort(key=lambda jj: order[jj.parent])
    if len(chain) != 6 or T_wrist3_flange is None:
        raise RuntimeError(f"unexpected UR5 URDF structure in {path}")
    return UrdfRobot(path, tuple(chain), links, T_wrist3_flange)


# ---------------------------------------------------------------------------------------------------------------
# carrier disk tiling
# ---------------------------------------------------------------------------------------------------------------


def _ray_polygon_exit(origin: np.ndarray, direction: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """First intersection (nearest positive t) of a ray with the closed polygon ``poly`` (k, 2)."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    e = b - a
    # solve origin + t d = a + s e
    den = direction[0] * (-e[:, 1]) - direction[1] * (-e[:, 0])
    rhs = a - origin
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (rhs[:, 0] * (-e[:, 1]) - rhs[:, 1] * (-e[:, 0])) / den
        s = (direction[0] * rhs[:, 1] - direction[1] * rhs[:, 0]) / den
    ok = (np.abs(den) > 1e-15) & (t > 1e-12) & (s >= -1e-12) & (s <= 1 + 1e-12)
    return origin + np.min(t[ok]) * direction


@dataclass(frozen=True)
class DiskTiling:
    """Convex prism cross-sections (2-D polygons [m]) of the carrier disk, in the frames named below.

    wedges: ``hole_segments`` polygons in the *hole* frame (origin at the hole centre, x radially outward from the
    disk centre), identical for every hole. hub: one polygon in the disk frame. rim: one quad in the disk frame,
    repeated ``n_holes * stations`` times by rotation ``rim_angles`` [rad]. hole_angles: angular positions of the
    holes on the ring [rad] in the disk frame.
    """

    wedges: tuple[np.ndarray, ...]
    hub: np.ndarray
    rim: np.ndarray
    rim_angles: np.ndarray
    hole_angles: np.ndarray


def carrier_disk_tiling(disk_radius: float, ring_radius: float, n_holes: int, hole_radius: float,
                        hole_segments: int, cell_margin: float, stations: int) -> DiskTiling:
    """Cut the disk (radius ``disk_radius``) minus ``n_holes`` holes into convex polygons (see module docstring).

    The holes (radius ``hole_radius``, polygon of ``hole_segments`` tangent edges) sit on ``ring_radius`` at
    angles 2 pi k / n_holes. Each hole's cell spans radii ``ring_radius -/+ (hole_radius + cell_margin)`` and one
    sector of the disk; arcs are polylines with ``stations`` segments per sector.
    """
    a = hole_radius + cell_margin
    rho_in, rho_out = ring_radius - a, ring_radius + a
    half = np.pi / n_holes
    if rho_in <= 0 or rho_out >= disk_radius:
        raise ValueError("holes do not fit between hub and rim: check ring_radius, hole_radius, cell_margin")
    if ring_radius * np.sin(half) <= hole_radius / np.cos(np.pi / hole_segments) + 1e-4:
        raise ValueError("neighbouring holes overlap: too many holes for the ring radius")
    if rho_in / ring_radius > np.cos(half):
        raise ValueError("hub too large: the cell is not star-shaped about the hole centre")
    phis = np.linspace(-half, half, stations + 1)
    inner = np.stack([rho_in * np.cos(phis), rho_in * np.sin(phis)], axis=1)
    outer = np.stack([rho_out * np.cos(phis), rho_out * np.sin(phis)], axis=1)
    cell = np.concatenate([inner, outer[::-1]], axis=0) - np.array([ring_radius, 0.0])  # hole frame, CCW
    # polygon circumscribed about the hole circle: vertices at angle theta_k, radius r / cos(pi / M)
    M = hole_segments
    theta = -np.pi + 2 * np.pi * np.arange(M + 1) / M
    r_v = hole_radius / np.cos(np.pi / M)
    cell_ang = np.arctan2(cell[:, 1], cell[:, 0])
    wedges = []
    for k in range(M):
        t0, t1 = theta[k], theta[k + 1]
        d0 = np.array([np.cos(t0), np.sin(t0)])
        d1 = np.array([np.cos(t1), np.sin(t1)])
        pts = [r_v * d0, r_v * d1, _ray_polygon_exit(np.zeros(2), d1, cell)]
        rel = np.mod(cell_ang - t0, 2 * np.pi)
        inside = (rel > 1e-9) & (rel < (t1 - t0) - 1e-9)
        idx = np.nonzero(inside)[0]
        idx = idx[np.argsort(-rel[idx])]  # from t1 back towards t0 keeps the polygon ordered
        pts.extend(cell[i] for i in idx)
        pts.append(_ray_polygon_exit(np.zeros(2), d0, cell))
        poly = np.array(pts)
        keep = np.ones(len(poly), dtype=bool)
        for i in range(1, len(poly)):
            if np.linalg.norm(poly[i] - poly[i - 1]) < 1e-7:
                keep[i] = False
        wedges.append(poly[keep])
    all_phis = (np.arange(n_holes * stations) * (2 * half / stations)) - half
    hub = np.stack([rho_in * np.cos(all_phis), rho_in * np.sin(all_phis)], axis=1)
    dphi = 2 * half / stations
    rim = np.array([[rho_out, 0.0], [disk_radius, 0.0],
                    [disk_radius * np.cos(dphi), disk_radius * np.sin(dphi)],
                    [rho_out * np.cos(dphi), rho_out * np.sin(dphi)]])
    return DiskTiling(tuple(wedges), hub, rim, all_phis, 2 * np.pi * np.arange(n_holes) / n_holes)


# ---------------------------------------------------------------------------------------------------------------
# XML
# ---------------------------------------------------------------------------------------------------------------


def _f(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def _q(R: np.ndarray) -> str:
    return _f(quat_wxyz_from_R(R))


def _prism_vertices(poly: np.ndarray, z0: float, z1: float) -> str:
    """Vertices of a prism over the 2-D polygon between heights z0 and z1 (MuJoCo takes the convex hull)."""
    n = len(poly)
    v = np.concatenate([np.column_stack([poly, np.full(n, z0)]), np.column_stack([poly, np.full(n, z1)])])
    return _f(v)


def gripper_geometry(g) -> dict:
    """Derived gripper dimensions [m] from `GripperParams` ``g``: finger origin height and TCP height on z."""
    z_finger = g.adapter_length + g.housing_size[2]
    z_tcp = z_finger + g.finger_length - g.pad_height / 2.0
    return {"z_finger": z_finger, "z_tcp": z_tcp}


def camera_mount_frames(c) -> tuple[np.ndarray, np.ndarray]:
    """(``T_flange_housing``, ``T_flange_camera``) from `CameraMountParams` ``c``.

    The housing's long axis is along flange y; the optical axis is the flange z axis tilted by ``c.tilt`` about
    flange y towards the tool axis (the mount is at +x, so the axis tilts to -x). ``T_flange_camera`` is the
    MuJoCo camera frame (looks along its -z, +y up), placed on the housing's front face.
    """
    R_h = rot_y(-c.tilt)  # housing z axis -> optical direction (-sin t, 0, cos t)
    T_h = make_T(R_h, c.housing_center)
    z_opt = R_h[:, 2]
    x_opt = R_h[:, 1] if c.image_right_along_flange_y else -R_h[:, 1]
    y_opt = np.cross(z_opt, x_opt)
    R_cam = np.column_stack([x_opt, -y_opt, -z_opt])  # MuJoCo camera axes
    p_cam = np.asarray(c.housing_center) + z_opt * c.housing_size[2] / 2.0 + R_h @ np.asarray(c.lens_offset)
    return T_h, make_T(R_cam, p_cam)


def build_mjcf(params, urdf: UrdfRobot, sample_heights: np.ndarray, sample_xy: np.ndarray,
               disk_angle: float) -> str:
    """The cell's MJCF text from ``params`` (a sim.cell.CellParams). ``sample_heights`` [m] (n,), ``sample_xy``
    [m] (n, 2) sample centres in the base frame, ``disk_angle`` [rad] initial carrier disk angle (also the disk
    drive's initial set point)."""
    P = params
    rp, gp, cp, tp, trp, mp, ct = P.robot, P.gripper, P.camera, P.table, P.tray, P.machine, P.contact
    mesh_dir = urdf.links["base_link"].mesh.parent
    out: list[str] = []
    w = out.append
    w('<mujoco model="pbd_cell">')
    w(f'<compiler angle="radian" meshdir="{mesh_dir}" inertiafromgeom="auto" autolimits="true"/>')
    w(f'<option timestep="{P.timestep:.9g}" integrator="implicitfast" cone="pyramidal" gravity="0 0 -9.81" '
      f'noslip_iterations="{int(P.contact.noslip_iterations)}"/>')
    w(f'<size memory="{P.arena_memory_mb}M"/>')
    w('<visual><global offwidth="1280" offheight="720"/><quality shadowsize="2048"/>'
      '<map znear="0.01" zfar="20"/></visual>')
    w("<default>")
    w(f'<geom solref="{_f(ct.solref)}" solimp="{_f(ct.solimp)}" friction="{_f(ct.friction)}" margin="0"/>')
    w('<default class="robot"><geom contype="1" conaffinity="7" group="0" rgba="0.7 0.72 0.75 1"/></default>')
    w('<default class="env"><geom contype="2" conaffinity="5" group="0" rgba="0.55 0.55 0.58 1"/></default>')
    w('<default class="object"><geom contype="4" conaffinity="7" group="0" rgba="0.85 0.55 0.2 1"/></default>')
    w("</default>")

    # assets
    w("<asset>")
    w('<texture name="grid" type="2d" builtin="checker" width="256" height="256" rgb1="0.3 0.3 0.32" '
      'rgb2="0.25 0.25 0.27"/>')
    w('<material name="floor" texture="grid" texrepeat="4 4"/>')
    for name in ARM_LINKS:
        w(f'<mesh name="{name}" file="{urdf.links[name].mesh.name}"/>')
    tiling = carrier_disk_tiling(mp.disk_radius, mp.hole_ring_radius, mp.n_holes, mp.hole_diameter / 2.0,
                                 mp.hole_segments, mp.hole_cell_margin, mp.disk_stations_per_sector)
    t_d = mp.disk_thickness
    for k, poly in enumerate(tiling.wedges):
        w(f'<mesh name="disk_wedge_{k}" vertex="{_prism_vertices(poly, -t_d, 0.0)}"/>')
    w(f'<mesh name="disk_hub" vertex="{_prism_vertices(tiling.hub, -t_d, 0.0)}"/>')
    w(f'<mesh name="disk_rim" vertex="{_prism_vertices(tiling.rim, -t_d, 0.0)}"/>')
    w("</asset>")

    w("<worldbody>")
    w('<light name="top" pos="0.3 0 2.5" dir="0 0 -1" directional="true" diffuse="0.8 0.8 0.8"/>')
    # table: top surface at z = 0 (base frame), floor at -table height
    th = tp.height
    w(f'<geom name="floor" class="env" type="plane" pos="0 0 {-th:.9g}" size="3 3 0.05" material="floor"/>')
    w('<body name="table">')
    cx, cy = tp.center_xy
    sx, sy = tp.size_xy
    w(f'<geom name="table_top" class="env" type="box" pos="{cx:.9g} {cy:.9g} {-tp.thickness / 2:.9g}" '
      f'size="{sx / 2:.9g} {sy / 2:.9g} {tp.thickness / 2:.9g}" rgba="0.6 0.5 0.4 1"/>')
    leg_h = th - tp.thickness
    for i, (ux, uy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        lx = cx + ux * (sx / 2 - tp.leg_size)
        ly = cy + uy * (sy / 2 - tp.leg_size)
        w(f'<geom name="table_leg_{i}" class="env" type="box" pos="{lx:.9g} {ly:.9g} {-tp.thickness - leg_h / 2:.9g}" '
          f'size="{tp.leg_size / 2:.9g} {tp.leg_size / 2:.9g} {leg_h / 2:.9g}" rgba="0.5 0.4 0.3 1"/>')
    w("</body>")

    # robot
    depth = 0

    def open_body(name, pos, R, inertial_link=None, gravcomp=True):
        nonlocal depth
        attrs = f'name="{name}" pos="{_f(pos)}" quat="{_q(R)}"'
        if gravcomp:
            attrs += ' gravcomp="1"'
        w(f"<body {attrs}>")
        depth += 1
        if inertial_link is not None:
            L = urdf.links[inertial_link]
            I = L.inertia
            w(f'<inertial pos="{_f(L.com)}" mass="{L.mass:.9g}" fullinertia="{_f([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]])}"/>')

    def close_body():
        nonlocal depth
        w("</body>")
        depth -= 1

    open_body("base_link", (0, 0, 0), np.eye(3), "base_link", gravcomp=False)
    w('<geom name="base_link" class="robot" type="mesh" mesh="base_link"/>')
    for i, j in enumerate(urdf.joints):
        open_body(j.child, j.xyz, rpy_to_R(j.rpy), j.child)
        w(f'<joint name="{j.name}" type="hinge" axis="{_f(j.axis)}" range="{j.lower:.9g} {j.upper:.9g}" '
          f'armature="{rp.armature[i]:.9g}" damping="{rp.joint_damping[i]:.9g}"/>')
        w(f'<geom name="{j.child}" class="robot" type="mesh" mesh="{j.child}"/>')
    # flange (tool0) and gripper, rigidly on wrist_3_link
    T_wf = urdf.T_wrist3_flange
    open_body("flange", T_wf[:3, 3], T_wf[:3, :3])
    gh = gp.housing_size
    geo = gripper_geometry(gp)
    hz = gp.adapter_length + gh[2] / 2
    w(f'<inertial pos="0 0 {hz:.9g}" mass="{gp.housing_mass:.9g}" '
      f'diaginertia="{_f(np.array([gh[1] ** 2 + gh[2] ** 2, gh[0] ** 2 + gh[2] ** 2, gh[0] ** 2 + gh[1] ** 2]) * gp.housing_mass / 12)}"/>')
    w('<site name="flange" pos="0 0 0" size="0.004" group="4" rgba="1 0 0 1"/>')
    w(f'<site name="tcp" pos="0 0 {geo["z_tcp"]:.9g}" size="0.004" group="4" rgba="0 1 0 1"/>')
    w(f'<geom name="gripper_adapter" class="robot" type="cylinder" pos="0 0 {gp.adapter_length / 2:.9g}" '
      f'size="{gp.adapter_radius:.9g} {gp.adapter_length / 2:.9g}" rgba="0.2 0.2 0.22 1"/>')
    w(f'<geom name="gripper_housing" class="robot" type="box" pos="0 0 {hz:.9g}" '
      f'size="{_f(np.array(gh) / 2)}" rgba="0.15 0.15 0.17 1"/>')
    # camera bracket and housing (off-centre mount)
    T_h, T_c = camera_mount_frames(cp)
    bx0 = gh[0] / 2
    bx1 = cp.housing_center[0] - cp.housing_size[2] / 2
    w(f'<geom name="camera_bracket" class="robot" type="box" pos="{(bx0 + bx1) / 2:.9g} 0 {cp.housing_center[2]:.9g}" '
      f'size="{(bx1 - bx0) / 2 + 0.002:.9g} {cp.bracket_half_width:.9g} {cp.housing_size[0] / 4:.9g}" rgba="0.3 0.3 0.3 1"/>')
    w(f'<body name="{cp.housing_body}" pos="{_f(T_h[:3, 3])}" quat="{_q(T_h[:3, :3])}" gravcomp="1">')
    w(f'<inertial pos="0 0 0" mass="{cp.housing_mass:.9g}" diaginertia="2e-5 6e-5 6e-5"/>')
    # housing long side (90 mm) along housing y, depth (25 mm) along housing z (optical axis)
    w(f'<geom name="d435_housing" class="robot" type="box" '
      f'size="{cp.housing_size[1] / 2:.9g} {cp.housing_size[0] / 2:.9g} {cp.housing_size[2] / 2:.9g}" rgba="0.1 0.1 0.1 1"/>')
    w("</body>")
    w(f'<camera name="{cp.name}" pos="{_f(T_c[:3, 3])}" quat="{_q(T_c[:3, :3])}" fovy="{cp.fovy_deg:.9g}"/>')
    # fingers: slide along +y (left) / -y (right); body origin at the V apex line of the pad
    zf = geo["z_finger"]
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        q_open = gp.opening_range[1] / 2
        w(f'<body name="finger_{side}" pos="0 0 {zf:.9g}" gravcomp="1">')
        w(f'<inertial pos="0 {sgn * 0.01:.9g} {gp.finger_length / 2:.9g}" mass="{gp.finger_mass:.9g}" '
          f'diaginertia="2e-5 2e-5 5e-6"/>')
        w(f'<joint name="finger_{side}_joint" type="slide" axis="0 {sgn:.9g} 0" '
          f'range="{gp.opening_range[0] / 2:.9g} {q_open:.9g}" damping="{gp.finger_damping:.9g}" armature="0.01"/>')
        ft = gp.finger_thickness
        # finger plate, behind the pad's apex (outward side)
        w(f'<geom name="finger_{side}_plate" class="robot" type="box" '
          f'pos="0 {sgn * (ft / 2 + gp.pad_back_offset):.9g} {gp.finger_length / 2:.9g}" '
          f'size="{gp.finger_width / 2:.9g} {ft / 2:.9g} {gp.finger_length / 2:.9g}" rgba="0.25 0.25 0.28 1"/>')
        zp = gp.finger_length - gp.pad_height / 2
        w(f'<body name="pad_{side}" pos="0 0 {zp:.9g}" gravcomp="1">')
        w(f'<inertial pos="0 {sgn * 0.004:.9g} 0" mass="{gp.pad_mass:.9g}" diaginertia="3e-6 3e-6 3e-6"/>')
        w(f'<joint name="pad_{side}_joint" type="hinge" axis="1 0 0" range="{-gp.pad_compliance_range:.9g} '
          f'{gp.pad_compliance_range:.9g}" stiffness="{gp.pad_stiffness:.9g}" damping="{gp.pad_damping:.9g}" '
          f'armature="{gp.pad_armature:.9g}"/>')
        psi = gp.pad_half_angle
        L = gp.pad_face_length
        tpad = gp.pad_thickness
        for fi, fs in enumerate((1.0, -1.0)):
            # face direction from the apex towards the object (-sgn y) and out to +-x; outward normal
            u = np.array([fs * np.sin(psi), -sgn * np.cos(psi), 0.0])
            n = np.array([fs * np.cos(psi), sgn * np.sin(psi), 0.0])
            c = u * L / 2 + n * tpad / 2
            R = np.column_stack([u, n, np.cross(u, n)])
            w(f'<geom name="pad_{side}_{fi}" class="robot" type="box" pos="{_f(c)}" quat="{_q(R)}" '
              f'size="{L / 2:.9g} {tpad / 2:.9g} {gp.pad_height / 2:.9g}" friction="{_f(gp.pad_friction)}" '
              f'condim="4" rgba="0.1 0.45 0.8 1"/>')
        w("</body>")
        w("</body>")
    close_body()  # flange
    while depth > 0:
        close_body()

    # tray and samples
    tcx, tcy = trp.center_xy
    ps = trp.plate_size
    w(f'<body name="tray" pos="{tcx:.9g} {tcy:.9g} 0">')
    w(f'<geom name="tray_plate" class="env" type="box" pos="0 0 {ps[2] / 2:.9g}" size="{_f(np.array(ps) / 2)}" '
      f'rgba="0.2 0.35 0.25 1"/>')
    rh, rt = trp.rim_height, trp.rim_thickness
    for i, (px, py, hx, hy) in enumerate((
            (ps[0] / 2 - rt / 2, 0, rt / 2, ps[1] / 2), (-ps[0] / 2 + rt / 2, 0, rt / 2, ps[1] / 2),
            (0, ps[1] / 2 - rt / 2, ps[0] / 2, rt / 2), (0, -ps[1] / 2 + rt / 2, ps[0] / 2, rt / 2))):
        w(f'<geom name="tray_rim_{i}" class="env" type="box" pos="{px:.9g} {py:.9g} {ps[2] + rh / 2:.9g}" '
          f'size="{hx:.9g} {hy:.9g} {rh / 2:.9g}" rgba="0.2 0.35 0.25 1"/>')
    w("</body>")
    r_s = trp.sample_diameter / 2
    for i, (h, xy) in enumerate(zip(sample_heights, sample_xy)):
        w(f'<body name="sample_{i}" pos="{xy[0]:.9g} {xy[1]:.9g} {ps[2] + h / 2 + trp.sample_drop_gap:.9g}">')
        w(f'<freejoint name="sample_{i}_free"/>')
        w(f'<geom name="sample_{i}" class="object" type="cylinder" size="{r_s:.9g} {h / 2:.9g}" '
          f'density="{trp.sample_density:.9g}" condim="4"/>')
        w("</body>")

    # Rana-3 replica
    mx, my = mp.center_xy
    hs = mp.housing_size
    z_platen_top = hs[2] + mp.platen_thickness
    z_disk_top = z_platen_top + mp.disk_gap + mp.disk_thickness
    w(f'<body name="machine" pos="{mx:.9g} {my:.9g} 0">')
    w(f'<geom name="machine_housing" class="env" type="box" pos="0 0 {hs[2] / 2:.9g}" size="{_f(np.array(hs) / 2)}" '
      f'rgba="0.85 0.85 0.8 1"/>')
    w(f'<geom name="machine_platen" class="env" type="cylinder" pos="0 0 {hs[2] + mp.platen_thickness / 2:.9g}" '
      f'size="{mp.platen_radius:.9g} {mp.platen_thickness / 2:.9g}" rgba="0.4 0.4 0.45 1"/>')
    # splash guard: ring of boxes around the platen
    ng = mp.guard_segments
    r_g = mp.guard_radius
    gz0, gz1 = hs[2], z_disk_top + mp.guard_height_above_disk
    chord = 2 * (r_g + mp.guard_thickness) * np.tan(np.pi / ng)
    for k in range(ng):
        a = 2 * np.pi * k / ng
        c = np.array([(r_g + mp.guard_thickness / 2) * np.cos(a), (r_g + mp.guard_thickness / 2) * np.sin(a),
                      (gz0 + gz1) / 2])
        w(f'<geom name="machine_guard_{k}" class="env" type="box" pos="{_f(c)}" quat="{_q(rot_z(a))}" '
          f'size="{mp.guard_thickness / 2:.9g} {chord / 2:.9g} {(gz1 - gz0) / 2:.9g}" rgba="0.8 0.8 0.78 1"/>')
    # column behind the housing and the cantilevered head over the disk centre
    az0 = z_disk_top + mp.head_clearance
    at = mp.head_arm_thickness
    # the column reaches at least the arm's top face (a raised head never floats above its column)
    cs = (mp.column_size[0], mp.column_size[1], max(mp.column_size[2], az0 + at))
    col_x = hs[0] / 2 + cs[0] / 2 + mp.column_gap
    w(f'<geom name="machine_column" class="env" type="box" pos="{col_x:.9g} 0 {cs[2] / 2:.9g}" '
      f'size="{_f(np.array(cs) / 2)}" rgba="0.85 0.85 0.8 1"/>')
    arm_x0 = -mp.head_overhang
    arm_x1 = col_x + cs[0] / 2
    w(f'<geom name="machine_arm" class="env" type="box" pos="{(arm_x0 + arm_x1) / 2:.9g} 0 {az0 + at / 2:.9g}" '
      f'size="{(arm_x1 - arm_x0) / 2:.9g} {mp.head_arm_width / 2:.9g} {at / 2:.9g}" rgba="0.85 0.85 0.8 1"/>')
    w(f'<geom name="machine_motor" class="env" type="cylinder" pos="0 0 {az0 + at + mp.head_motor_height / 2:.9g}" '
      f'size="{mp.head_motor_radius:.9g} {mp.head_motor_height / 2:.9g}" rgba="0.3 0.3 0.35 1"/>')
    if not 0 < mp.spindle_length <= mp.head_clearance - 0.0005:
        raise ValueError(f"MachineParams.spindle_length must be in (0, head_clearance - 0.5 mm], "
                         f"got {mp.spindle_length} (head_clearance {mp.head_clearance})")
    sp_z0 = az0 - mp.spindle_length
    w(f'<geom name="machine_spindle" class="env" type="cylinder" pos="0 0 {(sp_z0 + az0) / 2:.9g}" '
      f'size="{mp.spindle_radius:.9g} {(az0 - sp_z0) / 2:.9g}" rgba="0.6 0.6 0.65 1"/>')
    w("</body>")
    # carrier disk: body origin at the centre of the disk's top face, hinge about z
    w(f'<body name="carrier_disk" pos="{mx:.9g} {my:.9g} {z_disk_top:.9g}">')
    m_d = mp.disk_mass
    w(f'<inertial pos="0 0 {-t_d / 2:.9g}" mass="{m_d:.9g}" '
      f'diaginertia="{m_d * mp.disk_radius ** 2 / 4:.9g} {m_d * mp.disk_radius ** 2 / 4:.9g} {m_d * mp.disk_radius ** 2 / 2:.9g}"/>')
    w(f'<joint name="disk_hinge" type="hinge" axis="0 0 1" damping="{mp.disk_damping:.9g}" armature="0.05" ref="0"/>')
    dcol = "0.75 0.7 0.6 1"
    w(f'<geom name="disk_hub" class="env" type="mesh" mesh="disk_hub" rgba="{dcol}"/>')
    for k, a in enumerate(tiling.rim_angles):
        w(f'<geom name="disk_rim_{k}" class="env" type="mesh" mesh="disk_rim" quat="{_q(rot_z(a))}" rgba="{dcol}"/>')
    for i, a in enumerate(tiling.hole_angles):
        R = rot_z(a)
        p = np.array([mp.hole_ring_radius * np.cos(a), mp.hole_ring_radius * np.sin(a), 0.0])
        w(f'<site name="hole_{i}" pos="{_f(p)}" quat="{_q(R)}" size="0.003" group="4" rgba="1 0 1 1"/>')
        for k in range(len(tiling.wedges)):
            w(f'<geom name="disk_hole_{i}_wall_{k}" class="env" type="mesh" mesh="disk_wedge_{k}" pos="{_f(p)}" '
              f'quat="{_q(R)}" rgba="{dcol}"/>')
    w("</body>")
    w("</worldbody>")

    w("<contact>")
    w('<exclude body1="carrier_disk" body2="machine"/>')
    for side in ("left", "right"):
        w(f'<exclude body1="pad_{side}" body2="flange"/>')
    w("</contact>")
    w("<equality>")
    w('<joint name="finger_coupling" joint1="finger_right_joint" joint2="finger_left_joint" polycoef="0 1 0 0 0" '
      'solref="0.004 1"/>')
    w("</equality>")
    w("<actuator>")
    for i, j in enumerate(urdf.joints):
        w(f'<position name="{j.name}" joint="{j.name}" kp="{rp.kp[i]:.9g}" kv="{rp.kv[i]:.9g}" ctrllimited="false" '
          f'forcerange="{-j.effort:.9g} {j.effort:.9g}"/>')
    w(f'<position name="gripper" joint="finger_left_joint" kp="{gp.kp:.9g}" kv="{gp.kv:.9g}" '
      f'ctrlrange="{gp.opening_range[0] / 2:.9g} {gp.opening_range[1] / 2:.9g}" '
      f'forcerange="{-gp.max_force:.9g} {gp.max_force:.9g}"/>')
    w(f'<position name="disk_drive" joint="disk_hinge" kp="{mp.drive_kp:.9g}" kv="{mp.drive_kv:.9g}" '
      f'ctrllimited="false"/>')
    w("</actuator>")
    # initial state (keyframe "initial"): arm at home, gripper open, samples on the tray, disk at its seeded angle
    qpos0 = list(rp.home_q) + [gp.opening_range[1] / 2, 0.0, gp.opening_range[1] / 2, 0.0]
    for h, xy in zip(sample_heights, sample_xy):
        qpos0 += [xy[0], xy[1], ps[2] + h / 2 + trp.sample_drop_gap, 1.0, 0.0, 0.0, 0.0]
    qpos0.append(disk_angle)
    ctrl0 = list(rp.home_q) + [gp.opening_range[1] / 2, disk_angle]
    w(f'<keyframe><key name="initial" qpos="{_f(qpos0)}" ctrl="{_f(ctrl0)}"/></keyframe>')
    w("</mujoco>")
    return "\n".join(out)
