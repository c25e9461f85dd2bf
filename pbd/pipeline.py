"""Pipeline files: load, validate (``pbd check``), describe (``pbd graph``).

A pipeline YAML::

    name: smoke                 # recordings go to recordings/<name>/...
    cell: smoke                 # key prefix pbd/<cell>/...; default: name
    router: {port: 0}           # 0: a free port on 127.0.0.1
    nodes:
      source:                   # node instance name (the <node> of its keys)
        type: smoke:SOURCE      # <type> of a node package (nodes.<type>) or of pbd, or module:ATTR
        params: {tick_hz: 50}
        restart: on-failure     # never | on-failure
        max_restarts: 3
        backoff_s: 0.5          # first restart delay (s), doubled each time
        max_backoff_s: 5.0
        required: true          # the pipeline fails if this node fails for good
      transform:
        type: smoke:TRANSFORM
        inputs: {pose: source/pose}   # input -> node/stream
    paced: [transform]          # nodes the clock (their upstream, here source) never outruns (pbd/pacing.py);
                                # or {nodes: [...], clock: source, timeout_s: 5.0, lag_s: null}

Every error names the file, the node and the key.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
import os
import re

import yaml

from .checks import router_errors, wiring_errors
from .contract import NodeSpec, ParamError, cell_section, import_node_packages, node_packages
from .yamlutil import safe_load_unique

RUNTIME_NODES = __package__  # the runtime's own node modules (its sinks), searched after the node packages


def load_spec(type_name: str) -> NodeSpec:
    """Node type -> NodeSpec: ``name`` (``<package>.name``'s NODE, for each package of :func:`node_packages`,
    then the runtime's own), ``name:ATTR``, or an absolute ``module[:ATTR]``. The node packages are imported
    first, so that what they register holds for the runtime's nodes and absolute modules too."""
    import_node_packages()
    mod, _, attr = type_name.partition(":")
    m = None
    tried = [f"{pkg}.{mod}" for pkg in (*node_packages(), RUNTIME_NODES)] + [mod] if "." not in mod else [mod]
    for cand in tried:
        try:
            m = importlib.import_module(cand)
            break
        except ModuleNotFoundError as e:
            if not (e.name and (cand == e.name or cand.startswith(e.name + "."))):
                raise  # the module exists but one of its imports is missing
    if m is None:
        raise LookupError(f"unknown node type {type_name!r} (no module {' or '.join(tried)})")
    spec = getattr(m, attr or "NODE", None)
    if not isinstance(spec, NodeSpec):
        raise LookupError(f"unknown node type {type_name!r} ({m.__name__} has no NodeSpec {attr or 'NODE'})")
    return spec

NAME_RE = r"^[A-Za-z_][A-Za-z0-9_]*$"

PIPELINE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "pbd pipeline",
    "type": "object",
    "additionalProperties": False,
    "required": ["name", "nodes"],
    "properties": {
        "name": {"type": "string", "pattern": NAME_RE, "description": "pipeline name; recordings/<name>/"},
        "cell": {
            "description": "the cell: its name (key prefix pbd/<name>/; default: the pipeline's name), or the "
                           "cell's description, handed to every node that needs the cell",
            "oneOf": [
                {"type": "string", "pattern": NAME_RE},
                {"type": "object", "additionalProperties": False,
                 "properties": {
                     "name": {"type": "string", "pattern": NAME_RE, "description": "key prefix pbd/<name>/"},
                     "seed": {"type": "integer", "minimum": 0,
                              "description": "seed of the cell's random quantities (see the cell builder)"},
                     "overrides": {"type": "object",
                                   "description": "parameters of the cell description that differ from its "
                                                  "defaults, nested as the builder's parameters are"},
                 }},
            ],
        },
        "description": {"type": "string"},
        "paced": {
            "description": "nodes the sim never outruns (DESIGN rule 10): a list of node names, or a mapping",
            "oneOf": [
                {"type": "array", "items": {"type": "string", "pattern": NAME_RE}, "uniqueItems": True},
                {"type": "object", "additionalProperties": False, "required": ["nodes"],
                 "properties": {
                     "nodes": {"type": "array", "items": {"type": "string", "pattern": NAME_RE},
                               "uniqueItems": True},
                     "clock": {"type": "string", "pattern": NAME_RE,
                               "description": "the node whose ticks advance sim time; default: the one "
                                              "upstream of the paced nodes that is not paced itself"},
                     "timeout_s": {"type": "number", "exclusiveMinimum": 0,
                                   "description": "wall time a paced node may keep the clock waiting (or take "
                                                  "to come alive) before it is dropped and the run degraded"},
                     "lag_s": {"type": ["number", "null"], "minimum": 0,
                               "description": "sim-time slack; null: one tick of the clock"},
                 }},
            ],
        },
        "router": {
            "type": "object", "additionalProperties": False,
            "properties": {
                "port": {"type": "integer", "minimum": 0, "maximum": 65535,
                         "description": "router TCP port on 127.0.0.1; 0 = a free port"},
                "extra_listen": {"type": "array", "items": {"type": "string"},
                                 "description": "opt-in: more zenoh endpoints to listen on (e.g. tls/0.0.0.0:7447)"},
            },
        },
        "nodes": {
            "type": "object", "minProperties": 1,
            "propertyNames": {"pattern": NAME_RE},
            "additionalProperties": {
                "type": "object", "additionalProperties": False, "required": ["type"],
                "properties": {
                    "type": {"type": "string"},
                    "params": {"type": "object"},
                    "inputs": {"type": "object", "additionalProperties": {"type": "string"}},
                    "restart": {"enum": ["never", "on-failure"]},
                    "max_restarts": {"type": "integer", "minimum": 0},
                    "backoff_s": {"type": "number", "exclusiveMinimum": 0},
                    "max_backoff_s": {"type": "number", "exclusiveMinimum": 0},
                    "required": {"type": "boolean"},
                    "startup_timeout_s": {"type": "number", "exclusiveMinimum": 0},
                    "stop_timeout_s": {"type": "number", "exclusiveMinimum": 0},
                },
            },
        },
    },
}


