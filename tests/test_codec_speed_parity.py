"""The generated per-class codecs of schemas.core against a plain walk over the
per-field closures (the reference below): for random valid and broken messages
and wire bodies, both must give the same bytes, the same decoded objects and the
same exceptions with the same text. Every test runs twice: with the compiled fast
path (schemas/_ccodec.c, where it is built) in front of the generated code, and
with the generated Python code alone."""

from __future__ import annotations

import dataclasses
import copy
import math
import random
import zlib

import msgpack
import numpy as np
import pytest

pytestmark = pytest.mark.filterwarnings("ignore")

import schemas  # noqa: F401  (registers the message types)
from schemas import core
from schemas.core import _LEGACY, _REGISTRY, _TOP_DEC, F32, F64, I32, U8, Arr, SchemaError, decode, encode, message, type_name


@pytest.fixture(autouse=True, scope="module", params=["ccodec", "python"])
def codec_path(request):
    if request.param == "ccodec" and core._ccodec is None:
        pytest.skip("the compiled codec is not built on this machine (tests/test_schemas.py says if it should be)")
    before = core.ccodec_in_use()
    core.set_ccodec(request.param == "ccodec")
    yield request.param
    core.set_ccodec(before)

# ---------------------------------------------------------------- reference
# The straightforward walk over schemas.core's per-field closures (which define
# the behaviour; the generated code must only be a faster way to the same result).

from schemas.core import _Err, _codecs  # noqa: E402

def _enc_body(msg, dims):
    out = {}
    for name, enc, _ in _codecs(type(msg)):
        try:
            out[name] = enc(getattr(msg, name), dims)
        except _Err as e:
            e.parts.insert(0, "." + name)
            raise
    check = getattr(msg, "__validate__", None)
    if check is not None:
        err = check()
        if err:
            raise _Err(err)
    return out


def _dec_body(cls, body, dims):
    kwargs = {}
    for name, _, dec in _codecs(cls):
        try:
            v = body[name]
        except KeyError:
            e = _Err("missing field")
            e.parts.insert(0, "." + name)
            raise e from None
        try:
            kwargs[name] = dec(v, dims)
        except _Err as e:
            e.parts.insert(0, "." + name)
            raise
    if len(body) > len(kwargs) + ("_t" in body):
        extra = set(body) - cls._pbd_names
        raise _Err(f"unknown field(s) {sorted(extra)}")
    msg = cls(**kwargs)
    check = getattr(msg, "__validate__", None)
    if check is not None:
        err = check()
        if err:
            raise _Err(err)
    return msg


def _raise(name, e: _Err):
    raise SchemaError(f"{name}{''.join(e.parts)}: {e.text}") from None


def ref_encode(msg) -> bytes:
    """Validate ``msg`` and return its msgpack bytes. Raises SchemaError."""
    if not hasattr(msg, "__msg_fields__"):
        raise SchemaError(f"not a message: {type(msg).__name__}")
    name = type_name(msg)
    try:
        body = _enc_body(msg, {})
    except _Err as e:
        _raise(name, e)
    body["_t"] = name
    return msgpack.packb(body, use_bin_type=True)


def _split_tag(tag) -> tuple[str, int]:
    if not isinstance(tag, str) or "/" not in tag:
        raise SchemaError(f"missing or malformed type tag _t={tag!r}")
    name, _, ver = tag.rpartition("/")
    try:
        return name, int(ver)
    except ValueError:
        raise SchemaError(f"malformed type version in tag {tag!r}") from None


