"""Bluetooth GATT vital-sign formats: known vectors, malformed values, fuzzing.

The SFLOAT / FLOAT vectors are the IEEE 11073-20601 encodings the Personal Health Devices
transcoding (HL7 PHD implementation guide, "Mder FLOATs and SFLOATs") tabulates; the
characteristic vectors are laid out by hand from the GATT Specification Supplement's field
tables (flags first, little-endian fields).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from shared.protocol import gatt
from shared.protocol.errors import MalformedCharacteristic
from shared.protocol.gatt import (
    DateTime,
    HeartRateMeasurement,
    PlxContinuous,
    PlxSpotCheck,
    TemperatureMeasurement,
)

# --- numbers ------------------------------------------------------------------------------

SFLOATS = [
    (0x0002, 2.0, 0, 2),
    (0xF014, 2.0, -1, 20),
    (0xE0C8, 2.0, -2, 200),
    (0x1002, 20.0, 1, 2),
    (0x2002, 200.0, 2, 2),
    (0x00C8, 200.0, 0, 200),
    (0x04D2, 1234.0, 0, 1234),
    (0x0B2E, -1234.0, 0, -1234),
]
FLOATS = [
    (0x00000002, 2.0, 0),
    (0xFF000014, 2.0, -1),
    (0xFE0000C8, 2.0, -2),
    (0x01000002, 20.0, 1),
    (0x02000002, 200.0, 2),
    (0x000000C8, 200.0, 0),
    (0x000004D2, 1234.0, 0),
    (0x00FFFB2E, -1234.0, 0),
]


@pytest.mark.parametrize(("raw", "value", "exponent", "mantissa"), SFLOATS)
def test_sfloat_vectors(raw: int, value: float, exponent: int, mantissa: int) -> None:
    assert gatt.decode_sfloat(raw) == value
    assert gatt.sfloat_special(raw) is None
    assert gatt.encode_sfloat(value, exponent) == raw  # the precision is the exponent's


@pytest.mark.parametrize(("raw", "value", "exponent"), FLOATS)
def test_float_vectors(raw: int, value: float, exponent: int) -> None:
    assert gatt.decode_float(raw) == value
    assert gatt.encode_float(value, exponent) == raw


@pytest.mark.parametrize(
    ("sfloat", "flt", "name"),
    [
        (0x07FF, 0x007FFFFF, "nan"),
        (0x0800, 0x00800000, "nres"),
        (0x07FE, 0x007FFFFE, "+inf"),
        (0x0802, 0x00800002, "-inf"),
        (0x0801, 0x00800001, "reserved"),
    ],
)
def test_special_values(sfloat: int, flt: int, name: str) -> None:
    assert gatt.sfloat_special(sfloat) == name
    assert gatt.float_special(flt) == name
    for got in (gatt.decode_sfloat(sfloat), gatt.decode_float(flt)):
        if name == "+inf":
            assert got == math.inf
        elif name == "-inf":
            assert got == -math.inf
        else:
            assert math.isnan(got)
    # only exponent 0 makes a special value: 0x17FF is 2047 x 10
    assert gatt.decode_sfloat(0x17FF) == 20470.0


def test_encoders_choose_the_most_precise_exponent_and_refuse_what_does_not_fit() -> None:
    assert gatt.encode_sfloat(36.8) == 0xF170  # 368 x 10^-1
    assert gatt.encode_sfloat(72.0) == 0x0048
    assert gatt.encode_float(36.6) == 0xFF00016E
    assert gatt.encode_sfloat(math.nan) == 0x07FF
    assert gatt.encode_sfloat(-math.inf) == 0x0802
    assert gatt.encode_float(math.inf) == 0x007FFFFE
    assert gatt.encode_sfloat(0.0) == 0x0000
    with pytest.raises(ValueError):
        gatt.encode_sfloat(1e12)
    with pytest.raises(ValueError):
        gatt.encode_sfloat(5000.0, 0)  # mantissa 5000 > 2045
    with pytest.raises(ValueError):
        gatt.encode_sfloat(1.0, 9)  # no such exponent


@given(st.floats(min_value=-2.0e10, max_value=2.0e10, allow_nan=False))
def test_sfloat_round_trip_within_its_precision(value: float) -> None:
    got = gatt.decode_sfloat(gatt.encode_sfloat(value))
    # 12-bit mantissa (|m| <= 2045): half a step of a mantissa >= 205, or of 1e-8 near zero
    assert abs(got - value) <= max(abs(value) * 0.5 / 204.5, 0.5e-8) * (1 + 1e-9)


@given(st.integers(-(2**11) + 3, 2**11 - 3), st.integers(-8, 7))
def test_sfloat_every_number_word_round_trips(mantissa: int, exponent: int) -> None:
    raw = ((exponent & 0xF) << 12) | (mantissa & 0xFFF)
    value = gatt.decode_sfloat(raw)
    assert gatt.decode_sfloat(gatt.encode_sfloat(value)) == value


@given(st.integers(-(2**23) + 3, 2**23 - 3), st.integers(-20, 20))
def test_float_every_number_word_round_trips(mantissa: int, exponent: int) -> None:
    raw = ((exponent & 0xFF) << 24) | (mantissa & 0xFFFFFF)
    value = gatt.decode_float(raw)
    assert gatt.decode_float(gatt.encode_float(value)) == value


def test_uuid16() -> None:
    assert gatt.uuid16(0x2A37) == "00002a37-0000-1000-8000-00805f9b34fb"


# --- heart rate ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("hexbytes", "expected"),
    [
        ("0048", HeartRateMeasurement(72)),
        ("014801", HeartRateMeasurement(0x0148)),  # uint16 value
        ("0648", HeartRateMeasurement(72, sensor_contact=True)),
        ("0448", HeartRateMeasurement(72, sensor_contact=False)),
        ("0248", HeartRateMeasurement(72)),  # "detected" without "supported": not reported
        ("1e48102700040002", HeartRateMeasurement(72, True, 10_000, (1024, 512))),
        ("114b000004", HeartRateMeasurement(75, None, None, (1024,))),  # uint16, RR only
        ("e048", HeartRateMeasurement(72)),  # reserved flag bits ignored
    ],
)
def test_heart_rate_vectors(hexbytes: str, expected: HeartRateMeasurement) -> None:
    got = gatt.parse_heart_rate(bytes.fromhex(hexbytes))
    assert got == expected
    assert gatt.parse(gatt.HEART_RATE_MEASUREMENT, bytes.fromhex(hexbytes)) == expected


def test_heart_rate_rr_in_seconds_and_encoding() -> None:
    m = HeartRateMeasurement(72, True, 10_000, (1024, 512))
    assert m.rr_intervals_s == (1.0, 0.5)
    assert gatt.encode_heart_rate(m).hex() == "1e48102700040002"
    assert gatt.encode_heart_rate(HeartRateMeasurement(300)).hex() == "012c01"
    assert gatt.encode_heart_rate(HeartRateMeasurement(72), wide=True).hex() == "014800"


@pytest.mark.parametrize(
    ("hexbytes", "reason"),
    [
        ("", "hr-truncated"),
        ("01", "hr-truncated"),
        ("0148", "hr-truncated"),  # uint16 announced, one byte
        ("0848", "hr-truncated"),  # energy expended announced, absent
        ("084810", "hr-truncated"),
        ("104800", "hr-rr-odd"),
        ("1048", "hr-rr-missing"),
        ("004800", "hr-trailing"),
    ],
)
def test_heart_rate_malformed(hexbytes: str, reason: str) -> None:
    with pytest.raises(MalformedCharacteristic) as info:
        gatt.parse_heart_rate(bytes.fromhex(hexbytes))
    assert info.value.reason == reason


# --- pulse oximetry -----------------------------------------------------------------------

STAMP = DateTime(2027, 3, 1, 9, 30, 15)
STAMP_HEX = "eb070301091e0f"


def test_plx_spot_check_vectors() -> None:
    plain = gatt.parse_plx_spot_check(bytes.fromhex("0061004800"))
    assert plain == PlxSpotCheck(97.0, 72.0)
    full_hex = "1f" + "6100" + "4800" + STAMP_HEX + "8000" + "000000" + "3cf0"
    full = gatt.parse_plx_spot_check(bytes.fromhex(full_hex))
    assert full == PlxSpotCheck(97.0, 72.0, STAMP, 0x0080, 0, 6.0, clock_not_set=True)
    assert full.timestamp is not None
    assert full.timestamp.to_datetime() == datetime(2027, 3, 1, 9, 30, 15, tzinfo=UTC)
    assert gatt.encode_plx_spot_check(full).hex() == full_hex[:-4] + "0600"  # 6 x 10^0
    assert gatt.parse_plx_spot_check(gatt.encode_plx_spot_check(full)) == full
    unavailable = gatt.parse_plx_spot_check(bytes.fromhex("00ff07ff07"))
    assert math.isnan(unavailable.spo2) and math.isnan(unavailable.pulse_rate)
    tenths = gatt.parse_plx_spot_check(bytes.fromhex("00c9f34800"))  # 0xF3C9: 969 x 10^-1
    assert tenths.spo2 == 96.9


def test_plx_continuous_vectors() -> None:
    value = bytes.fromhex("1f" + "6200" + "4600" + "6100" + "4700" + "6200" + "4500"
                          + "0001" + "010000" + "3cf0")  # fmt: skip
    got = gatt.parse_plx_continuous(value)
    assert got == PlxContinuous(98.0, 70.0, (97.0, 71.0), (98.0, 69.0), 0x0100, 1, 6.0)
    assert gatt.encode_plx_continuous(got) == value[:-2] + b"\x06\x00"
    assert gatt.parse_plx_continuous(bytes.fromhex("0062004600")) == PlxContinuous(98.0, 70.0)


@pytest.mark.parametrize(
    ("parser", "hexbytes", "reason"),
    [
        (gatt.parse_plx_spot_check, "00610048", "plx-spot-truncated"),
        (gatt.parse_plx_spot_check, "0161004800eb0703", "plx-spot-truncated"),
        (gatt.parse_plx_spot_check, "006100480000", "plx-spot-trailing"),
        (gatt.parse_plx_spot_check, "0161004800eb070d01091e0f", "date-time"),  # month 13
        (gatt.parse_plx_spot_check, "0161004800eb07021e091e0f", "date-time"),  # 30 February
        (gatt.parse_plx_continuous, "016200460062", "plx-cont-truncated"),
        (gatt.parse_plx_continuous, "00620046000000", "plx-cont-trailing"),
    ],
)
def test_plx_malformed(parser: Callable[[bytes], Any], hexbytes: str, reason: str) -> None:
    with pytest.raises(MalformedCharacteristic) as info:
        parser(bytes.fromhex(hexbytes))
    assert info.value.reason == reason


def test_unknown_date_is_accepted_and_reads_as_none() -> None:
    got = gatt.parse_plx_spot_check(bytes.fromhex("0161004800" + "00000000000000"))
    assert got.timestamp == DateTime(0, 0, 0, 0, 0, 0)
    assert got.timestamp.to_datetime() is None


# --- temperature --------------------------------------------------------------------------


def test_temperature_vectors() -> None:
    c = gatt.parse_temperature(bytes.fromhex("006e0100ff"))  # 366 x 10^-1 Cel
    assert c == TemperatureMeasurement(36.6)
    assert c.celsius == 36.6 and c.site is None
    f = gatt.parse_temperature(bytes.fromhex("01da0300ff"))  # 986 x 10^-1 degF
    assert f.fahrenheit and f.value == 98.6
    assert f.celsius == pytest.approx(37.0)
    full_hex = "06" + "700e00fe" + STAMP_HEX + "02"  # 3696 x 10^-2 Cel, time, body
    full = gatt.parse_temperature(bytes.fromhex(full_hex))
    assert full == TemperatureMeasurement(36.96, False, STAMP, 2)
    assert full.site == "body"
    assert gatt.encode_temperature(full, exponent=-2).hex() == full_hex
    assert gatt.encode_temperature(TemperatureMeasurement(36.6)).hex() == "006e0100ff"
    nan = gatt.parse_temperature(bytes.fromhex("00ffff7f00"))
    assert math.isnan(nan.value)


@pytest.mark.parametrize(
    ("hexbytes", "reason"),
    [
        ("", "temp-truncated"),
        ("006e0100", "temp-truncated"),
        ("026e0100ffeb07", "temp-truncated"),
        ("046e0100ff", "temp-truncated"),  # type announced, absent
        ("006e0100ff02", "temp-trailing"),
        ("026e0100ffeb070301181e0f", "date-time"),  # 24 h
        ("026e0100ff0a000301091e0f", "date-time"),  # year 10
    ],
)
def test_temperature_malformed(hexbytes: str, reason: str) -> None:
    with pytest.raises(MalformedCharacteristic) as info:
        gatt.parse_temperature(bytes.fromhex(hexbytes))
    assert info.value.reason == reason


def test_unknown_characteristic() -> None:
    with pytest.raises(MalformedCharacteristic) as info:
        gatt.parse(0x2A19, b"\x64")  # battery level: not a vital sign
    assert info.value.reason == "unknown-characteristic"


# --- fuzzing ------------------------------------------------------------------------------

PARSERS = sorted(gatt.PARSERS)


@given(st.sampled_from(PARSERS), st.binary(max_size=48))
def test_fuzz_only_the_specific_error(characteristic: int, data: bytes) -> None:
    try:
        gatt.parse(characteristic, data)
    except MalformedCharacteristic as exc:
        assert exc.reason
        assert "\\x" not in str(exc)  # the bytes are vitals: never echoed


def _sfloats() -> st.SearchStrategy[float]:
    words = st.integers(0, 0xFFFF).filter(lambda w: gatt.sfloat_special(w) is None)
    return words.map(gatt.decode_sfloat)


def _stamps() -> st.SearchStrategy[DateTime]:
    return st.datetimes(min_value=datetime(1582, 1, 1), max_value=datetime(9999, 12, 31)).map(
        DateTime.from_datetime
    )


@given(
    st.builds(
        HeartRateMeasurement,
        st.integers(0, 0xFFFF),
        st.none() | st.booleans(),
        st.none() | st.integers(0, 0xFFFF),
        st.lists(st.integers(0, 0xFFFF), max_size=8).map(tuple),
    )
)
def test_heart_rate_round_trip(m: HeartRateMeasurement) -> None:
    assert gatt.parse_heart_rate(gatt.encode_heart_rate(m)) == m


@given(
    st.builds(
        PlxSpotCheck,
        _sfloats(),
        _sfloats(),
        st.none() | _stamps(),
        st.none() | st.integers(0, 0xFFFF),
        st.none() | st.integers(0, 0xFFFFFF),
        st.none() | _sfloats(),
        st.booleans(),
    ),
    st.builds(
        PlxContinuous,
        _sfloats(),
        _sfloats(),
        st.none() | st.tuples(_sfloats(), _sfloats()),
        st.none() | st.tuples(_sfloats(), _sfloats()),
        st.none() | st.integers(0, 0xFFFF),
        st.none() | st.integers(0, 0xFFFFFF),
        st.none() | _sfloats(),
    ),
)
def test_plx_round_trip(spot: PlxSpotCheck, cont: PlxContinuous) -> None:
    assert gatt.parse_plx_spot_check(gatt.encode_plx_spot_check(spot)) == spot
    assert gatt.parse_plx_continuous(gatt.encode_plx_continuous(cont)) == cont


@given(
    st.builds(
        TemperatureMeasurement,
        st.integers(-(2**23) + 3, 2**23 - 3).map(lambda m: m / 100),
        st.booleans(),
        st.none() | _stamps(),
        st.none() | st.integers(0, 255),
    )
)
def test_temperature_round_trip(m: TemperatureMeasurement) -> None:
    assert gatt.parse_temperature(gatt.encode_temperature(m)) == m
