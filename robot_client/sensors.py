"""The patient's personal network: bedside Bluetooth sensors read when the physician asks.

A :class:`SensorSet` reads every sensor once (:meth:`SensorSet.read_all`) and answers
:class:`Reading` values in the records' codes and UCUM units (``heart-rate`` /min, ``spo2`` %,
``body-temp`` Cel: :data:`shared.records.bodies.SENSOR_UNITS`). What a sensor sends is a GATT
characteristic value; :func:`readings_from` turns one into readings through the pure parsers
of :mod:`shared.protocol.gatt`, so the simulator and a real adapter share the whole path but
the radio.

Sets
----
``"sim"`` (:class:`SimulatedSensors`, the default)
    A heart rate strap, a pulse oximeter and a thermometer with plausible, slowly wandering
    vitals, each producing the GATT bytes a real device would send.
``"bleak:ADDR,ADDR,..."`` (:class:`BleakSensors`)
    Real devices through `bleak` (optional: not a dependency; refused with one line where
    it is not installed): subscribes to each device's vital-sign characteristics for a short
    window and keeps the last value of each.
``"off"``
    No sensors (a request answers nothing).

Readings are a patient's vitals: logs say how many there were, never their values.
"""

from __future__ import annotations

import asyncio
import importlib
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, Literal, Protocol

import numpy as np

from shared.errors import ConfigurationError, InputError
from shared.protocol import gatt
from shared.protocol.errors import MalformedCharacteristic

log = logging.getLogger(__name__)

Kind = Literal["heart-rate", "spo2", "body-temp"]
#: UCUM unit of each kind (the records' :data:`shared.records.bodies.SENSOR_UNITS`).
UNITS: dict[Kind, str] = {"heart-rate": "/min", "spo2": "%", "body-temp": "Cel"}
#: Values outside these bounds are a device's error, not a patient's vital sign.
PLAUSIBLE: dict[Kind, tuple[float, float]] = {
    "heart-rate": (15.0, 350.0),
    "spo2": (0.0, 100.0),
    "body-temp": (20.0, 46.0),
}
#: PLX status bits that make a value unusable (or not a patient's).
PLX_UNUSABLE = (
    gatt.PLX_MEASUREMENT_UNAVAILABLE
    | gatt.PLX_QUESTIONABLE
    | gatt.PLX_INVALID
    | gatt.PLX_DEMONSTRATION
    | gatt.PLX_TESTING
)


@dataclass(frozen=True, slots=True)
class Reading:
    """One vital sign.

    Attributes
    ----------
    kind : {"heart-rate", "spo2", "body-temp"}
    value : float
        In :attr:`unit`.
    unit : str
        UCUM: ``/min``, ``%``, ``Cel``.
    measured_at : float
        When the robot received it, Unix seconds (robot clock; a sensor's own clock is
        often unset).
    device : str
        The sensor (Bluetooth address or simulator name; no patient data).
    """

    kind: Kind
    value: float
    unit: str
    measured_at: float
    device: str

    def record(self) -> dict[str, Any]:
        """The reading as a :class:`shared.records.bodies.SensorReadingCreate` body."""
        return {
            "measured_at": _iso(self.measured_at),
            "code": self.kind,
            "value": self.value,
            "unit": self.unit,
            "source": self.device[:64],
        }


def sensor_body(readings: Sequence[Reading]) -> dict[str, Any]:
    """The ``sensors`` measurement body (:class:`shared.records.bodies.SensorBatch`)."""
    return {"readings": [r.record() for r in readings]}


def _iso(ts: float) -> str:
    return datetime.fromtimestamp(ts, UTC).isoformat().replace("+00:00", "Z")


def _reading(kind: Kind, value: float, measured_at: float, device: str) -> list[Reading]:
    lo, hi = PLAUSIBLE[kind]
    if not math.isfinite(value) or not lo <= value <= hi:
        return []  # NaN / NRes / INF or a device error: no reading
    return [Reading(kind, float(value), UNITS[kind], measured_at, device)]


