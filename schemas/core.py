"""Typed, versioned, self-describing messages with a validating msgpack codec.

A message type is a dataclass decorated with :func:`message`, which gives it a
name and a version (``pbd.JointState/1``). Its fields are annotated with

* ``float`` (must be finite), ``int``, ``bool``, ``str``, ``bytes``;
* another message type (nested, encoded without its own type tag);
* ``list[T]`` or ``dict[str, T]`` of the above;
* ``T | None`` for an optional field;
* an array: ``Arr("<f8", (3,))`` used as ``Annotated[np.ndarray, Arr(...)]``
  (helpers :func:`F64`, :func:`F32`, :func:`U16`, ...). A shape entry is an
  int (fixed), ``None`` (any) or a letter (any, but equal wherever the same
  letter appears in the message, e.g. ``("n",)`` for joint vectors).

Wire format: a msgpack map ``{"_t": "pbd.Name/version", field: value, ...}``.
Arrays travel as ``{"d": dtype, "s": shape, "b": raw little-endian bytes}``,
never as lists. Decoding checks every field's type, shape and finiteness and
raises :class:`SchemaError` naming the message and the field.

Conventions: SI units; quaternions are (w, x, y, z); a pose's
``header.frame_id`` is the frame it is expressed in.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import threading
import typing
from typing import Annotated, Any, get_args, get_origin, get_type_hints

import msgpack
import numpy as np

try:  # the compiled fast path (schemas/_ccodec.c); without it, the same codec runs in Python only
    from . import _ccodec
except ImportError:  # not built on this machine
    _ccodec = None

__all__ = [
    "Arr", "F64", "F32", "U16", "U8", "I32", "SchemaError", "message", "encode", "decode",
    "json_schema", "registry", "type_name", "peek_type", "Rule", "same_len", "max_len", "legacy",
    "legacy_versions",
]


class SchemaError(ValueError):
    """A message failed validation; the text names the type and the field."""


@dataclasses.dataclass(frozen=True)
class Arr:
    """Array field spec: numpy dtype string, shape (int | None | letter), finite check."""

    dtype: str
    shape: tuple
    finite: bool = True

    def __post_init__(self):
        object.__setattr__(self, "dtype", np.dtype(self.dtype).newbyteorder("<").str)


def F64(*shape, finite=True):
    return Annotated[np.ndarray, Arr("<f8", shape, finite)]


def F32(*shape, finite=True):
    return Annotated[np.ndarray, Arr("<f4", shape, finite)]


def U16(*shape):
    return Annotated[np.ndarray, Arr("<u2", shape, False)]


def U8(*shape):
    return Annotated[np.ndarray, Arr("|u1", shape, False)]


def I32(*shape):
    return Annotated[np.ndarray, Arr("<i4", shape, False)]


_REGISTRY: dict[str, type] = {}


def registry() -> dict[str, type]:
    """Name (without version) -> message class, for every registered type."""
    return dict(_REGISTRY)


def type_name(cls_or_msg) -> str:
    """``pbd.Name/version`` of a message class or instance."""
    cls = cls_or_msg if isinstance(cls_or_msg, type) else type(cls_or_msg)
    return f"{cls.__msg_name__}/{cls.__msg_version__}"


# ---------------------------------------------------------------- field specs
# A compiled spec is a tuple: (kind, extra). kinds: float int bool str bytes msg
# list dict opt arr.

def _compile(tp) -> tuple:
    origin = get_origin(tp)
    if origin is Annotated:
        base, *meta = get_args(tp)
        for m in meta:
            if isinstance(m, Arr):
                return ("arr", m)
        return _compile(base)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) != 1 or len(get_args(tp)) != 2:
            raise TypeError(f"only `T | None` unions are supported, got {tp}")
        return ("opt", _compile(args[0]))
    if origin is list:
        (a,) = get_args(tp)
        return ("list", _compile(a))
    if origin is dict:
        k, v = get_args(tp)
        if k is not str:
            raise TypeError("dict keys must be str")
        return ("dict", _compile(v))
    if tp is float:
        return ("float", None)
    if tp is int:
        return ("int", None)
    if tp is bool:
        return ("bool", None)
    if tp is str:
        return ("str", None)
    if tp is bytes:
        return ("bytes", None)
    if isinstance(tp, type) and hasattr(tp, "__msg_fields__"):
        return ("msg", tp)
    raise TypeError(f"unsupported field type {tp!r}")


# ---------------------------------------------------------------- shape rules
# What a field annotation cannot say (a list of names as long as an array's rows) a message states
# as rules, declared with the type: ``@message("pbd.JointServo", 1, rules=(same_len("joint_names",
# "position"),))``. The rules run in decode and encode on both codec paths (they become part of the
# class's ``__validate__``, which the generated and the compiled codecs both call) and are listed in
# the JSON schema (``x-pbd-rules``), so a message that breaks one is a SchemaError at decoding.

class Rule:
    """A shape rule of a message type: ``check(msg) -> error text | None``; ``text`` states it."""

    text = ""

    def check(self, msg) -> str | None:
        raise NotImplementedError


def _size(msg, ref: str) -> tuple[int, str]:
    """(size, description) of ``ref``: ``"field"`` (length of a list or axis 0 of an array) or
    ``"field[axis]"`` (that axis of an array field)."""
    name, _, ax = ref.partition("[")
    v = getattr(msg, name)
    if ax:
        axis = int(ax.rstrip("]"))
        return int(np.shape(v)[axis]), f"{name} axis {axis}"
    return len(v), name


class same_len(Rule):
    """The fields named have equal length (``"field"``: a list's length or an array's rows;
    ``"field[1]"``: an array's axis 1); a None optional field is skipped."""

    def __init__(self, *refs: str):
        if len(refs) < 2:
            raise TypeError("same_len needs two or more fields")
        self.refs = refs
        self.text = "equal length: " + ", ".join(refs)

    def check(self, msg):
        sizes = []
        for ref in self.refs:
            if getattr(msg, ref.partition("[")[0]) is None:
                continue
            sizes.append(_size(msg, ref))
        for n, what in sizes[1:]:
            if n != sizes[0][0]:
                return f"{sizes[0][1]} has {sizes[0][0]} entries but {what} has {n} (rule: {self.text})"
        return None


class max_len(Rule):
    """The field named (as for :class:`same_len`) holds at most ``n`` entries: a documented bound
    on what one message may carry."""

    def __init__(self, ref: str, n: int):
        self.ref, self.n = ref, int(n)
        self.text = f"at most {self.n} entries: {ref}"

    def check(self, msg):
        if getattr(msg, self.ref.partition("[")[0]) is None:
            return None
        k, what = _size(msg, self.ref)
        return f"{what} has {k} entries, more than the {self.n} allowed" if k > self.n else None


def _with_rules(cls, rules):
    own = cls.__dict__.get("__validate__")
    checks = tuple(r.check for r in rules)

    def __validate__(self):
        for c in checks:
            err = c(self)
            if err:
                return err
        return own(self) if own is not None else None

    __validate__.__doc__ = "Shape rules (" + "; ".join(r.text for r in rules) + ") then the type's own checks."
    cls.__validate__ = __validate__


_LEGACY: dict[tuple[str, int], tuple[type, Any]] = {}  # (name, old version) -> (class, upgrade to current)


def message(name: str, version: int, rules: tuple = (), supersedes: tuple = ()):
    """Class decorator: make a dataclass a registered, versioned message type.

    ``rules``: shape rules (:class:`same_len`, :class:`max_len`) checked at encode and decode.
    ``supersedes``: ``(old_class, upgrade)`` pairs for earlier versions of this type (classes made with
    :func:`legacy`): a payload tagged with an old version decodes as the old class and is handed on
    upgraded to this one (``upgrade(old) -> new``), so old recordings still read.
    A published ``name/version`` never changes (tests/fixtures/schemas.json holds every one): a new
    or changed field is a new version."""

    def wrap(cls):
        cls = _declare(cls, name, version, rules)
        if name in _REGISTRY and _REGISTRY[name] is not cls:
            raise TypeError(f"message type {name} registered twice")
        _REGISTRY[name] = cls
        for old, upgrade in supersedes:
            if old.__msg_name__ != name or old.__msg_version__ >= version:
                raise TypeError(f"{type_name(old)} cannot be an earlier version of {name}/{version}")
            _LEGACY[(name, old.__msg_version__)] = (old, upgrade)
        return cls

    return wrap


def legacy(name: str, version: int, rules: tuple = ()):
    """Class decorator for an earlier version of a message type, kept to read old recordings: a
    message class that is not registered (its current version names it in ``supersedes``)."""
    return lambda cls: _declare(cls, name, version, rules)


def _declare(cls, name, version, rules):
    cls = dataclasses.dataclass(cls)
    hints = get_type_hints(cls, globalns=vars(sys.modules[cls.__module__]), include_extras=True)
    fields = []
    for f in dataclasses.fields(cls):
        fields.append((f.name, _compile(hints[f.name])))
    cls.__msg_name__ = name
    cls.__msg_version__ = version
    cls.__msg_fields__ = tuple(fields)
    cls.__msg_rules__ = tuple(rules)
    if rules:
        _with_rules(cls, rules)
    return cls


def legacy_versions() -> dict[str, type]:
    """``pbd.Name/old_version`` -> class, for every earlier version this build still reads."""
    return {f"{n}/{v}": c for (n, v), (c, _) in _LEGACY.items()}


# ---------------------------------------------------------------- codecs
# Each field spec is compiled once into an encoder and a decoder closure. They
# take (value, dims) and raise _Err(text) without a path; each enclosing level
# prepends its field name while the error unwinds, so the success path never
# formats a string.

class _Err(Exception):
    def __init__(self, text):
        self.text, self.parts = text, []


def _num_ok(v):
    return isinstance(v, (float, int, np.floating, np.integer)) and not isinstance(v, (bool, np.bool_))


def _mk_codec(spec):
    kind, extra = spec
    isfinite = math.isfinite
    if kind == "float":
        def enc(v, dims):
            if not _num_ok(v):
                raise _Err(f"expected float, got {type(v).__name__}")
            v = float(v)
            if not isfinite(v):
                raise _Err(f"must be finite, got {v}")
            return v

        def dec(v, dims):
            if type(v) is not float and (type(v) is not int):
                raise _Err(f"expected float, got {type(v).__name__}")
            if not isfinite(v):
                raise _Err(f"must be finite, got {v}")
            return float(v)
        return enc, dec
    if kind in ("int", "bool", "str", "bytes"):
        want = {"int": int, "bool": bool, "str": str, "bytes": bytes}[kind]

        def enc(v, dims):
            if kind == "int":
                if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
                    raise _Err(f"expected int, got {type(v).__name__}")
                return int(v)
            if kind == "bool":
                if not isinstance(v, (bool, np.bool_)):
                    raise _Err(f"expected bool, got {type(v).__name__}")
                return bool(v)
            if kind == "bytes":
                if not isinstance(v, (bytes, bytearray, memoryview)):
                    raise _Err(f"expected bytes, got {type(v).__name__}")
                return v
            if not isinstance(v, str):
                raise _Err(f"expected str, got {type(v).__name__}")
            return v

        def dec(v, dims):
            if type(v) is not want:
                raise _Err(f"expected {kind}, got {type(v).__name__}")
            return v
        return enc, dec
    if kind == "opt":
        ie, id_ = _mk_codec(extra)
        return (lambda v, dims: None if v is None else ie(v, dims)), (lambda v, dims: None if v is None else id_(v, dims))
    if kind in ("list", "dict"):
        ie, id_ = _mk_codec(extra)
        tname = "list" if kind == "list" else "map"
        ctype = list if kind == "list" else dict

        def wrap(fn, i, x, dims):
            try:
                return fn(x, dims)
            except _Err as e:
                e.parts.insert(0, f"[{i}]" if kind == "list" else f".{i}")
                raise

        if kind == "list":
            def enc(v, dims):
                if not isinstance(v, (list, tuple)):
                    raise _Err(f"expected list, got {type(v).__name__}")
                return [wrap(ie, i, x, dims) for i, x in enumerate(v)]

            def dec(v, dims):
                if type(v) is not list:
                    raise _Err(f"expected list, got {type(v).__name__}")
                return [wrap(id_, i, x, dims) for i, x in enumerate(v)]
        else:
            def enc(v, dims):
                if not isinstance(v, dict):
                    raise _Err(f"expected dict, got {type(v).__name__}")
                return {str(k): wrap(ie, k, x, dims) for k, x in v.items()}

            def dec(v, dims):
                if type(v) is not ctype:
                    raise _Err(f"expected {tname}, got {type(v).__name__}")
                return {k: wrap(id_, k, x, dims) for k, x in v.items()}
        return enc, dec
    if kind == "msg":
        cls = extra

        def enc(v, dims):
            if not isinstance(v, cls):
                raise _Err(f"expected {cls.__msg_name__}, got {type(v).__name__}")
            return _enc_body(v, {})

        def dec(v, dims):
            if type(v) is not dict:
                raise _Err(f"expected map for {cls.__msg_name__}, got {type(v).__name__}")
            return _dec_body(cls, v, {})
        return enc, dec
    if kind == "arr":
        want_dt = np.dtype(extra.dtype)
        finite = extra.finite and want_dt.kind == "f"
        ndim = len(extra.shape)

        def enc(v, dims):
            a = v if isinstance(v, np.ndarray) else np.asarray(v)
            if a.dtype != want_dt:
                # lossless casts only, plus float64 -> float32 (point clouds); never wrap integers
                if a.dtype.kind in "biuf" and (np.can_cast(a.dtype, want_dt, "safe")
                                               or (a.dtype.kind == "f" and want_dt.kind == "f")):
                    a = a.astype(want_dt)
                elif a.dtype.kind in "iu" and want_dt.kind in "iu" and (
                        a.size == 0 or (np.iinfo(want_dt).min <= a.min() and a.max() <= np.iinfo(want_dt).max)):
                    a = a.astype(want_dt)  # integers that fit
                else:
                    raise _Err(f"expected dtype {extra.dtype}, got {a.dtype.str}")
            _check_shape(a.shape, extra, dims)
            if finite and a.size and not np.isfinite(a).all():
                raise _Err("must be finite (contains NaN or inf)")
            return {"d": extra.dtype, "s": list(a.shape), "b": np.ascontiguousarray(a).reshape(-1).view(np.uint8).data}

        def dec(v, dims):
            if type(v) is not dict or len(v) != 3:
                raise _Err("expected array map with keys d, s, b")
            try:
                d, s, b = v["d"], v["s"], v["b"]
            except KeyError:
                raise _Err("expected array map with keys d, s, b") from None
            if d != extra.dtype:
                raise _Err(f"expected dtype {extra.dtype}, got {d!r}")
            if type(s) is not list or len(s) != ndim or not all(type(x) is int and x >= 0 for x in s):
                raise _Err(f"expected shape {_fmt_shape(extra.shape)} as a list of {ndim} non-negative ints, got {s!r}")
            if type(b) is not bytes:
                raise _Err("array data must be bytes")
            _check_shape(s, extra, dims)
            n = 1
            for x in s:
                n *= x
            if len(b) != n * want_dt.itemsize:
                raise _Err(f"{len(b)} data bytes for shape {tuple(s)} of {d} (need {n * want_dt.itemsize})")
            a = np.frombuffer(b, dtype=want_dt).reshape(s)
            if finite and n and not np.isfinite(a).all():
                raise _Err("must be finite (contains NaN or inf)")
            return a
        return enc, dec
    raise AssertionError(kind)


def _check_shape(shape, spec: Arr, dims):
    if len(shape) != len(spec.shape):
        raise _Err(f"expected {len(spec.shape)}-d array of shape {_fmt_shape(spec.shape)}, got shape {tuple(shape)}")
    for got, want in zip(shape, spec.shape):
        if want is None:
            continue
        if type(want) is int:
            if got != want:
                raise _Err(f"expected shape {_fmt_shape(spec.shape)}, got {tuple(shape)}")
        else:
            prev = dims.setdefault(want, got)
            if prev != got:
                raise _Err(f"dimension '{want}' is {got} here but {prev} elsewhere in the message")


def _fmt_shape(shape):
    return "(" + ", ".join("*" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def _codecs(cls):
    c = cls.__dict__.get("_pbd_codecs")
    if c is None:
        c = tuple((name, *_mk_codec(spec)) for name, spec in cls.__msg_fields__)
        cls._pbd_codecs = c
        cls._pbd_names = frozenset(n for n, _ in cls.__msg_fields__) | {"_t"}
    return c


# ---------------------------------------------------------------- generated codecs
# The closures above define the behaviour. For speed, each message class also
# gets an encoder and a decoder generated as Python source (once per class):
# the loop over fields is unrolled, and each field first tries an inline fast
# path that is equivalent to its closure for the common exact types (``type(v)
# is float`` and finite, a C-contiguous ndarray of the exact dtype, ...). Any
# other value goes to the field's closure, so acceptance (numpy scalars, lists
# for arrays, lossless casts), results and error texts are those of the
# closures. Shape letters live in locals and are handed to a closure as a
# ``dims`` dict (and read back) when it has to run.

_SMALL = 64  # arrays up to this size are checked for finiteness via Python floats


def _letters(spec, out):
    kind, extra = spec
    if kind == "arr":
        for s in extra.shape:
            if s is not None and type(s) is not int and s not in out:
                out.append(s)
    elif kind in ("opt", "list", "dict"):
        _letters(extra, out)
    return out


def _ident(n):
    return n.isidentifier() and not __import__("keyword").iskeyword(n)


def _init_mode(cls):
    """How decode builds an instance: "set" (``__new__`` + attribute stores,
    only for a plain dataclass ``__init__``), "pos" or "kw" (call the class)."""
    import inspect

    names = [n for n, _ in cls.__msg_fields__]
    try:
        params = list(inspect.signature(cls.__init__).parameters.values())[1:]
    except (TypeError, ValueError):
        return "kw"
    pos = ([p.name for p in params] == names
           and all(p.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD for p in params))
    if not pos:
        return "kw"
    dp = getattr(cls, "__dataclass_params__", None)
    init = cls.__dict__.get("__init__")
    if (dp is not None and not dp.frozen and init is not None and cls.__new__ is object.__new__
            and not hasattr(cls, "__post_init__") and "__slots__" not in cls.__dict__
            and getattr(getattr(init, "__code__", None), "co_filename", None) == "<string>"
            and init.__qualname__ == f"{cls.__qualname__}.__init__"
            and all(f.init for f in dataclasses.fields(cls)) and all(_ident(n) for n in names)):
        return "set"
    return "pos"


class _Src:
    def __init__(self):
        self.lines, self.ns, self.ind = [], {}, 1

    def __call__(self, line):
        self.lines.append("    " * self.ind + line)

    def const(self, prefix, value):
        key = f"{prefix}{len(self.ns)}"
        self.ns[key] = value
        return key


def _fallback(src, fn, lets, lv, label, var="v"):
    """Run a field's closure on ``var`` (dims rebuilt from / written back to locals)."""
    if lets:
        src("dims = {}")
        for L in lets:
            src(f"if {lv[L]} is not None: dims[{L!r}] = {lv[L]}")
        arg = "dims"
    else:
        arg = "{}"
    src("try:")
    src(f"    {var} = {fn}({var}, {arg})")
    src("except _Err as e:")
    src(f"    e.parts.insert(0, {label!r})")
    src("    raise")
    for L in lets:
        src(f"{lv[L]} = dims.get({L!r})")


_SCALAR_ENC = {"float": "type({v}) is float and {v} - {v} == 0.0", "int": "type({v}) is int",
               "bool": "type({v}) is bool", "str": "type({v}) is str", "bytes": "type({v}) is bytes"}
_SCALAR_DEC = dict(_SCALAR_ENC)


def _shape_fast(src, spec: Arr, lv, svar, dec):
    """Emit ``ok = <shape matches>`` for shape entries s0..s{n-1}; binds nothing."""
    conds = []
    for j, want in enumerate(spec.shape):
        if dec:
            conds.append(f"type(s{j}) is int and s{j} >= 0")
        if want is None:
            continue
        if type(want) is int:
            conds.append(f"s{j} == {want}")
        elif want in spec.shape[:j]:
            conds.append(f"s{j} == s{spec.shape.index(want)}")
        else:
            conds.append(f"({lv[want]} is None or s{j} == {lv[want]})")
    return " and ".join(conds) or "True"


def _bind_letters(src, spec: Arr, lv):
    done = set()
    for j, want in enumerate(spec.shape):
        if want is not None and type(want) is not int and want not in done:
            done.add(want)
            src(f"{lv[want]} = s{j}")


def _finite_fast(src, spec: Arr, var):
    """Emit code setting ``ok`` to whether ``var`` is all finite (True may be
    conservative: False only sends the field to its closure)."""
    nd = len(spec.shape)
    src("n = " + " * ".join(f"s{j}" for j in range(nd)))  # the size, from the checked shape
    if nd <= 2:
        src(f"if n <= {_SMALL}:")
        # a sum over Python floats is finite only if every element is
        src(f"    t = sum({var}.tolist())" if nd == 1 else f"    t = sum(map(sum, {var}.tolist()))")
        src("    ok = t - t == 0.0")
        src("else:")
        src(f"    ok = bool(_isfinite({var}).all())")
    else:
        src(f"ok = n == 0 or bool(_isfinite({var}).all())")


def _arr_enc_fast(src, spec: Arr, lv):
    dt = src.const("DT", np.dtype(spec.dtype))
    nd = len(spec.shape)
    finite = spec.finite and np.dtype(spec.dtype).kind == "f"
    src("ok = False")
    src(f"if type(v) is _ndarray and ((dt := v.dtype) is {dt} or dt == {dt}) and v.flags.c_contiguous:")
    src.ind += 1
    src("s = v.shape")
    src(f"if len(s) == {nd}:")
    src.ind += 1
    src(", ".join(f"s{j}" for j in range(nd)) + ", = s")
    src(f"ok = {_shape_fast(src, spec, lv, 's', False)}")
    if finite:
        src("if ok:")
        src.ind += 1
        _finite_fast(src, spec, "v")
        src.ind -= 1
    src.ind -= 2
    src("if ok:")
    src.ind += 1
    _bind_letters(src, spec, lv)
    src(f"v = {{'d': {spec.dtype!r}, 's': [{', '.join(f's{j}' for j in range(nd))}], 'b': v.data}}")
    src.ind -= 1


def _arr_dec_fast(src, spec: Arr, lv):
    want_dt = np.dtype(spec.dtype)
    dt = src.const("DT", want_dt)
    nd = len(spec.shape)
    finite = spec.finite and want_dt.kind == "f"
    src("ok = False")
    src(f"if type(v) is dict and len(v) == 3 and v.get('d') == {spec.dtype!r} and type(s := v.get('s')) is list "
        f"and len(s) == {nd} and type(b := v.get('b')) is bytes:")
    src.ind += 1
    src(", ".join(f"s{j}" for j in range(nd)) + ", = s")
    size = " * ".join(f"s{j}" for j in range(nd))
    src(f"if {_shape_fast(src, spec, lv, 's', True)} and len(b) == {size} * {want_dt.itemsize}:")
    src.ind += 1
    src(f"a = _frombuffer(b, dtype={dt})" + ("" if nd == 1 else f".reshape({', '.join(f's{j}' for j in range(nd))})"))
    if finite:
        _finite_fast(src, spec, "a")
    else:
        src("ok = True")
    src.ind -= 2
    src("if ok:")
    src.ind += 1
    _bind_letters(src, spec, lv)
    src("v = a")
    src.ind -= 1


def _list_fast(src, spec, table):
    cond = table[spec[0]].format(v="x")
    src("ok = type(v) is list")
    src("if ok:")
    src("    for x in v:")
    src(f"        if not ({cond}):")
    src("            ok = False")
    src("            break")


def _field_code(src, spec, fn, lets, lv, label, dec, depth):
    """Emit code turning local ``v`` into the field's encoded/decoded value (``depth``: how deep in inlined
    nested messages this field is)."""
    kind, extra = spec
    table = _SCALAR_DEC if dec else _SCALAR_ENC
    if kind == "opt":
        src("if v is not None:")
        src.ind += 1
        _field_code(src, extra, fn, lets, lv, label, dec, depth)
        src.ind -= 1
        return
    if kind in table:
        src(f"if not ({table[kind].format(v='v')}):")
        src.ind += 1
        _fallback(src, fn, lets, lv, label)
        src.ind -= 1
        return
    if kind == "msg":
        sub = src.const("C", extra)
        if depth < _INLINE_DEPTH and extra not in _GEN_BUSY:
            # the nested message's own unrolled code, inline (its locals prefixed); anything but a map (a
            # decode) or an instance of exactly its class (an encode) goes to the field's closure
            _GEN_BUSY.add(extra)
            try:
                src("try:")
                src(f"    if type(v) is {'dict' if dec else sub}:")
                src.ind += 2
                a = f"a{depth + 1}"
                src(f"{a} = v")
                res = _emit_msg(src, extra, dec, a, f"n{depth + 1}_", depth + 1, tagged=False)
                src(f"v = {res}")
                src.ind -= 2
                src("    else:")
                src(f"        v = {fn}(v, {{}})")
                src("except _Err as e:")
                src(f"    e.parts.insert(0, {label!r})")
                src("    raise")
            finally:
                _GEN_BUSY.discard(extra)
            return
        subfn = src.const("M", _gen_codec_ref(extra, dec))
        src("try:")
        if dec:
            src(f"    v = {subfn}(v) if type(v) is dict else {fn}(v, {{}})")
        else:
            src(f"    v = {subfn}(v) if type(v) is {sub} else {fn}(v, {{}})")
        src("except _Err as e:")
        src(f"    e.parts.insert(0, {label!r})")
        src("    raise")
        return
    if kind == "arr":
        (_arr_dec_fast if dec else _arr_enc_fast)(src, extra, lv)
    elif kind == "list" and extra[0] in table:
        _list_fast(src, extra, table)
    else:
        _fallback(src, fn, lets, lv, label)
        return
    src("if not ok:")
    src.ind += 1
    _fallback(src, fn, lets, lv, label)
    src.ind -= 1


_GEN: dict = {}          # (cls, dec, top) -> generated function
_GEN_BUSY: set = set()   # classes being generated (guards self-reference)
_GEN_LOCK = threading.RLock()


def _gen_codec_ref(cls, dec):
    """The body codec of a nested class for a generated function to call."""
    if cls in _GEN_BUSY:  # a class containing itself: go through the dispatcher
        return (lambda body: _dec_body(cls, body, {})) if dec else (lambda msg: _enc_body(msg, {}))
    return _gen(cls, dec, False)


def _gen(cls, dec: bool, top: bool):
    """Generate (once) a class's body encoder ``enc(msg) -> dict`` / decoder
    ``dec(body) -> msg`` (raising _Err), or with ``top`` the full
    ``encode(msg) -> bytes`` / ``decode(body) -> msg`` (raising SchemaError);
    ``top="data"`` (decode only): ``decode(data, cls)`` itself, unpacking included."""
    key = (cls, dec, top)
    fn = _GEN.get(key)
    if fn is not None:
        return fn
    with _GEN_LOCK:  # one generation at a time, so _GEN_BUSY is this thread's chain
        fn = _GEN.get(key)
        if fn is None:
            _codecs(cls)
            _GEN_BUSY.add(cls)
            try:
                fn = _gen_fn(cls, dec, top)
            finally:
                _GEN_BUSY.discard(cls)
            _GEN[key] = fn
    return fn


_INLINE_DEPTH = 2  # nested messages are inlined into the generated code of the enclosing one up to this depth

# ---------------------------------------------------------------- compiled fast path
# The top-level encode and the per-class decoder first offer the message to schemas/_ccodec.c, which walks a
# "plan" of the class (below) and handles the common exact cases in one pass, unpacking and validating
# without building the intermediate maps. It returns None for anything it does not handle exactly as the
# Python path would (casts, bad values, unusual wire bytes), and the Python path then runs as before; so it
# never changes what is accepted, produced or reported, only how fast (tests/test_codec_speed_parity.py).
# PBD_CCODEC=0 in the environment, or set_ccodec(False), runs the Python path alone.

_CCODEC_ON = _ccodec is not None and os.environ.get("PBD_CCODEC", "1") != "0"
_K = {"int": 0, "float": 1, "bool": 2, "str": 3, "bytes": 4, "opt": 5, "list": 6, "dict": 7, "msg": 8, "arr": 9}


class _NoPlan(Exception):
    """A class the compiled path does not cover (it keeps the Python path)."""


def _ckind(spec, lets):
    kind, extra = spec
    if kind in ("opt", "list", "dict"):
        return (_K[kind], _ckind(extra, lets))
    if kind == "msg":
        return (_K[kind], _cplan(extra, False))
    if kind == "arr":
        dt = np.dtype(extra.dtype)
        fk = 0
        if extra.finite and dt.kind == "f":
            if dt.itemsize not in (4, 8):
                raise _NoPlan(f"finite check of {dt}")
            fk = dt.itemsize
        shape = tuple(-1 if d is None else d if type(d) is int else -2 - lets.index(d) for d in extra.shape)
        if len(shape) > 8 or len(lets) > 16:
            raise _NoPlan("array of more than 8 dimensions or message of more than 16 shape letters")
        return (_K[kind], extra.dtype, dt, dt.itemsize, fk, shape)
    return (_K[kind],)


def _cplan(cls, top: bool) -> tuple:
    """The compiled path's description of a message class (layout: schemas/_ccodec.c)."""
    lets: list = []
    for _, spec in cls.__msg_fields__:
        _letters(spec, lets)
    if len(cls.__msg_fields__) > 64:
        raise _NoPlan("more than 64 fields")
    mode = {"set": 0, "pos": 1, "kw": 2}[_init_mode(cls)]
    return (cls, mode, tuple(n for n, _ in cls.__msg_fields__),
            tuple(_ckind(spec, lets) for _, spec in cls.__msg_fields__),
            hasattr(cls, "__validate__"), type_name(cls) if top else None, len(lets))


def set_ccodec(enabled: bool) -> bool:
    """Use the compiled fast path (where it is built) or the Python path alone; returns whether it is in
    use. Codecs generated before the call keep the path they were generated with: callers that hold one
    (``encoder``, ``decoder``, a running node) get the new path only from a new call."""
    global _CCODEC_ON
    with _GEN_LOCK:
        _CCODEC_ON = bool(enabled) and _ccodec is not None
        _GEN.clear()
        _TOP_ENC.clear()
        _TOP_DEC.clear()
    return _CCODEC_ON


def ccodec_in_use() -> bool:
    return _CCODEC_ON



def _emit_msg(src, cls, dec, arg, pfx, depth, tagged):
    """Emit the unrolled code of one message class on local ``arg`` (a body map to decode, or an instance
    to encode); its locals are prefixed with ``pfx``, so a nested message inlined into an enclosing one keeps
    its own. ``tagged``: the map is known to hold ``_t``. Returns the result's expression: the decoded
    instance's local, or the encoded body's map literal (without ``_t``)."""
    codecs = _codecs(cls)
    allets: list = []
    for name, spec in cls.__msg_fields__:
        _letters(spec, allets)
    lv = {L: f"{pfx}d{i}" for i, L in enumerate(allets)}
    for L in allets:
        src(f"{lv[L]} = None")
    outs = []
    for i, ((name, spec), (_, enc_fn, dec_fn)) in enumerate(zip(cls.__msg_fields__, codecs)):
        fn = src.const("F", dec_fn if dec else enc_fn)
        label = "." + name
        if dec:
            src("try:")
            src(f"    v = {arg}[{name!r}]")
            src("except KeyError:")
            src("    e = _Err('missing field')")
            src(f"    e.parts.insert(0, {label!r})")
            src("    raise e from None")
        else:
            src(f"v = getattr({arg}, {name!r})" if not _ident(name) else f"v = {arg}.{name}")
        _field_code(src, spec, fn, _letters(spec, []), lv, label, dec, depth)
        src(f"{pfx}f{i} = v")
        outs.append((name, f"{pfx}f{i}"))
    n = len(outs)
    if dec:
        names = src.const("NAMES", cls._pbd_names)
        src(f"if len({arg}) > {n + 1}:" if tagged else f"if len({arg}) > {n} + ('_t' in {arg}):")
        src(f"    raise _Err(f'unknown field(s) {{sorted(set({arg}) - {names})}}')")
        c = src.const("CLS", cls)
        obj = f"{pfx}m"
        mode = _init_mode(cls)
        if mode == "set":
            src(f"{obj} = _new({c})")
            for name, f in outs:
                src(f"{obj}.{name} = {f}")
        elif mode == "pos":
            src(f"{obj} = {c}({', '.join(f for _, f in outs)})")
        else:
            src(f"{obj} = {c}(**{{{', '.join(f'{name!r}: {f}' for name, f in outs)}}})")
    else:
        obj = arg
    if hasattr(cls, "__validate__"):
        src(f"err = {obj}.__validate__()")
        src("if err:")
        src("    raise _Err(err)")
    return obj if dec else "{" + ", ".join(f"{name!r}: {f}" for name, f in outs) + "}"


def _gen_fn(cls, dec, top):
    """The generated function of ``_gen`` (top: True or "data", see there)."""
    src = _Src()
    ns = src.ns
    ns.update(_Err=_Err, _ndarray=np.ndarray, _frombuffer=np.frombuffer, _isfinite=np.isfinite,
              _raise=_raise, _new=object.__new__, NAME=type_name(cls), CLS=cls)
    arg = "body" if dec else "msg"
    head = [f"def _f({'data' if top == 'data' else arg}):"]
    plan = None
    if top and _CCODEC_ON and (top == "data" or not dec):
        try:
            plan = _cplan(cls, True)
        except _NoPlan:
            pass
    if plan is not None:
        ns.update(_c=_ccodec.decode if dec else _ccodec.encode, PLAN=plan)
        head += [f"    r = _c(PLAN, {'data' if dec else 'msg'})", "    if r is not None:", "        return r"]
    if top == "data":  # unpack here; anything but a map tagged as this class takes decode's path
        ns.update(_unpackb=_unpackb, _decode=lambda data, cls=cls: decode(data, cls))
        head += ["    try:",
                 "        body = _unpackb(data, raw=False, strict_map_key=True)",
                 "    except Exception:",
                 "        return _decode(data)",
                 "    if type(body) is not dict or body.get('_t') != NAME:",
                 "        return _decode(data)"]
    if top:
        src.ind = 2
    res = _emit_msg(src, cls, dec, arg, "", 0, tagged=bool(top))
    if top:
        src.ind = 1
        src("except _Err as e:")
        src("    _raise(NAME, e)")
        if dec:
            src(f"return {res}")
        else:
            ns.update(_pool=_PACKERS, _Packer=msgpack.Packer)
            src(f"out = {res[:-1]}, '_t': NAME}}" if res != "{}" else "out = {'_t': NAME}")
            src("try:")
            src("    p = _pool.pop()")
            src("except IndexError:")
            src("    p = _Packer(use_bin_type=True)")
            src("b = p.pack(out)")
            src("_pool.append(p)")
            src("return b")
        lines = head + ["    try:"] + src.lines
    else:
        src(f"return {res}")
        lines = head + src.lines
    text = "\n".join(lines) + "\n"
    kind = {False: "", True: " top", "data": " data"}[top]
    code = compile(text, f"<pbd codec {'dec' if dec else 'enc'}{kind} {type_name(cls)}>", "exec")
    exec(code, ns)
    fn = ns["_f"]
    fn.__pbd_source__ = text
    return fn


# Packers reused by encode (a Packer holds a buffer, so each call takes one
# from the pool and puts it back: thread- and reentrancy-safe under the GIL).
_PACKERS: list = []


def _enc_body(msg, dims):
    """Fields of ``msg`` as a dict (a nested message starts fresh ``dims``)."""
    return _gen(type(msg), False, False)(msg)


def _dec_body(cls, body, dims):
    return _gen(cls, True, False)(body)


def _raise(name, e: _Err):
    raise SchemaError(f"{name}{''.join(e.parts)}: {e.text}") from None


_TOP_ENC: dict = {}   # class -> generated encode
_TOP_DEC: dict = {}   # "pbd.Name/version" -> (class, generated decode)


def encode(msg) -> bytes:
    """Validate ``msg`` and return its msgpack bytes. Raises SchemaError."""
    fn = _TOP_ENC.get(type(msg))
    if fn is None:
        if not hasattr(msg, "__msg_fields__"):
            raise SchemaError(f"not a message: {type(msg).__name__}")
        fn = _TOP_ENC[type(msg)] = _gen(type(msg), False, True)
    return fn(msg)


def _split_tag(tag) -> tuple[str, int]:
    if not isinstance(tag, str) or "/" not in tag:
        raise SchemaError(f"missing or malformed type tag _t={tag!r}")
    name, _, ver = tag.rpartition("/")
    try:
        return name, int(ver)
    except ValueError:
        raise SchemaError(f"malformed type version in tag {tag!r}") from None


_unpackb = msgpack.unpackb


def decode(data: bytes | bytearray | memoryview, expected: type | None = None):
    """Decode and validate msgpack bytes into a message. Raises SchemaError.

    With ``expected``, the message must be of that type.
    """
    try:
        body = _unpackb(data, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several exception types for bad bytes
        raise SchemaError(f"not a msgpack message ({type(e).__name__}: {e})") from None
    if type(body) is dict:
        tag = body.get("_t")
        if type(tag) is str:
            hit = _TOP_DEC.get(tag)
            if hit is not None and (expected is None or hit[0] is expected):
                return hit[1](body)
    if not isinstance(body, dict):
        raise SchemaError(f"expected a msgpack map at top level, got {type(body).__name__}")
    tag = body.get("_t")
    name, ver = _split_tag(tag)
    cls = _REGISTRY.get(name)
    if cls is None:
        raise SchemaError(f"unknown message type {name!r}")
    if ver != cls.__msg_version__:
        old = _LEGACY.get((name, ver))
        if old is None:
            known = ", ".join([type_name(cls)] + sorted(f"{name}/{v}" for (n, v) in _LEGACY if n == name))
            newer = " (written by a newer pbd)" if ver > cls.__msg_version__ else ""
            raise SchemaError(f"unknown schema version {name}/{ver}{newer}: this build reads {known}")
        if expected is not None and cls is not expected and old[0] is not expected:
            raise SchemaError(f"expected {type_name(expected)}, got {name}/{ver}")
        msg = _gen(old[0], True, True)(body)
        return msg if expected is old[0] else old[1](msg)
    if expected is not None and cls is not expected:
        raise SchemaError(f"expected {type_name(expected)}, got {name}/{ver}")
    fn = _gen(cls, True, True)  # reports errors as type_name(cls), which is f"{name}/{ver}"
    if tag == type_name(cls):
        _TOP_DEC[tag] = (cls, fn)
    return fn(body)


def encoder(cls):
    """``encode`` for messages of exactly ``cls`` (the generated function itself): same bytes, same errors."""
    if not hasattr(cls, "__msg_fields__"):
        raise SchemaError(f"not a message class: {getattr(cls, '__name__', cls)!r}")
    fn = _TOP_ENC.get(cls)
    if fn is None:
        fn = _TOP_ENC[cls] = _gen(cls, False, True)
    return fn


def decoder(cls):
    """``decoder(cls)(data)`` is ``decode(data, cls)``, without the per-call type lookup: the fast path of
    an input of one known type. Anything but a well-tagged map of ``cls`` takes ``decode``'s path, so
    errors read the same."""
    if not hasattr(cls, "__msg_fields__"):
        raise SchemaError(f"not a message class: {getattr(cls, '__name__', cls)!r}")
    return _gen(cls, True, "data")


def peek_type(data) -> str | None:
    """The ``_t`` tag of encoded bytes without full validation, or None."""
    try:
        body = msgpack.unpackb(data, raw=False)
        return body.get("_t") if isinstance(body, dict) else None
    except Exception:
        return None


# ---------------------------------------------------------------- JSON schema

def _js(spec) -> dict:
    kind, extra = spec
    if kind == "float":
        return {"type": "number"}
    if kind == "int":
        return {"type": "integer"}
    if kind == "bool":
        return {"type": "boolean"}
    if kind == "str":
        return {"type": "string"}
    if kind == "bytes":
        return dict(_BIN, description="raw bytes (a msgpack bin)")
    if kind == "opt":
        return {"anyOf": [_js(extra), {"type": "null"}]}
    if kind == "list":
        return {"type": "array", "items": _js(extra)}
    if kind == "dict":
        return {"type": "object", "additionalProperties": _js(extra)}
    if kind == "msg":
        return _js_obj(extra)
    if kind == "arr":
        return {
            "type": "object",
            "description": f"ndarray dtype {extra.dtype} shape {_fmt_shape(extra.shape)}, raw little-endian bytes",
            "properties": {
                "d": {"const": extra.dtype},
                "s": {"type": "array", "items": {"type": "integer", "minimum": 0}, "minItems": len(extra.shape), "maxItems": len(extra.shape)},
                "b": dict(_BIN, description=f"the elements, C order, {extra.dtype} (a msgpack bin)"),
            },
            "required": ["d", "s", "b"],
            "additionalProperties": False,
        }
    raise AssertionError(kind)


# The payload is msgpack, not JSON: a schema describes the value msgpack decodes to. Maps, arrays,
# strings, integers, floats, booleans and nil map onto JSON's types one to one; a msgpack bin (raw
# bytes: every array's data, every ``bytes`` field) has no JSON type, so it is marked with the
# keyword ``x-msgpack: "bin"`` and no ``type`` (a plain JSON-schema validator accepts any value
# there; :func:`payload_validator` checks it is bytes).
_BIN = {"x-msgpack": "bin"}
MAPPING = ("payload: msgpack (pbd.schemas). msgpack map/array/str/int/float/bool/nil = JSON object/array/"
           "string/integer/number/boolean/null; a msgpack bin (raw bytes) is marked \"x-msgpack\": \"bin\" "
           "(no JSON type). An ndarray is {d: dtype string, s: shape, b: bin of the elements, little-endian, "
           "C order}. x-pbd-rules: shape rules the decoder also enforces.")


def _js_obj(cls) -> dict:
    props = {name: _js(spec) for name, spec in cls.__msg_fields__}
    out = {"type": "object", "title": type_name(cls), "properties": props, "required": list(props),
           "additionalProperties": False}
    if cls.__doc__:
        out["description"] = cls.__doc__.strip()
    rules = getattr(cls, "__msg_rules__", ())
    if rules:
        out["x-pbd-rules"] = [r.text for r in rules]
    return out


def json_schema(cls) -> dict:
    """The JSON schema of a message type (used as the MCAP channel schema), describing the payload
    as msgpack decodes it (see ``MAPPING``, stored in the schema's ``$comment``)."""
    s = _js_obj(cls)
    s["properties"]["_t"] = {"const": type_name(cls)}
    s["required"].append("_t")
    s["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    s["$comment"] = MAPPING
    return s


def payload_validator(schema: dict):
    """A ``jsonschema`` validator of decoded payloads for ``schema`` (one from :func:`json_schema`,
    e.g. read from an MCAP file), which also checks ``x-msgpack: "bin"`` values are bytes.
    ``validator.iter_errors(msgpack.unpackb(payload))`` lists what breaks the schema."""
    import jsonschema

    def bin_(validator, value, instance, schema):
        if value == "bin" and not isinstance(instance, (bytes, bytearray)):
            yield jsonschema.ValidationError(f"expected a msgpack bin, got {type(instance).__name__}")

    base = jsonschema.validators.validator_for(schema, default=jsonschema.Draft202012Validator)
    cls = jsonschema.validators.extend(base, {"x-msgpack": bin_})
    return cls(schema)


def fields_equal(a: Any, b: Any, atol: float = 0.0, skip: tuple = ("seq",)) -> list[str]:
    """Compare two messages field by field; return a list of differences.

    Floats and float arrays compare within ``atol``; fields named in ``skip``
    (at any depth) are ignored (sequence numbers differ between runs).
    """
    diffs: list[str] = []

    def cmp(x, y, path):
        if hasattr(x, "__msg_fields__"):
            if type(x) is not type(y):
                diffs.append(f"{path}: type {type(x).__name__} != {type(y).__name__}")
                return
            for name, _ in x.__msg_fields__:
                if name in skip:
                    continue
                cmp(getattr(x, name), getattr(y, name), f"{path}.{name}")
        elif isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            x, y = np.asarray(x), np.asarray(y)
            if x.shape != y.shape:
                diffs.append(f"{path}: shape {x.shape} != {y.shape}")
            elif x.dtype.kind == "f":
                if x.size and not np.allclose(x, y, atol=atol, rtol=0):
                    diffs.append(f"{path}: max abs diff {np.max(np.abs(x - y)):.3g} > {atol:g}")
            elif not np.array_equal(x, y):
                diffs.append(f"{path}: arrays differ")
        elif isinstance(x, float) and isinstance(y, float):
            if abs(x - y) > atol:
                diffs.append(f"{path}: {x!r} != {y!r} (atol {atol:g})")
        elif isinstance(x, list) and isinstance(y, list):
            if len(x) != len(y):
                diffs.append(f"{path}: length {len(x)} != {len(y)}")
            else:
                for i, (p, q) in enumerate(zip(x, y)):
                    cmp(p, q, f"{path}[{i}]")
        elif isinstance(x, dict) and isinstance(y, dict):
            if set(x) != set(y):
                diffs.append(f"{path}: keys {sorted(x)} != {sorted(y)}")
            else:
                for k in x:
                    cmp(x[k], y[k], f"{path}.{k}")
        elif x != y:
            diffs.append(f"{path}: {x!r} != {y!r}")

    cmp(a, b, type_name(a) if hasattr(a, "__msg_fields__") else "msg")
    return diffs
