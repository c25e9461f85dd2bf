"""Run pytest with every core busy: ``python -m tests.loaded [pytest args]`` starts a CPU burner per core, runs
pytest with the given arguments, stops the burners (whatever happens) and exits with pytest's status. CI runs the
end-to-end tests a second time this way (scripts/test.sh): they must hold on a loaded machine too."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pytest  # noqa: E402

from bench.pacing import CpuBurners  # noqa: E402


def main(argv: list[str]) -> int:
    with CpuBurners() as b:
        print(f"tests.loaded: {b.n} CPU burners running (pids {', '.join(str(p.pid) for p in b.procs)})", flush=True)
        return int(pytest.main(argv))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