class PipelineError(ValueError):
    """One or more problems, each naming file, node and key."""

    def __init__(self, errors: list[str]):
        self.errors = errors
        super().__init__("\n".join(errors))


@dataclasses.dataclass
class NodeConfig:
    name: str
    type: str
    spec: NodeSpec
    params: dict
    inputs: dict[str, str]  # input -> resolved source (node/stream or pbd/... or **)
    restart: str = "never"
    max_restarts: int = 3
    backoff_s: float = 0.5
    max_backoff_s: float = 5.0
    required: bool = True
    startup_timeout_s: float = 60.0
    stop_timeout_s: float = 10.0  # s from SIGTERM to SIGKILL: a clean stop (inputs closed, session closed) on a loaded machine


@dataclasses.dataclass
class Pipeline:
    path: str
    name: str
    cell: str
    text: str
    raw: dict
    nodes: dict[str, NodeConfig]
    cell_section: dict | None = None  # the cell's description (name, seed, overrides); None: only a name
    port: int = 0
    extra_listen: list = dataclasses.field(default_factory=list)
    pacing: "object | None" = None  # pbd.pacing.PaceConfig when the file names paced nodes

    def graph(self) -> dict:
        """Nodes with their input and output key expressions and schema names."""
        from . import bus
        import schemas

        out = {"pipeline": self.name, "cell": self.cell, "nodes": {}}
        for n in self.nodes.values():
            ins = {}
            for iname, ispec in n.spec.inputs.items():
                src = n.inputs.get(iname)
                if src:
                    ins[iname] = {"key": bus.resolve_source(self.cell, src),
                                  "schema": schemas.type_name(ispec.schema) if ispec.schema else "*",
                                  "policy": ispec.policy, "queue": ispec.queue, "timeout_s": ispec.timeout_s}
            outs = {o: {"key": bus.key(self.cell, n.name, o), "schema": schemas.type_name(ospec.schema)}
                    for o, ospec in n.spec.outputs.items()}
            outs["diagnostics"] = {"key": bus.key(self.cell, n.name, "diagnostics"),
                                   "schema": schemas.type_name(schemas.Diagnostics)}
            outs["log"] = {"key": bus.key(self.cell, n.name, "log"), "schema": "pbd.Log/1"}
            out["nodes"][n.name] = {"type": n.type, "inputs": ins, "outputs": outs, "params": n.params}
        return out


