"""The rerun layout sent with every recording: what a user sees first when a run opens.

:func:`build_blueprint` makes it from the cell's name and its streams (``(key, type name)`` pairs: the
pipeline's graph when live, the MCAP's channels offline), so that every view names real entities (rerun's
view contents take ``/**`` as their only wildcard). Two tabs, the first active:

* **Cell**: left, a large 3D view of the workspace (the scene's meshes, TCP, flange and camera frames, the
  camera frustum, points, poses and paths; framed by :class:`Framing`) over the **Task** log (task state,
  logs, robot status changes, contact changes, commands); right, each depth image with its colour legend
  (range in metres), the **Joint positions** and the **Gripper** plots.
* **Signals**: every other plotted value, one plot per stream (gripper force, hole inliers, ICP fitness ...).
* **Diagnostics**: handler latencies and levels of every node, and their warnings.

Which view an entity goes to is declared by the mapping of its message type (:func:`pbd.rerun_mirror.mapper`'s
``views``: role -> entity suffixes below the stream's entity), so a new message family places its own
entities. Roles: :data:`ROLES`. Spatial entities need no role: the 3D view shows the whole cell.

Offline: ``pbd rerun --blueprint OUT.rbl`` writes the layout out (open it with the .rrd in the viewer, edit,
save from the viewer).
"""

from __future__ import annotations

import dataclasses
from typing import Iterable

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

import schemas

# view roles a mapping may claim entities for (suffix "" = the stream's entity and everything below it)
IMAGE, JOINTS, GRIPPER, LOG, SIGNALS, DIAGNOSTICS = "image", "joints", "gripper", "log", "signals", "diagnostics"
ROLES = (IMAGE, JOINTS, GRIPPER, LOG, SIGNALS, DIAGNOSTICS)

# names of the views (tests and users look them up by these)
CELL_TAB, SIGNALS_TAB, DIAGNOSTICS_TAB = "Cell", "Signals", "Diagnostics"
VIEW_3D = "Cell 3D"
VIEW_TASK = "Task"
VIEW_JOINTS = "Joint positions (rad)"
VIEW_GRIPPER = "Gripper opening (m)"
VIEW_LATENCY = "Handler latency (s)"
VIEW_LEVEL = "Diagnostics level (0 ok, 1 warn, 2 error)"
VIEW_DIAG_LOG = "Diagnostics messages"

# depth images: one colour map over one fixed range, so that the legend holds for every frame
DEPTH_COLORMAP = "Turbo"
DEPTH_RANGE_M = (0.15, 1.50)  # near (D435 Min-Z at 848x480 is ~0.2 m) .. far (beyond the floor seen from the wrist)
LEGEND_TICKS_M = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5)
GRIPPER_RANGE_M = (0.0, 0.1)  # y range of the gripper opening plot: the whole stroke, so that noise stays flat


@dataclasses.dataclass(frozen=True)
class Framing:
    """Where the 3D view's eye starts: ``eye`` and ``target`` (m, base frame), z up; ``floor_z`` (m) the height
    of the line grid drawn in place of the floor. The defaults frame the default cell (robot base at the
    origin on the table top z = 0, tray at (0.10, 0.45), polishing machine at (0.50, -0.22), floor 0.75 m
    below the table top)."""

    target: tuple[float, float, float] = (0.30, 0.02, 0.15)
    eye: tuple[float, float, float] = (1.00, 0.70, 0.62)
    floor_z: float = -0.75


# ---------------------------------------------------------------- roles of entities, declared by the mappings

_VIEWS: dict[type, dict[str, tuple[str, ...]]] = {}


def register_views(cls: type, views: dict[str, Iterable[str]] | None) -> None:
    """Declare which views the entities of message class ``cls`` go to: role -> suffixes below the stream's
    entity ("" = the entity itself and its subtree). Called by :func:`pbd.rerun_mirror.mapper`."""
    bad = set(views or {}) - set(ROLES)
    if bad:
        raise ValueError(f"{cls.__name__}: unknown view roles {sorted(bad)}; known: {', '.join(ROLES)}")
    _VIEWS[cls] = {r: tuple(s) for r, s in (views or {}).items()}


