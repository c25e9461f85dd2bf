"""pbd's nodes: one module per node (or a package ``nodes/<name>/`` when its algorithm spans several modules),
the algorithm as plain code and a thin NodeSpec shell; algorithms shared by several nodes live in a package named
for their domain.

This package registers, lazily (nothing heavy is imported here): the one function that builds the cell from a
pipeline's ``cell:`` section (:func:`sim.cell.cell_from_section`, for specs with ``needs_cell``) and the rerun
mappings of the cell's messages (:mod:`nodes.viz`, imported by the rerun mirror only) and the benchmarks
``pbd bench`` runs.
"""

from pbd.contract import add_bench, add_rerun_mappings, set_cell_builder

set_cell_builder("sim.cell:cell_from_section")
add_rerun_mappings("nodes.viz")  # the cell; each family owns its own:
add_rerun_mappings("nodes.perception.viz")
add_rerun_mappings("nodes.planning.viz")
add_rerun_mappings("nodes.demonstration.viz")
add_bench("sim", "sim.bench:bench_sim")
add_bench("camera", "sim.bench:bench_camera_all")
add_bench("recorder", "bench.recording:bench_recorder")
add_bench("hole", "nodes.perception.bench:bench_hole")
add_bench("track", "nodes.perception.bench:bench_track")
add_bench("plan", "nodes.planning.bench:bench_plan")
add_bench("replan", "nodes.planning.bench:bench_replan")
add_bench("fusion", "nodes.demonstration.bench:bench_fusion")
add_bench("teach", "nodes.demonstration.bench:bench_teach")
add_bench("fastcheck", "nodes.planning.bench:bench_fastcheck")