def ref_decode(data: bytes | bytearray | memoryview, expected: type | None = None):
    """Decode and validate msgpack bytes into a message. Raises SchemaError.

    With ``expected``, the message must be of that type.
    """
    try:
        body = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several exception types for bad bytes
        raise SchemaError(f"not a msgpack message ({type(e).__name__}: {e})") from None
    if not isinstance(body, dict):
        raise SchemaError(f"expected a msgpack map at top level, got {type(body).__name__}")
    name, ver = _split_tag(body.get("_t"))
    cls = _REGISTRY.get(name)
    if cls is None:
        raise SchemaError(f"unknown message type {name!r}")
    upgrade = None
    if ver != cls.__msg_version__:  # an earlier version still read decodes as its legacy class, then upgrades
        old = _LEGACY.get((name, ver))
        if old is None:
            known = ", ".join([type_name(cls)] + sorted(f"{name}/{v}" for (n, v) in _LEGACY if n == name))
            newer = " (written by a newer pbd)" if ver > cls.__msg_version__ else ""
            raise SchemaError(f"unknown schema version {name}/{ver}{newer}: this build reads {known}")
        if expected is not None and cls is not expected and old[0] is not expected:
            raise SchemaError(f"expected {type_name(expected)}, got {name}/{ver}")
        cls, upgrade = old[0], (None if expected is old[0] else old[1])
    elif expected is not None and cls is not expected:
        raise SchemaError(f"expected {type_name(expected)}, got {name}/{ver}")
    try:
        msg = _dec_body(cls, body, {})
    except _Err as e:
        _raise(f"{name}/{ver}", e)
    return msg if upgrade is None else upgrade(msg)


# ---------------------------------------------------------------- random values

CLASSES = sorted(_REGISTRY.values(), key=lambda c: c.__msg_name__)


def _letters_of(cls):
    out = []
    for _, (kind, extra) in _flat(cls.__msg_fields__):
        if kind == "arr":
            out += [s for s in extra.shape if isinstance(s, str) and s not in out]
    return out


def _flat(fields):
    for name, spec in fields:
        while spec[0] == "opt":
            spec = spec[1]
        yield name, spec


def _rand_arr(rng, name, spec: Arr, dims, lsize):
    shape = []
    for s in spec.shape:
        if s is None:
            shape.append(rng.choice([0, 1, 3, 70]))
        elif type(s) is int:
            shape.append(s)
        else:
            shape.append(dims.setdefault(s, rng.choice([0, 1, 2, 6, 9]) if lsize is None else lsize))
    dt = np.dtype(spec.dtype)
    if dt.kind == "f":
        a = np.asarray(np.random.default_rng(rng.randrange(1 << 30)).normal(size=shape), dt)
        if name.startswith("orientation") and a.shape[-1] == 4:
            a = a / np.linalg.norm(a, axis=-1, keepdims=True) if a.size else a
            a = np.nan_to_num(a, nan=0.5).astype(dt)
        if name == "times":
            a = np.arange(a.size, dtype=dt).reshape(shape)
    else:
        a = np.asarray(np.random.default_rng(rng.randrange(1 << 30)).integers(0, 200, size=shape), dt)
    return a


def _rand_value(rng, name, spec, dims, nlist):
    kind, extra = spec
    if kind == "float":
        return rng.choice([0.0, 1.5, 2.25, 1e300, 3.0, 0.5])
    if kind == "int":
        return rng.choice([0, 1, 7, 2**63 - 1, -5, 123456789])
    if kind == "bool":
        return rng.choice([True, False])
    if kind == "str":
        return rng.choice(["", "base", "tool", "open", "close", "position", "é"])
    if kind == "bytes":
        return bytes(rng.randrange(256) for _ in range(rng.choice([0, 3, 256])))
    if kind == "opt":
        return None if rng.random() < 0.3 else _rand_value(rng, name, extra, dims, nlist)
    if kind == "list":
        n = nlist if nlist is not None and extra[0] == "str" else rng.choice([0, 1, 2])
        return [_rand_value(rng, name, extra, dims, None) for _ in range(n)]
    if kind == "dict":
        return {f"k{i}": _rand_value(rng, name, extra, dims, None) for i in range(rng.choice([0, 2]))}
    if kind == "msg":
        return rand_msg(rng, extra)
    if kind == "arr":
        return _rand_arr(rng, name, extra, dims, None)
    raise AssertionError(kind)


