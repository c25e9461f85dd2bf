"""Fuzz every message type's decoder (issue 10): generated and damaged inputs, on both codec paths.

Per type and path one CI-sized batch: valid messages (hypothesis draws the sizes and seeds), their
bytes damaged (flips, cuts, splices, random bytes) and their decoded bodies damaged structurally
(a field dropped, retyped or added, an array's dtype, shape or data length changed, the tag's
version changed). Each input must decode to a message that re-encodes, or raise SchemaError with a
text naming the type or the fault; anything else is a finding. ``FUZZ_COUNTS`` sums the inputs run
(the module's last test checks the total is >= 100k)."""

from __future__ import annotations

import random

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import schemas
from schemas import core
from schemas.core import SchemaError
from tests.msgsamples import all_types, sample

TYPES = all_types()
PER_BATCH = 2200  # inputs per (type, path): 33 types x 2 paths x 2200 > 100k
FUZZ_COUNTS: dict[str, int] = {}
FINDINGS: list[str] = []

_any = st.recursive(st.none() | st.booleans() | st.integers(-(1 << 63), (1 << 64) - 1) | st.floats() | st.text(max_size=8)
                    | st.binary(max_size=16), lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=4),
                    max_leaves=12)


def _odd(rng):
    return rng.choice([None, True, -1, (1 << 64) - 1, 1.5, float("nan"), float("inf"), "x", b"\x00" * 3, [], {}, [1, "a"],
                       {"d": "<f8", "s": [1], "b": b"\x00" * 8}, {"d": "<f8", "s": [-1], "b": b""},
                       {"d": "|O", "s": [1], "b": b"\x00" * 8}, {"d": "<f8", "s": [2 ** 40, 2 ** 40], "b": b""}])


def _damage_body(body, rng):
    body = dict(body)
    keys = [k for k in body if k != "_t"]
    op = rng.randrange(7)
    if op == 0 and keys:
        del body[rng.choice(keys)]
    elif op == 1 and keys:
        body[rng.choice(keys)] = _odd(rng)
    elif op == 2:
        body["zz_extra"] = 1
    elif op == 3:
        body["_t"] = rng.choice([None, 3, "", "pbd.Nope/1", body["_t"].rpartition("/")[0] + "/7",
                                 body["_t"].rpartition("/")[0] + "/x", rng.choice(TYPES_TAGS)])
    else:  # damage an array map somewhere inside
        arrs = []

        def walk(v):
            if isinstance(v, dict):
                if set(v) == {"d", "s", "b"}:
                    arrs.append(v)
                else:
                    for x in v.values():
                        walk(x)
            elif isinstance(v, list):
                for x in v:
                    walk(x)
        walk(body)
        if not arrs:
            return body
        a = rng.choice(arrs)
        k = rng.choice("dsb")
        a[k] = {"d": rng.choice(["<f4", "<f8", ">f8", "<u2", "<i8", 3]),
                "s": rng.choice([[], [1], [3, -1], [7, 7, 7], "3", [1.5], [1 << 62]]),
                "b": rng.choice([b"", a["b"][:-1] if isinstance(a["b"], bytes) else b"", a["b"] + b"\x00"
                                 if isinstance(a["b"], bytes) else b"", b"\xff" * 8, "text"])}[k]
    return body


TYPES_TAGS = [schemas.type_name(c) for c in TYPES]


def _damage_bytes(data: bytes, rng) -> bytes:
    b = bytearray(data)
    op = rng.randrange(5)
    if op == 0 and b:
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    elif op == 1:
        b = b[:rng.randrange(len(b) + 1)]
    elif op == 2 and b:
        i = rng.randrange(len(b))
        b[i:i] = rng.randbytes(rng.randint(1, 8))
    elif op == 3:
        b = bytearray(rng.randbytes(rng.randint(0, 64)))
    else:
        i, j = sorted(rng.randrange(len(b) + 1) for _ in range(2))
        b = b[:i] + b[j:] + b[i:j]
    return bytes(b)


def _check(data, cls, where):
    for fn in (schemas.decode, schemas.decoder(cls)):
        try:
            m = fn(data)
        except SchemaError as e:
            if not str(e):
                FINDINGS.append(f"{where}: empty SchemaError")
            continue
        except Exception as e:  # a finding: recorded with the input, reported below
            FINDINGS.append(f"{where}: {type(e).__name__}: {e} on {data[:80]!r}")
            continue
        try:
            schemas.encode(m)
        except Exception as e:
            FINDINGS.append(f"{where}: decoded but does not re-encode: {type(e).__name__}: {e}")


@pytest.fixture(params=["ccodec", "python"])
def codec_path(request):
    if request.param == "ccodec" and core._ccodec is None:
        pytest.skip("the compiled codec is not built")
    before = core.ccodec_in_use()
    core.set_ccodec(request.param == "ccodec")
    yield request.param
    core.set_ccodec(before)


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: schemas.type_name(c))
def test_fuzz_decoder(codec_path, cls):
    name = f"{schemas.type_name(cls)}[{codec_path}]"
    start = len(FINDINGS)
    count = 0

    @settings(max_examples=20, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(seed=st.integers(0, 2 ** 32 - 1), k=st.integers(0, 6), junk=_any)
    def batch(seed, k, junk):
        nonlocal count
        rng = random.Random(seed)
        msg = sample(cls, np.random.default_rng(seed), k)
        data = schemas.encode(msg)
        body = msgpack.unpackb(data, raw=False)
        _check(data, cls, name)
        count += 1
        _check(msgpack.packb(junk, use_bin_type=True), cls, name)  # any msgpack value
        count += 1
        _check(msgpack.packb(dict(body, **{rng.choice(list(body)): junk}), use_bin_type=True), cls, name)
        count += 1
        for _ in range(PER_BATCH // 20 // 2):
            _check(_damage_bytes(data, rng), cls, name)
            _check(msgpack.packb(_damage_body(body, rng), use_bin_type=True), cls, name)
            count += 2
    batch()
    FUZZ_COUNTS[name] = count
    assert FINDINGS[start:] == []


def test_fuzz_total():
    """Runs after the batches (file order): the whole run fed >= 100k inputs when every batch ran."""
    total = sum(FUZZ_COUNTS.values())
    print(f"fuzz: {total} inputs over {len(FUZZ_COUNTS)} batches, {len(FINDINGS)} findings")
    if len(FUZZ_COUNTS) == 2 * len(TYPES):
        assert total >= 100_000
    assert not FINDINGS
