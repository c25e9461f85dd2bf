"""Segmentation of a demonstration and the global optimisation keeping its functional parts bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.planning.demos import DemoGenerator
from nodes.planning.optimize import OptimizeParams, optimize_demonstration
from nodes.planning.plan import PlannerParams
from nodes.planning.scene import PlanningScene
from nodes.planning.segment import Demonstration, SegmentParams, approach_region, assemble, segment_demonstration
from sim.cell import build_cell


@pytest.fixture(scope="module")
def scene():
    return PlanningScene(build_cell(seed=0))


@pytest.fixture(scope="module")
def demo(scene):
    return DemoGenerator(scene).generate(np.random.default_rng(3))


def test_segments_cover_the_demonstration_in_order(scene, demo):
    X = scene.tcp_positions(demo.q)
    segs = segment_demonstration(demo, X)
    assert [s.kind for s in segs] == ["reach", "grasp_approach", "grasp_retreat", "transport",
                                      "alignment_insertion", "release_retreat"]
    assert segs[0].start == 0 and segs[-1].end == len(demo.q) - 1
    assert all(a.end == b.start for a, b in zip(segs, segs[1:]))
    p = SegmentParams()
    i_close = int(np.searchsorted(demo.times, demo.t_close))
    i_open = int(np.searchsorted(demo.times, demo.t_open))
    assert segs[1].end == i_close and segs[4].end == i_open
    # functional parts lie within their approach regions, the samples just outside them do not
    axis = np.asarray(p.approach_axis) / np.linalg.norm(p.approach_axis)
    ing = approach_region(X, demo.T_base_grasp[:3, 3], axis, p.grasp_radius, p.grasp_height, p.below)[0]
    int_ = approach_region(X, demo.T_base_target[:3, 3], axis, p.target_radius, p.target_height, p.below)[0]
    assert np.all(ing[segs[1].start:segs[2].end + 1])
    assert not ing[segs[1].start - 1] and not ing[segs[2].end + 1]
    assert np.all(int_[segs[4].start:segs[5].end + 1])
    assert not int_[segs[4].start - 1]
    # the default regions are the 60 mm spheres around the poses
    dg = np.linalg.norm(X - demo.T_base_grasp[:3, 3], axis=1)
    np.testing.assert_array_equal(ing, dg <= p.grasp_radius)


def test_optimisation_keeps_functional_parts_bit_identical_and_seams_continuous(scene, demo):
    out = optimize_demonstration(scene, demo, PlannerParams(planner="rrtconnect", check_budget=1500),
                                 params=OptimizeParams(tcp_shortcut=None), seed=1)
    assert out.success, out.reason
    offset = 0
    for s, part in zip(out.segments, out.parts):
        got = out.q[offset:offset + len(part)]
        assert np.array_equal(got, part)
        if s.functional:
            assert np.array_equal(part, demo.q[s.start:s.end + 1])  # bit for bit
        assert np.array_equal(part[0], demo.q[s.start]) and np.array_equal(part[-1], demo.q[s.end])
        offset += len(part) - 1
    assert offset == len(out.q) - 1
    assert any(not np.array_equal(p, demo.q[s.start:s.end + 1]) for s, p in zip(out.segments, out.parts)
               if not s.functional), "nothing was re-planned"
    assert out.tcp_length < out.demo_tcp_length
    # the trajectory passes through every part's end points, at rest at the boundaries
    ends = np.array([p[-1] for p in out.parts])
    hits = [np.min(np.max(np.abs(out.trajectory.positions - e), axis=1)) for e in ends]
    assert max(hits) == 0.0


def test_assemble_refuses_a_replacement_that_moves_an_end_point(scene, demo):
    segs = segment_demonstration(demo, scene.tcp_positions(demo.q))
    bad = demo.q[segs[0].start:segs[0].end + 1].copy()
    bad[-1] += 1e-9
    with pytest.raises(ValueError, match="end points"):
        assemble(demo.q, segs, {0: bad})


def test_bad_demonstrations_are_refused(demo):
    with pytest.raises(ValueError, match="t_close < t_open"):
        Demonstration(demo.times, demo.q, demo.t_open, demo.t_close, demo.T_base_grasp, demo.T_base_target)
    q = demo.q.copy()
    q[5, 2] = np.nan
    with pytest.raises(ValueError, match="finite"):
        Demonstration(demo.times, q, demo.t_close, demo.t_open, demo.T_base_grasp, demo.T_base_target)
