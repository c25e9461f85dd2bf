"""Pipeline validation: every error names the file, the node and the key."""

import json
import subprocess
import sys
import textwrap

import pytest

from pbd.pipeline import PIPELINE_SCHEMA, PipelineError, load
from tests.e2e import ROOT

GOOD = """
name: t
nodes:
  source: {type: "smoke:SOURCE", params: {tick_hz: 20}}
  transform: {type: "smoke:TRANSFORM", inputs: {pose: source/pose}, params: {yaw: 1}}
"""


def _errors(tmp_path, text):
    p = tmp_path / "bad.yaml"
    p.write_text(textwrap.dedent(text))
    with pytest.raises(PipelineError) as ei:
        load(str(p))
    return ei.value.errors, str(p)


def test_good_pipeline_loads_and_coerces(tmp_path):
    p = tmp_path / "good.yaml"
    p.write_text(GOOD)
    pl = load(str(p), overrides=["source.radius=0.5"])
    assert pl.cell == "t"
    assert pl.nodes["transform"].params["yaw"] == 1.0 and isinstance(pl.nodes["transform"].params["yaw"], float)
    assert pl.nodes["source"].params["radius"] == 0.5
    g = pl.graph()
    assert g["nodes"]["transform"]["inputs"]["pose"]["key"] == "pbd/t/source/pose"
    assert g["nodes"]["source"]["outputs"]["pose"]["schema"] == "pbd.PoseStamped/1"


def test_unknown_node_type(tmp_path):
    errs, path = _errors(tmp_path, """
        name: t
        nodes:
          a: {type: no_such_node}
    """)
    assert errs == [f"{path}: node 'a': key 'type': unknown node type 'no_such_node' "
                    "(no module nodes.no_such_node or no_such_node)"]


def test_unknown_and_mistyped_parameters(tmp_path):
    errs, path = _errors(tmp_path, """
        name: t
        nodes:
          source: {type: "smoke:SOURCE", params: {tick_hz: fast, colour: red}}
    """)
    assert any(e.startswith(f"{path}: node 'source': key 'params.tick_hz': expected float, got str") for e in errs)
    assert any(e.startswith(f"{path}: node 'source': key 'params.colour': unknown parameter") for e in errs)


def test_dangling_inputs(tmp_path):
    errs, path = _errors(tmp_path, """
        name: t
        nodes:
          source: {type: "smoke:SOURCE"}
          t1: {type: "smoke:TRANSFORM", inputs: {pose: nobody/pose}}
          t2: {type: "smoke:TRANSFORM", inputs: {pose: source/nothing}}
          t3: {type: "smoke:TRANSFORM", inputs: {posture: source/pose}}
    """)
    assert f"{path}: node 't1': key 'inputs.pose': dangling input 'nobody/pose': no node 'nobody' in the pipeline" in errs
    assert any(e.startswith(f"{path}: node 't2': key 'inputs.pose': dangling input 'source/nothing': node 'source' "
                            "has no output 'nothing'") for e in errs)
    assert any(e.startswith(f"{path}: node 't3': key 'inputs.posture': smoke:TRANSFORM has no input") for e in errs)


def test_structure_errors(tmp_path):
    errs, path = _errors(tmp_path, """
        name: t
        nodes:
          a: {type: "smoke:SOURCE", restart: sometimes, colour: 3}
    """)
    assert any(e.startswith(f"{path}: node 'a': key 'restart':") for e in errs)
    assert any(e.startswith(f"{path}: node 'a': key 'colour':") for e in errs)
    errs, path = _errors(tmp_path, "name: t\nnodes: {a: {type: x}\n")
    assert errs[0].startswith(f"{path}: line") and "not valid YAML" in errs[0]
    errs, path = _errors(tmp_path, "nodes: {}\n")
    assert any("'name' is a required property" in e for e in errs)


def test_cli_check_exit_codes(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: t\nnodes:\n  a: {type: \"smoke:SOURCE\", params: {radius: [1]}}\n")
    r = subprocess.run([sys.executable, "-m", "pbd.cli", "check", str(bad)], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2
    assert f"{bad}: node 'a': key 'params.radius': expected float, got list" in r.stderr
    r = subprocess.run([sys.executable, "-m", "pbd.cli", "check", "pipelines/smoke.yaml"], capture_output=True,
                       text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, "-m", "pbd.cli", "graph", "pipelines/smoke.yaml", "--json"],
                       capture_output=True, text=True, cwd=ROOT)
    g = json.loads(r.stdout)
    assert g["nodes"]["recorder"]["inputs"]["streams"]["key"] == "pbd/smoke/**"


def test_shipped_pipeline_schema_matches_code():
    with open(ROOT / "pipelines" / "pipeline.schema.json") as f:
        assert json.load(f) == PIPELINE_SCHEMA


@pytest.mark.parametrize("path", sorted(p.name for p in (ROOT / "pipelines").glob("*.yaml")))
def test_every_shipped_pipeline_checks(path):
    load(str(ROOT / "pipelines" / path))


def test_quarantine_check_catches_truth_and_scene_state_readers(tmp_path):
    """DESIGN rule 6, enforced by `pbd check`: types match, so only the quarantine can refuse these."""
    p = tmp_path / "leak.yaml"
    p.write_text(textwrap.dedent("""
        name: leak
        nodes:
          sim_robot: {type: sim_robot}
          spy: {type: "tests.e2e_nodes:SPY", inputs: {poses: sim_robot/truth/samples, scene: sim_robot/state}}
    """))
    with pytest.raises(PipelineError) as ei:
        load(str(p))
    errs = ei.value.errors
    assert f"{p}: node 'spy': key 'inputs.poses': 'sim_robot/truth/samples' reaches ground truth " \
           "'sim_robot/truth/samples'; only sinks and evaluators may read it (DESIGN rule 6)" in errs
    assert f"{p}: node 'spy': key 'inputs.scene': 'sim_robot/state' reaches privileged 'sim_robot/state'; only " \
           "renderers, sinks and evaluators may read it (DESIGN rule 6)" in errs
    # the same wiring is fine for an evaluator
    p.write_text(p.read_text().replace("tests.e2e_nodes:SPY", "tests.e2e_nodes:EVALUATOR"))
    load(str(p))


@pytest.mark.parametrize("path", sorted(p.name for p in (ROOT / "pipelines").glob("*.yaml")))
def test_shipped_pipelines_keep_truth_quarantined(path):
    g = load(str(ROOT / "pipelines" / path)).graph()
    readers = {n for n, v in g["nodes"].items() for i in v["inputs"].values() if "/truth" in i["key"]}
    assert readers <= {n for n, v in g["nodes"].items() if v["type"] in ("recorder", "rerun_mirror")}


def test_the_cell_section_is_the_one_cell_description(tmp_path):
    """cell: {name, seed, overrides} reaches every node that needs the cell; a bad override names its key."""
    from pbd.contract import build_cell

    p = load(str(ROOT / "pipelines" / "cell.yaml"))
    assert p.cell == "cell" and p.cell_section == {"name": "cell", "seed": 0, "overrides": {}}
    assert not any("seed" in n.spec.param_fields and n.spec.needs_cell and "cell" in k
                   for n in p.nodes.values() for k in n.spec.param_fields)
    a = build_cell({"seed": 3, "overrides": {"timestep": 0.001, "machine": {}}})
    assert a.seed == 3 and a.params.timestep == 0.001
    with pytest.raises(ValueError, match="cell.overrides.machine.no_such: MachineParams has no field"):
        build_cell({"overrides": {"machine": {"no_such": 1}}})
