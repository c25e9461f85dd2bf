"""The node contract: everything a node author imports. No Zenoh here; :mod:`pbd.engine` binds a spec to the bus.

A node module reads top to bottom: why it exists (docstring), its parameters, its logic, then its spec::

    @dataclasses.dataclass(frozen=True)
    class ScaleParams:
        gain: float = param(1.0, unit="1", doc="scale factor", gt=0)

    class Scale(Logic):                      # self.params: ScaleParams; never Zenoh, never the wall clock
        def on_pose(self, msg):              # one method per input: on_<input>(msg)
            return [("pose", scaled(msg, self.params.gain))]

    NODE = NodeSpec(name="scale", logic=Scale, params=ScaleParams,
                    inputs={"pose": Input(PoseStamped, source="source/pose")},
                    outputs={"pose": Output(PoseStamped)})

Handlers (``on_<input>(msg)``, ``on_tick()``, ``on_stale(input)``, ``close()``) return an iterable of
``(output, message)`` pairs, or None. An input without its own ``on_<input>`` goes to ``on_message(input, msg)``.
``NODE.make_logic(params, cell=...)`` builds the logic without a bus (tests, benchmarks, replay); its
``handle(input, msg)``, ``handle_tick()``, ``handle_stale(input)`` and ``handle_close()`` call the handlers
and check what they return: an output the spec does not have, or a message of the wrong type, raises
:class:`OutputError` naming the node, the output and the outputs it has (live, the engine logs it as a defect).

Parameters are one frozen dataclass whose fields are declared with :func:`param` (default, unit, doc,
choices, bounds). The pipeline's values are checked against it by ``pbd check``: each error names the key.

A node that declares ``needs_cell=True`` gets ``self.cell`` (before its ``__init__`` runs), built from the
pipeline's ``cell:`` section by the one function registered with :func:`set_cell_builder`.

A node that needs to know about the run (its folder, the pipeline's text, the code's revision: sinks do) lists the
items of :class:`RunContext` it needs, ``NodeSpec(run_context=("run_dir", "pipeline"))``, and gets them as
``self.run``; a node that lists none gets ``self.run = None``. Nothing reaches a node by the name of a parameter.
A sink (it reads every stream, ``**``, or says ``sink=True``) starts first and stops last; ``switch`` names the
``pbd launch`` option that can leave it out of a run or hand it a value (``self.run.switch``).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import importlib
import math
import numbers
import os
import re
import typing
from typing import Any, Callable, Iterable

from schemas import Header

__all__ = [
    "FatalError", "Input", "Logic", "NodeSpec", "NoParams", "Output", "OutputError", "ParamError", "ParamField",
    "RateGate", "RawSample", "RunContext", "add_bench", "add_rerun_mappings", "build_cell", "cell_section", "header", "param", "param_fields",
    "set_cell_builder", "to_ns",
]

Out = Iterable[tuple[str, Any]] | None


# ---------------------------------------------------------------- parameters

_META = "pbd.param"


@dataclasses.dataclass(frozen=True)
class ParamField:
    """One declared parameter: name, Python type, default, unit ("1" dimensionless, "" text), doc, constraints."""

    name: str
    type: Any
    default: Any
    unit: str = ""
    doc: str = ""
    choices: tuple | None = None
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    finite: bool = True

    def constraint_text(self) -> str:
        c = [f"{op} {v:g}" for op, v in ((">", self.gt), (">=", self.ge), ("<", self.lt), ("<=", self.le))
             if v is not None]
        if self.choices is not None:
            c.append("one of " + ", ".join(map(repr, self.choices)))
        return ", ".join(c)


def param(default, *, unit: str = "", doc: str = "", choices: Iterable | None = None, gt: float | None = None,
          ge: float | None = None, lt: float | None = None, le: float | None = None, finite: bool = True):
    """A field of a frozen params dataclass: ``default``, ``unit``, ``doc``, allowed ``choices`` and bounds
    (``gt`` >, ``ge`` >=, ``lt`` <, ``le`` <=, for numbers and each element of a list of numbers).
    Floats must be finite unless ``finite=False`` (then only NaN is refused)."""
    meta = {_META: dict(unit=unit, doc=doc, choices=None if choices is None else tuple(choices), gt=gt, ge=ge,
                        lt=lt, le=le, finite=finite)}
    if isinstance(default, (list, dict, set)):
        return dataclasses.field(default_factory=lambda d=default: copy.deepcopy(d), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


@dataclasses.dataclass(frozen=True)
class NoParams:
    """The parameters of a node that has none."""


def param_fields(cls) -> dict[str, ParamField]:
    """The declared parameters of a params dataclass, in declaration order."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        meta = f.metadata.get(_META)
        if meta is None:
            raise TypeError(f"{cls.__name__}.{f.name}: declare parameters with pbd.contract.param(default, unit=, "
                            f"doc=) so that each has a default, unit and doc")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        out[f.name] = ParamField(f.name, hints[f.name], default, **meta)
    return out


