"""The visit report end to end on the simulated rig: `telemed sim patient` views ->
`telemed wound report` JSON (3-D area, tissue, redness, progress) and picture."""

from __future__ import annotations

import json
from pathlib import Path

import cv2

from shared.sim.cross import CrossRig
from tests.conftest import run_telemed


def test_report_cli(tmp_path: Path) -> None:
    views = tmp_path / "views"
    made = run_telemed(
        "sim", "patient", str(views), "--photo", "--distance-mm", "420", "--shape", "cylinder"
    )
    assert made.returncode == 0, made.stderr
    truth = json.loads((views / "truth.json").read_text())
    (tmp_path / "rig.json").write_text(json.dumps(CrossRig().rig_json()))
    (tmp_path / "history.json").write_text(json.dumps([[0, 1400.0], [14, 1000.0]]))
    out_json, out_png = tmp_path / "r.json", tmp_path / "r.png"
    proc = run_telemed(
        "wound", "report", *[str(views / f"view-{i}.png") for i in range(1, 5)],
        "--rig", str(tmp_path / "rig.json"), "--distance-mm", str(truth["distance_mm"]),
        "--mask", str(views / "mask-1.png"), "--history", str(tmp_path / "history.json"),
        "--day", "28", "--out-json", str(out_json), "--out-image", str(out_png),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(out_json.read_text())
    assert abs(result["area_mm2"] / truth["wound_area_mm2"] - 1) < 0.03
    assert abs(sum(result["tissue_fractions"].values()) - 1) < 1e-9
    assert result["redness"]["grade"] == 0
    assert result["progress"]["par_pct"] > 0 and result["progress"]["healing_day"] > 28
    assert len(result["history"]) == 3
    # The next visit, compared with this one.
    again = run_telemed(
        "wound", "report", *[str(views / f"view-{i}.png") for i in range(1, 5)],
        "--rig", str(tmp_path / "rig.json"), "--distance-mm", str(truth["distance_mm"]),
        "--mask", str(views / "mask-1.png"), "--previous", str(out_json), "--day", "35",
        "--out-json", str(tmp_path / "r2.json"), "--out-image", str(tmp_path / "r2.png"),
    )  # fmt: skip
    assert again.returncode == 0, again.stderr
    changes = json.loads((tmp_path / "r2.json").read_text())["changes_since_previous"]
    # The same wound again: every class's change is ~0, not only their sum (which is 0 by
    # construction, the fractions summing to 1).
    assert max(abs(d) for d in changes["tissue_fraction"].values()) < 1e-9
    assert max(abs(d) for d in changes["tissue_mm2"].values()) < 1e-6
    assert abs(changes["redness_delta_a"]) < 1e-9
    assert changes["infection_grade"] == 0
    picture = cv2.imread(str(out_png))
    assert picture is not None and picture.shape[1] > 640
    bad = run_telemed(
        "wound",
        "report",
        str(views / "view-1.png"),
        "--rig",
        str(tmp_path / "rig.json"),
        "--distance-mm",
        "420",
        "--out-json",
        str(out_json),
        "--out-image",
        str(out_png),
    )
    assert bad.returncode == 1 and "4 cameras, got 1" in bad.stderr
