"""`pbd check` refuses what used to run (issue 10, item 7): duplicate node names, inputs wired to a
diagnostics/log stream or a full key of another schema, a --set value that is not YAML."""

import textwrap

import pytest

from pbd.pipeline import PipelineError, load


def _errors(tmp_path, text, **kw):
    p = tmp_path / "bad.yaml"
    p.write_text(textwrap.dedent(text))
    with pytest.raises(PipelineError) as ei:
        load(str(p), **kw)
    return "\n".join(ei.value.errors)


def test_duplicate_node_names_are_refused_with_both_lines(tmp_path):
    err = _errors(tmp_path, """
        name: t
        nodes:
          source: {type: "smoke:SOURCE"}
          transform: {type: "smoke:TRANSFORM", inputs: {pose: source/pose}}
          source: {type: "smoke:SOURCE", params: {tick_hz: 5}}
        """)
    assert "duplicate key 'source' (first at line 4" in err and "line 6" in err


def test_input_wired_to_diagnostics_is_refused(tmp_path):
    err = _errors(tmp_path, """
        name: t
        nodes:
          source: {type: "smoke:SOURCE"}
          transform: {type: "smoke:TRANSFORM", inputs: {pose: source/diagnostics}}
        """)
    assert "'source/diagnostics' carries pbd.Diagnostics/2 but the input wants pbd.PoseStamped/1" in err


def test_full_key_of_another_schema_is_refused(tmp_path):
    err = _errors(tmp_path, """
        name: t
        nodes:
          source: {type: "smoke:SOURCE"}
          transform: {type: "smoke:TRANSFORM", inputs: {pose: pbd/t/transform/log}}
        """)
    assert "'pbd/t/transform/log' carries pbd.Log/1 but the input wants pbd.PoseStamped/1" in err
    err = _errors(tmp_path, """
        name: t
        nodes:
          source: {type: "smoke:SOURCE"}
          transform: {type: "smoke:TRANSFORM", inputs: {pose: pbd/t/nosuch/pose}}
        """)
    assert "names node 'nosuch', which is not in the pipeline" in err


def test_full_key_of_the_right_schema_loads(tmp_path):
    p = tmp_path / "ok.yaml"
    p.write_text(textwrap.dedent("""
        name: t
        nodes:
          source: {type: "smoke:SOURCE"}
          transform: {type: "smoke:TRANSFORM", inputs: {pose: pbd/t/source/pose}}
        """))
    assert set(load(str(p)).nodes) == {"source", "transform"}


def test_set_value_that_is_not_yaml_is_an_error_not_a_traceback(tmp_path):
    p = tmp_path / "ok.yaml"
    p.write_text('name: t\nnodes:\n  source: {type: "smoke:SOURCE"}\n')
    with pytest.raises(PipelineError) as ei:
        load(str(p), overrides=["source.tick_hz=[1"])
    assert "--set 'source.tick_hz=[1': the value is not valid YAML" in ei.value.errors[0]