def rand_msg(rng, cls):
    dims: dict = {}
    lets = _letters_of(cls)
    size = rng.choice([0, 1, 2, 6, 9])
    for L in lets:
        dims[L] = size if L in ("n", "k") else rng.choice([0, 1, 2, 5])
    nlist = dims.get("n", dims.get("k"))
    kw = {name: _rand_value(rng, name, spec, dims, nlist) for name, spec in cls.__msg_fields__}
    if cls.__msg_name__ == "pbd.Jog":
        kw["frame"] = rng.choice(["tool", "base", "tool", "x"])
    if cls.__msg_name__ == "pbd.GripperCommand":
        kw["action"] = rng.choice(["open", "close", "position", "nope"])
    if cls.__msg_name__ == "pbd.TaskCommand":
        from schemas.messages import TASK_COMMANDS

        kw["command"] = rng.choice([*TASK_COMMANDS, "nope"])
        if isinstance(kw.get("cycles"), int) and rng.random() < 0.8:
            kw["cycles"] = abs(kw["cycles"]) % 50 + 1
    if cls.__msg_name__ == "pbd.GripperEvent":
        kw["action"] = rng.choice(["open", "close", "close", "nope"])
    if cls.__msg_name__ == "pbd.Demonstration":
        kw["method"] = rng.choice(["kinesthetic", "teleoperation", "pendant", "teleoperation", "x"])
        q = kw["tcp_orientations"]
        if isinstance(q, np.ndarray) and q.ndim == 2 and q.shape[1] == 4 and q.size and rng.random() < 0.8:
            kw["tcp_orientations"] = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-9)
        g, r = kw["grasp_time_s"], kw["release_time_s"]
        if isinstance(g, float) and isinstance(r, float) and rng.random() < 0.8:
            kw["grasp_time_s"], kw["release_time_s"] = min(g, r), max(g, r)
    return cls(**kw)


def _bad_values(rng):
    return [
        None, True, False, np.bool_(True), 0, -3, 2**70, np.int64(4), np.int8(-2), np.uint16(9),
        1.5, float("nan"), float("inf"), -float("inf"), np.float64(2.5), np.float32(0.5), np.float64("nan"),
        "s", b"b", bytearray(b"ba"), memoryview(b"mv"), [], [1, 2, 3], [1.0, 2.0, 3.0], (1, 2, 3), ["a", 1],
        ["a", "b"], ("x", "y"), {"a": 1}, {}, object(),
        np.zeros(3), np.zeros(4), np.array([1.0, 0, 0, 0]), np.zeros(6), np.zeros((2, 3)), np.zeros((2, 4)),
        np.zeros(3, np.float32), np.zeros(3, np.int64), np.arange(3, dtype=np.int32), np.zeros(3, ">f8"),
        np.zeros(3, np.uint16), np.array([70000, 1]), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((4, 3))[:, 0],
        np.zeros((3, 4)).T, np.full(3, np.nan), np.full(100, np.inf), np.full(6, 1e308), np.zeros((480, 848), np.uint16),
        np.zeros((6, 2), np.uint16)[::2], np.array(3.0), np.array(["a"]), np.zeros(3, complex), np.matrix([[1.0, 0, 0]]),
        np.full((10, 10), 1e308), np.full((70, 3), np.nan, np.float32),
    ]


def _same(x, y, path="msg"):
    assert type(x) is type(y), path
    if hasattr(x, "__msg_fields__"):
        assert list(vars(x)) == list(vars(y)), path
        for name in vars(x):
            _same(getattr(x, name), getattr(y, name), f"{path}.{name}")
    elif isinstance(x, np.ndarray):
        assert (x.dtype, x.shape, x.flags.writeable, x.flags.c_contiguous) == \
            (y.dtype, y.shape, y.flags.writeable, y.flags.c_contiguous), path
        assert x.tobytes() == y.tobytes(), path
    elif isinstance(x, (list, tuple)):
        assert len(x) == len(y), path
        for i, (p, q) in enumerate(zip(x, y)):
            _same(p, q, f"{path}[{i}]")
    elif isinstance(x, dict):
        assert list(x) == list(y), path
        for k in x:
            _same(x[k], y[k], f"{path}.{k}")
    elif isinstance(x, float) and math.isnan(x):
        assert math.isnan(y), path
    else:
        assert x == y, path


def _outcome(fn, *args):
    try:
        return ("ok", fn(*args))
    except Exception as e:  # noqa: BLE001 - the exception is what is compared
        return ("err", type(e), str(e))


def _check_same(new, ref, what):
    assert new[0] == ref[0], (what, new, ref)
    if new[0] == "ok":
        _same(new[1], ref[1])
    else:
        assert new[1:] == ref[1:], what


