"""Bluetooth GATT characteristic values of the patient's personal network, sans-IO.

Pure parsers (and encoders, for the simulator and the tests) of the characteristic formats the
robot reads from bedside sensors, as the Bluetooth *GATT Specification Supplement* lays them
out (all multi-byte fields little-endian):

``0x2A37`` Heart Rate Measurement (Heart Rate Service)
    flags (uint8: bit 0 value is uint16, bit 1 sensor contact detected, bit 2 sensor contact
    supported, bit 3 energy expended present, bit 4 RR intervals present), heart rate
    (uint8 or uint16, beats/min), energy expended (uint16, kJ), RR intervals (uint16 each,
    1/1024 s, to the end of the value).
``0x2A5E`` PLX Spot-Check Measurement (Pulse Oximeter Service)
    flags (uint8: bit 0 timestamp, bit 1 measurement status, bit 2 device and sensor status,
    bit 3 pulse amplitude index present, bit 4 device clock not set), SpO2 (SFLOAT, %),
    pulse rate (SFLOAT, beats/min), timestamp (date time, 7 bytes), measurement status
    (uint16), device and sensor status (uint24), pulse amplitude index (SFLOAT, %).
``0x2A5F`` PLX Continuous Measurement
    flags (uint8: bit 0 SpO2PR-Fast, bit 1 SpO2PR-Slow, bit 2 measurement status, bit 3 device
    and sensor status, bit 4 pulse amplitude index present), SpO2PR-Normal (two SFLOATs),
    SpO2PR-Fast, SpO2PR-Slow (two SFLOATs each), then as the spot check.
``0x2A1C`` Temperature Measurement (Health Thermometer Service)
    flags (uint8: bit 0 Fahrenheit, bit 1 timestamp present, bit 2 temperature type present),
    temperature (IEEE 11073 32-bit FLOAT), timestamp (date time), temperature type (uint8).

Numbers are IEEE 11073-20601 ``SFLOAT`` (4-bit signed exponent, 12-bit signed mantissa,
value = mantissa x 10^exponent) and ``FLOAT`` (8-bit exponent, 24-bit mantissa). Their
special values are whole words with exponent 0: NaN (``0x07FF`` / ``0x007FFFFF``), NRes
"not at this resolution" (``0x0800`` / ``0x00800000``), +INF (``0x07FE`` / ``0x007FFFFE``),
-INF (``0x0802`` / ``0x00800002``) and one reserved value (``0x0801`` / ``0x00800001``);
they decode to ``nan`` (NaN, NRes, reserved) or ``+-inf``; :func:`sfloat_special` and
:func:`float_special` tell which.

Flag bits the specification reserves are ignored (a receiver must accept them). Bytes that do
not parse (a value cut short, bytes left over, an odd RR field, an impossible date) raise
:class:`shared.protocol.errors.MalformedCharacteristic` and nothing else, whatever the input.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime, tzinfo
from typing import Literal

from shared.protocol.errors import MalformedCharacteristic

#: 16-bit UUIDs of the characteristics this module reads.
HEART_RATE_MEASUREMENT = 0x2A37
PLX_SPOT_CHECK = 0x2A5E
PLX_CONTINUOUS = 0x2A5F
TEMPERATURE_MEASUREMENT = 0x2A1C
#: ... and of their services.
HEART_RATE_SERVICE = 0x180D
PULSE_OXIMETER_SERVICE = 0x1822
HEALTH_THERMOMETER_SERVICE = 0x1809

#: Temperature Type (0x2A1D) codes; 0 and 10..255 are reserved.
TEMPERATURE_TYPES: dict[int, str] = {
    1: "armpit",
    2: "body",
    3: "ear",
    4: "finger",
    5: "gastro-intestinal-tract",
    6: "mouth",
    7: "rectum",
    8: "toe",
    9: "tympanum",
}

#: PLX Measurement Status bits that say the value must not be used.
PLX_MEASUREMENT_UNAVAILABLE = 1 << 13
PLX_QUESTIONABLE = 1 << 14
PLX_INVALID = 1 << 15
#: ... and that it is not a patient's (demonstration or test data).
PLX_DEMONSTRATION = 1 << 10
PLX_TESTING = 1 << 11

Special = Literal["nan", "nres", "+inf", "-inf", "reserved"]

_SFLOAT_SPECIAL: dict[int, Special] = {
    0x07FF: "nan",
    0x0800: "nres",
    0x07FE: "+inf",
    0x0802: "-inf",
    0x0801: "reserved",
}
_FLOAT_SPECIAL: dict[int, Special] = {
    0x007FFFFF: "nan",
    0x00800000: "nres",
    0x007FFFFE: "+inf",
    0x00800002: "-inf",
    0x00800001: "reserved",
}
_SPECIAL_VALUE: dict[Special, float] = {
    "nan": math.nan,
    "nres": math.nan,
    "reserved": math.nan,
    "+inf": math.inf,
    "-inf": -math.inf,
}
#: Largest mantissa magnitudes the encoders use: the special values' mantissas are avoided.
SFLOAT_MANTISSA_MAX = 2045
FLOAT_MANTISSA_MAX = 0x7FFFFD
_POW10: list[int] = [10**k for k in range(129)]


def uuid16(short: int) -> str:
    """The 128-bit UUID string of a 16-bit Bluetooth SIG UUID (``0x2A37`` ->
    ``"00002a37-0000-1000-8000-00805f9b34fb"``)."""
    if not 0 <= short <= 0xFFFF:
        raise ValueError(f"{short:#x} is not a 16-bit UUID")
    return f"0000{short:04x}-0000-1000-8000-00805f9b34fb"


# --- IEEE 11073-20601 numbers -------------------------------------------------------------


def _signed(value: int, bits: int) -> int:
    return value - (1 << bits) if value & (1 << (bits - 1)) else value


def _scaled(mantissa: int, exponent: int) -> float:
    """``mantissa x 10^exponent``, correctly rounded (a division for negative exponents, so
    ``368e-1`` is the float nearest 36.8)."""
    if exponent >= 0:
        return float(mantissa * _POW10[exponent])
    return mantissa / _POW10[-exponent]


def sfloat_special(raw: int) -> Special | None:
    """Which special value a 16-bit SFLOAT word is, or None for a number."""
    return _SFLOAT_SPECIAL.get(raw & 0xFFFF)


def float_special(raw: int) -> Special | None:
    """Which special value a 32-bit FLOAT word is, or None for a number."""
    return _FLOAT_SPECIAL.get(raw & 0xFFFFFFFF)


def decode_sfloat(raw: int) -> float:
    """The value of a 16-bit SFLOAT word (``0xF014`` -> 2.0; NaN, NRes, reserved -> nan)."""
    special = sfloat_special(raw)
    if special is not None:
        return _SPECIAL_VALUE[special]
    return _scaled(_signed(raw & 0x0FFF, 12), _signed((raw >> 12) & 0xF, 4))


def decode_float(raw: int) -> float:
    """The value of a 32-bit FLOAT word (``0xFF00016E`` -> 36.6)."""
    special = float_special(raw)
    if special is not None:
        return _SPECIAL_VALUE[special]
    return _scaled(_signed(raw & 0xFFFFFF, 24), _signed((raw >> 24) & 0xFF, 8))


def _mantissa_exponent(
    value: float, exponent: int | None, lo: int, hi: int, limit: int
) -> tuple[int, int]:
    """The (mantissa, exponent) of ``value``: the given exponent, else the smallest in
    ``lo..hi`` whose mantissa fits ``limit`` (most precision), then the decimals' trailing
    zeros dropped (``97.0`` -> ``(97, 0)``, ``36.8`` -> ``(368, -1)``, ``70`` -> ``(70, 0)``)."""
    candidates = [exponent] if exponent is not None else list(range(lo, hi + 1))
    for e in candidates:
        if not lo <= e <= hi:
            raise ValueError(f"exponent {e} is outside {lo}..{hi}")
        scaled = value * 10.0 ** (-e) if e <= 0 else value / 10.0**e
        if not math.isfinite(scaled) or abs(scaled) > limit + 0.5:
            continue
        m = round(scaled)
        if abs(m) <= limit:
            if exponent is None:
                while m and m % 10 == 0 and e < 0:
                    m //= 10
                    e += 1
                if m == 0:
                    e = 0
            return m, e
    raise ValueError(f"{value!r} does not fit the format (mantissa at most {limit})")


def encode_sfloat(value: float, exponent: int | None = None) -> int:
    """The 16-bit SFLOAT word of ``value`` (nan -> NaN, +-inf -> +-INF).

    Parameters
    ----------
    value : float
    exponent : int, optional
        Force this power of ten (-8..7); default: the most precise that fits.

    Raises
    ------
    ValueError
        The value does not fit a 12-bit mantissa at any (or the given) exponent.
    """
    if math.isnan(value):
        return 0x07FF
    if math.isinf(value):
        return 0x07FE if value > 0 else 0x0802
    m, e = _mantissa_exponent(value, exponent, -8, 7, SFLOAT_MANTISSA_MAX)
    return ((e & 0xF) << 12) | (m & 0x0FFF)


def encode_float(value: float, exponent: int | None = None) -> int:
    """The 32-bit FLOAT word of ``value`` (exponent -128..127, 24-bit mantissa); see
    :func:`encode_sfloat`."""
    if math.isnan(value):
        return 0x007FFFFF
    if math.isinf(value):
        return 0x007FFFFE if value > 0 else 0x00800002
    m, e = _mantissa_exponent(value, exponent, -128, 127, FLOAT_MANTISSA_MAX)
    return ((e & 0xFF) << 24) | (m & 0xFFFFFF)


# --- date time (0x2A08) -------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class DateTime:
    """A sensor's clock reading (Date Time, 7 bytes); 0 in year, month or day: unknown.

    Attributes
    ----------
    year : int
        1582..9999, or 0.
    month, day : int
        1..12 and 1..31, or 0.
    hours, minutes, seconds : int
        0..23, 0..59, 0..59.
    """

    year: int
    month: int
    day: int
    hours: int
    minutes: int
    seconds: int

    @classmethod
    def from_datetime(cls, when: datetime) -> DateTime:
        """The fields of ``when`` (its own wall clock; seconds truncated)."""
        return cls(when.year, when.month, when.day, when.hour, when.minute, when.second)

    def to_datetime(self, tz: tzinfo = UTC) -> datetime | None:
        """The moment on the sensor's clock, read in ``tz``; None if the date is unknown."""
        if not (self.year and self.month and self.day):
            return None
        return datetime(
            self.year, self.month, self.day, self.hours, self.minutes, self.seconds, tzinfo=tz
        )

    def encode(self) -> bytes:
        """The 7 bytes (values are not checked: tests encode bad ones on purpose)."""
        return (self.year & 0xFFFF).to_bytes(2, "little") + bytes(
            v & 0xFF for v in (self.month, self.day, self.hours, self.minutes, self.seconds)
        )


