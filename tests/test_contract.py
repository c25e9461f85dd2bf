"""The node contract (pbd.contract): typed parameters, checked outputs, dispatch, the rate gate, describe,
the quarantine by key-expression intersection, and node modules that import no Zenoh."""

import dataclasses
import pkgutil
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

import nodes
from pbd import bus
from pbd.contract import (Input, Logic, NodeSpec, Output, OutputError, ParamError, RateGate, header, param,
                          to_ns)
from pbd.pipeline import BUILTIN, PipelineError, load, load_spec
from schemas import Header, Log, PoseStamped, Scalar

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------- typed parameters

@dataclasses.dataclass(frozen=True)
class GainParams:
    gain: float = param(1.0, unit="1", doc="scale factor", gt=0)
    mode: str = param("x", doc="axis", choices=("x", "y"))
    offset: tuple[float, float, float] = param((0.0, 0.0, 0.0), unit="m", doc="offset", ge=-1, le=1)
    n: int = param(3, unit="1", doc="count", ge=1)


class Gain(Logic):
    def on_value(self, msg):
        return [("value", Scalar(header=header(msg), value=msg.value * self.params.gain))]


GAIN = NodeSpec(name="gain", logic=Gain, params=GainParams,
                inputs={"value": Input(Scalar, source="src/value")}, outputs={"value": Output(Scalar)})


def test_params_are_typed_bounded_and_name_the_key():
    p = GAIN.make_params({"gain": 2, "offset": [0.1, 0, 0], "n": 4.0})
    assert p.gain == 2.0 and isinstance(p.gain, float) and p.offset == (0.1, 0.0, 0.0) and p.n == 4
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.gain = 3.0
    bad = {"gain": 0.0, "mode": "z", "offset": [0, 0, 2], "n": True, "colour": 1}
    with pytest.raises(ParamError) as ei:
        GAIN.make_params(bad)
    errs = dict(ei.value.errors)
    assert errs["params.gain"] == "must be > 0, got 0.0"
    assert errs["params.mode"].startswith("must be one of ['x', 'y']")
    assert errs["params.offset[2]"] == "must be <= 1, got 2.0"
    assert errs["params.n"].startswith("expected int, got bool")
    assert errs["params.colour"].startswith("unknown parameter")
    for v in (float("nan"), float("inf")):
        with pytest.raises(ParamError, match="params.gain: must be finite"):
            GAIN.make_params({"gain": v})


def test_a_parameter_without_unit_and_doc_is_a_declaration_error():
    @dataclasses.dataclass(frozen=True)
    class Loose:
        gain: float = 1.0

    with pytest.raises(TypeError, match="Loose.gain: declare parameters with pbd.contract.param"):
        NodeSpec(name="loose", logic=Gain, params=Loose, inputs={"value": Input(Scalar)})


