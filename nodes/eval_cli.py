"""The ``pbd run`` and ``pbd eval`` commands (the CLI finds them here: the runtime knows no node type): a skill
run for N polishing cycles, and the Table I study on synthetic subjects (both in :mod:`nodes.evaluation`)."""

from __future__ import annotations

import json
import os
import sys


def _progress_line(m) -> None:
    print(f"  sim {m.header.stamp_ns * 1e-9:7.2f} s  cycle {m.cycle}/{m.cycles}  {m.previous:>12} -> "
          f"{m.state:<12} {m.reason}", file=sys.stderr, flush=True)


def run(args):
    """``pbd run SKILL --cycles N``: the skill executed for N polishing cycles (the disk at a new angle each),
    per cycle success and cycle time, then success_rate and cycle_s_p50 (nodes.evaluation.run_skill)."""
    from nodes.evaluation import run_skill

    if args.cycles < 1:
        print(f"pbd run: --cycles must be >= 1, got {args.cycles}", file=sys.stderr)
        return 2
    fig = run_skill(args.skill, args.cycles, seed=args.seed, inproc=args.inproc, pipeline=args.pipeline,
                    record=args.record, overrides=args.set, on_state=None if args.json or args.quiet else _progress_line)
    keys = ("success_rate", "cycle_s_p50", "cycles_run", "successes", "replan_ms_mean", "replan_ms_p99",
            "hole_err_mm_mean", "wall_s", "sim_s")
    if args.json:
        print(json.dumps({**{k: fig[k] for k in keys}, "cycles": fig["cycles"], "pipeline": fig["pipeline"],
                          "seed": fig["seed"], "inproc": bool(args.inproc)}, default=str))
    else:
        for c in fig["cycles"]:
            print(f"cycle {c['cycle']}: {'success' if c['success'] else 'FAILED'}  {c['cycle_s']:.2f} s"
                  + ("" if c["success"] else f"  ({c['reason']}; master {'ok' if c['master_ok'] else 'failed'}, "
                                              f"truth {'in the hole' if c['truth_ok'] else 'not in the hole'})"))
        p50 = fig["cycle_s_p50"]
        print(f"success_rate {fig['success_rate']:.3f}  cycle_s_p50 {'-' if p50 is None else f'{p50:.2f}'} s  "
              f"({fig['cycles_run']} of {args.cycles} cycles run, {fig['wall_s']:.1f} s wall, {fig['sim_s']:.1f} s sim)")
    return 0 if fig["cycles_run"] == args.cycles and fig["success_rate"] == 1.0 else 1


def evaluate(args):
    """``pbd eval``: the Table I study on synthetic subjects (nodes.evaluation.study)."""
    from nodes.evaluation import METHOD_NAMES, study

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHOD_NAMES]
    if bad or not methods:
        print(f"pbd eval: --methods: unknown {bad or 'none given'}; one or more of "
              f"{', '.join(sorted(METHOD_NAMES))}", file=sys.stderr)
        return 2
    if args.subjects < 1 or args.trials < 1 or args.jobs < 1:
        print("pbd eval: --subjects, --trials and --jobs must be >= 1", file=sys.stderr)
        return 2
    res = study(args.subjects, args.trials, methods, seed=args.seed, jobs=args.jobs, progress=not args.no_progress,
                out_dir=args.out or None)
    keys = ("teach_time_s", "user_len_m", "opt_len_m", "reduction_pct", "replan_ms_mean", "replan_ms_p99",
            "success_replay", "success_optimized", "wall_s")
    if args.json:
        print(json.dumps({"methods": {m: {k: f[k] for k in keys} for m, f in res["methods"].items()},
                          "wall_s": res["wall_s"], "where_time_goes": res["where_time_goes"]}, default=str))
    else:
        if args.out:
            with open(os.path.join(args.out, "table1.md")) as f:
                print(f.read())
        else:
            print(json.dumps(res["methods"], indent=1, default=str))
    return 0 if not any(f["errors"] for f in res["methods"].values()) else 1