def _check_date_time(d: DateTime, what: str) -> DateTime:
    ok = (
        (d.year == 0 or 1582 <= d.year <= 9999)
        and 0 <= d.month <= 12
        and 0 <= d.day <= 31
        and 0 <= d.hours <= 23
        and 0 <= d.minutes <= 59
        and 0 <= d.seconds <= 59
    )
    if ok and d.year and d.month and d.day:
        try:
            d.to_datetime()
        except ValueError:
            ok = False
    if not ok:
        raise MalformedCharacteristic("date-time", f"{what}: the time stamp is not a valid date")
    return d


# --- a bounded reader ---------------------------------------------------------------------


class _Reader:
    """Fields off one characteristic value; ``prefix`` names it in error reasons."""

    def __init__(self, data: bytes | bytearray | memoryview, prefix: str, what: str) -> None:
        self.data = bytes(data)
        self.pos = 0
        self.prefix = prefix
        self.what = what

    def take(self, n: int, field: str) -> bytes:
        if self.pos + n > len(self.data):
            raise MalformedCharacteristic(
                f"{self.prefix}-truncated",
                f"{self.what}: {len(self.data)} bytes end inside the {field} field",
            )
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out

    def uint(self, n: int, field: str) -> int:
        return int.from_bytes(self.take(n, field), "little")

    def sfloat(self, field: str) -> float:
        return decode_sfloat(self.uint(2, field))

    def float32(self, field: str) -> float:
        return decode_float(self.uint(4, field))

    def date_time(self) -> DateTime:
        raw = self.take(7, "time stamp")
        d = DateTime(int.from_bytes(raw[:2], "little"), raw[2], raw[3], raw[4], raw[5], raw[6])
        return _check_date_time(d, self.what)

    @property
    def left(self) -> int:
        return len(self.data) - self.pos

    def end(self) -> None:
        if self.left:
            raise MalformedCharacteristic(
                f"{self.prefix}-trailing",
                f"{self.what}: {self.left} bytes after the last field its flags announce",
            )


