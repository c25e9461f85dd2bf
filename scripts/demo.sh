#!/usr/bin/env bash
# Set up (on a fresh machine with Python 3.11: system libraries if missing, .venv, the package), then run pbd's
# main job, `pbd demo`: the peg-in-hole task taught once (teleoperation by default), optimised, executed on the
# turned disk with local replanning, verified; every stream recorded to MCAP and rerun; a table of figures at the
# end. Exit 0 only on a verified insertion. Extra arguments go to pbd demo, e.g.
#   scripts/demo.sh --method kinesthetic --seed 3      (pbd demo --help lists them)
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec .venv/bin/pbd demo "$@"
