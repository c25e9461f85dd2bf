"""Loss accounting from sequence numbers, robust to forged or foreign ones.

Each stream numbers its samples 1, 2, 3 ... (the attachment's ``seq``). A receiver that sees
``last`` and then ``seq`` counts ``seq - last - 1`` missing samples (gaps). Taken literally, one
forged sample poisons that: seq 2**62 would count 4.6e18 gaps, a stray seq 1 in a stream at 242
would count 241 false gaps when the real publisher goes on at 243, and numbers near 2**64 overflow
the counters' fixed-width fields downstream.

:class:`SeqTracker` keeps, per stream, up to :data:`LINES` recent "lines" (the last number of each
publisher it has seen on the key). A new number continues the line it is the
exact continuation of (one more than its last); else, of the lines it is a forward step from, the
one used most recently (the live publisher's, not a dead predecessor's; a jump ahead nothing
continued comes last): a step up to :data:`MAX_GAP` counts the missing numbers as gaps. A number that continues no line (it goes back, repeats, or jumps more
than :data:`MAX_GAP` ahead) starts a new line: counted as a ``reset`` when it goes back (a
restarted publisher starts at 1 again, or a second publisher) and as an ``anomaly`` when it jumps
ahead; neither counts gaps. So the real publisher that goes on after a forged sample continues its
own line without a gap, and every counter grows by at most :data:`MAX_GAP` per sample.
Numbers outside [0, 2**64) are anomalies and never become a line.

Numbers alone cannot tell a restarted publisher from a stray low number: after ``1..11, 1``, a ``19``
is the restarted publisher's (17 lost) or the first one's with a stray ``1`` between (7 lost). The
tracker takes the restart (the most recent line), which is what pbd's restart policy produces; a
stray number is then mistaken only if the real stream's very next sample also skips, and even then
counts at most MAX_GAP. :meth:`SeqTracker.last` (a continuing writer's baseline) follows the same rule,
so a recorder restarted from its predecessor's baseline counts what one tracker over the whole run
counts.

Pure logic: no Zenoh, no clock; shared by the node runtime's input counters and the recorder.
"""

from __future__ import annotations

__all__ = ["SeqTracker", "MAX_GAP", "LINES", "SEQ_MAX"]

MAX_GAP = 1 << 20  # the most samples one step may count as lost (over 17 min of a 1 kHz stream)
LINES = 4  # publishers remembered per key (the real one, a restarted one, intruders)
SEQ_MAX = (1 << 64) - 1  # the attachment's seq is an unsigned 64-bit field


class SeqTracker:
    """Per-key sequence accounting (see the module text). ``step(key, seq)`` returns the gaps that
    sample reveals (0 .. MAX_GAP); ``gaps``, ``resets`` and ``anomalies`` are totals over all keys,
    and :meth:`of` gives one key's. ``baseline``: key -> the last number seen before (a recorder
    continuing a run), as a line of its own; a key without one starts from 0 (a late start counts
    what it missed, up to MAX_GAP) or, with ``count_first=False``, from its first number (a node's
    input that joins a running stream). When a new line has no room, the line continued least
    often goes (forged numbers, which nothing continues, before the real publisher's)."""

    __slots__ = ("_lines", "_per", "gaps", "resets", "anomalies", "_baseline", "_count_first", "_tick")

    def __init__(self, baseline: dict[str, int] | None = None, count_first: bool = True,
                 lines: dict[str, list] | None = None):
        self._count_first = count_first
        self._lines: dict[str, list[list[int]]] = {}  # key -> [[last, times continued, tick of last use], ...]
        self._tick = 0
        for key, state in (lines or {}).items():  # a predecessor's lines (:meth:`lines_state`), oldest first
            try:
                seeded = [[int(last), int(hits), 0] for last, hits in state][-LINES:]
            except (TypeError, ValueError):
                continue
            if seeded:
                for ln in seeded:
                    self._tick += 1
                    ln[2] = self._tick
                self._lines[key] = seeded
        self._per: dict[str, list[int]] = {}  # key -> [gaps, resets, anomalies]
        self._baseline = dict(baseline or {})
        self.gaps = self.resets = self.anomalies = 0

    def last(self, key: str) -> int | None:
        """The last number of ``key``'s current publisher: the line used most recently (a restarted
        publisher's, not its predecessor's), ignoring a jump ahead that nothing continued (a forged
        number) while another line exists. What a continuing writer takes as its baseline."""
        lines = self._lines.get(key)
        if not lines:
            return None
        used = [ln for ln in lines if ln[1] >= 0] or lines  # -1: a jump ahead nothing continued yet
        return max(used, key=lambda ln: ln[2])[0]

    def lines_state(self) -> dict[str, list[list[int]]]:
        """Key -> [[last, times continued], ...] oldest first, for the keys with more than one line: with
        :meth:`last` as the baseline, what a writer continuing this count needs to resolve the next
        numbers exactly as this tracker would (``SeqTracker(baseline, lines=...)``)."""
        return {k: [[ln[0], ln[1]] for ln in sorted(v, key=lambda ln: ln[2])]
                for k, v in self._lines.items() if len(v) > 1}

    def of(self, key: str) -> tuple[int, int, int]:
        """(gaps, resets, anomalies) of one key."""
        c = self._per.get(key)
        return (c[0], c[1], c[2]) if c else (0, 0, 0)

    def step(self, key: str, seq: int) -> int:
        lines = self._lines.get(key)
        if lines is None:
            self._per.setdefault(key, [0, 0, 0])
            self._tick += 1
            if key not in self._baseline and not self._count_first and type(seq) is int and 0 <= seq <= SEQ_MAX:
                self._lines[key] = [[seq, 1, self._tick]]
                return 0
            lines = self._lines[key] = [[self._baseline.get(key, 0), 1, 0]]
        c = self._per.setdefault(key, [0, 0, 0])
        if type(seq) is not int or seq < 0 or seq > SEQ_MAX:
            c[2] += 1
            self.anomalies += 1
            return 0
        best, d = None, 0
        for ln in lines:
            di = seq - ln[0]
            if di == 1:  # the common case: in order (any line it continues exactly)
                best, d = ln, 1
                break
            # a step ahead: the line used most recently (the live publisher, not a dead one's line, not a
            # jump ahead nothing continued) rather than the smallest step
            if 0 < di <= MAX_GAP and (best is None or (ln[1] >= 0, ln[2]) > (best[1] >= 0, best[2])):
                best, d = ln, di
        self._tick += 1
        if best is not None:
            best[0] = seq
            best[1] += 1
            best[2] = self._tick
            if d > 1:
                c[0] += d - 1
                self.gaps += d - 1
                return d - 1
            return 0
        # continues no line: back (a restart or another publisher) or far ahead (forged)
        if any(seq <= ln[0] for ln in lines):
            c[1] += 1
            self.resets += 1
            hits = 0  # a restarted publisher (or another one): the current one until proven otherwise
        else:
            c[2] += 1
            self.anomalies += 1
            hits = -1  # far ahead: suspect until continued
        if len(lines) >= LINES:
            lines.remove(min(lines, key=lambda ln: ln[1]))
        lines.append([seq, hits, self._tick])
        return 0
