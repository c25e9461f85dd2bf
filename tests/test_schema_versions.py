"""A published message name/version is a promise (issue 10, items 3, 9, 10): every type's JSON schema
is held to a stored copy, old versions still decode, shape rules reject at decoding on both codec
paths, and the embedded schemas describe the payloads as stored (msgpack bin for bytes)."""

import json
from pathlib import Path

import msgpack
import numpy as np
import pytest

import schemas
from schemas import core
from schemas.core import SchemaError, legacy_versions, payload_validator
from tests.msgsamples import all_types, sample

FIX = Path(__file__).resolve().parent / "fixtures"


def published():
    out = {schemas.type_name(c): schemas.json_schema(c) for c in schemas.registry().values()}
    out.update({n: schemas.json_schema(c) for n, c in legacy_versions().items()})
    return out


def test_every_published_schema_matches_its_stored_copy():
    stored = json.loads((FIX / "schemas.json").read_text())
    now = published()
    new = sorted(set(now) - set(stored))
    assert not new, (f"new message type(s) {new}: add them to tests/fixtures/schemas.json with "
                     "`python tests/fixtures/make_fixtures.py schemas`")
    changed = sorted(k for k in now if now[k] != stored[k])
    assert not changed, (f"{changed} changed under the same name/version: a published version never changes; "
                         "give the type a new version (and keep the old one readable: schemas.core.legacy)")
    gone = sorted(set(stored) - set(now))
    assert not gone, f"{gone} can no longer be read: keep a legacy class for each published version"


@pytest.fixture(params=["ccodec", "python"])
def codec_path(request):
    if request.param == "ccodec" and core._ccodec is None:
        pytest.skip("the compiled codec is not built")
    before = core.ccodec_in_use()
    core.set_ccodec(request.param == "ccodec")
    yield request.param
    core.set_ccodec(before)


def test_smoke_fixture_diagnostics_v1_still_decode(codec_path):
    from pbd.mcap_io import read_messages

    n = 0
    for m in read_messages(FIX / "smoke.mcap"):
        if m.schema_name == "pbd.Diagnostics/1":
            d = schemas.decode(m.payload)
            assert type(d) is schemas.Diagnostics and d.ticks_skipped == 0
            assert all(s.queued == 0 for s in d.streams) and d.streams
            assert type(schemas.decoder(schemas.Diagnostics)(m.payload)) is schemas.Diagnostics
            n += 1
    assert n > 0


def test_an_unknown_version_says_which_versions_this_build_reads():
    body = msgpack.packb({"_t": "pbd.Diagnostics/9"})
    with pytest.raises(SchemaError, match=r"pbd.Diagnostics/9 \(written by a newer pbd\): this build reads "
                                          r"pbd.Diagnostics/2, pbd.Diagnostics/1"):
        schemas.decode(body)


@pytest.mark.parametrize("cls, bad, text", [
    (schemas.JointServo, dict(joint_names=list("abcdef"), position=np.zeros(3)), "joint_names has 6 entries but position has 3"),
    (schemas.Path, dict(joint_names=list("ab"), waypoints=np.zeros((4, 3))), "joint_names has 2 entries but waypoints axis 1 has 3"),
    (schemas.SceneState, dict(body_names=["a"], positions=np.zeros((2, 3)), orientations=np.tile([1.0, 0, 0, 0], (2, 1))),
     "body_names has 1 entries but positions has 2"),
    (schemas.Contacts, dict(pairs=["a|b"], forces=np.zeros(3), positions=np.zeros((3, 3))), "pairs has 1 entries"),
])
def test_shape_rules_reject_at_decoding_on_both_paths(codec_path, cls, bad, text):
    with pytest.raises(SchemaError, match=text):
        schemas.encode(cls(**bad))
    good = cls()
    body = msgpack.unpackb(schemas.encode(good))
    # forge the wire form of the bad message (encode refuses it) from the good one's body
    for name, v in bad.items():
        body[name] = (list(v) if isinstance(v, list) else
                      {"d": np.asarray(v).dtype.str, "s": list(np.shape(v)), "b": np.ascontiguousarray(v).tobytes()})
    data = msgpack.packb(body, use_bin_type=True)
    with pytest.raises(SchemaError, match=text):
        schemas.decode(data)
    with pytest.raises(SchemaError, match=text):
        schemas.decoder(cls)(data)


def test_rules_are_stated_in_the_json_schema():
    s = schemas.json_schema(schemas.JointServo)
    assert s["x-pbd-rules"] == ["equal length: joint_names, position"]


@pytest.mark.parametrize("cls", all_types(), ids=lambda c: schemas.type_name(c))
def test_every_payload_validates_against_its_own_schema_as_stored(cls):
    rng = np.random.default_rng(7)
    v = payload_validator(json.loads(json.dumps(schemas.json_schema(cls))))
    for k in (0, 1, 3):
        payload = msgpack.unpackb(schemas.encode(sample(cls, rng, k)), raw=False)
        errs = [e.message for e in v.iter_errors(payload)]
        assert not errs, errs
    # and the validator does check: text where bytes belong, an extra field
    bad = dict(payload, _extra=1)
    assert any("_extra" in e.message for e in v.iter_errors(bad))


def test_validator_rejects_base64_text_for_array_bytes():
    v = payload_validator(schemas.json_schema(schemas.JointState))
    p = msgpack.unpackb(schemas.encode(schemas.JointState(name=["a"], position=np.zeros(1), velocity=np.zeros(1),
                                                          effort=np.zeros(1))))
    p["position"]["b"] = "AAAAAAAAAAA="
    assert any("msgpack bin" in e.message for e in v.iter_errors(p))
