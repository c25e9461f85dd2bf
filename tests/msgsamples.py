"""Valid random messages of any registered type, built from the type's field specs (for the fuzz
and schema tests): every letter dimension and every list has one size ``k``, floats are >= 0,
quaternion fields are normalised, times strictly increase, and the few enumerated strings take a
valid choice."""

from __future__ import annotations

import numpy as np

import schemas
from schemas.core import legacy_versions

CHOICES = {"frame": "tool", "action": "position", "direction": "in", "command": "teach"}
SIZES = {"start": 6, "goal": 6}  # joint vectors of the arm (pbd.PlanRequest): always 6 values
TYPE_CHOICES = {  # enumerated strings of one type that differ from the same field name elsewhere
    "pbd.GripperEvent": {"action": "close"},
    "pbd.Demonstration": {"method": "kinesthetic"},
}


def all_types() -> list[type]:
    """Every registered message class, then every earlier version still read."""
    return list(schemas.registry().values()) + list(legacy_versions().values())


def _value(spec, name, rng, k):
    kind, extra = spec
    if kind == "float":
        return float(rng.uniform(0.0, 10.0))
    if kind == "int":
        return int(rng.integers(0, 1 << 40))
    if kind == "bool":
        return bool(rng.integers(0, 2))
    if kind == "str":
        return CHOICES.get(name, "s%d" % rng.integers(0, 1000))
    if kind == "bytes":
        return rng.bytes(int(rng.integers(0, 40)))
    if kind == "opt":
        return None if rng.random() < 0.3 else _value(extra, name, rng, k)
    if kind == "list":
        return [_value(extra, name, rng, k) for _ in range(k)]
    if kind == "dict":
        return {f"k{i}": _value(extra, name, rng, k) for i in range(int(rng.integers(0, 3)))}
    if kind == "msg":
        return sample(extra, rng, k)
    if kind == "arr":
        shape = tuple(SIZES.get(name, k) if (s is None or type(s) is not int) else s for s in extra.shape)
        dt = np.dtype(extra.dtype)
        if dt.kind == "f":
            a = rng.uniform(0.0, 1.0, shape).astype(dt)
            if name == "times":
                a = np.cumsum(np.full(shape, 0.1)).astype(dt) - 0.1
            if shape and shape[-1] == 4 and "orientation" in name:
                a = np.zeros(shape, dt)
                a[..., 0] = 1.0
            return a
        return rng.integers(0, 100, shape).astype(dt)
    raise AssertionError(kind)


def sample(cls, rng: np.random.Generator, k: int | None = None):
    """A valid instance of ``cls`` (encodes without error)."""
    if k is None:
        k = int(rng.integers(0, 5))
    kw = {name: _value(spec, name, rng, k) for name, spec in cls.__msg_fields__}
    name = schemas.type_name(cls).split("/")[0]
    kw.update(TYPE_CHOICES.get(name, {}))
    if name in TYPE_FIXUPS:
        TYPE_FIXUPS[name](kw)
    return cls(**kw)


def _ordered_demonstration(kw):
    """A demonstration's release follows its grasp and its gripper events are in time order."""
    kw["grasp_time_s"], kw["release_time_s"] = sorted((kw["grasp_time_s"], kw["release_time_s"]))
    kw["gripper_events"] = sorted(kw["gripper_events"], key=lambda e: e.time_s)


TYPE_FIXUPS = {"pbd.Demonstration": _ordered_demonstration}
