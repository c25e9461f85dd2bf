"""The cell's geometry for rerun, from the same description the sim uses.

``log_scene(rec, root, cell)`` logs every visible geom of a built cell (:func:`sim.cell.cell_from_section`), statically, under
``<root>/scene/<body>/<geom>`` with its pose in the body frame; fixed bodies also get their (static) world
pose. Movable bodies are posed over time by the scene-state mapping of the rerun mirror, which logs
``Transform3D`` at ``<root>/scene/<body>`` from ``pbd.SceneState`` (world poses, flat hierarchy).
Quaternions: MuJoCo and pbd use (w, x, y, z); rerun takes (x, y, z, w).
"""

from __future__ import annotations

import mujoco


def _xyzw(q_wxyz) -> list[float]:
    w, x, y, z = (float(v) for v in q_wxyz)
    return [x, y, z, w]


def _color(rgba) -> list[int]:
    return [int(round(255 * float(c))) for c in rgba]


def log_scene(rec, root: str, cell) -> int:
    """Log the static geometry of ``cell`` (a :class:`sim.cell.Cell`) to ``rec``; returns the number of geoms."""
    import rerun as rr

    m = cell.model()
    d = mujoco.MjData(m)
    cell.reset_data(m, d)
    name = lambda obj, i: mujoco.mj_id2name(m, obj, i) or f"{'body' if obj == mujoco.mjtObj.mjOBJ_BODY else 'g'}{i}"  # noqa: E731
    n = 0
    for b in range(1, m.nbody):
        bname = name(mujoco.mjtObj.mjOBJ_BODY, b)
        path = f"{root}/scene/{bname}"
        if m.body_weldid[b] == 0:  # welded to the world: its pose never changes
            rr.log(path, rr.Transform3D(translation=d.xpos[b], quaternion=_xyzw(d.xquat[b])), static=True, recording=rec)
    for g in range(m.ngeom):
        if m.geom_rgba[g][3] == 0 or m.geom_group[g] > 2:
            continue  # invisible or collision-only
        b = int(m.geom_bodyid[g])
        if b == 0:
            parent = f"{root}/scene/world"
        else:
            parent = f"{root}/scene/{name(mujoco.mjtObj.mjOBJ_BODY, b)}"
        path = f"{parent}/{name(mujoco.mjtObj.mjOBJ_GEOM, g)}"
        t = m.geom_type[g]
        size = m.geom_size[g]
        color = _color(m.geom_rgba[g])
        arch = None
        if t == mujoco.mjtGeom.mjGEOM_MESH:
            mid = int(m.geom_dataid[g])
            v0, nv = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
            f0, nf = m.mesh_faceadr[mid], m.mesh_facenum[mid]
            arch = rr.Mesh3D(vertex_positions=m.mesh_vert[v0:v0 + nv], triangle_indices=m.mesh_face[f0:f0 + nf],
                             albedo_factor=color)
        elif t == mujoco.mjtGeom.mjGEOM_BOX:
            arch = rr.Boxes3D(half_sizes=[size], colors=[color], fill_mode="solid")
        elif t == mujoco.mjtGeom.mjGEOM_CYLINDER:
            arch = rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=[color], fill_mode="solid")
        elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
            arch = rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], colors=[color], fill_mode="solid")
        elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
            arch = rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], colors=[color])
        elif t == mujoco.mjtGeom.mjGEOM_PLANE:
            sx, sy = (size[0] or 1.0), (size[1] or 1.0)
            arch = rr.Boxes3D(half_sizes=[[sx, sy, 0.0005]], colors=[color], fill_mode="solid")
        if arch is None:
            continue
        rr.log(path, rr.Transform3D(translation=m.geom_pos[g], quaternion=_xyzw(m.geom_quat[g])), static=True,
               recording=rec)
        rr.log(path, arch, static=True, recording=rec)
        n += 1
    return n