def views_of(type_name: str | None) -> dict[str, tuple[str, ...]]:
    """The roles declared for a message type name (``pbd.JointState/1``); types without a mapping are text
    lines in the task log."""
    if not type_name:
        return {LOG: ("",)}
    try:
        cls = schemas.by_name(type_name)
    except KeyError:
        return {LOG: ("",)}
    return _VIEWS.get(cls, {LOG: ("",)})


def _entity(key: str) -> str:
    from .rerun_mirror import entity_path

    return entity_path(key)


def _join(ent: str, suffix: str) -> str:
    return ent + ("/" + suffix if suffix else "")


def streams_by_role(streams: Iterable[tuple[str, str | None]]) -> dict[str, list[str]]:
    """role -> entity paths (sorted, unique) the streams put there."""
    from .rerun_mirror import load_mappings, stream_entity

    load_mappings()  # the node packages' mappings declare the roles of their types
    out: dict[str, set[str]] = {r: set() for r in ROLES}
    for key, type_name in streams:
        ent = stream_entity(key, type_name)
        for role, suffixes in views_of(type_name).items():
            out[role].update(_join(ent, s) for s in suffixes)
    return {r: sorted(v) for r, v in out.items()}


# ---------------------------------------------------------------- the depth legend

def depth_range_units(depth_unit: float) -> list[float]:
    """:data:`DEPTH_RANGE_M` in the image's own units (rerun's ``depth_range`` is in pixel values, not metres)."""
    return [DEPTH_RANGE_M[0] / depth_unit, DEPTH_RANGE_M[1] / depth_unit]


def legend_entity(image_entity: str) -> str:
    """Where the colour legend of a depth image entity is logged: ``/<cell>/legend/<node>/<stream>``."""
    parts = image_entity.strip("/").split("/")
    return "/" + "/".join([parts[0], "legend"] + parts[1:])


def log_depth_legend(rec: rr.RecordingStream, image_entity: str, width: int = 512, height: int = 40) -> None:
    """Log (static) a colour bar for ``image_entity``: a depth ramp over :data:`DEPTH_RANGE_M` in the same colour
    map and range as the image, with tick labels in metres. Its own 2D view shows it under the image."""
    lo, hi = DEPTH_RANGE_M
    ramp_mm = np.linspace(lo * 1000.0, hi * 1000.0, width).astype(np.uint16)
    ent = legend_entity(image_entity)
    rec.log(ent, rr.DepthImage(np.tile(ramp_mm, (height, 1)), meter=1000.0, colormap=DEPTH_COLORMAP,
                               depth_range=depth_range_units(0.001)), static=True)
    ticks = np.array([t for t in LEGEND_TICKS_M if lo <= t <= hi])
    u = (ticks - lo) / (hi - lo) * (width - 1)
    rec.log(ent + "/ticks", rr.Points2D(np.stack([u, np.full_like(u, height / 2)], 1), radii=1.5,
                                        labels=[f"{t:g} m" for t in ticks], show_labels=True,
                                        colors=[255, 255, 255], draw_order=100.0), static=True)


# ---------------------------------------------------------------- the blueprint

def _series_view(name: str, entities: list[str], **kw) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(name=name, origin="/", contents=[f"+ {e}/**" for e in entities] or ["- /**"],
                              plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop), **kw)


def _short(ent: str) -> str:
    """``/cell/node/stream`` -> ``node/stream``."""
    return "/".join(ent.strip("/").split("/")[1:]) or ent


