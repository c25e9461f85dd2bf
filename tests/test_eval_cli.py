"""`pbd run SKILL --inproc --cycles N` and `pbd eval` end to end on the real nodes (in process). Slow: a synthetic
subject teaches, the global planner optimises, the kinesthetic pipeline executes on the MuJoCo cell."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _pbd(*args, cwd=None):
    env = dict(os.environ, PYTHONPATH=str(ROOT), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    return subprocess.run([sys.executable, "-m", "pbd.cli", *map(str, args)], cwd=cwd or ROOT, env=env,
                          capture_output=True, text=True, timeout=1700)


@pytest.fixture(scope="module")
def skill(tmp_path_factory):
    from nodes.evaluation import _pipeline_for, teach_skill

    path = tmp_path_factory.mktemp("skill") / "peg.skill.json"
    r, demo, sk, why, _ = teach_skill(_pipeline_for("kinesthetic"), "kinesthetic", 0, 0, str(path))
    assert sk is not None, why
    return path


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_pbd_run_inproc_runs_the_cycles_and_says_how_each_went(skill):
    p = _pbd("run", skill, "--cycles", 2, "--inproc", "--seed", 1, "--json")
    assert p.returncode in (0, 1), p.stderr
    out = json.loads(p.stdout)
    cyc = out["cycles"]
    assert out["inproc"] and out["cycles_run"] == len(cyc) >= 1
    assert all(c["cycle_s"] > 0 and c["reason"] for c in cyc)
    assert [c["cycle"] for c in cyc] == list(range(1, len(cyc) + 1))
    # the run stops at the first failed cycle; the exit code says whether every cycle inserted
    assert all(c["success"] for c in cyc[:-1])
    assert (p.returncode == 0) == (out["success_rate"] == 1.0 and len(cyc) == 2)
    # a cycle the master calls done is one where the truth has the sample in the hole (the evaluator's check)
    assert all(c["truth_ok"] for c in cyc if c["master_ok"])


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_the_master_decides_the_same_in_two_inproc_runs_with_one_seed(skill):
    from nodes.evaluation import run_skill

    def decisions():
        states = []
        run_skill(str(skill), 1, seed=2, on_state=lambda m: states.append((m.header.stamp_ns, m.previous, m.state)))
        return states

    def to_align(states):  # the local replanner's RRT* also stops at a 50 ms wall-clock cap (nodes/planning/local.py,
        # a safety net): on a loaded machine the tail it splices, and so what happens after it, may differ
        k = next((i for i, s in enumerate(states) if s[2] == "align"), len(states))
        return states[:k + 1]

    a = decisions()
    assert len(to_align(a)) >= 4 and to_align(a) == to_align(decisions())


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_pbd_eval_one_kinesthetic_trial_writes_table_and_figures(tmp_path):
    out = tmp_path / "results"
    p = _pbd("eval", "--subjects", 1, "--trials", 1, "--methods", "kinesthetic", "--seed", 0, "--jobs", 1,
             "--json", "--no-progress", "--out", out)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(p.stdout)
    k = res["methods"]["kinesthetic"]
    assert set(k) == {"teach_time_s", "user_len_m", "opt_len_m", "reduction_pct", "replan_ms_mean", "replan_ms_p99",
                      "success_replay", "success_optimized", "wall_s"}
    assert 5 < k["teach_time_s"] < 120 and 0.3 < k["user_len_m"] < 5
    assert k["opt_len_m"] is not None and 0.1 < k["opt_len_m"] < 5
    assert k["success_replay"] in (0.0, 1.0) and k["success_optimized"] in (0.0, 1.0)
    assert res["where_time_goes"]["stages_s"]["execute"] > 0
    md = (out / "table1.md").read_text()
    assert "| kinesthetic | 1 (1) |" in md and "22.15" in md
    assert (out / "table1.csv").read_text().startswith("method,")
    assert (out / "fig6.png").stat().st_size > 10_000
    rows = json.loads((out / "study.json").read_text())["rows"]
    assert len(rows) == 1 and rows[0]["disk_angle"] is not None and rows[0]["opt_len_m"] == k["opt_len_m"]
    [streamed] = [json.loads(x) for x in (out / "trials.jsonl").read_text().splitlines()]
    assert len(streamed["exec_path"]) > 10 and len(streamed["demo_path"]) > 10  # the paths Fig. 6 draws
