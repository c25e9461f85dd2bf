"""Helpers for end-to-end tests: run ``pbd launch`` as a real process and watch it."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]

from bench.pacing import CpuBurners  # noqa: E402,F401  (one busy process per core, for loaded runs)


class Launch:
    """``pbd launch ARGS`` in its own process group, its output collected."""

    def __init__(self, *args, cwd=None):
        env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen([sys.executable, "-m", "pbd.cli", "launch", *map(str, args)], cwd=cwd or ROOT,
                                     env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        self.lines: list[str] = []
        self._cv = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for raw in iter(self.proc.stdout.readline, b""):
            with self._cv:
                self.lines.append(raw.decode(errors="replace").rstrip())
                self._cv.notify_all()
        with self._cv:
            self._cv.notify_all()

    def wait_for(self, pattern: str, timeout: float = 60.0, start: int = 0) -> re.Match:
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                for line in self.lines[start:]:
                    m = rx.search(line)
                    if m:
                        return m
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._more()):
                    raise AssertionError(f"no line matching {pattern!r}; output:\n" + "\n".join(self.lines[-60:]))
                self._cv.wait(min(left, 0.2))

    def _more(self):
        return False

    def count(self, pattern: str) -> int:
        rx = re.compile(pattern)
        with self._cv:
            return sum(1 for line in self.lines if rx.search(line))

    @property
    def endpoint(self) -> str:
        return self.wait_for(r"router listening on (\S+)").group(1)

    def wait_alive(self, names, timeout=60.0):
        for n in names:
            self.wait_for(rf"\[pbd\] {n} is alive", timeout)

    def pids(self) -> dict[str, int]:
        out = {}
        for line in list(self.lines):
            m = re.search(r"\[pbd\] started (\S+) \(.*\) pid (\d+)", line)
            if m:
                out[m.group(1)] = int(m.group(2))
        return out

    def descendants(self) -> list[int]:
        try:
            return [p.pid for p in psutil.Process(self.proc.pid).children(recursive=True)]
        except psutil.NoSuchProcess:
            return []

    def signal(self, sig=signal.SIGINT):
        self.proc.send_signal(sig)

    def wait(self, timeout=20.0) -> int:
        return self.proc.wait(timeout)

    def kill(self):
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait(5)

    def text(self) -> str:
        return "\n".join(self.lines)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.proc.poll() is None:
            self.signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                pass
        self.kill()


def wait_until(cond, timeout: float = 30.0, poll: float = 0.02) -> bool:
    """Poll until ``cond()`` holds; False after ``timeout`` s. A liveness bound for slow or loaded machines, never
    a speed test: it returns as soon as the condition holds."""
    deadline = time.monotonic() + timeout
    while True:
        if cond():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll)


def alive(pid: int) -> bool:
    try:
        p = psutil.Process(pid)
        return p.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def client(endpoint: str):
    from pbd import bus

    return bus.open_client(endpoint)