def readings_from(
    characteristic: int, data: bytes | bytearray | memoryview, measured_at: float, device: str
) -> list[Reading]:
    """The readings in one characteristic value (pure).

    Parameters
    ----------
    characteristic : int
        16-bit UUID (``0x2A37``, ``0x2A5E``, ``0x2A5F``, ``0x2A1C``).
    data : bytes
        The value as the device sent it.
    measured_at : float
        Receipt time, Unix seconds.
    device : str
        The sensor's name or address.

    Returns
    -------
    list of Reading
        Heart rate (none while the strap reports no skin contact); SpO2 and pulse rate
        (none where the status marks them unavailable, questionable, invalid, demonstration
        or test data); temperature in Celsius (Fahrenheit converted, 0.01 degree). Special
        values (NaN, NRes, INF) and implausible values give no reading.

    Raises
    ------
    MalformedCharacteristic
        The bytes do not parse.
    """
    m = gatt.parse(characteristic, data)
    if isinstance(m, gatt.HeartRateMeasurement):
        if m.sensor_contact is False:
            return []
        return _reading("heart-rate", float(m.bpm), measured_at, device)
    if isinstance(m, gatt.PlxSpotCheck | gatt.PlxContinuous):
        if (m.measurement_status or 0) & PLX_UNUSABLE:
            return []
        return _reading("spo2", m.spo2, measured_at, device) + _reading(
            "heart-rate", m.pulse_rate, measured_at, device
        )
    celsius = round(m.celsius, 2) if m.fahrenheit else m.celsius
    return _reading("body-temp", celsius, measured_at, device)


class SensorSet(Protocol):
    """What the daemon reads the patient's sensors through."""

    async def read_all(self) -> list[Reading]:
        """One reading of every sensor that answers (none: an empty list)."""
        ...

    async def aclose(self) -> None:
        """Release the adapter."""
        ...


# ---------------------------------------------------------------------------- simulator


