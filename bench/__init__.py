"""Benchmarks that need the runtime and the cell together (the cell's own live in ``sim.bench``, each domain's in
its package). Each is a function ``bench_<what>(...) -> dict`` of JSON figures that prints nothing; the node
packages register them for ``pbd bench <what>`` (:func:`pbd.contract.add_bench`)."""
