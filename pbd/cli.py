"""The ``pbd`` command line: launch, check, graph, describe, info, rerun, replay, bench, demo, schema, run, eval."""

from __future__ import annotations

import argparse
import json
import os
import re
import sys


def _load(args, path, **kw):
    from .pipeline import PipelineError, load

    try:
        return load(path, **kw)
    except PipelineError as e:
        for line in e.errors:
            print(line, file=sys.stderr)
        sys.exit(2)


def cmd_launch(args):
    from .launcher import launch

    if args.duration is not None and not args.duration >= 0:
        print(f"pbd launch: --duration must be >= 0 s, got {args.duration}", file=sys.stderr)
        return 2

    only = args.only.split(",") if args.only else None
    p = _load(args, args.pipeline, overrides=args.set, only=only)
    replace = args.replace.split(",") if args.replace else None
    if bool(replace) != bool(args.replay):
        print("--replay RUN.mcap and --replace N1,N2 go together: the recorded outputs of the replaced nodes "
              "stand in for them (replaying everything would put two publishers on every live stream)",
              file=sys.stderr)
        return 2
    # the switches sinks may answer to (NodeSpec.switch): None leaves them out, a value is theirs to read
    switches = {"record": None} if args.no_record else {}
    if args.rerun:
        switches["rerun"] = None if args.rerun == "none" else args.rerun
    elif args.no_record:  # nothing on disk: no rerun file either (--rerun serve keeps a live viewer)
        switches["rerun"] = None
    try:
        return launch(p, duration=args.duration, record_dir=args.record, switches=switches, replay=args.replay,
                      replace=replace)
    except (ValueError, RuntimeError) as e:  # bad arguments, a router that cannot start
        print(f"pbd launch: {_one_line(e)}", file=sys.stderr)
        return 2


def cmd_check(args):
    p = _load(args, args.pipeline, overrides=args.set)
    print(f"{args.pipeline}: ok ({len(p.nodes)} nodes, cell '{p.cell}')")
    return 0


def cmd_describe(args):
    from .pipeline import load_spec

    try:
        spec = load_spec(args.type)
    except LookupError as e:
        print(f"pbd describe: {e}", file=sys.stderr)
        return 2
    print(spec.describe())
    return 0


def cmd_graph(args):
    p = _load(args, args.pipeline)
    g = p.graph()
    if args.json:
        print(json.dumps(g, indent=2, default=str))
    else:
        for name, n in g["nodes"].items():
            print(f"{name} ({n['type']})")
            for i, v in n["inputs"].items():
                print(f"  <- {i}: {v['key']} [{v['schema']}]")
            for o, v in n["outputs"].items():
                print(f"  -> {o}: {v['key']} [{v['schema']}]")
    return 0


def cmd_info(args):
    from .mcap_io import format_info, info, resolve_files

    d = info(args.run)
    if args.validate:
        from .mcap_check import validate_payloads

        d["validation"] = [validate_payloads(p) for p in resolve_files(args.run)]
    run_rates = _run_rates(d["path"])
    if args.json:
        print(json.dumps({**d, **run_rates}, indent=2, default=str))
    else:
        print(format_info(d))
        if run_rates:
            print(format_rates(run_rates))
    if args.validate:
        bad = sum(v["invalid"] for v in d["validation"])
        if not args.json:
            for v in d["validation"]:
                print(f"validate: {v['path']}: {v['checked']} payloads checked against their schemas, "
                      f"{v['invalid']} invalid, {v['no_schema']} without a schema")
                for e in v["errors"]:
                    print(f"  {e}")
                if v.get("legacy_schemas"):
                    print("  note: this file's schemas predate the stated msgpack mapping (they describe bin data "
                          "as base64 text), so its array payloads fail them; pbd decodes them regardless")
        return 1 if bad else 0
    return 0