class SimulatedSensors:
    """A heart rate strap, a pulse oximeter and a thermometer at the bedside.

    Each :meth:`read_all` draws the next vitals (a slow random walk around a resting
    adult's: heart rate ~72 /min with beat-to-beat variation, SpO2 ~97 %, temperature
    ~36.8 Cel), encodes them as the devices would (:meth:`notifications`) and parses them
    back through :func:`readings_from`.

    Parameters
    ----------
    seed : int, optional
        Random stream (None: fresh each time).
    fahrenheit : bool
        The thermometer reports in degrees Fahrenheit.
    clock : callable
        Unix seconds now.
    """

    DEVICES = ("sim-hrm-1", "sim-oximeter-1", "sim-thermometer-1")

    def __init__(
        self,
        seed: int | None = None,
        *,
        fahrenheit: bool = False,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self._rng = np.random.default_rng(seed)
        self.fahrenheit = fahrenheit
        self._clock = clock
        self._hr = 72.0 + float(self._rng.normal(0, 4))
        self._spo2 = 97.0 + float(self._rng.normal(0, 0.7))
        self._temp = 36.8 + float(self._rng.normal(0, 0.2))

    def _wander(self) -> None:
        r = self._rng
        self._hr = float(np.clip(self._hr + r.normal(0, 1.5) + 0.1 * (72 - self._hr), 55, 100))
        self._spo2 = float(
            np.clip(self._spo2 + r.normal(0, 0.3) + 0.1 * (97 - self._spo2), 93, 100)
        )
        self._temp = float(np.clip(self._temp + r.normal(0, 0.03), 36.0, 37.6))

    def notifications(self) -> list[tuple[str, int, bytes]]:
        """The next value of each device: ``(device, characteristic, bytes)``."""
        self._wander()
        r = self._rng
        hr = round(self._hr)
        beats = [max(200, round(60.0 / max(hr + r.normal(0, 2), 30) * 1024)) for _ in range(2)]
        strap = gatt.HeartRateMeasurement(hr, sensor_contact=True, rr_intervals=tuple(beats))
        oximeter = gatt.PlxContinuous(
            spo2=float(round(self._spo2)),
            pulse_rate=float(hr + int(r.integers(-1, 2))),
            measurement_status=0x0080,  # validated data
        )
        celsius = round(self._temp, 1)
        value = round(celsius * 9 / 5 + 32, 1) if self.fahrenheit else celsius
        thermometer = gatt.TemperatureMeasurement(value, self.fahrenheit, temperature_type=2)
        hrm, ox, th = self.DEVICES
        return [
            (hrm, gatt.HEART_RATE_MEASUREMENT, gatt.encode_heart_rate(strap)),
            (ox, gatt.PLX_CONTINUOUS, gatt.encode_plx_continuous(oximeter)),
            (th, gatt.TEMPERATURE_MEASUREMENT, gatt.encode_temperature(thermometer, -1)),
        ]

    async def read_all(self) -> list[Reading]:
        now = self._clock()
        out: list[Reading] = []
        for device, characteristic, data in self.notifications():
            out.extend(readings_from(characteristic, data, now, device))
        return out

    async def aclose(self) -> None:
        return None


class NoSensors:
    """No patient network (``"off"``)."""

    async def read_all(self) -> list[Reading]:
        return []

    async def aclose(self) -> None:
        return None


# ---------------------------------------------------------------------------- bleak


def _bleak() -> Any:
    try:
        return importlib.import_module("bleak")
    except ImportError:
        raise ConfigurationError(
            "Bluetooth sensors need the optional 'bleak' package (pip install bleak)"
        ) from None


class BleakSensors:
    """Real sensors through a Bluetooth LE adapter (`bleak`, optional).

    Parameters
    ----------
    addresses : sequence of str
        The devices' addresses (or platform ids), connected one after the other.
    window_s : float
        How long to listen to each device's notifications and indications (heart rate,
        continuous PLX and temperature measurements are never readable, only sent).
    connect_timeout_s : float
        Per device.

    Raises
    ------
    ConfigurationError
        `bleak` is not installed.
    """

    CHARACTERISTICS = (
        gatt.HEART_RATE_MEASUREMENT,
        gatt.PLX_SPOT_CHECK,
        gatt.PLX_CONTINUOUS,
        gatt.TEMPERATURE_MEASUREMENT,
    )

    def __init__(
        self, addresses: Sequence[str], *, window_s: float = 5.0, connect_timeout_s: float = 10.0
    ) -> None:
        if not addresses:
            raise InputError("bleak: names no devices (bleak:ADDR,ADDR,...)")
        self._bleak = _bleak()
        self.addresses = list(addresses)
        self.window_s = window_s
        self.connect_timeout_s = connect_timeout_s

    async def _device(self, address: str) -> list[Reading]:
        last: dict[int, bytes] = {}
        got = asyncio.Event()
        async with self._bleak.BleakClient(address, timeout=self.connect_timeout_s) as client:
            wanted = [
                c for c in self.CHARACTERISTICS
                if client.services.get_characteristic(gatt.uuid16(c)) is not None
            ]  # fmt: skip

            def handler_for(c: int) -> Callable[[Any, bytearray], None]:
                def on_value(_sender: Any, data: bytearray) -> None:
                    last[c] = bytes(data)
                    if len(last) == len(wanted):
                        got.set()

                return on_value

            for c in wanted:
                await client.start_notify(gatt.uuid16(c), handler_for(c))
            if wanted:
                try:
                    await asyncio.wait_for(got.wait(), self.window_s)
                except TimeoutError:
                    pass
            for c in wanted:
                await client.stop_notify(gatt.uuid16(c))
        now = time.time()
        out: list[Reading] = []
        for c, data in last.items():
            try:
                out.extend(readings_from(c, data, now, address))
            except MalformedCharacteristic as exc:
                log.warning("sensor %s sent a malformed value (%s)", address, exc.reason)
        return out

    async def read_all(self) -> list[Reading]:
        out: list[Reading] = []
        for address in self.addresses:
            try:
                out.extend(await self._device(address))
            except Exception as exc:  # one unreachable sensor must not lose the others
                log.warning("sensor %s not read: %s", address, type(exc).__name__)
        return out

    async def aclose(self) -> None:
        return None


def open_sensors(spec: str) -> SensorSet:
    """The sensor set ``spec`` names: ``"sim"``, ``"off"`` or ``"bleak:ADDR,ADDR,..."``.

    Raises
    ------
    InputError
        An unknown spec.
    ConfigurationError
        ``bleak:`` without the `bleak` package.
    """
    if spec == "sim":
        return SimulatedSensors()
    if spec == "off":
        return NoSensors()
    if spec.startswith("bleak:"):
        return BleakSensors([a for a in spec[len("bleak:") :].split(",") if a])
    raise InputError(f"unknown sensor set {spec!r}: 'sim', 'off' or bleak:ADDR,...")
