"""Codec round trips and every rejection path of the message set."""

import dataclasses
import os

import jsonschema
import msgpack
import numpy as np
import pytest

import schemas
from schemas import SchemaError, decode, encode
from schemas.core import fields_equal
from schemas.geometry import mat_to_quat, quat_to_mat


def _example(cls):
    """An instance of cls with small non-trivial valid data in every field."""
    rng = np.random.default_rng(0)
    kw = {}
    dims = {"n": 3, "k": 2, "m": 4, "h": 5, "w": 7}
    for f, (kind, extra) in zip(dataclasses.fields(cls), [s for _, s in cls.__msg_fields__]):
        kw[f.name] = _value(kind, extra, dims, rng, f.name)
    msg = cls(**kw)
    return msg


def _value(kind, extra, dims, rng, name):
    if kind == "str" and name == "command":  # pbd.TaskCommand: one of TASK_COMMANDS
        return "teach"
    if kind == "opt":
        return _value(*extra, dims, rng, name)
    if kind == "float":
        return 0.25
    if kind == "int":
        return 7
    if kind == "bool":
        return True
    if kind == "str":
        return {"action": "close", "frame": "tool", "method": "teleoperation"}.get(name, "text")
    if kind == "bytes":
        return b"\x00\x01"
    if kind == "msg":
        return _example(extra)
    if kind == "list":
        n = dims["k"] if name in ("names", "sensor_names", "pairs") else dims["n"]
        if name == "streams":
            n = 2
        return [_value(*extra, dims, rng, name) for _ in range(n)]
    if kind == "dict":
        return {"a": _value(*extra, dims, rng, name)}
    if kind == "arr":
        shape = tuple(dims[s] if isinstance(s, str) else (s if s is not None else 3) for s in extra.shape)
        if name in ("positions", "waypoints") and extra.shape[-1:] == ("n",):
            shape = (4, dims["n"])
        a = rng.uniform(0.1, 1.0, shape).astype(extra.dtype) if np.dtype(extra.dtype).kind == "f" \
            else rng.integers(0, 1000, shape).astype(extra.dtype)
        if shape[-1:] == (4,) and name.endswith(("orientation", "orientations")):
            a = a / np.linalg.norm(a, axis=-1, keepdims=True)
        if name == "times":
            a = np.cumsum(a)
        return a
    raise AssertionError(kind)


ALL_TYPES = sorted(schemas.registry().values(), key=lambda c: c.__msg_name__)


def _fix_names(msg):
    # lists whose length must match an array dimension
    for lname, aname in (("name", "position"), ("names", "positions"), ("sensor_names", "orientations"),
                         ("joint_names", None), ("body_names", "positions"), ("pairs", "forces")):
        if hasattr(msg, lname):
            if aname and hasattr(msg, aname):
                setattr(msg, lname, [f"x{i}" for i in range(len(getattr(msg, aname)))])
            elif lname == "joint_names":
                arr = getattr(msg, "positions", None)
                if arr is None:
                    arr = getattr(msg, "waypoints", None)
                n = arr.shape[1] if arr is not None and arr.ndim == 2 else len(getattr(msg, "position", []))
                setattr(msg, lname, [f"j{i}" for i in range(n)])
    return msg


@pytest.mark.parametrize("cls", ALL_TYPES, ids=lambda c: c.__msg_name__)
def test_round_trip_every_type(cls):
    msg = _fix_names(_example(cls))
    data = encode(msg)
    back = decode(data)
    assert type(back) is cls
    assert fields_equal(msg, back, atol=0.0, skip=()) == []
    assert decode(data, cls) is not None


@pytest.mark.parametrize("cls", ALL_TYPES, ids=lambda c: c.__msg_name__)
def test_json_schema_is_valid_and_names_the_type(cls):
    s = schemas.json_schema(cls)
    jsonschema.Draft202012Validator.check_schema(s)
    assert s["title"] == schemas.type_name(cls)
    assert set(s["required"]) == {n for n, _ in cls.__msg_fields__} | {"_t"}


def _js():
    return schemas.JointState(name=["a", "b"], position=np.array([0.1, 0.2]), velocity=np.zeros(2), effort=np.zeros(2))


def _body():
    return msgpack.unpackb(encode(_js()))


def _pack(body):
    return msgpack.packb(body, use_bin_type=True)


