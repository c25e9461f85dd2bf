"""pbd's nodes: one module per node (or a package ``nodes/<name>/`` when its algorithm spans several modules),
the algorithm as plain code and a thin NodeSpec shell; algorithms shared by several nodes live in a package named
for their domain. A node that declares ``needs_cell`` gets the cell built from the pipeline's ``cell:`` section
by :func:`sim.cell.cell_from_section` (imported on first use)."""

from pbd.contract import set_cell_builder

set_cell_builder("sim.cell:cell_from_section")