def _pick(rng, values):
    v = rng.choice(values)
    return copy.deepcopy(v) if isinstance(v, (list, dict)) else v


def _mutate_msg(rng, msg, bad):
    """Replace one field somewhere in ``msg`` (in place) with a random value."""
    target = msg
    while True:
        names = [n for n, _ in target.__msg_fields__]
        name = rng.choice(names)
        cur = getattr(target, name)
        if hasattr(cur, "__msg_fields__") and rng.random() < 0.5:
            target = cur
            continue
        if isinstance(cur, list) and cur and rng.random() < 0.5:
            i = rng.randrange(len(cur))
            if hasattr(cur[i], "__msg_fields__"):
                target = cur[i]
                continue
            cur[i] = _pick(rng, bad)
            return
        setattr(target, name, _pick(rng, bad))
        return


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__msg_name__)
def test_encode_matches_reference(cls):
    rng = random.Random(zlib.crc32(cls.__msg_name__.encode()))
    bad = _bad_values(rng)
    for i in range(150):
        msg = rand_msg(rng, cls)
        if i % 3:
            for _ in range(rng.choice([1, 1, 2])):
                _mutate_msg(rng, msg, bad)
        ref = _outcome(ref_encode, msg)
        new = _outcome(encode, msg)
        _check_same(new, ref, f"encode {msg!r}"[:400])
        _check_same(_outcome(schemas.encoder(cls), msg), ref, f"encoder(cls) {msg!r}"[:400])  # per-output path


def _mutate_body(rng, body, bad):
    target = body
    while True:
        if not target:
            target["x"] = 1
            return
        k = rng.choice(list(target))
        if isinstance(target[k], dict) and rng.random() < 0.6:
            target = target[k]
            continue
        r = rng.random()
        if r < 0.15:
            del target[k]
        elif r < 0.25:
            target["extra_" + k] = 1
        elif r < 0.35 and isinstance(target[k], list) and target[k]:
            target[k][rng.randrange(len(target[k]))] = _pick(rng, bad)
        elif r < 0.45 and isinstance(target[k], bytes) and target[k]:
            b = bytearray(target[k])
            if rng.random() < 0.5:
                b[rng.randrange(len(b))] = 0xFF  # 0xFF.. bytes in a float are NaN
                b[-1] = 0x7F
                b[-2] = 0xF8
            else:
                del b[-1:]
            target[k] = bytes(b)
        else:
            target[k] = _pick(rng, bad)
        return


def _wire_bad(rng):
    out = [None, True, 0, -1, 2**63, 1.5, float("nan"), float("inf"), "s", "<f8", "|u1", b"xx", [], [1],
           [0, 3], [True], [-1], [2, 2], {}, {"d": "<f8"}, [1.0], ["a", 1], ["a"]]
    return out


def _encodable(rng, cls, n):
    """(message, its bytes) for those of ``n`` random messages of ``cls`` that encode."""
    for _ in range(n):
        msg = rand_msg(rng, cls)
        try:
            yield msg, ref_encode(msg)
        except SchemaError:
            continue


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__msg_name__)
def test_decode_matches_reference(cls):
    rng = random.Random(zlib.crc32(cls.__msg_name__.encode()))
    bad = _wire_bad(rng)
    n_ok = 0
    for i, (msg, data) in enumerate(_encodable(rng, cls, 200)):
        n_ok += 1
        if i % 4:
            body = msgpack.unpackb(data, raw=False)
            for _ in range(rng.choice([1, 1, 2])):
                _mutate_body(rng, body, bad)
            data = msgpack.packb(body, use_bin_type=True)
        expected = rng.choice([None, None, cls, CLASSES[0]])
        ref = _outcome(ref_decode, data, expected)
        new = _outcome(decode, data, expected)
        _check_same(new, ref, f"decode {cls.__msg_name__}: {msgpack.unpackb(data, raw=False)!r}"[:400])
        # and again, now that the tag is cached
        _check_same(_outcome(decode, data, expected), ref, "decode (cached)")
        # the per-input path: decoder(cls)(data) is decode(data, cls)
        _check_same(_outcome(schemas.decoder(cls), data), _outcome(ref_decode, data, cls), "decoder(cls)")
    for junk in (b"", b"\xc1", data[:-1], msgpack.packb([1, 2]), msgpack.packb({"_t": 3})):
        _check_same(_outcome(schemas.decoder(cls), junk), _outcome(ref_decode, junk, cls), f"decoder junk {junk!r}")
    assert n_ok > 20