@pytest.mark.parametrize("node,key,value,msg", [
    ("depth_camera", "fps", "0", "must be > 0, got 0.0"),
    ("sim_robot", "tick_hz", ".nan", "must be finite, got nan"),
    ("sim_robot", "state_hz", "-60", "must be > 0, got -60.0"),
    ("depth_camera", "points_stride", "0", "must be >= 1, got 0"),
])
def test_pbd_check_refuses_a_parameter_out_of_bounds_naming_file_node_key(tmp_path, node, key, value, msg):
    p = tmp_path / "bad.yaml"
    p.write_text(textwrap.dedent(f"""
        name: bad
        cell: {{name: bad, seed: 0}}
        nodes:
          sim_robot: {{type: sim_robot}}
          depth_camera: {{type: depth_camera, inputs: {{state: sim_robot/state}}}}
    """))
    with pytest.raises(PipelineError) as ei:
        load(str(p), overrides=[f"{node}.{key}={value}"])
    assert any(e.startswith(f"{p}: node '{node}': key 'params.{key}': {msg}") for e in ei.value.errors), ei.value
    # the same through the command line: exit 2, the error on stderr
    p.write_text(p.read_text().replace(f"{node}: {{type: {node}", f"{node}: {{type: {node}, params: {{{key}: {value}}}"))
    r = subprocess.run([sys.executable, "-m", "pbd.cli", "check", str(p)], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and f"{p}: node '{node}': key 'params.{key}': {msg}" in r.stderr, r.stderr


# ---------------------------------------------------------------- dispatch and checked outputs

class Typo(Logic):
    def on_value(self, msg):
        if msg.value == 1:
            return [("valeu", msg)]  # the typo
        if msg.value == 2:
            return [("value", Log(header=header(msg), text="wrong type"))]
        if msg.value == 3:
            return ("value", msg)  # one pair, not a list
        return [("value", msg)]


TYPO = NodeSpec(name="typo", logic=Typo, inputs={"value": Input(Scalar, source="src/value", policy="all")},
                outputs={"value": Output(Scalar), "other": Output(PoseStamped)})


def test_unknown_output_or_wrong_type_fails_loudly_naming_node_output_and_outputs():
    logic = TYPO.make_logic(node_name="t1")
    with pytest.raises(OutputError) as ei:
        logic.handle("value", Scalar(value=1.0))
    text = str(ei.value)
    assert "node 't1' (typo)" in text and "'valeu'" in text and "did you mean 'value'" in text
    assert "its outputs: value, other" in text
    with pytest.raises(OutputError, match="output 'value' from on_value carries Scalar, got Log"):
        logic.handle("value", Scalar(value=2.0))
    with pytest.raises(OutputError, match="returned one"):
        logic.handle("value", Scalar(value=3.0))
    assert logic.handle("value", Scalar(value=4.0))[0][0] == "value"


def test_inputs_dispatch_to_on_input_else_on_message_and_typos_in_handlers_are_refused():
    class Both(Logic):
        def on_a(self, msg):
            return [("out", Scalar(value=1.0))]

        def on_message(self, input, msg):
            return [("out", Scalar(value=2.0))]

    spec = NodeSpec(name="both", logic=Both, inputs={"a": Input(Scalar), "b": Input(Scalar)},
                    outputs={"out": Output(Scalar)})
    logic = spec.make_logic()
    assert logic.handle("a", Scalar())[0][1].value == 1.0
    assert logic.handle("b", Scalar())[0][1].value == 2.0

    class Missing(Logic):
        def on_a(self, msg):
            return None

    with pytest.raises(TypeError, match="input 'b' has no handler: define Missing.on_b"):
        NodeSpec(name="missing", logic=Missing, inputs={"a": Input(Scalar), "b": Input(Scalar)})

    class Misspelt(Logic):
        def on_poinst(self, msg):
            return None

    with pytest.raises(TypeError, match="Misspelt.on_poinst handles no input"):
        NodeSpec(name="misspelt", logic=Misspelt, inputs={"points": Input(Scalar)})


def test_a_live_node_logs_an_unknown_output_as_a_defect_and_keeps_running():
    import logging

    from pbd.engine import NodeRunner

    router = bus.Router()
    records = []
    handler = logging.Handler()
    handler.emit = lambda r: records.append(r) if r.getMessage().startswith("DEFECT") else None
    logging.getLogger("pbd.engine").addHandler(handler)
    runner = NodeRunner(TYPO, "typo", "t", endpoint=router.endpoint)
    th = threading.Thread(target=runner.run, daemon=True)
    th.start()
    s = bus.open_client(router.endpoint)
    got = []
    sub = s.declare_subscriber("pbd/t/typo/value", lambda smp: got.append(smp))
    try:
        time.sleep(0.3)
        for v in (1.0, 4.0):
            s.put("pbd/t/src/value", bus_payload(Scalar(value=v)))
        deadline = time.monotonic() + 5
        while not (got and records) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert len(got) == 1  # the good message still went out
        assert runner._defects == 1 and runner._handler_errors == 0
        msg = records[0].getMessage()
        assert msg.startswith("DEFECT") and "'valeu'" in msg and "its outputs: value, other" in msg
    finally:
        logging.getLogger("pbd.engine").removeHandler(handler)
        sub.undeclare()
        s.close()
        runner.stop()
        th.join(3)
        router.close()


def bus_payload(msg):
    import schemas

    return schemas.encode(msg)


# ---------------------------------------------------------------- helpers

def test_rate_gate_keeps_phase_and_restarts_when_time_goes_backwards():
    g = RateGate(10.0)  # 100 ms
    due = [t for t in range(0, 1_000_000_000, 30_000_000) if g.due(t)]
    assert due == [0, 120_000_000, 210_000_000, 300_000_000, 420_000_000, 510_000_000, 600_000_000,
                   720_000_000, 810_000_000, 900_000_000]
    # a restarted sim: time starts again from 0 after 5 s; the gate fires at once, not 5 s later
    g = RateGate(10.0)
    assert g.due(to_ns(5.0)) and not g.due(to_ns(5.05))
    assert g.due(to_ns(0.01)) and not g.due(to_ns(0.05)) and g.due(to_ns(0.11))
    with pytest.raises(ValueError):
        RateGate(0.0)
    with pytest.raises(ValueError):
        RateGate(float("nan"))


def test_header_stamps_from_ns_a_header_or_a_message():
    m = Scalar(header=Header(stamp_ns=42, seq=7, frame_id="a"))
    assert header(m, "b") == Header(stamp_ns=42, frame_id="b")
    assert header(m.header).stamp_ns == 42 and header(5, "c") == Header(stamp_ns=5, frame_id="c")
    with pytest.raises(TypeError, match="to_ns"):
        header(0.5)


# ---------------------------------------------------------------- describe, every node type

def node_types() -> list[str]:
    """Every node type there is: the builtins and each NodeSpec of each module of the nodes package."""
    import importlib

    types = sorted(BUILTIN)
    for mod in pkgutil.walk_packages(nodes.__path__, "nodes."):
        m = importlib.import_module(mod.name)
        for attr, v in vars(m).items():
            if isinstance(v, NodeSpec) and v.logic.__module__ == m.__name__:
                types.append(mod.name.removeprefix("nodes.") + ("" if attr == "NODE" else f":{attr}"))
    return types


@pytest.mark.parametrize("type_name", node_types())
def test_pbd_describe_prints_every_node_types_streams_and_params(type_name, capsys):
    from pbd.cli import main

    with pytest.raises(SystemExit) as ei:
        main(["describe", type_name])
    assert ei.value.code == 0
    out = capsys.readouterr().out
    spec = load_spec(type_name)
    for name in [*spec.inputs, *spec.outputs, *spec.param_fields]:
        assert f"  {name} " in out, (name, out)
    for f in spec.param_fields.values():
        assert f.doc and f.doc in out


# ---------------------------------------------------------------- the quarantine

LEAK = """
name: leak
cell: {name: leak}
nodes:
  sim_robot: {type: sim_robot}
  spy: {type: "tests.e2e_nodes:SPY", inputs: {poses: 'SRC', scene: "pbd/leak/elsewhere/scene"}}
"""


@pytest.mark.parametrize("src", ["sim_robot/truth/holes", "sim_robot/*/holes", "*/truth/holes",
                                 "pbd/leak/sim_robot/**", "pbd/leak/*/truth/*"])
def test_ground_truth_reached_through_a_wildcard_is_refused(tmp_path, src):
    p = tmp_path / "leak.yaml"
    p.write_text(LEAK.replace("SRC", src))
    with pytest.raises(PipelineError) as ei:
        load(str(p))
    assert any(e.startswith(f"{p}: node 'spy': key 'inputs.poses': {src!r} reaches ground truth 'sim_robot/truth/")
               for e in ei.value.errors), ei.value.errors
    # an evaluator may
    p.write_text(p.read_text().replace("tests.e2e_nodes:SPY", "tests.e2e_nodes:EVALUATOR"))
    load(str(p))


def test_a_wildcard_that_misses_truth_is_fine(tmp_path):
    p = tmp_path / "ok.yaml"
    p.write_text(LEAK.replace("SRC", "sim_robot/$*_pose"))  # ee_pose, flange_pose; one chunk (truth/... has two)
    load(str(p))
    p.write_text(LEAK.replace("SRC", "sim_robot/*"))  # one chunk: not truth/holes, but the privileged scene state
    with pytest.raises(PipelineError, match="'sim_robot/\\*' reaches privileged 'sim_robot/state'"):
        load(str(p))


# ---------------------------------------------------------------- no Zenoh in node modules

@pytest.mark.parametrize("type_name", node_types())
def test_importing_a_node_module_imports_no_zenoh(type_name):
    code = ("import sys; from pbd.pipeline import load_spec; load_spec(sys.argv[1]); "
            "import pbd.contract; print('zenoh' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code, type_name], cwd=ROOT, capture_output=True, text=True,
                       env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False", f"{type_name} imports zenoh"


# ---------------------------------------------------------------- the house: imports go downwards only

def _imports(path: Path) -> set[str]:
    import ast

    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
        elif isinstance(node, ast.ImportFrom) and node.level and path.parent.name:
            out.add(path.parent.name + "." + (node.module or ""))
    return out


@pytest.mark.parametrize("package,forbidden", [
    ("schemas", ("pbd", "sim", "nodes", "bench")),
    ("pbd", ("sim", "nodes", "bench")),
    ("sim", ("pbd", "nodes", "bench")),
])
def test_imports_go_downwards_only(package, forbidden):
    """schemas at the ground, the runtime and the cell beside each other on it, nodes on top (any import,
    lazy ones in functions included)."""
    bad = {f"{p.relative_to(ROOT)}: {m}" for p in (ROOT / package).rglob("*.py") for m in _imports(p)
           if m.split(".")[0] in forbidden}
    assert not bad, sorted(bad)


def test_the_cell_kinematics_and_mjcf_import_no_circle():
    for mod in ("kinematics", "mjcf", "motion"):
        assert not {m for m in _imports(ROOT / "sim" / f"{mod}.py") if m.startswith("sim.cell")}, mod