def _sfloat_bytes(value: float) -> bytes:
    return encode_sfloat(value).to_bytes(2, "little")


# --- Heart Rate Measurement (0x2A37) ------------------------------------------------------


@dataclass(frozen=True, slots=True)
class HeartRateMeasurement:
    """A heart rate monitor's notification.

    Attributes
    ----------
    bpm : int
        Heart rate, beats per minute.
    sensor_contact : bool or None
        Skin contact detected; None where the sensor does not report contact.
    energy_expended_kj : int or None
        Accumulated energy expended, kJ (65535: at least that much).
    rr_intervals : tuple of int
        Beat-to-beat intervals, in 1/1024 s each (:attr:`rr_intervals_s` in seconds).
    """

    bpm: int
    sensor_contact: bool | None = None
    energy_expended_kj: int | None = None
    rr_intervals: tuple[int, ...] = ()

    @property
    def rr_intervals_s(self) -> tuple[float, ...]:
        """The RR intervals in seconds."""
        return tuple(r / 1024.0 for r in self.rr_intervals)


def parse_heart_rate(data: bytes | bytearray | memoryview) -> HeartRateMeasurement:
    """Parse a Heart Rate Measurement value (``b"\\x06\\x48"`` -> 72 /min, contact).

    Raises
    ------
    MalformedCharacteristic
        ``hr-truncated``, ``hr-trailing``, ``hr-rr-odd`` (half an RR interval),
        ``hr-rr-missing`` (the flag says RR intervals follow, none do).
    """
    r = _Reader(data, "hr", "heart rate measurement")
    flags = r.uint(1, "flags")
    bpm = r.uint(2 if flags & 0x01 else 1, "heart rate")
    contact = bool(flags & 0x02) if flags & 0x04 else None
    energy = r.uint(2, "energy expended") if flags & 0x08 else None
    rr: tuple[int, ...] = ()
    if flags & 0x10:
        if r.left % 2:
            raise MalformedCharacteristic(
                "hr-rr-odd", "heart rate measurement: the RR intervals end in half a value"
            )
        if not r.left:
            raise MalformedCharacteristic(
                "hr-rr-missing", "heart rate measurement: RR intervals announced, none present"
            )
        rr = tuple(r.uint(2, "RR interval") for _ in range(r.left // 2))
    r.end()
    return HeartRateMeasurement(bpm, contact, energy, rr)


def encode_heart_rate(m: HeartRateMeasurement, *, wide: bool | None = None) -> bytes:
    """The value of ``m`` (``wide``: the heart rate as uint16; default: only above 255)."""
    wide = m.bpm > 0xFF if wide is None else wide
    if not 0 <= m.bpm <= (0xFFFF if wide else 0xFF):
        raise ValueError(f"heart rate {m.bpm} does not fit")
    flags = 0x01 if wide else 0
    if m.sensor_contact is not None:
        flags |= 0x04 | (0x02 if m.sensor_contact else 0)
    out = bytearray()
    out += m.bpm.to_bytes(2 if wide else 1, "little")
    if m.energy_expended_kj is not None:
        flags |= 0x08
        out += m.energy_expended_kj.to_bytes(2, "little")
    if m.rr_intervals:
        flags |= 0x10
        for rr in m.rr_intervals:
            out += rr.to_bytes(2, "little")
    return bytes([flags]) + bytes(out)


# --- Pulse oximetry (0x2A5E, 0x2A5F) ------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PlxSpotCheck:
    """A pulse oximeter's spot-check measurement.

    Attributes
    ----------
    spo2 : float
        Oxygen saturation, % (nan: not available).
    pulse_rate : float
        Beats per minute (nan: not available).
    timestamp : DateTime or None
        The oximeter's clock.
    measurement_status : int or None
        PLX Measurement Status bits (``PLX_INVALID`` ...).
    device_status : int or None
        Device and Sensor Status bits (24).
    pulse_amplitude_index : float or None
        %.
    clock_not_set : bool
        The device's clock was never set (its time stamps mean nothing).
    """

    spo2: float
    pulse_rate: float
    timestamp: DateTime | None = None
    measurement_status: int | None = None
    device_status: int | None = None
    pulse_amplitude_index: float | None = None
    clock_not_set: bool = False


@dataclass(frozen=True, slots=True)
class PlxContinuous:
    """A pulse oximeter's continuous measurement.

    Attributes
    ----------
    spo2, pulse_rate : float
        SpO2PR-Normal: %, beats per minute (nan: not available).
    fast, slow : (float, float) or None
        SpO2PR-Fast and SpO2PR-Slow (SpO2 %, pulse rate /min) where present.
    measurement_status, device_status : int or None
        As in :class:`PlxSpotCheck`.
    pulse_amplitude_index : float or None
        %.
    """

    spo2: float
    pulse_rate: float
    fast: tuple[float, float] | None = None
    slow: tuple[float, float] | None = None
    measurement_status: int | None = None
    device_status: int | None = None
    pulse_amplitude_index: float | None = None


def parse_plx_spot_check(data: bytes | bytearray | memoryview) -> PlxSpotCheck:
    """Parse a PLX Spot-Check Measurement value.

    Raises
    ------
    MalformedCharacteristic
        ``plx-spot-truncated``, ``plx-spot-trailing``, ``date-time``.
    """
    r = _Reader(data, "plx-spot", "PLX spot-check measurement")
    flags = r.uint(1, "flags")
    spo2 = r.sfloat("SpO2")
    pr = r.sfloat("pulse rate")
    stamp = r.date_time() if flags & 0x01 else None
    status = r.uint(2, "measurement status") if flags & 0x02 else None
    device = r.uint(3, "device and sensor status") if flags & 0x04 else None
    pai = r.sfloat("pulse amplitude index") if flags & 0x08 else None
    r.end()
    return PlxSpotCheck(spo2, pr, stamp, status, device, pai, bool(flags & 0x10))


def encode_plx_spot_check(m: PlxSpotCheck) -> bytes:
    """The value of ``m``."""
    flags = 0x10 if m.clock_not_set else 0
    out = bytearray(_sfloat_bytes(m.spo2) + _sfloat_bytes(m.pulse_rate))
    if m.timestamp is not None:
        flags |= 0x01
        out += m.timestamp.encode()
    if m.measurement_status is not None:
        flags |= 0x02
        out += m.measurement_status.to_bytes(2, "little")
    if m.device_status is not None:
        flags |= 0x04
        out += m.device_status.to_bytes(3, "little")
    if m.pulse_amplitude_index is not None:
        flags |= 0x08
        out += _sfloat_bytes(m.pulse_amplitude_index)
    return bytes([flags]) + bytes(out)


def parse_plx_continuous(data: bytes | bytearray | memoryview) -> PlxContinuous:
    """Parse a PLX Continuous Measurement value.

    Raises
    ------
    MalformedCharacteristic
        ``plx-cont-truncated``, ``plx-cont-trailing``.
    """
    r = _Reader(data, "plx-cont", "PLX continuous measurement")
    flags = r.uint(1, "flags")
    spo2 = r.sfloat("SpO2")
    pr = r.sfloat("pulse rate")
    fast = (r.sfloat("SpO2 fast"), r.sfloat("pulse rate fast")) if flags & 0x01 else None
    slow = (r.sfloat("SpO2 slow"), r.sfloat("pulse rate slow")) if flags & 0x02 else None
    status = r.uint(2, "measurement status") if flags & 0x04 else None
    device = r.uint(3, "device and sensor status") if flags & 0x08 else None
    pai = r.sfloat("pulse amplitude index") if flags & 0x10 else None
    r.end()
    return PlxContinuous(spo2, pr, fast, slow, status, device, pai)


def encode_plx_continuous(m: PlxContinuous) -> bytes:
    """The value of ``m``."""
    flags = 0
    out = bytearray(_sfloat_bytes(m.spo2) + _sfloat_bytes(m.pulse_rate))
    for bit, pair in ((0x01, m.fast), (0x02, m.slow)):
        if pair is not None:
            flags |= bit
            out += _sfloat_bytes(pair[0]) + _sfloat_bytes(pair[1])
    if m.measurement_status is not None:
        flags |= 0x04
        out += m.measurement_status.to_bytes(2, "little")
    if m.device_status is not None:
        flags |= 0x08
        out += m.device_status.to_bytes(3, "little")
    if m.pulse_amplitude_index is not None:
        flags |= 0x10
        out += _sfloat_bytes(m.pulse_amplitude_index)
    return bytes([flags]) + bytes(out)


# --- Temperature Measurement (0x2A1C) -----------------------------------------------------


@dataclass(frozen=True, slots=True)
class TemperatureMeasurement:
    """A thermometer's measurement.

    Attributes
    ----------
    value : float
        The temperature in :attr:`unit` (nan: not available).
    fahrenheit : bool
        ``value`` is in degrees Fahrenheit (else Celsius).
    timestamp : DateTime or None
        The thermometer's clock.
    temperature_type : int or None
        Where it was measured (:data:`TEMPERATURE_TYPES`).
    """

    value: float
    fahrenheit: bool = False
    timestamp: DateTime | None = None
    temperature_type: int | None = None

    @property
    def celsius(self) -> float:
        """The temperature in degrees Celsius."""
        return (self.value - 32.0) * 5.0 / 9.0 if self.fahrenheit else self.value

    @property
    def site(self) -> str | None:
        """The temperature type's name (None if absent or reserved)."""
        return TEMPERATURE_TYPES.get(self.temperature_type or 0)


def parse_temperature(data: bytes | bytearray | memoryview) -> TemperatureMeasurement:
    """Parse a Temperature Measurement value (``00 6E 01 00 FF`` -> 36.6 Cel).

    Raises
    ------
    MalformedCharacteristic
        ``temp-truncated``, ``temp-trailing``, ``date-time``.
    """
    r = _Reader(data, "temp", "temperature measurement")
    flags = r.uint(1, "flags")
    value = r.float32("temperature")
    stamp = r.date_time() if flags & 0x02 else None
    kind = r.uint(1, "temperature type") if flags & 0x04 else None
    r.end()
    return TemperatureMeasurement(value, bool(flags & 0x01), stamp, kind)


def encode_temperature(m: TemperatureMeasurement, exponent: int | None = None) -> bytes:
    """The value of ``m`` (``exponent``: the FLOAT's power of ten, e.g. -2 for 0.01 degree
    resolution; default: the most precise)."""
    flags = 0x01 if m.fahrenheit else 0
    out = bytearray(encode_float(m.value, exponent).to_bytes(4, "little"))
    if m.timestamp is not None:
        flags |= 0x02
        out += m.timestamp.encode()
    if m.temperature_type is not None:
        flags |= 0x04
        out += bytes([m.temperature_type & 0xFF])
    return bytes([flags]) + bytes(out)


# --- by UUID --------------------------------------------------------------------------------

Parsed = HeartRateMeasurement | PlxSpotCheck | PlxContinuous | TemperatureMeasurement

Value = bytes | bytearray | memoryview
PARSERS: dict[int, Callable[[Value], Parsed]] = {
    HEART_RATE_MEASUREMENT: parse_heart_rate,
    PLX_SPOT_CHECK: parse_plx_spot_check,
    PLX_CONTINUOUS: parse_plx_continuous,
    TEMPERATURE_MEASUREMENT: parse_temperature,
}


def parse(characteristic: int, data: bytes | bytearray | memoryview) -> Parsed:
    """Parse the value of the characteristic with 16-bit UUID ``characteristic``.

    Raises
    ------
    MalformedCharacteristic
        The bytes do not parse (``unknown-characteristic`` for a UUID this module does not
        read).
    """
    parser = PARSERS.get(characteristic)
    if parser is None:
        raise MalformedCharacteristic(
            "unknown-characteristic", f"characteristic {characteristic:#06x} is not a vital sign"
        )
    return parser(data)