def cmd_recover(args):
    from .mcap_check import recover

    r = recover(args.file, args.output)
    lost = f"; {r['dropped_chunks']} damaged chunks dropped" if r["dropped_chunks"] else ""
    cut = f"; the original was cut at byte {r['cut_at']}" if r["cut_at"] is not None else ""
    print(f"{r['path']}: {r['messages']} messages in {r['chunks']} chunks, summary and indexes written{cut}{lost}")
    return 0


def _run_rates(first_file: str) -> dict:
    """The ``run`` and ``rates`` sections of the summary.json next to a run's files (written by the launcher)."""
    from pathlib import Path

    p = Path(first_file).parent / "summary.json"
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError):
        return {}
    return {k: data[k] for k in ("run", "rates") if k in data}


def format_rates(d: dict) -> str:
    """Text of a run's honest rates: the run's rtf and shortfall, then per node and stream the declared rate
    and the achieved rates in sim time and wall time."""
    run = d.get("run", {})
    lines = [f"run:      rtf {run.get('rtf', 0):.3f}"
             + (f", paced: {', '.join(run['paced'])} (clock {run.get('clock')})" if run.get("paced") else "")
             + (f"; DEGRADED: {run.get('notes')}" if run.get("degraded") else "; not degraded")]
    rows = []
    for node, r in d.get("rates", {}).items():
        for name, x in r["streams"].items():
            if x["count"] == 0:
                continue
            flag = "SHORT" if x["short"] else ("paced" if x["paced"] else "")
            rows.append((f"{node}/{name}", f"{x['declared_hz']:g}" if x["declared_hz"] else "-",
                         f"{x['sim_hz']:.2f}", f"{x['wall_hz']:.2f}", str(x["count"]), str(x["dropped"]), flag))
    head = ("stream", "declared Hz", "sim Hz", "wall Hz", "count", "dropped", "")
    if rows:
        lines.append("rates:")
        widths = [max(len(r[i]) for r in rows + [head]) for i in range(len(head))]
        for r in [head] + rows:
            lines.append("  " + "  ".join(c.ljust(w) if i in (0, 6) else c.rjust(w)
                                          for i, (c, w) in enumerate(zip(r, widths))))
    return "\n".join(lines)


def cmd_rerun(args):
    from . import rerun_blueprint as rb
    from . import rerun_mirror as rm

    if args.run is None and not args.blueprint:
        print("pbd rerun: name a recording to convert, or --blueprint OUT.rbl to write the layout", file=sys.stderr)
        return 2
    if args.blueprint:
        if args.run is not None:  # the layout of that recording's streams
            from .mcap_io import info

            d = info(args.run)
            streams = [(e["topic"], e["schema"]) for e in d["streams"].values()]
            cell = rm._cell_of([k for k, _ in streams])
        else:  # the layout of a pipeline's streams
            with open(args.pipeline) as f:
                cell, streams = rm.streams_of_pipeline(f.read())
        print(rb.save_blueprint(args.blueprint, rb.build_blueprint(cell, streams)))
        if args.output is None:
            return 0
    # default next to the recording, never over the live mirror's run.rrd
    out = args.output or os.path.join(os.path.dirname(os.path.abspath(args.run)), "run.offline.rrd")
    from .mcap_check import check_or_raise
    from .mcap_io import resolve_files

    for f in resolve_files(args.run):
        check_or_raise(f)  # a damaged file: say where, before converting half of it
    rm.mcap_to_rrd(args.run, out, full_rate=args.full_rate)
    print(out)
    return 0


def cmd_replay(args):
    if args.through:
        from .replay import run_through

        try:
            rep = run_through(args.run, args.through)
        except (ValueError, OSError) as e:
            print(f"pbd replay: {e}", file=sys.stderr)
            return 2
        print(rep.text())
        return 0 if rep.ok else 1
    from . import bus
    from .replay import Replayer

    session = bus.open_client(args.router)
    try:
        r = Replayer(session, args.run, topics=args.topics.split(",") if args.topics else None, rate=args.rate,
                     max_rate=args.max_rate, start_s=args.start, end_s=args.end, loop=args.loop, cell=args.cell)
        try:
            r.run()
        except KeyboardInterrupt:
            pass
        print(f"published {r.published} messages", file=sys.stderr)
    finally:
        session.close()
    return 0


