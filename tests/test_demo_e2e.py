"""``pbd demo`` end to end: the real command, every node its own process over Zenoh, the run recorded and read back.
Slow (tens of seconds to minutes of wall time each)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

import schemas
from pbd.mcap_io import read_messages
from tests.e2e import ROOT, alive


class Demo:
    """``pbd demo ARGS`` in its own process group; stdout (the JSON report) and stderr (the phase lines) kept."""

    def __init__(self, *args):
        env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen([sys.executable, "-m", "pbd.cli", "demo", *map(str, args)], cwd=ROOT, env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
        self.out: list[str] = []
        self.err: list[str] = []
        self._t = [threading.Thread(target=self._read, args=(s, to), daemon=True)
                   for s, to in ((self.proc.stdout, self.out), (self.proc.stderr, self.err))]
        for t in self._t:
            t.start()

    @staticmethod
    def _read(stream, lines):
        for raw in iter(stream.readline, b""):
            lines.append(raw.decode(errors="replace").rstrip())

    def lines(self) -> list[str]:
        return self.out + self.err

    def wait_line(self, needle: str, timeout: float) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end and self.proc.poll() is None:
            if any(needle in line for line in self.lines()):
                return
            time.sleep(0.1)
        raise AssertionError(f"no line with {needle!r}:\n" + "\n".join(self.lines()[-40:]))

    def finish(self, timeout: float) -> tuple[int, str]:
        """Exit code and stdout."""
        try:
            self.proc.wait(timeout)
        finally:
            if self.proc.poll() is None:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        for t in self._t:
            t.join(5)
        return self.proc.returncode, "\n".join(self.out)

    def node_pids(self) -> list[int]:
        import psutil

        try:
            return [p.pid for p in psutil.Process(self.proc.pid).children(recursive=True)]
        except psutil.NoSuchProcess:
            return []


def _task_states(run_dir):
    return [schemas.decode(m.payload) for m in read_messages(run_dir / "run.mcap")
            if m.key.endswith("/master/task_state")]


@pytest.mark.slow
def test_ctrl_c_aborts_the_task_and_stops_every_node(tmp_path):
    """SIGINT while teaching: the master is told to abort (robot stopped in place, with the reason), every node is
    stopped, the recording is complete, exit 130."""
    d = Demo("--method", "kinesthetic", "--no-rerun", "--record", tmp_path / "run")
    try:
        d.wait_line("teaching (kinesthetic)", timeout=240)
        time.sleep(1.0)
        pids = d.node_pids()
        assert len(pids) >= 5, pids
        d.proc.send_signal(signal.SIGINT)
        code, _ = d.finish(timeout=60)
    finally:
        if d.proc.poll() is None:
            os.killpg(d.proc.pid, signal.SIGKILL)
    assert code == 130, "\n".join(d.lines()[-30:])
    assert any("interrupted in the teaching phase" in line for line in d.lines()), d.lines()[-10:]
    assert not [p for p in pids if alive(p)]
    states = _task_states(tmp_path / "run")
    assert states[-1].state == "failed" and "aborted by command: pbd demo: interrupted" in states[-1].reason


@pytest.mark.slow
@pytest.mark.timeout(900)  # pbd demo over processes: minutes of wall time on a loaded machine
def test_pbd_demo_kinesthetic_teaches_optimises_and_inserts(tmp_path):
    """The README's main job on the kinesthetic pipeline: exit 0, a verified insertion by the master and by the
    truth (the evaluator), the figures of the table, and the run on disk."""
    # --timeout: a run takes about 2.5 min of wall time on this machine's 2 cores shared with other work (about a
    # minute of sim time, paced); a liveness bound, not a speed test
    d = Demo("--method", "kinesthetic", "--json", "--timeout", "400", "--record", tmp_path / "run")
    code, out = d.finish(timeout=600)
    rep = json.loads(out) if out.strip().startswith("{") else {}
    assert code == 0, (rep.get("message"), "\n".join(d.lines()[-40:]))
    f = rep["figures"]
    assert rep["success"] and f["success"] and rep["master_state"] == "done"
    assert f["teach_time_s"] > 0 and 0 < f["opt_len_m"] < f["user_len_m"]
    assert f["replan_ms"] and len(f["hole_err_mm"]) == 1 and 0 <= f["hole_err_mm"][0] < 5.0
    assert (tmp_path / "run" / "run.mcap").exists() and (tmp_path / "run" / "run.rrd").exists()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["demo"]["exit_code"] == 0
    states = _task_states(tmp_path / "run")
    assert [s.state for s in states if s.state in ("teach", "optimise", "ready", "execute", "done")][:4] == \
        ["teach", "optimise", "ready", "execute"]
    assert states[-1].state == "done"
