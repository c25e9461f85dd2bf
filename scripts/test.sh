#!/usr/bin/env bash
# Set up, then run the whole test suite (slow tests included) on 2 pytest-xdist workers, one test file per worker
# at a time (module fixtures built once; PBD_TEST_WORKERS=1 runs serially), then the end-to-end tests a second time with a
# CPU burner per core (tests/loaded.py starts and stops them): they must hold on a loaded machine too.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
.venv/bin/python -m pytest -m '' -q -n "${PBD_TEST_WORKERS:-2}" --dist loadfile "$@"
E2E=(tests/test_pacing_e2e.py tests/test_sim_nodes.py tests/test_launcher.py tests/test_replay.py)
echo "== end-to-end tests again, every core busy =="
exec .venv/bin/python -m tests.loaded -m '' -q "${E2E[@]}"
