"""The patient's personal network: GATT bytes -> readings, the simulated sensors."""

from __future__ import annotations

import asyncio
import importlib.util

import pytest

from robot_client.sensors import (
    NoSensors,
    SimulatedSensors,
    open_sensors,
    readings_from,
    sensor_body,
)
from shared.errors import ConfigurationError, InputError
from shared.protocol import gatt
from shared.protocol.errors import MalformedCharacteristic
from shared.records.bodies import SENSOR_UNITS, SensorBatch

T = 1_800_000_000.0


def test_heart_rate_reading_and_lost_contact() -> None:
    (r,) = readings_from(gatt.HEART_RATE_MEASUREMENT, bytes.fromhex("0648"), T, "hrm")
    assert (r.kind, r.value, r.unit, r.measured_at) == ("heart-rate", 72.0, "/min", T)
    assert r.device == "hrm"
    assert readings_from(gatt.HEART_RATE_MEASUREMENT, bytes.fromhex("0448"), T, "hrm") == []
    assert readings_from(gatt.HEART_RATE_MEASUREMENT, bytes.fromhex("0000"), T, "hrm") == []


def test_oximeter_readings_status_and_special_values() -> None:
    spot = readings_from(gatt.PLX_SPOT_CHECK, bytes.fromhex("0061004800"), T, "ox")
    assert [(r.kind, r.value, r.unit) for r in spot] == [("spo2", 97.0, "%"),
                                                          ("heart-rate", 72.0, "/min")]  # fmt: skip
    invalid = gatt.encode_plx_continuous(
        gatt.PlxContinuous(97.0, 72.0, measurement_status=gatt.PLX_INVALID)
    )
    assert readings_from(gatt.PLX_CONTINUOUS, invalid, T, "ox") == []
    nan_spo2 = readings_from(gatt.PLX_SPOT_CHECK, bytes.fromhex("00ff074800"), T, "ox")
    assert [r.kind for r in nan_spo2] == ["heart-rate"]
    nres = readings_from(gatt.PLX_SPOT_CHECK, bytes.fromhex("000008fe07"), T, "ox")
    assert nres == []  # NRes SpO2, +INF pulse rate


def test_thermometer_in_fahrenheit_is_converted() -> None:
    (c,) = readings_from(gatt.TEMPERATURE_MEASUREMENT, bytes.fromhex("006e0100ff"), T, "th")
    assert (c.kind, c.value, c.unit) == ("body-temp", 36.6, "Cel")
    (f,) = readings_from(gatt.TEMPERATURE_MEASUREMENT, bytes.fromhex("01da0300ff"), T, "th")
    assert f.value == 37.0 and f.unit == "Cel"


def test_malformed_bytes_raise_the_specific_error() -> None:
    with pytest.raises(MalformedCharacteristic):
        readings_from(gatt.TEMPERATURE_MEASUREMENT, b"\x00\x01", T, "th")


@pytest.mark.parametrize("fahrenheit", [False, True])
def test_simulated_sensors_give_plausible_vitals_as_records(fahrenheit: bool) -> None:
    sensors = SimulatedSensors(seed=3, fahrenheit=fahrenheit, clock=lambda: T)
    for _ in range(20):
        readings = asyncio.run(sensors.read_all())
        kinds = sorted(r.kind for r in readings)
        assert kinds == ["body-temp", "heart-rate", "heart-rate", "spo2"]
        for r in readings:
            assert r.unit == SENSOR_UNITS[r.kind] and r.measured_at == T
            lo, hi = {"heart-rate": (50, 110), "spo2": (90, 100), "body-temp": (35.5, 38)}[r.kind]
            assert lo <= r.value <= hi
        body = sensor_body(readings)
        batch = SensorBatch.model_validate(body)  # what the file server validates
        assert len(batch.readings) == 4
        assert {x.source for x in batch.readings} == set(SimulatedSensors.DEVICES)


def test_simulated_bytes_are_real_gatt_values() -> None:
    sensors = SimulatedSensors(seed=1)
    for device, characteristic, data in sensors.notifications():
        parsed = gatt.parse(characteristic, data)
        assert device in SimulatedSensors.DEVICES and parsed is not None
    heart = gatt.parse_heart_rate(sensors.notifications()[0][2])
    assert heart.sensor_contact is True and len(heart.rr_intervals) == 2
    assert all(0.4 < s < 1.3 for s in heart.rr_intervals_s)  # 1/1024 s units


def test_open_sensors() -> None:
    assert isinstance(open_sensors("sim"), SimulatedSensors)
    assert isinstance(open_sensors("off"), NoSensors)
    assert asyncio.run(NoSensors().read_all()) == []
    with pytest.raises(InputError):
        open_sensors("zigbee:1")
    if importlib.util.find_spec("bleak") is None:
        with pytest.raises(ConfigurationError, match="bleak"):
            open_sensors("bleak:AA:BB:CC:DD:EE:FF")
    with pytest.raises(InputError):
        open_sensors("bleak:")