def build_blueprint(cell: str, streams: Iterable[tuple[str, str | None]] = (),
                    framing: Framing | None = None) -> rrb.Blueprint:
    """The layout for cell ``cell`` with ``streams`` (``(key, type name)``); see the module docstring."""
    from .rerun_mirror import entity_path

    fr = framing or Framing()
    root = entity_path(f"pbd/{cell}")
    roles = streams_by_role(list(streams))
    images = roles[IMAGE]

    view3d = rrb.Spatial3DView(
        name=VIEW_3D, origin=root,
        contents=["+ $origin/**", "- $origin/legend/**", "- $origin/scene/world/floor"],
        # the depth image stays in its 2D view: in 3D only its pinhole's frustum is drawn
        overrides={e: rrb.Visualizer("Cameras") for e in images},
        eye_controls=rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=fr.eye, look_target=fr.target,
                                       eye_up=(0.0, 0.0, 1.0)),
        line_grid=rrb.LineGrid3D(visible=True, spacing=0.25, plane=rr.components.Plane3D.XY.with_distance(fr.floor_z),
                                 stroke_width=1.0, color=[120, 120, 120, 90]),
        background=rrb.Background(color=[32, 34, 38]),
    )
    task = rrb.TextLogView(name=VIEW_TASK, origin="/", contents=[f"+ {e}/**" for e in roles[LOG]] or ["- /**"])
    right: list = []
    shares: list[float] = []
    for e in images:
        lo, hi = DEPTH_RANGE_M
        right.append(rrb.Vertical(
            rrb.Spatial2DView(name=f"Depth {_short(e)} ({lo:g}-{hi:g} m, {DEPTH_COLORMAP.lower()})", origin=e),
            rrb.Spatial2DView(name=f"Depth legend (m), {_short(e)}", origin=legend_entity(e),
                              contents=["+ $origin/**"]),
            row_shares=[5, 1]))
        shares.append(3.0)
    if roles[JOINTS]:  # plots only for what the streams have (a pipeline without a robot gets none)
        right.append(_series_view(VIEW_JOINTS, roles[JOINTS]))
        shares.append(2.0)
    if roles[GRIPPER]:
        right.append(_series_view(VIEW_GRIPPER, roles[GRIPPER], axis_y=rrb.ScalarAxis(range=GRIPPER_RANGE_M)))
        shares.append(1.2)
    left = rrb.Vertical(view3d, task, row_shares=[4, 1])
    cell_tab = (rrb.Horizontal(left, rrb.Vertical(*right, row_shares=shares), column_shares=[3, 2], name=CELL_TAB)
                if right else rrb.Horizontal(left, name=CELL_TAB))

    signals = [_series_view(_short(e), [e]) for e in roles[SIGNALS]]
    signals_tab = rrb.Grid(*signals, name=SIGNALS_TAB) if signals else None

    diag = roles[DIAGNOSTICS]
    diag_tab = rrb.Vertical(
        rrb.TimeSeriesView(name=VIEW_LATENCY, origin="/",
                           contents=[f"+ {e}/latency_{q}" for e in diag for q in ("p50_s", "p99_s", "max_s")]
                           or ["- /**"]),
        rrb.Horizontal(
            rrb.TimeSeriesView(name=VIEW_LEVEL, origin="/", contents=[f"+ {e}/level" for e in diag] or ["- /**"]),
            rrb.TextLogView(name=VIEW_DIAG_LOG, origin="/", contents=[f"+ {e}/message" for e in diag] or ["- /**"])),
        row_shares=[2, 1], name=DIAGNOSTICS_TAB)
    tabs = [cell_tab] + ([signals_tab] if signals_tab else []) + [diag_tab]
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=0),
        rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="sim_time"),
        auto_layout=False, auto_views=False, collapse_panels=False)


def view_names(bp: rrb.Blueprint) -> list[str]:
    """The names of every view and container of a blueprint (depth first)."""
    out: list[str] = []

    def walk(node):
        name = getattr(node, "name", None)
        if name is not None:
            out.append(str(name))
        for c in getattr(node, "contents", None) or []:
            if hasattr(c, "name"):
                walk(c)

    for part in bp.root_container, *getattr(bp, "panels", []):
        if part is not None:
            walk(part)
    return out


def stored_names(path) -> dict[str, list[str]]:
    """What a saved .rrd/.rbl holds in its blueprint stores, read back with rerun's own reader: ``views`` and
    ``containers`` (their display names, in store order). Empty lists if it holds no blueprint."""
    from rerun.chunk import RrdReader

    out: dict[str, list[str]] = {"views": [], "containers": []}
    r = RrdReader(str(path))
    for store in r.blueprints():
        for ch in r.stream(store=store):
            rb_ = ch.to_record_batch()
            for field, what in (("ViewBlueprint:display_name", "views"),
                                ("ContainerBlueprint:display_name", "containers")):
                if field in rb_.schema.names:
                    for row in rb_.column(rb_.schema.get_field_index(field)).to_pylist():
                        out[what] += [str(v) for v in (row or [])]
    return out


def save_blueprint(path, bp: rrb.Blueprint, application_id: str = "pbd") -> str:
    """Write ``bp`` to ``path`` (``.rbl``, for rerun's viewer: open it next to a run's .rrd)."""
    bp.save(application_id, str(path))
    return str(path)
