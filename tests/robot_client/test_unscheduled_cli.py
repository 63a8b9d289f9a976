"""`telemed robot run --unscheduled [--patient-mrn MRN]`: the options' refusals, one line on
standard error before anything starts (the run itself: tests/e2e/test_unscheduled.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import run_telemed


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        (("--unscheduled",), "use it with --once"),
        (("--once", "--patient-mrn", "MRN-1"), "--patient-mrn names the patient"),
    ],
)
def test_option_refusals(tmp_path: Path, extra: tuple[str, ...], words: str) -> None:
    proc = run_telemed(
        "robot", "run", "--workdir", str(tmp_path / "r"), "--credentials",
        str(tmp_path / "missing.json"), *extra,
    )  # fmt: skip
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "r").exists()