def test_truncated_bytes_rejected():
    data = encode(schemas.DepthImage(data=np.ones((4, 5), np.uint16)))
    for cut in (1, len(data) // 2, len(data) - 1):
        with pytest.raises(SchemaError):
            decode(data[:cut])


def test_garbage_and_non_map_rejected():
    with pytest.raises(SchemaError, match="msgpack"):
        decode(b"\xc1\xc1\xc1")
    with pytest.raises(SchemaError, match="map at top level"):
        decode(msgpack.packb([1, 2, 3]))
    with pytest.raises(SchemaError, match="type tag"):
        decode(msgpack.packb({"x": 1}))


def test_wrong_type_names_the_field():
    b = _body()
    b["header"]["stamp_ns"] = "soon"
    with pytest.raises(SchemaError, match=r"pbd.JointState/1.header.stamp_ns: expected int, got str"):
        decode(_pack(b))
    b = _body()
    b["name"] = [1, 2]
    with pytest.raises(SchemaError, match=r"JointState/1.name\[0\]: expected str"):
        decode(_pack(b))


def test_wrong_shape_and_dtype_rejected():
    b = _body()
    b["position"] = {"d": "<f8", "s": [3], "b": np.zeros(3).tobytes()}
    with pytest.raises(SchemaError, match=r"JointState/1.velocity: dimension 'n' is 2 here but 3 elsewhere"):
        decode(_pack(b))
    b = _body()
    b["velocity"] = {"d": "<f4", "s": [2], "b": np.zeros(2, np.float32).tobytes()}
    with pytest.raises(SchemaError, match=r"velocity: expected dtype <f8"):
        decode(_pack(b))
    b = _body()
    b["effort"] = {"d": "<f8", "s": [2], "b": b"\x00" * 5}
    with pytest.raises(SchemaError, match=r"effort: 5 data bytes"):
        decode(_pack(b))
    with pytest.raises(SchemaError, match=r"Pose/1.position: expected shape \(3,\)"):
        encode(schemas.Pose(position=np.zeros(4)))


def test_nan_rejected_on_decode_and_encode():
    b = _body()
    b["position"] = {"d": "<f8", "s": [2], "b": np.array([0.0, np.nan]).tobytes()}
    with pytest.raises(SchemaError, match=r"position: must be finite"):
        decode(_pack(b))
    b = _body()
    b2 = msgpack.unpackb(encode(schemas.Scalar(value=1.0)))
    b2["value"] = float("inf")
    with pytest.raises(SchemaError, match=r"Scalar/1.value: must be finite"):
        decode(_pack(b2))
    with pytest.raises(SchemaError, match="finite"):
        encode(schemas.Scalar(value=float("nan")))


def test_unknown_schema_version_and_type_rejected():
    b = _body()
    b["_t"] = "pbd.JointState/2"
    with pytest.raises(SchemaError, match=r"unknown schema version pbd.JointState/2 \(written by a newer pbd\): this build reads pbd.JointState/1"):
        decode(_pack(b))
    b["_t"] = "pbd.NoSuchThing/1"
    with pytest.raises(SchemaError, match="unknown message type"):
        decode(_pack(b))


def test_missing_and_unknown_fields_rejected():
    b = _body()
    del b["effort"]
    with pytest.raises(SchemaError, match=r"JointState/1.effort: missing field"):
        decode(_pack(b))
    b = _body()
    b["colour"] = "red"
    with pytest.raises(SchemaError, match=r"unknown field\(s\) \['colour'\]"):
        decode(_pack(b))


def test_expected_type_enforced():
    with pytest.raises(SchemaError, match="expected pbd.Pose/1, got pbd.JointState/1"):
        decode(encode(_js()), schemas.Pose)


def test_semantic_checks():
    with pytest.raises(SchemaError, match="unit norm"):
        encode(schemas.Pose(orientation=np.array([2.0, 0, 0, 0])))
    with pytest.raises(SchemaError, match="strictly increasing"):
        encode(schemas.JointTrajectory(joint_names=["a"], times=np.array([0.0, 0.0]), positions=np.zeros((2, 1))))
    with pytest.raises(SchemaError, match="action"):
        encode(schemas.GripperCommand(action="squeeze"))


def test_arrays_decode_without_copy_and_keep_dtype():
    img = np.arange(480 * 848, dtype=np.uint16).reshape(480, 848)
    back = decode(encode(schemas.DepthImage(data=img)))
    assert back.data.dtype == np.uint16 and back.data.shape == (480, 848)
    assert np.array_equal(back.data, img)
    assert not back.data.flags.writeable  # a view on the received bytes


def test_quaternion_helpers_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        assert np.allclose(mat_to_quat(quat_to_mat(q)), q, atol=1e-9)
    T = np.eye(4)
    T[:3, :3] = quat_to_mat([np.cos(0.3), 0, np.sin(0.3), 0])
    T[:3, 3] = [1, 2, 3]
    assert np.allclose(schemas.Pose.from_matrix(T).matrix(), T)


def test_compiled_codec_is_built_where_it_can_be():
    """pip install builds schemas/_ccodec.c where a C compiler and the Python headers exist; it is optional
    only for machines without them (the Python codec then runs alone, slower)."""
    import shutil
    import sysconfig

    from schemas import core

    has_cc = shutil.which(os.environ.get("CC", "cc")) is not None
    has_headers = os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h"))
    if not (has_cc and has_headers):
        pytest.skip("no C compiler or Python headers here: the Python codec alone is the fallback")
    assert core._ccodec is not None, "schemas/_ccodec.c was not built: run scripts/setup.sh (pip install -e .)"