def cmd_bench(args):
    from . import bench

    extra, rest = {}, list(args.options)
    while rest:
        k = rest.pop(0)
        if k == "--json":  # after the first option, argparse hands the rest over as it is
            args.json = True
            continue
        if not k.startswith("--") or len(k) < 3:
            print(f"pbd bench: expected --OPTION VALUE, got {k!r}", file=sys.stderr)
            return 2
        k, eq, v = k[2:].partition("=")
        if not eq:
            if not rest:
                print(f"pbd bench: --{k} needs a value", file=sys.stderr)
                return 2
            v = rest.pop(0)
        extra[k.replace("-", "_")] = v
    try:
        res = bench.run(args.what, **extra)
    except ValueError as e:
        print(f"pbd bench: {e}", file=sys.stderr)
        return 2
    print(json.dumps(res, indent=None if args.json else 2))
    return 0


def _node_cli(module: str, func: str, what: str, args):
    """The task's commands live with the nodes (the runtime knows no node type): ``<node package>.<module>``'s
    ``func(args)`` in the first node package that has the module."""
    import importlib

    from .contract import node_packages

    for pkg in node_packages():
        try:
            mod = importlib.import_module(f"{pkg}.{module}")
        except ModuleNotFoundError as e:
            if e.name in (pkg, f"{pkg}.{module}"):
                continue
            raise
        return getattr(mod, func)(args)
    print(f"pbd {what}: no node package of {', '.join(node_packages())} has a {module} module", file=sys.stderr)
    return 2


def cmd_demo(args):
    """``pbd demo``: ``<node package>.demo_cli.main``."""
    return _node_cli("demo_cli", "main", "demo", args)


def cmd_run(args):
    """``pbd run SKILL --cycles N``: ``<node package>.eval_cli.run``."""
    return _node_cli("eval_cli", "run", "run", args)


def cmd_eval(args):
    """``pbd eval``: the Table I study, ``<node package>.eval_cli.evaluate``."""
    return _node_cli("eval_cli", "evaluate", "eval", args)


def cmd_schema(args):
    from .pipeline import PIPELINE_SCHEMA

    text = json.dumps(PIPELINE_SCHEMA, indent=2) + "\n"
    if args.output:
        with open(args.output, "w") as f:
            f.write(text)
    else:
        sys.stdout.write(text)
    return 0


def main(argv=None):
    try:
        _main(argv)
    except KeyboardInterrupt:  # Ctrl-C while Python imports the command's modules
        print("pbd: interrupted", file=sys.stderr)
        sys.exit(130)


