"""Golden malformed packets and fuzzing: every parser refuses bad bytes with its own
MalformedPacket reason, never another exception."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.protocol.errors import MalformedPacket
from shared.protocol.fec import parse_parity
from shared.protocol.payload import H264Depacketizer, parse_fragment
from shared.protocol.rtcp import Nack, ReceiverReport, ReportBlock, SenderReport, parse_compound
from shared.protocol.rtp import RtpPacket, parse_rtp

CORPUS = Path(__file__).parents[2] / "data" / "rtp-corpus"
FILES = sorted(CORPUS.glob("*.bin"))


def _h264(data: bytes) -> None:
    d = H264Depacketizer()
    d.push(data)
    d.access_unit()


PARSERS = {
    "rtp": parse_rtp,
    "rtcp": parse_compound,
    "au": parse_fragment,
    "fec": parse_parity,
    "h264": _h264,
}


def test_corpus_is_there() -> None:
    assert len(FILES) >= 25
    assert {f.name.split("-")[0] for f in FILES} == set(PARSERS)


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.stem)
def test_golden_malformed(path: Path) -> None:
    reason = path.stem.split("__")[0]
    parser = PARSERS[reason.split("-")[0]]
    with pytest.raises(MalformedPacket) as info:
        parser(path.read_bytes())
    assert info.value.reason == reason


GOOD_RTP = RtpPacket(96, 65535, 1, 2, b"x" * 40, True, (7,), {1: b"key-id-123"}).serialize(4)
GOOD_RTCP = (
    SenderReport(1, 2, 3, 4, 5, [ReportBlock(9, 10, -3, 70000, 12, 13, 14)]).serialize()
    + ReceiverReport(1).serialize()
    + Nack(1, 2, [5, 6, 30]).serialize()
)


def _mutations() -> st.SearchStrategy[bytes]:
    def mutate(base: bytes, pos: int, value: int, cut: int) -> bytes:
        data = bytearray(base)
        data[pos % len(data)] = value
        return bytes(data[: max(0, len(data) - cut)])

    return st.builds(
        mutate,
        st.sampled_from([GOOD_RTP, GOOD_RTCP]),
        st.integers(0, 200),
        st.integers(0, 255),
        st.integers(0, 30),
    )


@settings(max_examples=600, deadline=None)
@given(st.one_of(st.binary(max_size=200), _mutations()))
def test_fuzz_parsers_refuse_cleanly(data: bytes) -> None:
    for parser in PARSERS.values():
        try:
            parser(data)
        except MalformedPacket:
            pass