def test_edge_cases_match_reference():
    from schemas.messages import Bytes, Header, JointState, PointCloud, Pose, Scalar

    msgs = [
        Scalar(header=Header(frame_id=np.str_("w")), value=np.float64(1.0)),
        Scalar(value=True), Scalar(value=2**1100), Scalar(value=10**400), Scalar(value=np.int64(3)),
        Scalar(value=float("nan")), Scalar(header=Header(stamp_ns=np.int64(5), seq=np.uint8(1))),
        Scalar(header=Header(stamp_ns=np.True_)), Scalar(unit="\ud800"),
        Bytes(data=bytearray(b"ab")), Bytes(data=memoryview(b"ab")), Bytes(data="ab"),
        Pose(position=[1, 2, 3]), Pose(position=(1.0, 2.0, 3.0)), Pose(position=np.arange(3)),
        Pose(orientation=np.array([2.0, 0, 0, 0])), Pose(position=np.full(3, 1e308)),
        JointState(name=["a"], position=np.zeros(1), velocity=np.zeros(2), effort=np.zeros(1)),
        JointState(name=["a", "b"], position=np.zeros(2), velocity=np.zeros((2, 2))[:, 0], effort=np.zeros(2)),
        JointState(name=("a",), position=[0.0], velocity=[0], effort=np.zeros(1, np.float32)),
        JointState(position=np.zeros(0), velocity=np.zeros(0), effort=np.zeros(0)),
        PointCloud(points=np.zeros((5, 3))), PointCloud(points=np.full((100, 3), np.nan, np.float32)),
        PointCloud(points=np.full((100, 3), 3e38, np.float32)), PointCloud(points=np.zeros((3, 3), np.float32).T),
        "not a message", Header,
    ]
    for m in msgs:
        _check_same(_outcome(encode, m), _outcome(ref_encode, m), repr(m)[:200])
    good = ref_encode(JointState(name=["a"], position=np.ones(1), velocity=np.ones(1), effort=np.ones(1)))
    datas = [good, b"", b"\xc1", msgpack.packb([1]), msgpack.packb({"_t": 3}), msgpack.packb({"_t": "pbd.JointState/01"}),
             msgpack.packb({"_t": "pbd.Nope/1"}), msgpack.packb({"_t": "pbd.JointState/x"}), good[:-3]]
    body = msgpack.unpackb(good)
    body["_t"] = "pbd.JointState/01"
    datas.append(msgpack.packb(body))
    for d in datas:
        for exp in (None, JointState, Pose):
            _check_same(_outcome(decode, d, exp), _outcome(ref_decode, d, exp), repr(d)[:200])


# ---------------------------------------------------------------- unusual specs
# Registered only while the test runs (other test modules list the registry).

class _XInner:
    a: float
    arr: F64("n")

    def __validate__(self):
        return "a must be >= 0" if self.a < 0 else None


class _XOuter:
    inner: _XInner
    maybe: _XInner | None
    items: list[_XInner]
    floats: list[float]
    ints: list[int]
    flags: list[bool]
    table: dict[str, float]
    nested: dict[str, list[int]]
    sq: F64("n", "n")
    cube: F32(2, None, "c")
    raw: U8(None)
    idx: I32("c")
    opt_arr: F64("c") | None
    flag: bool
    blob: bytes | None
    name: str | None


class _XPost:
    a: int = 0
    b: str = ""

    def __post_init__(self):
        self.seen = getattr(self, "seen", 0) + 1


class _XKw:
    a: int = 0
    b: float = dataclasses.field(default=0.0, kw_only=True)


class _XMid:
    inner: _XInner
    maybe: _XInner | None


class _XDeep:
    """Nested deeper than the generated code inlines; a shape letter of its own next to the inner ones'."""
    mid: _XMid
    mids: list[_XMid]
    pts: F64("n", 3)


