"""Forged sequence numbers never count as millions of gaps and never overflow (issue 10, item 4)."""

import schemas
from pbd.mcap_io import McapRunWriter, read_metadata
from pbd.recorder import write_summary  # noqa: F401  (the recorder module imports cleanly)
from pbd.seqacct import MAX_GAP, SeqTracker


def feed(tr, key, seqs):
    return sum(tr.step(key, s) for s in seqs)


def test_in_order_and_real_gaps():
    tr = SeqTracker()
    assert feed(tr, "k", [1, 2, 3, 5, 6, 10]) == 1 + 3
    assert (tr.gaps, tr.resets, tr.anomalies) == (4, 0, 0)


def test_late_start_counts_what_was_missed_unless_told_not_to():
    assert feed(SeqTracker(), "k", [5, 6]) == 4
    assert feed(SeqTracker(count_first=False), "k", [5, 6]) == 0


def test_one_huge_seq_is_an_anomaly_and_the_stream_goes_on_without_gaps():
    tr = SeqTracker()
    feed(tr, "k", range(1, 243))
    assert feed(tr, "k", [2 ** 62]) == 0
    assert feed(tr, "k", range(243, 300)) == 0
    assert (tr.gaps, tr.resets, tr.anomalies) == (0, 0, 1)


def test_an_injected_seq_1_is_a_reset_not_241_gaps():
    tr = SeqTracker()
    feed(tr, "k", range(1, 243))
    feed(tr, "k", [1])
    assert feed(tr, "k", range(243, 260)) == 0
    assert (tr.gaps, tr.resets) == (0, 1)


def test_a_restarted_publisher_counts_one_reset_then_its_own_gaps():
    tr = SeqTracker()
    feed(tr, "k", range(1, 100))
    assert feed(tr, "k", [1, 2, 4]) == 1
    assert tr.resets == 1


def test_alternating_extremes_stay_bounded():
    tr = SeqTracker()
    for _ in range(1000):
        feed(tr, "k", [2 ** 63 - 1, 1, 2 ** 64 - 1, 2 ** 64, -5])
    assert tr.gaps <= MAX_GAP
    assert tr.resets + tr.anomalies >= 4000


def test_writer_and_recorder_stats_survive_forged_numbers(tmp_path):
    w = McapRunWriter(tmp_path / "run.mcap", {"pipeline": "t"}, compression="none")
    tn = "pbd.Scalar/1"
    payload = schemas.encode(schemas.Scalar(value=1.0))
    t = 1_700_000_000_000_000_000
    for i, s in enumerate(list(range(1, 243)) + [2 ** 62, 1] + [2 ** 63 - 1, 1] * 3 + list(range(243, 250))):
        w.write("pbd/c/x/s", tn, payload, s, i, t + i)
    st = w.stats()["pbd/c/x/s"]
    assert st["gaps"] == 0
    assert st["resets"] >= 1 and st["anomalies"] >= 1
    # the figures encode into Diagnostics (the recorder's stats message): no OverflowError
    d = schemas.Diagnostics(streams=[schemas.StreamStats(name=k, key=k, received=v["count"], gaps=v["gaps"])
                                     for k, v in w.stats().items()])
    schemas.decode(schemas.encode(d))
    w.close()
    assert "pbd.stats" in read_metadata(tmp_path / "run.mcap")


def test_the_baseline_is_the_current_publisher_not_its_predecessor():
    tr = SeqTracker()
    feed(tr, "k", range(1, 151))  # the first publisher
    feed(tr, "k", range(1, 41))  # restarted: a new line, continued
    assert tr.last("k") == 40
    feed(tr, "k", [2 ** 62])  # a forged number is never the baseline
    assert tr.last("k") == 40
    # a writer continuing from that baseline counts what it missed of the current publisher
    assert feed(SeqTracker({"k": tr.last("k")}), "k", [52]) == 11


def test_a_restarted_publisher_seen_once_is_already_the_baseline():
    tr = SeqTracker()
    feed(tr, "k", range(1, 6))
    feed(tr, "k", [1])  # restarted, one sample before the recorder's last flush
    assert tr.last("k") == 1
    assert feed(SeqTracker({"k": tr.last("k")}), "k", [4]) == 2


def test_a_gap_after_a_restart_is_counted_on_the_live_publisher_not_the_dead_one():
    tr = SeqTracker()
    feed(tr, "k", range(1, 27))  # the first publisher dies at 26
    feed(tr, "k", range(1, 14))  # its restart reaches 13, then 14 .. 31 are lost
    assert feed(tr, "k", [32]) == 18  # not 5 from the dead publisher's 26



def test_a_restart_seen_once_before_a_loss_counts_on_the_restarted_line():
    """The case the fault-injection recount found: the restarted publisher's line wins, and a writer that
    continues from the baseline counts the same."""
    tr = SeqTracker()
    feed(tr, "k", list(range(1, 12)) + [1])
    assert tr.last("k") == 1
    whole = SeqTracker()
    feed(whole, "k", list(range(1, 12)) + [1])
    assert feed(whole, "k", [19]) == 17 == feed(SeqTracker({"k": tr.last("k")}), "k", [19])


def test_a_continuing_tracker_resolves_like_one_tracker_over_the_whole_stream():
    stream = list(range(1, 5)) + [1, 2]  # a publisher, then its restart
    later = [5, 6, 9]
    whole = SeqTracker()
    feed(whole, "k", stream)
    first = SeqTracker()
    feed(first, "k", stream)
    cont = SeqTracker({"k": first.last("k")}, lines=first.lines_state())
    assert [whole.step("k", s) for s in later] == [cont.step("k", s) for s in later]


def test_writer_restarted_on_a_run_resumes_the_lines(tmp_path):
    from pbd.mcap_io import last_lines

    w = McapRunWriter(tmp_path / "run.mcap", {"pipeline": "t"}, compression="none")
    payload = schemas.encode(schemas.Scalar(value=1.0))
    for i, s in enumerate([1, 2, 3, 4, 1, 2]):
        w.write("pbd/c/x/s", "pbd.Scalar/1", payload, s, i, 1_700_000_000_000_000_000 + i)
    w.flush()
    assert last_lines(tmp_path / "run.mcap") == {"pbd/c/x/s": [[4, 5], [2, 1]]}  # the first line started from 0
    w.close()
