#!/usr/bin/env bash
# Set up, then run pbd's main job: for now the smoke pipeline, recorded to MCAP and rerun.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec .venv/bin/pbd launch pipelines/smoke.yaml --duration "${PBD_DEMO_DURATION:-10}" --rerun save "$@"
