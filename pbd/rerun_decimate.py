"""What the rerun mirror leaves out: per-stream decimation in sim time (the MCAP keeps every sample).

A mirror of every depth image and point cloud is larger than the MCAP itself and slow to open; a user looking
at a run needs the picture moving, not each of 30 frames a second. :class:`Decimator` thins each stream to a
rate in *sim time* (header stamps, never the wall clock), with three guarantees a test holds it to:

* the **first** sample of every stream is kept (a stream that appears is seen at once);
* the **last** sample of every stream is kept: a sample skipped because it came too soon is held back, and
  :meth:`Decimator.finish` hands back the held ones whose stream sent nothing kept after them (the final
  frame of a run is the one a user scrubs to);
* a stream with rate 0, a sample without a stamp, and every sample of a type that is never thinned (task
  state, logs, diagnostics: each line is an event, not a signal) is kept.

A stamp that goes back (a restarted publisher) starts the stream over: the sample is kept.

The rates come from the mapping of each message type (``rate_hz`` of :func:`pbd.rerun_mirror.mapper`,
e.g. depth images 5 Hz, point clouds 2 Hz) unless a pipeline overrides them; ``full_rate`` turns all of it
off. The logic is pure: no Zenoh, no clock; the live mirror and the offline converter call it alike.
"""

from __future__ import annotations

from typing import Any, Callable, Hashable


class Decimator:
    """Keep at most one sample per ``1 / rate`` of sim time on each stream, plus first and last.

    ``rate_of(type_name) -> Hz`` (0 = keep every sample) decides each stream's rate from its message type;
    a stream's type is the one its first sample came with.
    """

    def __init__(self, rate_of: Callable[[str | None], float]):
        self._rate_of = rate_of
        self._min_dt: dict[Hashable, int] = {}  # per stream: ns between kept samples (0 = all)
        self._last_kept: dict[Hashable, int] = {}  # per stream: stamp of the last kept sample
        self._held: dict[Hashable, Any] = {}  # per stream: the newest skipped sample, if newer than the kept
        self.kept = 0
        self.skipped = 0

    def offer(self, stream: Hashable, type_name: str | None, stamp_ns: int | None, item: Any) -> bool:
        """Whether to log ``item`` (a sample of ``stream`` stamped ``stamp_ns``) now; if not, it is held as
        the stream's possible last sample (replacing the one held before)."""
        dt = self._min_dt.get(stream)
        if dt is None:
            hz = float(self._rate_of(type_name) or 0.0)
            dt = self._min_dt[stream] = int(round(1e9 / hz)) if hz > 0 else 0
        if not dt or not stamp_ns:
            self._keep(stream, stamp_ns)
            return True
        last = self._last_kept.get(stream)
        if last is None or stamp_ns < last or stamp_ns - last >= dt:
            self._keep(stream, stamp_ns)
            return True
        self._held[stream] = item
        self.skipped += 1
        return False

    def _keep(self, stream, stamp_ns):
        self.kept += 1
        self._held.pop(stream, None)
        if stamp_ns:
            self._last_kept[stream] = stamp_ns

    def finish(self) -> list[tuple[Hashable, Any]]:
        """The held samples, one per stream whose newest sample was skipped: ``(stream, item)`` in the order
        the streams first appeared. Logging them keeps every stream's last sample. Clears what it returns."""
        out = [(s, self._held[s]) for s in self._min_dt if s in self._held]
        self._held.clear()
        self.skipped -= len(out)
        self.kept += len(out)
        return out
