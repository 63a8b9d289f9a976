"""The live relay's wire format: header round trip, exact errors for malformed messages."""

from __future__ import annotations

import pytest

from shared.protocol import live


def test_unit_round_trip() -> None:
    unit = live.LiveUnit(70_000, True, 1_800_000_000.25, 1_800_000_000.5, 123_456, b"\x01\x02")
    message = live.pack_unit(unit)
    assert len(message) == live.HEADER_SIZE + 2 and message[:2] == b"TL"
    assert live.parse_unit(message) == unit
    plain = live.LiveUnit(0, False, 1.0, 2.0, None, b"")
    assert live.parse_unit(live.pack_unit(plain)) == plain  # no RTP timestamp: flag clear


@pytest.mark.parametrize(
    ("message", "error"),
    [
        (b"TL\x01", "live message truncated: 3 bytes"),
        (b"XX" + bytes(live.HEADER_SIZE), "not a live unit message (bad magic)"),
        (b"TL\x02" + bytes(live.HEADER_SIZE), "live unit version 2 is not supported (reads 1)"),
        (b"TL\x01\x04" + bytes(live.HEADER_SIZE), "unknown live unit flags 0x04"),
    ],
)
def test_malformed_units(message: bytes, error: str) -> None:
    with pytest.raises(live.LiveFormatError) as info:
        live.parse_unit(message)
    assert str(info.value) == error


def test_header_ranges() -> None:
    with pytest.raises(ValueError, match="does not fit 64 bits"):
        live.pack_header(-1, False, 0.0, 0.0, None)
    with pytest.raises(ValueError, match="does not fit 32 bits"):
        live.pack_header(0, False, 0.0, 0.0, 1 << 32)


def test_text_messages() -> None:
    assert live.parse_text(live.text("skipped", dropped=3)) == {"type": "skipped", "dropped": 3}
    with pytest.raises(ValueError, match="unknown live message type"):
        live.text("bogus")
    for bad, error in [
        ("x" * 5000, "longer than 4096"),
        ("not json", "is not JSON"),
        ("[1]", "no known type"),
        ('{"type": "other"}', "no known type"),
    ]:
        with pytest.raises(live.LiveFormatError, match=error):
            live.parse_text(bad)
