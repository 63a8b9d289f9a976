"""The jitter buffer (reordering, duplicates, deadline, order) and the NACK scheduler."""

from __future__ import annotations

from shared.protocol.jitter import JitterBuffer
from shared.protocol.nack import NackScheduler
from shared.protocol.payload import fragment_au, parse_fragment


def _frags(frame: int, au: bytes, size: int = 16) -> list:
    return [parse_fragment(p) for p in fragment_au(au, frame, frame == 0, size)]


def test_reordered_and_duplicated_fragments_make_one_frame() -> None:
    jb = JitterBuffer(deadline=0.2)
    frags = _frags(0, bytes(range(100)))
    order = [3, 0, 5, 1, 1, 4, 2, 6, 3, 9, 8, 7, 10]
    done = []
    for i in order:
        if i < len(frags):
            f = jb.push(frags[i], 1000 + i, 90, now=0.001 * i)
            if f is not None:
                done.append(f)
    assert len(done) == 1 and done[0].data == bytes(range(100))
    assert jb.stats.duplicates == 2
    assert jb.pop(1.0) == [(done[0], "complete")]


def test_frames_leave_in_order_late_and_lost() -> None:
    jb = JitterBuffer(deadline=0.1)
    f0, f1, f2 = _frags(0, b"a" * 40), _frags(1, b"b" * 40), _frags(2, b"c" * 40)
    seq = 0
    for part in f0:
        jb.push(part, seq, 0, 0.0)
        seq += 1
    base1 = seq
    jb.push(f1[0], base1, 1, 0.01)  # frame 1 incomplete
    seq += len(f1)
    for part in f2:
        jb.push(part, seq, 2, 0.02)
        seq += 1
    out = jb.pop(0.05)
    assert [(f.number, fate) for f, fate in out] == [(0, "complete")]  # 1 is still in time
    out = jb.pop(0.2)
    assert [(f.number, fate) for f, fate in out] == [(1, "lost"), (2, "complete")]
    for i, part in enumerate(f1[1:], start=1):  # frame 1's rest arrives after its deadline
        jb.push(part, base1 + i, 1, 0.3)
    assert (jb.stats.complete, jb.stats.late, jb.stats.lost) == (2, 1, 0)


def test_nack_waits_for_fec_then_retries_until_the_deadline() -> None:
    n = NackScheduler(hold=0.01, rtt=0.04, retry_factor=1.0, min_retry=0.01, repeat_gap=0.005)
    n.add(5, 0.0, deadline=0.2)
    n.add(6, 0.0, deadline=0.2)
    assert n.due(0.005, lambda r: r) == []  # still holding for FEC/reordering
    assert n.due(0.011, lambda r: r[:1]) == [5]  # FEC can rebuild one of them
    assert n.due(0.017, lambda r: r) == [5]  # the repeat of the same request
    n.arrived(6, 0.03, retransmission=False)
    assert n.due(0.052, lambda r: r) == [5]  # one retry interval (the RTT) later
    n.arrived(5, 0.08, retransmission=True)
    assert n.missing == {} and n.next_due() is None
    n.add(9, 0.1, deadline=0.15)
    n.due(0.2, lambda r: r)
    assert n.given_up == 1


def _push_frame(jb: JitterBuffer, number: int, seq: int, now: float, au: bytes = b"x" * 40) -> int:
    """Push every fragment of frame ``number`` (16 bits on the wire) from sequence ``seq``;
    returns the next sequence number."""
    for part in _frags(number & 0xFFFF, au):
        jb.push(part, seq, number, now)
        seq += 1
    return seq


def test_frame_numbers_extend_around_the_origin() -> None:
    jb = JitterBuffer(origin=70_000)
    seq = _push_frame(jb, 70_000, 100, 0.0)
    seq = _push_frame(jb, 70_001, seq, 0.01)
    assert [(f.number, fate) for f, fate in jb.pop(0.02)] == [
        (70_000, "complete"),
        (70_001, "complete"),
    ]
    # the first number nearest the origin, never negative; an old fragment stays old
    jb = JitterBuffer()
    seq = _push_frame(jb, 65_535, 100, 0.0)
    assert [f.number for f, _ in jb.pop(0.01)] == [65_535]
    jb = JitterBuffer()
    _push_frame(jb, 0, 100, 0.0)
    jb.push(_frags(0xFFFF, b"y" * 20)[0], 90, 0, 0.01)  # a straggler from before frame 0
    assert jb.stats.duplicates == 1 and [f.number for f, _ in jb.pop(0.02)] == [0]


def test_skipped_frame_numbers_are_a_gap_not_a_loss() -> None:
    """Frames 0 and 3 adjacent in sequence space: 1 and 2 were never sent. Frame 6 starts
    after a missing sequence number: 4 and 5 may be lost, so they wait for the deadline,
    and count once each."""
    jb = JitterBuffer(deadline=0.1)
    seq = _push_frame(jb, 0, 10, 0.0)
    seq = _push_frame(jb, 3, seq, 0.01)
    out = jb.pop(0.02)
    assert [(f.number, fate) for f, fate in out] == [(0, "complete"), (3, "complete")]
    assert jb.stats.gaps == 2 and jb.stats.lost == 0
    _push_frame(jb, 6, seq + 1, 0.03)
    assert jb.pop(0.05) == []
    out = jb.pop(0.2)  # frame 6's deadline passed
    assert [(f.number, fate) for f, fate in out] == [(4, "lost"), (5, "lost"), (6, "complete")]
    assert jb.pop(0.3) == []
    assert (jb.stats.lost, jb.stats.complete, jb.stats.gaps) == (2, 3, 2)


def test_a_frame_completed_after_its_deadline_leaves_once_as_late() -> None:
    jb = JitterBuffer(deadline=0.1)
    f0, f1 = _frags(0, b"a" * 40), _frags(1, b"b" * 40)
    for i, part in enumerate(f0[:-1]):
        jb.push(part, i, 0, 0.0)
    base = len(f0)
    for i, part in enumerate(f1):
        jb.push(part, base + i, 1, 0.01)
    assert [(f.number, fate) for f, fate in jb.pop(0.2)] == [(0, "lost"), (1, "complete")]
    jb.push(f0[-1], len(f0) - 1, 0, 0.25)  # the retransmission arrives after all
    out = jb.pop(0.26)
    assert [(f.number, fate) for f, fate in out] == [(0, "late")]
    assert out[0][0].data == b"a" * 40 and jb.pop(0.3) == []
    assert (jb.stats.complete, jb.stats.late, jb.stats.lost) == (1, 1, 0)