def _yaml_type(v) -> str:
    return {bool: "bool", int: "int", float: "float", str: "str", list: "list", dict: "map"}.get(type(v), type(v).__name__)


def _schema_errors(path, raw) -> list[str]:
    import jsonschema

    errs = []
    v = jsonschema.Draft202012Validator(PIPELINE_SCHEMA)
    for e in sorted(v.iter_errors(raw), key=lambda e: list(e.absolute_path)):
        p = list(e.absolute_path)
        if len(p) >= 2 and p[0] == "nodes":
            where = f"node '{p[1]}': key '{'.'.join(map(str, p[2:])) or p[1]}'"
            if e.validator == "additionalProperties" and len(p) == 2:
                extra = re.findall(r"'([^']+)' was unexpected", e.message)
                where = f"node '{p[1]}': key '{extra[0] if extra else '?'}'"
        elif p:
            where = f"key '{'.'.join(map(str, p))}'"
        else:
            where = "top level"
            extra = re.findall(r"'([^']+)' was unexpected", e.message)
            if extra:
                where = f"key '{extra[0]}'"
        errs.append(f"{path}: {where}: {e.message}")
    return errs


def raw_cell_name(raw: dict) -> str:
    """The cell's name in a pipeline's raw YAML: ``cell`` (a name), ``cell.name``, or the pipeline's name."""
    cell = raw.get("cell")
    if isinstance(cell, dict):
        return cell.get("name", raw["name"])
    return cell or raw["name"]


