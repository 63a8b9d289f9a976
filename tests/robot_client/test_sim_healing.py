"""The simulator's healing day (``TELEMED_ROBOT_SIM_HEALING_DAY``), the truth `--once`
prints of it, and the robot's wound report on the healing wound within 5 % of that truth."""

from __future__ import annotations

import pytest

from robot_client.cli import _sim_truth
from robot_client.config import RobotSettings
from robot_client.pipeline import default_roi, wound_report
from robot_client.sources import SimSource, open_source
from shared.errors import InputError
from shared.sim.scene import healing


def test_healing_day_sets_the_scene_and_its_truth(tmp_path) -> None:  # type: ignore[no-untyped-def]
    src = open_source("sim", visit_seconds=1, realtime=False, healing_day=5.0)
    assert isinstance(src, SimSource)
    assert src.patient.wound == healing(5.0, SimSource(realtime=False).patient.wound)
    truth = _sim_truth(src)
    assert truth is not None
    assert truth["wound_area_mm2"] == pytest.approx(healing(5.0).area_mm2)
    assert truth["distance_mm"] == pytest.approx(src.truth_distance(0.0))
    assert SimSource(realtime=False).patient.wound.erythema == 0.0  # unset: the scene as it is
    with pytest.raises(InputError, match="healing day"):
        SimSource(realtime=False, healing_day=-1.0)
    assert _sim_truth(object()) is None
    settings = RobotSettings(workdir=tmp_path, sim_healing_day=5)
    assert settings.sim_healing_day == 5.0
    with pytest.raises(ValueError):
        RobotSettings(workdir=tmp_path, sim_healing_day=-1)


@pytest.mark.slow
@pytest.mark.parametrize("day", [0.0, 5.0])
def test_wound_report_within_5_percent_of_the_truth(day: float) -> None:
    src = SimSource(visit_seconds=2, realtime=False, healing_day=day)
    first = src.frame(0)
    roi, how = default_roi(first[0])
    assert how == "wound-segmentation"
    pictures = src.frame(4)  # a later laser-off set, as the daemon takes
    assert not pictures[0].laser_on
    report = wound_report(pictures, src.rig, roi, src.truth_distance(4 / src.fps))
    truth = src.patient.wound.area_mm2
    assert abs(report["area_mm2"] - truth) < 0.05 * truth, (report["area_mm2"], truth)
    assert report["infection_grade"] == (2 if day == 0 else 0)
