"""The ``pbd`` command line: launch, check, graph, describe, info, rerun, replay, bench, schema."""

from __future__ import annotations

import argparse
import json
import os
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

    only = args.only.split(",") if args.only else None
    p = _load(args, args.pipeline, overrides=args.set, only=only)
    replace = args.replace.split(",") if args.replace else None
    if bool(replace) != bool(args.replay):
        print("--replay RUN.mcap and --replace N1,N2 go together: the recorded outputs of the replaced nodes "
              "stand in for them (replaying everything would put two publishers on every live stream)",
              file=sys.stderr)
        return 2
    try:
        return launch(p, duration=args.duration, record_dir=args.record, record=not args.no_record,
                      rerun=args.rerun, replay=args.replay, replace=replace)
    except ValueError as e:
        print(f"pbd launch: {e}", file=sys.stderr)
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
    from .mcap_io import format_info, info

    d = info(args.run)
    run_rates = _run_rates(d["path"])
    if args.json:
        print(json.dumps({**d, **run_rates}, indent=2, default=str))
    else:
        print(format_info(d))
        if run_rates:
            print(format_rates(run_rates))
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
    from .rerun_mirror import mcap_to_rrd

    # default next to the recording, never over the live mirror's run.rrd
    out = args.output or os.path.join(os.path.dirname(os.path.abspath(args.run)), "run.offline.rrd")
    mcap_to_rrd(args.run, out)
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

    try:
        res = bench.run(args.what, seconds=args.seconds)
    except ValueError as e:
        print(f"pbd bench: {e}", file=sys.stderr)
        return 2
    print(json.dumps(res, indent=None if args.json else 2))
    return 0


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
    ap = argparse.ArgumentParser(prog="pbd", description="pbd: programming by demonstration on a Zenoh dataflow")
    sub = ap.add_subparsers(dest="cmd", required=True)

    a = sub.add_parser("launch", help="run a pipeline")
    a.add_argument("pipeline")
    a.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE")
    a.add_argument("--only", metavar="N1,N2")
    g = a.add_mutually_exclusive_group()
    g.add_argument("--record", metavar="DIR", help="run directory (default recordings/<pipeline>/<timestamp>)")
    g.add_argument("--no-record", action="store_true")
    a.add_argument("--rerun", choices=["save", "serve", "none"])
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
    a.add_argument("type", help="node type as a pipeline names it (sim_robot, smoke:SOURCE, recorder, ...)")
    a.set_defaults(fn=cmd_describe)

    a = sub.add_parser("info", help="streams, counts, rates and duration of a recording")
    a.add_argument("run")
    a.add_argument("--json", action="store_true")
    a.set_defaults(fn=cmd_info)

    a = sub.add_parser("rerun", help="convert a recording to a rerun .rrd")
    a.add_argument("run")
    a.add_argument("-o", "--output")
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
    a.add_argument("--seconds", type=float, default=3.0)
    a.set_defaults(fn=cmd_bench)

    a = sub.add_parser("schema", help="print the pipeline file JSON schema (for editors)")
    a.add_argument("-o", "--output")
    a.set_defaults(fn=cmd_schema)

    args = ap.parse_args(argv)
    sys.exit(args.fn(args) or 0)


if __name__ == "__main__":
    main()