def load(path: str, overrides: list[str] | None = None, only: list[str] | None = None,
         text: str | None = None) -> Pipeline:
    """Load and validate a pipeline; raise PipelineError listing every problem.

    ``overrides``: ``node.param=value`` strings (value parsed as YAML).
    ``only``: keep just these nodes (their other inputs are left dangling on purpose).
    """
    if text is None:
        try:
            with open(path) as f:
                text = f.read()
        except OSError as e:
            raise PipelineError([f"{path}: cannot read: {e.strerror}"]) from None
    try:
        raw = safe_load_unique(text)  # a duplicate key (two nodes of one name) is an error, not the last one
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1} column {mark.column + 1}" if mark else ""
        raise PipelineError([f"{path}:{where}: not valid YAML: {getattr(e, 'problem', e)}"]) from None
    if not isinstance(raw, dict):
        raise PipelineError([f"{path}: top level: expected a mapping with 'name' and 'nodes'"])
    raw = copy.deepcopy(raw)
    errors = _schema_errors(path, raw)
    if errors:
        raise PipelineError(errors)

    for ov in overrides or []:
        k, eq, val = ov.partition("=")
        nname, dot, pname = k.partition(".")
        if not eq or not dot:
            errors.append(f"{path}: --set {ov!r}: expected node.param=value")
            continue
        if nname not in raw["nodes"]:
            errors.append(f"{path}: node '{nname}': --set {ov!r}: no such node")
            continue
        try:
            raw["nodes"][nname].setdefault("params", {})[pname] = yaml.safe_load(val)
        except yaml.YAMLError as e:
            errors.append(f"{path}: node '{nname}': --set {ov!r}: the value is not valid YAML "
                          f"({getattr(e, 'problem', None) or e}); quote a string, e.g. --set '{k}=\"{val}\"'")
    if only:
        missing = [n for n in only if n not in raw["nodes"]]
        for n in missing:
            errors.append(f"{path}: node '{n}': --only names a node that is not in the pipeline")
        raw["nodes"] = {k: v for k, v in raw["nodes"].items() if k in only}

    nodes: dict[str, NodeConfig] = {}
    for nname, ncfg in raw["nodes"].items():
        try:
            spec = load_spec(ncfg["type"])
        except LookupError as e:
            errors.append(f"{path}: node '{nname}': key 'type': {e}")
            continue
        except Exception as e:  # a node module that fails to import is a pipeline error too
            errors.append(f"{path}: node '{nname}': key 'type': cannot load {ncfg['type']!r}: {type(e).__name__}: {e}")
            continue
        params = dict(ncfg.get("params") or {})
        try:  # typed and bounded by the spec's params dataclass; params keep only what the file set
            typed = spec.make_params(params)
            params = {k: getattr(typed, k) for k in params}
        except ParamError as e:
            for key, msg in e.errors:
                f = spec.param_fields.get(key.removeprefix("params.").split("[")[0])
                unit = f" [unit: {f.unit or '-'}]" if f is not None else ""
                errors.append(f"{path}: node '{nname}': key '{key}': {msg}{unit}")
        inputs = {}
        for iname, src in (ncfg.get("inputs") or {}).items():
            if iname not in spec.inputs:
                errors.append(f"{path}: node '{nname}': key 'inputs.{iname}': {ncfg['type']} has no input "
                              f"'{iname}' (inputs: {', '.join(sorted(spec.inputs)) or 'none'})")
                continue
            inputs[iname] = src
        for iname, ispec in spec.inputs.items():
            inputs.setdefault(iname, ispec.source)
        kw = {k: ncfg[k] for k in ("restart", "max_restarts", "backoff_s", "max_backoff_s", "required",
                                   "startup_timeout_s", "stop_timeout_s") if k in ncfg}
        nodes[nname] = NodeConfig(nname, ncfg["type"], spec, params, inputs, **kw)

    # dangling inputs: node/stream must name a node of the pipeline and one of its outputs
    if not only:
        for n in nodes.values():
            for iname, src in n.inputs.items():
                if not src or src == "**" or src.startswith("pbd/"):
                    if not src and n.spec.inputs[iname].required:
                        errors.append(f"{path}: node '{n.name}': key 'inputs.{iname}': required input is not wired")
                    continue
                if "*" in src:
                    continue  # a wildcard may match several streams, or none yet: the quarantine checks it
                parts = src.split("/", 1)
                if len(parts) != 2:
                    errors.append(f"{path}: node '{n.name}': key 'inputs.{iname}': {src!r} is not node/stream")
                    continue
                sn, ss = parts
                if sn not in nodes:
                    if sn in raw["nodes"]:
                        continue  # the node exists but failed to load: already reported
                    errors.append(f"{path}: node '{n.name}': key 'inputs.{iname}': dangling input {src!r}: "
                                  f"no node '{sn}' in the pipeline")
                    continue
                outs = set(nodes[sn].spec.outputs) | {"diagnostics", "log"}
                if ss not in outs:
                    errors.append(f"{path}: node '{n.name}': key 'inputs.{iname}': dangling input {src!r}: "
                                  f"node '{sn}' has no output '{ss}' (outputs: {', '.join(sorted(outs))})")
        errors += wiring_errors(path, nodes, raw_cell_name(raw))  # schemas of the wired streams
    errors += router_errors(path, raw)
    errors += quarantine_errors(path, nodes, raw_cell_name(raw))
    pacing = None
    if raw.get("paced") and not only:
        pacing, perr = pace_config(path, raw["paced"], nodes)
        errors += perr
    if errors:
        raise PipelineError(errors)
    cell = raw.get("cell", raw["name"])
    section = cell_section(cell) if isinstance(cell, dict) else None
    if section is not None:
        section["name"] = raw_cell_name(raw)
    return Pipeline(path=path, name=raw["name"], cell=raw_cell_name(raw), text=text, raw=raw,
                    nodes=nodes, cell_section=section, pacing=pacing,
                    port=(raw.get("router") or {}).get("port", 0),
                    extra_listen=(raw.get("router") or {}).get("extra_listen", []))


