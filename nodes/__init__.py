"""pbd's nodes: one module per node, the algorithm as plain code and a thin NodeSpec shell."""