def test_unusual_specs_match_reference():
    names = ["test.XInner", "test.XOuter", "test.XPost", "test.XKw", "test.XMid", "test.XDeep"]
    try:
        classes = [message(n, 1)(c) for n, c in zip(names, [_XInner, _XOuter, _XPost, _XKw, _XMid, _XDeep])]
        rng = random.Random(7)
        bad = _bad_values(rng) + [[[1]], {"a": [1, 2]}, {"a": 1.5, "b": float("nan")}, {1: 2.0}]
        wbad = _wire_bad(rng)
        for cls in classes:
            for i in range(300):
                msg = rand_msg(rng, cls)
                if i % 3:
                    _mutate_msg(rng, msg, bad)
                ref = _outcome(ref_encode, msg)
                _check_same(_outcome(encode, msg), ref, f"encode {msg!r}"[:400])
                if ref[0] != "ok":
                    continue
                data = ref[1]
                if i % 2:
                    body = msgpack.unpackb(data, raw=False)
                    _mutate_body(rng, body, wbad)
                    data = msgpack.packb(body, use_bin_type=True)
                ref = _outcome(ref_decode, data)
                _check_same(_outcome(decode, data), ref, f"decode {msgpack.unpackb(data, raw=False)!r}"[:400])
                _check_same(_outcome(schemas.decoder(cls), data), _outcome(ref_decode, data, cls), "decoder(cls)")
    finally:
        for n in names:
            _REGISTRY.pop(n, None)
            _TOP_DEC.pop(f"{n}/1", None)


# ---------------------------------------------------------------- wire encodings and format boundaries
# msgpack has several encodings of one value (an int in 1 to 9 bytes, a float as float32 or float64, a
# string, a map or an array with a wider length field). Decoding must not depend on which one a peer used,
# and encoding must give msgpack-python's own (the shortest) at every boundary.

def _wide(rng, o) -> bytes:
    """``o`` packed in randomly chosen wider msgpack encodings (still valid msgpack)."""
    import struct

    wide = rng.random() < 0.5
    if o is None or isinstance(o, bool) or not wide:
        if isinstance(o, (list, dict)):
            pass  # containers: recurse with a random header below
        else:
            return msgpack.packb(o, use_bin_type=True)
    if isinstance(o, int):
        return b"\xd3" + struct.pack(">q", o) if -2**63 <= o < 2**63 else b"\xcf" + struct.pack(">Q", o)
    if isinstance(o, float):
        if rng.random() < 0.5 and np.float32(o) == o:
            try:
                return b"\xca" + struct.pack(">f", o)
            except OverflowError:  # float32's largest values
                pass
        return b"\xcb" + struct.pack(">d", o)
    if isinstance(o, str):
        u = o.encode()
        return rng.choice([b"\xd9" + struct.pack(">B", len(u)) if len(u) < 256 else b"\xda" + struct.pack(">H", len(u)),
                           b"\xdb" + struct.pack(">I", len(u))]) + u
    if isinstance(o, bytes):
        return b"\xc6" + struct.pack(">I", len(o)) + o
    if isinstance(o, list):
        head = rng.choice([msgpack.packb([None] * len(o))[:1] if len(o) < 16 else None, b"\xdc" + struct.pack(">H", len(o)),
                           b"\xdd" + struct.pack(">I", len(o))]) or b"\xdd" + struct.pack(">I", len(o))
        return head + b"".join(_wide(rng, x) for x in o)
    if isinstance(o, dict):
        head = rng.choice([bytes([0x80 | len(o)]) if len(o) < 16 else None, b"\xde" + struct.pack(">H", len(o)),
                           b"\xdf" + struct.pack(">I", len(o))]) or b"\xdf" + struct.pack(">I", len(o))
        return head + b"".join(_wide(rng, k) + _wide(rng, v) for k, v in o.items())
    raise TypeError(type(o))


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__msg_name__)
def test_wide_wire_encodings_decode_as_msgpack_does(cls, codec_path):
    rng = random.Random(zlib.crc32(cls.__msg_name__.encode()) + 1)
    n = 0
    plan = core._cplan(cls, True) if codec_path == "ccodec" else None
    for msg, data in _encodable(rng, cls, 60):
        wide = _wide(rng, msgpack.unpackb(data, raw=False))
        if plan is not None:  # the compiled path takes every valid message itself, not hand it all back
            assert core._ccodec.encode(plan, msg) is not None
            assert core._ccodec.decode(plan, data) is not None and core._ccodec.decode(plan, wide) is not None
        _check_same(_outcome(schemas.decoder(cls), wide), _outcome(ref_decode, wide, cls), f"wide {wide!r}"[:300])
        _check_same(_outcome(decode, wide), _outcome(ref_decode, wide), "decode wide")
        n += 1
    assert n > 10