def pace_config(path: str, paced, nodes: dict[str, NodeConfig]):
    """(PaceConfig or None, errors) from the ``paced:`` key: each paced node's upstreams are the nodes its inputs
    come from that are the clock or paced; the clock is named, or the one unpaced upstream of the paced nodes;
    its paced streams are its outputs the paced nodes read."""
    from .pacing import PaceConfig

    spec = {"nodes": list(paced)} if isinstance(paced, list) else dict(paced)
    names = spec["nodes"]
    errors = [f"{path}: key 'paced': no node '{n}' in the pipeline" for n in names if n not in nodes]
    if errors or not names:
        return None, errors

    def sources(n):  # (input, upstream node, stream) of n's node/stream inputs
        for iname, src in nodes[n].inputs.items():
            if src and "*" not in src and not src.startswith("pbd/") and "/" in src:
                sn, ss = src.split("/", 1)
                yield iname, sn, ss

    clock = spec.get("clock")
    if clock is None:
        ups = sorted({sn for n in names for _, sn, _ in sources(n) if sn not in names and sn in nodes})
        if len(ups) != 1:
            return None, [f"{path}: key 'paced': cannot tell the clock (the unpaced node the paced nodes read): "
                          f"{'candidates ' + ', '.join(ups) if ups else 'they read no other node'}; "
                          f"name it with paced: {{nodes: [...], clock: NODE}}"]
        clock = ups[0]
    elif clock not in nodes:
        return None, [f"{path}: key 'paced.clock': no node '{clock}' in the pipeline"]
    graph, streams = {}, set()
    for n in names:
        ups = tuple(sorted({sn for _, sn, _ in sources(n) if sn == clock or sn in names}))
        if not ups:
            errors.append(f"{path}: key 'paced': node '{n}' reads neither the clock '{clock}' nor a paced node")
        graph[n] = ups
        streams |= {ss for _, sn, ss in sources(n) if sn == clock}
    if errors:
        return None, errors
    try:
        reads = {n: tuple(sorted({ss for _, sn, ss in sources(n) if sn == clock})) for n in names}
        cfg = PaceConfig(clock=clock, nodes=graph, streams=tuple(sorted(streams)), reads=reads,
                         timeout_s=float(spec.get("timeout_s", 5.0)), lag_s=spec.get("lag_s"),
                         start_timeout_s=max(nodes[n].startup_timeout_s for n in names))
    except ValueError as e:
        return None, [f"{path}: key 'paced': {e}"]
    return cfg, []


def paced_inputs(p: "Pipeline", node: str) -> list[str]:
    """The inputs of paced node ``node`` that come from the clock or another paced node (what it acks)."""
    cfg = p.pacing
    if cfg is None or node not in cfg.nodes:
        return []
    ups = set(cfg.nodes[node])
    return sorted(i for i, src in p.nodes[node].inputs.items()
                  if src and "/" in src and not src.startswith("pbd/") and src.split("/", 1)[0] in ups)


def quarantine_errors(path: str, nodes: dict[str, NodeConfig], cell: str = "") -> list[str]:
    """DESIGN rule 6, from the specs alone: an output declared ``truth`` reaches only sinks and evaluators; one
    declared ``privileged`` only renderers, evaluators and sinks. An input reaches an output when their key
    expressions intersect (zenoh's own test, so wildcards such as ``sim/*/x`` are caught too)."""
    import zenoh

    from . import bus

    guarded = []  # (key expression, "truth" | "privileged", node, output)
    for m in nodes.values():
        for oname, o in m.spec.outputs.items():
            if o.truth or o.privileged:
                guarded.append((zenoh.KeyExpr(bus.key(cell, m.name, oname)), "truth" if o.truth else "privileged",
                                m.name, oname))
    errs = []
    for n in nodes.values():
        if n.spec.sink or n.spec.role == "evaluator" or not guarded:
            continue
        for iname, src in n.inputs.items():
            if not src:
                continue
            try:
                ke = zenoh.KeyExpr(bus.resolve_source(cell, src))
            except Exception as e:  # zenoh refuses it: so would the subscriber
                errs.append(f"{path}: node '{n.name}': key 'inputs.{iname}': {src!r} is not a valid key "
                            f"expression: {e}")
                continue
            for gke, kind, m, oname in guarded:
                if m == n.name or not ke.intersects(gke):
                    continue
                if kind == "truth":
                    errs.append(f"{path}: node '{n.name}': key 'inputs.{iname}': {src!r} reaches ground truth "
                                f"'{m}/{oname}'; only sinks and evaluators may read it (DESIGN rule 6)")
                elif n.spec.role != "renderer":
                    errs.append(f"{path}: node '{n.name}': key 'inputs.{iname}': {src!r} reaches privileged "
                                f"'{m}/{oname}'; only renderers, sinks and evaluators may read it (DESIGN rule 6)")
    return errs


def write_schema(path: str):
    import json

    with open(path, "w") as f:
        json.dump(PIPELINE_SCHEMA, f, indent=2)
        f.write("\n")


def repo_root() -> str:
    return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