def _main(argv=None):
    ap = argparse.ArgumentParser(prog="pbd", description="pbd: programming by demonstration on a Zenoh dataflow")
    sub = ap.add_subparsers(dest="cmd", required=True)

    a = sub.add_parser("launch", help="run a pipeline")
    a.add_argument("pipeline")
    a.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE")
    a.add_argument("--only", metavar="N1,N2")
    g = a.add_mutually_exclusive_group()
    g.add_argument("--record", metavar="DIR", help="run directory (default recordings/<pipeline>/<timestamp>)")
    g.add_argument("--no-record", action="store_true", help="leave out the nodes whose spec's switch is 'record'")
    a.add_argument("--rerun", choices=["save", "serve", "none"],
                   help="the mode of the nodes whose spec's switch is 'rerun' (none: leave them out)")
    a.add_argument("--replay", metavar="RUN.mcap")
    a.add_argument("--replace", metavar="N1,N2", help="with --replay: recorded outputs stand in for these nodes")
    a.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    a.set_defaults(fn=cmd_launch)

    a = sub.add_parser("check", help="validate a pipeline")
    a.add_argument("pipeline")
    a.add_argument("--set", action="append", default=[])
    a.set_defaults(fn=cmd_check)

    a = sub.add_parser("graph", help="nodes with their input/output keys and schemas")
    a.add_argument("pipeline")
    a.add_argument("--json", action="store_true")
    a.set_defaults(fn=cmd_graph)

    a = sub.add_parser("describe", help="a node type's inputs, outputs and parameters, from its spec")
    a.add_argument("type", help="node type as a pipeline names it (smoke:SOURCE, recorder, module:ATTR, ...)")
    a.set_defaults(fn=cmd_describe)

    a = sub.add_parser("info", help="streams, counts, rates and duration of a recording")
    a.add_argument("run")
    a.add_argument("--json", action="store_true")
    a.add_argument("--validate", action="store_true", help="check every payload against its embedded JSON schema")
    a.set_defaults(fn=cmd_info)

    a = sub.add_parser("recover", help="rewrite a cut or damaged MCAP file as a complete one (summary, indexes)")
    a.add_argument("file")
    a.add_argument("-o", "--output", help="write here instead of in place")
    a.set_defaults(fn=cmd_recover)

    a = sub.add_parser("rerun", help="convert a recording to a rerun .rrd (with its blueprint), or write the blueprint")
    a.add_argument("run", nargs="?", help="RUN.mcap (a run's first file or folder)")
    a.add_argument("-o", "--output", metavar="OUT.rrd", help="default: run.offline.rrd next to the recording")
    a.add_argument("--full-rate", action="store_true", help="every sample in full (default: depth 5 Hz at half resolution, points 2 Hz, a quarter of them, ...)")
    a.add_argument("--blueprint", metavar="OUT.rbl", help="write the layout (of RUN's streams, else of --pipeline's) "
                                                          "to open and edit in the viewer")
    a.add_argument("--pipeline", default="pipelines/cell.yaml", help="with --blueprint and no RUN (default %(default)s)")
    a.set_defaults(fn=cmd_rerun)

    a = sub.add_parser("replay", help="republish a recording, or regression-test a node against it")
    a.add_argument("run")
    a.add_argument("--topics", metavar="GLOB[,GLOB]")
    rg = a.add_mutually_exclusive_group()
    rg.add_argument("--rate", type=float, default=1.0)
    rg.add_argument("--max-rate", action="store_true")
    a.add_argument("--start", type=float, metavar="S")
    a.add_argument("--end", type=float, metavar="E")
    a.add_argument("--loop", action="store_true")
    a.add_argument("--through", metavar="NODE", help="feed NODE's recorded inputs to fresh logic and diff outputs")
    a.add_argument("--router", help="zenoh endpoint (default $PBD_ROUTER)")
    a.add_argument("--cell", help="republish under this cell name (default: as recorded)")
    a.set_defaults(fn=cmd_replay)

    a = sub.add_parser("bench", help="benchmarks; print JSON figures")
    a.add_argument("what", help="bus (the runtime's), or one a node package registers: sim, camera, recorder, ...")
    a.add_argument("--json", action="store_true")
    a.add_argument("options", nargs=argparse.REMAINDER,
                   help="--OPTION VALUE pairs, keywords of the benchmark (e.g. --seconds 3, --scenes 30 --seed 1)")
    a.set_defaults(fn=cmd_bench)

    a = sub.add_parser("demo", help="the whole task once: teach, optimise, execute, verify; then a table of figures",
                       description="Launch pipelines/METHOD.yaml, teach with the method, let the master optimise "
                                   "and execute once (the disk at a new angle), with a live line per phase; record "
                                   "MCAP and rerun; then a table from the run evaluator (truth read only after the "
                                   "run). Exit 0 only on a verified insertion.")
    a.add_argument("--method", choices=["teleop", "kinesthetic", "pendant"], default="teleop",
                   help="teaching method and pipeline (default %(default)s)")
    a.add_argument("--seed", type=int, metavar="S", help="the cell seeded S, every node's seed S+1 "
                                                         "(default: the pipeline's seeds as written)")
    a.add_argument("--no-rerun", action="store_true", help="no rerun recording (the MCAP is written regardless)")
    a.add_argument("--json", action="store_true", help="the report as JSON on stdout (progress on stderr)")
    a.add_argument("--record", metavar="DIR", help="run directory (default recordings/<pipeline>/<timestamp>)")
    a.add_argument("--timeout", type=float, default=900.0, metavar="S",
                   help="wall time from the first command to the end, then abort (default %(default)g s)")
    a.add_argument("--startup-timeout", type=float, default=180.0, metavar="S",
                   help="wall time for every node to come alive (default %(default)g s)")
    a.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE", help="as pbd launch --set")
    a.add_argument("--pipeline", metavar="FILE", help="another pipeline file (default pipelines/METHOD.yaml)")
    a.set_defaults(fn=cmd_demo)


    a = sub.add_parser("run", help="execute a skill for N polishing cycles; success and cycle time per cycle")
    a.add_argument("skill", help="a skill file (what teaching writes: master skill_file)")
    a.add_argument("--cycles", type=int, default=1)
    a.add_argument("--seed", type=int, default=1, help="sim_robot's seed: the disk's angles (default %(default)s)")
    a.add_argument("--inproc", action="store_true", help="in this process, deterministic, as fast as the CPU "
                                                         "allows (default: the pipeline's processes over Zenoh)")
    a.add_argument("--pipeline", help="default: the skill's (params.pipeline), else pipelines/<method>.yaml")
    a.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE")
    a.add_argument("--record", metavar="DIR", help="run folder for the MCAP (processes: a temporary one if none)")
    a.add_argument("--json", action="store_true")
    a.add_argument("--quiet", action="store_true", help="no line per task state")
    a.set_defaults(fn=cmd_run)

    a = sub.add_parser("eval", help="the Table I study on synthetic subjects: results/table1.md, .csv, fig6.png")
    a.add_argument("--subjects", type=int, default=5)
    a.add_argument("--trials", type=int, default=3)
    a.add_argument("--methods", default="pendant,kinesthetic,teleop")
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--jobs", type=int, default=2, help="trials run in parallel (processes)")
    a.add_argument("--out", default="results", help="where the table and plots go ('' = nowhere)")
    a.add_argument("--json", action="store_true")
    a.add_argument("--no-progress", action="store_true")
    a.set_defaults(fn=cmd_eval)

    a = sub.add_parser("schema", help="print the pipeline file JSON schema (for editors)")
    a.add_argument("-o", "--output")
    a.set_defaults(fn=cmd_schema)

    args = ap.parse_args(argv)
    sys.exit(run_command(args))


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    text = re.sub(r" at /\S+?\.rs:\d+\.?", "", text)  # zenoh appends the Rust source location of its errors
    return text if len(text) <= 600 else text[:600] + " ..."


def run_command(args) -> int:
    """Run a parsed command; every error a user can cause ends as one line on stderr and a non-zero
    exit (PBD_TRACEBACK=1 shows the traceback instead): 130 on Ctrl-C, 1 for a damaged or unreadable
    file, 2 for bad input."""
    from .mcap_check import McapDamaged

    if os.environ.get("PBD_TRACEBACK") == "1":
        return args.fn(args) or 0
    name = f"pbd {args.cmd}"
    try:
        return args.fn(args) or 0
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except McapDamaged as e:
        print(f"{name}: {_one_line(e)}", file=sys.stderr)
        return 1
    except FileNotFoundError as e:
        print(f"{name}: {e.filename or e}: no such file", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"{name}: {getattr(e, 'filename', None) or ''}: {e.strerror or _one_line(e)}", file=sys.stderr)
        return 1
    except (ValueError, RuntimeError) as e:
        print(f"{name}: {_one_line(e)}", file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001 -- a bug: still one line, with how to see more
        print(f"{name}: internal error: {type(e).__name__}: {_one_line(e)} (PBD_TRACEBACK=1 shows where)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    main()
