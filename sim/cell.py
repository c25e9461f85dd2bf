"""The one cell description (DESIGN.md rule 5): every parameter of the simulated cell, and `build_cell`.

The sim (`sim.robot.SimRobot`), the depth camera's renderer and the planners' collision model
(`sim.collision.CollisionModel`) are all built from the `Cell` returned by `build_cell(params, seed)`; each calls
`Cell.model()` for its own `mujoco.MjModel` and resets its `MjData` with `Cell.reset_data` (keyframe "initial").

Frames (see `sim.kinematics` for the conventions): the MuJoCo world frame *is* the robot base frame (URDF
``base_link``, on the table top, +z up, +x in front of the robot); the table top is the plane z = 0, the floor is at
z = -TableParams.height. Quaternions are (w, x, y, z). Transforms are ``T_<to>_<from>``.

Layout in the base frame (defaults): the Rana-3 replica stands in front-right of the robot (carrier disk centre at
``MachineParams.center_xy``), the sample tray front-left (``TrayParams.center_xy``). The machine's cantilevered
head (column behind the housing, arm over the disk centre, lifted to its loading position: spindle coupling
0.30 m above the disk) overhangs the disk: the robot's wrist works in the gap under it, the "heavily constrained"
space of the paper, where a vertical insertion into every hole is feasible (`sim.reach`).

Seeded quantities (``numpy.random.default_rng(seed)``, drawn in this order): the carrier disk stop angle, uniform in
[0, 2 pi) rad; the sample heights, uniform in ``TrayParams.sample_height_range``; the samples' xy jitter on the
tray, uniform in +-``TrayParams.position_jitter``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import mujoco
import numpy as np

from schemas.geometry import inv_T, make_T, rot_z


def mjcf_digest(xml: str) -> str:
    """Digest of an MJCF text, without the mesh folder: that is where this machine's installation keeps
    the (pinned) robot meshes, so a recording made in one checkout or on one machine still matches the
    description built in another."""
    import hashlib
    import re

    return hashlib.sha1(re.sub(r'meshdir="[^"]*"', 'meshdir=""', xml).encode()).hexdigest()[:12]
from sim.mjcf import build_mjcf, camera_mount_frames, find_ur5_urdf, gripper_geometry, parse_ur5_urdf

# ---------------------------------------------------------------------------------------------------------------
# parameters
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RobotParams:
    """The UR5 arm. Joint position/velocity/effort limits come from the URDF (``Cell.joint_*``); the rest is here.

    urdf_path: UR5 URDF; "" finds the one example-robot-data ships (`sim.mjcf.find_ur5_urdf`).
    home_q: initial joint positions [rad] (tool pointing down above the workspace).
    acceleration_limit: per-joint acceleration limits [rad/s^2] that trajectories are checked against. The URDF
        has none; these are conservative values below the UR5's rated joint accelerations.
    kp: position gains of the joint position servos [N m/rad]; kv: their velocity gains [N m s/rad]. The servo
        force is limited to the URDF effort limit; the arm's own weight (links, gripper, camera) is gravity
        compensated (MuJoCo ``gravcomp``), the payload is carried by the servos (5 kg at full reach deflects the
        shoulder by about 1.5 mrad).
    armature: reflected rotor inertia per joint [kg m^2]. joint_damping: passive joint damping [N m s/rad].
    freedrive_damping: joint damping felt in freedrive (the servo's velocity gain while kp = 0) [N m s/rad].
    contact_force_threshold: normal force [N] of an unexpected contact above which the robot stops and holds;
        what counts as unexpected is the one rule of `sim.collision.unexpected_contacts` (robot vs world, fingers
        vs a sample that is not held, the held sample vs the world), shared with the planners' collision model.
    start_position_tolerance: max |q_new(t0) - q_running(t0)| [rad] for a preempting trajectory's first point.
    start_velocity_tolerance: the same for the first point's velocity [rad/s].
    """

    urdf_path: str = ""
    home_q: tuple[float, ...] = (0.0, -1.5707963267948966, 1.5707963267948966, -1.5707963267948966,
                                 -1.5707963267948966, 0.0)
    acceleration_limit: tuple[float, ...] = (8.0, 8.0, 10.0, 15.0, 15.0, 15.0)
    kp: tuple[float, ...] = (30000.0, 30000.0, 15000.0, 3000.0, 3000.0, 3000.0)
    kv: tuple[float, ...] = (1200.0, 1200.0, 500.0, 40.0, 40.0, 40.0)
    armature: tuple[float, ...] = (0.3, 0.3, 0.3, 0.05, 0.05, 0.05)
    joint_damping: tuple[float, ...] = (1.0, 1.0, 1.0, 0.2, 0.2, 0.2)
    freedrive_damping: tuple[float, ...] = (15.0, 15.0, 8.0, 1.5, 1.5, 1.5)
    contact_force_threshold: float = 30.0
    start_position_tolerance: float = 1e-3
    start_velocity_tolerance: float = 0.02


@dataclass(frozen=True)
class GripperParams:
    """Parallel-jaw adaptive gripper: one position servo drives the left finger's slide, an equality constraint
    couples the right one; each finger carries a V-shaped pad (two convex boxes) on a small passive compliant hinge
    about the flange x axis, so a cylinder is centred by the V and its seat varies slightly grasp to grasp.

    Frame: all positions in the flange frame (+z along the tool, fingers close along y).
    opening: distance between the two pads' V apex lines [m]; a cylinder of radius r is gripped at
        opening = 2 r / sin(pad_half_angle) (34.06 mm for the 29.5 mm samples).
    opening_range: (min, max) opening [m]. max_force: servo force limit [N]; default_force: grip force used when a
        command gives none [N]. speed: max opening rate [m/s]. kp [N/m], kv [N s/m]: finger servo gains.
    adapter_radius/adapter_length [m]: flange adapter. housing_size (x, y, z) [m], housing_mass [kg].
    finger_length [m] (from the housing's bottom face), finger_width (x) [m], finger_thickness (y) [m],
        finger_mass [kg], finger_damping [N s/m]; pad_back_offset [m]: finger plate behind the apex line.
    pad_half_angle: angle between each V face and the closing axis [rad]; pad_face_length [m] (apex outwards),
        pad_height (z) [m], pad_thickness [m], pad_mass [kg], pad_friction (sliding, torsional, rolling).
    pad_stiffness [N m/rad], pad_damping [N m s/rad], pad_armature [kg m^2], pad_compliance_range [rad]: the
        passive compliant hinge of each pad.
    """

    opening_range: tuple[float, float] = (0.020, 0.090)
    max_force: float = 60.0
    default_force: float = 25.0
    speed: float = 0.10
    kp: float = 5000.0
    kv: float = 25.0
    adapter_radius: float = 0.0375
    adapter_length: float = 0.010
    housing_size: tuple[float, float, float] = (0.060, 0.130, 0.070)
    housing_mass: float = 0.90
    finger_length: float = 0.070
    finger_width: float = 0.028
    finger_thickness: float = 0.008
    finger_mass: float = 0.05
    finger_damping: float = 2.0
    pad_back_offset: float = 0.001
    pad_half_angle: float = 1.0471975511965976
    pad_face_length: float = 0.016
    pad_height: float = 0.030
    pad_thickness: float = 0.003
    pad_mass: float = 0.02
    pad_friction: tuple[float, float, float] = (1.0, 0.01, 0.0001)
    pad_stiffness: float = 3.0
    pad_damping: float = 0.05
    pad_armature: float = 1e-3
    pad_compliance_range: float = 0.10


@dataclass(frozen=True)
class CameraMountParams:
    """Eye-in-hand Intel RealSense D435 on an off-centre bracket of the gripper housing.

    name: MuJoCo camera name. fovy_deg: vertical field of view [deg] (the D435 depth stream's 58 deg; MuJoCo takes
        degrees). housing_center: housing centre in the flange frame [m] (off-centre along +x).
    housing_size: (length 90 mm, height 25 mm, depth 25 mm) [m]; the length lies along flange y, the depth along the
        optical axis. housing_mass [kg]. housing_body: MuJoCo body name of the housing.
    tilt: rotation of the optical axis from the tool axis about flange y, towards the tool axis [rad].
    lens_offset: position of the depth origin (left imager) relative to the housing's front-face centre, in
        housing axes [m]. image_right_along_flange_y: image +x along flange +y (else -y).
    bracket_half_width: half width (y) of the bracket box [m].
    """

    name: str = "d435"
    fovy_deg: float = 58.0
    housing_center: tuple[float, float, float] = (0.0675, 0.0, 0.045)
    housing_size: tuple[float, float, float] = (0.090, 0.025, 0.025)
    housing_mass: float = 0.072
    housing_body: str = "d435_housing"
    tilt: float = 0.2617993877991494
    lens_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    image_right_along_flange_y: bool = True
    bracket_half_width: float = 0.015


@dataclass(frozen=True)
class TableParams:
    """Table whose top face is the base frame's z = 0 plane.

    center_xy, size_xy: top extent in the base frame [m]. thickness: top thickness [m]. height: floor to top [m].
    leg_size: square leg section [m].
    """

    center_xy: tuple[float, float] = (0.30, 0.05)
    size_xy: tuple[float, float] = (1.40, 1.40)
    thickness: float = 0.04
    height: float = 0.75
    leg_size: float = 0.06


@dataclass(frozen=True)
class TrayParams:
    """Tray with the cylindrical samples standing upright in a grid.

    center_xy: tray centre in the base frame [m]. plate_size (x, y, z) [m]. rim_height, rim_thickness [m].
    rows x cols samples at pitch [m]. sample_diameter [m] (29.5 mm), sample_height_range [m] (seeded uniform),
    sample_density [kg/m^3] (epoxy mount), position_jitter: seeded +- xy offset of each sample [m],
    sample_drop_gap: initial gap above the plate (settles in the first steps) [m].
    """

    center_xy: tuple[float, float] = (0.10, 0.45)
    plate_size: tuple[float, float, float] = (0.26, 0.18, 0.012)
    rim_height: float = 0.015
    rim_thickness: float = 0.006
    rows: int = 2
    cols: int = 3
    pitch: float = 0.075
    sample_diameter: float = 0.0295
    sample_height_range: tuple[float, float] = (0.020, 0.040)
    sample_density: float = 1200.0
    position_jitter: float = 0.002
    sample_drop_gap: float = 0.0


@dataclass(frozen=True)
class MachineParams:
    """Replica of the Rana-3 sample polishing machine.

    center_xy: carrier disk / platen axis in the base frame [m]. housing_size (x, y, z) [m] (box on the table).
    platen_radius, platen_thickness [m]: polishing platen on the housing; samples in holes rest on it.
    disk_radius, disk_thickness [m], disk_gap: gap between platen and disk bottom [m], disk_mass [kg],
    disk_damping [N m s/rad], drive_kp [N m/rad], drive_kv [N m s/rad]: the disk's hinge and its holding drive.
    n_holes holes of hole_diameter [m] (30.2 mm) on hole_ring_radius [m]; hole_segments: tangent wall faces per
    hole; hole_cell_margin: radial wall beyond the hole inside its disk cell [m]; disk_stations_per_sector:
    polyline segments of the hub/rim arcs per hole sector.
    guard_*: splash guard ring (radius [m], thickness [m], height above the disk top [m], box count).
    column_size (x, y, z) [m] (z: at least up to the arm's top face), column_gap [m] behind the housing;
    head_clearance: gap between disk top and the cantilever arm's underside [m]; head_arm_thickness, head_arm_width [m]; head_overhang: how far the arm reaches
    past the disk axis towards the robot [m]; head_motor_radius/height [m]; spindle_radius [m]; spindle_length:
    the spindle (with its coupling) below the arm [m], in (0, head_clearance - 0.5 mm].

    The head is in its loading position: lifted off the carrier disk at the end of a cycle (the disk stays on the
    platen, held by its drive), the spindle's coupling ``head_clearance - spindle_length`` (0.30 m) above the
    disk. The defaults are sized so that the task is feasible in the default cell (tests/test_sim_reach.py): for
    every hole at any disk angle a vertical insertion of a held sample clears the head by >= 10 mm at some tool
    yaw (the UR5's wrist passes under the arm, its forearm under the coupling when it reaches across the disk
    centre), and the hole is seen by both D435 imagers from above. A lower head (the earlier 0.135 m, spindle
    down to the disk) left no hole reachable with the tool vertical.
    """

    center_xy: tuple[float, float] = (0.50, -0.22)
    housing_size: tuple[float, float, float] = (0.34, 0.34, 0.16)
    platen_radius: float = 0.135
    platen_thickness: float = 0.02
    disk_radius: float = 0.12
    disk_thickness: float = 0.016
    disk_gap: float = 0.001
    disk_mass: float = 1.5
    disk_damping: float = 2.0
    drive_kp: float = 500.0
    drive_kv: float = 20.0
    n_holes: int = 6
    hole_diameter: float = 0.0302
    hole_ring_radius: float = 0.08
    hole_segments: int = 32
    hole_cell_margin: float = 0.008
    disk_stations_per_sector: int = 8
    guard_radius: float = 0.150
    guard_thickness: float = 0.006
    guard_height_above_disk: float = 0.02
    guard_segments: int = 24
    column_size: tuple[float, float, float] = (0.06, 0.08, 0.62)
    column_gap: float = 0.0
    head_clearance: float = 0.35
    head_arm_thickness: float = 0.05
    head_arm_width: float = 0.08
    head_overhang: float = 0.03
    head_motor_radius: float = 0.05
    head_motor_height: float = 0.06
    spindle_radius: float = 0.03
    spindle_length: float = 0.05


@dataclass(frozen=True)
class ContactParams:
    """Default MuJoCo contact parameters for all geoms (see MuJoCo's solref/solimp documentation).

    solref: (time constant [s], damping ratio); the time constant must stay >= 2 * timestep.
    solimp: (dmin, dmax, width [m], midpoint, power). friction: (sliding, torsional [m], rolling [m]).
    noslip_iterations: MuJoCo's no-slip solver passes per step (1): without them soft friction lets a held sample
        creep down through the pads (~0.3 mm/s measured at 25 N grip); with them it stays put and its in-hand pose
        depends on how it was grasped, as with the real adaptive gripper (tests/test_sim_grasp.py).
    """

    solref: tuple[float, float] = (0.004, 1.0)
    solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.0005, 0.5, 2.0)
    friction: tuple[float, float, float] = (0.8, 0.005, 0.0001)
    noslip_iterations: int = 10


@dataclass(frozen=True)
class CellParams:
    """Everything that defines the cell. timestep: MuJoCo time step [s]; arena_memory_mb: MuJoCo arena [MB]."""

    robot: RobotParams = field(default_factory=RobotParams)
    gripper: GripperParams = field(default_factory=GripperParams)
    camera: CameraMountParams = field(default_factory=CameraMountParams)
    table: TableParams = field(default_factory=TableParams)
    tray: TrayParams = field(default_factory=TrayParams)
    machine: MachineParams = field(default_factory=MachineParams)
    contact: ContactParams = field(default_factory=ContactParams)
    timestep: float = 0.002
    arena_memory_mb: int = 64


# the optical frame (z forward, x right, y down) in the MuJoCo camera frame (z back, x right, y up)
T_CAMERA_OPTICAL = np.diag([1.0, -1.0, -1.0, 1.0])

ARM_BODY_NAMES = ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link",
                  "wrist_3_link", "flange")
GRIPPER_BODY_NAMES = ("finger_left", "finger_right", "pad_left", "pad_right")


# ---------------------------------------------------------------------------------------------------------------
# the cell
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Cell:
    """A built cell: parameters, seeded quantities, the MJCF text and the names every user needs.

    Frames and units: poses are in the base frame (= MuJoCo world), lengths in m, angles in rad.

    disk_angle: the carrier disk's stop angle this cycle [rad] (seeded). sample_heights [m] (n,), sample_xy [m]
    (n, 2) initial sample centres. T_flange_tcp: the TCP on the tool axis between the pads.
    T_flange_camera: the MuJoCo ``<camera>`` frame (looks along -z, +y up, +x right) in the flange frame, i.e. the
    calibrated hand-eye transform; T_flange_optical = T_flange_camera @ T_CAMERA_OPTICAL is the optical frame
    (z forward, x right, y down) the camera node publishes in.
    """

    params: CellParams
    seed: int
    disk_angle: float
    sample_heights: np.ndarray
    sample_xy: np.ndarray
    xml: str
    urdf_path: Path
    arm_joint_names: tuple[str, ...]
    joint_position_lower: np.ndarray
    joint_position_upper: np.ndarray
    joint_velocity_limit: np.ndarray
    joint_effort_limit: np.ndarray
    joint_acceleration_limit: np.ndarray
    T_flange_tcp: np.ndarray
    T_flange_camera: np.ndarray
    T_flange_optical: np.ndarray
    flange_body: str = "flange"
    flange_site: str = "flange"
    tcp_site: str = "tcp"
    flange_frame_urdf: str = "tool0"
    camera_name: str = "d435"
    camera_body: str = "d435_housing"
    disk_body: str = "carrier_disk"
    disk_joint: str = "disk_hinge"
    disk_actuator: str = "disk_drive"
    gripper_actuator: str = "gripper"
    finger_joint_names: tuple[str, str] = ("finger_left_joint", "finger_right_joint")
    pad_joint_names: tuple[str, str] = ("pad_left_joint", "pad_right_joint")
    arm_body_names: tuple[str, ...] = ARM_BODY_NAMES
    gripper_body_names: tuple[str, ...] = GRIPPER_BODY_NAMES
    pad_body_names: tuple[str, str] = ("pad_left", "pad_right")
    keyframe: str = "initial"

    @property
    def sample_body_names(self) -> tuple[str, ...]:
        """Names of the sample bodies (each has a free joint ``<name>_free`` and one cylinder geom ``<name>``)."""
        return tuple(f"sample_{i}" for i in range(len(self.sample_heights)))

    @property
    def hole_site_names(self) -> tuple[str, ...]:
        """Names of the hole sites on the carrier disk (origin at the hole centre on the disk's top face)."""
        return tuple(f"hole_{i}" for i in range(self.params.machine.n_holes))

    @property
    def robot_body_names(self) -> tuple[str, ...]:
        """Every moving body of the robot: arm links, flange/gripper housing, camera housing, fingers, pads."""
        return self.arm_body_names + (self.camera_body,) + self.gripper_body_names

    @cached_property
    def id(self) -> str:
        """Identity of this description: seed and a digest of the MJCF text (which holds every parameter).
        Published with the scene state so a renderer built from another description refuses it."""
        return f"seed={self.seed};mjcf={mjcf_digest(self.xml)}"

    @cached_property
    def _compiled(self) -> mujoco.MjModel:
        return mujoco.MjModel.from_xml_string(self.xml)

    def model(self) -> mujoco.MjModel:
        """A fresh, independent ``mujoco.MjModel`` of the cell (a deep copy of the once-compiled model), so that
        the sim, a renderer and a collision checker can each change their copy's options without affecting the
        others. Reset an ``MjData`` of it with `reset_data` to get the initial scene."""
        return copy.deepcopy(self._compiled)

    def reset_data(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Reset ``data`` to the keyframe "initial" (arm at home, gripper open, seeded disk angle) and run
        ``mj_forward``."""
        key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, self.keyframe)
        mujoco.mj_resetDataKeyframe(model, data, key)
        mujoco.mj_forward(model, data)

    @property
    def disk_top_z(self) -> float:
        """Height of the carrier disk's top face in the base frame [m]."""
        m = self.params.machine
        return m.housing_size[2] + m.platen_thickness + m.disk_gap + m.disk_thickness

    @property
    def platen_top_z(self) -> float:
        """Height of the platen's top face (where inserted samples rest) in the base frame [m]."""
        m = self.params.machine
        return m.housing_size[2] + m.platen_thickness

    def T_base_disk(self, disk_angle: float | None = None) -> np.ndarray:
        """Pose of the carrier disk frame (origin at its top-face centre, z up) at ``disk_angle`` [rad]
        (default: this cycle's seeded angle)."""
        a = self.disk_angle if disk_angle is None else float(disk_angle)
        cx, cy = self.params.machine.center_xy
        return make_T(rot_z(a), (cx, cy, self.disk_top_z))

    def hole_poses(self, disk_angle: float | None = None) -> np.ndarray:
        """``T_base_hole`` for every hole, (n_holes, 4, 4): origin at the hole centre on the disk's top face, +z up
        (out of the disk), +x radially outward from the disk axis. ``disk_angle`` [rad] defaults to this cycle's."""
        m = self.params.machine
        T_bd = self.T_base_disk(disk_angle)
        a = 2 * np.pi * np.arange(m.n_holes) / m.n_holes
        out = np.empty((m.n_holes, 4, 4))
        for i, ai in enumerate(a):
            out[i] = T_bd @ make_T(rot_z(ai), (m.hole_ring_radius * np.cos(ai), m.hole_ring_radius * np.sin(ai), 0))
        return out

    @property
    def T_tcp_camera(self) -> np.ndarray:
        """The MuJoCo camera frame in the TCP frame."""
        return inv_T(self.T_flange_tcp) @ self.T_flange_camera


def build_cell(params: CellParams = CellParams(), seed: int = 0) -> Cell:
    """Build the cell from ``params``; ``seed`` draws the disk stop angle, sample heights and tray jitter."""
    rng = np.random.default_rng(seed)
    disk_angle = float(rng.uniform(0.0, 2 * np.pi))
    tr = params.tray
    n = tr.rows * tr.cols
    heights = rng.uniform(tr.sample_height_range[0], tr.sample_height_range[1], size=n)
    jitter = rng.uniform(-tr.position_jitter, tr.position_jitter, size=(n, 2))
    gx = (np.arange(tr.cols) - (tr.cols - 1) / 2) * tr.pitch
    gy = (np.arange(tr.rows) - (tr.rows - 1) / 2) * tr.pitch
    grid = np.array([(x, y) for y in gy for x in gx])
    xy = grid + np.asarray(tr.center_xy) + jitter
    urdf_path = Path(params.robot.urdf_path) if params.robot.urdf_path else find_ur5_urdf()
    urdf = parse_ur5_urdf(urdf_path)
    xml = build_mjcf(params, urdf, heights, xy, disk_angle)
    geo = gripper_geometry(params.gripper)
    _, T_fc = camera_mount_frames(params.camera)
    for name, val in (("acceleration_limit", params.robot.acceleration_limit), ("kp", params.robot.kp),
                      ("kv", params.robot.kv), ("home_q", params.robot.home_q)):
        if len(val) != 6:
            raise ValueError(f"RobotParams.{name} needs 6 values, got {len(val)}")
    return Cell(
        params=params,
        seed=int(seed),
        disk_angle=disk_angle,
        sample_heights=heights,
        sample_xy=xy,
        xml=xml,
        urdf_path=urdf_path,
        arm_joint_names=tuple(j.name for j in urdf.joints),
        joint_position_lower=np.array([j.lower for j in urdf.joints]),
        joint_position_upper=np.array([j.upper for j in urdf.joints]),
        joint_velocity_limit=np.array([j.velocity for j in urdf.joints]),
        joint_effort_limit=np.array([j.effort for j in urdf.joints]),
        joint_acceleration_limit=np.array(params.robot.acceleration_limit, dtype=float),
        T_flange_tcp=make_T(None, (0.0, 0.0, geo["z_tcp"])),
        T_flange_camera=T_fc,
        T_flange_optical=T_fc @ T_CAMERA_OPTICAL,
        camera_name=params.camera.name,
        camera_body=params.camera.housing_body,
    )


def with_overrides(params, overrides: dict, where: str = "cell.overrides"):
    """``params`` (a frozen dataclass, nested) with the values of ``overrides`` (nested mappings) replaced;
    an unknown key raises ValueError naming it."""
    import dataclasses

    kw = {}
    fields = {f.name: f for f in dataclasses.fields(params)}
    for k, v in (overrides or {}).items():
        if k not in fields:
            raise ValueError(f"{where}.{k}: {type(params).__name__} has no field {k!r} (fields: {', '.join(fields)})")
        cur = getattr(params, k)
        if dataclasses.is_dataclass(cur):
            if not isinstance(v, dict):
                raise ValueError(f"{where}.{k}: expected a mapping of {type(cur).__name__} fields, got {v!r}")
            kw[k] = with_overrides(cur, v, f"{where}.{k}")
        else:
            kw[k] = tuple(v) if isinstance(cur, tuple) and isinstance(v, list) else v
    return dataclasses.replace(params, **kw)


def cell_from_section(section: dict) -> Cell:
    """THE way a node builds the cell: from a pipeline's ``cell:`` section (``seed``, ``overrides`` of
    :class:`CellParams`, nested). Registered with :func:`pbd.contract.set_cell_builder` by ``nodes``."""
    section = section or {}
    return build_cell(with_overrides(CellParams(), section.get("overrides") or {}), seed=int(section.get("seed", 0)))


def disk_angle_of(model: mujoco.MjModel, data: mujoco.MjData, cell: Cell) -> float:
    """Current carrier disk angle [rad] in ``data``."""
    j = model.joint(cell.disk_joint)
    return float(data.qpos[j.qposadr[0]])


def set_disk_angle(model: mujoco.MjModel, data: mujoco.MjData, cell: Cell, angle: float,
                   carry_samples: bool = True) -> None:
    """Put the carrier disk at ``angle`` [rad] for the next cycle: sets the hinge position, zeroes its velocity and
    moves the drive's set point. With ``carry_samples``, samples sitting in the disk's holes (centre inside the
    disk radius and below the disk top + half their height) turn with it about the disk axis. Runs
    ``mj_forward``."""
    if not np.isfinite(angle):
        raise ValueError(f"disk angle must be finite, got {angle}")
    j = model.joint(cell.disk_joint)
    old = float(data.qpos[j.qposadr[0]])
    delta = float(angle) - old
    cx, cy = cell.params.machine.center_xy
    if carry_samples:
        R = rot_z(delta)
        for name, h in zip(cell.sample_body_names, cell.sample_heights):
            fj = model.joint(f"{name}_free")
            a = fj.qposadr[0]
            p = data.qpos[a:a + 3]
            rel = np.array([p[0] - cx, p[1] - cy])
            if np.hypot(*rel) < cell.params.machine.disk_radius and p[2] < cell.disk_top_z + h / 2:
                new_xy = R[:2, :2] @ rel
                data.qpos[a:a + 2] = (cx + new_xy[0], cy + new_xy[1])
                qz = np.array([np.cos(delta / 2), 0.0, 0.0, np.sin(delta / 2)])
                qn = np.empty(4)
                mujoco.mju_mulQuat(qn, qz, data.qpos[a + 3:a + 7].copy())
                data.qpos[a + 3:a + 7] = qn
                data.qvel[fj.dofadr[0]:fj.dofadr[0] + 6] = 0.0
    data.qpos[j.qposadr[0]] = angle
    data.qvel[j.dofadr[0]] = 0.0
    data.ctrl[model.actuator(cell.disk_actuator).id] = angle
    mujoco.mj_forward(model, data)
