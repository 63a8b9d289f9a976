"""A live visit through the real processes: the robot positions itself from 900 mm before
capture, the physician asks for the patient's sensors mid-visit, the readings and the
distances land in the visit view (issue 16)."""

from __future__ import annotations

import re
import statistics
import time
from pathlib import Path

import httpx
import pytest

from shared.records.bodies import SENSOR_UNITS
from tests.e2e.hospital import DOCTOR_PW, Hospital

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("backend", ["sqlite"])
def test_positioning_then_sensors_on_request(tmp_path: Path, db_url: str) -> None:
    h = Hospital(tmp_path, database_url=db_url)
    h.env["TELEMED_ROBOT_SIM_ARRIVAL_MM"] = "900"  # the robot stops 300 mm too far away
    try:
        h.setup(robots=1)
        h.start_admin()
        h.start_server()
        h.book(0)
        h.start_robot(0, seconds=8)
        deadline = time.monotonic() + 120
        opened = None
        while time.monotonic() < deadline:  # the visit open and capturing (after positioning)
            text = h.log("robot-0")
            opened = re.search(r"visit (?:opened|resumed) ([0-9a-f-]{32,36})", text)
            if opened is not None and "state: in visit" in text:
                break
            time.sleep(0.2)
        assert opened is not None, h.log("robot-0")[-1500:]
        visit = opened.group(1)
        token = httpx.post(h.admin_url + "/auth/token", verify=h.tls(), data={
            "grant_type": "password", "username": "dr.e2e", "password": DOCTOR_PW,
        }).json()["access_token"]  # fmt: skip
        doctor = {"Authorization": f"Bearer {token}"}
        asked = httpx.post(f"{h.server_url}/visits/{visit}/requests", headers=doctor,
                           json={"what": "sensors"}, verify=h.tls())  # fmt: skip
        assert asked.status_code == 202, asked.text
        result = h.robot_result(0)
        assert result["complete"] and result["visit"] == visit, result
        log = h.log("robot-0")
        assert "state: positioning" in log and "positioning: converged" in log, log[-3000:]
        assert log.index("positioning: converged") < log.index("state: in visit")
        assert "sensor request: 4 readings" in log
        shown = httpx.get(f"{h.server_url}/visits/{visit}", headers=doctor, verify=h.tls())
        assert shown.status_code == 200, shown.text
        view = shown.json()
        sensors = view["sensors"]
        assert sorted(s["code"] for s in sensors) == ["body-temp", "heart-rate", "heart-rate",
                                                      "spo2"]  # fmt: skip
        for s in sensors:
            assert s["unit"] == SENSOR_UNITS[s["code"]] and s["source"].startswith("sim-")
        by_code = {s["code"]: s["value"] for s in sensors}
        assert 90 <= by_code["spo2"] <= 100 and 35.5 <= by_code["body-temp"] <= 38
        distances = [d["distance_mm"] for d in view["distance"]]
        assert distances, "no distance measured during the visit"
        assert abs(statistics.median(distances) - 600.0) <= 10.0  # positioned, then held
        assert all(d["interval_mm"][0] <= d["distance_mm"] <= d["interval_mm"][1]
                   for d in view["distance"])  # fmt: skip
        for name in ("server", "robot-0"):  # vitals and the patient's name stay out of logs
            text = h.log(name)
            assert "Doe" not in text and "MRN-E2E-1" not in text
    finally:
        h.stop()