class ParamError(ValueError):
    """Parameter values that do not fit their declaration: ``errors`` lists ``(key, message)``."""

    def __init__(self, errors: list[tuple[str, str]], where: str = ""):
        self.errors = errors
        super().__init__("; ".join(f"{where}{k}: {m}" for k, m in errors))


def _coerce(f: ParamField, value, key: str) -> Any:
    """``value`` (from YAML/JSON) as ``f``'s type, or ParamError naming ``key``."""
    t = f.type
    origin = typing.get_origin(t) or t
    args = typing.get_args(t)

    def scalar(v, typ, k):
        if typ is Any:
            return v
        if typ is float:
            if isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            if not isinstance(v, float):
                raise ParamError([(k, f"expected float, got {type(v).__name__} ({v!r})")])
            if math.isnan(v) or (f.finite and math.isinf(v)):
                raise ParamError([(k, f"must be {'finite' if f.finite else 'a number'}, got {v!r}")])
        elif typ is int:
            if isinstance(v, float) and v.is_integer() and not isinstance(v, bool):
                v = int(v)
            if not isinstance(v, int) or isinstance(v, bool):
                raise ParamError([(k, f"expected int, got {type(v).__name__} ({v!r})")])
        elif typ in (bool, str):
            if not isinstance(v, typ):
                raise ParamError([(k, f"expected {typ.__name__}, got {type(v).__name__} ({v!r})")])
        elif isinstance(typ, type) and not isinstance(v, typ):
            raise ParamError([(k, f"expected {typ.__name__}, got {type(v).__name__} ({v!r})")])
        if typ in (int, float):
            for op, bound, ok in ((">", f.gt, lambda a, b: a > b), (">=", f.ge, lambda a, b: a >= b),
                                  ("<", f.lt, lambda a, b: a < b), ("<=", f.le, lambda a, b: a <= b)):
                if bound is not None and not ok(v, bound):
                    raise ParamError([(k, f"must be {op} {bound:g}, got {v!r}")])
        return v

    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ParamError([(key, f"expected a list, got {type(value).__name__} ({value!r})")])
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise ParamError([(key, f"expected {len(args)} values, got {len(value)}")])
            items = [scalar(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        else:
            et = args[0] if args else Any
            items = [scalar(v, et, f"{key}[{i}]") for i, v in enumerate(value)]
        value = origin(items)
    elif origin is dict:
        if not isinstance(value, dict):
            raise ParamError([(key, f"expected a mapping, got {type(value).__name__} ({value!r})")])
    else:
        value = scalar(value, t, key)
    if f.choices is not None and value not in f.choices:
        raise ParamError([(key, f"must be one of {list(f.choices)}, got {value!r}")])
    return value


def make_params(cls, values: dict | None = None, where: str = ""):
    """An instance of params dataclass ``cls`` from ``values`` (YAML/JSON); ParamError lists every bad key
    (``params.<name>``), unknown ones included. The defaults are checked too (a declaration error)."""
    fields = param_fields(cls)
    values = dict(values or {})
    kw, errors = {}, []
    for name, f in fields.items():
        try:
            kw[name] = _coerce(f, values.pop(name) if name in values else copy.deepcopy(f.default), f"params.{name}")
        except ParamError as e:
            errors += e.errors
    for name in values:
        near = difflib.get_close_matches(name, fields, n=1)
        errors.append((f"params.{name}", f"unknown parameter{f' (did you mean {near[0]!r}?)' if near else ''}; "
                                         f"known: {', '.join(fields) or 'none'}"))
    if errors:
        raise ParamError(errors, where)
    try:
        return cls(**kw)
    except (ValueError, TypeError) as e:  # a __post_init__ check across fields
        raise ParamError([("params", str(e))], where) from None


# ---------------------------------------------------------------- streams

@dataclasses.dataclass(frozen=True)
class Input:
    """An input stream.

    ``schema``: the message class, or None for raw samples (:class:`RawSample`). ``source``: the default
    ``node/stream`` it reads (the pipeline may rewire it); "**" means every stream of the cell (a sink).
    ``policy``: "latest" (keep the newest ``queue`` messages of each stream it matches) or "all" (never drop).
    ``timeout_s``: staleness timeout in s (0 = none): ``on_stale(input)`` is called once when it goes quiet.
    """

    schema: type | None
    source: str = ""
    policy: str = "latest"
    queue: int = 1
    timeout_s: float = 0.0
    required: bool = True
    doc: str = ""

    def __post_init__(self):
        if self.policy not in ("latest", "all"):
            raise ValueError(f"Input policy must be 'latest' or 'all', got {self.policy!r}")
        if self.queue < 1:
            raise ValueError(f"Input queue must be >= 1, got {self.queue}")


@dataclasses.dataclass(frozen=True)
class Output:
    """An output stream: message class, ``reliable`` (block rather than drop under congestion), ``express``
    (send at once, no batching), the absolute ``tolerance`` replay uses to compare recorded and fresh outputs.

    Quarantine (DESIGN rule 6): ``truth`` marks ground truth (only evaluators and sinks may read it),
    ``privileged`` marks state a real cell would not have, such as true poses of every body (renderers too).
    ``rate``: the declared rate in sim time (Hz), for the honest-rate reports: a number, the name of a
    parameter, or a function of the params; None: not declared.
    """

    schema: type
    reliable: bool = True
    express: bool = True
    tolerance: float = 1e-9
    truth: bool = False
    privileged: bool = False
    doc: str = ""
    rate: Any = None


@dataclasses.dataclass
class RawSample:
    """A raw input sample (for inputs declared with ``schema=None``)."""

    key: str
    payload: bytes
    type: str | None
    seq: int | None
    stamp_ns: int | None
    recv_wall_ns: int


# ---------------------------------------------------------------- the run

@dataclasses.dataclass(frozen=True)
class RunContext:
    """What ``pbd launch`` knows of the run. A node gets the items its spec lists in ``run_context`` (those it
    does not list keep these empty defaults, as they do outside a launch: tests, replay)."""

    run_dir: str = ""  # the run folder (absolute) that every sink of the run writes to
    pipeline: str = ""  # the pipeline's name
    pipeline_yaml: str = ""  # the text of the pipeline file
    git_rev: str = ""  # revision of the code that runs ('' = not known)
    params_json: str = ""  # every node's parameters as the run uses them (defaults resolved, --set applied), JSON
    switch: str = ""  # the value ``pbd launch`` gave the option named by the spec's ``switch`` ('' = none given)

    @classmethod
    def items(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    def only(self, items: Iterable[str]) -> RunContext:
        """This context with the items not in ``items`` left empty."""
        return RunContext(**{k: getattr(self, k) for k in items})


# ---------------------------------------------------------------- logic

class FatalError(RuntimeError):
    """Raised by logic when it cannot go on; the process exits non-zero."""


class OutputError(RuntimeError):
    """A handler returned an output its node does not have, or a message of the wrong type: a defect in the
    node's code (raised in tests and by ``handle_*``; logged as a defect by the engine)."""


def handler_name(input: str) -> str:
    """The method that handles ``input``: ``on_<input>`` (characters other than letters, digits and _ -> _)."""
    return "on_" + re.sub(r"\W", "_", input)


class Logic:
    """Base class of a node's logic. Override what you need:

    ``on_<input>(msg)`` per input (else ``on_message(input, msg)``), ``on_tick()`` (at the spec's ``tick_hz``),
    ``on_stale(input)``, ``close()``; each returns an iterable of ``(output, message)`` or None.
    ``self.params`` (the params dataclass), ``self.cell`` (when the spec ``needs_cell``), ``self.run`` (a
    :class:`RunContext`, when the spec lists ``run_context`` items), ``self.node_name`` and ``self.cell_name``
    are set before ``__init__`` runs.
    """

    spec: NodeSpec | None = None
    node_name = ""  # the instance name and cell name
    cell_name = ""
    cell: Any = None
    run: RunContext | None = None

    def __init__(self, params):
        self.params = params

    def on_message(self, input: str, msg) -> Out:
        """Messages of an input without its own handler; by default: hand them to ``on_<input>``, if any."""
        fn = getattr(self, handler_name(input), None)
        return fn(msg) if fn is not None else None

    def on_tick(self) -> Out:
        return None

    def on_stale(self, input: str) -> Out:
        return None

    def close(self) -> Out:
        return None

    # -- the calls tests, replay and the engine make: dispatch, then check what came back
    def handler(self, input: str) -> Callable[[Any], Out]:
        """The callable that handles messages of ``input``: ``on_<input>``, else ``on_message`` bound to it."""
        fn = getattr(self, handler_name(input), None)
        if fn is not None:
            return fn
        on_message = self.on_message
        return lambda msg: on_message(input, msg)

    def handle(self, input: str, msg) -> list[tuple[str, Any]]:
        return self._checked(self.handler(input)(msg), handler_name(input))

    def handle_tick(self) -> list[tuple[str, Any]]:
        return self._checked(self.on_tick(), "on_tick")

    def handle_stale(self, input: str) -> list[tuple[str, Any]]:
        return self._checked(self.on_stale(input), "on_stale")

    def handle_close(self) -> list[tuple[str, Any]]:
        return self._checked(self.close(), "close")

    def _checked(self, out, where: str) -> list[tuple[str, Any]]:
        if self.spec is None:
            raise TypeError(f"{type(self).__name__} was not built by NodeSpec.make_logic: no spec to check against")
        return check_outputs(self.spec, out, where, self.node_name)


def output_error(spec: NodeSpec, output, msg, where: str = "", node_name: str = "") -> OutputError | None:
    """The :class:`OutputError` for ``(output, msg)`` from handler ``where``, or None if it fits the spec."""
    o = spec.outputs.get(output) if isinstance(output, str) else None
    node = f"node '{node_name or spec.name}'" + (f" ({spec.name})" if node_name and node_name != spec.name else "")
    by = f" from {where}" if where else ""
    if o is None:
        near = difflib.get_close_matches(str(output), spec.outputs, n=1) if isinstance(output, str) else []
        return OutputError(f"{node}: output {output!r}{by} is not an output of the node"
                           f"{f' (did you mean {near[0]!r}?)' if near else ''}; its outputs: "
                           f"{', '.join(spec.outputs) or 'none'}")
    if not isinstance(msg, o.schema):
        return OutputError(f"{node}: output {output!r}{by} carries {o.schema.__name__}, got {type(msg).__name__}")
    return None


def check_outputs(spec: NodeSpec, out, where: str = "", node_name: str = "") -> list[tuple[str, Any]]:
    """What a handler returned, as a list of ``(output, message)``; OutputError if anything does not fit."""
    if out is None:
        return []
    if isinstance(out, tuple) and len(out) == 2 and isinstance(out[0], str):
        raise OutputError(f"node '{node_name or spec.name}': {where} returned one (output, message) pair; "
                          f"return a list of them: [({out[0]!r}, msg)]")
    items = list(out)
    for it in items:
        if not (isinstance(it, tuple) and len(it) == 2):
            raise OutputError(f"node '{node_name or spec.name}': {where} returned {type(it).__name__} "
                              f"where an (output, message) pair belongs")
        err = output_error(spec, it[0], it[1], where, node_name)
        if err is not None:
            raise err
    return items


# ---------------------------------------------------------------- node packages and what they register

NODE_PACKAGES_ENV = "PBD_NODE_PACKAGES"  # colon-separated packages searched for a bare node type name
DEFAULT_NODE_PACKAGES = ("nodes",)


def node_packages() -> tuple[str, ...]:
    env = os.environ.get(NODE_PACKAGES_ENV)
    return tuple(p for p in env.split(":") if p) if env else DEFAULT_NODE_PACKAGES


def import_node_packages() -> None:
    """Import each node package (what it registers: the cell builder, its rerun mappings), once."""
    for pkg in node_packages():
        try:
            importlib.import_module(pkg)
        except ModuleNotFoundError as e:
            if e.name != pkg:
                raise


_cell_builder: Callable[[dict], Any] | str | None = None


def set_cell_builder(fn: Callable[[dict], Any] | str) -> None:
    """Register THE function that builds the cell from a pipeline's ``cell:`` section (a callable, or
    ``"module:function"`` imported on first use, so that registering costs nothing)."""
    global _cell_builder
    _cell_builder = fn


def cell_section(section: dict | str | None) -> dict:
    """A pipeline's ``cell:`` section in full: ``{"name", "seed", "overrides"}`` (a string is just the name)."""
    if isinstance(section, str):
        section = {"name": section}
    section = dict(section or {})
    return {"name": section.get("name", "cell"), "seed": section.get("seed", 0),
            "overrides": dict(section.get("overrides") or {})}


def build_cell(section: dict | str | None = None):
    """The cell described by ``section`` (see :func:`cell_section`), built by the registered builder."""
    global _cell_builder
    if _cell_builder is None:
        import_node_packages()  # where builders are registered
    if _cell_builder is None:
        raise RuntimeError("no cell builder registered (pbd.contract.set_cell_builder): a node that needs the "
                           "cell must live in a package that registers one")
    if isinstance(_cell_builder, str):
        mod, _, attr = _cell_builder.partition(":")
        _cell_builder = getattr(importlib.import_module(mod), attr)
    return _cell_builder(cell_section(section))


_rerun_modules: list[str] = []


def add_rerun_mappings(module: str) -> None:
    """Name a module whose import registers rerun mappings (``pbd.rerun_mirror.mapper``) for the messages a
    node package owns; only the mirror imports it, so node processes never load rerun."""
    if module not in _rerun_modules:
        _rerun_modules.append(module)


def rerun_mappings() -> tuple[str, ...]:
    return tuple(_rerun_modules)


_benches: dict[str, str] = {}


def add_bench(name: str, target: str) -> None:
    """Name a benchmark ``"module:function"`` (``fn(seconds) -> dict`` of JSON figures) for ``pbd bench NAME``."""
    _benches[name] = target


def benches() -> dict[str, str]:
    return dict(_benches)


# ---------------------------------------------------------------- the spec

@dataclasses.dataclass(frozen=True)
class NodeSpec:
    """A node type: its logic class, params dataclass, inputs and outputs, and how the engine runs it.

    ``tick_hz``: rate of ``on_tick`` (0: none; a parameter named ``tick_hz`` overrides it; < 0: as fast as
    possible). ``tick_catch_up_s``: within this lag the engine catches up on missed ticks, beyond it skips them.
    ``role`` (DESIGN rule 6): "" ordinary, "renderer" may read privileged outputs, "evaluator" also truth
    (a sink, an input on "**", may read everything). ``needs_cell``: True gives the logic ``self.cell``;
    "optional" gives it only when the pipeline describes a cell (a ``cell:`` mapping), else None.
    ``sink``: the node subscribes to every stream of the cell (an input on "**" makes it one anyway): it starts
    first and stops last, and may read everything. ``switch``: the ``pbd launch`` option that governs the node
    ("record": ``--no-record`` leaves it out; "rerun": ``--rerun none`` leaves it out, ``--rerun MODE`` hands it
    MODE as ``self.run.switch``). ``run_context``: the :class:`RunContext` items the node gets as ``self.run``.
    """

    name: str
    logic: type
    params: type = NoParams
    inputs: dict[str, Input] = dataclasses.field(default_factory=dict)
    outputs: dict[str, Output] = dataclasses.field(default_factory=dict)
    tick_hz: float = 0.0
    tick_catch_up_s: float = 0.0
    role: str = ""
    needs_cell: bool | str = False
    sink: bool = False
    switch: str = ""
    run_context: tuple[str, ...] = ()
    doc: str = ""

    ROLES = ("", "renderer", "evaluator")

    def __post_init__(self):
        where = f"NodeSpec {self.name!r}"
        if not (isinstance(self.logic, type) and issubclass(self.logic, Logic)):
            raise TypeError(f"{where}: logic must be a subclass of pbd.contract.Logic, got {self.logic!r}")
        if not (dataclasses.is_dataclass(self.params) and isinstance(self.params, type)):
            raise TypeError(f"{where}: params must be a frozen dataclass type, got {self.params!r}")
        if not self.params.__dataclass_params__.frozen:
            raise TypeError(f"{where}: params dataclass {self.params.__name__} must be frozen")
        object.__setattr__(self, "param_fields", param_fields(self.params))
        if self.role not in self.ROLES:
            raise ValueError(f"{where}: role must be one of {self.ROLES}, got {self.role!r}")
        if self.needs_cell not in (False, True, "optional"):
            raise ValueError(f"{where}: needs_cell must be False, True or 'optional', got {self.needs_cell!r}")
        object.__setattr__(self, "sink", bool(self.sink) or any(i.source == "**" for i in self.inputs.values()))
        object.__setattr__(self, "run_context", tuple(self.run_context))
        unknown = [k for k in self.run_context if k not in RunContext.items()]
        if unknown:
            raise ValueError(f"{where}: run_context {unknown} are not items of the run; they are: "
                             f"{', '.join(RunContext.items())}")
        if "switch" in self.run_context and not self.switch:
            raise ValueError(f"{where}: run_context lists 'switch' but the spec names no switch")
        known = {handler_name(i) for i in self.inputs} | {"on_message", "on_tick", "on_stale"}
        for attr in dir(self.logic):  # a misspelt handler would never be called
            if attr.startswith("on_") and attr not in known and callable(getattr(self.logic, attr)):
                raise TypeError(f"{where}: {self.logic.__name__}.{attr} handles no input of the node (inputs: "
                                f"{', '.join(self.inputs) or 'none'})")
        overrides_on_message = self.logic.on_message is not Logic.on_message
        for iname in self.inputs:
            if not overrides_on_message and not hasattr(self.logic, handler_name(iname)):
                raise TypeError(f"{where}: input {iname!r} has no handler: define {self.logic.__name__}."
                                f"{handler_name(iname)}(msg) (or on_message(input, msg))")
        if self.tick_hz and self.logic.on_tick is Logic.on_tick and "tick_hz" not in self.param_fields:
            raise TypeError(f"{where}: tick_hz is set but {self.logic.__name__} has no on_tick")

    param_fields: dict[str, ParamField] = dataclasses.field(init=False, repr=False, compare=False, default=None)

    def make_params(self, values: dict | None = None, where: str = ""):
        """The params dataclass from ``values``; ParamError names each bad key."""
        return make_params(self.params, values, where)

    def make_logic(self, values: dict | None = None, cell=None, *, node_name: str = "", cell_name: str = "",
                   run: RunContext | dict | None = None):
        """The logic, without a bus. ``values``: parameter values (or an instance of the params dataclass);
        ``cell``: a built cell, or a ``cell:`` section (dict/str) to build it from, or None (the default
        cell when ``needs_cell`` is True; none when "optional"); ``run``: the run's context (a RunContext or
        a dict of its items), of which the logic gets the items its spec lists (none listed: ``run`` None)."""
        params = values if isinstance(values, self.params) else self.make_params(values)
        logic = self.logic.__new__(self.logic)
        logic.spec, logic.node_name, logic.cell_name = self, node_name or self.name, cell_name
        if self.run_context:
            run = run if isinstance(run, RunContext) else RunContext(**(run or {}))
            logic.run = run.only(self.run_context)
        if self.needs_cell:
            if cell is None or isinstance(cell, (dict, str)):  # a section (or just a name): build it
                cell = build_cell(cell) if self.needs_cell is True or isinstance(cell, dict) else None
            logic.cell = cell
        logic.__init__(params)
        return logic

    def describe(self) -> str:
        """Inputs, outputs and parameters, as text (``pbd describe``)."""
        import schemas

        lines = [f"{self.name} ({self.logic.__module__}.{self.logic.__name__})"]
        first = (self.doc or (self.logic.__module__ and _module_doc(self.logic.__module__)) or "").strip()
        if first:
            lines.append("  " + first.splitlines()[0])
        flags = [f"role: {self.role}" if self.role else "", "sink" if self.sink else "",
                 f"switch: {self.switch}" if self.switch else "",
                 f"run context: {', '.join(self.run_context)}" if self.run_context else "",
                 f"needs the cell{' (optional)' if self.needs_cell == 'optional' else ''}" if self.needs_cell else "",
                 f"tick {self.tick_hz:g} Hz" if self.tick_hz else ""]
        if any(flags):
            lines.append("  " + "; ".join(f for f in flags if f))
        lines.append("inputs:" if self.inputs else "inputs: none")
        for n, i in self.inputs.items():
            t = schemas.type_name(i.schema) if i.schema is not None else "* (raw)"
            extra = [f"from {i.source}" if i.source else "unwired", i.policy + (f"x{i.queue}" if i.queue > 1 else "")]
            if i.timeout_s:
                extra.append(f"stale after {i.timeout_s:g} s")
            if not i.required:
                extra.append("optional")
            lines.append(f"  {n:<16} {t:<24} {', '.join(extra)}" + (f"  -- {i.doc}" if i.doc else ""))
        lines.append("outputs:" if self.outputs else "outputs: none")
        for n, o in self.outputs.items():
            extra = [x for x, on in (("truth", o.truth), ("privileged", o.privileged),
                                     ("best effort", not o.reliable)) if on]
            lines.append(f"  {n:<16} {schemas.type_name(o.schema):<24} {', '.join(extra)}"
                         + (f"  -- {o.doc}" if o.doc else ""))
        lines.append("params:" if self.param_fields else "params: none")
        for n, f in self.param_fields.items():
            c = f.constraint_text()
            lines.append(f"  {n:<16} {f.default!r:<12} [{f.unit or '-'}]  {f.doc}" + (f" ({c})" if c else ""))
        return "\n".join(lines)


def _module_doc(module: str) -> str:
    import sys

    m = sys.modules.get(module)
    return (m.__doc__ or "") if m is not None else ""


# ---------------------------------------------------------------- helpers

def to_ns(t_s: float) -> int:
    """Seconds -> integer nanoseconds (rounded)."""
    return int(round(t_s * 1e9))


def header(stamp, frame_id: str = "") -> Header:
    """A Header stamped with ``stamp``: integer sim time in ns, a Header, or a message carrying a header (its
    stamp is copied; the runtime sets ``seq`` when it publishes)."""
    if isinstance(stamp, Header):
        ns = stamp.stamp_ns
    elif hasattr(stamp, "header"):
        ns = stamp.header.stamp_ns
    elif isinstance(stamp, numbers.Integral) and not isinstance(stamp, bool):  # int, numpy integers
        ns = int(stamp)
    else:
        raise TypeError(f"header(): stamp must be int ns, a Header or a message with a header, got "
                        f"{type(stamp).__name__} (seconds: use to_ns)")
    return Header(stamp_ns=ns, frame_id=frame_id)


class RateGate:
    """A rate gate in sim time: ``due(stamp_ns)`` is True at most once per ``1 / hz`` s of sim time.

    The first stamp is due; then a stamp is due once it reaches the next slot (slots keep their phase while
    on time, and restart from the stamp after a jump of more than one period). A stamp earlier than the last
    one seen (time went backwards: a restarted sim, a replay looping) restarts the gate: it is due at once.
    """

    def __init__(self, hz: float):
        if not (isinstance(hz, (int, float)) and math.isfinite(hz) and hz > 0):
            raise ValueError(f"RateGate: hz must be finite and > 0, got {hz!r}")
        self.period_ns = max(1, int(round(1e9 / hz)))
        self.next_due: int | None = None
        self.last: int | None = None

    def reset(self):
        self.next_due = self.last = None

    def due(self, stamp_ns: int) -> bool:
        if self.last is not None and stamp_ns < self.last:
            self.next_due = None  # time went backwards
        self.last = stamp_ns
        if self.next_due is not None and stamp_ns < self.next_due:
            return False
        late = self.next_due is None or stamp_ns - self.next_due > self.period_ns
        self.next_due = (stamp_ns if late else self.next_due) + self.period_ns
        return True