def test_format_boundaries_match_reference():
    from schemas.messages import Bytes, Header, JointState

    ints = [0, 1, 31, 32, 127, 128, 255, 256, 65535, 65536, 2**31 - 1, 2**31, 2**32 - 1, 2**32, 2**63 - 1, 2**63,
            2**64 - 1, 2**64, -1, -31, -32, -33, -127, -128, -129, -32767, -32768, -32769, -2**31, -2**31 - 1,
            -2**63, -2**63 - 1, 10**30]
    msgs = [Header(stamp_ns=i, seq=-i) for i in ints]
    msgs += [Header(frame_id="x" * n) for n in (0, 31, 32, 255, 256, 65535, 65536)]
    msgs += [Header(frame_id="é" * n) for n in (15, 16, 127, 128)]  # 2 bytes each in UTF-8
    msgs += [Bytes(data=b"\x01" * n) for n in (0, 255, 256, 65535, 65536)]
    msgs += [JointState(name=[f"j{i}" for i in range(n)], position=np.zeros(n), velocity=np.ones(n),
                        effort=np.full(n, -0.5)) for n in (0, 15, 16, 70000)]
    from schemas.messages import PointCloud

    for at in (0, 4095, 4096, 4097, 3 * 5000 - 1):  # the finite check goes by blocks of 4096 values
        for bad in (np.nan, np.inf, -np.inf):
            pts = np.ones((5000, 3), np.float32)
            pts.reshape(-1)[at] = bad
            msgs.append(PointCloud(points=pts))
            js = np.ones(5000)
            js[min(at, 4999)] = bad
            msgs.append(JointState(name=["j"] * 5000, position=js, velocity=np.ones(5000), effort=np.ones(5000)))
    for m in msgs:
        ref = _outcome(ref_encode, m)
        _check_same(_outcome(encode, m), ref, repr(m)[:120])
        _check_same(_outcome(schemas.encoder(type(m)), m), ref, "encoder(cls)")
        if ref[0] == "ok":
            _check_same(_outcome(schemas.decoder(type(m)), ref[1]), _outcome(ref_decode, ref[1], type(m)), "decoder")
        elif isinstance(m, PointCloud):  # the same values on the wire (as a careless peer would send them)
            raw = msgpack.packb({"header": {"stamp_ns": 0, "seq": 0, "frame_id": ""},
                                 "points": {"d": "<f4", "s": list(m.points.shape), "b": m.points.tobytes()},
                                 "_t": type_name(PointCloud)}, use_bin_type=True)
            _check_same(_outcome(schemas.decoder(PointCloud), raw), _outcome(ref_decode, raw, PointCloud), "decoder")


def test_mutated_bytes_decode_as_reference():
    """Byte-level damage (flipped, cut, inserted bytes) anywhere in valid messages: the per-input decoder gives
    the reference's message or error. The compiled path parses raw bytes, so this is its memory-safety test."""
    rng = random.Random(11)
    n = 0
    while n < 3000:
        cls = rng.choice(CLASSES)
        try:
            data = bytearray(ref_encode(rand_msg(rng, cls)))
        except SchemaError:
            continue
        for _ in range(rng.choice([1, 1, 2, 4])):
            i = rng.randrange(len(data))
            op = rng.random()
            if op < 0.5:
                data[i] = rng.randrange(256)
            elif op < 0.7:
                del data[i:i + rng.randrange(1, 9)]
            elif op < 0.9:
                data[i:i] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 5)))
            else:
                del data[i:]
            if not data:
                break
        data = bytes(data)
        _check_same(_outcome(schemas.decoder(cls), data), _outcome(ref_decode, data, cls), f"{cls.__name__} {data!r}"[:300])
        n += 1
